"""Simulated episodes to disk: one ROS 2 MCAP log per episode, read back into an
offline dataset exactly as a real log is (``opere-rl simulate`` and the recipes)."""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

from tqdm.auto import tqdm

from opere_rl.data import build_dataset
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.policies import BehaviourPolicy, CandidatePolicy
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.errors import OpereError
from opere_rl.io.logs import iter_log_episodes
from opere_rl.io.mcap import McapSensorWriter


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


def simulate_dataset(
    env: ExplorationEnv,
    policy: CandidatePolicy,
    out: str | PathLike,
    *,
    episodes: int,
    seed: int = 0,
    gamma: float = 1.0,
    overwrite: bool = False,
    progress: bool = True,
) -> Simulation:
    """Run ``episodes`` episodes of ``policy`` in ``env`` and write ``out/logs/episode_NNNN.mcap`` and ``out/dataset``.

    Episode ``i`` starts from ``env.reset(seed=episode_seed(seed, i))``; a
    :class:`~opere_rl.envs.BehaviourPolicy` redraws its weights per episode
    (``policy.reset(i)``). The dataset is built from the logs (not from the
    rollouts), so it is what a user ingesting those logs gets. ``out`` appears
    whole or not at all.
    """
    out = Path(out).absolute()
    if out.exists() and not overwrite:
        raise OpereError("already exists (pass --overwrite to replace it)", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".simulating", dir=out.parent))
    try:
        (work / "logs").mkdir()
        names, returns = [], []
        with tqdm(range(episodes), desc=f"simulate {env.world.name}", unit="episode", disable=not progress, leave=False) as bar:
            for index in bar:
                if isinstance(policy, BehaviourPolicy):
                    policy.reset(index)  # the behaviour policy's weights change every episode
                name = f"episode_{index:04d}.mcap"
                with McapSensorWriter(work / "logs" / name) as writer:
                    episode = run_episode(env, candidate_policy(policy), seed=episode_seed(seed, index), episode=index, writer=writer)
                names.append(name)
                returns.append(float(episode["next", "reward"].sum()))
                bar.set_postfix_str(f"{episode.shape[0]} steps, return {returns[-1]:.1f}")
        options = env.trajectory_options
        read_back = (
            episode
            for index, name in enumerate(names)
            for episode in iter_log_episodes(
                work / "logs" / name, first_episode=index, camera_size=options.camera_size,
                reward_weights=options.reward_weights, mapping=options.mapping,
            )
        )
        buffer = build_dataset(read_back, work / "dataset", gamma=gamma)
        steps = len(buffer)
        del buffer
        if out.exists():
            shutil.rmtree(out)
        os.rename(work, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return Simulation(tuple(out / "logs" / n for n in names), out / "dataset", steps, tuple(returns))
