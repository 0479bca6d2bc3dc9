"""OPE and off-policy selection on a standard environment: `python recipes/ope_gym.py [key=value ...]`.

Collects behaviour data from a gymnasium toy-text environment with a known
transition table (default FrozenLake 4x4, slippery) through a TorchRL
collector over 4 environments, exactly as collected (episodes interleaved,
the last ones still running). Computes the exact value of each candidate
target policy by dynamic programming on the environment's own table
(``env.unwrapped.P``, over its time limit), estimates every policy with every
method (:func:`opere_rl.ope.select`), and scores each method's ranking
(Spearman, regret@k, nMSE, Type I/II errors, bootstrap intervals).

Writes ``results.json`` (config, exact values, every estimate and interval,
the selection metrics), ``results.md`` (the tables) and
``figures/selection.png`` (estimate ± interval against the truth per policy
and method) to ``output_dir``.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))

import ope_gym_utils as U  # noqa: E402

from opere_rl.atomic import write_results  # noqa: E402
from opere_rl.ope import estimate_rows, metric_rows, plot_selection, select  # noqa: E402


@hydra.main(config_path=".", config_name="ope_gym", version_base=None)
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.output_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    P, initial, horizon = U.table(cfg.env)
    n_states, n_actions = len(P), len(P[0])
    behaviour, targets = U.policy_family(U.optimal_q(P, n_states, n_actions, cfg.gamma), cfg)
    truth = {name: U.exact_value(P, initial, probs, cfg.gamma, horizon) for name, probs in targets.items()}
    threshold = float(np.median(list(truth.values()))) if cfg.threshold is None else float(cfg.threshold)

    data = U.collect(cfg.env, torch.tensor(behaviour), cfg)
    collected_s = time.perf_counter() - t0
    policies = {name: U.make_actor(torch.tensor(probs)) for name, probs in targets.items()}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        selection = select(
            data, policies, methods=list(cfg.methods), gamma=cfg.gamma, true_values=truth, k=cfg.k, threshold=threshold,
            tabular=True, n_bootstrap=cfg.n_bootstrap, confidence=cfg.confidence, seed=cfg.seed,
        )
    dropped = sorted({str(w.message) for w in caught if "left out" in str(w.message)})
    plot_selection(selection, out / "figures" / "selection.png")

    n_episodes = next(iter(next(iter(selection.estimates.values())).values())).n_episodes
    header = [
        f"# OPE on {cfg.env.name} ({cfg.frames} behaviour steps from {cfg.num_envs} envs, {n_episodes} complete episodes; "
        f"gamma {cfg.gamma}, time limit {horizon})",
        "",
        *(f"- {d}" for d in dropped),
        f"- selection threshold (Type I/II): {threshold:.3f}",
        "",
        "## Estimates [95% bootstrap interval] against the exact value",
        "",
    ]
    text = "\n".join([*header, *estimate_rows(selection, "exact (DP)"), "", "## Selection metrics [bootstrap interval]", "", *metric_rows(selection), ""])
    print(text)
    seconds = time.perf_counter() - t0
    print(f"done in {seconds:.0f} s (collection {collected_s:.0f} s); results in {out}")
    results = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "exact_values": truth,
        "threshold": threshold,
        "n_episodes": n_episodes,
        "left_out": dropped,
        "estimates": {m: {n: {k: getattr(r, k) for k in ("value", "stderr", "ci_low", "ci_high")} for n, r in per.items()} for m, per in selection.estimates.items()},
        "ranking": selection.ranking,
        "metrics": {m: {k: vars(v) for k, v in per.items()} for m, per in selection.metrics.items()},
        "seconds": seconds,
    }
    write_results(out, results, text)


if __name__ == "__main__":
    main()
