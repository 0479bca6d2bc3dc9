"""Factories and exact values for ``recipes/ope_gym.py``: env, tabular policies, collector, dynamic programming.

The environment is a gymnasium toy-text env with a known transition table
(``env.unwrapped.P[s][a] = [(prob, next_state, reward, terminated), ...]``;
FrozenLake, CliffWalking, Taxi), wrapped by TorchRL (one-hot observations and
actions). Policies are tables π(a|s) as TorchRL ``ProbabilisticActor``s.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, SerialEnv
from torchrl.modules import OneHotCategorical, ProbabilisticActor


class TableLogits(nn.Module):
    """Logits [..., K] of a tabular policy from one-hot observations [..., S]: the row of the observed state."""

    def __init__(self, probs: torch.Tensor):
        super().__init__()
        self.register_buffer("logits", probs.clamp_min(1e-12).log())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.to(self.logits.dtype) @ self.logits


def table(env_cfg) -> tuple[list, np.ndarray, int]:
    """The env's own transition table ``P``, its initial-state distribution [S] and its time limit (steps)."""
    env = gym.make(env_cfg.name, **env_cfg.kwargs)
    limit = env.spec.max_episode_steps or env_cfg.max_steps
    base = env.unwrapped
    return base.P, np.asarray(base.initial_state_distrib, dtype=float), int(limit)


def make_env(env_cfg, num_envs: int, seed: int) -> SerialEnv:
    """``num_envs`` copies of the gymnasium env in a TorchRL ``SerialEnv`` (seeded)."""
    kwargs = dict(env_cfg.kwargs)
    limit = env_cfg.max_steps

    def one() -> GymEnv:
        return GymEnv(env_cfg.name, max_episode_steps=limit, **kwargs) if limit else GymEnv(env_cfg.name, **kwargs)

    env = SerialEnv(num_envs, one)
    env.set_seed(seed)
    return env


def make_actor(probs: torch.Tensor, spec=None) -> ProbabilisticActor:
    """The tabular policy ``probs`` [S, K] as a ``ProbabilisticActor`` (writes ``logits``, ``action``, ``action_log_prob``)."""
    module = TensorDictModule(TableLogits(probs.float()), in_keys=["observation"], out_keys=["logits"])
    return ProbabilisticActor(module, in_keys=["logits"], distribution_class=OneHotCategorical, return_log_prob=True, spec=spec)


def make_collector(env: SerialEnv, policy: ProbabilisticActor, frames: int, frames_per_batch: int) -> Collector:
    return Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=frames, auto_register_policy_transforms=False)


def collect(env_cfg, behaviour: torch.Tensor, cfg) -> "torch.Tensor":
    """Behaviour data from a multi-env collector: its batches joined along time, [num_envs, T], as collected."""
    env = make_env(env_cfg, cfg.num_envs, cfg.seed)
    collector = make_collector(env, make_actor(behaviour, env.action_spec), cfg.frames, cfg.frames_per_batch)
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    return torch.cat(batches, dim=1)


def optimal_q(P, n_states: int, n_actions: int, gamma: float, iterations: int = 1000) -> np.ndarray:
    """Q* [S, K] of the discounted infinite-horizon MDP by value iteration."""
    q = np.zeros((n_states, n_actions))
    for _ in range(iterations):
        v = q.max(1)
        q = np.array([[sum(p * (r + gamma * (not done) * v[s2]) for p, s2, r, done in P[s][a]) for a in range(n_actions)] for s in range(n_states)])
    return q


def exact_value(P, initial: np.ndarray, policy: np.ndarray, gamma: float, horizon: int) -> float:
    """E_π[Σ_{t<H} γ^t r_t] from the initial distribution, by backward induction over the H steps of the time limit."""
    n_states, n_actions = policy.shape
    expected_reward = np.zeros((n_states, n_actions))
    transition = np.zeros((n_states, n_actions, n_states))  # to non-terminal continuation
    for s in range(n_states):
        for a in range(n_actions):
            for p, s2, r, done in P[s][a]:
                expected_reward[s, a] += p * r
                if not done:
                    transition[s, a, s2] += p
    v = np.zeros(n_states)
    for _ in range(horizon):
        q = expected_reward + gamma * transition @ v
        v = (policy * q).sum(1)
    return float(initial @ v)


def policy_family(q: np.ndarray, cfg) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The behaviour policy and the named target policies: mixtures α·greedy(Q*) + (1-α)·uniform."""
    n_states, n_actions = q.shape
    greedy = np.eye(n_actions)[q.argmax(1)]
    uniform = np.full((n_states, n_actions), 1.0 / n_actions)

    def mix(alpha: float) -> np.ndarray:
        return alpha * greedy + (1.0 - alpha) * uniform

    return mix(cfg.behaviour_greedy), {f"greedy {a:.2f}": mix(a) for a in cfg.target_greedy}
