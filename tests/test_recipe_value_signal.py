"""recipes/value_signal.py end to end, small: its gains follow from its own MSEs, the worlds are disjoint,
and a bad config is one line and exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["envs=[cave]", "train_worlds=6", "subsets=[3,6]", "test_worlds=3", "test_episodes=1", "folds=3",
         "n_bootstrap=50", "env.max_steps=15", "processes=1", "progress=false"]


def run_recipe(out: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "value_signal.py"), *SMALL, *overrides, f"output_dir={out}"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)


def test_recipe_runs_small_and_its_gains_follow_from_its_errors(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = run_recipe(out)
    assert result.returncode == 0, result.stderr[-3000:]
    signal = json.loads((out / "results.json").read_text())["signal"]["cave"]
    assert list(signal) == ["Time-only", "Coverage-only", "Map-statistics"]
    for name, by_subset in signal.items():
        assert list(by_subset) == ["3", "6"]
        for n, entry in by_subset.items():
            # Every test row counts once in both sums, so the gain is 1 − the ratio of the two MSEs.
            assert entry["gain"] == pytest.approx(1 - entry["mse"] / signal["Time-only"][n]["mse"], rel=1e-9, abs=1e-12)
            low, high = entry["ci"]
            assert low <= high
    assert signal["Time-only"]["6"]["gain"] == 0.0 and signal["Time-only"]["6"]["ci"] == [0.0, 0.0]
    assert signal["Map-statistics"]["6"]["alpha"] is not None and signal["Time-only"]["6"]["alpha"] is None
    text = (out / "results.md").read_text()
    assert "| cave | Map-statistics |" in text and "3 training worlds" in text
    assert (out / "figures" / "value_signal.png").stat().st_size > 10_000


def test_training_and_test_worlds_are_disjoint() -> None:
    sys.path.insert(0, str(ROOT / "recipes"))
    from omegaconf import OmegaConf

    import value_signal

    cfg = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "value_signal.yaml"), OmegaConf.from_dotlist(["seed=3"]))
    train, test = value_signal.worlds(cfg)
    assert len(train) == cfg.train_worlds and len(test) == cfg.test_worlds and not set(train) & set(test)
    assert all(3000 <= w < 4000 for w in train + test)  # run 3's block: no other run's worlds


def test_bad_subsets_are_one_line_and_exit_2(tmp_path: Path) -> None:
    result = run_recipe(tmp_path / "bad", "subsets=[3,60]")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "value_signal: error: subsets: subsets must be training-world counts in [2, train_worlds=6], got [3, 60]"]
    assert not (tmp_path / "bad" / "results.json").exists() and not (tmp_path / "bad" / "figures").exists()
