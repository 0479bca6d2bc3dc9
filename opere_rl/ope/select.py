"""Off-policy selection: rank candidate policies from one batch of logged data, and score the ranking against true values.

:func:`select` estimates every candidate with every method (:func:`~opere_rl.ope.estimate`),
ranks them, and where true values are given reports SCOPE-RL's selection metrics
(:func:`selection_metrics`), each with a bootstrap interval over the logged
episodes (the same resamples for every policy). :func:`plot_selection` draws
estimate ± interval against the truth, per policy and method.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from opere_rl.ope import select
    >>> g = torch.Generator().manual_seed(0)
    >>> n = 400  # one-step episodes of a 3-armed bandit, uniform behaviour
    >>> action = torch.randint(0, 3, (n,), generator=g)
    >>> reward = (torch.tensor([0.2, 0.5, 0.8])[action] + 0.1 * torch.randn(n, generator=g)).unsqueeze(-1)
    >>> data = TensorDict({"action": action, "action_log_prob": torch.full((n,), -torch.log(torch.tensor(3.0))),
    ...     "episode": torch.arange(n), "next": {"reward": reward, "done": torch.ones(n, 1, dtype=torch.bool)}}, [n])
    >>> def arm(k):  # a deterministic-ish policy that mostly pulls arm k
    ...     probs = torch.full((3,), 0.05).index_fill(0, torch.tensor(k), 0.9)
    ...     return lambda td: td.set(("target", "action_probs"), probs.expand(td.shape[0], 3))
    >>> policies = {"arm0": arm(0), "arm1": arm(1), "arm2": arm(2)}
    >>> truth = {name: 0.9 * v + 0.05 * (1.5 - v) for name, v in zip(policies, (0.2, 0.5, 0.8))}
    >>> result = select(data, policies, methods=("is", "wis"), gamma=1.0, true_values=truth, threshold=0.5)
    >>> result.ranking["wis"]
    ['arm2', 'arm1', 'arm0']
    >>> result.metrics["wis"]["spearman"].value, result.metrics["wis"]["regret@1"].value
    (1.0, 0.0)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from opere_rl.atomic import atomic_file
from opere_rl.ope.bootstrap import percentile_interval
from opere_rl.ope.estimate import OPEResult, estimate

Policy = Callable[[TensorDictBase], TensorDictBase | None]


@dataclass(frozen=True)
class Metric:
    """A selection metric on all the data, and its bootstrap interval over the logged episodes."""

    value: float
    ci_low: float
    ci_high: float


@dataclass(frozen=True)
class Selection:
    """Every method's estimates per policy, its ranking (best first) and, given true values, its selection metrics."""

    estimates: dict[str, dict[str, OPEResult]]
    ranking: dict[str, list[str]]
    true_values: dict[str, float] | None
    metrics: dict[str, dict[str, Metric]] | None


def selection_metrics(
    estimates: Sequence[float], true_values: Sequence[float], *, k: int = 1, threshold: float | None = None
) -> dict[str, float]:
    """SCOPE-RL's selection metrics of one set of estimates against the true values (same policy order).

    - ``spearman``: Spearman rank correlation of estimates and true values.
    - ``regret@k``: best true value minus the best true value among the k
      policies with the highest estimates.
    - ``nmse``: mean squared error of the estimates over the variance of the
      true values (population).
    - ``type_i``, ``type_ii`` (with ``threshold``): among the policies truly
      below the threshold, the fraction the estimate puts at or above it
      (deployed though unsafe); among those truly at or above it, the fraction
      the estimate puts below it (safe but rejected). nan where a group is empty.

    >>> m = selection_metrics([1.0, 2.0, 4.0], [1.0, 3.0, 2.0], k=1, threshold=1.5)
    >>> round(m["spearman"], 3), m["regret@1"], round(m["nmse"], 3), m["type_i"], m["type_ii"]
    (0.5, 1.0, 2.5, 0.0, 0.0)
    """
    est, true = np.asarray(estimates, dtype=float), np.asarray(true_values, dtype=float)
    if est.shape != true.shape or est.ndim != 1 or len(est) < 2:
        raise ValueError(f"need one estimate per policy for at least two policies, got {est.shape} and {true.shape}")
    if not 1 <= k <= len(est):
        raise ValueError(f"k must be in 1 .. {len(est)}, got {k}")
    top = np.argsort(-est, kind="stable")[:k]
    spread = true.var()
    metrics = {
        "spearman": float(spearmanr(est, true).statistic) if est.std() > 0 and spread > 0 else math.nan,
        f"regret@{k}": float(true.max() - true[top].max()),
        "nmse": float(((est - true) ** 2).mean() / spread) if spread > 0 else math.nan,
    }
    if threshold is not None:
        bad, good = true < threshold, true >= threshold
        metrics["type_i"] = float((est[bad] >= threshold).mean()) if bad.any() else math.nan
        metrics["type_ii"] = float((est[good] < threshold).mean()) if good.any() else math.nan
    return metrics


def select(
    data: TensorDictBase | ReplayBuffer,
    policies: Mapping[str, Policy],
    *,
    methods: Sequence[str] = ("wis", "wpdis", "dr"),
    gamma: float,
    true_values: Mapping[str, float] | None = None,
    k: int = 1,
    threshold: float | None = None,
    confidence: float = 0.95,
    **estimate_kwargs,
) -> Selection:
    """Rank ``policies`` by each of ``methods`` from the logged ``data``; score the rankings where ``true_values`` are given.

    Args:
        data: logged steps, as :func:`~opere_rl.ope.estimate` takes them (collector output included).
        policies: name -> target policy (a TensorDict module or callable, as for ``estimate``).
        methods: estimators to rank by (any of :data:`~opere_rl.ope.METHODS`).
        gamma: discount.
        true_values: name -> the policy's true value (e.g. exact by dynamic
            programming, or closed-loop returns): adds :func:`selection_metrics`
            per method, with bootstrap intervals.
        k: the k of ``regret@k``.
        threshold: the value a policy must reach to be deployed (Type I/II errors).
        confidence: coverage of every interval.
        estimate_kwargs: passed to ``estimate`` (``seed``, ``n_bootstrap``,
            ``tabular``, ``q_function``, ``keys``, ...); the same ``seed`` for
            every policy pairs their bootstrap resamples.
    """
    if len(policies) < 2:
        raise ValueError(f"selection needs at least two policies, got {len(policies)}")
    names = list(policies)
    estimates = {
        m: {name: estimate(data, policies[name], method=m, gamma=gamma, confidence=confidence, **estimate_kwargs) for name in names}
        for m in methods
    }
    ranking = {m: sorted(names, key=lambda n, m=m: -estimates[m][n].value) for m in methods}
    if true_values is None:
        return Selection(estimates, ranking, None, None)
    missing = [n for n in names if n not in true_values]
    if missing:
        raise ValueError(f"true_values lacks {missing}")
    truth = [float(true_values[n]) for n in names]
    metrics = {}
    for m in methods:
        point = selection_metrics([estimates[m][n].value for n in names], truth, k=k, threshold=threshold)
        resampled = np.array([estimates[m][n].resamples for n in names])  # [P, B]
        per_resample = [selection_metrics(resampled[:, b], truth, k=k, threshold=threshold) for b in range(resampled.shape[1])]
        metrics[m] = {name: _metric(value, [r[name] for r in per_resample], confidence) for name, value in point.items()}
    return Selection(estimates, ranking, {n: true_values[n] for n in names}, metrics)


def _metric(value: float, resampled: list[float], confidence: float) -> Metric:
    finite = torch.tensor([r for r in resampled if math.isfinite(r)], dtype=torch.float64)
    low, high = percentile_interval(finite, confidence) if len(finite) > 1 else (math.nan, math.nan)
    return Metric(value=value, ci_low=low, ci_high=high)


def estimate_rows(selection: Selection, truth_label: str = "truth") -> list[str]:
    """Markdown table rows: the true values (labelled ``truth_label``), then each method's estimate [interval]
    per policy and how many of its intervals hold the truth (``selection`` must have true values)."""
    truth, names = selection.true_values, list(selection.true_values)
    rows = ["| method | " + " | ".join(names) + " | truth in CI |", "|---" * (len(names) + 2) + "|"]
    rows.append(f"| {truth_label} | " + " | ".join(f"{truth[n]:.3f}" for n in names) + " | |")
    for method, per_policy in selection.estimates.items():
        cells = [f"{per_policy[n].value:.3f} [{per_policy[n].ci_low:.3f}, {per_policy[n].ci_high:.3f}]" for n in names]
        inside = sum(per_policy[n].ci_low <= truth[n] <= per_policy[n].ci_high for n in names)
        rows.append(f"| {method} | " + " | ".join(cells) + f" | {inside}/{len(names)} |")
    return rows


def metric_rows(selection: Selection) -> list[str]:
    """Markdown table rows: each method's selection metrics with their bootstrap intervals (n/a where undefined)."""
    names = list(next(iter(selection.metrics.values())))
    rows = ["| method | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for method, metrics in selection.metrics.items():
        cells = [f"{m.value:.3f} [{m.ci_low:.3f}, {m.ci_high:.3f}]" if math.isfinite(m.value) else "n/a" for m in metrics.values()]
        rows.append(f"| {method} | " + " | ".join(cells) + " |")
    return rows


def plot_selection(selection: Selection, path: str | Path) -> Path:
    """Estimate ± interval of each policy, one panel per method, with the true values where known; PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(selection.estimates)
    names = list(next(iter(selection.estimates.values())))
    cols = min(5, len(methods))
    rows = math.ceil(len(methods) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.4 * rows), sharey=True, squeeze=False)
    x = np.arange(len(names))
    for ax in axes.flat[len(methods) :]:
        ax.set_visible(False)
    for ax, m in zip(axes.flat, methods):
        res = [selection.estimates[m][n] for n in names]
        values = np.array([r.value for r in res])
        err = np.array([[r.value - r.ci_low for r in res], [r.ci_high - r.value for r in res]])
        ax.errorbar(x, values, yerr=np.clip(err, 0, None), fmt="o", capsize=3, label="estimate ± CI")
        if selection.true_values is not None:
            ax.plot(x, [selection.true_values[n] for n in names], "k_", markersize=14, mew=2, label="true")
        title = m
        if selection.metrics is not None:
            title += f"  (ρ={selection.metrics[m]['spearman'].value:.2f})"
        ax.set_title(title)
        ax.set_xticks(x, names, rotation=45, ha="right")
    for row in axes:
        row[0].set_ylabel("policy value")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
