"""Exact, vectorised grid traversal of many rays at once.

Coordinates here are in *cell units*: the point (u, v) lies in cell
(row=floor(v), col=floor(u)). A segment visits every cell its line passes
through (Amanatides & Woo), found without per-cell Python loops: the crossings
of vertical and horizontal grid lines of all rays are generated together and
sorted along each ray, and each crossing moves the ray on by one column or row.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class RayCells(NamedTuple):
    """The cells a batch of rays visits, ray by ray, in order from the origin.

    ``ray`` int64 [C]: the ray each cell belongs to (non-decreasing);
    ``row``, ``col`` int64 [C]: the cell; ``last`` bool [C]: the ray's final cell
    (the one holding the segment's end point).
    """

    ray: np.ndarray
    row: np.ndarray
    col: np.ndarray
    last: np.ndarray


def _line_crossings(start: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How often, and where, segments start + t·delta cross integer lines of one axis for t in (0, 1).

    Returns (count int64 [R]: crossings per segment, t float64 [X]: the crossings' parameters,
    segment by segment, in order along each).
    """
    first = np.floor(start)
    count = np.abs(np.floor(start + delta) - first).astype(np.int64)
    step = np.sign(delta)
    # The k-th line crossed (k = 0, 1, ...) is first + 1 + k going forward, first − k going back.
    # With i the crossing's index over all segments, k = i − (crossings of earlier segments), so
    # line = step·i + offset: integers, exact in float64. Segments with crossings have delta ≠ 0.
    offset = first + (delta > 0) - step * (np.cumsum(count) - count)
    line = np.repeat(step, count) * np.arange(count.sum(), dtype=np.float64) + np.repeat(offset, count)
    return count, (line - np.repeat(start, count)) / np.repeat(delta, count)


def traverse(u0: np.ndarray, v0: np.ndarray, u1: np.ndarray, v1: np.ndarray) -> RayCells:
    """Every cell visited by each segment (u0, v0) → (u1, v1), in cell units.

    Args:
        u0, v0, u1, v1: float [R] segment start and end points (u = column axis,
            v = row axis). Broadcast against each other.

    Returns:
        :class:`RayCells`, ordered by ray then by distance from the start. Each
        ray contributes ``|Δcol| + |Δrow| + 1`` cells, each a 4-neighbour of the
        one before: a segment passing exactly through a grid corner crosses the
        column line first, so it visits the cell beside the corner too, and no
        ray slips through two cells that touch only at a corner.
    """
    u0, v0, u1, v1 = (np.asarray(a, dtype=np.float64) for a in (u0, v0, u1, v1))
    if not u0.shape == v0.shape == u1.shape == v1.shape:
        u0, v0, u1, v1 = np.broadcast_arrays(u0, v0, u1, v1)
    u0, v0, u1, v1 = (a.reshape(-1) for a in (u0, v0, u1, v1))
    du, dv = u1 - u0, v1 - v0
    count_u, t_u = _line_crossings(u0, du)
    count_v, t_v = _line_crossings(v0, dv)
    rays = np.arange(len(u0))
    # Each ray's entries: its start (t = 0), then its crossings; t lies in [0, 1], so one float
    # key sorts by ray, then along the ray (ties: column crossings first, as concatenated).
    ray = np.concatenate([rays, np.repeat(rays, count_u), np.repeat(rays, count_v)])
    t = np.concatenate([np.zeros(len(rays)), t_u, t_v])
    crosses_u = np.zeros(len(t), dtype=bool)
    crosses_u[len(rays) : len(rays) + len(t_u)] = True
    crosses_u = crosses_u[np.argsort(ray + 0.5 * t, kind="stable")]
    # Entry k of a ray is its k-th cell: the start cell moved one column per column crossing so
    # far and one row per row crossing.
    cells_per_ray = count_u + count_v + 1
    starts = np.cumsum(cells_per_ray) - cells_per_ray
    crosses_v = ~crosses_u
    crosses_v[starts] = False
    col = _cells_along(np.floor(u0), np.sign(du), np.cumsum(crosses_u), starts, cells_per_ray)
    row = _cells_along(np.floor(v0), np.sign(dv), np.cumsum(crosses_v), starts, cells_per_ray)
    last = np.zeros(len(t), dtype=bool)
    last[starts + cells_per_ray - 1] = True
    return RayCells(np.repeat(rays, cells_per_ray), row, col, last)


def _cells_along(first: np.ndarray, step: np.ndarray, crossed: np.ndarray, starts: np.ndarray, cells_per_ray: np.ndarray) -> np.ndarray:
    """int64 [C]: one axis's cell index of every entry: the ray's first cell [R] plus its step [R]
    (±1) per line crossed, from ``crossed`` [C], the crossings counted over all entries so far."""
    first, step = first.astype(np.int64), step.astype(np.int64)
    return np.repeat(first - step * crossed[starts], cells_per_ray) + np.repeat(step, cells_per_ray) * crossed


def first_blocked_prefix(cells: RayCells, blocked: np.ndarray) -> np.ndarray:
    """Which cells each ray reaches before (and including) its first blocked cell.

    Args:
        cells: rays' cells as from :func:`traverse`.
        blocked: bool [C], per cell of ``cells``.

    Returns:
        bool [C]: True for cells up to and including the first blocked cell of
        their ray; False after it.
    """
    blocked = blocked.astype(np.int64)
    running = np.cumsum(blocked)
    starts = np.ones(len(cells.ray), dtype=bool)
    starts[1:] = cells.ray[1:] != cells.ray[:-1]
    # Blocked cells strictly before each cell, counted within its own ray.
    before = running - blocked
    ray_offset = np.maximum.accumulate(np.where(starts, before, 0))
    return (before - ray_offset) == 0
