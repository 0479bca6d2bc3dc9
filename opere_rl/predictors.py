"""Baselines that any learned value must beat: time-only, coverage-only and pose predictors.

All learn ``mc_return`` from training trajectories without any image:

- :class:`TimeOnlyPredictor`: the mean training return at the same step index;
- :class:`CoverageOnlyPredictor`: ridge regression on the step, the coverage
  counts C(t), L(t), O(t), the frontier count (and a time-left key where the
  data has one), with squares and pairwise products, its ridge strength chosen
  by leave-one-episode-out cross-validation on the training data;
- :class:`PosePredictor` (at a site, whose frame every mission shares):
  Coverage-only's regression with the robot's position added, and Gaussian
  bumps over the site's positions, alone and times the step.

Data is a flat TensorDict [N] in TorchRL's offline layout (the key contract,
:mod:`opere_rl.keys`): the steps of one episode contiguous and in time order.
An episode starts where ``episode`` changes or ``step`` does not increase, so
episodes of several logs that reuse the same ids stay apart. Both predictors
are exact and deterministic (float64, no sampling); ``predict`` returns
float64 [N]. The regression's linear algebra runs in torch, under torch's
thread setting (numpy's BLAS threads fight over a loaded CPU).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from opere_rl import keys
from opere_rl.errors import OpereError
from opere_rl.mapping import MAP_COLOURS, map_classes

TIME_ONLY = "Time-only"
COVERAGE_ONLY = "Coverage-only"
POSE = "Pose"
MAP_STATISTICS = "Map-statistics"

#: Ridge strengths tried by :class:`CoverageOnlyPredictor`'s cross-validation (0: least squares).
DEFAULT_ALPHAS = (0.0, 1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3, 1e4, 1e5)

FRONTIER_FEATURE = keys.CANDIDATE_FEATURES.index("frontier_cells")

#: Outer radii of the map image's inner and middle rings, as fractions of its half-width (the outer ring takes the rest).
MAP_RINGS = (1 / 3, 2 / 3)
_FRONTIER_CLASS, _UNKNOWN_CLASS = list(MAP_COLOURS).index("frontier"), list(MAP_COLOURS).index("unknown")
MAP_STATISTICS_NAMES = (*(f"map_{c}" for c in MAP_COLOURS), *(f"{c}_ring{i}" for c in ("frontier", "unknown") for i in range(3)))


def map_statistics(map_image: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """float64 [N, 11]: what a robot-centred map image shows, without a learned encoder: the share of its pixels
    in each class of :data:`~opere_rl.mapping.MAP_COLOURS` (5), then the frontier's and the unknown's share of
    the pixels in an inner, a middle and an outer ring around the robot (:data:`MAP_RINGS`; 3 + 3), from
    ``map_image`` uint8 [N, 3, M, M] (read ``chunk`` images at a time)."""
    size = map_image.shape[-1]
    centre = (size - 1) / 2
    rows, cols = np.mgrid[:size, :size]
    radius = np.hypot(rows - centre, cols - centre) / (size / 2)
    ring = np.digitize(radius, MAP_RINGS)  # 0, 1, 2
    ring_sizes = np.bincount(ring.ravel(), minlength=3)
    parts = []
    for start in range(0, map_image.shape[0], chunk):
        classes = map_classes(map_image[start : start + chunk].cpu().numpy()).reshape(-1, size * size)
        shares = np.stack([(classes == c).mean(1) for c in range(len(MAP_COLOURS))], axis=1)
        rings = [np.stack([(classes[:, ring.ravel() == i] == c).sum(1) / ring_sizes[i] for i in range(3)], axis=1)
                 for c in (_FRONTIER_CLASS, _UNKNOWN_CLASS)]
        parts.append(np.concatenate([shares, *rings], axis=1))
    return torch.from_numpy(np.concatenate(parts).astype(np.float64)) if parts else torch.zeros(0, len(MAP_STATISTICS_NAMES), dtype=torch.float64)


def _column(data: TensorDictBase, key: NestedKey, trailing: tuple[int | None, ...]) -> np.ndarray:
    """``data[key]`` as float64 numpy [N, *trailing] (None: any size; [N, 1] may stand for [N]).

    Raises:
        OpereError: naming the key, where it is missing, of another shape, or not finite.
    """
    if key not in data.keys(include_nested=True):
        raise OpereError(f"the data has no {key!r} key (present: {sorted(map(str, data.keys()))})")
    value = data.get(key)
    if value.ndim == 2 and trailing == () and value.shape[1] == 1:
        value = value[:, 0]
    shape = tuple(value.shape[1:])
    if len(shape) != len(trailing) or any(t is not None and t != d for t, d in zip(trailing, shape)):
        expected = "".join(f", {'*' if d is None else d}" for d in trailing)
        raise OpereError(f"{key!r} must be [N{expected}], got {list(value.shape)}")
    array = value.detach().cpu().to(torch.float64).numpy()
    if not np.isfinite(array).all():
        raise OpereError(f"{key!r} holds NaN or infinite values")
    return array


def _steps(data: TensorDictBase, key: NestedKey) -> np.ndarray:
    """int64 [N]: the step indices (OpereError: missing, not integer, or negative)."""
    if key not in data.keys(include_nested=True):
        raise OpereError(f"the data has no {key!r} key (present: {sorted(map(str, data.keys()))})")
    value = data.get(key)
    if value.ndim == 2 and value.shape[1] == 1:
        value = value[:, 0]
    if value.ndim != 1 or value.dtype.is_floating_point or value.dtype == torch.bool:
        raise OpereError(f"{key!r} must be an integer tensor [N], got {value.dtype} {list(value.shape)}")
    steps = value.cpu().to(torch.int64).numpy()
    if steps.size and steps.min() < 0:
        raise OpereError(f"{key!r} holds negative step indices")
    return steps


def episode_index(data: TensorDictBase, *, step_key: NestedKey = keys.STEP, episode_key: NestedKey = keys.EPISODE) -> np.ndarray:
    """int64 [N]: 0, 1, ... numbering the contiguous episodes of ``data``.

    A new episode starts where ``episode_key`` (if present) changes or ``step_key`` does not increase.
    """
    steps = _steps(data, step_key)
    starts = np.zeros(steps.shape[0], dtype=bool)
    if steps.size:
        starts[0] = True
        starts[1:] = steps[1:] <= steps[:-1]
        if episode_key in data.keys(include_nested=True):
            ids = data.get(episode_key).reshape(-1).cpu().numpy()
            starts[1:] |= ids[1:] != ids[:-1]
    return np.cumsum(starts) - 1


def _require_rows(n: int, what: str) -> None:
    if n == 0:
        raise OpereError(f"{what}: the data has no rows")


class TimeOnlyPredictor:
    """The mean training return at the same step index.

    Args:
        reached_only: per-step means over the episodes that reached the step
            (default); with False, over all training episodes, an episode that
            had ended before the step counting as a return of 0 (what is still
            to come after a terminal state).
        step_key, return_key, episode_key: where the step (int64 [N]), the
            return (float [N, 1]) and the episode id ([N], optional) are.

    After :meth:`fit`, ``means`` is float64 [S + 1]: the mean at steps 0..S,
    S the largest training step. With ``reached_only``, a step below S that no
    training row has takes the mean of the nearest step below it that has one
    (the first step seen where none is below), and a step beyond S the mean at
    S (the last step seen); otherwise both are 0 (no training episode had them).
    """

    name = TIME_ONLY

    def __init__(
        self,
        *,
        reached_only: bool = True,
        step_key: NestedKey = keys.STEP,
        return_key: NestedKey = keys.MC_RETURN,
        episode_key: NestedKey = keys.EPISODE,
    ):
        self.reached_only = reached_only
        self.step_key, self.return_key, self.episode_key = step_key, return_key, episode_key
        self.means: np.ndarray | None = None

    def fit(self, data: TensorDictBase) -> TimeOnlyPredictor:
        """Store the per-step mean return of ``data`` [N]; returns ``self``."""
        steps = _steps(data, self.step_key)
        returns = _column(data, self.return_key, ())
        _require_rows(steps.shape[0], self.name)
        size = int(steps.max()) + 1
        sums = np.bincount(steps, weights=returns, minlength=size)
        if self.reached_only:
            counts = np.bincount(steps, minlength=size)
            seen = np.flatnonzero(counts)
            # Each step takes the mean of the last seen step at or below it (the first seen one below that).
            last = seen[np.clip(np.searchsorted(seen, np.arange(size), side="right") - 1, 0, None)]
            self.means = sums[last] / counts[last]
        else:
            episodes = int(episode_index(data, step_key=self.step_key, episode_key=self.episode_key)[-1]) + 1
            self.means = sums / episodes
        return self

    def predict(self, data: TensorDictBase) -> torch.Tensor:
        """float64 [N]: the fitted mean at each row's step."""
        if self.means is None:
            raise RuntimeError(f"{self.name}: call fit before predict")
        steps = _steps(data, self.step_key)
        beyond = self.means[-1] if self.reached_only else 0.0
        padded = np.append(self.means, beyond)
        return torch.from_numpy(padded[np.minimum(steps, self.means.shape[0])])


def ridge(features: torch.Tensor, target: torch.Tensor, alpha: float) -> tuple[torch.Tensor, float]:
    """Ridge regression with an unpenalised intercept: argmin ||y − b − Xw||² + α||w||².

    Args:
        features: float64 [N, P]; target: float64 [N]; alpha ≥ 0 (0: the
            minimum-norm least-squares solution).

    Returns:
        w float64 [P] and the intercept b. With the training means X̄, ȳ
        removed, w solves (XᶜᵀXᶜ + αI) w = Xᶜᵀyᶜ and b = ȳ − X̄w.
    """
    return ridge_path(features, target, (alpha,))[0]


def ridge_path(features: torch.Tensor, target: torch.Tensor, alphas: Sequence[float]) -> list[tuple[torch.Tensor, float]]:
    """:func:`ridge` at each strength of ``alphas``, sharing one Gram matrix."""
    mean_x, mean_y = features.mean(dim=0), target.mean()
    centred = features - mean_x
    gram, moment = centred.T @ centred, centred.T @ (target - mean_y)
    identity = torch.eye(features.shape[1], dtype=features.dtype)
    solutions = []
    for alpha in alphas:
        weights = torch.linalg.lstsq(gram + alpha * identity, moment[:, None], driver="gelsd").solution[:, 0]
        solutions.append((weights, float(mean_y - mean_x @ weights)))
    return solutions


class _Standardiser:
    """Column means and standard deviations of training rows (a constant column keeps scale 1)."""

    def __init__(self, columns: torch.Tensor):
        self.mean = columns.mean(dim=0)
        std = columns.std(dim=0, correction=0)
        self.std = torch.where(std > 0, std, torch.ones_like(std))

    def __call__(self, columns: torch.Tensor) -> torch.Tensor:
        return (columns - self.mean) / self.std


def expand(base: torch.Tensor) -> torch.Tensor:
    """[N, D] → [N, D + D(D+1)/2]: the columns, then every product z_i z_j with i ≤ j (squares included)."""
    rows, cols = torch.triu_indices(base.shape[1], base.shape[1])
    return torch.cat([base, base[:, rows] * base[:, cols]], dim=1)


class _Design:
    """The regression's design fitted on training base features [N, D]: standardise, expand, standardise again."""

    def __init__(self, base: torch.Tensor):
        self.base = _Standardiser(base)
        self.expanded = _Standardiser(expand(self.base(base)))

    def __call__(self, base: torch.Tensor) -> torch.Tensor:
        return self.expanded(expand(self.base(base)))


def position_bumps(xy: torch.Tensor, centres: torch.Tensor, width_m: float) -> torch.Tensor:
    """float64 [N, B]: exp(−|p − c|² / (2 w²)) of each position ``xy`` [N, 2] at each centre ``centres`` [B, 2]."""
    return torch.exp(-torch.cdist(xy, centres) ** 2 / (2 * width_m**2))


class _PoseDesign:
    """Coverage-only's design of base features [N, D] (position in the last two columns) and, beside it,
    Gaussian bumps on a square grid of ``spacing_m`` over the training positions, each alone and times the
    standardised step (column 0), all standardised on the training rows."""

    def __init__(self, base: torch.Tensor, spacing_m: float):
        self.quadratic, self.spacing_m = _Design(base), spacing_m
        low, high = base[:, -2:].min(dim=0).values, base[:, -2:].max(dim=0).values
        axes = [torch.arange(float(lo), float(hi) + spacing_m, spacing_m, dtype=torch.float64) for lo, hi in zip(low, high)]
        self.centres = torch.cartesian_prod(*axes).reshape(-1, 2)
        self.bumps = _Standardiser(self._bumps(base))

    def _bumps(self, base: torch.Tensor) -> torch.Tensor:
        bumps = position_bumps(base[:, -2:], self.centres, self.spacing_m)
        step = self.quadratic.base(base)[:, :1]
        return torch.cat([bumps, bumps * step], dim=1)

    def __call__(self, base: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.quadratic(base), self.bumps(self._bumps(base))], dim=1)


class CoverageOnlyPredictor:
    """A small regression of the return on time and coverage counts, no images (with ``map_statistics``,
    also on the map image's class statistics: :class:`MapStatisticsPredictor`).

    Base features of a row (float64): ``step``, the coverage counts C(t), L(t),
    O(t) (``coverage`` [N, 3]), the frontier count (the sum of ``frontier_cells``
    over the valid candidates: ``candidates`` [N, K, F] in
    :data:`opere_rl.keys.CANDIDATE_FEATURES` order, ``candidate_mask`` [N, K];
    the frontier pieces near the robot the candidate set offers, at most K of
    them), and ``time_left_key``'s value where given. Each is standardised over
    the training rows; the design is those D columns and their D(D+1)/2 squares
    and pairwise products, each standardised again; ridge regression
    (:func:`ridge`, intercept unpenalised) maps it to ``mc_return``.

    ``fit`` picks the ridge strength from ``alphas`` by leave-one-episode-out
    cross-validation on the training data (each fold standardises on its own
    training rows): the smallest mean squared error over all held-out rows,
    ties to the larger strength; then refits on every training row. After it,
    ``alpha`` is the strength chosen and ``cv_errors`` maps each strength to its
    error.

    Args:
        time_left_key: a time-left key (float [N, 1]) to use as a feature; None: none.
        frontier: whether to use the frontier count (needs the candidate keys).
        map_statistics: whether to add :func:`map_statistics` of ``map_image`` (11 columns).
        alphas: the ridge strengths to try (≥ 0; with one, no cross-validation).
        folds: cross-validate over this many folds of episodes (episode i in fold i mod
            ``folds``) instead of leaving out one episode at a time (None, the default).
    """

    name = COVERAGE_ONLY

    def __init__(
        self,
        *,
        time_left_key: NestedKey | None = None,
        frontier: bool = True,
        map_statistics: bool = False,
        alphas: Sequence[float] = DEFAULT_ALPHAS,
        folds: int | None = None,
        step_key: NestedKey = keys.STEP,
        return_key: NestedKey = keys.MC_RETURN,
        episode_key: NestedKey = keys.EPISODE,
    ):
        if not alphas or any(not np.isfinite(a) or a < 0 for a in alphas):
            raise ValueError(f"alphas must be finite and ≥ 0, at least one, got {list(alphas)}")
        if folds is not None and folds < 2:
            raise ValueError(f"folds must be at least 2 (or None: one fold per episode), got {folds}")
        self.time_left_key, self.frontier, self.alphas = time_left_key, frontier, tuple(float(a) for a in alphas)
        self.map_statistics, self.folds = map_statistics, folds
        self.step_key, self.return_key, self.episode_key = step_key, return_key, episode_key
        self.alpha: float | None = None
        self.cv_errors: dict[float, float] = {}
        self.design: _Design | _PoseDesign | None = None
        self.weights: torch.Tensor | None = None
        self.intercept = 0.0

    @property
    def feature_names(self) -> list[str]:
        """The base features, in column order."""
        names = ["step", *keys.COVERAGE_CHANNELS]
        if self.frontier:
            names.append("frontier_cells")
        if self.map_statistics:
            names.extend(MAP_STATISTICS_NAMES)
        if self.time_left_key is not None:
            names.append(str(self.time_left_key))
        return names

    def base_features(self, data: TensorDictBase) -> torch.Tensor:
        """float64 [N, D]: the base features of ``data`` (OpereError naming a missing or malformed key)."""
        columns = [_steps(data, self.step_key)[:, None].astype(np.float64), _column(data, keys.COVERAGE, (3,))]
        if self.frontier:
            candidates = _column(data, keys.CANDIDATES, (None, keys.NUM_CANDIDATE_FEATURES))
            mask = _column(data, keys.CANDIDATE_MASK, candidates.shape[1:2])
            columns.append((candidates[..., FRONTIER_FEATURE] * mask).sum(axis=1, keepdims=True))
        if self.map_statistics:
            if keys.MAP_IMAGE not in data.keys():
                raise OpereError(f"the data has no {keys.MAP_IMAGE!r} key (present: {sorted(map(str, data.keys()))})")
            columns.append(map_statistics(data.get(keys.MAP_IMAGE)).numpy())
        if self.time_left_key is not None:
            columns.append(_column(data, self.time_left_key, ())[:, None])
        return torch.from_numpy(np.concatenate(columns, axis=1))

    def fit(self, data: TensorDictBase) -> CoverageOnlyPredictor:
        """Choose the ridge strength by leave-one-episode-out CV on ``data`` [N], then fit on all of it; returns ``self``."""
        base = self.base_features(data)
        target = torch.from_numpy(_column(data, self.return_key, ()))
        _require_rows(base.shape[0], self.name)
        if len(self.alphas) == 1:
            self.alpha, self.cv_errors = self.alphas[0], {}
        else:
            episodes = episode_index(data, step_key=self.step_key, episode_key=self.episode_key)
            if episodes[-1] < 1:
                raise OpereError(f"{self.name}: cross-validation over the ridge strength needs at least 2 training episodes, got 1")
            self.cv_errors = self.cross_validate(base, target, torch.from_numpy(episodes))
            self.alpha = min(self.alphas, key=lambda a: (self.cv_errors[a], -a))
        self.design = self.make_design(base)
        self.weights, self.intercept = ridge(self.design(base), target, self.alpha)
        return self

    def cross_validate(self, base: torch.Tensor, target: torch.Tensor, episodes: torch.Tensor) -> dict[float, float]:
        """Each strength's mean squared error over every row, each row predicted by a fit without its episode
        (with ``folds``, without the episodes of its fold: episode i in fold i mod ``folds``)."""
        squared = dict.fromkeys(self.alphas, 0.0)
        fold = episodes if self.folds is None else episodes % self.folds
        for held_fold in range(int(fold.max()) + 1):
            held = fold == held_fold
            design = self.make_design(base[~held])
            train, test = design(base[~held]), design(base[held])
            for alpha, (weights, intercept) in zip(self.alphas, ridge_path(train, target[~held], self.alphas)):
                squared[alpha] += float(((test @ weights + intercept - target[held]) ** 2).sum())
        return {alpha: total / target.shape[0] for alpha, total in squared.items()}

    def make_design(self, base: torch.Tensor) -> _Design:
        """The design fitted on training base features [N, D] (standardised quadratic terms)."""
        return _Design(base)

    def predict(self, data: TensorDictBase) -> torch.Tensor:
        """float64 [N]: the fitted regression at each row."""
        if self.design is None:
            raise RuntimeError(f"{self.name}: call fit before predict")
        return self.design(self.base_features(data)) @ self.weights + self.intercept


class MapStatisticsPredictor(CoverageOnlyPredictor):
    """Coverage-only's regression with what the map image shows added (:func:`map_statistics`), no learned
    encoder: how much of the return beyond time the map's class statistics explain. Keyword arguments as
    :class:`CoverageOnlyPredictor`'s."""

    name = MAP_STATISTICS

    def __init__(self, **kwargs):
        super().__init__(map_statistics=True, **kwargs)


class PosePredictor(CoverageOnlyPredictor):
    """Where the robot is, no images: Coverage-only's features with the position (x, y of ``pose`` [N, 3]) added,
    their quadratic design, and beside it Gaussian bumps of width ``spacing_m`` on a grid of that spacing
    over the training positions, each alone and times the step (:class:`_PoseDesign`), ridge strength by
    cross-validation over episodes. Meaningful at a site, whose world frame every mission shares; the
    strongest predictor here that does not look, it tells whether images carry more than knowing where
    one is. Keyword arguments as :class:`CoverageOnlyPredictor`'s."""

    name = POSE

    def __init__(self, *, spacing_m: float = 5.0, pose_key: NestedKey = keys.POSE, **kwargs):
        if not spacing_m > 0:
            raise ValueError(f"spacing_m must be positive, got {spacing_m}")
        super().__init__(**kwargs)
        self.spacing_m, self.pose_key = float(spacing_m), pose_key

    @property
    def feature_names(self) -> list[str]:
        return [*super().feature_names, "x", "y"]

    def base_features(self, data: TensorDictBase) -> torch.Tensor:
        position = torch.from_numpy(_column(data, self.pose_key, (3,))[:, :2])
        return torch.cat([super().base_features(data), position], dim=1)

    def make_design(self, base: torch.Tensor) -> _PoseDesign:
        return _PoseDesign(base, self.spacing_m)


def fit_baselines(train: TensorDictBase, *, time_left_key: NestedKey | None = None,
                  pose: bool = False) -> dict[str, TimeOnlyPredictor | CoverageOnlyPredictor]:
    """``{"Time-only": ..., "Coverage-only": ...}`` (and ``"Pose"`` with ``pose``: at a site) fitted on the
    training trajectories ``train`` [N] (the regressions use ``time_left_key`` where given)."""
    baselines = {
        TIME_ONLY: TimeOnlyPredictor().fit(train),
        COVERAGE_ONLY: CoverageOnlyPredictor(time_left_key=time_left_key).fit(train),
    }
    if pose:
        baselines[POSE] = PosePredictor(time_left_key=time_left_key).fit(train)
    return baselines
