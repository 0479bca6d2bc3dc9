"""recipes/real_logs.py on an excerpt of the real Intel log: results, the baselines (recomputed
here from the log read again), the annotated MCAP copy (every original message kept, one
``/exploration/value`` message per held-out step, equal to predictions recomputed here), the
mean over two training seeds and the claims' paired differences (recomputed here from each
seed's predictions), the epoch and TD learning rate chosen on the validation episodes (scores
recomputed here, the rule applied again here) and never on the test ones (a log whose test
episodes are changed trains the same weights and makes the same choices), determinism, and bad
input."""

from __future__ import annotations

import bz2
import csv
import itertools
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap.writer import Writer

from opere_rl import keys
from opere_rl.data import with_time_left
from opere_rl.io import read_trajectory
from opere_rl.io.convert import carmen_to_mcap
from opere_rl.io.mcap import stamp_to_ns
from opere_rl.modules import FiniteHorizonValueNet, MinEnsembleValue, eval_mode
from opere_rl.online import OnlineTDAdapter
from opere_rl.predictors import CoverageOnlyPredictor
from opere_rl.rewards import mc_returns

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import real_logs  # noqa: E402
import real_logs_utils  # noqa: E402

NAME = "intel-head"
#: Tiny settings: 10 whole episodes of 24 steps (12 s) from the excerpt: the first 5 train, the next 2
#: validate, the last 3 test; two training seeds, up to 2 epochs, TD learning rates 1e-4 and 1e-3 to choose from.
ARGS = ["--episode-steps", "24", "--validation-fraction", "0.2", "--test-fraction", "0.25", "--epochs", "2",
        "--batch-size", "16", "--hidden", "16", "--seed", "3", "--seeds", "2", "--td-lrs", "1e-4,1e-3", "-q"]
TRAIN_EPISODES, VALIDATION_EPISODES, TEST_EPISODES, TEST_STEPS = 5, 2, 3, 72


@pytest.fixture(scope="module")
def excerpt(radish, tmp_path_factory) -> Path:
    """The first 2,000 lines of the real Intel log (about 130 s of robot time)."""
    path = tmp_path_factory.mktemp("logs") / f"{NAME}.clf"
    with bz2.open(radish / "intel.clf.bz2", "rt") as source:
        path.write_text("".join(itertools.islice(source, 2000)))
    return path


@pytest.fixture(scope="module")
def run(excerpt, tmp_path_factory) -> Path:
    """The recipe's output folder for the excerpt."""
    out = tmp_path_factory.mktemp("run") / "out"
    assert real_logs.main([str(excerpt), "--out", str(out), *ARGS]) == 0
    return out


@pytest.fixture(scope="module")
def results(run) -> dict:
    return json.loads((run / "results.json").read_text())


@pytest.fixture(scope="module")
def predictions(run) -> list[dict]:
    with open(run / "predictions.csv", newline="") as file:
        return list(csv.DictReader(file))


def messages_by_topic(path: Path) -> dict[str, list[tuple[int, int, int, bytes]]]:
    """topic -> [(log time, publish time, sequence, bytes)] of every message in ``path``, in file order."""
    out = defaultdict(list)
    with open(path, "rb") as file:
        for _, channel, message in make_reader(file).iter_messages(log_time_order=False):
            out[channel.topic].append((message.log_time, message.publish_time, message.sequence, message.data))
    return dict(out)


def held_out_episodes(excerpt: Path, config: dict, ids: list[int]) -> list:
    """Episodes ``ids`` read again from the log with the run's settings, with their MC returns and time left."""
    trajectory = read_trajectory(
        excerpt, rate_hz=config["rate_hz"], episode_steps=config["episode_steps"], map_size=config["map_size"],
        max_gap_s=config["max_gap_s"], stamps=True,
    )
    episodes = []
    for i in ids:
        episode = trajectory[trajectory[keys.EPISODE] == i]
        assert episode.shape[0] == config["episode_steps"]
        episode[keys.MC_RETURN] = mc_returns(episode[keys.NEXT, keys.REWARD], episode[keys.NEXT, keys.DONE], config["gamma"])
        episodes.append(with_time_left(episode, config["episode_steps"]))
    return episodes


def offline_module(run: Path) -> MinEnsembleValue:
    checkpoint = torch.load(run / "value_offline.pt", weights_only=True)
    image_keys = tuple(checkpoint["image_keys"])
    module = MinEnsembleValue(
        lambda: FiniteHorizonValueNet(checkpoint["horizon"], inputs=image_keys, hidden=checkpoint["hidden"]),
        num_members=checkpoint["members"], in_keys=(*image_keys, keys.TIME_LEFT),
    )
    module.load_state_dict(checkpoint["state_dict"])
    return module.eval()


def test_the_log_is_cut_into_episodes_that_start_with_a_fresh_map(excerpt):
    settings = real_logs_utils.ReadSettings(rate_hz=2.0, episode_steps=24, map_size=32, max_gap_s=5.0)
    episodes, report = real_logs_utils.read_episodes(excerpt, settings, 1.0, progress=False, desc=NAME)
    assert [e.shape[0] for e in episodes] == [24] * 10 and report.episodes == 11  # the short tail is dropped
    for before, after in zip(episodes, episodes[1:]):
        assert before[keys.NEXT, keys.TERMINATED][:, 0].tolist() == [False] * 23 + [True]
        # Consecutive: the tick between them is the final state of the first.
        assert float(after[keys.STAMP][0] - before[keys.STAMP][-1]) == pytest.approx(2 / settings.rate_hz)
        assert after[keys.MC_RETURN][0, 0] == pytest.approx(float(after[keys.NEXT, keys.REWARD].sum()), rel=1e-5)
    # Once the robot drives (from the third episode on), each episode starts from far fewer LiDAR cells
    # than the one before ended with: its map starts empty.
    for before, after in zip(episodes[2:], episodes[3:]):
        assert after[keys.COVERAGE][0, 1] < 0.6 * before[keys.NEXT, keys.COVERAGE][-1, 1]


def test_each_log_splits_in_its_order_into_train_validation_and_test():
    """(validation, test) episode counts: each fraction of the log rounded half up, at least one, the test
    share first and never more than leaves one episode to each earlier split; fewer than 3 episodes: an error."""
    log = real_logs_utils.LogFile(Path("x.clf"), "x", True)
    settings = real_logs_utils.ReadSettings(rate_hz=2.0, episode_steps=120, map_size=32, max_gap_s=5.0)
    split = lambda n, v=0.2, t=0.2: real_logs_utils.split_counts(n, v, t, log, settings)  # noqa: E731
    # The radish logs' episodes (aces 22, fr079 17, intel 44, mit-csail 7): 0.2 × n rounded half up.
    assert [split(n) for n in (22, 17, 44, 7)] == [(4, 4), (3, 3), (9, 9), (1, 1)]
    assert split(3) == (1, 1) and split(3, 0.45, 0.45) == (1, 1)  # one episode is left to train on
    assert split(4, 0.45, 0.45) == (1, 2) and split(10, 0.2, 0.25) == (2, 3)  # 2.5 rounds up to 3
    with pytest.raises(real_logs_utils.OpereError, match="x.clf: 2 whole episodes of 120 steps .60 s of log each.; at least 3"):
        split(2)


def test_results_hold_finite_scores_for_the_held_out_episodes(run, results, predictions):
    entry = results["logs"][NAME]
    assert results["state_keys"] == [keys.MAP_IMAGE, keys.TIME_LEFT]  # CARMEN: no camera, map-only state (and the time left)
    assert results["config"] == json.loads((run / "config.json").read_text())
    episodes = entry["episodes"]
    assert (episodes["train"], episodes["validation"], episodes["test"]) == (TRAIN_EPISODES, VALIDATION_EPISODES, TEST_EPISODES)
    assert episodes["validation_ids"] == [5, 6] and episodes["test_ids"] == [7, 8, 9]  # in the log's order: train, validate, test
    assert entry["steps"]["test"] == TEST_STEPS and entry["steps"]["train"] == 5 * 24 and entry["steps"]["validation"] == 2 * 24
    assert entry["steps"]["read"] > 10 * 24  # the short tail was read, then dropped
    for scored in (entry, results["overall"]):
        for variant in (scored["with_td"], scored["without_td"], *scored["baselines"].values()):
            assert set(variant) == {"nrmse", "r2"}
            assert all(math.isfinite(v) for v in variant.values())
        assert list(scored["baselines"]) == ["Time-only", "Coverage-only"]
    assert math.isfinite(results["overall"]["seconds"]["total"])
    assert len(results["train_history"]) == 2 and len(results["train_histories"]) == 2  # no patience: every epoch runs
    assert results["train_histories"][0] == results["train_history"]
    # Ours' scores are the mean over the two seeds; each seed's are its own predictions'.
    for scored in (entry, results["overall"]):
        assert len(scored["per_seed"]) == 2 and scored["per_seed"][0] != scored["per_seed"][1]
        for variant in ("with_td", "without_td"):
            for metric in ("nrmse", "r2"):
                assert scored[variant][metric] == pytest.approx(sum(p[variant][metric] for p in scored["per_seed"]) / 2, rel=1e-12)
    # The first seed's scores are those of predictions.csv against its MC returns (computed here with numpy).
    truth = np.array([float(r["mc_return"]) for r in predictions])
    scored = {**entry["per_seed"][0], **entry["baselines"]}
    for variant, column in (("with_td", "value"), ("without_td", "offline_value"),
                            ("Time-only", "time_only"), ("Coverage-only", "coverage_only")):
        pred = np.array([float(r[column]) for r in predictions])
        rmse = np.sqrt(np.mean((pred - truth) ** 2))
        assert scored[variant]["nrmse"] == pytest.approx(rmse / (truth.max() - truth.min()), rel=1e-6)
        r2 = 1 - np.sum((truth - pred) ** 2) / np.sum((truth - truth.mean()) ** 2)
        assert scored[variant]["r2"] == pytest.approx(r2, rel=1e-6, abs=1e-9)
    assert results["overall"]["baselines"] == entry["baselines"]  # one log: overall is that log
    # W/ TD is the seed's chosen TD learning rate: the offline values where it chose none, else adapted values
    # that start each episode from the offline weights and then move away from them.
    for tuned, scored in zip(results["tuning"]["per_seed"], entry["per_seed"]):
        assert (scored["with_td"] == scored["without_td"]) == (tuned["td_lr"] == 0)
    first = [r for r in predictions if r["step"] == "0"]
    assert all(abs(float(r["value"]) - float(r["offline_value"])) < 1e-4 for r in first)
    moved = max(abs(float(r["value"]) - float(r["offline_value"])) for r in predictions)
    assert moved == 0.0 if results["tuning"]["per_seed"][0]["td_lr"] == 0 else moved > 1e-3
    table = (run / "results.md").read_text()
    assert f"| {NAME} | 5 | 2 | 3 | 72 |" in table and "raw odometry" in table
    header = next(line for line in table.splitlines() if line.startswith("| log |"))
    assert header.index("Time-only") < header.index("Coverage-only") < header.index("Ours w/o TD") < header.index("Ours w/ TD")
    cells = next(line for line in table.splitlines() if line.startswith(f"| {NAME} |")).split(" | ")[5:]
    time_only = entry["baselines"]["Time-only"]
    assert cells[0].strip("* ") == f"{time_only['nrmse']:.3f} / {time_only['r2']:.3f}"
    assert "| TD adaptation lowers NRMSE (w/ TD against w/o TD) |" in table and "mean over 2 training seeds" in table
    assert (run / "figures" / f"value_{NAME}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (run / "metrics" / "scalars" / "train" / "loss_value.csv").exists()
    assert not list(run.parent.glob(".*"))  # no temporary folder left beside the output


def test_claims_are_paired_nrmse_differences_over_seeds_with_an_interval(results, predictions):
    """Each claim's mean is the mean over seeds of (claimed better − other) NRMSE over the held-out steps
    (the first seed's recomputed here from predictions.csv), its interval brackets that mean's seeds, and its
    verdict follows the interval's sign."""
    entry = results["logs"][NAME]
    assert list(entry["claims"]) == results["claims"] == list(real_logs_utils.CLAIMS)
    truth = np.array([float(r["mc_return"]) for r in predictions])
    columns = {"Ours w/ TD": "value", "Ours w/o TD": "offline_value", "Time-only": "time_only", "Coverage-only": "coverage_only"}
    nrmse = lambda column: np.sqrt(np.mean((np.array([float(r[column]) for r in predictions]) - truth) ** 2)) / np.ptp(truth)

    def seed_nrmse(method: str) -> list[float]:
        """Each seed's NRMSE of ``method`` (a baseline's is the same for both)."""
        variant = {"Ours w/ TD": "with_td", "Ours w/o TD": "without_td"}.get(method)
        return [p[variant]["nrmse"] for p in entry["per_seed"]] if variant else [entry["baselines"][method]["nrmse"]] * 2

    for name, (better, other) in real_logs_utils.CLAIMS.items():
        claim = entry["claims"][name]
        seed_values = [a - b for a, b in zip(seed_nrmse(better), seed_nrmse(other))]
        assert seed_values[0] == pytest.approx(nrmse(columns[better]) - nrmse(columns[other]), rel=1e-6)
        assert claim["nrmse_difference"]["mean"] == pytest.approx(sum(seed_values) / 2, rel=1e-9)
        low, high = claim["nrmse_difference"]["ci"]
        assert low <= high
        expected = "holds" if high < 0 else "does not hold" if low > 0 else "cannot tell"
        assert claim["verdict"] == expected
    assert list(results["overall"]["claims"]) == list(real_logs_utils.CLAIMS)


def test_baselines_are_fitted_on_the_training_episodes(excerpt, results, predictions):
    """Time-only: the per-step means of the training episodes' MC returns, computed here from the log
    read again; Coverage-only: the regression refitted here on those episodes."""
    config = results["config"]
    train = held_out_episodes(excerpt, config, list(range(results["logs"][NAME]["episodes"]["train"])))
    test = held_out_episodes(excerpt, config, results["logs"][NAME]["episodes"]["test_ids"])
    returns = np.stack([e[keys.MC_RETURN][:, 0].double().numpy() for e in train])  # [episodes, steps]
    per_step = returns.sum(axis=0) / len(train)
    expected = np.concatenate([per_step[e[keys.STEP].numpy()] for e in test])
    np.testing.assert_allclose([float(r["time_only"]) for r in predictions], expected, rtol=1e-12)
    regression = CoverageOnlyPredictor().fit(torch.cat(train))
    fit = results["baseline_fit"]["Coverage-only"]
    assert fit["alpha"] == regression.alpha and fit["features"] == regression.feature_names
    assert fit["cv_mse"] == {repr(a): e for a, e in regression.cv_errors.items()}
    coverage_only = regression.predict(torch.cat(test)).numpy()
    np.testing.assert_allclose([float(r["coverage_only"]) for r in predictions], coverage_only, rtol=1e-12)


def test_annotated_copy_keeps_every_original_message(run, excerpt, tmp_path):
    original = tmp_path / "original.mcap"
    carmen_to_mcap(excerpt, original)
    expected = messages_by_topic(original)
    copied = messages_by_topic(run / "logs" / f"{NAME}_value.mcap")
    assert set(copied) == set(expected) | {real_logs_utils.VALUE_TOPIC}
    for topic, messages in expected.items():
        assert sorted(copied[topic]) == sorted(messages), topic


def test_value_channel_has_each_held_out_step_and_its_predictions(run, excerpt, results, predictions):
    with open(run / "logs" / f"{NAME}_value.mcap", "rb") as file:
        reader = make_reader(file)
        values = [
            (schema, channel, message)
            for schema, channel, message in reader.iter_messages(topics=[real_logs_utils.VALUE_TOPIC])
        ]
    schema, channel = values[0][0], values[0][1]
    assert (schema.name, schema.encoding, channel.message_encoding) == ("opere_rl/ExplorationValue", "jsonschema", "json")
    records = [json.loads(m.data) for _, _, m in values]
    log_times = [m.log_time for _, _, m in values]
    assert len(records) == TEST_STEPS

    # (b) stamps: those of the held-out steps, read again from the log.
    config = results["config"]
    episodes = held_out_episodes(excerpt, config, results["logs"][NAME]["episodes"]["test_ids"])
    stamps = [stamp_to_ns(float(s)) for e in episodes for s in e[keys.STAMP]]
    assert log_times == stamps
    assert [r["stamp"]["sec"] * 1_000_000_000 + r["stamp"]["nsec"] for r in records] == stamps
    assert [int(r["stamp_ns"]) for r in predictions] == stamps

    # The values are exactly those of predictions.csv, and consistent with each other.
    for record, row in zip(records, predictions):
        assert record["value"] == float(row["value"]) and record["offline_value"] == float(row["offline_value"])
        assert record["std"] == float(row["std"]) and record["mc_return"] == float(row["mc_return"])
        assert record["value"] == min(record["members"]) and len(record["members"]) == 2
        assert record["std"] == pytest.approx(float(np.std(np.float32(record["members"]))), rel=1e-5, abs=1e-7)

    # Recomputed here: MC returns, the offline module's values, and the online TD(0) values.
    truth = torch.cat([e[keys.MC_RETURN][:, 0] for e in episodes])
    assert [r["mc_return"] for r in records] == truth.tolist()
    module = offline_module(run)
    with torch.inference_mode(), eval_mode(module):
        offline = torch.cat([module(e.select(keys.MAP_IMAGE, keys.TIME_LEFT))[keys.STATE_VALUE][:, 0] for e in episodes])
    torch.testing.assert_close(torch.tensor([r["offline_value"] for r in records]), offline, rtol=1e-5, atol=1e-5)
    lr = results["tuning"]["per_seed"][0]["td_lr"]  # the first seed's choice (0: no TD, the offline values)
    online = offline if lr == 0 else td_values(module, episodes, lr, config["gamma"])
    torch.testing.assert_close(torch.tensor([r["value"] for r in records]), online, rtol=1e-4, atol=1e-4)


def td_values(module: MinEnsembleValue, episodes: list, lr: float, gamma: float) -> torch.Tensor:
    """V(s_t) of every step of ``episodes`` under TD(0) at ``lr`` from ``module``'s weights, each before its update,
    the weights reset at each episode's start (one torch thread, as the recipe adapts)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        adapter = OnlineTDAdapter(module, lr=lr, gamma=gamma)
        values = []
        for episode in episodes:
            adapter.reset()
            values += [adapter.step(episode[t : t + 1]) for t in range(episode.shape[0])]
    finally:
        torch.set_num_threads(threads)
    return torch.stack(values)


def np_nrmse(pred, truth) -> float:
    pred, truth = np.asarray(pred, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    return float(np.sqrt(np.mean((pred - truth) ** 2)) / np.ptp(truth))


def test_epoch_and_td_learning_rate_are_chosen_on_the_validation_episodes(run, excerpt, results):
    """Each seed's epoch is the first lowest of its validation NRMSE curve (epoch 0: the time baseline
    alone, Time-only's values); the first seed's saved module (that epoch's weights) scores the recorded
    NRMSE on the validation episodes read again here, and TD(0) at 1e-3 from it the recorded one; the TD
    learning rate is the rule applied again here: the lowest that beats no TD by 5 % overall and raises
    no log's validation RMSE, else none."""
    config, tuning = results["config"], results["tuning"]
    assert [t["seed"] for t in tuning["per_seed"]] == [3, 4] and tuning["min_gain"] == 0.05
    assert tuning["td_lrs"] == [0.0, 1e-4, 1e-3]
    validation = held_out_episodes(excerpt, config, results["logs"][NAME]["episodes"]["validation_ids"])
    truth = torch.cat([e[keys.MC_RETURN][:, 0] for e in validation]).numpy()
    train = held_out_episodes(excerpt, config, list(range(TRAIN_EPISODES)))
    per_step = np.stack([e[keys.MC_RETURN][:, 0].double().numpy() for e in train]).mean(axis=0)
    time_only = np.concatenate([per_step[e[keys.STEP].numpy()] for e in validation])
    for tuned in tuning["per_seed"]:
        curve = tuned["validation_nrmse_by_epoch"]
        assert len(curve) == config["epochs"] + 1 and tuned["epoch"] == curve.index(min(curve))
        assert curve[0] == pytest.approx(np_nrmse(time_only, truth), rel=1e-5)
        scores = tuned["validation_nrmse_by_td_lr"]
        assert list(scores) == ["none", "lr 0.0001", "lr 0.001"]
        assert scores["none"] == pytest.approx(curve[tuned["epoch"]], rel=1e-6)  # the chosen weights, no TD
        per_log = {name: by_log[NAME] for name, by_log in tuned["validation_rmse_by_td_lr_and_log"].items()}
        passing = {lr: scores[name] for lr, name in ((1e-4, "lr 0.0001"), (1e-3, "lr 0.001"))
                   if scores[name] <= 0.95 * scores["none"] and per_log[name] <= per_log["none"]}
        assert tuned["td_lr"] == (min(passing, key=passing.get) if passing else 0.0)
    checkpoint = torch.load(run / "value_offline.pt", weights_only=True)
    first = tuning["per_seed"][0]
    assert checkpoint["epoch"] == first["epoch"]
    module = offline_module(run)
    with torch.inference_mode(), eval_mode(module):
        offline = torch.cat([module(e.select(keys.MAP_IMAGE, keys.TIME_LEFT))[keys.STATE_VALUE][:, 0] for e in validation])
    assert np_nrmse(offline, truth) == pytest.approx(first["validation_nrmse_by_epoch"][first["epoch"]], rel=1e-5)
    assert float(np.sqrt(np.mean((offline.double().numpy() - truth) ** 2))) == pytest.approx(
        first["validation_rmse_by_td_lr_and_log"]["none"][NAME], rel=1e-5)
    adapted = td_values(module, validation, 1e-3, config["gamma"])
    assert np_nrmse(adapted, truth) == pytest.approx(first["validation_nrmse_by_td_lr"]["lr 0.001"], rel=1e-4)
    table = (run / "results.md").read_text()
    assert f"| 3 | {first['epoch']} | {', '.join(f'{v:.3f}' for v in first['validation_nrmse_by_epoch'])} | {first['td_lr']:g} |" in table


def perturbed_log(excerpt: Path, folder: Path, after: float, before: float = math.inf) -> Path:
    """A copy of the excerpt (same name) whose laser ranges stamped in (``after``, ``before``) are 0.6 × theirs."""
    folder.mkdir()
    lines = []
    for line in excerpt.read_text().splitlines(keepends=True):
        fields = line.split()
        if fields and fields[0] == "FLASER":
            n = int(fields[1])
            if after < float(fields[2 + n + 6]) < before:  # the ipc_timestamp, after the ranges and two poses
                fields[2 : 2 + n] = [f"{0.6 * float(r):.2f}" for r in fields[2 : 2 + n]]
                line = " ".join(fields) + "\n"
        lines.append(line)
    path = folder / excerpt.name
    path.write_text("".join(lines))
    return path


def same_episode(a, b) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a.keys(True, True)) and set(a.keys(True, True)) == set(b.keys(True, True))


def test_no_test_episode_reaches_training_or_any_choice(run, excerpt, results, predictions, tmp_path):
    """The excerpt with the laser ranges of its test episodes shortened (from one tick after the first test
    step on): the training and validation episodes read from it are those of the original and its test
    episodes are not; the recipe on it trains the same weights (every seed's loss history, the first seed's
    saved module), makes the same choices with the same validation scores, and fits the same baselines, while
    its test scores change. Control: shortening the ranges of the validation episodes instead changes the
    validation scores the choices rest on."""
    config = results["config"]
    first_test = int(predictions[0]["stamp_ns"]) / 1e9  # the first test step's stamp
    changed = perturbed_log(excerpt, tmp_path / "test-changed", after=first_test + 1 / config["rate_hz"])
    settings = real_logs_utils.ReadSettings(config["rate_hz"], config["episode_steps"], config["map_size"], config["max_gap_s"])
    original, _ = real_logs_utils.read_episodes(excerpt, settings, config["gamma"], progress=False, desc=NAME)
    altered, _ = real_logs_utils.read_episodes(changed, settings, config["gamma"], progress=False, desc=NAME)
    kept = TRAIN_EPISODES + VALIDATION_EPISODES
    assert len(altered) == len(original) == 10
    assert all(same_episode(a, b) for a, b in zip(original[:kept], altered[:kept]))
    assert all(not torch.equal(a[keys.MC_RETURN], b[keys.MC_RETURN]) for a, b in zip(original[kept:], altered[kept:]))

    out = tmp_path / "out-test-changed"
    assert real_logs.main([str(changed), "--out", str(out), *ARGS]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["tuning"] == results["tuning"]
    assert again["train_histories"] == results["train_histories"] and again["baseline_fit"] == results["baseline_fit"]
    weights = torch.load(out / "value_offline.pt", weights_only=True)["state_dict"]
    expected = torch.load(run / "value_offline.pt", weights_only=True)["state_dict"]
    assert weights.keys() == expected.keys() and all(torch.equal(weights[k], expected[k]) for k in expected)
    assert again["logs"][NAME]["baselines"] != results["logs"][NAME]["baselines"]  # the test episodes did change
    assert again["logs"][NAME]["per_seed"] != results["logs"][NAME]["per_seed"]

    last_train = float(original[TRAIN_EPISODES - 1][keys.STAMP][-1])
    control = perturbed_log(excerpt, tmp_path / "validation-changed", after=last_train + 2 / config["rate_hz"], before=first_test)
    out = tmp_path / "out-validation-changed"
    assert real_logs.main([str(control), "--out", str(out), *ARGS]) == 0
    moved = json.loads((out / "results.json").read_text())
    assert moved["train_histories"] == results["train_histories"]  # the training episodes are the same ...
    for a, b in zip(moved["tuning"]["per_seed"], results["tuning"]["per_seed"]):  # ... the validation scores are not
        assert a["validation_nrmse_by_epoch"] != b["validation_nrmse_by_epoch"]
        assert a["validation_nrmse_by_td_lr"] != b["validation_nrmse_by_td_lr"]


def test_same_seed_gives_the_same_results(run, results, excerpt, tmp_path):
    out = tmp_path / "again"
    assert real_logs.main([str(excerpt), "--out", str(out), *ARGS]) == 0
    again = json.loads((out / "results.json").read_text())

    def without_seconds(value):
        if isinstance(value, dict):
            return {k: without_seconds(v) for k, v in value.items() if k != "seconds"}
        return value

    assert without_seconds(again) == without_seconds(results)
    assert (out / "predictions.csv").read_text() == (run / "predictions.csv").read_text()


def test_an_mcap_log_is_copied_whole_and_scored_like_its_carmen_source(results, excerpt, tmp_path):
    """An MCAP log with a foreign topic and a metadata record: the copy keeps both; the scores
    equal those of the CARMEN log it was converted from."""
    converted = tmp_path / "converted.mcap"
    carmen_to_mcap(excerpt, converted)
    log = tmp_path / f"{NAME}.mcap"
    with open(converted, "rb") as source, open(log, "wb") as target:
        writer = Writer(target)
        writer.start(profile="ros2")
        ids = {}
        extra = writer.register_channel("/robot/notes", "json", 0)
        for i, (schema, channel, message) in enumerate(make_reader(source).iter_messages()):
            if channel.topic not in ids:
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            writer.add_message(ids[channel.topic], message.log_time, message.data, message.publish_time, message.sequence)
            if i % 500 == 0:
                writer.add_message(extra, message.log_time, json.dumps({"i": i}).encode(), message.log_time)
        writer.add_metadata("robot", {"name": "intel"})
        writer.finish()
    out = tmp_path / "out"
    assert real_logs.main([str(log), "--out", str(out), *ARGS]) == 0
    copy = out / "logs" / f"{NAME}_value.mcap"
    expected, copied = messages_by_topic(log), messages_by_topic(copy)
    assert set(copied) == set(expected) | {real_logs_utils.VALUE_TOPIC} and "/robot/notes" in copied
    for topic, messages in expected.items():
        assert sorted(copied[topic]) == sorted(messages), topic
    with open(copy, "rb") as file:
        assert [(m.name, m.metadata) for m in make_reader(file).iter_metadata()] == [("robot", {"name": "intel"})]
    scored = json.loads((out / "results.json").read_text())["logs"][NAME]
    assert scored["format"] == "mcap"
    assert (scored["with_td"], scored["without_td"]) == (results["logs"][NAME]["with_td"], results["logs"][NAME]["without_td"])


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d, excerpt: [str(d / "missing.clf")], "missing.clf: no such file"),
        (lambda d, excerpt: [_write(d / "notes.txt", b"not a robot log\n")], "notes.txt: neither a CARMEN log nor an MCAP file"),
        (lambda d, excerpt: [_write(d / "image.mcap", b"\x89PNG\r\n\x1a\n" + bytes(64))], "image.mcap: neither"),
        (lambda d, excerpt: [str(excerpt), "--episode-steps", "200"], f"{NAME}.clf: 1 whole episode of 200 steps"),
        (lambda d, excerpt: [str(excerpt), "--episode-steps", "100"],
         f"{NAME}.clf: 2 whole episodes of 100 steps (50 s of log each); at least 3 are needed"),
        (lambda d, excerpt: [str(excerpt), str(d)], "inputs: is a folder"),
        (lambda d, excerpt: [str(excerpt), "--validation-fraction", "0.5", "--test-fraction", "0.5"],
         "--validation-fraction 0.5 + --test-fraction 0.5 must be below 1"),
    ],
    ids=["missing", "text-file", "foreign-binary", "one-episode", "two-episodes", "folder", "no-training-share"],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(make, message, excerpt, tmp_path, capsys):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    out = tmp_path / "out"
    assert real_logs.main([*make(inputs, excerpt), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("real_logs: error: ") and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inputs"]  # no output folder, no temporary one


def test_no_logs_found_exits_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(real_logs_utils, "DEFAULT_LOG_DIR", tmp_path / "radish")
    out = tmp_path / "out"
    assert real_logs.main(["--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("real_logs: error: ") and "no logs given and no *.clf.bz2 logs found" in err
    assert not out.exists()


def _write(path: Path, data: bytes) -> str:
    path.write_bytes(data)
    return str(path)
