"""Tests of opere_rl.envs.policies: viewpoint-score policies and their TensorDict modules."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper

from opere_rl.envs.policies import (
    TARGET_WEIGHTS,
    BehaviourPolicy,
    FrontierPolicy,
    FrontierWeights,
    NearestFrontierPolicy,
    TargetPolicy,
    as_tensordict_module,
)
from opere_rl.keys import ACTION, ACTION_LOG_PROB, CANDIDATE_MASK, CANDIDATES, TARGET_ACTION_PROBS


def candidate(distance: float, bearing: float, frontier: float, unseen: float, current_goal: float = 0.0) -> list[float]:
    """One candidate row (x, y derived from distance and bearing)."""
    return [distance * math.cos(bearing), distance * math.sin(bearing), distance, bearing, frontier, unseen, current_goal]


def observation() -> dict[str, np.ndarray]:
    """Four candidates, the third masked (its features would otherwise win), the second the current goal."""
    candidates = np.array(
        [
            candidate(2.0, 0.5, 10.0, 30.0),
            candidate(5.0, -1.0, 40.0, 5.0, current_goal=1.0),
            candidate(0.5, 0.0, 400.0, 900.0),
            candidate(1.0, 2.5, 3.0, 0.0),
        ],
        dtype=np.float32,
    )
    return {CANDIDATES: candidates, CANDIDATE_MASK: np.array([True, True, False, True])}


def hand_softmax(rows: list[list[float]], weights: FrontierWeights, temperature: float) -> np.ndarray:
    """The FrontierPolicy formula computed row by row with math."""
    scores = [
        weights.frontier * math.log(1 + r[4]) + weights.unseen * math.log(1 + r[5]) - weights.distance * r[2] - weights.heading * abs(r[3])
        + weights.persistence * r[6]
        for r in rows
    ]
    exps = [math.exp(s / temperature) for s in scores]
    return np.array(exps) / sum(exps)


def random_batch(batch: int, k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random candidates float32 [B, K, F] and a mask with at least one valid candidate per row."""
    gen = torch.Generator().manual_seed(seed)
    distance = torch.rand(batch, k, generator=gen) * 10
    bearing = (torch.rand(batch, k, generator=gen) * 2 - 1) * math.pi
    frontier = torch.randint(0, 80, (batch, k), generator=gen).float()
    unseen = torch.randint(0, 500, (batch, k), generator=gen).float()
    current = torch.nn.functional.one_hot(torch.randint(0, k + 1, (batch,), generator=gen), k + 1)[:, :k].float()  # none or one
    candidates = torch.stack([distance * bearing.cos(), distance * bearing.sin(), distance, bearing, frontier, unseen, current], dim=-1)
    mask = torch.rand(batch, k, generator=gen) > 0.4
    mask[:, 0] |= ~mask.any(dim=-1)
    return candidates, mask


# ---- FrontierPolicy -----------------------------------------------------------


def test_frontier_probs_match_a_hand_computed_softmax():
    obs = observation()
    weights = FrontierWeights(frontier=0.8, unseen=0.3, distance=0.4, heading=0.6)
    policy = FrontierPolicy(weights, temperature=0.7)
    probs = policy.probs(obs)
    rows = obs[CANDIDATES].astype(np.float64).tolist()
    valid = [0, 1, 3]
    expected = hand_softmax([rows[i] for i in valid], weights, 0.7)
    assert isinstance(probs, np.ndarray) and probs.shape == (4,)
    np.testing.assert_allclose(probs[valid], expected, rtol=1e-6)
    assert probs[2] == 0.0
    assert policy.log_prob(obs, 1) == pytest.approx(math.log(expected[1]))


def test_frontier_weights_from_a_dict_and_bad_arguments():
    policy = FrontierPolicy({"distance": 2.0})
    assert policy.weights == FrontierWeights(distance=2.0)
    with pytest.raises(ValueError, match="unknown frontier weights"):
        FrontierPolicy({"speed": 1.0})
    with pytest.raises(ValueError, match="temperature"):
        FrontierPolicy(temperature=0.0)


def test_masked_candidates_are_never_sampled():
    obs = observation()
    policy = FrontierPolicy()
    rng = np.random.default_rng(0)
    draws = [policy(obs, rng) for _ in range(2000)]
    assert 2 not in draws
    assert policy(obs) == int(np.argmax(policy.probs(obs)))  # no rng: the argmax


def test_sampling_frequencies_match_the_probabilities():
    obs = observation()
    policy = FrontierPolicy(temperature=3.0)  # flat enough that every valid action is drawn often
    probs = policy.probs(obs)
    n = 6000
    rng = np.random.default_rng(1)
    counts = np.bincount([policy(obs, rng) for _ in range(n)], minlength=4)
    valid = probs > 0
    expected = n * probs[valid]
    chi2 = float(((counts[valid] - expected) ** 2 / expected).sum())
    assert chi2 < 16.3  # chi-square, 2 degrees of freedom: p ≈ 0.0003
    assert probs[valid].min() > 0.05


def test_masked_action_or_no_valid_candidate_is_an_error():
    obs = observation()
    policy = FrontierPolicy()
    with pytest.raises(ValueError, match="masked"):
        policy.log_prob(obs, 2)
    with pytest.raises(ValueError, match="out of range"):
        policy.log_prob(obs, 4)
    empty = {CANDIDATES: obs[CANDIDATES], CANDIDATE_MASK: np.zeros(4, dtype=bool)}
    for call in (policy.probs, policy, NearestFrontierPolicy().probs):
        with pytest.raises(ValueError, match="no valid candidate"):
            call(empty)
    with pytest.raises(ValueError, match=r"\[\.\.\., K, 7\]"):
        policy.probs({CANDIDATES: np.zeros((4, 5), dtype=np.float32), CANDIDATE_MASK: np.ones(4, dtype=bool)})


def test_log_prob_on_a_batch_of_tensors():
    candidates, mask = random_batch(6, 5, seed=2)
    obs = {CANDIDATES: candidates, CANDIDATE_MASK: mask}
    policy = FrontierPolicy()
    probs = policy.probs(obs)
    actions = torch.argmax(probs, dim=-1)
    torch.testing.assert_close(policy.log_prob(obs, actions), probs.gather(-1, actions[:, None]).squeeze(-1).log())


# ---- BehaviourPolicy, TargetPolicy, NearestFrontierPolicy ----------------------------------


def test_behaviour_weights_change_per_episode_and_are_reproducible():
    policy = BehaviourPolicy(seed=7)
    episodes = [policy.reset(e) for e in range(5)]
    assert len(set(episodes)) == 5
    again = BehaviourPolicy(seed=7)
    assert [again.reset(e) for e in range(5)] == episodes
    assert BehaviourPolicy(seed=8).reset(0) != episodes[0]
    obs = observation()
    policy.reset(3)
    np.testing.assert_allclose(policy.probs(obs), FrontierPolicy(episodes[3]).probs(obs))
    policy.reset(4)
    assert not np.allclose(policy.probs(obs), FrontierPolicy(episodes[3]).probs(obs))


def test_behaviour_weights_follow_the_log_normal_around_the_base():
    policy = BehaviourPolicy(seed=0, spread=0.5)
    logs = np.log([[getattr(policy.reset(e), f) / getattr(policy.base, f) for f in ("frontier", "unseen", "distance", "heading")] for e in range(400)])
    assert abs(logs.mean()) < 0.06
    assert logs.std() == pytest.approx(0.5, rel=0.1)
    assert BehaviourPolicy(seed=1, spread=0.0).reset(5) == FrontierWeights()


def test_target_policy_differs_from_the_default_weighting():
    target = TargetPolicy()
    assert target.weights == TARGET_WEIGHTS != FrontierWeights()
    obs = observation()
    assert not np.allclose(target.probs(obs), FrontierPolicy().probs(obs))


def test_nearest_frontier_keeps_the_current_goal():
    obs = observation()  # candidate 1, the farthest valid one, continues the current goal
    policy = NearestFrontierPolicy()
    np.testing.assert_array_equal(policy.probs(obs), [0.0, 1.0, 0.0, 0.0])
    obs[CANDIDATES][1, 6] = 0.0
    obs[CANDIDATES][2, 6] = 1.0  # a masked candidate's flag counts for nothing
    np.testing.assert_array_equal(policy.probs(obs), [0.0, 0.0, 0.0, 1.0])


def test_nearest_frontier_picks_the_nearest_valid_candidate():
    obs = observation()  # the masked candidate 2 is the nearest of all
    obs[CANDIDATES][:, 6] = 0.0  # no current goal
    policy = NearestFrontierPolicy()
    np.testing.assert_array_equal(policy.probs(obs), [0.0, 0.0, 0.0, 1.0])
    assert policy(obs) == 3
    assert policy(obs, np.random.default_rng(0)) == 3
    assert policy.log_prob(obs, 3) == 0.0
    assert policy.log_prob(obs, 0) == -math.inf


# ---- TensorDict module ----------------------------------------------------------------------


@pytest.mark.parametrize("policy", [FrontierPolicy(), TargetPolicy(), BehaviourPolicy(seed=3), NearestFrontierPolicy()], ids=lambda policy: type(policy).__name__)
def test_module_on_a_batch_equals_the_per_row_callable(policy):
    candidates, mask = random_batch(12, 7, seed=4)
    data = TensorDict({CANDIDATES: candidates, CANDIDATE_MASK: mask}, batch_size=[12])
    out = as_tensordict_module(policy)(data)
    probs = out.get(TARGET_ACTION_PROBS)
    assert probs.dtype == torch.float32 and probs.shape == (12, 7)
    for row in range(12):
        single = {CANDIDATES: candidates[row].numpy(), CANDIDATE_MASK: mask[row].numpy()}
        np.testing.assert_allclose(probs[row].numpy(), policy.probs(single), rtol=1e-6, atol=1e-7)
    assert (probs[~mask] == 0).all()


def test_module_writes_sampled_actions_and_their_log_probs():
    candidates, mask = random_batch(400, 6, seed=5)
    data = TensorDict({CANDIDATES: candidates, CANDIDATE_MASK: mask}, batch_size=[400])
    module = as_tensordict_module(
        FrontierPolicy(), out_key="action_probs", action_key=ACTION, generator=torch.Generator().manual_seed(0)
    )
    assert module.out_keys == ["action_probs", ACTION, ACTION_LOG_PROB]
    out = module(data)
    action = out.get(ACTION)
    assert action.dtype == torch.int64 and action.shape == (400,)
    assert mask.gather(-1, action[:, None]).all()
    torch.testing.assert_close(out.get(ACTION_LOG_PROB), out.get("action_probs").gather(-1, action[:, None]).squeeze(-1).log())
    greedy = out.get("action_probs").argmax(-1)
    assert (action != greedy).any()  # sampled, not greedy
    with set_interaction_type(InteractionType.DETERMINISTIC):
        deterministic = module(data.exclude(ACTION)).get(ACTION)
    torch.testing.assert_close(deterministic, greedy)


def test_module_on_a_single_unbatched_observation():
    obs = observation()
    data = TensorDict({CANDIDATES: torch.from_numpy(obs[CANDIDATES]), CANDIDATE_MASK: torch.from_numpy(obs[CANDIDATE_MASK])}, batch_size=[])
    out = as_tensordict_module(FrontierPolicy(), action_key=ACTION)(data)
    assert out.get(ACTION).shape == () and out.get(TARGET_ACTION_PROBS).shape == (4,)
    assert out.get(ACTION).item() != 2


def test_module_sampling_is_reproducible_with_a_seeded_generator():
    candidates, mask = random_batch(200, 6, seed=6)
    data = TensorDict({CANDIDATES: candidates, CANDIDATE_MASK: mask}, batch_size=[200])

    def draws(seed: int) -> torch.Tensor:
        module = as_tensordict_module(FrontierPolicy(), action_key=ACTION, generator=torch.Generator().manual_seed(seed))
        return torch.stack([module(data.clone()).get(ACTION) for _ in range(2)])

    first = draws(0)
    torch.testing.assert_close(first, draws(0))
    assert (first[0] != first[1]).any()
    assert (first != draws(1)).any()


class ToyCandidateEnv(gym.Env):
    """Random candidates each step; records the actions it receives and rejects masked ones."""

    def __init__(self, k: int = 5):
        self.k = k
        self.observation_space = spaces.Dict(
            {CANDIDATES: spaces.Box(-np.inf, np.inf, (k, 7), np.float32), CANDIDATE_MASK: spaces.MultiBinary(k)}
        )
        self.action_space = spaces.Discrete(k)
        self.received: list[int] = []

    def _observe(self) -> dict[str, np.ndarray]:
        self.mask = self.np_random.random(self.k) > 0.3
        self.mask[self.np_random.integers(self.k)] = True
        return {CANDIDATES: self.np_random.random((self.k, 7)).astype(np.float32), CANDIDATE_MASK: self.mask.astype(np.int8)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._observe(), {}

    def step(self, action):
        action = int(action)
        if not self.mask[action]:
            raise AssertionError(f"masked action {action}")
        self.received.append(action)
        self.t += 1
        return self._observe(), 1.0, False, self.t >= 4, {}


def test_module_drives_a_torchrl_collector():
    raw = ToyCandidateEnv()
    env = GymWrapper(raw, categorical_action_encoding=True)  # int64 [] actions, as the key contract has them
    policy = as_tensordict_module(FrontierPolicy(), out_key="action_probs", action_key=ACTION, generator=torch.Generator().manual_seed(0))
    collector = Collector(env, policy, frames_per_batch=16, total_frames=16, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.get(ACTION).dtype == torch.int64 and batch.get("action_probs").shape == (16, 5)
    assert batch.get(ACTION).tolist() == raw.received
    assert len(set(raw.received)) > 1
