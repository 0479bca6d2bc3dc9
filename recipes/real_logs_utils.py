"""Helpers of ``recipes/real_logs.py``: logs → fixed-length episodes, the value
module, offline and online predictions, the baselines' inputs, scores, and the
outputs (table, figures, annotated MCAP copies).

Every episode here is a flat TensorDict ``[T]`` in the key contract
(:mod:`opere_rl.keys`) with ``stamp`` float64 [] (log time, s) and
``mc_return`` float32 [1] added.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.data import with_time_left
from opere_rl.errors import OpereError
from opere_rl.io.carmen import is_carmen
from opere_rl.io.convert import carmen_to_mcap
from opere_rl.io.logs import iter_log_episodes
from opere_rl.io.mcap import list_topics, stamp_to_ns
from opere_rl.io.trajectories import ReadReport
from opere_rl.metrics import MIN_SEEDS_FOR_A_VERDICT, claim_verdict, mean_and_interval, nrmse, pooled_fit, r2_score
from opere_rl.modules import MinEnsembleValue, eval_mode
from opere_rl.online import OnlineTDAdapter
from opere_rl.predictors import COVERAGE_ONLY, TIME_ONLY
from opere_rl.rewards import mc_returns
from shared_data import SHARED_DATA

#: The real CARMEN logs beside the checkout (``../shared/data/radish``; ``OPERE_SHARED_DATA`` moves it).
DEFAULT_LOG_DIR = SHARED_DATA / "radish"
DEFAULT_LOG_GLOB = "*.clf.bz2"
LOG_SUFFIXES = (".clf.bz2", ".clf", ".mcap")
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: What the baselines read of a step (:mod:`opere_rl.predictors`).
BASELINE_KEYS = (keys.STEP, keys.EPISODE, keys.MC_RETURN, keys.COVERAGE, keys.CANDIDATES, keys.CANDIDATE_MASK)
#: The methods of the table and the figure, in their order: the baselines, then Ours.
METHODS = (TIME_ONLY, COVERAGE_ONLY, "Ours w/o TD", "Ours w/ TD")
#: The claims per log and overall, by name: (the method claimed better, the other), by NRMSE.
CLAIMS = {
    "Ours w/o TD predicts better than Time-only": ("Ours w/o TD", TIME_ONLY),
    "Ours w/ TD predicts better than Time-only": ("Ours w/ TD", TIME_ONLY),
    "Ours w/o TD predicts better than Coverage-only": ("Ours w/o TD", COVERAGE_ONLY),
    "Ours w/ TD predicts better than Coverage-only": ("Ours w/ TD", COVERAGE_ONLY),
    "TD adaptation lowers NRMSE (w/ TD against w/o TD)": ("Ours w/ TD", "Ours w/o TD"),
}
#: predictions.csv columns of the baselines.
BASELINE_COLUMNS = {TIME_ONLY: "time_only", COVERAGE_ONLY: "coverage_only"}

VALUE_TOPIC = "/exploration/value"
VALUE_SCHEMA_NAME = "opere_rl/ExplorationValue"
VALUE_SCHEMA = {
    "title": VALUE_SCHEMA_NAME,
    "description": "The state value (expected coverage reward still to come in the episode) predicted at a "
    "decision step: the min-ensemble after online TD(0) adaptation (value), its members and their spread, "
    "the offline (MC-trained, no TD) estimate, and the Monte-Carlo return it is scored against",
    "type": "object",
    "properties": {
        "stamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
            "required": ["sec", "nsec"],
        },
        "episode": {"type": "integer"},
        "step": {"type": "integer"},
        "value": {"type": "number"},
        "members": {"type": "array", "items": {"type": "number"}},
        "std": {"type": "number"},
        "offline_value": {"type": "number"},
        "mc_return": {"type": "number"},
    },
    "required": ["stamp", "episode", "step", "value", "members", "std", "offline_value", "mc_return"],
}


# ---------------------------------------------------------------------------
# Logs


@dataclass(frozen=True)
class LogFile:
    """A log given on the command line: its path, a short unique name, and whether it is CARMEN (else MCAP)."""

    path: Path
    name: str
    carmen: bool


def default_logs() -> list[Path]:
    """The radish logs beside the checkout; OpereError when there are none."""
    logs = sorted(DEFAULT_LOG_DIR.glob(DEFAULT_LOG_GLOB))
    if not logs:
        raise OpereError(f"no logs given and no {DEFAULT_LOG_GLOB} logs found there", DEFAULT_LOG_DIR)
    return logs


def log_name(path: Path) -> str:
    """``intel.clf.bz2`` → ``intel``: the file name without its log suffix."""
    name = path.name
    for suffix in LOG_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)]
    return path.stem


def check_logs(paths: Sequence[str | os.PathLike]) -> list[LogFile]:
    """Each path checked to be a readable CARMEN log or MCAP file, named uniquely (``a``, ``a-2``, ...).

    Raises:
        OpereError: a path is missing, a folder, or neither kind of log (an MCAP
            file's own damage is reported by :func:`~opere_rl.io.mcap.list_topics`).
    """
    logs, seen = [], Counter()
    for path in map(Path, paths):
        if not path.exists():
            raise OpereError("no such file", path)
        if path.is_dir():
            raise OpereError("is a folder, not a log file", path)
        carmen = is_carmen(path)
        if not carmen:
            with open(path, "rb") as file:
                if file.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    raise OpereError("neither a CARMEN log nor an MCAP file", path)
            list_topics(path)
        name = log_name(path)
        seen[name] += 1
        logs.append(LogFile(path, name if seen[name] == 1 else f"{name}-{seen[name]}", carmen))
    return logs


def as_mcap(log: LogFile, folder: Path, progress: bool) -> Path:
    """The log as an MCAP file: itself, or (CARMEN) its conversion written into ``folder``."""
    if not log.carmen:
        return log.path
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{log.name}.mcap"
    with tqdm(desc=f"convert {log.name}", unit="msg", disable=not progress, leave=False) as bar:
        carmen_to_mcap(log.path, target, on_message=lambda _: bar.update())
    return target


@dataclass(frozen=True)
class ReadSettings:
    """How a log becomes decision steps and episodes (TrajectoryOptions / MappingOptions fields)."""

    rate_hz: float
    episode_steps: int
    map_size: int
    max_gap_s: float

    def options(self) -> dict:
        """Keyword options of :func:`~opere_rl.io.iter_log_episodes`."""
        return {
            "rate_hz": self.rate_hz,
            "episode_steps": self.episode_steps,
            "map_size": self.map_size,
            "max_gap_s": self.max_gap_s,
            "stamps": True,
        }


def read_episodes(path: Path, settings: ReadSettings, gamma: float, *, progress: bool, desc: str) -> tuple[list[TensorDict], ReadReport]:
    """The whole episodes of ``settings.episode_steps`` steps of one log, each with ``mc_return``.

    The reader cuts the log every ``episode_steps`` steps and starts each
    episode with a fresh map; shorter pieces (the log's tail, pieces cut by a
    gap) are dropped, so every value is a return over the same horizon, and
    each step carries ``time_left`` (the steps left of that horizon, 0 after the last:
    :func:`~opere_rl.data.with_time_left`).
    """
    report = ReadReport(str(path))
    episodes = []
    with tqdm(desc=f"read {desc}", unit="msg", disable=not progress, leave=False) as bar:
        for episode in iter_log_episodes(path, report=report, on_message=lambda _: bar.update(), **settings.options()):
            if episode.shape[0] == settings.episode_steps:
                episode[keys.MC_RETURN] = mc_returns(episode[keys.NEXT, keys.REWARD], episode[keys.NEXT, keys.DONE], gamma)
                episodes.append(with_time_left(episode, settings.episode_steps))
    return episodes, report


def split_counts(num_episodes: int, validation_fraction: float, test_fraction: float, log: LogFile,
                 settings: ReadSettings) -> tuple[int, int]:
    """How many of a log's episodes validate and how many test, in its order: train (the earliest),
    validation (the next), test (the last). Each count is its fraction of the episodes rounded half up,
    at least one, and at most what leaves one episode to each earlier split (test first).

    Raises:
        OpereError: fewer than three whole episodes (one to train on, one to validate, one to test).
    """
    if num_episodes < 3:
        seconds = settings.episode_steps / settings.rate_hz
        raise OpereError(
            f"{num_episodes} whole episode{'' if num_episodes == 1 else 's'} of {settings.episode_steps} steps "
            f"({seconds:g} s of log each); "
            "at least 3 are needed to train on one, validate on one and test on one (lower --episode-steps)",
            log.path,
        )

    def share(fraction: float, most: int) -> int:
        return min(most, max(1, math.floor(fraction * num_episodes + 0.5)))

    test = share(test_fraction, num_episodes - 2)
    return share(validation_fraction, num_episodes - 1 - test), test


# ---------------------------------------------------------------------------
# The value module and its predictions


@dataclass(frozen=True)
class Predictions:
    """One episode's predictions: ``value`` float32 [T] (the ensemble minimum), ``members`` [T, E], ``std`` [T]."""

    value: torch.Tensor
    members: torch.Tensor
    std: torch.Tensor

    @staticmethod
    def cat(parts: Sequence[Predictions]) -> Predictions:
        """Episodes' predictions end to end: [sum T]."""
        return Predictions(*(torch.cat([getattr(p, f) for p in parts]) for f in ("value", "members", "std")))


def offline_predictions(module: MinEnsembleValue, episode: TensorDictBase) -> Predictions:
    """The offline module's estimates of every state of ``episode`` [T], in one batch (eval mode, no TD)."""
    with torch.inference_mode(), eval_mode(module):
        out = module(episode.select(*module.in_keys))
    key, members_key, std_key = module.out_keys
    return Predictions(out[key][:, 0].clone(), out[members_key][..., 0].clone(), out[std_key][:, 0].clone())


def td_inputs(episode: TensorDictBase, in_keys: Sequence[str]) -> TensorDictBase:
    """What a TD(0) step reads: the value inputs of s and s', the reward and the end flags."""
    nexts = [(keys.NEXT, k) for k in (*in_keys, keys.REWARD, keys.DONE, keys.TERMINATED)]
    return episode.select(*in_keys, *nexts)


def online_predictions(adapter: OnlineTDAdapter, episode: TensorDictBase, bar: tqdm) -> Predictions:
    """V(s_t) of each step of ``episode`` under θ' just before its TD(0) update, from the offline weights
    (``adapter.reset()`` first: each held-out episode is a new run)."""
    values, members = adapter.predict_episode(td_inputs(episode, adapter.module.in_keys), lambda t: bar.update())
    return Predictions(values, members, members.std(dim=-1, correction=0))


def baseline_inputs(episode: TensorDictBase) -> TensorDictBase:
    """The keys the baselines read (those of :data:`BASELINE_KEYS` the episode has; the predictors name a missing one)."""
    return episode.select(*BASELINE_KEYS, strict=False)


def mean_scores(per_seed: Sequence[dict[str, float | None]]) -> dict[str, float | None]:
    """Each score's mean over seeds (None where a seed has none)."""
    return {name: None if any(s[name] is None for s in per_seed) else sum(s[name] for s in per_seed) / len(per_seed)
            for name in per_seed[0]}


def episode_units(truth: torch.Tensor, lengths: Sequence[int], predictions: dict[str, torch.Tensor]) -> list[dict[str, torch.Tensor]]:
    """Per held-out episode (``lengths`` steps each, in order), its MC returns (``"truth"``) and each
    method's predictions: what the claims' bootstrap resamples."""
    parts = {"truth": truth.split(list(lengths)), **{m: p.split(list(lengths)) for m, p in predictions.items()}}
    return [{m: part[i] for m, part in parts.items()} for i in range(len(lengths))]


def claims(units_by_seed: Sequence[list[dict]], seed: int) -> dict[str, dict]:
    """Each claim of :data:`CLAIMS`: the paired NRMSE difference (claimed better − other), its mean over
    training seeds and 95 % bootstrap interval (seeds, then held-out episodes:
    :func:`~opere_rl.metrics.mean_and_interval`), and its verdict ("cannot tell" below
    :data:`~opere_rl.metrics.MIN_SEEDS_FOR_A_VERDICT` seeds, whatever the interval)."""
    out = {}
    for name, (better, other) in CLAIMS.items():
        difference = mean_and_interval([list(u) for u in units_by_seed], pooled_fit(nrmse, better, other), seed=seed)
        enough = len(units_by_seed) >= MIN_SEEDS_FOR_A_VERDICT
        out[name] = {"verdict": claim_verdict(difference["ci"], lower_is_better=True) if enough else "cannot tell",
                     "nrmse_difference": difference}
    return out


def scores(pred: torch.Tensor, true: torch.Tensor) -> dict[str, float | None]:
    """NRMSE (by the range of the truth) and R² of ``pred`` against ``true``; None where undefined (constant truth)."""
    out = {}
    for name, metric in (("nrmse", nrmse), ("r2", r2_score)):
        try:
            out[name] = metric(pred, true)
        except ValueError:
            out[name] = None
    return out


# ---------------------------------------------------------------------------
# Outputs


def value_records(
    episodes: Sequence[TensorDictBase], online: Sequence[Predictions], offline: Sequence[Predictions]
) -> list[tuple[int, bytes]]:
    """(log time ns, JSON payload) of one ``/exploration/value`` message per held-out step, in time order."""
    records = []
    for episode, with_td, without_td in zip(episodes, online, offline):
        for t in range(episode.shape[0]):
            ns = stamp_to_ns(float(episode[keys.STAMP][t]))
            record = {
                "stamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                "episode": int(episode[keys.EPISODE][t]),
                "step": int(episode[keys.STEP][t]),
                "value": float(with_td.value[t]),
                "members": with_td.members[t].tolist(),
                "std": float(with_td.std[t]),
                "offline_value": float(without_td.value[t]),
                "mc_return": float(episode[keys.MC_RETURN][t, 0]),
            }
            records.append((ns, json.dumps(record, allow_nan=False).encode()))
    return sorted(records, key=lambda r: r[0])


def write_predictions_csv(path: Path, rows: Iterable[dict]) -> None:
    """One row per held-out step (floats written exactly, as ``repr``)."""
    import csv

    rows = list(rows)
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def prediction_rows(
    name: str,
    episodes: Sequence[TensorDictBase],
    online: Sequence[Predictions],
    offline: Sequence[Predictions],
    baselines: dict[str, torch.Tensor],
) -> Iterator[dict]:
    """The ``predictions.csv`` rows of one log's held-out steps (``baselines``: name → [sum T] over ``episodes``)."""
    row = 0
    for episode, with_td, without_td in zip(episodes, online, offline):
        for t in range(episode.shape[0]):
            yield {
                "log": name,
                "episode": int(episode[keys.EPISODE][t]),
                "step": int(episode[keys.STEP][t]),
                "stamp_ns": stamp_to_ns(float(episode[keys.STAMP][t])),
                "mc_return": repr(float(episode[keys.MC_RETURN][t, 0])),
                "value": repr(float(with_td.value[t])),
                "std": repr(float(with_td.std[t])),
                "offline_value": repr(float(without_td.value[t])),
                "offline_std": repr(float(without_td.std[t])),
                **{BASELINE_COLUMNS[method]: repr(float(values[row])) for method, values in baselines.items()},
            }
            row += 1


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def _cell(score: dict, best: bool) -> str:
    text = f"{_fmt(score['nrmse'])} / {_fmt(score['r2'])}"
    return f"**{text}**" if best else text


def _claim_cell(claim: dict) -> str:
    difference = claim["nrmse_difference"]
    if difference["mean"] is None:
        return claim["verdict"]
    interval = "" if difference["ci"] is None else f" [{difference['ci'][0]:+.3f}, {difference['ci'][1]:+.3f}]"
    return f"{claim['verdict']} ({difference['mean']:+.3f}{interval})"


def method_scores(entry: dict) -> dict[str, dict]:
    """A ``results.json`` entry's scores by method name, in :data:`METHODS` order."""
    return {**entry["baselines"], "Ours w/o TD": entry["without_td"], "Ours w/ TD": entry["with_td"]}


def results_markdown(results: dict) -> str:
    """The results table: NRMSE and R² of the baselines and of Ours w/o and w/ TD on the test episodes,
    per log and overall (bold: the lowest NRMSE of the row); the claims; each seed's choices on validation."""
    config = results["config"]
    lines = [
        "# Real logs: value prediction against Monte-Carlo returns",
        "",
        f"State: {', '.join(results['state_keys'])}; Ours: the mean over {config['seeds']} training seeds; "
        f"episodes of {config['episode_steps']} steps at {config['rate_hz']:g} Hz; each log in its order: "
        f"training episodes, then {config['validation_fraction']:g} of them for validation (the epoch and the "
        f"TD learning rate), then the last {config['test_fraction']:g} for the test scored here. "
        "NRMSE normalised by the range of the MC returns. Baselines without images, fitted on the same "
        "training episodes: Time-only, the mean training return at the same step; Coverage-only, a ridge "
        "regression on the step, coverage counts and frontier count.",
        "",
        "| log | train episodes | validation episodes | test episodes | test steps | "
        + " | ".join(f"{m} NRMSE / R²" for m in METHODS) + " |",
        "|---|---:|---:|---:|---:|" + "---:|" * len(METHODS),
    ]
    rows = [(name, entry) for name, entry in results["logs"].items()] + [("**overall**", results["overall"])]
    for name, entry in rows:
        methods = method_scores(entry)
        errors = [s["nrmse"] for s in methods.values() if s["nrmse"] is not None]
        cells = [_cell(s, s["nrmse"] is not None and s["nrmse"] == min(errors)) for s in methods.values()]
        episodes = entry["episodes"]
        lines.append(
            f"| {name} | {episodes['train']} | {episodes['validation']} | {episodes['test']} | {entry['steps']['test']} | "
            + " | ".join(cells) + " |"
        )
    logs = {**results["logs"], "overall": results["overall"]}
    lines += [
        "",
        "Claims: the paired NRMSE difference (claimed better − other; < 0: the claim's way), mean over seeds "
        "[95 % bootstrap interval: seeds, then test episodes].",
        "",
        "| claim | " + " | ".join(logs) + " |",
        "|---|" + "---|" * len(logs),
        *(f"| {claim} | " + " | ".join(_claim_cell(entry["claims"][claim]) for entry in logs.values()) + " |" for claim in CLAIMS),
    ]
    tuning = results["tuning"]
    names = list(tuning["per_seed"][0]["validation_nrmse_by_td_lr"])
    lines += [
        "",
        f"Chosen on the validation episodes (all logs together), per seed: the epoch (0 = the time baseline alone, "
        f"of {config['epochs']}) with the lowest NRMSE, then TD(0) at a learning rate only where it lowers the "
        f"NRMSE by {100 * tuning['min_gain']:g} % or more and the RMSE of no log's validation steps rises.",
        "",
        "| seed | epoch | validation NRMSE by epoch | TD lr | " + " | ".join(f"validation NRMSE, TD {n}" for n in names) + " |",
        "|---:|---:|---|---:|" + "---:|" * len(names),
        *(f"| {t['seed']} | {t['epoch']} | {', '.join(f'{v:.3f}' for v in t['validation_nrmse_by_epoch'])} | "
          f"{t['td_lr']:g} | " + " | ".join(f"{t['validation_nrmse_by_td_lr'][n]:.4f}" for n in names) + " |"
          for t in tuning["per_seed"]),
    ]
    fit = results["baseline_fit"][COVERAGE_ONLY]
    lines += ["", f"Coverage-only: features {', '.join(fit['features'])} (standardised, with squares and products); "
              f"ridge strength {fit['alpha']:g} by leave-one-episode-out cross-validation."]
    if any(entry.get("raw_odometry") for entry in results["logs"].values()):
        lines += ["", "CARMEN logs carry raw odometry poses: their maps blur where the odometry drifted."]
    return "\n".join(lines) + "\n"


def plot_values(
    path: Path,
    name: str,
    episodes: Sequence[TensorDictBase],
    online: Predictions,
    offline: Predictions,
    baselines: dict[str, torch.Tensor],
    result: dict,
    raw_odometry: bool,
) -> None:
    """Predicted values w/ and w/o TD (lines; shaded: the members' range) and the baselines' (dashed)
    against the MC return over the held-out steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stamps = torch.cat([e[keys.STAMP] for e in episodes])
    seconds = (stamps - stamps[0]).numpy()
    truth = torch.cat([e[keys.MC_RETURN][:, 0] for e in episodes]).numpy()
    figure, axes = plt.subplots(figsize=(10, 4), layout="constrained")
    axes.plot(seconds, truth, color="black", linewidth=1.5, label="MC return")
    for (label, values), colour in zip(baselines.items(), ("tab:green", "tab:purple")):
        entry = result["baselines"][label]
        axes.plot(seconds, values.numpy(), color=colour, linewidth=1.0, linestyle="--",
                  label=f"{label} (NRMSE {_fmt(entry['nrmse'])}, R² {_fmt(entry['r2'])})")
    for label, colour, predictions, entry in (
        ("Ours w/o TD", "tab:blue", offline, result["without_td"]),
        ("Ours w/ TD", "tab:orange", online, result["with_td"]),
    ):
        members = predictions.members.numpy()
        axes.fill_between(seconds, members.min(axis=1), members.max(axis=1), color=colour, alpha=0.25, linewidth=0)
        axes.plot(seconds, predictions.value.numpy(), color=colour, linewidth=1.0,
                  label=f"{label} (NRMSE {_fmt(entry['nrmse'])}, R² {_fmt(entry['r2'])})")
    for episode in episodes[1:]:
        axes.axvline(float(episode[keys.STAMP][0] - stamps[0]), color="grey", linewidth=0.5, linestyle="--")
    axes.set_xlabel("log time since the first held-out step (s); dashed: episode starts")
    axes.set_ylabel("value (coverage reward to come)")
    title = f"{name}: held-out episodes (shaded: ensemble members' range)"
    if raw_odometry:
        title += "\nraw odometry poses: the map blurs where they drifted"
    axes.set_title(title, fontsize=10)
    axes.legend(fontsize=8, loc="upper right")
    figure.savefig(path, dpi=120)
    plt.close(figure)
