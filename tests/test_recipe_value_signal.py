"""recipes/value_signal.py end to end, small: its gains follow from its own MSEs, the worlds are disjoint,
the real floor plans are left out in turn (Time-only's error on a held-out plan is exactly that of the
other plans' returns) or skipped with a line where absent, and a bad config is one line and exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from opere_rl import keys
from opere_rl.envs import TargetPolicy
from opere_rl.envs.simulate import WorldEpisode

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


def recipe_module():
    sys.path.insert(0, str(ROOT / "recipes"))
    import value_signal

    return value_signal


def config(*overrides: str):
    from omegaconf import OmegaConf

    return OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "value_signal.yaml"), OmegaConf.from_dotlist(list(overrides)))


def test_training_and_test_worlds_are_disjoint() -> None:
    value_signal = recipe_module()
    cfg = config("seed=3")
    train, test = value_signal.worlds(cfg)
    assert len(train) == cfg.train_worlds and len(test) == cfg.test_worlds and not set(train) & set(test)
    assert all(3000 <= w < 4000 for w in train + test)  # run 3's block: no other run's worlds


def test_bad_subsets_are_one_line_and_exit_2(tmp_path: Path) -> None:
    result = run_recipe(tmp_path / "bad", "subsets=[3,60]")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "value_signal: error: subsets: subsets must be training-world counts in [2, train_worlds=6], got [3, 60]"]
    assert not (tmp_path / "bad" / "results.json").exists() and not (tmp_path / "bad" / "figures").exists()


PLAN_RUN = ["envs=[kth]", "plans.names=[50052748,50052749,50052750]", "plans.subsets=[1,2]", "plans.test_starts=2",
            "plans.folds=3"]


def test_floor_plans_are_left_out_in_turn_and_the_plan_gain_is_the_mean_of_the_plans(tmp_path: Path, shared_data: Path) -> None:
    out = tmp_path / "plans"
    result = run_recipe(out, *PLAN_RUN)
    assert result.returncode == 0, result.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    signal = results["signal"]["kth"]
    assert results["skipped"] == {} and list(signal) == ["Time-only", "Coverage-only", "Map-statistics"]
    for by_subset in signal.values():
        assert list(by_subset) == ["1", "2"]
        for entry in by_subset.values():
            assert len(entry["per_plan"]) == 3 and len(entry["alpha"]) == 3  # one fit per fold of one plan
            assert entry["gain"] == pytest.approx(sum(entry["per_plan"]) / 3, rel=1e-9, abs=1e-12)
            assert entry["ci"][0] <= entry["ci"][1]
    assert signal["Time-only"]["2"]["per_plan"] == [0.0, 0.0, 0.0]
    text = (out / "results.md").read_text()
    assert "| kth | Map-statistics |" in text and "2 starts per plan" in text and "3 plans in 3 folds" in text
    assert (out / "figures" / "value_signal.png").stat().st_size > 10_000


def test_a_held_out_plan_is_predicted_from_the_other_plans_only() -> None:
    """Three "plans" whose every return is a constant of its own (0, 10, 40): Time-only fitted without plan p
    predicts the mean of the other two at every step, so its MSE on p is exactly (c_p − that mean)²; any of
    p's own rows in the fit would lower it."""
    value_signal = recipe_module()
    cfg = config("plans.folds=3", "plans.names=[a,b,c]", "plans.subsets=[2]", "folds=2", "n_bootstrap=20")
    episode = value_signal.simulate(config("env.max_steps=6", "processes=1", "progress=false"), "cave",
                                    [WorldEpisode(0, TargetPolicy(), 0)])[0]

    def constant(c: float) -> list:
        trajectories = []
        for _ in range(2):
            t = episode.clone()
            t.set(keys.MC_RETURN, torch.full_like(t.get(keys.MC_RETURN), c))
            trajectories.append(t)
        return trajectories

    levels = [0.0, 10.0, 40.0]
    scores = value_signal.plan_scores(cfg, [(constant(c), constant(c)) for c in levels])
    others = [(sum(levels) - c) / 2 for c in levels]
    expected = sum((c - o) ** 2 for c, o in zip(levels, others)) / 3
    assert scores["Time-only"][2]["mse"] == pytest.approx(expected)


def test_absent_floor_plans_are_skipped_with_a_line(tmp_path: Path) -> None:
    out = tmp_path / "absent"
    result = run_recipe(out, "envs=[kth,cave]", f"plans.folder={tmp_path / 'nowhere'}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "value_signal: kth skipped: no floor plans" in result.stderr
    results = json.loads((out / "results.json").read_text())
    assert list(results["signal"]) == ["cave"] and "nowhere" in results["skipped"]["kth"]


def test_bad_plan_folds_are_one_line_and_exit_2(tmp_path: Path) -> None:
    result = run_recipe(tmp_path / "bad", "envs=[kth]", "plans.folds=9")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["value_signal: error: plans.folds: plans.folds must be in [2, 8 plans], got 9"]


@pytest.mark.parametrize("override, key", [("subsets=[2.5,3]", "subsets"), ("test_worlds=true", "config"),
                                           ("folds=2.5", "config"), ("n_bootstrap=true", "config")])
def test_counts_must_be_integers_not_yaml_booleans_or_fractions(override: str, key: str) -> None:
    from omegaconf import OmegaConf

    from opere_rl.errors import OpereError

    sys.path.insert(0, str(ROOT / "recipes"))
    import value_signal

    cfg = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "value_signal.yaml"), OmegaConf.from_dotlist([override]))
    with pytest.raises(OpereError, match=f"^{key}: "):
        value_signal.check_config(cfg)
