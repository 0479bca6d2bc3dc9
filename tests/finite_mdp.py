"""A finite-horizon random MDP logged in the recipe's key contract, and its exact values by backward induction.

γ = 1, a mission budget of ``HORIZON`` decision steps, the time left in the state (``time_left``), every
episode exactly ``HORIZON`` steps long with its last step truncated (never terminated), as the simulator
writes a budget end. The state index is painted into both images (one solid colour per state) and written
into every candidate's features (one-hot), the candidate's index too, so the default networks can tell the
states and actions apart. The behaviour and target policies differ. The exact values are computed in
float64 from the tables alone, independently of the code under test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from opere_rl import keys

HORIZON, N_STATES, N_ACTIONS, IMAGE = 10, 3, 3, 32


@dataclass(frozen=True)
class FiniteMDP:
    """Tables: reward r [S, K], transitions P [S, K, S], initial μ₀ [S], behaviour and target π [S, K]."""

    reward: np.ndarray
    transition: np.ndarray
    initial: np.ndarray
    behaviour: np.ndarray
    target: np.ndarray

    def q_values(self, policy: np.ndarray) -> np.ndarray:
        """Q^π_τ(s, a) [H + 1, S, K] by backward induction over the time left τ (Q_0 = 0)."""
        q = np.zeros((HORIZON + 1, N_STATES, N_ACTIONS))
        for tau in range(1, HORIZON + 1):
            v_next = (policy * q[tau - 1]).sum(-1)
            q[tau] = self.reward + self.transition @ v_next
        return q

    def values(self, policy: np.ndarray) -> np.ndarray:
        """V^π_τ(s) [H + 1, S]."""
        return (policy * self.q_values(policy)).sum(-1)

    def with_target(self, target: np.ndarray) -> FiniteMDP:
        return FiniteMDP(self.reward, self.transition, self.initial, self.behaviour, target)

    def greedy_target(self, weight: float = 0.9) -> np.ndarray:
        """A target far from the behaviour: ``weight`` on each state's best immediate reward, the rest uniform."""
        best = np.eye(N_ACTIONS)[self.reward.argmax(-1)]
        return weight * best + (1 - weight) / N_ACTIONS

    def target_value(self) -> float:
        """E_{s₀~μ₀}[V^π_H(s₀)], the target policy's expected mission return."""
        return float(self.initial @ self.values(self.target)[HORIZON])


def random_mdp(seed: int = 0) -> FiniteMDP:
    rng = np.random.default_rng(seed)
    behaviour = np.full((N_STATES, N_ACTIONS), 1.0 / N_ACTIONS)
    target = rng.dirichlet(np.full(N_ACTIONS, 2.0), size=N_STATES)
    target = 0.5 * target + 0.5 * np.eye(N_ACTIONS)[rng.permutation(N_ACTIONS)[:N_STATES]]  # ≠ behaviour, ratios < 3
    return FiniteMDP(
        reward=rng.uniform(0.0, 1.0, (N_STATES, N_ACTIONS)),
        transition=rng.dirichlet(np.full(N_STATES, 0.5), size=(N_STATES, N_ACTIONS)),
        initial=rng.dirichlet(np.ones(N_STATES)), behaviour=behaviour, target=target,
    )


def observation(states: torch.Tensor, time_left: torch.Tensor, policy: np.ndarray) -> dict:
    """The recipe's observation keys [N] of ``states`` [N] with ``time_left`` [N], and π(·|s) of ``policy``."""
    n = states.shape[0]
    colours = torch.eye(3)[states] * 255  # state s: a solid image in channel s
    image = colours[:, :, None, None].expand(n, 3, IMAGE, IMAGE).to(torch.uint8)
    features = torch.zeros(n, N_ACTIONS, keys.NUM_CANDIDATE_FEATURES)
    features[:, :, :N_STATES] = torch.nn.functional.one_hot(states, N_STATES)[:, None, :].float()
    features[:, :, N_STATES : N_STATES + N_ACTIONS] = torch.eye(N_ACTIONS)
    return {
        keys.PIXELS: image.clone(), keys.MAP_IMAGE: image.clone(), keys.CANDIDATES: features,
        keys.CANDIDATE_MASK: torch.ones(n, N_ACTIONS, dtype=torch.bool), keys.TIME_LEFT: time_left.float()[:, None],
        keys.TARGET_ACTION_PROBS: torch.as_tensor(policy, dtype=torch.float32)[states],
    }


def logged_episodes(mdp: FiniteMDP, episodes: int, seed: int, policy: np.ndarray | None = None) -> tuple[TensorDict, torch.Tensor]:
    """``episodes`` missions of ``policy`` (the behaviour's by default) as the recipe's flat dataset [episodes · H],
    and the state index of every step [N]."""
    policy = mdp.behaviour if policy is None else policy
    rng = np.random.default_rng(seed)
    states, actions, nexts = [], [], []
    for _ in range(episodes):
        s = rng.choice(N_STATES, p=mdp.initial)
        for _ in range(HORIZON):
            a = rng.choice(N_ACTIONS, p=policy[s])
            s_next = rng.choice(N_STATES, p=mdp.transition[s, a])
            states.append(s), actions.append(a), nexts.append(s_next)
            s = s_next
    s, a, s_next = (torch.as_tensor(np.array(x), dtype=torch.int64) for x in (states, actions, nexts))
    n = s.shape[0]
    step = torch.arange(HORIZON).repeat(episodes)
    reward = torch.as_tensor(mdp.reward, dtype=torch.float32)[s, a][:, None]
    last = (step == HORIZON - 1)[:, None]
    returns = reward.reshape(episodes, HORIZON).flip(-1).cumsum(-1).flip(-1).reshape(n, 1)
    data = TensorDict({
        **observation(s, HORIZON - step, mdp.target),
        keys.ACTION: a, keys.STEP: step, keys.EPISODE: torch.arange(episodes).repeat_interleave(HORIZON),
        keys.MC_RETURN: returns,
        keys.NEXT: TensorDict({
            **observation(s_next, HORIZON - step - 1, mdp.target), keys.REWARD: reward,
            keys.DONE: last, keys.TRUNCATED: last, keys.TERMINATED: torch.zeros(n, 1, dtype=torch.bool),
        }, batch_size=[n]),
    }, batch_size=[n])
    return data, s
