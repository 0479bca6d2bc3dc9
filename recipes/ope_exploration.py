"""Off-policy selection of exploration policies: `python recipes/ope_exploration.py [key=value ...]`.

Behaviour-policy episodes (:class:`~opere_rl.envs.BehaviourPolicy`, weights
drawn per episode) in the training worlds of ``env_name`` are the logged data.
A family of six candidate exploration policies (the frontier planner at the
target weights and three temperatures, at the behaviour's median weights,
camera-greedy weights, and the nearest-frontier planner) is ranked from that
data alone by every method of ``methods`` (:func:`opere_rl.ope.select`; FQE
and DICE on the candidate features), and each ranking is scored against the
policies' true values: ``truth_rollouts`` closed-loop rollouts of each
candidate from every logged episode's start state in the simulator.

Writes ``results.json`` (config, true values, every estimate and interval,
the selection metrics, the logged steps IS needs), ``results.md`` (the tables)
and ``figures/selection.png`` to ``output_dir``.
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
from opere_rl.argtypes import is_integer, is_number
from opere_rl.atomic import write_results
from opere_rl.envs import BehaviourPolicy, ExplorationEnv, FrontierPolicy, NearestFrontierPolicy, TargetPolicy, ground_truth_values
from opere_rl.envs.policies import TARGET_WEIGHTS, CandidatePolicy, FrontierWeights, as_tensordict_module
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.envs.simulate import episode_seed
from opere_rl.envs.splits import check_env_names, world_seeds
from opere_rl.errors import OpereError, run_command
from opere_rl.ope import METHODS, OPEKeys, estimate_rows, metric_rows, plot_selection, select
from opere_rl.ope.neural import NeuralTraining


def candidates() -> dict[str, CandidatePolicy]:
    """The six exploration policies to rank, by name."""
    return {
        "frontier (target, T 0.5)": TargetPolicy(),
        "frontier (target, T 0.25)": FrontierPolicy(TARGET_WEIGHTS, 0.25),
        "frontier (target, T 1)": FrontierPolicy(TARGET_WEIGHTS, 1.0),
        "frontier (behaviour median)": FrontierPolicy(FrontierWeights(), 1.0),
        "frontier (camera-greedy)": FrontierPolicy(FrontierWeights(frontier=0.1, unseen=2.0, distance=0.1, heading=0.1), 0.5),
        "nearest-frontier": NearestFrontierPolicy(),
    }


def logged_episodes(cfg: DictConfig, worlds: list[int], bar: tqdm) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """The behaviour episodes, flat [N] in the key contract (an episode id each), and their (world, reset seed)."""
    parts, starts = [], []
    for w in worlds:
        env = ExplorationEnv(cfg.env_name, world_seed=w, **cfg.env)
        for i in range(cfg.episodes_per_world):
            index = len(starts)
            behaviour = BehaviourPolicy(cfg.seed)
            behaviour.reset(index)
            seed = episode_seed(cfg.seed, index)
            parts.append(run_episode(env, candidate_policy(behaviour), seed=seed, episode=index))
            starts.append((w, seed))
            bar.update(1)
    return torch.cat(parts), starts


def true_values(cfg: DictConfig, policies: dict[str, CandidatePolicy], starts: list[tuple[int, int]], bar: tqdm) -> dict[str, float]:
    """Each policy's mean discounted return over ``truth_rollouts`` rollouts from every logged start state
    (one batch of rollouts per world and policy)."""
    seeds_by_world: dict[int, list[int]] = {}
    for world, seed in starts:
        seeds_by_world.setdefault(world, []).append(seed)
    totals = dict.fromkeys(policies, 0.0)
    for world, seeds in seeds_by_world.items():
        env = ExplorationEnv(cfg.env_name, world_seed=world, **cfg.env)
        snapshots = []
        for seed in seeds:
            env.reset(seed=seed)
            snapshots.append(env.get_state())
        for name, policy in policies.items():
            truth = ground_truth_values(env, snapshots, policy, cfg.truth_rollouts, cfg.gamma, processes=cfg.processes,
                                        seed=world, progress=False)
            totals[name] += float(truth.mean.sum()) / len(starts)
            bar.update(len(seeds))
    return totals


def check_config(cfg: DictConfig) -> None:
    check_env_names([cfg.env_name], "env_name")
    if not all(is_integer(n) and n >= 1 for n in (cfg.worlds, cfg.episodes_per_world, cfg.truth_rollouts, cfg.processes)):
        raise OpereError("worlds, episodes_per_world, truth_rollouts and processes must be integers >= 1", "config")
    unknown = sorted(set(cfg.methods) - set(METHODS))
    if unknown or not cfg.methods:
        raise OpereError(f"methods must be a non-empty list of {list(METHODS)}, got unknown {unknown}", "methods")
    if not is_number(cfg.gamma) or not 0.0 <= cfg.gamma <= 1.0:
        raise OpereError(f"gamma must be in [0, 1], got {cfg.gamma}", "gamma")


def run(cfg: DictConfig) -> None:
    check_config(cfg)
    torch.manual_seed(cfg.seed)
    out, t0 = Path(cfg.output_dir), time.perf_counter()
    worlds = world_seeds(cfg.seed, {"train": cfg.worlds, "validation": 0, "test": 0})["train"]
    policies = candidates()
    episodes = cfg.worlds * cfg.episodes_per_world
    with tqdm(total=episodes * (1 + len(policies)), desc="episodes and truth", unit="episode", disable=not cfg.progress) as bar:
        data, starts = logged_episodes(cfg, worlds, bar)
        truth = true_values(cfg, policies, starts, bar)
    simulated_s = time.perf_counter() - t0
    threshold = float(np.median(list(truth.values()))) if cfg.threshold is None else float(cfg.threshold)
    modules = {name: as_tensordict_module(policy) for name, policy in policies.items()}
    selection = select(
        data, modules, methods=list(cfg.methods), gamma=cfg.gamma, true_values=truth, k=cfg.k, threshold=threshold,
        n_bootstrap=cfg.n_bootstrap, confidence=cfg.confidence, seed=cfg.seed, keys=OPEKeys(observation=keys.CANDIDATES),
        neural=NeuralTraining(steps=cfg.neural.steps, batch_size=cfg.neural.batch_size, hidden=cfg.neural.hidden),
    )
    figure = plot_selection(selection, out / "figures" / "selection.png")
    header = [
        f"# Off-policy selection on {cfg.env_name} ({episodes} behaviour episodes in {cfg.worlds} worlds, {len(data)} steps; "
        f"gamma {cfg.gamma}; truth: {cfg.truth_rollouts} closed-loop rollouts from each logged start)",
        "",
        f"- selection threshold (Type I/II): {threshold:.3f}",
        "",
        "## Estimates [95% bootstrap interval] against the closed-loop value",
        "",
    ]
    text = "\n".join([*header, *estimate_rows(selection, "closed loop (truth)"), "", "## Selection metrics [bootstrap interval]", "",
                      *metric_rows(selection), ""])
    print(text)
    seconds = time.perf_counter() - t0
    results = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "true_values": truth,
        "starts": [{"world": w, "reset_seed": seed} for w, seed in starts],
        "threshold": threshold,
        "estimates": {m: {n: {k: getattr(r, k) for k in ("value", "stderr", "ci_low", "ci_high")} for n, r in per.items()}
                      for m, per in selection.estimates.items()},
        "ranking": selection.ranking,
        "metrics": {m: {k: vars(v) for k, v in per.items()} for m, per in selection.metrics.items()},
        "logged": logged_columns(data, modules),
        "figure": str(figure),
        "seconds": {"simulation": simulated_s, "all": seconds},
    }
    write_results(out, results, text)
    print(f"done in {seconds:.0f} s (simulation {simulated_s:.0f} s); results in {out}")


def logged_columns(data, modules) -> dict[str, list]:
    """Per logged step: episode, reward, behaviour log-probability, and each policy's probability of the logged action."""
    action = data.get(keys.ACTION)
    chosen = {name: module(data.select(keys.CANDIDATES, keys.CANDIDATE_MASK).clone()).get(keys.TARGET_ACTION_PROBS)
              .gather(-1, action[:, None])[:, 0].tolist() for name, module in modules.items()}
    return {"episode": data.get(keys.EPISODE).tolist(), "reward": data.get((keys.NEXT, keys.REWARD))[:, 0].tolist(),
            "action_log_prob": data.get(keys.ACTION_LOG_PROB).tolist(), "target_prob_of_action": chosen}


@hydra.main(config_path=".", config_name="ope_exploration", version_base=None)
def main(cfg: DictConfig) -> None:
    status = run_command("ope_exploration", lambda: run(cfg))
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
