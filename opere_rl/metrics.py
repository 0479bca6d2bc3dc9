"""Evaluation metrics: NRMSE and R² of predicted against true values, decision regret, coverage,
a path's reversals and revisits, and bootstrap intervals over seeds and episodes.

Every metric takes tensors, numpy arrays or sequences and returns a float.
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
