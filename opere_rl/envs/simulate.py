"""Simulated episodes: to disk, one ROS 2 MCAP log per episode read back into an offline dataset exactly as
a real log is (:func:`simulate_dataset`: ``opere-rl simulate`` and the recipes); or in memory, each in a
procedural world of its own (:func:`simulate_in_worlds`: many worlds, cheaply)."""

from __future__ import annotations

import pickle
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.atomic import atomic_folder
from opere_rl.data import build_dataset
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.policies import BehaviourPolicy, CandidatePolicy
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.envs.workers import map_tasks
from opere_rl.io.logs import iter_log_episodes
from opere_rl.io.mcap import McapSensorWriter
from opere_rl.rewards import mc_returns


def episode_seed(seed: int, index: int) -> int:
    """The ``env.reset`` seed of episode ``index`` of a run seeded ``seed`` (replaying it needs only this and its actions)."""
    return seed * 1_000_003 + index


@dataclass(frozen=True)
class Simulation:
    """What :func:`simulate_dataset` wrote: ``logs`` (one MCAP per episode), ``dataset`` (the memmap dataset)."""

    logs: tuple[Path, ...]
    dataset: Path
    steps: int
    returns: tuple[float, ...]


class _EpisodeSimulator:
    """Runs episode ``i`` of a simulation (and reads its log back) in its own copy of the env and policy."""

    def __init__(self, env_bytes: bytes, policy_bytes: bytes, seed: int, logs: Path):
        self.env: ExplorationEnv = pickle.loads(env_bytes)
        self.policy: CandidatePolicy = pickle.loads(policy_bytes)
        self.seed, self.logs = seed, logs

    def run(self, index: int) -> tuple[str, float, list[TensorDictBase]]:
        """Episode ``index`` to ``logs/episode_NNNN.mcap``: (file name, return, its episodes read back from the file)."""
        if isinstance(self.policy, BehaviourPolicy):
            self.policy.reset(index)  # the behaviour policy's weights change every episode
        name = f"episode_{index:04d}.mcap"
        with McapSensorWriter(self.logs / name) as writer:
            episode = run_episode(self.env, candidate_policy(self.policy), seed=episode_seed(self.seed, index), episode=index, writer=writer)
        options = self.env.trajectory_options
        read_back = list(
            iter_log_episodes(
                self.logs / name, first_episode=index, camera_size=options.camera_size,
                reward_weights=options.reward_weights, mapping=options.mapping,
            )
        )
        return name, float(episode["next", "reward"].sum()), read_back


def simulate_dataset(
    env: ExplorationEnv,
    policy: CandidatePolicy,
    out: str | PathLike,
    *,
    episodes: int,
    seed: int = 0,
    gamma: float = 1.0,
    overwrite: bool = False,
    processes: int = 1,
    progress: bool = True,
) -> Simulation:
    """Run ``episodes`` episodes of ``policy`` in ``env`` and write ``out/logs/episode_NNNN.mcap`` and ``out/dataset``.

    Episode ``i`` starts from ``env.reset(seed=episode_seed(seed, i))``; a
    :class:`~opere_rl.envs.BehaviourPolicy` redraws its weights per episode
    (``policy.reset(i)``). The dataset is built from the logs (not from the
    rollouts), so it is what a user ingesting those logs gets. Each episode is
    a function of ``seed`` and its index alone, so ``processes`` > 1 (a pool of
    workers, each simulating an episode, then reading its log back; see
    :mod:`opere_rl.envs.workers`) writes the same files and dataset as one
    process. ``env`` and ``policy`` are copied (pickled), never stepped. ``out``
    appears whole or not at all.
    """
    if episodes < 1 or processes < 1:
        raise ValueError(f"episodes and processes must be >= 1, got {episodes} and {processes}")
    out = Path(out).absolute()
    names, returns = [], []
    with atomic_folder(out, overwrite=overwrite, suffix=".simulating") as work:
        (work / "logs").mkdir()
        args = (pickle.dumps(env), pickle.dumps(policy), int(seed), work / "logs")

        def read_back() -> Iterator[TensorDictBase]:
            with tqdm(total=episodes, desc=f"simulate {env.world.name}", unit="episode", disable=not progress, leave=False) as bar:
                for name, value, episode_parts in map_tasks(_EpisodeSimulator, args, range(episodes), min(processes, episodes), ordered=True):
                    names.append(name)
                    returns.append(value)
                    bar.update()
                    bar.set_postfix_str(f"{sum(len(e) for e in episode_parts)} steps, return {value:.1f}")
                    yield from episode_parts

        buffer = build_dataset(read_back(), work / "dataset", gamma=gamma)
        steps = len(buffer)
        del buffer
    return Simulation(tuple(out / "logs" / n for n in names), out / "dataset", steps, tuple(returns))


@dataclass(frozen=True)
class WorldEpisode:
    """One episode of :func:`simulate_in_worlds`: ``policy`` (reset for a behaviour policy, its weights drawn)
    in procedural world ``world_seed`` from ``env.reset(seed=seed)``."""

    world_seed: int
    policy: CandidatePolicy
    seed: int


@dataclass(frozen=True)
class _WorldEpisodeRunner:
    """Runs ``(index, WorldEpisode)`` tasks in a fresh env of each task's world."""

    env_name: str
    env_kwargs: dict = field(default_factory=dict)
    gamma: float = 1.0
    keep: tuple = ()

    def run(self, task: tuple[int, WorldEpisode]) -> TensorDict:
        index, episode = task
        env = ExplorationEnv(self.env_name, world_seed=episode.world_seed, **self.env_kwargs)
        trajectory = run_episode(env, candidate_policy(episode.policy), seed=episode.seed, episode=index)
        trajectory.set(keys.MC_RETURN, mc_returns(trajectory.get((keys.NEXT, keys.REWARD)), trajectory.get((keys.NEXT, keys.DONE)), self.gamma))
        return trajectory.select(*self.keep) if self.keep else trajectory


def simulate_in_worlds(
    env_name: str,
    episodes: Sequence[WorldEpisode],
    *,
    env_kwargs: dict | None = None,
    gamma: float = 1.0,
    keep: Sequence[NestedKey] = (),
    processes: int = 1,
    progress: bool = True,
) -> list[TensorDict]:
    """Episode i of ``episodes``, each in its own ``ExplorationEnv(env_name, world_seed=..., **env_kwargs)``,
    as a flat [T] trajectory in the key contract with ``episode`` = i and ``mc_return`` (discount ``gamma``);
    only the ``keep`` keys where given. Nothing is written: the cheap way to many worlds (no MCAP round trip,
    so not what a log reader gives: :func:`simulate_dataset` is). Each episode is a function of its task
    alone, so ``processes`` > 1 (:mod:`opere_rl.envs.workers`) gives the same trajectories, in order."""
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    runner = (env_name, dict(env_kwargs or {}), float(gamma), tuple(keep))
    tasks = list(enumerate(episodes))
    with tqdm(total=len(tasks), desc=f"simulate {env_name} worlds", unit="episode", disable=not progress, leave=False) as bar:
        out = []
        for trajectory in map_tasks(_WorldEpisodeRunner, runner, tasks, min(processes, max(len(tasks), 1)), ordered=True):
            out.append(trajectory)
            bar.update()
    return out
