"""recipes/opere_mc_td.py end to end on a tiny config: the results.json shape, tables recomputed
from the saved predictions, resume at the first unfinished stage, same seed → same results, bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "opere_mc_td.py"
TINY = [
    "envs=[corridor,cave]", "num_seeds=2", "threads=1", "progress=false",
    "data.train_episodes=1", "data.test_episodes=1", "data.gamma=0.9", "env.max_steps=8",
    "model.hidden=16", "train.epochs=1", "train.batch_size=4", "baselines.bc_epochs=2",
    "regret.per_episode=2", "regret.rollouts=1", "regret.horizon=3", "regret.min_margin=0.0", "closed_loop.steps=4",
]
METHODS = ["IS", "FQE", "DICE", "Ours"]
PLANNERS = ["Frontier", "IS", "FQE", "DICE", "Ours"]


def run_recipe(output_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(RECIPE), *TINY, f"output_dir={output_dir}", *overrides],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=900,
    )


@pytest.fixture(scope="module")
def first_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("recipe") / "run"
    result = run_recipe(out)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def is_stat(value) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(isinstance(v, float) and math.isfinite(v) for v in value)


def test_results_have_the_papers_table_shape(first_run: Path) -> None:
    results = json.loads((first_run / "results.json").read_text())
    assert set(results) == {"table1", "table2", "table3", "table4", "config", "seconds"}
    for table in ("table1", "table2", "table3", "table4"):
        assert list(results[table]) == ["corridor", "cave"]
    for env in ("corridor", "cave"):
        assert list(results["table1"][env]) == METHODS
        assert all(is_stat(results["table1"][env][m][k]) for m in METHODS for k in ("nrmse", "r2"))
        assert list(results["table2"][env]) == PLANNERS
        assert all(is_stat(results["table2"][env][p]) and 0 <= results["table2"][env][p][0] <= 1 for p in PLANNERS)
        assert list(results["table3"][env]) == PLANNERS
        for p in PLANNERS:
            for sensor in ("camera", "lidar"):
                stat = results["table3"][env][p][sensor]
                assert is_stat(stat) and 0 < stat[0] <= 1
        assert list(results["table4"][env]) == ["w/o TD", "w/ TD", "single network"]
    assert results["config"]["data"]["gamma"] == 0.9 and results["seconds"] > 0
    for name in ("results.md", "figures/value_vs_exploration.png", "figures/closed_loop_coverage.png", ".hydra/config.yaml"):
        assert (first_run / name).is_file(), name
    assert any((first_run / "logs").rglob("*.csv"))
    assert "## Do the paper's claims hold here?" in (first_run / "results.md").read_text()


def test_tables_recomputed_from_the_saved_predictions(first_run: Path) -> None:
    """Second path: NRMSE, R² and regret by hand (numpy) from each run's stage files, then mean and sample std."""
    results = json.loads((first_run / "results.json").read_text())
    for env in ("corridor", "cave"):
        nrmses, r2s, regrets = [], [], []
        for seed in (0, 1):
            run = first_run / "runs" / env / f"seed_{seed}"
            p = torch.load(run / "predictions.pt", weights_only=False)
            pred, truth = p["Ours"].double().numpy(), p["truth"].double().numpy()
            rmse = np.sqrt(np.mean((pred - truth) ** 2))
            nrmses.append(rmse / (truth.max() - truth.min()))
            r2s.append(1 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2))
            regret = json.loads((run / "regret.json").read_text())
            regrets.append(np.mean(np.array(regret["picks"]["FQE"]) != np.array(regret["expert"])))
        for stat, values in ((results["table1"][env]["Ours"]["nrmse"], nrmses), (results["table1"][env]["Ours"]["r2"], r2s),
                             (results["table4"][env]["w/ TD"]["nrmse"], nrmses), (results["table2"][env]["FQE"], regrets)):
            np.testing.assert_allclose(stat, [np.mean(values), np.std(values, ddof=1)], atol=1e-5)


def test_resume_reruns_only_unfinished_stages_and_same_seed_same_results(first_run: Path, tmp_path: Path) -> None:
    run = first_run / "runs" / "cave" / "seed_1"
    kept = {path: path.stat().st_mtime_ns for path in (run / "predictions.pt", run / "checkpoints" / "ours.pt", run / "decisions.pt")}
    before = json.loads((first_run / "results.json").read_text())
    (run / "closed_loop.json").unlink()  # as if interrupted during the closed-loop stage
    (first_run / "results.json").unlink()
    result = run_recipe(first_run)
    assert result.returncode == 0, result.stderr[-3000:]
    assert all(path.stat().st_mtime_ns == mtime for path, mtime in kept.items())
    assert (run / "closed_loop.json").is_file()
    resumed = json.loads((first_run / "results.json").read_text())
    fresh = run_recipe(tmp_path / "again")
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    again = json.loads((tmp_path / "again" / "results.json").read_text())
    for other in (resumed, again):
        for table in ("table1", "table2", "table3", "table4"):
            assert other[table] == before[table], table


def test_bad_config_is_one_line_and_exit_2(tmp_path: Path) -> None:
    result = run_recipe(tmp_path / "bad", "envs=[moon]")
    assert result.returncode == 2
    assert "opere_mc_td: error:" in result.stderr and "moon" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "bad" / "results.json").exists() and not (tmp_path / "bad" / "runs").exists()


def test_runs_under_torchrun_with_two_ranks(tmp_path: Path) -> None:
    """`torchrun --nproc-per-node 2 recipes/opere_mc_td.py`: DDP training over two gloo ranks, rank 0 writes."""
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29531", str(RECIPE),
               *TINY, "envs=[cave]", "num_seeds=1", f"output_dir={out}"]
    result = subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert list(results["table1"]) == ["cave"] and all(is_stat(results["table1"]["cave"][m]["nrmse"]) for m in METHODS)
    assert sorted(p.name for p in (out / "runs" / "cave" / "seed_0" / "checkpoints").iterdir()) == [
        "dice.pt", "fqe.pt", "is.pt", "ours.pt", "single.pt"]
    assert result.stdout.count("results in") == 1  # only rank 0 reports
