"""The OPERE recipe's report: the paper's four tables from the runs' raw results, the figures,
and results.json / results.md (written atomically)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from opere_rl.metrics import nrmse, r2_score
from opere_rl.plotting import ValueTrace, coverage_figure, value_figure

METHODS = ("IS", "FQE", "DICE", "Ours")
PLANNERS = ("Frontier", "IS", "FQE", "DICE", "Ours")
ABLATIONS = {"w/o TD": "w/o TD", "w/ TD": "Ours", "single network": "single network"}  # table-4 row -> prediction key

Stat = list  # [mean, std] over seeds (None where no seed has a value)


def mean_std(values: list[float | None]) -> Stat:
    """[mean, std] over seeds (sample std; 0 for one seed), rounded; seeds without a value are left out."""
    present = [v for v in values if v is not None and math.isfinite(v)]
    if not present:
        return [None, None]
    std = float(np.std(present, ddof=1)) if len(present) > 1 else 0.0
    return [round(float(np.mean(present)), 6), round(std, 6)]


def fit_scores(prediction: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
    return {"nrmse": nrmse(prediction, truth), "r2": r2_score(prediction, truth)}


def regret(run: dict, planner: str) -> float | None:
    """Wrong picks / decisions of one run (None without decision points)."""
    expert = run["regret"]["expert"]
    if not expert:
        return None
    picks = run["regret"]["picks"][planner]
    return float(np.mean([p != e for p, e in zip(picks, expert)]))


def _fit_table(runs: list[dict], rows: dict[str, str], truth_of) -> dict[str, dict[str, Stat]]:
    table = {}
    for row, key in rows.items():
        scores = [fit_scores(*truth_of(run, key)) for run in runs]
        table[row] = {m: mean_std([s[m] for s in scores]) for m in ("nrmse", "r2")}
    return table


def _episode_truth(run: dict, key: str) -> tuple[torch.Tensor, torch.Tensor]:
    p = run["predictions"]
    return p[key], p["truth"]


def _rollout_truth(run: dict, key: str) -> tuple[torch.Tensor, torch.Tensor]:
    steps = torch.tensor(run["rollout_truth"]["steps"], dtype=torch.long)
    return run["predictions"][key][steps], torch.tensor(run["rollout_truth"]["values"])


def aggregate(raw: dict[str, list[dict]], cfg) -> dict[str, Any]:
    """The four tables (``[mean, std]`` over seeds) from each environment's runs."""
    results: dict[str, Any] = {"table1": {}, "table2": {}, "table3": {}, "table4": {}}
    for env, runs in raw.items():
        results["table1"][env] = _fit_table(runs, {m: m for m in METHODS}, _episode_truth)
        results["table2"][env] = {p: mean_std([regret(r, p) for r in runs]) for p in PLANNERS}
        results["table3"][env] = {
            p: {s: mean_std([r["closed_loop"][p][s][-1] for r in runs]) for s in ("camera", "lidar")} for p in PLANNERS
        }
        results["table4"][env] = _fit_table(runs, ABLATIONS, _episode_truth)
        if cfg.ground_truth == "rollouts":
            results.setdefault("table1_rollouts", {})[env] = _fit_table(runs, {m: m for m in METHODS}, _rollout_truth)
    return results


def figures(raw: dict[str, list[dict]], cfg, folder: Path) -> list[Path]:
    """Fig. 4 (first seed, first test episode of each environment) and closed-loop coverage over time."""
    traces = {}
    for env, runs in raw.items():
        p = runs[0]["predictions"]
        first = p["episode"] == p["episode"][0]
        traces[env] = ValueTrace(
            x=p["x"][first].numpy(), truth=p["truth"][first].numpy(),
            predictions={m: p[m][first].numpy() for m in ("IS", "FQE", "DICE", "w/o TD", "Ours")},
            members=p["Ours members"][first].numpy(),
        )
    coverage = {
        env: {planner: {s: [r["closed_loop"][planner][s] for r in runs] for s in ("camera", "lidar")} for planner in PLANNERS}
        for env, runs in raw.items()
    }
    return [
        value_figure(traces, folder / "value_vs_exploration.png"),
        coverage_figure(coverage, 0.5, folder / "closed_loop_coverage.png"),
    ]


def _cell(stat: Stat, digits: int = 3) -> str:
    return "–" if stat[0] is None else f"{stat[0]:.{digits}f} ± {stat[1]:.{digits}f}"


def _best(row: dict[str, Stat], lowest: bool) -> str | None:
    """The entry with the best mean (the first among ties), None where no entry has one."""
    scored = {k: v[0] for k, v in row.items() if v[0] is not None}
    if not scored:
        return None
    return (min if lowest else max)(scored, key=scored.get)


def _ours_best(row: dict[str, Stat], lowest: bool) -> bool:
    """Whether Ours' mean is at least as good as every other entry's (ties count)."""
    ours = row.get("Ours", [None])[0]
    others = [v[0] for k, v in row.items() if k != "Ours" and v[0] is not None]
    if ours is None:
        return False
    return all(ours <= o for o in others) if lowest else all(ours >= o for o in others)


def markdown(results: dict[str, Any], raw: dict[str, list[dict]]) -> str:
    """The tables and what they show, as Markdown."""
    envs = list(results["table1"])
    lines = ["# OPERE on the procedural worlds", "", f"[mean ± std] over {len(next(iter(raw.values())))} seed(s); {results['seconds']:.0f} s in all.", ""]
    lines += ["## Table 1: value prediction on the test episodes (NRMSE ↓ / R² ↑ against the per-state MC return)", "",
              "| env | " + " | ".join(f"{m} NRMSE | {m} R²" for m in METHODS) + " |", "|---" * (1 + 2 * len(METHODS)) + "|"]
    for env in envs:
        row = results["table1"][env]
        lines.append(f"| {env} | " + " | ".join(f"{_cell(row[m]['nrmse'])} | {_cell(row[m]['r2'])}" for m in METHODS) + " |")
    lines += ["", "## Table 2: normalised decision regret at branching points (wrong picks / decisions ↓)", "",
              "| env | decisions | " + " | ".join(PLANNERS) + " |", "|---" * (2 + len(PLANNERS)) + "|"]
    for env in envs:
        n = sum(len(r["regret"]["expert"]) for r in raw[env])
        lines.append(f"| {env} | {n} | " + " | ".join(_cell(results["table2"][env][p], 2) for p in PLANNERS) + " |")
    lines += ["", "## Table 3: closed-loop coverage at the end of the mission (fraction of reachable free cells ↑)", "",
              "| env | " + " | ".join(f"{p} camera | {p} LiDAR" for p in PLANNERS) + " |", "|---" * (1 + 2 * len(PLANNERS)) + "|"]
    for env in envs:
        row = results["table3"][env]
        lines.append(f"| {env} | " + " | ".join(f"{_cell(row[p]['camera'])} | {_cell(row[p]['lidar'])}" for p in PLANNERS) + " |")
    lines += ["", "## Table 4: ablation (NRMSE ↓ / R² ↑)", "",
              "| env | " + " | ".join(f"{a} NRMSE | {a} R²" for a in ABLATIONS) + " |", "|---" * (1 + 2 * len(ABLATIONS)) + "|"]
    for env in envs:
        row = results["table4"][env]
        lines.append(f"| {env} | " + " | ".join(f"{_cell(row[a]['nrmse'])} | {_cell(row[a]['r2'])}" for a in ABLATIONS) + " |")
    if "table1_rollouts" in results:
        lines += ["", "## Table 1 against rollout values of the target policy (NRMSE / R²)", "",
                  "| env | " + " | ".join(f"{m} NRMSE | {m} R²" for m in METHODS) + " |", "|---" * (1 + 2 * len(METHODS)) + "|"]
        for env in envs:
            row = results["table1_rollouts"][env]
            lines.append(f"| {env} | " + " | ".join(f"{_cell(row[m]['nrmse'])} | {_cell(row[m]['r2'])}" for m in METHODS) + " |")
    lines += ["", "## Do the paper's claims hold here?", "", *findings(results), ""]
    lines += ["![value vs exploration](figures/value_vs_exploration.png)", "", "![closed-loop coverage](figures/closed_loop_coverage.png)", ""]
    return "\n".join(lines)


def findings(results: dict[str, Any]) -> list[str]:
    """The paper's claims checked against these tables, one bullet each, stated as measured."""
    envs = list(results["table1"])
    t1, t4 = results["table1"], results["table4"]
    best_nrmse = {e: _best({m: t1[e][m]["nrmse"] for m in METHODS}, lowest=True) for e in envs}
    best_r2 = {e: _best({m: t1[e][m]["r2"] for m in METHODS}, lowest=False) for e in envs}
    both = [e for e in envs if best_nrmse[e] == "Ours" and best_r2[e] == "Ours"]
    td_helps = [e for e in envs if None not in (t4[e]["w/ TD"]["nrmse"][0], t4[e]["w/o TD"]["nrmse"][0]) and t4[e]["w/ TD"]["nrmse"][0] < t4[e]["w/o TD"]["nrmse"][0]]
    lower_var = [e for e in envs if None not in (t4[e]["w/ TD"]["nrmse"][1], t4[e]["single network"]["nrmse"][1]) and t4[e]["w/ TD"]["nrmse"][1] < t4[e]["single network"]["nrmse"][1]]
    better_mean = [e for e in envs if None not in (t4[e]["w/ TD"]["nrmse"][0], t4[e]["single network"]["nrmse"][0]) and t4[e]["w/ TD"]["nrmse"][0] < t4[e]["single network"]["nrmse"][0]]
    t2 = results["table2"]
    regret_best = [e for e in envs if _ours_best(t2[e], lowest=True)]
    t3 = results["table3"]
    coverage_best = [e for e in envs if _ours_best({p: t3[e][p]["lidar"] for p in t3[e]}, lowest=False)]
    others = {e: f"{best_nrmse[e]}/{best_r2[e]}" for e in envs if e not in both}
    return [
        f"- Ours has the lowest NRMSE and the highest R² in {len(both)} of {len(envs)} environments ({', '.join(both) or 'none'})"
        + (f"; elsewhere the best NRMSE/R² are {', '.join(f'{e}: {v}' for e, v in others.items())}." if others else "."),
        f"- TD adaptation lowers NRMSE in {len(td_helps)} of {len(envs)} environments ({', '.join(td_helps) or 'none'}); the paper reports three of four.",
        f"- The ensemble against a single network: lower mean NRMSE in {len(better_mean)} of {len(envs)} ({', '.join(better_mean) or 'none'}), "
        f"lower spread over seeds in {len(lower_var)} of {len(envs)} ({', '.join(lower_var) or 'none'}).",
        f"- Decision regret: Ours is the lowest (ties included) in {len(regret_best)} of {len(envs)} environments ({', '.join(regret_best) or 'none'}).",
        f"- Closed loop: Ours reaches the highest LiDAR coverage (ties included) in {len(coverage_best)} of {len(envs)} environments ({', '.join(coverage_best) or 'none'}).",
    ]


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(results: dict[str, Any], raw: dict[str, list[dict]], folder: Path) -> str:
    """results.json and results.md into ``folder``; returns the Markdown."""
    folder.mkdir(parents=True, exist_ok=True)
    _write_text(folder / "results.json", json.dumps(results, indent=1))
    text = markdown(results, raw)
    _write_text(folder / "results.md", text)
    return text
