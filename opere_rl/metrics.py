"""Evaluation metrics: NRMSE and R² of predicted against true values, decision regret, coverage,
a path's reversals and revisits, bootstrap intervals over seeds and episodes and the verdict a
paired difference's interval gives, and the headroom a state value has over a time-only one.

Every metric takes tensors, numpy arrays or sequences and returns a float.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

ArrayLike = torch.Tensor | np.ndarray | list | tuple


def nrmse(pred: ArrayLike, true: ArrayLike, normalise: Literal["range", "prediction_range"] = "range") -> float:
    """Root-mean-square error of ``pred`` against ``true`` (same shape), divided by a range.

    ``normalise="range"``: by max(true) − min(true), the usual NRMSE;
    ``"prediction_range"``: by max(pred) − min(pred), the variant of the OPERE
    paper (Hu et al. 2023), under which the same errors score lower when the
    predictions spread more; compare it only with numbers computed the same way.

    Raises:
        ValueError: on mismatched shapes, no values, an unknown ``normalise``, or a zero range.
    """
    pred, true = _pair(pred, true)
    if normalise not in ("range", "prediction_range"):
        raise ValueError(f"normalise must be 'range' or 'prediction_range', got {normalise!r}")
    scale = true if normalise == "range" else pred
    spread = float(scale.max() - scale.min())
    if spread == 0.0:
        raise ValueError(f"NRMSE is undefined: the {'true values' if normalise == 'range' else 'predictions'} are all equal")
    return float(((pred - true) ** 2).mean().sqrt()) / spread


def r2_score(pred: ArrayLike, true: ArrayLike) -> float:
    """The coefficient of determination of ``pred`` against the truth: 1 − SS_res / SS_tot.

    SS_res = Σ (true − pred)², SS_tot = Σ (true − mean(true))²: 1 for a perfect
    prediction, 0 for the constant mean(true), negative when worse than it (the
    standard definition, e.g. scikit-learn's ``r2_score``), always measured
    against the truth. The OPERE paper prints its own R² formula, which may
    differ from this one (e.g. in what it normalises by); it could not be
    checked against the paper here, so compare with the paper's R² numbers
    with care.

    Raises:
        ValueError: on mismatched shapes, no values, or constant true values (SS_tot = 0).
    """
    pred, true = _pair(pred, true)
    total = float(((true - true.mean()) ** 2).sum())
    if total == 0.0:
        raise ValueError("R² is undefined: the true values are all equal")
    return 1.0 - float(((true - pred) ** 2).sum()) / total


def decision_regret(chosen: ArrayLike, expert: ArrayLike) -> float:
    """The fraction of decision points where the ``chosen`` option [M] differs from the ``expert``'s [M]."""
    chosen, expert = _pair(chosen, expert, dtype=torch.int64)
    return float((chosen != expert).to(torch.float64).mean())


def value_regret(chosen: ArrayLike, expert: ArrayLike, values: ArrayLike) -> float:
    """The mean value lost by the ``chosen`` options: mean_i (V_i[expert_i] − V_i[chosen_i]).

    Args:
        chosen, expert: int [M], the option picked at each of M decision points.
        values: float [M, C], the true value of each of the C options at each point.
    """
    chosen, expert = _pair(chosen, expert, dtype=torch.int64)
    values = torch.as_tensor(values, dtype=torch.float64)
    if values.ndim != 2 or values.shape[0] != len(chosen):
        raise ValueError(f"values must be [M, C] with M = {len(chosen)} decision points, got {list(values.shape)}")
    picked = values.gather(1, torch.stack([expert, chosen], dim=1))
    return float((picked[:, 0] - picked[:, 1]).mean())


def coverage_fraction(seen_cells: ArrayLike | int | float, reachable_cells: ArrayLike | int | float) -> float:
    """The fraction of the reachable cells that were seen.

    Either two boolean masks of one shape (|seen ∧ reachable| / |reachable|, so
    cells seen outside the reachable area do not count) or two counts.
    """
    seen, reachable = torch.as_tensor(seen_cells), torch.as_tensor(reachable_cells)
    if seen.dtype == torch.bool or reachable.dtype == torch.bool:
        if seen.shape != reachable.shape:
            raise ValueError(f"the masks differ in shape: {list(seen.shape)} and {list(reachable.shape)}")
        seen, reachable = (seen.bool() & reachable.bool()).sum(), reachable.bool().sum()
    if float(reachable) <= 0:
        raise ValueError("coverage is undefined: no reachable cells")
    return float(seen) / float(reachable)


def path_reversals(xy: ArrayLike, min_move_m: float = 0.1, angle_deg: float = 135.0) -> int:
    """How often a path turns back: consecutive moves (each longer than ``min_move_m``) whose headings
    differ by more than ``angle_deg``. ``xy`` [T, 2] the positions, in metres.

    Examples:
        >>> path_reversals([[0, 0], [1, 0], [2, 0], [1, 0], [1, 1], [1, 0]])
        2
    """
    moves = np.diff(np.asarray(xy, dtype=np.float64).reshape(-1, 2), axis=0)
    moves = moves[np.linalg.norm(moves, axis=1) > min_move_m]
    if len(moves) < 2:
        return 0
    unit = moves / np.linalg.norm(moves, axis=1, keepdims=True)
    cosine = np.clip((unit[1:] * unit[:-1]).sum(axis=1), -1.0, 1.0)
    return int(np.count_nonzero(cosine < math.cos(math.radians(angle_deg))))


def path_revisits(xy: ArrayLike, radius_m: float = 0.5, min_gap: int = 5) -> float:
    """The fraction of a path's positions within ``radius_m`` of a position it had at least ``min_gap``
    steps earlier (going back over its own path; standing still or driving on does not count).
    ``xy`` [T, 2] in metres; 0 for a path shorter than ``min_gap + 1``.

    Examples:
        >>> path_revisits([[0, 0], [1, 0], [2, 0], [1, 0], [0, 0]], radius_m=0.1, min_gap=2)
        0.4
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) <= min_gap:
        return 0.0
    distance = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    earlier = np.tril(np.ones_like(distance, dtype=bool), k=-min_gap)  # [t, u]: u <= t - min_gap
    return float(np.mean((earlier & (distance <= radius_m)).any(axis=1)))


@dataclass(frozen=True)
class Headroom:
    """How much of a return the state can explain beyond the time left (:func:`return_headroom`).

    ``var_return``: Var(G). ``time_only_mse``: E[(G − b(τ))²] of the time-only predictor on a world it
    was not fitted on. ``noise_mse``: E[Var(G | s)], the error of the true value V(s) itself, which no
    predictor of G from s can go below. ``world_level`` / ``state_level``: the variance of V(s) − b(τ)
    between the worlds' means and within each world (the rollout means' own sampling noise taken out).
    """

    var_return: float
    time_only_mse: float
    noise_mse: float
    world_level: float
    state_level: float

    @property
    def r2_time_only(self) -> float:
        return 1.0 - self.time_only_mse / self.var_return

    @property
    def r2_ceiling(self) -> float:
        """The highest R² any predictor of G from the state can reach (the true value's)."""
        return 1.0 - self.noise_mse / self.var_return

    @property
    def explainable(self) -> float:
        """The share of the time-only predictor's squared error the true value removes."""
        return 1.0 - self.noise_mse / self.time_only_mse


def return_headroom(returns: ArrayLike, rollout_returns: ArrayLike, time_left: ArrayLike, worlds: ArrayLike) -> Headroom:
    """What any predictor of the return from the state can gain over one from the time left alone.

    For N states: ``returns`` [N], the return G that followed each in its episode; ``rollout_returns``
    [N, n] (n ≥ 2), the returns of n further independent rollouts from it (their mean estimates V(s),
    their sample variance Var(G | s)); ``time_left`` [N] (τ, compared exactly); ``worlds`` [N], the world
    each state lies in. The time-only value b(τ) of a state is the mean rollout value of the states with
    the same τ in the *other* worlds (leave one world out), as a time-only predictor meets a new world.

    Raises:
        ValueError: on mismatched lengths, fewer than two rollouts, fewer than two worlds, or a τ seen in
            one world only.

    Examples:
        >>> h = return_headroom([5, 3, 10, 2], [[4, 6], [1, 3], [8, 10], [2, 2]], [2, 1, 2, 1], [0, 0, 1, 1])
        >>> h.time_only_mse, h.noise_mse, round(h.explainable, 4), round(h.r2_ceiling, 4)
        (10.5, 1.5, 0.8571, 0.8421)
    """
    returns = np.asarray(returns, dtype=np.float64).reshape(-1)
    rollouts = np.asarray(rollout_returns, dtype=np.float64)
    tau, world = np.asarray(time_left).reshape(-1), np.asarray(worlds).reshape(-1)
    if rollouts.ndim != 2 or rollouts.shape[1] < 2:
        raise ValueError(f"rollout_returns must be [N, n] with n >= 2 rollouts per state, got {list(rollouts.shape)}")
    if not len(returns) == len(rollouts) == len(tau) == len(world):
        raise ValueError(f"lengths differ: {len(returns)} returns, {len(rollouts)} states of rollouts, {len(tau)} times, {len(world)} worlds")
    if len(np.unique(world)) < 2:
        raise ValueError("need states from at least two worlds (the time-only value is fitted on the others)")
    value, noise = rollouts.mean(axis=1), rollouts.var(axis=1, ddof=1)
    baseline = np.empty_like(value)
    for i in range(len(value)):
        others = (tau == tau[i]) & (world != world[i])
        if not others.any():
            raise ValueError(f"time left {tau[i]} is seen in world {world[i]} only: no time-only value for it")
        baseline[i] = value[others].mean()
    excess = value - baseline
    means = {w: excess[world == w].mean() for w in np.unique(world)}
    between = np.array([means[w] for w in world])
    return Headroom(
        var_return=float(returns.var()),
        time_only_mse=float(((returns - baseline) ** 2).mean()),
        noise_mse=float(noise.mean()),
        world_level=float(between.var()),
        state_level=float(max(((excess - between) ** 2).mean() - (noise / rollouts.shape[1]).mean(), 0.0)),
    )


def _pair(first: ArrayLike, second: ArrayLike, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Both as flat tensors of ``dtype``; ValueError unless they have one shape and at least one value."""
    first, second = torch.as_tensor(first), torch.as_tensor(second)
    if first.shape != second.shape:
        raise ValueError(f"shapes differ: {list(first.shape)} and {list(second.shape)}")
    if first.numel() == 0:
        raise ValueError("no values")
    return first.reshape(-1).to(dtype), second.reshape(-1).to(dtype)


def bootstrap_interval(
    groups: list[list],
    statistic: Callable[[list], float | None],
    *,
    confidence: float = 0.95,
    resamples: int = 1000,
    seed: int = 0,
) -> list[float] | None:
    """The percentile bootstrap interval [lo, hi] of the mean over groups of a per-group statistic.

    Two-level resampling, as for results over seeds and the test episodes
    within each: draw len(groups) groups with replacement, then within each
    drawn group its units (e.g. episodes) with replacement, apply ``statistic``
    to each drawn group's units and average over the groups. Groups whose
    statistic is None (undefined on a resample, e.g. R² on constant values)
    are left out of that resample's mean. None when no resample gives a value.

    A resample of a group is a multiset of its units: ``statistic`` must not
    depend on their order (it is evaluated once per distinct multiset, so a
    group of two episodes costs three evaluations, not ``resamples``).

    Args:
        groups: per group (seed), its units; a unit is anything ``statistic`` takes a list of.
        statistic: units → a number (or None).
    """
    groups = [list(g) for g in groups if len(g)]
    if not groups:
        return None
    rng = np.random.default_rng(seed)
    count, sizes = len(groups), np.array([len(g) for g in groups])
    picked = rng.integers(count, size=(resamples, count))  # [R, G]: the groups drawn by each resample
    size = sizes[picked][..., None]  # [R, G, 1]
    draws = np.floor(rng.random((resamples, count, int(sizes.max()))) * size).astype(np.int64)  # [R, G, W]
    draws = np.where(np.arange(sizes.max()) < size, draws, sizes.max())  # past a group's size: padding, sorted last
    multisets = np.concatenate([picked[..., None], np.sort(draws, axis=-1)], axis=-1).reshape(resamples * count, -1)
    distinct, inverse = np.unique(multisets, axis=0, return_inverse=True)
    values = np.full(len(distinct), np.nan)
    for row, (g, *units) in enumerate(distinct.tolist()):
        value = statistic([groups[g][i] for i in units if i < sizes[g]])
        if value is not None and math.isfinite(value):
            values[row] = value
    per_draw = values[inverse.reshape(-1)].reshape(resamples, count)  # [R, G], nan where undefined
    defined = ~np.isnan(per_draw)
    if not defined.any():
        return None
    rows = defined.any(axis=1)
    estimates = np.nansum(per_draw[rows], axis=1) / defined[rows].sum(axis=1)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(estimates, [tail, 100.0 - tail])
    return [float(low), float(high)]


def claim_verdict(ci: list[float] | tuple[float, float] | None, lower_is_better: bool) -> str:
    """"holds" / "does not hold" where the interval ``ci`` [lo, hi] of (claimed better − other) excludes 0
    the right / wrong way, else "cannot tell" (also where there is no interval).

    Examples:
        >>> claim_verdict([-0.3, -0.1], lower_is_better=True), claim_verdict([-0.1, 0.2], True), claim_verdict(None, False)
        ('holds', 'cannot tell', 'cannot tell')
    """
    if ci is None:
        return "cannot tell"
    low, high = ci
    better, worse = (high < 0, low > 0) if lower_is_better else (low > 0, high < 0)
    return "holds" if better else "does not hold" if worse else "cannot tell"


#: Seeds (groups) a claim needs for a verdict other than "cannot tell": one seed's interval omits the seed-to-seed noise.
MIN_SEEDS_FOR_A_VERDICT = 2


def pooled_fit(metric: Callable[[ArrayLike, ArrayLike], float], key: str, other: str | None = None) -> Callable[[list], float | None]:
    """A statistic for :func:`bootstrap_interval`: units (dicts holding ``"truth"`` and each method's predictions,
    [T_i] tensors, e.g. one per episode) → ``metric(predictions, truth)`` of ``key`` over the units' steps together,
    minus ``other``'s (a paired difference) where given; None where the metric is undefined (its ValueError, e.g. a
    constant truth on a resample)."""

    def score(units: list[dict], name: str) -> float | None:
        try:
            return metric(torch.cat([u[name] for u in units]), torch.cat([u["truth"] for u in units]))
        except ValueError:
            return None

    def statistic(units: list[dict]) -> float | None:
        value = score(units, key)
        if other is None or value is None:
            return value
        base = score(units, other)
        return None if base is None else value - base

    return statistic


def gain_over_baseline(units: list[tuple[float, float]]) -> float | None:
    """A statistic for :func:`bootstrap_interval`: 1 − Σ squared error / Σ the baseline's squared error over
    ``units``, each (a method's summed squared error, the baseline's) on one unit (e.g. a test episode); the
    share of the baseline's error the method removes. None where the baseline is exact (its sum 0).

    Examples:
        >>> gain_over_baseline([(1.0, 4.0), (2.0, 2.0)])
        0.5
    """
    base = sum(u[1] for u in units)
    return None if base <= 0 else 1.0 - sum(u[0] for u in units) / base


def mean_and_interval(groups: list[list], statistic: Callable[[list], float | None], *, seed: int = 0) -> dict:
    """``{"mean", "ci"}``: the mean over groups (seeds) of ``statistic`` on all of a group's units (None where no
    group has a finite value) and its :func:`bootstrap_interval` (groups, then units)."""
    values = [statistic(g) for g in groups if g]
    present = [v for v in values if v is not None and math.isfinite(v)]
    return {"mean": float(np.mean(present)) if present else None, "ci": bootstrap_interval(groups, statistic, seed=seed)}
