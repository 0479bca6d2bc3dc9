"""recipes/site_missions.py end to end, small: its first n behaviour missions are the ones the default recipe
simulates at that site with n missions, Time-only's NRMSE and Pose's gain follow from the simulated missions
recomputed on a second path, and a bad config is one line and exit 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from opere_rl import keys
from opere_rl.data import load_dataset, select_episodes
from opere_rl.envs import TargetPolicy
from opere_rl.metrics import claim_verdict, nrmse
from opere_rl.predictors import PosePredictor, TimeOnlyPredictor

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["envs=[room]", "num_seeds=2", "counts=[2,3]", "site.validation_missions=1", "site.test_missions=2",
         "site.budget=12", "train.epochs=1", "workers=1", "progress=false"]


def run_recipe(out: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "recipes" / "site_missions.py"), *SMALL, *overrides, f"output_dir={out}"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)


def recipe_modules():
    sys.path.insert(0, str(ROOT / "recipes"))
    import opere_mc_td_utils

    return opere_mc_td_utils


def stored(out: Path, seed: int, split: str):
    return load_dataset(out / "runs" / "room" / f"seed_{seed}" / f"{split}_site" / "dataset").storage[:]


def first_episodes(data, n: int):
    """The rows of ``data``'s first n episode ids (by id, not by position)."""
    return select_episodes(data, torch.unique(data.get(keys.EPISODE))[:n])


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site_missions") / "run"
    result = run_recipe(out)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_first_missions_are_the_defaults_missions(small_run: Path, tmp_path: Path) -> None:
    """The study's first 2 behaviour missions at site 5 are the default recipe's, simulated by its own code with 2."""
    utils = recipe_modules()
    base = OmegaConf.load(ROOT / "recipes" / "opere_mc_td.yaml")
    cfg = OmegaConf.merge(base, OmegaConf.load(ROOT / "recipes" / "preset" / "default.yaml"),
                          OmegaConf.from_dotlist([o for o in SMALL if o.startswith("site.")] + ["site.behaviour_missions=2",
                                                                                                "progress=false"]))
    folder = utils.RunFolder(tmp_path / "default", "room", 5)
    default = utils.datasets(cfg, folder, utils.run_layout(cfg, "room", 5), TargetPolicy())["train"]
    study = first_episodes(stored(small_run, 5, "train"), 2)
    assert study.shape == default.shape and len(torch.unique(stored(small_run, 5, "train").get(keys.EPISODE))) == 3
    for key in (keys.PIXELS, keys.MAP_IMAGE, keys.ACTION, keys.MC_RETURN, keys.STEP):
        assert torch.equal(study.get(key), default.get(key)), key


def test_baseline_figures_follow_from_the_missions(small_run: Path) -> None:
    results = json.loads((small_run / "results.json").read_text())["missions"]["room"]
    assert list(results) == ["2", "3"]
    for n in (2, 3):
        entry = results[str(n)]
        assert list(entry) == ["Ours", "Coverage-only", "Pose", "Time-only"]
        nrmses, gains = [], []
        for seed in (5, 6):
            train, test = first_episodes(stored(small_run, seed, "train"), n), stored(small_run, seed, "test")
            truth = test.get(keys.MC_RETURN)[:, 0].double()
            time_only = TimeOnlyPredictor().fit(train).predict(test).double()
            pose = PosePredictor().fit(train).predict(test).double()
            nrmses.append(nrmse(time_only, truth))
            gains.append(1 - float(((pose - truth) ** 2).sum() / ((time_only - truth) ** 2).sum()))
        assert entry["Time-only"]["nrmse"] == pytest.approx(sum(nrmses) / 2, rel=1e-6)
        assert entry["Time-only"]["gain"] is None and entry["Time-only"]["ci"] is None
        assert entry["Pose"]["gain"] == pytest.approx(sum(gains) / 2, rel=1e-5, abs=1e-7)
        low, high = entry["Pose"]["ci"]
        assert low <= high and entry["Pose"]["verdict"] == claim_verdict([low, high], lower_is_better=False)
        assert len(entry["Ours"]["epochs"]) == 2 and all(e in (0, 1) for e in entry["Ours"]["epochs"])
        # Ours' test gain recorded after each epoch, at the epoch validation chose, is the kept model's gain; at
        # epoch 0 (b(τ) alone, measured before training) it is Time-only's prediction, so its gain is 0
        per_epoch = entry["Ours"]["epoch_gains"]
        assert [len(g) for g in per_epoch] == [2, 2] and [g[0] for g in per_epoch] == pytest.approx([0.0, 0.0], abs=1e-6)
        assert sum(g[e] for g, e in zip(per_epoch, entry["Ours"]["epochs"])) / 2 == pytest.approx(entry["Ours"]["gain"], abs=1e-6)
        assert entry["Ours"]["best_epoch_gain"] == pytest.approx(sum(max(g) for g in per_epoch) / 2)
    text = (small_run / "results.md").read_text()
    assert "| room | Ours |" in text and "3 missions" in text
    assert (small_run / "figures" / "site_missions.png").stat().st_size > 10_000


@pytest.mark.parametrize("override, line", [
    ("counts=[3,2]", "counts: counts must be increasing mission counts >= 2, got [3, 2]"),
    ("counts=[true,3]", "counts: counts must be increasing mission counts >= 2, got [True, 3]"),
    ("site.test_missions=true",
     "config: num_seeds, workers, threads, site.validation_missions and site.test_missions must be integers >= 1"),
    ("train.image_shift=-1", "train.image_shift: train.image_shift must be an integer >= 0 (pixels; 0: no shift), got -1"),
])
def test_bad_settings_are_one_line_and_exit_2(tmp_path: Path, override: str, line: str) -> None:
    result = run_recipe(tmp_path / "bad", override)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"site_missions: error: {line}"]
    assert not (tmp_path / "bad" / "results.json").exists() and not (tmp_path / "bad" / "runs").exists()
