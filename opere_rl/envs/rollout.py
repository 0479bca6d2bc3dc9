"""Running a policy in ExplorationEnv: one episode as a TensorDict trajectory and,
optionally, as a ROS 2 MCAP log (the same topics as a real robot, plus the
planner's decisions)."""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from tensordict import TensorDict

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.io.mcap import McapSensorWriter
from opere_rl.messages import Decision
from opere_rl.io.trajectories import Tick, episode_tensordict

#: A policy: observation → (action, behaviour probabilities float [K]).
Policy = Callable[[dict, np.random.Generator], tuple[int, np.ndarray]]


def candidate_policy(policy) -> Policy:
    """Adapt an :mod:`opere_rl.envs.policies` policy (``probs(obs)``) to :data:`Policy`:
    sample from its probabilities with the given generator."""

    def act(observation: dict, rng: np.random.Generator) -> tuple[int, np.ndarray]:
        probs = np.asarray(policy.probs(observation), dtype=np.float64)
        action = int(rng.choice(len(probs), p=probs / probs.sum()))
        return action, probs.astype(np.float32)

    return act


def run_episode(
    env: ExplorationEnv,
    policy: Policy,
    *,
    seed: int,
    episode: int = 0,
    writer: McapSensorWriter | None = None,
    time_offset_s: float = 0.0,
) -> TensorDict:
    """One episode from ``env.reset(seed=seed)`` until it terminates or truncates.

    The policy's generator is seeded from ``seed`` too, so the episode is a
    function of ``seed``. With ``writer``, every sensor message and decision
    goes to it (stamps shifted by ``time_offset_s``): reading that file back
    with :func:`opere_rl.io.read_trajectory` gives this same trajectory.

    Returns:
        the flat [T] trajectory in the key contract, with ``action``,
        ``action_log_prob`` and ``action_probs`` (the behaviour probabilities).
    """
    rng = np.random.default_rng([seed, 1])
    observation, _ = env.reset(seed=seed)
    _record(writer, env, time_offset_s)
    ticks: list[Tick] = []
    stamp = 0.0
    while True:
        action, probs = policy(observation, rng)
        decision = Decision(stamp + time_offset_s, observation[keys.CANDIDATES], observation[keys.CANDIDATE_MASK], action, probs)
        ticks.append(Tick(observation, decision))
        if writer is not None:
            writer.write(decision)
        observation, _, terminated, truncated, info = env.step(action)
        stamp = info["time_s"]
        _record(writer, env, time_offset_s)
        if terminated or truncated:
            end = "terminated" if terminated else "truncated"
            final = Decision(stamp + time_offset_s, observation[keys.CANDIDATES], observation[keys.CANDIDATE_MASK], -1, end=end)
            ticks.append(Tick(observation, final))
            if writer is not None:
                writer.write(final)
            return episode_tensordict(ticks, episode=episode, truncated=truncated, weights=env.reward_weights)


def _record(writer: McapSensorWriter | None, env: ExplorationEnv, offset: float) -> None:
    if writer is None:
        return
    from dataclasses import replace

    for message in env.messages:
        writer.write(replace(message, stamp=message.stamp + offset) if offset else message)


def replay_states(env: ExplorationEnv, seed: int, actions: torch.Tensor, steps: set[int]) -> dict[int, dict]:
    """Snapshots of an episode at ``steps``, replayed from ``env.reset(seed=seed)`` with its logged ``actions``."""
    env.reset(seed=seed)
    states = {}
    for t, action in enumerate(actions.tolist()):
        if t in steps:
            states[t] = env.get_state()
        if t >= max(steps):
            break
        env.step(int(action))
    return states
