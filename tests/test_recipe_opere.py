"""recipes/opere_mc_td.py end to end on a tiny config of the transfer protocol (a building never seen): the
results.json shape, tables and intervals recomputed from the saved predictions, world splits, resume at the
first unfinished stage, bad input, torchrun (same seed → same results: tests/test_kill_resume.py; the site
protocol, the default: tests/test_recipe_site.py)."""

from __future__ import annotations

import functools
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
sys.path.insert(0, str(RECIPE.parent))
from shared_data import floor_plan_folder  # noqa: E402  (where the recipe itself looks for the plans)

#: The tiny config's KTH plan: a separate test set where the shared data holds it, left out (no table) where not.
KTH_PLAN = "50052751"
HAS_KTH = (floor_plan_folder(None) / KTH_PLAN / "occ_map.npy").is_file()
KTH_TABLES = {"table1_kth", "table3_kth"} if HAS_KTH else set()
TINY = [
    "protocol=transfer", "envs=[corridor,cave]", "num_seeds=2", "threads=1", "progress=false", "worlds.train=2", f"kth.plans=[{KTH_PLAN}]",
    "data.train_episodes=1", "data.validation_episodes=2", "data.test_episodes=1", "data.gamma=0.9", "env.max_steps=8",
    "online.lr=[0.0,1.0e-4]", "online.trainable=[all,head]",
    "model.hidden=16", "train.epochs=1", "train.batch_size=4", "baselines.bc_epochs=2",
    "regret.per_episode=2", "regret.rollouts=1", "regret.horizon=3", "regret.min_margin=0.0", "closed_loop.steps=4",
]
METHODS = ["IS", "FQE", "DICE", "Ours", "Time-only", "Coverage-only"]
PLANNERS = ["Frontier", "Nearest-frontier", "IS", "FQE", "DICE", "Ours"]
PICKERS = [*PLANNERS, "Time-only", "Coverage-only"]
ABLATIONS = ["w/o TD", "w/ TD", "single network", "Time-only", "Coverage-only"]
LOOP = ["lidar", "camera", "lidar_auc", "camera_auc", "lidar_time_to_70", "goal_switches", "stalls", "reversals", "revisits"]


def run_opere_mc_td(config: list[str], output_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    """recipes/opere_mc_td.py with the overrides ``config`` then ``overrides``, writing to ``output_dir``, on one
    torch thread; its output captured."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(RECIPE), *config, f"output_dir={output_dir}", *overrides],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=900,
    )


run_recipe = functools.partial(run_opere_mc_td, TINY)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("recipe") / "run"
    result = run_recipe(out)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def is_stat(value) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(isinstance(v, float) and math.isfinite(v) for v in value)


def is_interval(cell: dict, stat: list) -> bool:
    """{"mean", "ci": [lo, hi]} beside [mean, std]: the same mean, a finite ordered interval."""
    low, high = cell["ci"]
    return cell["mean"] == pytest.approx(stat[0], abs=1e-5) and math.isfinite(low) and low <= high


def load_stage(path: Path):
    return torch.load(path, weights_only=True)  # stage outputs never need pickle


def test_results_have_the_papers_table_shape(first_run: Path) -> None:
    results = json.loads((first_run / "results.json").read_text())
    tables = {"table1", "table2", "table3", "table4"} | KTH_TABLES
    assert set(results) == tables | {"protocol", "claims", "tuning", "worlds", "config", "seconds", "drift", "departure", "offset", "stages"}
    assert results["protocol"] == "transfer" and list(results)[0] == "protocol"
    for env in ("corridor", "cave"):  # each run's seconds per stage and per model trained
        assert all({"data", "training", "training: ours", "training: dice", "closed loop"} <= set(run["seconds"]) for run in results["stages"][env])
    for table in tables:
        assert list(results[table]) == ["corridor", "cave"]
    for env in ("corridor", "cave"):
        for table, rows in (("table1", METHODS), ("table4", ABLATIONS), *((("table1_kth", METHODS),) if HAS_KTH else ())):
            assert list(results[table][env]) == rows
            for m in rows:
                for k in ("nrmse", "r2"):
                    assert is_stat(results[table][env][m][k]) and is_interval(results[table][env][m][f"{k}_ci"], results[table][env][m][k])
        assert list(results["table2"][env]) == PICKERS
        for p in PICKERS:
            cell = results["table2"][env][p]
            assert is_stat(cell["regret"]) and 0 <= cell["regret"][0] <= 1 and is_interval(cell["regret_ci"], cell["regret"])
        for table in ("table3", *(("table3_kth",) if HAS_KTH else ())):
            assert list(results[table][env]) == PLANNERS
            for p in PLANNERS:
                for key in LOOP:
                    assert is_stat(results[table][env][p][key]) and is_interval(results[table][env][p][f"{key}_ci"], results[table][env][p][key])
                assert 0 < results[table][env][p]["lidar"][0] <= 1 and results[table][env][p]["stalls"][0] >= 0
        drift = results["drift"][env]
        assert all(is_stat(drift[k]) and is_interval(drift[f"{k}_ci"], drift[k]) for k in ("truth", "w/o TD", "Ours", "shift"))
        assert drift["shift"][0] == pytest.approx(drift["Ours"][0] - drift["w/o TD"][0], abs=1e-4)  # a mean of differences
        departure = results["departure"][env]
        assert [k for k in departure if not k.endswith("_ci")] == ["truth", "IS", "FQE", "DICE", "Ours", "single network"]
        assert all(is_stat(departure[k]) and is_interval(departure[f"{k}_ci"], departure[k]) for k in ("truth", "FQE", "Ours"))
        for name in ("truth", "FQE"):  # mean over seeds of each run's mean |x − Time-only|, read from the stage files
            runs = [load_stage(first_run / "runs" / env / f"seed_{seed}" / "predictions.pt") for seed in range(2)]
            by_hand = np.mean([float((run[name].double() - run["Time-only"].double()).abs().mean()) for run in runs])
            assert departure[name][0] == pytest.approx(by_hand, abs=1e-5), name
        offset = results["offset"][env]
        assert [k for k in offset if not k.endswith("_ci") and not k.endswith(" share")] == [
            "IS", "FQE", "DICE", "Ours", "single network", "Time-only", "Coverage-only"]
        runs = [load_stage(first_run / "runs" / env / f"seed_{seed}" / "predictions.pt") for seed in range(2)]
        for name in ("FQE", "Time-only"):  # each run's mean error and its squared share of the MSE, by hand
            errors = [run[name].double() - run["truth"].double() for run in runs]
            assert offset[name][0] == pytest.approx(np.mean([float(e.mean()) for e in errors]), abs=1e-5), name
            share = np.mean([float(e.mean() ** 2 / (e ** 2).mean()) for e in errors])
            assert offset[f"{name} share"][0] == pytest.approx(share, abs=1e-6) and 0 <= share <= 1, name
        for claim, per_env in results["claims"].items():
            assert per_env[env]["verdict"] in ("holds", "does not hold", "cannot tell"), claim
    assert results["config"]["data"]["gamma"] == 0.9 and results["seconds"] > 0
    for name in ("results.md", "figures/value_vs_exploration.png", "figures/closed_loop_coverage.png", ".hydra/config.yaml"):
        assert (first_run / name).is_file(), name
    assert any((first_run / "logs").rglob("*.csv"))
    assert "## Claims" in (first_run / "results.md").read_text()


def test_worlds_are_split_and_settings_chosen_on_validation_worlds(first_run: Path) -> None:
    results = json.loads((first_run / "results.json").read_text())
    seen: dict[str, set] = {"train": set(), "validation": set(), "test": set()}
    for env in ("corridor", "cave"):
        for seed, (worlds, tuned) in enumerate(zip(results["worlds"][env], results["tuning"][env])):
            assert len(worlds["train"]) == 2 and worlds["kth"] == (KTH_PLAN if HAS_KTH else None)
            for split in seen:
                seen[split] |= set(worlds[split])
            scores = tuned["validation_nrmse_by_online_setting"]
            grid = {"none", *(f"lr 0.0001, {t}{lam}" for t in ("all", "head") for lam in ("", ", λ 0.9"))}
            assert set(scores) == grid == set(tuned["validation_mean_shift_by_online_setting"])
            per_episode = tuned["validation_nrmse_by_online_setting_and_episode"]
            assert set(per_episode) == grid and all(len(v) == 2 for v in per_episode.values())  # two validation episodes
            # online.min_gain 0.05: adaptation must beat none by 5 % overall, and be no worse on either episode
            passing = {n: v for n, v in scores.items() if n != "none" and v <= 0.95 * scores["none"]
                       and all(a <= b for a, b in zip(per_episode[n], per_episode["none"]))}
            best = min(passing, key=passing.get) if passing else "none"
            assert tuned["online"] == {"lr": 0.0 if best == "none" else 1e-4, "trainable": "head" if "head" in best else "all",
                                       "anchor": 0.0, "lmbda": 0.9 if "λ" in best else 0.0}
            curves = json.loads((first_run / "runs" / env / f"seed_{seed}" / "checkpoints" / "validation_curves.json").read_text())
            assert all(len(curve) == 2 for curve in curves.values())  # before training (the time baseline alone) and after epoch 1
            assert tuned["epochs"] == {name: int(np.argmin(curve)) for name, curve in curves.items()}
            assert set(tuned["epochs"]) == {"Ours", "single network", "IS", "FQE", "DICE"}  # every estimator's epoch on validation
    assert not (seen["train"] & seen["test"]) and not (seen["train"] & seen["validation"]) and not (seen["validation"] & seen["test"])


def test_tables_recomputed_from_the_saved_predictions(first_run: Path) -> None:
    """Second path: NRMSE, R², regret and LiDAR AUC by hand (numpy) from each run's stage files, then mean and
    sample std; the NRMSE interval by resampling seeds and then episodes, and the verdict from the paired interval."""
    from opere_rl.metrics import bootstrap_interval

    results = json.loads((first_run / "results.json").read_text())
    for env in ("corridor", "cave"):
        nrmses, r2s, regrets, aucs, groups = [], [], [], [], []
        for seed in (0, 1):
            run = first_run / "runs" / env / f"seed_{seed}"
            p = load_stage(run / "predictions.pt")
            pred, truth, base = p["Ours"].double().numpy(), p["truth"].double().numpy(), p["Time-only"].double().numpy()
            episode = p["episode"].numpy()
            rmse = np.sqrt(np.mean((pred - truth) ** 2))
            nrmses.append(rmse / (truth.max() - truth.min()))
            r2s.append(1 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2))
            groups.append([(pred[episode == e], truth[episode == e], base[episode == e]) for e in np.unique(episode)])
            regret = json.loads((run / "regret.json").read_text())
            regrets.append(np.mean(np.array(regret["picks"]["FQE"]) != np.array(regret["expert"])))
            lidar = np.array(json.loads((run / "closed_loop.json").read_text())["missions"][0]["Ours"]["lidar"])
            aucs.append(0.5 * np.sum((lidar[1:] + lidar[:-1]) / 2))
        for stat, values in ((results["table1"][env]["Ours"]["nrmse"], nrmses), (results["table1"][env]["Ours"]["r2"], r2s),
                             (results["table4"][env]["w/ TD"]["nrmse"], nrmses), (results["table2"][env]["FQE"]["regret"], regrets),
                             (results["table3"][env]["Ours"]["lidar_auc"], aucs)):
            np.testing.assert_allclose(stat, [np.mean(values), np.std(values, ddof=1)], atol=1e-5)

        def by_hand(units, column=0):
            pred, truth = np.concatenate([u[column] for u in units]), np.concatenate([u[1] for u in units])
            return float(np.sqrt(np.mean((pred - truth) ** 2)) / (truth.max() - truth.min())) if truth.max() > truth.min() else None

        np.testing.assert_allclose(results["table1"][env]["Ours"]["nrmse_ci"]["ci"], bootstrap_interval(groups, by_hand), atol=1e-5)
        claim = results["claims"]["Ours predicts better than Time-only (NRMSE)"][env]
        difference = bootstrap_interval(groups, lambda u: None if by_hand(u) is None else by_hand(u) - by_hand(u, 2))
        np.testing.assert_allclose(claim["nrmse_difference"]["ci"], difference, atol=1e-5)
        expected = "holds" if difference[1] < 0 else "does not hold" if difference[0] > 0 else "cannot tell"
        assert claim["verdict"] == expected


def test_learned_planners_hysteresis_is_in_their_own_units(first_run: Path) -> None:
    """closed_loop.hysteresis × the std of each learned planner's own state values on the training states: for
    Ours recomputed from its checkpoint and the training worlds' datasets; none for the planners that keep
    their goal themselves; the same margins on the KTH plan."""
    from opere_rl.data import load_dataset, with_time_left
    from opere_rl.modules import make_value_ensemble

    run = first_run / "runs" / "cave" / "seed_0"
    loop = json.loads((run / "closed_loop.json").read_text())
    assert set(loop["hysteresis"]) == {"IS", "FQE", "DICE", "Ours"}
    if HAS_KTH:
        assert loop["hysteresis"] == json.loads((run / "kth_closed_loop.json").read_text())["hysteresis"]
    else:  # no plan: no KTH closed loop
        assert not (run / "kth_closed_loop.json").exists()
    assert all(math.isfinite(m) and m > 0 for m in loop["hysteresis"].values())
    train = torch.cat([with_time_left(load_dataset(folder / "dataset").storage[:], 8) for folder in sorted(run.glob("train_w*"))])
    ours = make_value_ensemble(2, horizon=8, hidden=16)
    ours.load_state_dict(torch.load(run / "checkpoints" / "ours.pt", weights_only=True))
    with torch.no_grad():
        values = ours.eval()(train.select(*ours.in_keys).to_tensordict())["state_value"][:, 0].double()
    assert loop["hysteresis"]["Ours"] == pytest.approx(0.1 * float(values.std()), rel=1e-4)


def test_resume_reruns_only_unfinished_stages_to_the_same_results(first_run: Path) -> None:
    """An interrupted closed-loop stage is recomputed, every finished stage kept, the results unchanged. (That a
    fresh run with the same seed gives the same results is test_kill_resume's uninterrupted-against-resumed check.)"""
    run = first_run / "runs" / "cave" / "seed_1"
    kept = {path: path.stat().st_mtime_ns for path in (run / "predictions.pt", run / "checkpoints" / "ours.pt", run / "decisions.pt", run / "tuning.json")}
    before = json.loads((first_run / "results.json").read_text())
    (run / "closed_loop.json").unlink()  # as if interrupted during the closed-loop stage
    (first_run / "results.json").unlink()
    result = run_recipe(first_run)
    assert result.returncode == 0, result.stderr[-3000:]
    assert all(path.stat().st_mtime_ns == mtime for path, mtime in kept.items())
    assert (run / "closed_loop.json").is_file()
    resumed = json.loads((first_run / "results.json").read_text())
    for table in ("table1", "table2", "table3", "table4", *sorted(KTH_TABLES), "claims", "tuning", "drift", "departure"):
        assert resumed[table] == before[table], table


def test_bad_config_is_one_line_and_exit_2(tmp_path: Path) -> None:
    result = run_recipe(tmp_path / "bad", "envs=[moon]")
    assert result.returncode == 2
    assert "opere_mc_td: error:" in result.stderr and "moon" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "bad" / "results.json").exists() and not (tmp_path / "bad" / "runs").exists()


@pytest.mark.parametrize("override", [
    "online.lmbda=[1.5]", "online.lmbda=[]", "online.window=1", "online.min_gain=1.0", "online.anchor=[-1.0]",
    "online.trainable=[encoders]", "online.lr=[-0.1]", "closed_loop.replan_every=0", "train.patience=0",
    "train.weight_decay=-0.01", "train.image_shift=-2", "train.image_shift=1.5", "train.image_shift=true",
    "train.patience=true", "train.weight_decay=true", "closed_loop.replan_every=true", "online.window=true",
    "online.lr=[true]", "online.anchor=[true]", "online.lmbda=[true]", "online.min_gain=true", "site.budget=true",
    "site.budget=50.5",
])
def test_bad_online_settings_are_errors_naming_the_key(override: str) -> None:
    """check_config (what the recipe runs before anything else) on the recipe's YAML with one bad override."""
    from omegaconf import OmegaConf

    from opere_rl.errors import OpereError

    import opere_mc_td

    cfg = OmegaConf.merge(OmegaConf.load(RECIPE.with_suffix(".yaml")), OmegaConf.from_dotlist([override]))
    key = override.split("=")[0]
    with pytest.raises(OpereError, match=f"^{key}: {key} must"):
        opere_mc_td.check_config(cfg)


@pytest.mark.parametrize("override, key", [
    ("num_seeds=true", "config"), ("workers=1.5", "config"), ("worlds.test=true", "config"),
    ("site.test_missions=true", "site"), ("site.behaviour_missions=2.5", "site"),
])
def test_counts_must_be_integers_not_yaml_booleans_or_fractions(override: str, key: str) -> None:
    """YAML's ``true`` is an int to Python: a count given as ``true`` or ``1.5`` is an error, not one run."""
    from omegaconf import OmegaConf

    from opere_rl.errors import OpereError

    import opere_mc_td

    cfg = OmegaConf.merge(OmegaConf.load(RECIPE.with_suffix(".yaml")), OmegaConf.from_dotlist([override]))
    with pytest.raises(OpereError, match=f"^{key}: .*must be integers >= 1"):
        opere_mc_td.check_config(cfg)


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
        "dice.pt", "fqe.pt", "is.pt", "ours.pt", "single.pt", "validation_curves.json"]
    assert result.stdout.count("results in") == 1  # only rank 0 reports


def test_every_estimators_training_budget_is_the_train_settings() -> None:
    """budget() (what Ours, the single network, IS, FQE and DICE all train under) carries every train.* setting."""
    from omegaconf import OmegaConf

    from opere_mc_td_utils import budget
    from opere_rl.training import OfflineTraining

    overrides = ["train.epochs=3", "train.batch_size=16", "train.lr=5e-4", "train.weight_decay=0.01", "train.image_shift=2"]
    cfg = OmegaConf.merge(OmegaConf.load(RECIPE.with_suffix(".yaml")), OmegaConf.from_dotlist(overrides))
    assert budget(cfg.train) == OfflineTraining(epochs=3, batch_size=16, lr=5e-4, weight_decay=0.01, image_shift=2)
    assert budget(OmegaConf.load(RECIPE.with_suffix(".yaml")).train) == OfflineTraining(epochs=6, batch_size=32, lr=1e-3, image_shift=2)
