"""``estimate`` on TorchRL collector output as collected: a 4-env collector on FrozenLake (one-hot observations and
actions, ``action_log_prob`` from a ``ProbabilisticActor``, episodes interleaved, the last ones still running).

The reference is built apart, by a plain loop over the steps: the complete episodes laid out contiguously with an
``episode`` id, state and action indices, and the target probabilities written to ``("target", "action_probs")``.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import GymEnv, SerialEnv
from torchrl.modules import OneHotCategorical, ProbabilisticActor

from opere_rl.errors import OpereError
from opere_rl.ope import METHODS, OPEKeys, estimate
from opere_rl.ope.collected import contiguous_episodes

GAMMA = 0.95
N_STATES, N_ACTIONS = 16, 4


class TableLogits(nn.Module):
    """Logits [.., K] of a tabular policy from one-hot int64 observations [..., S]."""

    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.logits = nn.Parameter(logits, requires_grad=False)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.to(self.logits.dtype) @ self.logits


def actor(logits: torch.Tensor, spec=None) -> ProbabilisticActor:
    module = TensorDictModule(TableLogits(logits), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(module, in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True, spec=spec)


def behaviour_logits() -> torch.Tensor:
    return torch.zeros(N_STATES, N_ACTIONS)


def target_logits() -> torch.Tensor:
    g = torch.Generator().manual_seed(7)
    return torch.randn(N_STATES, N_ACTIONS, generator=g) * 0.5


@pytest.fixture(scope="module")
def collected() -> TensorDict:
    """Two batches of a 4-env collector, joined along time: [4, 300]."""
    torch.manual_seed(0)
    env = SerialEnv(4, lambda: GymEnv("FrozenLake-v1", is_slippery=True))
    env.set_seed(0)
    collector = Collector(env, actor(behaviour_logits(), env.action_spec), frames_per_batch=600, total_frames=1200, auto_register_policy_transforms=False)
    batches = [b.clone() for b in collector]
    collector.shutdown()  # closes the env too
    return torch.cat(batches, dim=1)


def reference(flat: TensorDict) -> TensorDict:
    """The complete episodes of ``flat`` (traj ids in order of first appearance), contiguous, in the key contract
    (``row``: each step's index in ``flat``)."""
    traj = flat["collector", "traj_ids"].tolist()
    done = flat["next", "done"].reshape(-1).tolist()
    order: list[int] = []
    for t in traj:
        if t not in order:
            order.append(t)
    rows, episode = [], []
    for e, t in enumerate(order):
        steps = [i for i, ti in enumerate(traj) if ti == t]
        if done[steps[-1]]:
            rows += steps
            episode += [e] * len(steps)
    picked = flat[torch.tensor(rows)]
    probs = target_logits().softmax(-1)
    state, next_state = picked["observation"].argmax(-1), picked["next", "observation"].argmax(-1)
    return TensorDict(
        {
            "observation": state,
            "action": picked["action"].argmax(-1),
            "action_log_prob": picked["action_log_prob"],
            "episode": torch.tensor(episode),
            "row": torch.tensor(rows),
            "target": {"action_probs": probs[state]},
            "next": {
                "observation": next_state,
                "reward": picked["next", "reward"],
                "terminated": picked["next", "terminated"],
                "done": picked["next", "done"],
                "target": {"action_probs": probs[next_state]},
            },
        },
        batch_size=[len(rows)],
    )


def probs_of_reference(td: TensorDict) -> TensorDict:
    return td  # the reference carries ("target", "action_probs") already


def run(data, policy, method):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return estimate(data, policy, method=method, gamma=GAMMA, tabular=True, n_bootstrap=50, seed=3)


@pytest.mark.parametrize("method", METHODS)
def test_flat_collector_output_equals_contiguous_episodes(collected, method):
    flat = collected.reshape(-1)
    ref = reference(flat)
    assert 0 < ref["episode"].max() + 1 < len(set(flat["collector", "traj_ids"].tolist()))  # some were dropped
    got = run(flat, actor(target_logits()), method)
    want = run(ref, probs_of_reference, method)
    assert got.n_episodes == want.n_episodes
    for field in ("value", "stderr", "ci_low", "ci_high"):
        assert getattr(got, field) == pytest.approx(getattr(want, field), rel=1e-5, abs=1e-9), field
    # the [4, T] batch as it comes gives the same
    assert run(collected, actor(target_logits()), method).value == pytest.approx(want.value, rel=1e-5, abs=1e-9)


def test_interleaved_steps_and_sample_log_prob(collected):
    """Steps shuffled across environments (time order kept per trajectory) and the older log-prob key: same value."""
    flat = collected.reshape(-1)
    g = torch.Generator().manual_seed(1)
    keys = torch.rand(flat.shape[0], generator=g)
    # a random interleaving that keeps each trajectory's time order: sort by a random key per step, then re-sort each traj
    perm = torch.argsort(keys)
    traj = flat["collector", "traj_ids"][perm]
    for t in traj.unique():
        where = (traj == t).nonzero().squeeze(-1)
        perm[where] = torch.sort(perm[where]).values
    shuffled = flat[perm]
    shuffled.rename_key_("action_log_prob", "sample_log_prob")
    expected = run(flat, actor(target_logits()), "pdis").value
    assert run(shuffled, actor(target_logits()), "pdis").value == pytest.approx(expected, rel=1e-5)


def test_running_episodes_left_out_with_a_warning(collected):
    flat = collected.reshape(-1)
    ref = reference(flat)
    with pytest.warns(UserWarning, match=rf"left out \d+ episodes? \({flat.shape[0] - ref.shape[0]} steps?\) still running"):
        steps, lengths = contiguous_episodes(flat, episode_key="episode")
    assert steps.shape[0] == ref.shape[0] and int(lengths.sum()) == ref.shape[0]
    torch.testing.assert_close(steps["action"].argmax(-1), ref["action"])


def test_wrapped_replay_buffer_is_read_in_time_order(collected):
    """A circular buffer that wrapped: the same as its last max_size items in write order, the oldest episode left out."""
    flat = collected.reshape(-1)
    size = 700
    buffer = ReplayBuffer(storage=LazyTensorStorage(size))
    for chunk in flat.split(250):
        buffer.extend(chunk)
    assert buffer.write_count > size
    last = flat[-size:]
    oldest_traj = last["collector", "traj_ids"][0]
    partial = last["collector", "traj_ids"] == oldest_traj
    expected = last[~partial]  # its start may lie before the buffer's oldest item
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        steps, _ = contiguous_episodes(buffer, episode_key="episode")
        ref_steps, _ = contiguous_episodes(expected, episode_key="episode")
    assert torch.equal(steps["collector", "traj_ids"], ref_steps["collector", "traj_ids"])
    assert torch.equal(steps["observation"], ref_steps["observation"])
    assert run(buffer, actor(target_logits()), "wpdis").value == pytest.approx(run(expected, actor(target_logits()), "wpdis").value)


@pytest.mark.parametrize("method", ["is", "wis", "pdis", "dr", "fqe"])
def test_traj_ids_named_as_the_episode_key_drop_running_episodes(collected, method):
    """``("collector", "traj_ids")`` named explicitly as the episode key: the [4, T] batch and its flat view as
    collected give what the complete episodes laid out contiguously give, to 1e-9."""
    keys = OPEKeys(episode=("collector", "traj_ids"))
    flat = collected.reshape(-1)
    ref = reference(flat)
    assert ref.shape[0] < flat.shape[0]  # the collector stopped with episodes running
    # the same complete steps as the collector wrote them (one-hot, the same policy), contiguous, with an episode id
    contiguous = flat[ref["row"]].set("episode", ref["episode"]).exclude(("collector", "traj_ids"))
    want = run(contiguous, actor(target_logits()), method)
    assert want.n_episodes == len(ref["episode"].unique())
    for data in (collected, flat):
        with pytest.warns(UserWarning, match=rf"left out \d+ episodes? \({flat.shape[0] - ref.shape[0]} steps?\) still running"):
            got = estimate(data, actor(target_logits()), method=method, gamma=GAMMA, tabular=True, n_bootstrap=50, seed=3, keys=keys)
        assert got.n_episodes == want.n_episodes
        for field in ("value", "stderr", "ci_low", "ci_high"):
            assert getattr(got, field) == pytest.approx(getattr(want, field), rel=0, abs=1e-9), field


def test_complete_episodes_keeps_unended_episodes(collected):
    """With ``complete_episodes=True`` the running episodes count as whole: the same as the reference built with
    them; without it, flagless data holds no complete episode and is refused naming the opt-out."""
    flat = collected.reshape(-1)
    traj = flat["collector", "traj_ids"]
    kept = flat.exclude(("next", "done"), ("next", "terminated"), ("next", "truncated"))
    kept.set("episode", traj)
    with pytest.raises(OpereError, match="no complete episode.*complete_episodes=True"):
        run(kept, actor(target_logits()), "wis")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing is left out, so nothing is warned about
        steps, lengths = contiguous_episodes(kept, episode_key="episode", complete_episodes=True)
    assert int(lengths.sum()) == flat.shape[0] and len(lengths) == len(traj.unique())
    # the whole-data WIS by hand: episodes as they are, each weighted by its product of ratios
    probs = target_logits().softmax(-1).to(torch.float64)
    state, action = flat["observation"].argmax(-1), flat["action"].argmax(-1)
    log_ratio = probs[state, action].log() - flat["action_log_prob"].to(torch.float64)
    reward = flat["next", "reward"].reshape(-1).to(torch.float64)
    weights, returns = [], []
    for t in traj.unique().tolist():
        rows = (traj == t).nonzero().squeeze(-1)
        weights.append(float(log_ratio[rows].sum().exp()))
        returns.append(float((GAMMA ** torch.arange(len(rows), dtype=torch.float64) * reward[rows]).sum()))
    wis = sum(w * g for w, g in zip(weights, returns)) / sum(weights)
    got = estimate(kept, actor(target_logits()), method="wis", gamma=GAMMA, n_bootstrap=2, complete_episodes=True)
    assert got.value == pytest.approx(wis, rel=1e-6)  # the policy's float32 probabilities against float64 ones
