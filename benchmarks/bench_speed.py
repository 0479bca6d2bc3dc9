"""The default value ensemble's speed, this checkout against a git revision, in alternating fresh processes.

What the recipe's default runs (``make_value_ensemble(2, horizon=100, hidden=128)``:
two finite-horizon members, each with a camera and a map MobileNetV3-Small),
on one torch thread as each recipe worker and the online adapter run:

- ``train``: samples/s of one Monte-Carlo Adam step (``MCValueLoss``, batch
  ``--batch``, train mode; the offline loop's Adam at each revision:
  ``opere_rl.training.adam``, fused, where it exists) at 32 and 64 px;
- ``predict``: samples/s of batch inference (eval mode, ``no_grad``, batch 64)
  over a dataset at 32 and 64 px;
- ``online``: latency of ``OnlineTDAdapter.step`` on one transition at 32 and 64 px,
  updating every parameter (``all``) or the heads only (``head``), by TD(0) or
  (``_window4``) by TD(λ = 0.9) over the recipe's window of 4, on a stream whose s'
  is the next step's s (as a mission streams in: what a heads-only adapter's
  feature cache meets), p50 and p99
  over ``--steps`` steps, in a process holding only that model, as a robot runs
  it; with ``--busy N`` also while N busy-loop processes keep the cores busy.

Each round runs the baseline's process, then this checkout's (uncommitted
changes included), so the two share the machine's state of the moment; the
ratios are of medians over rounds. The baseline revision is checked out in a
temporary git worktree. Writes JSON with the machine description.

    python benchmarks/bench_speed.py --against REV [--rounds 3] [--busy 2] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from machine import ROOT, busy_loop, commit_of, describe_machine, revision_tree, write_json

_CHILD = r"""
import json, statistics, sys, time
import torch
torch.set_num_threads(1)
from tensordict import TensorDict
from opere_rl.modules import make_value_ensemble
from opere_rl.objectives import MCValueLoss
from opere_rl.online import OnlineTDAdapter
try:  # the offline loop's optimiser at this revision: fused Adam where the library has it, else torch's default
    from opere_rl.training import adam
except ImportError:
    adam = torch.optim.Adam

batch, steps = int(sys.argv[1]), int(sys.argv[2])
HORIZON = 100

def images(shape, px):
    return torch.randint(0, 256, (*shape, 3, px, px), dtype=torch.uint8)

def state(shape, px):
    return dict(pixels=images(shape, px), map_image=images(shape, px), time_left=torch.full((*shape, 1), 50.0))

def timed(fn, n):
    fn(); fn()  # warm-up
    times = []
    for _ in range(n):
        start = time.perf_counter(); fn(); times.append(time.perf_counter() - start)
    return times

def ensemble():
    return make_value_ensemble(2, horizon=HORIZON, hidden=128, seed=0)

out = {}
for px in (32, 64):
    value = ensemble().train()
    loss = MCValueLoss(value)
    optimiser = adam(list(value.parameters()), lr=1e-3)
    data = TensorDict(**state((batch,), px), mc_return=torch.randn(batch, 1) * 10 + 50, batch_size=[batch])
    def train_step():
        optimiser.zero_grad()
        loss(data)["loss_value"].backward()
        optimiser.step()
    out[f"train_{px}"] = [batch / t for t in timed(train_step, 6)]
    value.eval()
    rows = TensorDict(**state((64,), px), batch_size=[64])
    def predict():
        with torch.no_grad():
            value(rows.copy())
    out[f"predict_{px}"] = [64 / t for t in timed(predict, 6)]
flag = torch.zeros(1, dtype=torch.bool)
for px in (32, 64):
    # a stream whose s' is the next step's s, as a mission streams in
    states = [state((), px) for _ in range(steps + 6)]
    for window, suffix in ((1, ""), (4, "_window4")):  # TD(0), and TD(λ) over the recipe's window of 4
        for trainable in ("all", "head"):
            stream = iter([TensorDict(**a, next=TensorDict(**b, reward=torch.ones(1), done=flag, terminated=flag))
                           for a, b in zip(states, states[1:])])
            lmbda = 0.9 if window > 1 else 0.0
            adapter = OnlineTDAdapter(ensemble().eval(), lr=1e-4, trainable=trainable, window=window, lmbda=lmbda)
            for _ in range(3):  # fill the window before timing
                adapter.step(next(stream))
            out[f"online_{px}_{trainable}{suffix}"] = timed(lambda: adapter.step(next(stream)), steps)
import opere_rl
out["library"] = opere_rl.__file__
print(json.dumps(out))
"""


def child(tree: Path, batch: int, steps: int, busy: int) -> dict[str, list[float]]:
    """One fresh process's measurements with the library of ``tree``, with ``busy`` busy-loop processes running."""
    spinners = [multiprocessing.Process(target=busy_loop, daemon=True) for _ in range(busy)]
    for p in spinners:
        p.start()
    try:
        env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
        result = subprocess.run([sys.executable, "-c", _CHILD, str(batch), str(steps)], cwd=tree,
                                capture_output=True, text=True, env=env)
    finally:
        for p in spinners:
            p.terminate()
    if result.returncode != 0:
        raise SystemExit(f"bench_speed: the measurement failed in {tree}: {(result.stderr.strip().splitlines() or ['?'])[-1]}")
    out = json.loads(result.stdout)
    library = Path(out.pop("library")).resolve()
    if not library.is_relative_to(tree.resolve()):
        raise SystemExit(f"bench_speed: the process for {tree} imported opere_rl from {library}")
    return out


def quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def summary(name: str, baseline: list[list[float]], candidate: list[list[float]]) -> dict[str, Any]:
    """Medians over rounds of each round's figure (rates: median; latencies: p50 and p99), and their ratios."""
    if name.startswith("online"):
        rows = {}
        for label, q in (("p50_ms", 0.5), ("p99_ms", 0.99)):
            b = statistics.median(1000 * quantile(r, q) for r in baseline)
            c = statistics.median(1000 * quantile(r, q) for r in candidate)
            rows[label] = {"baseline": b, "candidate": c, "speedup": b / c}
        return rows
    b = statistics.median(statistics.median(r) for r in baseline)
    c = statistics.median(statistics.median(r) for r in candidate)
    return {"baseline_samples_per_s": b, "candidate_samples_per_s": c, "ratio": c / b}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--against", required=True, metavar="REV", help="the baseline git revision")
    parser.add_argument("--rounds", type=int, default=3, help="alternating baseline/candidate processes (default 3)")
    parser.add_argument("--batch", type=int, default=32, help="training batch size (default 32, the recipe's)")
    parser.add_argument("--steps", type=int, default=60, help="online steps per process (default 60)")
    parser.add_argument("--busy", type=int, default=0, help="also measure with this many busy-loop processes (0: not)")
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    args = parser.parse_args(argv)
    commit = commit_of(args.against, "bench_speed")
    result: dict[str, Any] = {"machine": describe_machine(), "baseline_revision": args.against, "baseline_commit": commit,
                              "rounds": args.rounds, "batch": args.batch, "online_steps": args.steps}
    started = time.perf_counter()
    loads = [0] + ([args.busy] if args.busy else [])
    with revision_tree(commit) as tree:
        for busy in loads:
            runs: dict[str, dict[str, list]] = {"baseline": {}, "candidate": {}}
            for _ in range(args.rounds):
                for side, where in (("baseline", tree), ("candidate", ROOT)):
                    for name, values in child(where, args.batch, args.steps, busy).items():
                        runs[side].setdefault(name, []).append(values)
            key = "alone" if busy == 0 else f"busy_{busy}"
            result[key] = {name: summary(name, runs["baseline"][name], runs["candidate"][name]) for name in runs["candidate"]}
    result["machine"]["load_average_1min_at_end"] = os.getloadavg()[0]
    result["seconds"] = round(time.perf_counter() - started, 1)
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=2))
    write_json(result, args.out)
    return result


if __name__ == "__main__":
    main()
