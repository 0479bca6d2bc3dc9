"""Transition streams for :class:`~opere_rl.online.OnlineTDAdapter`: a TensorDict
trajectory, a robot log (MCAP or CARMEN) or a live :class:`~opere_rl.envs.ExplorationEnv`,
each as an iterator of single transitions (TensorDicts of shape [1], the key contract)."""

from __future__ import annotations

from os import PathLike
from typing import Iterator

import torch
from tensordict import TensorDict, TensorDictBase

from opere_rl import keys
from opere_rl.envs.rollout import live_steps
from opere_rl.io.trajectories import Tick, episode_tensordict


def trajectory_transitions(trajectory: TensorDictBase) -> Iterator[TensorDictBase]:
    """The rows of a flat [T] trajectory, one [1] transition at a time, in order."""
    for index in range(trajectory.shape[0]):
        yield trajectory[index : index + 1]


def log_transitions(path: str | PathLike, topics=None, **options) -> Iterator[TensorDictBase]:
    """The transitions of a log, read episode by episode (memory bounded by an episode).

    ``topics`` and ``options`` are those of :func:`opere_rl.io.iter_log_episodes`.
    """
    from opere_rl.io.logs import iter_log_episodes

    for episode in iter_log_episodes(path, topics, **options):
        yield from trajectory_transitions(episode)


def env_transitions(env, policy, *, seed: int, episode: int = 0) -> Iterator[TensorDictBase]:
    """A live episode of ``env`` (an ExplorationEnv) under ``policy`` (see
    :data:`opere_rl.envs.rollout.Policy`), yielded one transition as soon as it happens
    (:func:`opere_rl.envs.rollout.live_steps`).

    The transitions equal the rows of :func:`opere_rl.envs.rollout.run_episode`
    with the same ``seed``.
    """
    for index, step in enumerate(live_steps(env, policy, seed=seed)):
        transition = episode_tensordict(
            [step.tick, Tick(step.next_observation, None)], episode=episode, truncated=step.truncated, weights=env.reward_weights,
        )
        transition[keys.STEP] = torch.tensor([index])
        transition[keys.NEXT, keys.DONE] = torch.tensor([[step.terminated or step.truncated]])
        transition[keys.NEXT, keys.TERMINATED] = torch.tensor([[step.terminated]])
        transition[keys.NEXT, keys.TRUNCATED] = torch.tensor([[step.truncated]])
        yield transition


def stacked(transitions: Iterator[TensorDictBase]) -> TensorDict:
    """All transitions of a stream as one flat trajectory."""
    return torch.cat(list(transitions))
