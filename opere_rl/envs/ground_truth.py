"""Ground-truth state values of ExplorationEnv by Monte-Carlo rollouts from saved snapshots.

:func:`ground_truth_values` estimates V^π(s) = E[Σ_k γ^k r_k] for each snapshot
``s`` (from :meth:`ExplorationEnv.get_state`) by rolling ``policy`` out from it;
:func:`expert_choice` estimates, at one decision state, the value of taking each
candidate and following ``policy`` after it, and picks the best.

Rollout ``j`` of state ``i`` samples its actions with a numpy Generator seeded
by ``(seed, i, j)``, and the simulator is deterministic given a snapshot, so the
numbers depend on neither the number of processes nor the order rollouts run
in. Rollouts are spread over worker processes (:mod:`opere_rl.envs.workers`:
call it under ``if __name__ == "__main__":`` with ``processes > 1``); each
worker gets a pickled copy of the env (cheaper than rebuilding it: the world
comes with it) and of the policy, and runs torch on one thread.
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.policies import CandidatePolicy
from opere_rl.envs.workers import map_tasks

#: Tasks per worker process to aim for, so that workers finish together.
TASKS_PER_PROCESS = 4


@dataclass(frozen=True)
class GroundTruth:
    """Monte-Carlo values of N states: ``mean`` and ``stderr`` float64 [N] (stderr =
    sample std / √n, 0 for one rollout), ``returns`` float64 [N, n_rollouts]."""

    mean: np.ndarray
    stderr: np.ndarray
    returns: np.ndarray


@dataclass(frozen=True)
class ExpertChoice:
    """The best candidate at a decision state: ``action``, its ``margin`` over the
    runner-up (+inf where it is the only valid one), and every candidate's
    ``values`` and ``stderr`` float64 [K] (-inf and 0 for invalid candidates)."""

    action: int
    margin: float
    values: np.ndarray
    stderr: np.ndarray


@dataclass(frozen=True)
class _Task:
    """Rollouts ``rollouts`` of state ``index`` from ``snapshot``."""

    index: int
    snapshot: dict[str, Any]
    rollouts: tuple[int, ...]


class _Roller:
    """Runs rollouts of one policy in its own copy of the env."""

    def __init__(self, env_bytes: bytes, policy_bytes: bytes, gamma: float, max_steps: int | None, seed: int):
        self.env: ExplorationEnv = pickle.loads(env_bytes)
        self.env.images = False  # the policies read candidates only: the same returns without drawing images
        self.policy: CandidatePolicy = pickle.loads(policy_bytes)
        self.gamma, self.max_steps, self.seed = gamma, max_steps, seed

    def run(self, task: _Task) -> tuple[int, tuple[int, ...], list[float]]:
        """(state index, rollout indices, their discounted returns)."""
        returns = [self.rollout(task.snapshot, np.random.default_rng([self.seed, task.index, j])) for j in task.rollouts]
        return task.index, task.rollouts, returns

    def rollout(self, snapshot: dict[str, Any], rng: np.random.Generator) -> float:
        """Σ γ^k r_k of one rollout from ``snapshot`` until the episode ends or ``max_steps`` steps."""
        observation = self.env.set_state(snapshot)
        if _ended(self.env, snapshot, observation):
            return 0.0
        total, discount, steps = 0.0, 1.0, 0
        while self.max_steps is None or steps < self.max_steps:
            observation, reward, terminated, truncated, _ = self.env.step(self.policy(observation, rng))
            total += discount * reward
            discount *= self.gamma
            steps += 1
            if terminated or truncated:
                break
        return total


def _ended(env: ExplorationEnv, snapshot: dict[str, Any], observation: dict[str, np.ndarray]) -> bool:
    """Whether the episode is over at a snapshot: no valid candidate, or the step limit reached."""
    return not observation[keys.CANDIDATE_MASK].any() or snapshot["step"] >= env.max_steps


def _tasks(states: Sequence[dict[str, Any]], n_rollouts: int, processes: int) -> list[_Task]:
    """Each state's rollouts in pieces, about :data:`TASKS_PER_PROCESS` tasks per process in all."""
    pieces = max(1, min(n_rollouts, math.ceil(TASKS_PER_PROCESS * processes / max(len(states), 1))))
    size = math.ceil(n_rollouts / pieces)
    return [
        _Task(i, state, tuple(range(start, min(start + size, n_rollouts))))
        for i, state in enumerate(states)
        for start in range(0, n_rollouts, size)
    ]


def ground_truth_values(
    env: ExplorationEnv,
    states: Sequence[dict[str, Any]],
    policy: CandidatePolicy,
    n_rollouts: int,
    gamma: float,
    *,
    processes: int = 1,
    seed: int = 0,
    max_steps: int | None = None,
    progress: bool = True,
) -> GroundTruth:
    """Monte-Carlo values of ``policy`` from each snapshot in ``states``.

    Each of ``n_rollouts`` rollouts per state restores the snapshot and follows
    ``policy`` (sampled with a Generator seeded by ``(seed, state index,
    rollout index)``) until the episode terminates or truncates, or for at most
    ``max_steps`` steps; its return is Σ_k γ^k r_k. A snapshot at which the
    episode has ended has return 0. ``env`` itself is left untouched.

    Args:
        env: the environment the snapshots come from.
        states: snapshots from ``env.get_state()``.
        policy: a picklable :mod:`opere_rl.envs.policies` policy.
        n_rollouts: rollouts per state (≥ 1).
        gamma: the discount, in [0, 1].
        processes: worker processes (1: run here).
        seed: the rollouts' base seed.
        max_steps: a cap on each rollout's steps, or None.
        progress: show a progress bar over rollouts.
    """
    if n_rollouts < 1 or processes < 1:
        raise ValueError(f"n_rollouts and processes must be >= 1, got {n_rollouts} and {processes}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    returns = np.zeros((len(states), n_rollouts), dtype=np.float64)
    tasks = _tasks(states, n_rollouts, processes)
    roller_args = (pickle.dumps(env), pickle.dumps(policy), float(gamma), max_steps, int(seed))
    with tqdm(total=returns.size, desc="ground-truth rollouts", unit="rollout", disable=not progress) as bar:
        for index, rollouts, values in map_tasks(_Roller, roller_args, tasks, min(processes, len(tasks)) if tasks else 1, ordered=False):
            returns[index, list(rollouts)] = values
            bar.update(len(rollouts))
    return _summarise(returns)


def _summarise(returns: np.ndarray) -> GroundTruth:
    n = returns.shape[1]
    stderr = returns.std(axis=1, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(len(returns))
    return GroundTruth(returns.mean(axis=1), stderr, returns)


def expert_choice(
    env: ExplorationEnv, state: dict[str, Any], policy: CandidatePolicy, n_rollouts: int, gamma: float, **kw: Any
) -> ExpertChoice:
    """The best candidate at the decision state ``state`` (a snapshot) when ``policy`` acts after it.

    Each valid candidate k is taken once (the simulator is deterministic given
    a snapshot), then ``policy`` is rolled out from where it leads with
    :func:`ground_truth_values` (``kw``: its keyword arguments; the states are
    the continuing candidates in index order): value_k = r_0 + γ·V(s_1), 0
    after r_0 where the episode ended. Invalid candidates get -inf. ``env``'s
    current state is replaced by ``state``.
    """
    observation = env.set_state(state)
    if _ended(env, state, observation):
        raise ValueError("the state is not a decision state: the episode has ended there")
    mask = observation[keys.CANDIDATE_MASK]
    values, stderr = np.full(len(mask), -np.inf), np.zeros(len(mask))
    continuing: dict[int, dict[str, Any]] = {}
    for k in np.flatnonzero(mask):
        env.set_state(state)
        _, reward, terminated, truncated, _ = env.step(int(k))
        values[k] = reward
        if not (terminated or truncated):
            continuing[int(k)] = env.get_state()
    env.set_state(state)
    if continuing:
        rest = ground_truth_values(env, list(continuing.values()), policy, n_rollouts, gamma, **kw)
        ks = list(continuing)
        values[ks] += gamma * rest.mean
        stderr[ks] = gamma * rest.stderr
    return _choice(values, stderr)


def _choice(values: np.ndarray, stderr: np.ndarray) -> ExpertChoice:
    order = np.argsort(-values, kind="stable")
    best = int(order[0])
    runner_up = values[order[1]] if len(values) > 1 else -np.inf
    return ExpertChoice(best, float(values[best] - runner_up), values, stderr)
