"""OPERE on real robot logs: offline Monte-Carlo training, online TD(0) adaptation
on test episodes, scored against their Monte-Carlo returns; the epoch and the TD
learning rate chosen on validation episodes.

    python recipes/real_logs.py [LOG ...] [--out DIR] [--episode-steps 120]
        [--validation-fraction 0.2] [--test-fraction 0.2] [--seed 0] [--seeds 3]
        [--epochs 3] [--td-lrs 1e-5,1e-4] [--td-min-gain 0.05] [--map-size 32] ...

Each log (ROS 2 MCAP or CARMEN ``.clf[.bz2]``; default: the radish logs in
``../shared/data/radish/*.clf.bz2``) is one long run in one building: a site.
The reader cuts it into consecutive episodes of ``--episode-steps`` decision
steps (at ``--rate`` Hz), each starting with an empty map, and drops the
shorter leftovers (the log's tail, pieces cut off by a sensor gap);
Monte-Carlo returns (``--gamma``) are computed per episode. Each log is split
in its order: its earliest episodes train, the next ``--validation-fraction``
validate, the last ``--test-fraction`` test (each share rounded half up, at
least one episode: a log needs 3 whole episodes, else it is an error). The
min-ensemble value module (MobileNetV3-Small encoders; map image only where a
log has no camera, as the radish logs have none) is trained by MC regression
on the training episodes of all logs together. Two settings are chosen on the
validation episodes of all logs together, and on nothing else:

- the epoch: training runs ``--epochs`` epochs and keeps the weights of the
  one (0 = the time baseline alone) with the lowest validation NRMSE
  (:func:`~opere_rl.training.train_choosing_epoch`);
- the TD learning rate: no TD or one of ``--td-lrs``, a rate only where its
  validation NRMSE is ``--td-min-gain`` (5 %) below no TD's and the RMSE of no
  log's validation steps rises (:func:`~opere_rl.online.pick_online_setting`,
  the rule ``recipes/opere_mc_td.py`` uses).

On every test episode, a copy of the module is then adapted by TD(0) at the
chosen rate from the offline weights as the episode streams in. Ours w/o TD is
the offline module, Ours w/ TD the adapted copy's prediction at each step
before its update (the offline one where no TD was chosen). Beside them, two
baselines without images fitted on the same training episodes
(:mod:`opere_rl.predictors`): Time-only, the mean training return at the same
step index, and Coverage-only, a ridge regression on the step, the coverage
counts and the frontier count. No choice reads a test episode.

The ensemble is trained and tuned ``--seeds`` times (seeds ``--seed``, ``--seed`` + 1, ...): every score of Ours is
the mean over those training runs, and each claim (Ours against each baseline, w/ TD against w/o TD)
is the paired NRMSE difference with a 95 % bootstrap interval that resamples the training seeds and
then the test episodes: "holds" / "does not hold" where it excludes 0, else "cannot tell" (always,
with one seed). The figures, the annotated logs, ``predictions.csv`` and ``value_offline.pt`` are
the first seed's.

The defaults fit the four radish logs into about 5.5 minutes a seed on a shared 2-core CPU
(17 minutes for the 3 seeds: a third of it training, two thirds TD(0) over the validation episodes at each rate):
32-pixel map images, one torch thread (on a shared 2-core machine a second
thread made training many times slower, not faster). After every epoch the
BatchNorm statistics are recomputed over the training steps before the
validation score: MobileNetV3's slow running averages otherwise leave the
eval-mode predictions nearly constant. The TD rates stop at 1e-4: at that rate
one Adam step per transition with gamma = 1 already made the adapted values
drift up through each episode (and validation keeps no TD where it does). Each
rate costs a TD(0) pass over the validation episodes per seed.

Writes to ``--out`` (default ``outputs/real_logs/<date-time>``; built in a
temporary folder beside it and moved into place when complete):

- ``results.json``: config, per log and overall NRMSE and R² w/ and w/o TD on
  the test episodes (mean over seeds; each seed's under ``per_seed``) and of the
  baselines (``baselines``: ``"Time-only"``, ``"Coverage-only"``; the
  regression's fit under ``baseline_fit``), the ``claims``, episodes (and their
  ids) and steps used for training, validation and testing, seconds per stage;
  ``tuning``: ``min_gain``, ``td_lrs`` (0 = no TD first) and per seed the
  ``epoch`` and ``td_lr`` chosen, with ``validation_nrmse_by_epoch`` [epochs +
  1], ``validation_nrmse_by_td_lr`` and ``validation_rmse_by_td_lr_and_log``
  (by setting name: ``"none"``, ``"lr 1e-05"``, ...); ``results.md``: the
  tables; ``config.json``: the settings.
- ``predictions.csv``: every test step's stamp, MC return and predictions.
- ``figures/value_<log>.png``: predictions (and the ensemble's spread) against
  the MC return over the test steps.
- ``logs/<log>_value.mcap``: a copy of each log (a CARMEN log as its MCAP
  conversion) with every original message and a JSON channel
  ``/exploration/value`` (one message per test step at its log time:
  value, members, std, offline_value, mc_return), for Foxglove's timeline.
- ``value_offline.pt``: the offline module (the chosen epoch's weights, the
  epoch under ``epoch``); ``metrics/``: training losses (TorchRL's CSV logger).

Bad input (a missing or foreign file, no logs found, too few episodes for the
three splits, fractions that leave nothing to train on, validation returns all
equal) prints one line ``real_logs: error: ...``, exits with status 2 and
writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.argtypes import discount, positive_float, positive_int
from opere_rl.atomic import atomic_folder
from opere_rl.errors import OpereError, run_command
from opere_rl.io.mcap_annotate import copy_with_json_channel
from opere_rl.io.trajectories import ReadReport
from opere_rl.modules import MinEnsembleValue, fit_time_baselines, make_value_ensemble
from opere_rl.metrics import nrmse
from opere_rl.objectives import MCValueLoss
from opere_rl.online import NO_ADAPTATION, OnlineTDAdapter, pick_online_setting
from opere_rl.predictors import COVERAGE_ONLY, fit_baselines
from opere_rl.training import OfflineTraining, torch_threads, train_choosing_epoch

from real_logs_utils import (
    CLAIMS,
    VALUE_SCHEMA,
    VALUE_SCHEMA_NAME,
    VALUE_TOPIC,
    LogFile,
    Predictions,
    ReadSettings,
    baseline_inputs,
    as_mcap,
    check_logs,
    claims,
    default_logs,
    episode_units,
    mean_scores,
    offline_predictions,
    online_predictions,
    plot_values,
    prediction_rows,
    read_episodes,
    results_markdown,
    scores,
    split_counts,
    value_records,
    write_predictions_csv,
)


@dataclass(frozen=True)
class Config:
    """The recipe's settings (``--flags``); ``logs`` empty: the default radish logs."""

    logs: tuple[str, ...] = ()
    episode_steps: int = 120
    validation_fraction: float = 0.2
    test_fraction: float = 0.2
    seed: int = 0
    seeds: int = 3
    rate_hz: float = 2.0
    map_size: int = 32
    max_gap_s: float = 5.0
    gamma: float = 1.0
    epochs: int = 3
    batch_size: int = 64
    lr: float = 1e-3
    td_lrs: tuple[float, ...] = (1e-5, 1e-4)
    td_min_gain: float = 0.05
    hidden: int = 128
    members: int = 2
    threads: int = 1

    def __post_init__(self) -> None:
        if not self.validation_fraction + self.test_fraction < 1:
            raise OpereError(f"--validation-fraction {self.validation_fraction:g} + --test-fraction {self.test_fraction:g} "
                             "must be below 1 (the rest of each log trains)")
        if not self.td_lrs or any(not lr > 0 for lr in self.td_lrs):
            raise OpereError(f"--td-lrs must be learning rates > 0 (no TD is always among the choices), got {self.td_lrs}")
        if not 0 <= self.td_min_gain < 1:
            raise OpereError(f"--td-min-gain must be in [0, 1), got {self.td_min_gain:g}")

    @property
    def read_settings(self) -> ReadSettings:
        return ReadSettings(self.rate_hz, self.episode_steps, self.map_size, self.max_gap_s)


@dataclass
class LogData:
    """One log read and split, in its order: training, validation and test episodes (each with ``stamp``
    and ``mc_return``)."""

    log: LogFile
    mcap: Path  # the MCAP file read and copied (the log itself or its conversion)
    train: list[TensorDict]
    validation: list[TensorDict]
    test: list[TensorDict]
    report: ReadReport
    seconds: float

    @property
    def camera(self) -> bool:
        return keys.PIXELS in self.test[0].keys()


def load_logs(config: Config, logs: Sequence[LogFile], sources: Path, progress: bool) -> list[LogData]:
    """Read every log into whole episodes and split each in its order: train, validation, test
    (:func:`~real_logs_utils.split_counts`; OpereError: too few to split, or validation returns that are
    all equal)."""
    loaded = []
    for log in tqdm(logs, desc="logs", unit="log", disable=not progress, leave=False):
        start = time.perf_counter()
        mcap = as_mcap(log, sources, progress)
        episodes, report = read_episodes(mcap, config.read_settings, config.gamma, progress=progress, desc=log.name)
        validation, test = split_counts(len(episodes), config.validation_fraction, config.test_fraction, log, config.read_settings)
        train = len(episodes) - validation - test
        loaded.append(LogData(log, mcap, episodes[:train], episodes[train:-test], episodes[-test:], report,
                              time.perf_counter() - start))
    truth = mc_truth(validation_episodes(loaded))
    if not truth.max() > truth.min():
        raise OpereError("every validation step has the same MC return: there is nothing to choose the epoch "
                         "and the TD learning rate on (use longer logs or a larger --validation-fraction)")
    return loaded


def state_keys(data: Sequence[LogData]) -> tuple[str, ...]:
    """Camera and map images where every log has a camera, else the map image alone."""
    return (keys.PIXELS, keys.MAP_IMAGE) if all(d.camera for d in data) else (keys.MAP_IMAGE,)


def validation_episodes(data: Sequence[LogData]) -> list[TensorDict]:
    """Every log's validation episodes, log by log, in order."""
    return [e for d in data for e in d.validation]


def offline_values(module: MinEnsembleValue, episodes: Sequence[TensorDict]) -> torch.Tensor:
    """float32 [sum T]: the offline module's values over ``episodes``, in order."""
    return torch.cat([offline_predictions(module, e).value for e in episodes])


def train(
    config: Config, data: Sequence[LogData], image_keys: Sequence[str], seed: int, work: Path | None, progress: bool
) -> tuple[MinEnsembleValue, list[dict[str, float]], list[float]]:
    """The offline module, MC-trained on the training episodes of every log under ``seed`` with the epoch
    chosen on the validation episodes; its per-epoch losses and the validation NRMSE per epoch, from 0.

    It reads ``image_keys`` and ``time_left``: a finite-horizon value, the training returns' mean per
    time left (:class:`~opere_rl.modules.TimeBaseline`) plus what the images add, in the units of the
    residual returns (:func:`~opere_rl.modules.fit_time_baselines`). Epoch 0 is that baseline alone
    (the residual's output starts at zero); after every epoch the BatchNorm statistics are recomputed over
    the training steps (precise BN: without it the eval-mode predictions are nearly constant after a short
    training) and the NRMSE of the validation steps of all logs together is taken; the weights of the first
    epoch with the lowest are kept (:func:`~opere_rl.training.train_choosing_epoch`). Given a ``work``
    folder, the losses also go to ``work/metrics`` (TorchRL's CSV logger), the module to ``work/value_offline.pt``.
    """
    module = make_value_ensemble(config.members, horizon=config.episode_steps, image_keys=image_keys, hidden=config.hidden, seed=seed)
    steps = torch.cat([e.select(*module.in_keys, keys.MC_RETURN) for d in data for e in d.train])
    fit_time_baselines(module, steps[keys.TIME_LEFT], steps[keys.MC_RETURN])
    validation = validation_episodes(data)
    truth = mc_truth(validation)
    logger = CSVLogger("metrics", log_dir=str(work)) if work is not None else None

    def log_epoch(epoch: int, means: dict[str, float]) -> None:
        for name, value in means.items():
            logger.log_scalar(f"train/{name}", value, step=epoch + 1)

    training = OfflineTraining(epochs=config.epochs, batch_size=config.batch_size, lr=config.lr)
    history, curve = train_choosing_epoch(
        MCValueLoss(module), steps, training, module=module, score=lambda: nrmse(offline_values(module, validation), truth),
        seed=seed, on_epoch=log_epoch if logger else None, progress=progress, desc=f"MC training (seed {seed})",
    )
    if work is not None:
        checkpoint = {"image_keys": list(image_keys), "horizon": config.episode_steps, "hidden": config.hidden,
                      "members": config.members, "epoch": int(np.argmin(curve)), "state_dict": module.state_dict()}
        torch.save(checkpoint, work / "value_offline.pt")
    return module, history, curve


def td_name(lr: float) -> str:
    """A TD learning rate's name among the settings: ``"none"`` for 0, else ``"lr 1e-05"``."""
    return NO_ADAPTATION if lr == 0 else f"lr {lr:g}"


def online_run(config: Config, module: MinEnsembleValue, episodes: Sequence[TensorDict], lr: float, desc: str,
               progress: bool) -> tuple[list[Predictions], int]:
    """Per episode, Ours' online predictions (TD(0) at ``lr`` from the offline weights at each episode's
    start, each value before its update) and the TD updates skipped."""
    adapter = OnlineTDAdapter(module, lr=lr, gamma=config.gamma)
    online, skipped = [], 0
    bar = tqdm(total=sum(e.shape[0] for e in episodes), desc=desc, unit="step", disable=not progress, leave=False)
    with torch_threads(1), bar:
        for episode in episodes:
            online.append(online_predictions(adapter, episode, bar))
            skipped += adapter.skipped
    return online, skipped


def choose_td(config: Config, module: MinEnsembleValue, data: Sequence[LogData], seed: int, progress: bool) -> dict:
    """The TD learning rate, chosen on the validation episodes: no TD or one of ``config.td_lrs``, by the
    NRMSE of the validation steps of all logs together (:func:`~opere_rl.online.pick_online_setting`: TD
    only where it beats no TD by ``config.td_min_gain`` overall and its RMSE is no higher on any log's
    validation steps, so a rate that helps one building is not kept where it hurts another). Returns
    ``td_lr`` (0: no TD), ``validation_nrmse_by_td_lr`` and ``validation_rmse_by_td_lr_and_log`` by name."""
    validation = validation_episodes(data)
    truth = mc_truth(validation)
    lengths = [sum(e.shape[0] for e in d.validation) for d in data]
    rates = {td_name(lr): lr for lr in (0.0, *config.td_lrs)}
    values = {NO_ADAPTATION: offline_values(module, validation)}
    for name, lr in list(rates.items())[1:]:
        online, _ = online_run(config, module, validation, lr, f"validation: TD(0) {name} (seed {seed})", progress)
        values[name] = Predictions.cat(online).value
    scores = {name: nrmse(v, truth) for name, v in values.items()}
    per_log = {name: [rmse(a, b) for a, b in zip(v.split(lengths), truth.split(lengths))] for name, v in values.items()}
    best = pick_online_setting(scores, config.td_min_gain, per_log)
    return {
        "td_lr": rates[best],
        "validation_nrmse_by_td_lr": scores,
        "validation_rmse_by_td_lr_and_log": {name: dict(zip((d.log.name for d in data), r)) for name, r in per_log.items()},
    }


def rmse(pred: torch.Tensor, true: torch.Tensor) -> float:
    """Root-mean-square error of ``pred`` against ``true`` [T] (float64)."""
    return float((pred.double() - true.double()).pow(2).mean().sqrt())


@dataclass(frozen=True)
class Trained:
    """One training seed's outcome: the offline module (the chosen epoch's weights), its loss history,
    and what was chosen on the validation episodes (``tuning``: ``seed``, ``epoch``,
    ``validation_nrmse_by_epoch``, ``td_lr`` and :func:`choose_td`'s scores)."""

    module: MinEnsembleValue
    history: list[dict[str, float]]
    tuning: dict


def train_and_tune(config: Config, data: Sequence[LogData], image_keys: Sequence[str], seed: int, work: Path | None,
                   progress: bool) -> Trained:
    """:func:`train` then :func:`choose_td` under ``seed``: everything chosen, on validation episodes only."""
    module, history, curve = train(config, data, image_keys, seed, work, progress)
    td = choose_td(config, module, data, seed, progress)
    tuning = {"seed": seed, "epoch": int(np.argmin(curve)), "validation_nrmse_by_epoch": curve, **td}
    return Trained(module, history, tuning)


@dataclass(frozen=True)
class LogOutcome:
    """One log's evaluation: its ``results.json`` entry, the held-out MC returns [T], per training seed
    Ours' predictions w/ and w/o TD, the baselines' float64 [T] by name, per seed the held-out episodes'
    units of the claims (:func:`~real_logs_utils.episode_units`), the CSV rows (the first seed's)."""

    entry: dict
    truth: torch.Tensor
    online: list[Predictions]
    offline: list[Predictions]
    baselines: dict[str, torch.Tensor]
    units: list[list[dict]]
    rows: list[dict]


def fit_training_baselines(data: Sequence[LogData]) -> tuple[dict, dict]:
    """The Time-only and Coverage-only predictors fitted on the training episodes of every log (those
    the ensemble trains on), and what ``results.json`` records of the regression's fit."""
    baselines = fit_baselines(torch.cat([baseline_inputs(e) for d in data for e in d.train]))
    regression = baselines[COVERAGE_ONLY]
    fit = {
        COVERAGE_ONLY: {
            "features": regression.feature_names,
            "alpha": regression.alpha,
            "cv_mse": {repr(a): e for a, e in regression.cv_errors.items()},
        }
    }
    return baselines, fit


def predict(config: Config, trained: Trained, data: LogData, progress: bool) -> tuple[list[Predictions], list[Predictions], int]:
    """Per test episode, the offline predictions and the online ones at the seed's chosen TD learning rate
    (where it chose no TD, the offline ones); and the TD updates skipped."""
    offline = [offline_predictions(trained.module, episode) for episode in data.test]
    lr = trained.tuning["td_lr"]
    if lr == 0:
        return offline, offline, 0
    online, skipped = online_run(config, trained.module, data.test, lr, f"online TD(0) {data.log.name}", progress)
    return offline, online, skipped


def evaluate_log(
    config: Config, runs: Sequence[Trained], baselines: dict, data: LogData, work: Path, progress: bool
) -> LogOutcome:
    """Predict one log's test steps w/ and w/o TD (each seed's module and TD choice) and by the baselines,
    score them, and write its figure and annotated copy (the first seed's predictions)."""
    start = time.perf_counter()
    runs = [predict(config, trained, data, progress) for trained in runs]
    held_out = torch.cat([baseline_inputs(e) for e in data.test])
    baseline_values = {name: predictor.predict(held_out) for name, predictor in baselines.items()}
    predicted = time.perf_counter()
    truth = mc_truth(data.test)
    online, offline = [Predictions.cat(r[1]) for r in runs], [Predictions.cat(r[0]) for r in runs]
    per_seed = [{"with_td": scores(on.value, truth), "without_td": scores(off.value, truth)} for on, off in zip(online, offline)]
    lengths = [e.shape[0] for e in data.test]
    units = [episode_units(truth, lengths, {"Ours w/ TD": on.value, "Ours w/o TD": off.value, **baseline_values})
             for on, off in zip(online, offline)]
    name = data.log.name
    entry = {
        "source": str(data.log.path),
        "format": "carmen" if data.log.carmen else "mcap",
        "camera": data.camera,
        "raw_odometry": data.log.carmen,
        "episodes": {"train": len(data.train), "validation": len(data.validation), "test": len(data.test),
                     "validation_ids": [int(e[keys.EPISODE][0]) for e in data.validation],
                     "test_ids": [int(e[keys.EPISODE][0]) for e in data.test]},
        "steps": {"read": data.report.steps, "train": sum(e.shape[0] for e in data.train),
                  "validation": sum(e.shape[0] for e in data.validation), "test": int(truth.shape[0])},
        "with_td": mean_scores([p["with_td"] for p in per_seed]),
        "without_td": mean_scores([p["without_td"] for p in per_seed]),
        "per_seed": per_seed,
        "baselines": {name: scores(values, truth) for name, values in baseline_values.items()},
        "claims": claims(units, config.seed),
        "td_skipped_updates": [r[2] for r in runs],
        "figure": f"figures/value_{name}.png",
        "annotated_log": f"logs/{name}_value.mcap",
    }
    records = value_records(data.test, runs[0][1], runs[0][0])
    counts = copy_with_json_channel(data.mcap, work / entry["annotated_log"], VALUE_TOPIC, VALUE_SCHEMA_NAME, VALUE_SCHEMA, records,
                                    library="opere_rl recipes/real_logs.py", progress=progress, desc=name)
    entry["annotated_messages"] = dict(sorted(counts.items()))
    first = {"baselines": entry["baselines"], **per_seed[0]}
    plot_values(work / entry["figure"], name, data.test, online[0], offline[0], baseline_values, first, data.log.carmen)
    entry["seconds"] = {"read": data.seconds, "online": predicted - start, "write": time.perf_counter() - predicted}
    rows = list(prediction_rows(name, data.test, runs[0][1], runs[0][0], baseline_values))
    return LogOutcome(entry, truth, online, offline, baseline_values, units, rows)


def mc_truth(episodes: Sequence[TensorDict]) -> torch.Tensor:
    """float32 [T]: the MC returns of the steps of ``episodes``, in order."""
    return torch.cat([e[keys.MC_RETURN][:, 0] for e in episodes])


def overall(outcomes: Sequence[LogOutcome], seed: int) -> dict:
    """Scores over the held-out steps of all logs together (Ours: mean over seeds, each seed's under
    ``per_seed``), the claims over every held-out episode, and the episode and step totals."""
    truth = torch.cat([o.truth for o in outcomes])
    entries = [o.entry for o in outcomes]
    seeds = range(len(outcomes[0].online))
    per_seed = [{"with_td": scores(torch.cat([o.online[s].value for o in outcomes]), truth),
                 "without_td": scores(torch.cat([o.offline[s].value for o in outcomes]), truth)} for s in seeds]
    return {
        "episodes": {k: sum(e["episodes"][k] for e in entries) for k in ("train", "validation", "test")},
        "steps": {k: sum(e["steps"][k] for e in entries) for k in ("read", "train", "validation", "test")},
        "with_td": mean_scores([p["with_td"] for p in per_seed]),
        "without_td": mean_scores([p["without_td"] for p in per_seed]),
        "per_seed": per_seed,
        "baselines": {
            name: scores(torch.cat([o.baselines[name] for o in outcomes]), truth) for name in outcomes[0].baselines
        },
        "claims": claims([[u for o in outcomes for u in o.units[s]] for s in seeds], seed),
    }


def write_results(work: Path, config: Config, results: dict, outcomes: Sequence[LogOutcome]) -> None:
    """``config.json``, ``results.json``, ``results.md`` and ``predictions.csv``."""
    (work / "config.json").write_text(json.dumps(asdict(config), indent=2) + "\n")
    (work / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (work / "results.md").write_text(results_markdown(results))
    write_predictions_csv(work / "predictions.csv", [row for o in outcomes for row in o.rows])


def run(config: Config, out: Path, *, overwrite: bool = False, progress: bool = True) -> dict:
    """The whole recipe, its outputs written to ``out``; returns what ``results.json`` holds."""
    start = time.perf_counter()
    logs = check_logs(config.logs or default_logs())
    with torch_threads(config.threads), atomic_folder(out, overwrite=overwrite) as work:
        with tempfile.TemporaryDirectory(prefix=".sources.", dir=work) as sources:  # CARMEN logs as MCAP
            data = load_logs(config, logs, Path(sources), progress)
            read = time.perf_counter()
            image_keys = state_keys(data)
            runs = [train_and_tune(config, data, image_keys, config.seed + i, work if i == 0 else None, progress)
                    for i in range(config.seeds)]
            trained = time.perf_counter()
            baselines, baseline_fit = fit_training_baselines(data)
            fitted = time.perf_counter()
            (work / "figures").mkdir()
            (work / "logs").mkdir()
            outcomes = [evaluate_log(config, runs, baselines, d, work, progress) for d in data]
        results = {
            "config": asdict(config),
            "state_keys": list(runs[0].module.in_keys),
            "train_history": runs[0].history,
            "train_histories": [r.history for r in runs],
            "tuning": {"min_gain": config.td_min_gain, "td_lrs": [0.0, *config.td_lrs], "per_seed": [r.tuning for r in runs]},
            "baseline_fit": baseline_fit,
            "claims": list(CLAIMS),
            "logs": {d.log.name: o.entry for d, o in zip(data, outcomes)},
            "overall": overall(outcomes, config.seed),
        }
        results["overall"]["seconds"] = {
            "read": read - start, "train_and_tune": trained - read, "baselines": fitted - trained,
            "evaluate": time.perf_counter() - fitted,
            "total": time.perf_counter() - start,
        }
        write_results(work, config, results, outcomes)
    return results


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text}")
    return value


def _learning_rates(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None
    if not all(v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"must all be positive (no TD is always a choice), got {text}")
    return values


def _gain(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text}")
    return value


def _batch_size(text: str) -> int:
    value = int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be at least 2 (BatchNorm trains on batches), got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    defaults = Config()
    parser = argparse.ArgumentParser(prog="real_logs", description=__doc__.split("\n\n")[0])
    parser.add_argument("logs", nargs="*", help="MCAP files or CARMEN logs (default: ../shared/data/radish/*.clf.bz2)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default outputs/real_logs/<date-time>)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    options = (
        ("--episode-steps", "episode_steps", positive_int, "decision steps per episode"),
        ("--validation-fraction", "validation_fraction", _fraction,
         "fraction of each log's episodes, after its training ones, that choose the epoch and the TD learning rate"),
        ("--test-fraction", "test_fraction", _fraction, "fraction of each log's last episodes held out for the test"),
        ("--seed", "seed", int, "seeds the initialisation and the batch order (the first training run)"),
        ("--seeds", "seeds", positive_int, "training runs (seeds --seed, --seed + 1, ...): scores are their mean, the claims' intervals resample them"),
        ("--rate", "rate_hz", positive_float, "decision rate (Hz)"),
        ("--map-size", "map_size", positive_int, "map image side (pixels)"),
        ("--max-gap", "max_gap_s", positive_float, "seconds of sensor silence that cut an episode"),
        ("--gamma", "gamma", discount, "discount of the MC returns and the TD(0) target"),
        ("--epochs", "epochs", positive_int, "offline MC training epochs (the epoch kept, 0 to this, is chosen on validation)"),
        ("--batch-size", "batch_size", _batch_size, "offline minibatch size"),
        ("--lr", "lr", positive_float, "offline Adam learning rate"),
        ("--td-lrs", "td_lrs", _learning_rates, "online TD(0) Adam learning rates to choose from on validation, "
         "comma-separated, beside no TD"),
        ("--td-min-gain", "td_min_gain", _gain, "relative validation NRMSE gain over no TD a learning rate needs to be chosen"),
        ("--hidden", "hidden", positive_int, "hidden width of each member's MLP head"),
        ("--members", "members", positive_int, "ensemble members"),
        ("--threads", "threads", positive_int, "torch threads for reading and training (online TD runs on 1)"),
    )
    for flag, field, kind, help_text in options:
        default = getattr(defaults, field)
        shown = ",".join(f"{v:g}" for v in default) if isinstance(default, tuple) else default
        parser.add_argument(flag, dest=field, type=kind, default=default, help=f"{help_text} (default {shown})")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; 0 on success, 2 on bad input (one line on stderr), 1 when interrupted."""
    args = build_parser().parse_args(argv)
    out = args.out or Path("outputs/real_logs") / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    fields = {k: v for k, v in vars(args).items() if k in Config.__dataclass_fields__}

    def action() -> None:
        results = run(Config(**{**fields, "logs": tuple(args.logs)}), out, overwrite=args.overwrite, progress=not args.quiet)
        print(results_markdown(results), end="")
        print(f"wrote {out} in {results['overall']['seconds']['total']:.0f} s")

    return run_command("real_logs", action)


if __name__ == "__main__":
    sys.exit(main())
