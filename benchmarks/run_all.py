"""Every benchmark in one go, one JSON: ingest, simulator (env steps, ground-truth scaling), value module
(training samples/s, online step latency, fast-path ratios), out-of-core training (peak RSS of an epoch
over a 4 GB dataset), the recipe's FQE epoch against Ours' epoch, the default ensemble's speed against the
code before issue 28 (training, prediction, online step), one small recipe run profiled by stage and operator,
and the recipe's stages and results against an earlier commit.

Each benchmark runs in its own process (its own torch thread settings) and
writes its JSON; this collects them, with the machine they ran on, under one
file. Each benchmark's figures already hold its ratios against the baseline it
measured in the same run.

    python benchmarks/run_all.py --out FILE.json [--quick]

``--quick`` runs each for a few seconds only (a smoke run; its figures are not
for quoting). The ingest benchmark needs the real Intel log
(``../shared/data``) and is recorded as skipped, with the reason, without it.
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

from machine import describe_machine, write_json

HERE = Path(__file__).resolve().parent
#: name -> (script, arguments for a full run, arguments for --quick)
BENCHMARKS = {
    "ingest": ("bench_ingest.py", [], []),
    "env": ("bench_env.py", [], ["--quick"]),
    "value": ("bench_value.py", [], ["--quick"]),
    "outofcore": ("bench_outofcore.py", ["--size-gb", "4.0", "--image-size", "128"], ["--quick"]),
    "estimators": ("bench_estimators.py", [], ["--quick"]),
    # the default ensemble against a3033c7, the last commit before issue 28's speed work
    "speed": ("bench_speed.py", ["--against", "a3033c7", "--busy", "2"], ["--against", "a3033c7", "--rounds", "1", "--steps", "10"]),
    "profile": ("bench_profile.py", [], ["site.budget=10", "site.behaviour_missions=2"]),
    # the recipe on one room site against e839f12, the commit before the fused TD(λ) window
    "recipe": ("bench_recipe.py", ["--against", "e839f12"],
               ["--against", "e839f12", "envs=[room]", "num_seeds=1", "workers=1", "site.budget=10", "site.behaviour_missions=2"]),
}


def run_benchmark(script: str, args: list[str], work: Path) -> dict:
    """One benchmark script's JSON (or why there is none), and its wall time."""
    out = work / f"{Path(script).stem}.json"
    started = time.perf_counter()
    result = subprocess.run([sys.executable, str(HERE / script), *args, "--out", str(out)], capture_output=True, text=True)
    seconds = round(time.perf_counter() - started, 1)
    if result.returncode != 0 or not out.is_file():
        reason = (result.stderr.strip().splitlines() or [f"exit status {result.returncode}"])[-1]
        return {"skipped": reason, "seconds": seconds}
    return {"result": json.loads(out.read_text()), "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    parser.add_argument("--quick", action="store_true", help="a few seconds per benchmark")
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), help="run these only")
    args = parser.parse_args(argv)
    report = {"machine": describe_machine(), "quick": args.quick, "benchmarks": {}}
    with tempfile.TemporaryDirectory() as work:
        for name in args.only or BENCHMARKS:
            script, full, quick = BENCHMARKS[name]
            print(f"run_all: {name} ...", file=sys.stderr, flush=True)
            report["benchmarks"][name] = run_benchmark(script, quick if args.quick else full, Path(work))
    report["load_average_1min_at_end"] = os.getloadavg()[0]
    write_json(report, args.out)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
