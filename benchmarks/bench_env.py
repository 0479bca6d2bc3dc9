"""ExplorationEnv step rate (and where a step's time goes), and ground-truth rollout scaling.

Measures, at the env's defaults (the "corridor" world, 64 px camera, 360
beams) with a FrontierPolicy:

- steps/s: the median over ``--repeats`` runs of ``--steps`` steps each;
- shares of step time (one more run, with timers wrapped around the library's
  functions here, never in library code): ray casting (``cast_ranges``, one
  call for the LiDAR's beams and the camera's columns), rendering (``render_camera``),
  detection (``objects_in_view``), mapping (``SensorState.feed`` and
  ``.observation``), planning (``ExplorationEnv._plan``), the policy, and the
  rest; each function's time excludes the timed functions it calls;
- steps/s with the images drawn and without (``env.images`` off, what
  ground-truth rollouts run) at 32, 64 and 224 px, the same seeds and actions,
  alternating runs, and the ratio;
- a worker's env: building it from its constructor arguments against a pickle
  round trip of the env (what :func:`ground_truth_values` sends);
- rollouts/s of :func:`ground_truth_values` with 1 and 2 processes on the same
  states and seeds, and the ratio;
- episode generation, :func:`simulate_dataset` (simulate, log to MCAP, read
  back, build the dataset) of the same episodes with 1 and 2 processes, and the ratio; and the time of a tiny call with a pool,
  the first (which starts the forkserver: it imports the library once) and a
  later one (the per-call cost of a pool);
- the machine's parallel capacity at the time: two independent step loops in
  two processes against one (a shared machine gives less than 2);
- with ``--against REV``: env steps/s of this checkout against a git revision
  (checked out in a temporary worktree), in alternating fresh processes, and
  the ratio; the same for whole episodes logged to MCAP (``run_episode`` with a
  writer, ``logged_episodes``).

Prints and writes JSON, with the load average at the start and end (the
machine may be shared: wall-clock rates fall with the load; steps per CPU
second less so).

    python benchmarks/bench_env.py [--quick] [--against REV] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine import ROOT, commit_of, describe_machine, revision_tree, write_json

#: (module, attribute, category): the functions timed for the step-time shares.
TIMED = (
    ("opere_rl.envs.exploration", "cast_ranges", "ray casting"),
    ("opere_rl.envs.exploration", "render_camera", "rendering"),
    ("opere_rl.envs.exploration", "objects_in_view", "detection"),
    ("opere_rl.io.trajectories.SensorState", "feed", "mapping"),
    ("opere_rl.io.trajectories.SensorState", "observation", "mapping"),
    ("opere_rl.envs.exploration.ExplorationEnv", "_plan", "planning"),
)


class ExclusiveTimer:
    """Seconds per category, each timed call less the timed calls nested in it."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.nested_key: list[float] = []  # per open call: seconds spent in timed calls inside it

    def wrap(self, function: Callable, category: str) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self.nested_key.append(0.0)
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                self.seconds[category] += elapsed - self.nested_key.pop()
                if self.nested_key:
                    self.nested_key[-1] += elapsed

        return timed


def _owner(path: str) -> Any:
    """The module or class named by a dotted path."""
    import importlib

    parts = path.split(".")
    for split in range(len(parts), 0, -1):
        try:
            owner = importlib.import_module(".".join(parts[:split]))
        except ModuleNotFoundError:
            continue
        for name in parts[split:]:
            owner = getattr(owner, name)
        return owner
    raise ImportError(path)


@contextmanager
def timers_installed(timer: ExclusiveTimer) -> Iterator[None]:
    """The :data:`TIMED` functions wrapped with ``timer`` for the duration."""
    saved = []
    for path, name, category in TIMED:
        owner = _owner(path)
        saved.append((owner, name, owner.__dict__[name]))
        setattr(owner, name, timer.wrap(getattr(owner, name), category))
    try:
        yield
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def run_steps(env, policy, steps: int, rng: np.random.Generator, timer: ExclusiveTimer | None = None) -> tuple[float, float]:
    """Wall and CPU seconds for ``steps`` env steps with the policy's choices (new episodes as they end; resets untimed)."""
    observation, _ = env.reset(seed=int(rng.integers(1 << 31)))
    wall = cpu = 0.0
    for _ in range(steps):
        start, start_cpu = time.perf_counter(), time.process_time()
        action = policy(observation, rng)
        if timer is not None:
            timer.seconds["policy"] += time.perf_counter() - start
        observation, _, terminated, truncated, _ = env.step(action)
        wall, cpu = wall + time.perf_counter() - start, cpu + time.process_time() - start_cpu
        if terminated or truncated:
            observation, _ = env.reset(seed=int(rng.integers(1 << 31)))
    return wall, cpu


def bench_steps(steps: int, repeats: int) -> dict[str, Any]:
    from opere_rl.envs import ExplorationEnv, FrontierPolicy

    env, policy = ExplorationEnv(), FrontierPolicy()
    seconds = [run_steps(env, policy, steps, np.random.default_rng(r)) for r in range(repeats)]
    rates = [steps / wall for wall, _ in seconds]
    timer = ExclusiveTimer()
    with timers_installed(timer):
        total, _ = run_steps(env, policy, steps, np.random.default_rng(repeats), timer)
    shares = {category: seconds / total for category, seconds in sorted(timer.seconds.items(), key=lambda kv: -kv[1])}
    shares["other"] = 1.0 - sum(shares.values())
    return {
        "steps": steps,
        "repeats": repeats,
        "steps_per_s": statistics.median(rates),
        "steps_per_s_all": rates,
        "steps_per_cpu_s": statistics.median(steps / cpu for _, cpu in seconds),
        "ms_per_step": 1000.0 / statistics.median(rates),
        "share_of_step_time": shares,
    }


def bench_images(steps: int, repeats: int) -> dict[str, Any]:
    """Steps/s with ``images`` on and off at the recipes' image sizes (32: the default, 64, 224: the paper's)."""
    from opere_rl.envs import ExplorationEnv, FrontierPolicy

    result = {}
    for px in (32, 64, 224):
        env, policy, rates = ExplorationEnv(camera_size=px, map_size=px), FrontierPolicy(), {True: [], False: []}
        for r in range(repeats):
            for images in (True, False):
                env.images = images
                rates[images].append(steps / run_steps(env, policy, steps, np.random.default_rng(r))[0])
        drawn, blind = statistics.median(rates[True]), statistics.median(rates[False])
        result[f"{px}px"] = {"drawn_steps_per_s": drawn, "blind_steps_per_s": blind, "speedup": blind / drawn}
    return result


def _timed_steps(steps: int) -> float:
    """Wall seconds of ``steps`` default env steps in a fresh env (run in a worker process)."""
    from opere_rl.envs import ExplorationEnv, FrontierPolicy

    torch.set_num_threads(1)
    return run_steps(ExplorationEnv(), FrontierPolicy(), steps, np.random.default_rng(0))[0]


def bench_parallel_capacity(steps: int) -> dict[str, Any]:
    """How much parallel CPU the machine gives now: the throughput of two independent step loops
    run at once in two processes, over one alone (2.0 on two idle cores)."""
    import multiprocessing

    with multiprocessing.get_context("forkserver").Pool(2) as pool:
        alone = pool.map(_timed_steps, [steps])[0]
        together = max(pool.map(_timed_steps, [steps, steps], chunksize=1))
    return {"steps": steps, "one_loop_s": alone, "two_loops_s": together, "capacity": 2 * alone / together}


def bench_worker_env() -> dict[str, Any]:
    """Building a worker's env from constructor arguments against a pickle round trip of it."""
    from opere_rl.envs import ExplorationEnv

    start = time.perf_counter()
    env = ExplorationEnv()
    construct_s = time.perf_counter() - start
    env.reset(seed=0)
    start = time.perf_counter()
    data = pickle.dumps(env)
    pickle.loads(data)
    return {"construct_s": construct_s, "pickle_round_trip_s": time.perf_counter() - start, "pickle_bytes": len(data)}


def rollout_states(n_states: int, every: int) -> tuple[Any, list[dict]]:
    """The default env and snapshots every ``every`` steps of one FrontierPolicy episode."""
    from opere_rl.envs import ExplorationEnv, FrontierPolicy

    env, policy, rng = ExplorationEnv(), FrontierPolicy(), np.random.default_rng(0)
    observation, _ = env.reset(seed=0)
    states = []
    while len(states) < n_states:
        states.append(env.get_state())
        for _ in range(every):
            observation, *_ = env.step(policy(observation, rng))
    return env, states


def bench_rollouts(n_states: int, n_rollouts: int, max_steps: int, repeats: int) -> dict[str, Any]:
    from opere_rl.envs import FrontierPolicy, ground_truth_values

    env, states = rollout_states(n_states, every=10)
    policy, total = FrontierPolicy(), n_states * n_rollouts

    def timed(processes: int, **kw: Any) -> float:
        start = time.perf_counter()
        ground_truth_values(env, states, policy, n_rollouts, 0.99, processes=processes, max_steps=max_steps, progress=False, **kw)
        return time.perf_counter() - start

    def pool_call() -> float:
        """Seconds of a one-step call on two states: two tasks, so a pool of two workers."""
        start = time.perf_counter()
        ground_truth_values(env, states[:2], policy, 1, 0.99, processes=2, max_steps=1, progress=False)
        return time.perf_counter() - start

    result: dict[str, Any] = {
        "states": n_states,
        "rollouts_per_state": n_rollouts,
        "max_steps": max_steps,
        "repeats": repeats,
        "first_pool_call_s": pool_call(),  # starts the forkserver, which imports the library once
        "later_pool_call_s": pool_call(),
    }
    for processes in (1, 2):
        seconds = statistics.median(timed(processes) for _ in range(repeats))
        result[f"rollouts_per_s_{processes}p"] = total / seconds
        result[f"seconds_{processes}p"] = seconds
    result["scaling_2p_over_1p"] = result["rollouts_per_s_2p"] / result["rollouts_per_s_1p"]
    return result


def bench_simulate(episodes: int, max_steps: int, repeats: int) -> dict[str, Any]:
    """Episodes/s of :func:`simulate_dataset` (simulate, write MCAP, read back, build the dataset) with 1 and 2 processes."""
    from opere_rl.envs import BehaviourPolicy, ExplorationEnv
    from opere_rl.envs.simulate import simulate_dataset

    env, policy = ExplorationEnv(max_steps=max_steps), BehaviourPolicy(0)
    result: dict[str, Any] = {"episodes": episodes, "max_steps": max_steps, "repeats": repeats}
    with tempfile.TemporaryDirectory() as work:
        simulate_dataset(env, policy, Path(work) / "warm", episodes=2, processes=2, progress=False)  # starts the forkserver

        def timed(processes: int) -> tuple[float, int]:
            start = time.perf_counter()
            out = simulate_dataset(env, policy, Path(work) / "sim", episodes=episodes, processes=processes, overwrite=True, progress=False)
            return time.perf_counter() - start, out.steps

        for processes in (1, 2):
            runs = [timed(processes) for _ in range(repeats)]
            seconds = statistics.median(s for s, _ in runs)
            result[f"seconds_{processes}p"] = seconds
            result[f"steps_per_s_{processes}p"] = runs[0][1] / seconds
    result["scaling_2p_over_1p"] = result["seconds_1p"] / result["seconds_2p"]
    return result


#: A child process's loops: the library from the tree named first on sys.path, run_steps from here. The
#: raw step loop, and whole episodes logged to MCAP (``run_episode`` with a writer: what simulate_dataset runs).
_CHILD_STEPS = """
import json, sys, tempfile, time
from pathlib import Path
sys.path[:0] = [sys.argv[1], sys.argv[2]]
import numpy as np, torch
torch.set_num_threads(1)
from bench_env import run_steps
from opere_rl.envs import ExplorationEnv, FrontierPolicy
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.io.mcap import McapSensorWriter
steps, repeats = int(sys.argv[3]), int(sys.argv[4])
env, policy = ExplorationEnv(), FrontierPolicy()
raw = [steps / run_steps(env, policy, steps, np.random.default_rng(r))[0] for r in range(repeats)]
logged = []
with tempfile.TemporaryDirectory() as folder:
    for r in range(repeats):
        episode_env, started = ExplorationEnv(max_steps=steps), time.perf_counter()
        with McapSensorWriter(Path(folder) / f"{r}.mcap") as writer:
            length = run_episode(episode_env, candidate_policy(policy), seed=r, writer=writer).shape[0]
        logged.append(length / (time.perf_counter() - started))
print(json.dumps({"raw": raw, "logged": logged}))
"""


def _child_rates(tree: Path, steps: int, repeats: int) -> dict[str, list[float]]:
    """Steps/s of ``repeats`` default step loops (``raw``) and of ``repeats`` episodes logged to MCAP
    (``logged``) in a fresh process running the library of ``tree``."""
    here = Path(__file__).resolve().parent
    result = subprocess.run([sys.executable, "-c", _CHILD_STEPS, str(tree), str(here), str(steps), str(repeats)],
                            cwd=tree, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"bench_env: the step loop failed in {tree}: {(result.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(result.stdout)


def bench_against(revision: str, steps: int, repeats: int, rounds: int) -> dict[str, Any]:
    """Env steps/s (the raw step loop, and episodes logged to MCAP: ``logged_episodes``) of this checkout
    (as it is, uncommitted changes included) against a git revision, in alternating fresh processes (``rounds`` each, ``repeats`` loops per process):
    the two share the machine's state of the moment, so their ratio is what this noisy machine
    can tell. The revision is checked out in a temporary git worktree, removed afterwards."""
    commit = commit_of(revision, "bench_env")
    with revision_tree(commit) as tree:
        baseline, candidate = {"raw": [], "logged": []}, {"raw": [], "logged": []}
        for _ in range(rounds):
            for rates, tree_of in ((baseline, tree), (candidate, ROOT)):
                for loop, values in _child_rates(tree_of, steps, repeats).items():
                    rates[loop] += values

    def compared(loop: str) -> dict[str, Any]:
        return {
            "baseline_steps_per_s": statistics.median(baseline[loop]),
            "candidate_steps_per_s": statistics.median(candidate[loop]),
            "ratio": statistics.median(candidate[loop]) / statistics.median(baseline[loop]),
            "baseline_all": baseline[loop],
            "candidate_all": candidate[loop],
        }

    return {
        "baseline_revision": revision,
        "baseline_commit": commit,
        "steps": steps,
        "loops_each": len(candidate["raw"]),
        **compared("raw"),
        "logged_episodes": compared("logged"),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a few seconds: fewer steps, states and rollouts")
    parser.add_argument("--out", type=Path, help="write the JSON here too")
    parser.add_argument("--against", metavar="REV", help="also measure env steps/s against this git revision (alternating processes)")
    args = parser.parse_args(argv)
    if args.against:
        commit_of(args.against, "bench_env")  # fail before the long part
    torch.set_num_threads(1)
    steps, repeats = (30, 3) if args.quick else (200, 5)
    n_states, n_rollouts, max_steps, rollout_repeats = (2, 4, 8, 1) if args.quick else (4, 8, 25, 3)
    sim_episodes, sim_steps, sim_repeats = (2, 10, 1) if args.quick else (4, 100, 3)
    report = {
        "machine_at_start": describe_machine(),
        "env_steps": bench_steps(steps, repeats),
        "images_off": bench_images(steps, repeats),
        "worker_env": bench_worker_env(),
        "ground_truth_rollouts": bench_rollouts(n_states, n_rollouts, max_steps, rollout_repeats),
        "simulate_dataset": bench_simulate(sim_episodes, sim_steps, sim_repeats),
        "parallel_capacity": bench_parallel_capacity(steps),
    }
    if args.against:
        report["env_steps_against_revision"] = bench_against(args.against, steps, repeats=repeats, rounds=1 if args.quick else 3)
    report["load_average_1min_at_end"] = os.getloadavg()[0]
    print(json.dumps(report, indent=2))
    write_json(report, args.out)
    return report


if __name__ == "__main__":
    main()
