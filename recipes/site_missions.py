"""What more earlier missions at a site buy the value: `python recipes/site_missions.py [key=value ...]`.

The site protocol's default learns each site from 12 behaviour missions (the
paper: 10-15), and at that size Ours cannot be told from Time-only
(docs/report.md). This study asks whether the images' share of the return
grows with the missions: at each probe site (sites ``seed`` … ``seed +
num_seeds - 1``, by default 5 and 6, which no reported run uses), the
default's value (Ours without online adaptation: the same network, budget,
early stopping and seed as ``opere_mc_td.py``) and the image-free baselines
(Time-only, Coverage-only, Pose) are fitted on the first n of the site's
behaviour missions for each n in ``counts`` (nested: the first 12 are the
default's 12), the epoch chosen on the same validation missions, and all are
scored on the same target-policy test missions (seeds of their own, as in
the default). The configuration is ``opere_mc_td.yaml``'s, so every setting
but the counts is the default's.

Reported per environment and count: each predictor's test NRMSE (pooled over
a site's test missions, the mean over sites) and its gain over Time-only,
1 − MSE / MSE(Time-only), with 95 % bootstrap intervals over sites, then
their test missions (a verdict needs 2 sites). Also Ours' test gain after
each epoch it ran (``epoch_gains`` per site) and their best per site averaged
(``best_epoch_gain``): what an epoch chosen on the test missions themselves
would give, an upper bound on any better epoch choice and no result (no
choice reads the test; ``train.patience=null`` runs every epoch). Writes
``results.json``, ``results.md`` and ``figures/site_missions.png`` to
``output_dir``.
"""

from __future__ import annotations

import logging
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from opere_mc_td_utils import (
    RunFolder, budget, check_train_config, datasets, ensemble_predictions, fit_output_units, run_layout, stage_seed, train_mc,
)
from opere_rl import keys
from opere_rl.argtypes import is_integer
from opere_rl.atomic import write_results
from opere_rl.data import episodes_of
from opere_rl.envs import TargetPolicy
from opere_rl.envs.splits import check_env_names
from opere_rl.errors import OpereError, run_command
from opere_rl.metrics import MIN_SEEDS_FOR_A_VERDICT, bootstrap_interval, claim_verdict, gain_over_baseline as gain, nrmse
from opere_rl.modules import make_value_ensemble
from opere_rl.plotting import signal_figure
from opere_rl.predictors import COVERAGE_ONLY, POSE, TIME_ONLY, fit_baselines

#: The compared predictors, Ours first; gains are over Time-only.
PREDICTORS = ("Ours", COVERAGE_ONLY, POSE, TIME_ONLY)


def first_missions(data, n: int):
    """The first ``n`` episodes of the flat dataset ``data`` [N] (contiguous episodes, storage order)."""
    return torch.cat(episodes_of(data)[:n])


def site_data(cfg: DictConfig, env_name: str, seed: int, folder: Path) -> dict:
    """Site ``seed``'s missions, simulated as the default simulates them (:func:`opere_mc_td_utils.datasets` on
    :func:`~opere_mc_td_utils.run_layout` with ``max(counts)`` behaviour missions) into ``folder``:
    ``{"train", "validation", "test"}`` datasets with the time left, and the missions' ``"horizon"``."""
    config = OmegaConf.merge(cfg, {"site": {"behaviour_missions": max(cfg.counts)}, "progress": False})
    layout = run_layout(config, env_name, seed)
    return {**datasets(config, RunFolder(folder, env_name, seed), layout, TargetPolicy()), "horizon": layout.horizon}


def site_run(config: dict, env_name: str, seed: int) -> dict:
    """One site: for each n in ``counts``, Ours and the image-free baselines fitted on the first n behaviour
    missions; returns the test truth [T], episode ids [T], each (n, predictor)'s test predictions [T], Ours'
    validation curve per n (epoch 0: its time baseline alone) and the seconds spent."""
    cfg = OmegaConf.create(config)
    torch.set_num_threads(cfg.threads)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    started = time.perf_counter()
    sets = site_data(cfg, env_name, seed, Path(cfg.output_dir) / "runs" / env_name / f"seed_{seed}")
    test, m = sets["test"], cfg.model
    out = {"truth": test.get(keys.MC_RETURN)[:, 0].clone(), "episode": test.get(keys.EPISODE)[:].clone(),
           "predictions": {}, "curves": {}, "epoch_predictions": {}}
    data_seconds = time.perf_counter() - started
    seed_models = stage_seed(env_name, seed, "models")  # the default's: Ours' initialisation and batches
    for n in cfg.counts:
        train = first_missions(sets["train"], n)
        value = make_value_ensemble(m.members, horizon=sets["horizon"] if m.time_left else None, hidden=m.hidden,
                                    pretrained=m.pretrained, seed=seed_models)
        # Ours' test predictions after each epoch, from epoch 0 (train_mc's first step, then untrained: b(τ) alone
        # in the finite-horizon default), for the upper bound only: no choice reads them
        fit_output_units(value, train)
        after_epoch = [ensemble_predictions(value, test)["value"]]

        def record(epoch: int, losses: dict[str, float]) -> None:
            after_epoch.append(ensemble_predictions(value, test)["value"])

        out["curves"][n] = train_mc(value, train, budget(cfg.train), seed_models, record, f"Ours ({n} missions)",
                                    sets["validation"], cfg.train.patience)
        out["epoch_predictions"][n] = after_epoch
        baselines = fit_baselines(train, pose=True)
        out["predictions"][n] = {"Ours": ensemble_predictions(value, test)["value"],
                                 **{name: baselines[name].predict(test).float() for name in PREDICTORS[1:]}}
    out["seconds"] = {"data": round(data_seconds, 1), "all": round(time.perf_counter() - started, 1)}
    return out


def mission_errors(run: dict, n: int, name: str, predicted: torch.Tensor | None = None) -> list[tuple[float, float]]:
    """Per test mission of ``run``: (``name``'s summed squared error at count ``n``, or that of ``predicted`` [T]
    where given; Time-only's)."""
    episode, truth, predictions = run["episode"], run["truth"].double(), run["predictions"][n]
    predicted = predictions[name] if predicted is None else predicted
    squared = lambda values, rows: float(((values[rows].double() - truth[rows]) ** 2).sum())
    return [(squared(predicted, episode == e), squared(predictions[TIME_ONLY], episode == e)) for e in torch.unique(episode)]


def epoch_gains(run: dict, n: int) -> list[float]:
    """Ours' test gain over Time-only at count ``n`` after each epoch run, from epoch 0 (before training; in the
    finite-horizon default b(τ) alone, which at a site predicts what Time-only does: 0 up to rounding)."""
    return [gain(mission_errors(run, n, "Ours", predicted)) for predicted in run["epoch_predictions"][n]]


def summary(cfg: DictConfig, runs: list[dict]) -> dict:
    """Per count and predictor: test NRMSE (pooled over each site's test missions, the mean over sites), the
    gain over Time-only with its 95 % interval (sites, then missions) and its verdict; Ours' chosen epochs."""
    table = {}
    for n in cfg.counts:
        table[n] = {}
        for name in PREDICTORS:
            units = [mission_errors(run, n, name) for run in runs]
            gains = [g for g in map(gain, units) if g is not None]
            ci = bootstrap_interval(units, gain, seed=cfg.seed) if name != TIME_ONLY else None
            table[n][name] = {
                "nrmse": sum(nrmse(run["predictions"][n][name], run["truth"]) for run in runs) / len(runs),
                "gain": sum(gains) / len(gains) if gains and name != TIME_ONLY else None,
                "ci": ci,
                "verdict": claim_verdict(ci if len(runs) >= MIN_SEEDS_FOR_A_VERDICT else None, lower_is_better=False),
            }
        table[n]["Ours"]["epochs"] = [int(torch.tensor(run["curves"][n]).argmin()) for run in runs]
        table[n]["Ours"]["epoch_gains"] = [epoch_gains(run, n) for run in runs]
        table[n]["Ours"]["best_epoch_gain"] = sum(max(g) for g in table[n]["Ours"]["epoch_gains"]) / len(runs)
    return table


def markdown(cfg: DictConfig, results: dict[str, dict]) -> str:
    counts = list(cfg.counts)
    lines = [
        f"# What more earlier missions at a site buy ({cfg.num_seeds} probe sites per environment from site "
        f"{cfg.seed}; {cfg.site.validation_missions} validation and {cfg.site.test_missions} test missions each)",
        "",
        "Test NRMSE (mean over sites) and gain over Time-only, 1 − MSE / MSE(Time-only) [95 % bootstrap interval: "
        "sites, then their test missions] (verdict of \"lower error than Time-only\").",
        "",
        "| env | predictor | " + " | ".join(f"{n} missions" for n in counts) + " |",
        "|---|---|" + "---|" * len(counts),
    ]
    for env_name, table in results.items():
        for name in PREDICTORS:
            cells = []
            for n in counts:
                e = table[n][name]
                cell = f"{e['nrmse']:.3f}"
                if e["gain"] is not None:
                    interval = "" if e["ci"] is None else f" [{100 * e['ci'][0]:+.0f}, {100 * e['ci'][1]:+.0f}]"
                    cell += f", {100 * e['gain']:+.1f} %{interval} ({e['verdict']})"
                cells.append(cell)
            lines.append(f"| {env_name} | {name} | " + " | ".join(cells) + " |")
        lines.append(f"| {env_name} | Ours' epochs | " + " | ".join(str(table[n]["Ours"]["epochs"]) for n in counts) + " |")
        lines.append(f"| {env_name} | Ours at the test's best epoch (a bound, not a result) | "
                     + " | ".join(f"{100 * table[n]['Ours']['best_epoch_gain']:+.1f} %" for n in counts) + " |")
    return "\n".join(lines + [""])


def check_config(cfg: DictConfig) -> None:
    check_env_names(cfg.envs)
    counts = list(cfg.counts)
    if not counts or any(not is_integer(n) or n < 2 for n in counts) or counts != sorted(set(counts)):
        raise OpereError(f"counts must be increasing mission counts >= 2, got {counts}", "counts")
    site = cfg.site
    if not all(is_integer(n) and n >= 1 for n in (cfg.num_seeds, cfg.workers, cfg.threads, site.validation_missions, site.test_missions)):
        raise OpereError("num_seeds, workers, threads, site.validation_missions and site.test_missions must be integers >= 1", "config")
    check_train_config(cfg.train)


def run(cfg: DictConfig) -> None:
    check_config(cfg)
    out, started = Path(cfg.output_dir), time.perf_counter()
    jobs = [(env_name, cfg.seed + i) for env_name in cfg.envs for i in range(cfg.num_seeds)]
    config = OmegaConf.to_container(cfg, resolve=True)
    done = {}
    with ProcessPoolExecutor(min(cfg.workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(site_run, config, *job): job for job in jobs}
        for future in tqdm(as_completed(futures), total=len(jobs), desc="sites", unit="site", disable=not cfg.progress):
            done[futures[future]] = future.result()
    runs = {env_name: [done[env_name, cfg.seed + i] for i in range(cfg.num_seeds)] for env_name in cfg.envs}
    results = {env_name: summary(cfg, env_runs) for env_name, env_runs in runs.items()}
    if len(cfg.envs) > 1:
        results["all"] = summary(cfg, [run for env_runs in runs.values() for run in env_runs])
    text = markdown(cfg, results)
    gains = {env: {name: {n: table[n][name] for n in cfg.counts} for name in PREDICTORS[:-1]} for env, table in results.items()}
    signal_figure(gains, out / "figures" / "site_missions.png", {env: "behaviour missions at the site" for env in gains})
    seconds = time.perf_counter() - started
    write_results(out, {"config": config, "missions": results,
                        "seconds": {"all": round(seconds, 1),
                                    "runs": {f"{e}/{s}": done[e, s]["seconds"] for e, s in jobs}}}, text)
    print(text)
    print(f"done in {seconds:.0f} s; results in {out}")


@hydra.main(config_path=".", config_name="site_missions", version_base=None)
def main(cfg: DictConfig) -> None:
    status = run_command("site_missions", lambda: run(cfg))
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
