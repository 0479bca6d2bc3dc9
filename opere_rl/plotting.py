"""Figures of the OPERE evaluation (matplotlib, written atomically as PNG).

- :func:`value_figure`: predicted against true value over the exploration
  percentage, one panel per environment, the ensemble's spread as a band
  (the paper's Fig. 4).
- :func:`coverage_figure`: camera and LiDAR coverage over mission time in
  closed loop, one column per environment.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opere_rl.atomic import atomic_file

#: One colour per method, the same in every figure.
METHOD_COLOURS = {
    "true": "black",
    "Ours": "tab:red",
    "w/o TD": "tab:pink",
    "single network": "tab:brown",
    "IS": "tab:blue",
    "FQE": "tab:green",
    "DICE": "tab:purple",
    "Frontier": "tab:gray",
    "Nearest-frontier": "tab:olive",
    "Time-only": "tab:orange",
    "Coverage-only": "tab:cyan",
    "Map-statistics": "darkgoldenrod",
    "Pose": "darkslateblue",
}


@dataclass(frozen=True)
class ValueTrace:
    """One test episode's values: ``x`` [T] (exploration %), ``truth`` [T], ``predictions`` {method: [T]},
    and the ensemble's ``members`` [T, E] (Ours), whose min and max bound the band."""

    x: np.ndarray
    truth: np.ndarray
    predictions: Mapping[str, np.ndarray]
    members: np.ndarray | None = None


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")


def value_figure(traces: Mapping[str, ValueTrace], path: str | os.PathLike) -> Path:
    """Fig. 4: per environment, the true value and each method's prediction over exploration %.

    The value axis spans the truth's range with a margin: a prediction far off that scale
    (an unstable baseline) is cut at the panel's edge instead of flattening the rest."""
    plt = _pyplot()
    names = list(traces)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, name in zip(axes[0], names):
        trace = traces[name]
        if trace.members is not None and trace.members.shape[-1] > 1:
            ax.fill_between(trace.x, trace.members.min(-1), trace.members.max(-1), color=METHOD_COLOURS["Ours"], alpha=0.2, lw=0, label="Ours (ensemble spread)")
        for method, values in trace.predictions.items():
            ax.plot(trace.x, values, color=METHOD_COLOURS.get(method), lw=1.2, label=method)
        ax.plot(trace.x, trace.truth, color=METHOD_COLOURS["true"], lw=2, ls="--", label="true (MC return)")
        low, high = float(np.min(trace.truth)), float(np.max(trace.truth))
        margin = 0.6 * max(high - low, 1e-6)
        ax.set_ylim(low - margin, high + margin)  # predictions far off the truth's scale leave the panel
        ax.set_title(name)
        ax.set_xlabel("exploration (%)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("state value")
    axes[0, -1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Predicted vs true state value along a test episode")
    path = Path(path)
    _save(fig, path)
    plt.close(fig)
    return path


def coverage_figure(
    coverage: Mapping[str, Mapping[str, Mapping[str, Sequence[Sequence[float]]]]], step_s: float, path: str | os.PathLike
) -> Path:
    """Closed-loop coverage over time: ``coverage[env][method][sensor]`` is a list over seeds of [T+1] fractions;
    the mean over seeds is drawn, the band spans their min and max."""
    plt = _pyplot()
    names = list(coverage)
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names), 6.0), squeeze=False, sharex="col")
    for col, name in enumerate(names):
        for row, sensor in enumerate(("camera", "lidar")):
            ax = axes[row, col]
            for method, series in coverage[name].items():
                runs = 100.0 * np.asarray(series[sensor], dtype=np.float64)  # [seeds, T+1]
                t = np.arange(runs.shape[1]) * step_s
                colour = METHOD_COLOURS.get(method)
                ax.plot(t, runs.mean(0), color=colour, lw=1.3, label=method)
                if len(runs) > 1:
                    ax.fill_between(t, runs.min(0), runs.max(0), color=colour, alpha=0.15, lw=0)
            ax.set_title(f"{name}: {sensor}")
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel("coverage (%)")
            if row == 1:
                ax.set_xlabel("mission time (s)")
    axes[0, -1].legend(fontsize=7, loc="lower right")
    fig.suptitle("Closed-loop exploration: the planner follows each method's values")
    path = Path(path)
    _save(fig, path)
    plt.close(fig)
    return path


def signal_figure(gains: Mapping[str, Mapping[str, Mapping[int, Mapping]]], path: str | os.PathLike,
                  xlabels: Mapping[str, str] | None = None) -> Path:
    """Gain over Time-only against the amount of training data: ``gains[env][predictor][n]`` holds
    ``gain`` and its interval ``ci`` [lo, hi] (fractions); one panel per environment, a bar per interval;
    the x axis is "training worlds" unless ``xlabels[env]`` says otherwise."""
    plt = _pyplot()
    names = list(gains)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, name in zip(axes[0], names):
        for offset, (method, by_n) in enumerate(gains[name].items()):
            n = np.array([int(k) for k in by_n], dtype=np.float64)
            value = 100.0 * np.array([np.nan if e["gain"] is None else e["gain"] for e in by_n.values()])
            low, high = (100.0 * np.array([np.nan if e["ci"] is None else e["ci"][i] for e in by_n.values()]) for i in (0, 1))
            x = n * (1.0 + 0.04 * offset)  # side by side on the log axis
            ax.errorbar(x, value, yerr=[value - low, high - value], fmt="o-", capsize=3, lw=1.2,
                        color=METHOD_COLOURS.get(method), label=method)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xscale("log")
        ticks = sorted({int(k) for by_n in gains[name].values() for k in by_n})
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        ax.set_title(name)
        ax.set_xlabel((xlabels or {}).get(name, "training worlds"))
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("gain over Time-only (% of its MSE)")
    axes[0, -1].legend(fontsize=7)
    fig.suptitle("What the observations explain of the return beyond time (95 % bootstrap intervals)", y=1.03)
    path = Path(path)
    _save(fig, path)
    plt.close(fig)
    return path
