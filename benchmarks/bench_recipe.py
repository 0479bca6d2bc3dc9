"""The recipe itself, this checkout against a git revision: each stage's seconds and every result that moved.

Runs ``recipes/opere_mc_td.py`` with the same overrides (by default one room
site: ``envs=[room] num_seeds=1 workers=1``) on the baseline revision, in a
temporary git worktree, and on this checkout (uncommitted changes included),
side by side in two fresh processes of one torch thread each (the recipe's
``threads``), so that both see the same machine load: on this project's
noisy 2-core hosts one run after the other moved unchanged stages by up to
1.6 ×, side by side training by 0.92-1.04 ×. The stages a change leaves
alone are the control (the baseline's first stage also compiles its fresh
worktree's bytecode). Reports, from the two ``results.json``:

- ``stages_s``: each stage's seconds summed over the runs (environments and
  sites, ``workers`` of them at a time in each process), baseline and
  candidate, and their ratio (baseline / candidate);
- ``tables_identical``: whether every table, claim, drift, departure and
  offset entry is the same number for number;
- ``differences``: every other leaf that moved (the tuning's per-setting
  scores, for one), with both values: what a change that is exact should
  leave empty, and what one that is not must show to be within rounding.

Writes JSON with the machine description.

    python benchmarks/bench_recipe.py --against REV [--out FILE.json] [-- OVERRIDE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from machine import ROOT, commit_of, describe_machine, revision_tree, write_json

#: A site run small enough for a benchmark and large enough to hold every stage of the default.
DEFAULT_OVERRIDES = ("envs=[room]", "num_seeds=1", "workers=1")
#: What the comparison ignores: where the run wrote and how long it took (timed apart, in ``stages_s``).
IGNORED = {("seconds",), ("stages",), ("config", "output_dir")}
#: results.json's entries that hold the reported figures.
TABLES = ("table1", "table2", "table3", "table4", "claims", "drift", "departure", "offset")


def run_recipes(trees: dict[str, Path], overrides: list[str], work: Path) -> dict[str, dict[str, Any]]:
    """``results.json`` of one fresh run of the recipe from each of ``trees`` (side: its checkout, with its own
    library), all started at once, each writing under ``work / side``."""
    running = {}
    for side, tree in trees.items():
        env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
        command = [sys.executable, "recipes/opere_mc_td.py", *overrides, "threads=1", "progress=false", f"output_dir={work / side}"]
        running[side] = subprocess.Popen(command, cwd=tree, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    results = {}
    for side, process in running.items():
        out, err = process.communicate()
        if process.returncode != 0:
            tail = (err.strip() or out.strip() or "?").splitlines()[-1]
            raise SystemExit(f"bench_recipe: the recipe failed in {trees[side]}: {tail}")
        results[side] = json.loads((work / side / "results.json").read_text())
    return results


def leaves(value: Any, path: tuple = ()) -> dict[tuple, Any]:
    """Every number, string and null of a JSON value by its path of keys and indices, less :data:`IGNORED`."""
    if path in IGNORED:
        return {}
    if isinstance(value, dict):
        return {p: v for key, item in value.items() for p, v in leaves(item, (*path, key)).items()}
    if isinstance(value, list):
        return {p: v for index, item in enumerate(value) for p, v in leaves(item, (*path, index)).items()}
    return {path: value}


def differences(baseline: dict[str, Any], candidate: dict[str, Any]) -> list[dict[str, Any]]:
    """Each leaf present in either result whose value is not the same in both, with both values (None: absent)."""
    b, c = leaves(baseline), leaves(candidate)
    moved = [p for p in sorted(set(b) | set(c), key=str) if b.get(p, "absent") != c.get(p, "absent")]
    return [{"path": "/".join(map(str, p)), "baseline": b.get(p), "candidate": c.get(p)} for p in moved]


def stage_seconds(results: dict[str, Any]) -> dict[str, float]:
    """Each stage's seconds summed over every run (environment and site) of one ``results.json``."""
    total: dict[str, float] = {}
    for runs in results["stages"].values():
        for run in runs:
            for stage, seconds in run["seconds"].items():
                total[stage] = total.get(stage, 0.0) + seconds
    return total


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", required=True, metavar="REV", help="the baseline git revision")
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    parser.add_argument("overrides", nargs="*", help=f"the recipe's overrides (default: {' '.join(DEFAULT_OVERRIDES)})")
    args = parser.parse_args(argv)
    commit = commit_of(args.against, "bench_recipe")
    overrides = args.overrides or list(DEFAULT_OVERRIDES)
    result: dict[str, Any] = {"machine": describe_machine(), "baseline_revision": args.against, "baseline_commit": commit,
                              "overrides": overrides}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as work, revision_tree(commit) as tree:
        runs = run_recipes({"baseline": tree, "candidate": ROOT}, overrides, Path(work))
    baseline, candidate = runs["baseline"], runs["candidate"]
    b, c = stage_seconds(baseline), stage_seconds(candidate)
    result["stages_s"] = {stage: {"baseline": b[stage], "candidate": c[stage], "speedup": b[stage] / c[stage]}
                          for stage in b if stage in c and c[stage] > 0}
    result["total_s"] = {"baseline": baseline["seconds"], "candidate": candidate["seconds"],
                         "speedup": baseline["seconds"] / candidate["seconds"]}
    moved = differences(baseline, candidate)
    result["tables_identical"] = not any(d["path"].split("/")[0] in TABLES for d in moved)
    result["differences"] = moved
    result["machine"]["load_average_1min_at_end"] = os.getloadavg()[0]
    result["seconds"] = round(time.perf_counter() - started, 1)
    print(json.dumps({k: v for k, v in result.items() if k not in ("machine", "differences")}, indent=2))
    print(f"{len(moved)} other results moved" + "".join(f"\n  {d['path']}: {d['baseline']} -> {d['candidate']}" for d in moved[:20]))
    write_json(result, args.out)
    return result


if __name__ == "__main__":
    main()
