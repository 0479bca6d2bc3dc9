"""Kill-and-resume: SIGKILL `opere-rl ingest` and `python recipes/opere_mc_td.py` at random moments,
re-run, and get what an uninterrupted run gives; no half-written file is ever visible; a full disk
(RLIMIT_FSIZE) is one clear error, exit 2, nothing loadable left.

The harness uses only the command lines and their outputs (the dataset folder; results.json), not the
recipe's stages. Kills: ``OPERE_KILLS_RECIPE`` (default 5) and ``OPERE_KILLS_INGEST`` (default 3; CI's time budget);
``OPERE_KILL_SEED`` picks the moments (default: a fixed seed, printed in failure messages).
"""

from __future__ import annotations

import json
import os
import random
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from opere_rl.data import load_dataset
from opere_rl.errors import OpereError
from tests.test_recipe_opere import TINY as RECIPE_TINY

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "opere_mc_td.py"
#: The recipe tests' tiny config (they keep it in step with the recipe), on one environment and one seed.
TINY = [o for o in RECIPE_TINY if not o.startswith(("envs=", "num_seeds=", "workers="))] + ["envs=[corridor]", "num_seeds=1", "workers=1"]
KILLS_RECIPE = int(os.environ.get("OPERE_KILLS_RECIPE", "5"))
KILLS_INGEST = int(os.environ.get("OPERE_KILLS_INGEST", "3"))
SEED = int(os.environ.get("OPERE_KILL_SEED", "15"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}

pytestmark = pytest.mark.slow


def start(command: list[str], **kwargs) -> subprocess.Popen:
    """``command`` in its own process group (a kill takes any worker processes with it)."""
    return subprocess.Popen(command, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, **kwargs)


def run(command: list[str], timeout: float = 600, **kwargs) -> tuple[int, str, float]:
    """Exit status, stderr and wall seconds of ``command`` run to its end."""
    started = time.perf_counter()
    process = start(command, **kwargs)
    _, stderr = process.communicate(timeout=timeout)
    return process.returncode, stderr.decode(errors="replace"), time.perf_counter() - started


def kill_after(command: list[str], delay: float) -> bool:
    """Run ``command`` and SIGKILL its process group after ``delay`` seconds; whether it was still running."""
    process = start(command)
    try:
        process.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        return True
    finally:
        process.stderr.close()
    return False


def kill_moments(count: int, span: float, rng: random.Random) -> list[float]:
    """``count`` gaps between sorted uniform random points of (0, span): the work each run of a chain gets."""
    points = sorted(rng.uniform(0, span) for _ in range(count))
    return [b - a for a, b in zip([0.0, *points[:-1]], points)]


def visible_files(folder: Path) -> list[Path]:
    """Files under ``folder`` that a reader would open: none hidden (temporary files and build folders are)."""
    return sorted(p for p in folder.rglob("*") if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts))


def assert_nothing_half_written(folder: Path, context: str) -> None:
    """Every visible JSON parses, every ``.pt`` loads with ``weights_only=True``, every dataset loads whole."""
    if not folder.exists():
        return
    for path in visible_files(folder):
        try:
            if path.suffix == ".json":
                content = json.loads(path.read_text())
                if path.name == "meta.json" and isinstance(content, dict) and content.get("format") == "opere_rl.dataset":
                    load_dataset(path.parent)
            elif path.suffix == ".pt":
                torch.load(path, weights_only=True)
        except (ValueError, RuntimeError, OpereError) as error:
            raise AssertionError(f"{context}: half-written {path} visible: {error}") from error


def tree_bytes(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in visible_files(folder)}


# ---- opere-rl ingest -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def carmen_log(radish: Path) -> Path:
    path = radish / "mit-csail.clf.bz2"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return path


def ingest(log: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "opere_rl.cli", "ingest", str(log), "--out", str(out), "--overwrite"]


def test_ingest_killed_and_rerun_gives_the_same_dataset(carmen_log: Path, tmp_path: Path) -> None:
    """Runs killed one after another at random moments (ingest starts over each time), then one to its end:
    the dataset of an uninterrupted run, byte for byte; after each kill it is there whole or not at all."""
    status, stderr, seconds = run(ingest(carmen_log, tmp_path / "reference"))
    assert status == 0, stderr[-2000:]
    reference = tree_bytes(tmp_path / "reference")
    rng = random.Random(SEED)
    out = tmp_path / "killed" / "dataset"
    out.parent.mkdir()
    kills = []  # (seconds after the start, whether it was still running)
    while sum(killed for _, killed in kills) < KILLS_INGEST:
        assert len(kills) < 2 * KILLS_INGEST, f"runs keep finishing before their kill: {kills}"
        delay = rng.uniform(0.05, 0.95) * seconds
        kills.append((round(delay, 1), kill_after(ingest(carmen_log, out), delay)))
        context = f"ingest (kill after s, killed): {kills}, run {seconds:.1f} s (OPERE_KILL_SEED={SEED})"
        if out.exists():  # the dataset appears whole or not at all
            assert tree_bytes(out) == reference, context
        assert [p.name for p in out.parent.iterdir() if not p.name.startswith(".")] in ([], ["dataset"]), context
        assert_nothing_half_written(out.parent, context)
    status, stderr, _ = run(ingest(carmen_log, out))
    assert status == 0, f"{context}: {stderr[-2000:]}"
    assert tree_bytes(out) == reference, context
    print(context)  # shown with pytest -s


def test_ingest_on_a_full_disk_is_one_clear_error_and_leaves_nothing(carmen_log: Path, tmp_path: Path) -> None:
    def small_disk() -> None:  # writes past 1 MB fail with EFBIG (SIGXFSZ ignored, as a full disk's ENOSPC)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))

    out = tmp_path / "dataset"
    status, stderr, _ = run(ingest(carmen_log, out), preexec_fn=small_disk)
    lines = [line for line in stderr.splitlines() if "error" in line]
    assert status == 2, stderr[-2000:]
    assert "Traceback" not in stderr and len(lines) == 1 and str(out) in lines[0], stderr[-2000:]
    assert not out.exists() and not [p for p in tmp_path.iterdir()], list(tmp_path.iterdir())


# ---- the recipe -----------------------------------------------------------------------------------
def recipe(out: Path) -> list[str]:
    return [sys.executable, str(RECIPE), *TINY, f"output_dir={out}"]


def comparable(results: dict) -> dict:
    """results.json without timings (any "seconds") and the output folder's own name."""
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k != "seconds"}
        return [strip(v) for v in value] if isinstance(value, list) else value

    out = strip(results)
    out.get("config", {}).pop("output_dir", None)
    return out


def test_recipe_killed_at_random_moments_resumes_to_the_same_results(tmp_path: Path) -> None:
    """A chain of runs on one output_dir, each SIGKILLed at a random moment, then one run to the end: the
    results.json of an uninterrupted run. The moments: the start-up time (imports; ``--cfg job`` runs only
    that) plus gaps between sorted uniform points of an uninterrupted run's remaining time, summed over
    the kills since one last left a new file in the folder (a killed stage starts over: so a stage longer
    than a gap still finishes, and the kills fall all over the stages). Where a run finishes before its
    kill, the next kills fall in re-runs of the finished folder (which rewrite results.json)."""
    status, stderr, seconds = run(recipe(tmp_path / "reference"))
    assert status == 0, stderr[-2000:]
    expected = comparable(json.loads((tmp_path / "reference" / "results.json").read_text()))
    status, stderr, startup_s = run([*recipe(tmp_path / "probe"), "--cfg", "job"])
    assert status == 0, stderr[-2000:]

    rng = random.Random(SEED)
    out = tmp_path / "killed"
    kills, finished, progress, rerun_s, budget = [], 0, [0], None, 0.0
    for gap in kill_moments(KILLS_RECIPE, 0.9 * max(seconds - startup_s, 1.0), rng):
        budget += gap  # the work since the last kill that left a new file: a stage longer than one gap gets to finish
        delay = startup_s + budget if rerun_s is None else rng.uniform(startup_s, rerun_s)
        started = time.perf_counter()
        while not kill_after(recipe(out), delay):  # it finished first: kill a re-run of the finished folder instead
            finished += 1
            assert finished <= 3, f"runs keep finishing before their kill: {kills}"
            rerun_s = time.perf_counter() - started
            delay, started = rng.uniform(startup_s, rerun_s), time.perf_counter()
        kills.append(round(delay, 1))
        assert_nothing_half_written(out, f"recipe kill {len(kills)} after {delay:.1f} s (OPERE_KILL_SEED={SEED})")
        progress.append(len(visible_files(out)) if out.exists() else 0)
        if progress[-1] > progress[-2]:
            budget = 0.0
    status, stderr, _ = run(recipe(out))
    assert status == 0, stderr[-2000:]
    resumed = comparable(json.loads((out / "results.json").read_text()))
    context = (f"kills after {kills} s (start-up {startup_s:.1f} s, run {seconds:.1f} s; files present at each: {progress[1:]}; "
               f"runs that finished first: {finished}; OPERE_KILL_SEED={SEED})")
    assert resumed == expected, context
    assert len(kills) == KILLS_RECIPE and len(set(progress[1:])) >= min(3, KILLS_RECIPE), context  # spread over the run
    print(context)  # shown with pytest -s
