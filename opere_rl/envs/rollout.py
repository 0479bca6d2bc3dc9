"""Running a policy in ExplorationEnv: one episode as a TensorDict trajectory and,
optionally, as a ROS 2 MCAP log (the same topics as a real robot, plus the
planner's decisions)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.errors import OpereError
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


@dataclass(frozen=True)
class LiveStep:
    """One step of a live episode: ``tick`` at s (its observation and the policy's decision), the
    ``next_observation`` s', the end flags after it and ``stamp_s``, the env's clock at s' (seconds)."""

    tick: Tick
    next_observation: dict
    terminated: bool
    truncated: bool
    stamp_s: float


def live_steps(
    env: ExplorationEnv,
    policy: Policy,
    *,
    seed: int,
    writer: McapSensorWriter | None = None,
    time_offset_s: float = 0.0,
) -> Iterator[LiveStep]:
    """One episode from ``env.reset(seed=seed)`` until it terminates or truncates, each step yielded as
    soon as it happens. The policy's generator is seeded from ``seed`` too, so the episode is a function
    of ``seed``. With ``writer``, every sensor message and decision goes to it in time order (stamps
    shifted by ``time_offset_s``), the step's messages before it is yielded.

    Raises:
        OpereError: the first observation has no valid candidate (no action to take), naming the world.
    """
    rng = np.random.default_rng([seed, 1])
    observation, _ = env.reset(seed=seed)
    if not observation[keys.CANDIDATE_MASK].any():
        x, y = observation[keys.POSE][:2]
        raise OpereError(f"nothing to explore from the start ({x:.1f}, {y:.1f}) m: the first scan leaves no candidate "
                         "viewpoint (a start shut in a small closed space?)", env.world.name)
    _record(writer, env, time_offset_s)
    stamp = 0.0
    while True:
        action, probs = policy(observation, rng)
        decision = Decision(stamp + time_offset_s, observation[keys.CANDIDATES], observation[keys.CANDIDATE_MASK], action, probs)
        if writer is not None:
            writer.write(decision)
        next_observation, _, terminated, truncated, info = env.step(action)
        stamp = info["time_s"]
        _record(writer, env, time_offset_s)
        yield LiveStep(Tick(observation, decision), next_observation, bool(terminated), bool(truncated), stamp)
        if terminated or truncated:
            return
        observation = next_observation


def run_episode(
    env: ExplorationEnv,
    policy: Policy,
    *,
    seed: int,
    episode: int = 0,
    writer: McapSensorWriter | None = None,
    time_offset_s: float = 0.0,
) -> TensorDict:
    """One episode of :func:`live_steps`, whole.

    With ``writer``, every sensor message and decision goes to it (stamps
    shifted by ``time_offset_s``), and the episode's end as a last decision:
    reading that file back with :func:`opere_rl.io.read_trajectory` gives this
    same trajectory.

    Returns:
        the flat [T] trajectory in the key contract, with ``action``,
        ``action_log_prob`` and ``action_probs`` (the behaviour probabilities).
    """
    ticks: list[Tick] = []
    for step in live_steps(env, policy, seed=seed, writer=writer, time_offset_s=time_offset_s):
        ticks.append(step.tick)
    last = step.next_observation
    end = "terminated" if step.terminated else "truncated"
    final = Decision(step.stamp_s + time_offset_s, last[keys.CANDIDATES], last[keys.CANDIDATE_MASK], -1, end=end)
    ticks.append(Tick(last, final))
    if writer is not None:
        writer.write(final)
    return episode_tensordict(ticks, episode=episode, truncated=step.truncated, weights=env.reward_weights)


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
