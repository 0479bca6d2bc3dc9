"""recipes/value_headroom.py end to end, small, and opere_rl.metrics.return_headroom's input checks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from opere_rl.metrics import return_headroom

ROOT = Path(__file__).resolve().parents[1]


def run_recipe(out: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "value_headroom.py"), *overrides, f"output_dir={out}"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)


def test_recipe_runs_small_and_its_figures_follow_from_its_states(tmp_path):
    out = tmp_path / "run"
    result = run_recipe(out, "envs=[room]", "worlds=2", "stride=20", "rollouts=3", "processes=1", "progress=false")
    assert result.returncode == 0, result.stderr[-3000:]
    room = json.loads((out / "results.json").read_text())["headroom"]["room"]
    states = room["per_state"]
    world, returns, rollouts, tau = (np.array(states[k]) for k in ("world", "returns", "rollouts", "time_left"))
    assert room["states"] == len(world) == 10 and rollouts.shape == (10, 3)  # 2 worlds × steps 0, 20, ..., 80
    assert sorted(set(tau.tolist())) == [20, 40, 60, 80, 100]
    # A second path to the figures: with two worlds, each state's time-only value is the other world's rollout mean at its τ.
    value = rollouts.mean(axis=1)
    other = {(w, t): v for w, t, v in zip(world, tau, value)}
    baseline = np.array([other[next(x for x in set(world) if x != w), t] for w, t in zip(world, tau)])
    assert room["time_only_mse"] == pytest.approx(np.mean((returns - baseline) ** 2))
    assert room["noise_mse"] == pytest.approx(np.mean(rollouts.var(axis=1, ddof=1)))
    assert room["r2_ceiling"] == pytest.approx(1 - room["noise_mse"] / returns.var())
    assert "| room | 10 |" in (out / "results.md").read_text()
    # The episode's own return from its first state is the sum of its rewards: at most the whole map's gain, > 0.
    assert (returns[tau == 100] > 0).all()


def test_recipe_rejects_one_rollout_in_one_line(tmp_path):
    result = run_recipe(tmp_path / "bad", "rollouts=1")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "value_headroom: error: config: need rollouts >= 2, worlds >= 2, stride >= 1 and processes >= 1, got 1, 6, 5 and 2"]
    assert not (tmp_path / "bad" / "results.json").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (([1.0, 2.0], [[1.0], [2.0]], [1, 1], [0, 1]), "n >= 2 rollouts"),
        (([1.0], [[1.0, 2.0], [2.0, 3.0]], [1, 1], [0, 1]), "lengths differ"),
        (([1.0, 2.0], [[1.0, 2.0], [2.0, 3.0]], [1, 1], [0, 0]), "at least two worlds"),
        (([1.0, 2.0], [[1.0, 2.0], [2.0, 3.0]], [1, 2], [0, 1]), "time left 1 is seen in world 0 only"),
    ],
)
def test_return_headroom_rejects_what_it_cannot_score(args, message):
    with pytest.raises(ValueError, match=message):
        return_headroom(*args)
