"""recipes/opere_mc_td.py under the site protocol (the default, the paper's) on a tiny config: the tables at the
site with the Pose baseline, missions at the site from its one start, and no test mission's seed or data in
training or any choice (a second run with another test set makes every choice the same)."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.data import load_dataset, with_time_left
from opere_rl.envs.simulate import episode_seed
from opere_rl.envs.sites import mission_reset_seeds, site_seed
from tests.test_recipe_opere import run_opere_mc_td

TINY = [
    "envs=[cave]", "num_seeds=2", "threads=1", "progress=false", "site.budget=8", "site.behaviour_missions=3",
    "site.validation_missions=2", "site.test_missions=2", "site.closed_loop_missions=2", "data.gamma=0.9",
    "online.lr=[0.0,1.0e-4]", "online.trainable=[all,head]", "model.hidden=16", "train.epochs=1", "train.batch_size=4",
    "baselines.bc_epochs=2", "regret.per_episode=2", "regret.rollouts=1", "regret.horizon=3", "regret.min_margin=0.0",
]
METHODS = ["IS", "FQE", "DICE", "Ours", "Time-only", "Coverage-only", "Pose"]
PLANNERS = ["Frontier", "Nearest-frontier", "IS", "FQE", "DICE", "Ours"]


run_recipe = functools.partial(run_opere_mc_td, TINY)


@pytest.fixture(scope="module")
def site_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site") / "run"
    result = run_recipe(out)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def missions(folder: Path) -> list:
    """The missions [T] of a simulated split folder, in order."""
    data = load_dataset(folder / "dataset").storage[:]
    episode = data.get(keys.EPISODE)
    return [data[episode == e] for e in torch.unique(episode)]


def test_the_tables_at_the_site(site_run: Path) -> None:
    results = json.loads((site_run / "results.json").read_text())
    assert list(results)[0] == "protocol" and results["protocol"] == "site"
    assert {"table1", "table2", "table3", "table4"} <= set(results) and "table1_kth" not in results
    assert list(results["table1"]["cave"]) == METHODS and "Pose" in results["table4"]["cave"] and "Pose" in results["table2"]["cave"]
    nrmse = []  # Table 1's Pose column by hand from the saved predictions
    for seed in (0, 1):
        p = torch.load(site_run / "runs" / "cave" / f"seed_{seed}" / "predictions.pt", weights_only=True)
        pred, truth = p["Pose"].double().numpy(), p["truth"].double().numpy()
        nrmse.append(np.sqrt(np.mean((pred - truth) ** 2)) / (truth.max() - truth.min()))
    np.testing.assert_allclose(results["table1"]["cave"]["Pose"]["nrmse"], [np.mean(nrmse), np.std(nrmse, ddof=1)], atol=1e-5)
    assert list(results["table3"]["cave"]) == PLANNERS
    assert "at the site" in next(iter(c for c in results["claims"] if "LiDAR AUC" in c))
    assert "sites explored before" in (site_run / "results.md").read_text()


def test_missions_at_the_site_from_its_one_start(site_run: Path) -> None:
    """Every split's missions are the site's: the recorded world, their count, the budget binding (8 decisions
    each), one start pose; the closed loop flies site.closed_loop_missions missions per planner from it, each
    with its time to 70 % LiDAR coverage read off its own curve (censored at the 4 s budget)."""
    results = json.loads((site_run / "results.json").read_text())
    for seed in (0, 1):
        record, run = results["worlds"]["cave"][seed], site_run / "runs" / "cave" / f"seed_{seed}"
        assert record["site"] == site_seed(seed) and record["budget"] == 8 and record["starts"] == "fixed"
        starts = []
        for split, count in (("train", 3), ("validation", 2), ("test", 2)):
            episodes = missions(run / f"{split}_site")
            assert len(episodes) == count and all(e.shape[0] == 8 for e in episodes)
            starts += [e.get(keys.POSE)[0] for e in episodes]
        assert all(torch.equal(starts[0], s) for s in starts[1:])
        loop = json.loads((run / "closed_loop.json").read_text())
        assert len(loop["missions"]) == 2 and all(set(m) == set(PLANNERS) for m in loop["missions"])
        for mission in (m[p] for m in loop["missions"] for p in PLANNERS):
            lidar = np.asarray(mission["lidar"])
            assert len(lidar) == 9 and lidar[0] == loop["missions"][0]["Frontier"]["lidar"][0]
            reached = np.flatnonzero(lidar >= 0.7)
            assert mission["lidar_time_to_70"] == pytest.approx(0.5 * (reached[0] if reached.size else 8))


def test_each_missions_next_state_is_its_following_state(site_run: Path) -> None:
    """In every mission the value inputs under "next" of step t are step t + 1's own (pixels, map image, time left),
    bit for bit: what lets the online adapter's TD(λ) window run as one pass over its states
    (:meth:`~opere_rl.online.OnlineTDAdapter._chained`)."""
    inputs = (keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT)
    for split in ("train", "validation", "test"):
        for episode in missions(site_run / "runs" / "cave" / "seed_0" / f"{split}_site"):
            episode = with_time_left(episode, 8)  # as the recipe loads it, at the tiny budget
            for key in inputs:
                assert torch.equal(episode.get((keys.NEXT, key))[:-1], episode.get(key)[1:]), (split, key)


def test_no_test_mission_reaches_training_or_any_choice(site_run: Path, tmp_path: Path) -> None:
    """The test missions' reset seeds are none of training's, validation's or the closed loop's; and a run whose
    test set is another (3 missions, not 2) simulates the same training and validation missions, trains the same
    models, chooses the same epochs and online setting and keeps the same planner margins: nothing of the test
    missions reaches a choice. Its first two test missions are the first run's (their seeds are their own)."""
    seeds = mission_reset_seeds(0, {"train": 3, "validation": 2, "test": 3, "closed_loop": 2})
    assert not set(seeds["test"]) & (set(seeds["train"]) | set(seeds["validation"]) | set(seeds["closed_loop"]))
    assert seeds["test"][:2] == [episode_seed(500_000, i) for i in range(2)]

    other = tmp_path / "other_test_set"
    result = run_recipe(other, "num_seeds=1", "site.test_missions=3")
    assert result.returncode == 0, result.stderr[-3000:]
    first, second = site_run / "runs" / "cave" / "seed_0", other / "runs" / "cave" / "seed_0"
    for split in ("train_site", "validation_site"):
        for a, b in zip(missions(first / split), missions(second / split), strict=True):
            assert torch.equal(a.get(keys.ACTION), b.get(keys.ACTION)) and torch.equal(a.get(keys.PIXELS), b.get(keys.PIXELS))
    for name in ("ours", "single", "is", "fqe", "dice"):
        a, b = (torch.load(run / "checkpoints" / f"{name}.pt", weights_only=True) for run in (first, second))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert json.loads((first / "tuning.json").read_text()) == json.loads((second / "tuning.json").read_text())
    hysteresis = [json.loads((run / "closed_loop.json").read_text())["hysteresis"] for run in (first, second)]
    assert hysteresis[0] == hysteresis[1]
    tests = missions(first / "test_site"), missions(second / "test_site")
    assert len(tests[1]) == 3 and all(torch.equal(a.get(keys.ACTION), b.get(keys.ACTION)) for a, b in zip(*tests))
