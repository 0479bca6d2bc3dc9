"""The headroom of a state value over a time-only one: `python recipes/value_headroom.py [key=value ...]`.

A learned value is judged against the Monte-Carlo return G of each test
state, and with a fixed mission budget most of G is "how much time is left"
(the time-only baseline). Part of what is left, Var(G | s), is the noise of
the policy and no predictor of G from the state can remove it. The state is
the simulator's whole state: the rollouts restart in the same world, whose
unseen rooms and objects the robot has not observed, so the true value's
error is a floor for a predictor that knew the world; one from the robot's
observations has more noise to live with (``value_signal.py`` measures what
observations give). Per
environment, on ``worlds`` validation worlds: one target-policy episode each,
``rollouts`` further target-policy rollouts from every ``stride``-th state of
it (exactly restored snapshots), then :func:`opere_rl.metrics.return_headroom`:
the time-only predictor's error on a world it was not fitted on, the error of
the true value itself, the share of the former the latter removes, and how
much of V(s) − b(τ) is a per-world offset.

Writes ``results.json`` (the figures and every state's G, rollout returns, time left and world) and
``results.md`` to ``output_dir``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.data import time_left
from opere_rl.atomic import write_results
from opere_rl.envs import ExplorationEnv, TargetPolicy, ground_truth_values
from opere_rl.envs.rollout import candidate_policy, replay_states, run_episode
from opere_rl.envs.splits import check_env_names, world_seeds
from opere_rl.errors import OpereError, run_command
from opere_rl.metrics import Headroom, return_headroom
from opere_rl.rewards import mc_returns


def world_states(cfg: DictConfig, env_name: str, world_seed: int, bar: tqdm) -> dict[str, np.ndarray]:
    """One target-policy episode in world ``world_seed``; at every ``cfg.stride``-th step, its return G, the
    time left and ``cfg.rollouts`` rollout returns from the restored snapshot."""
    env = ExplorationEnv(env_name, world_seed=world_seed, **cfg.env)
    target = TargetPolicy()
    episode = run_episode(env, candidate_policy(target), seed=world_seed)
    returns = mc_returns(episode[keys.NEXT, keys.REWARD], episode[keys.NEXT, keys.DONE], cfg.gamma)[:, 0].numpy()
    steps = list(range(0, len(returns), cfg.stride))
    snapshots = replay_states(env, world_seed, episode[keys.ACTION], set(steps))
    truth = ground_truth_values(env, [snapshots[t] for t in steps], target, cfg.rollouts, cfg.gamma,
                                processes=cfg.processes, seed=world_seed, progress=False)
    bar.update(1)
    left = time_left(torch.tensor(steps), cfg.env.max_steps)[:, 0].numpy()
    return {"returns": returns[steps], "rollouts": truth.returns, "time_left": left}


def headroom_row(env_name: str, h: Headroom, states: int) -> str:
    return (f"| {env_name} | {states} | {h.var_return:.1f} | {h.time_only_mse:.1f} ({h.r2_time_only:.2f}) | "
            f"{h.noise_mse:.1f} ({h.r2_ceiling:.2f}) | {100 * h.explainable:.0f} % | {h.world_level:.1f} / {h.state_level:.1f} |")


def run(cfg: DictConfig) -> None:
    if cfg.rollouts < 2 or cfg.worlds < 2 or cfg.stride < 1 or cfg.processes < 1:
        raise OpereError(f"need rollouts >= 2, worlds >= 2, stride >= 1 and processes >= 1, got {cfg.rollouts}, "
                         f"{cfg.worlds}, {cfg.stride} and {cfg.processes}", "config")
    check_env_names(cfg.envs)
    out, t0 = Path(cfg.output_dir), time.perf_counter()
    seeds = world_seeds(cfg.seed, {"train": 0, "validation": cfg.worlds, "test": 0})["validation"]
    rows, results = [], {}
    with tqdm(total=len(cfg.envs) * len(seeds), desc="worlds", unit="world", disable=not cfg.progress) as bar:
        for env_name in cfg.envs:
            parts = [world_states(cfg, env_name, w, bar) for w in seeds]
            worlds = np.concatenate([np.full(len(p["returns"]), w) for p, w in zip(parts, seeds)])
            joined = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            h = return_headroom(joined["returns"], joined["rollouts"], joined["time_left"], worlds)
            rows.append(headroom_row(env_name, h, len(worlds)))
            results[env_name] = {**vars(h), "r2_time_only": h.r2_time_only, "r2_ceiling": h.r2_ceiling,
                                 "explainable": h.explainable, "states": len(worlds), "world_seeds": seeds,
                                 "per_state": {"world": worlds.tolist(), **{k: v.tolist() for k, v in joined.items()}}}
    text = "\n".join([
        f"# Headroom of a state value over time-only ({cfg.worlds} validation worlds × 1 target-policy episode, "
        f"a state every {cfg.stride} steps, {cfg.rollouts} rollouts each)",
        "",
        "| env | states | Var(G) | time-only MSE (R²) | true-value MSE (R² ceiling) | explainable | world / state level |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
    ])
    print(text)
    seconds = time.perf_counter() - t0
    write_results(out, {"config": OmegaConf.to_container(cfg, resolve=True), "headroom": results, "seconds": seconds}, text)
    print(f"done in {seconds:.0f} s; results in {out}")


@hydra.main(config_path=".", config_name="value_headroom", version_base=None)
def main(cfg: DictConfig) -> None:
    status = run_command("value_headroom", lambda: run(cfg))
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
