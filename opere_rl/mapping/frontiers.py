"""Frontiers, frontier clusters and candidate viewpoints.

A frontier cell is a known-free cell with an unknown 4-neighbour. Frontier
cells connected through their 8-neighbours form a cluster; long clusters are
cut along their main axis so that a wide opening offers several viewpoints.
Each piece gives one candidate viewpoint: its frontier cell nearest the
piece's centroid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from opere_rl.messages import Pose2D
from opere_rl.keys import NUM_CANDIDATE_FEATURES
from opere_rl.mapping.grid import OccupancyGrid, true_cells, wrap_angle

_EIGHT_NEIGHBOURS = np.ones((3, 3), dtype=bool)

#: Which viewpoints may be offered: world x [n], y [n] (metres) → bool [n].
ViewpointFilter = Callable[[np.ndarray, np.ndarray], np.ndarray]


def frontier_mask(free: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """bool [rows, cols]: free cells with at least one unknown 4-neighbour.

    Cells beyond the grid's edge count as unknown.
    """
    padded = np.ones((unknown.shape[0] + 2, unknown.shape[1] + 2), dtype=bool)
    padded[1:-1, 1:-1] = unknown
    touches_unknown = padded[:-2, 1:-1] | padded[2:, 1:-1]
    touches_unknown |= padded[1:-1, :-2]
    touches_unknown |= padded[1:-1, 2:]
    return np.logical_and(free, touches_unknown, out=touches_unknown)


def local_frontier(grid: OccupancyGrid, rows: slice, cols: slice) -> np.ndarray:
    """bool [window]: :func:`frontier_mask` of the grid's window ``(rows, cols)``.

    Computed on the window grown by one cell, so cells at the window's edge
    are judged by their real neighbours (only the grid's own edge counts as
    unknown beyond).
    """
    height, width = grid.shape
    r0, r1 = max(rows.start - 1, 0), min(rows.stop + 1, height)
    c0, c1 = max(cols.start - 1, 0), min(cols.stop + 1, width)
    free = grid.log_odds[r0:r1, c0:c1] < grid.model.free_below
    frontier = frontier_mask(free, ~grid.lidar_seen[r0:r1, c0:c1])
    return np.ascontiguousarray(frontier[rows.start - r0 : rows.stop - r0, cols.start - c0 : cols.stop - c0])


class LocalView(NamedTuple):
    """A square window of the grid around the robot and its frontier cells:
    ``rows``, ``cols`` slices into the grid, ``frontier`` bool [window]."""

    rows: slice
    cols: slice
    frontier: np.ndarray


def local_view(grid: OccupancyGrid, x: float, y: float, half_extent_m: float) -> LocalView:
    """The window within ±half_extent_m of (x, y) and its frontier."""
    rows, cols = grid.window(x, y, half_extent_m)
    return LocalView(rows, cols, local_frontier(grid, rows, cols))


class FrontierPieces(NamedTuple):
    """Frontier pieces as arrays [P]: each piece's viewpoint cell (``row``,
    ``col``, int64) and its number of frontier cells (``size``)."""

    row: np.ndarray
    col: np.ndarray
    size: np.ndarray


def frontier_pieces(frontier: np.ndarray, *, min_cells: int = 5, max_piece_cells: int = 40) -> FrontierPieces:
    """Cluster frontier cells (8-connectivity), cut long clusters, pick viewpoints.

    Clusters smaller than ``min_cells`` are dropped (sensor noise). A cluster
    of n > ``max_piece_cells`` cells is cut into ceil(n / max_piece_cells)
    pieces of equal extent along its principal axis. A piece's viewpoint is
    its cell nearest the piece's centroid. Pieces are ordered by cluster label
    (row-major order of the clusters' first cells), then along the cut.
    """
    rows, cols, cluster, count = _clusters(frontier)
    sizes = np.bincount(cluster, minlength=count)
    keep = sizes[cluster] >= min_cells
    rows, cols, cluster = rows[keep], cols[keep], cluster[keep]
    piece = _cut_along_axis(rows, cols, cluster, sizes, max_piece_cells)
    # One id per (cluster, piece) that holds cells, in order: keys are small and dense.
    key = cluster * (int(piece.max(initial=0)) + 1) + piece
    present = np.bincount(key) > 0
    inverse = (np.cumsum(present) - 1)[key]
    n = np.count_nonzero(present)
    size = np.bincount(inverse, minlength=n)
    centre_r = np.bincount(inverse, weights=rows, minlength=n) / np.maximum(size, 1)
    centre_c = np.bincount(inverse, weights=cols, minlength=n) / np.maximum(size, 1)
    distance = (rows - centre_r[inverse]) ** 2 + (cols - centre_c[inverse]) ** 2
    # Each piece's viewpoint: its first cell (row-major) at the least distance.
    nearest = np.full(n, np.inf)
    np.minimum.at(nearest, inverse, distance)
    at_least = np.flatnonzero(distance == nearest[inverse])
    first = np.full(n, len(rows))
    np.minimum.at(first, inverse[at_least], at_least)
    return FrontierPieces(rows[first], cols[first], size.astype(np.int64))


def _clusters(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The True cells of ``mask`` [H, W] in row-major order (rows [n], cols [n]), each one's
    8-connected cluster [n] (0-based, numbered in row-major order of the clusters' first
    cells, as ``ndimage.label`` numbers them) and the number of clusters.

    Labelled on ``mask`` with its empty rows and columns squeezed out, one empty line kept
    per gap: that keeps every adjacency and separation, and frontiers are sparse.
    """
    rows, cols = true_cells(mask)
    kept_rows, kept_cols = _squeezed_lines(mask.any(axis=1)), _squeezed_lines(mask.any(axis=0))
    labels, count = ndimage.label(mask[kept_rows][:, kept_cols], structure=_EIGHT_NEIGHBOURS)
    cluster = labels[(np.cumsum(kept_rows) - 1)[rows], (np.cumsum(kept_cols) - 1)[cols]] - 1
    return rows, cols, cluster, count


def _squeezed_lines(occupied: np.ndarray) -> np.ndarray:
    """bool [L]: the lines to keep, given which hold a True cell: those, and the first empty line after each."""
    kept = occupied.copy()
    kept[1:] |= occupied[:-1]
    return kept


def _cut_along_axis(rows: np.ndarray, cols: np.ndarray, cluster: np.ndarray, sizes: np.ndarray, max_piece_cells: int) -> np.ndarray:
    """int64 [n]: each cell's piece within its cluster, cutting a cluster of s
    cells into ceil(s / max_piece_cells) equal spans of its principal axis.

    The principal axis comes from each cluster's second moments (closed form
    for 2×2 covariances), so all clusters are cut at once.
    """
    count = len(sizes)
    n = np.maximum(sizes, 1).astype(np.float64)
    mean_r = np.bincount(cluster, weights=rows, minlength=count) / n
    mean_c = np.bincount(cluster, weights=cols, minlength=count) / n
    dr, dc = rows - mean_r[cluster], cols - mean_c[cluster]
    var_r = np.bincount(cluster, weights=dr * dr, minlength=count)
    var_c = np.bincount(cluster, weights=dc * dc, minlength=count)
    cov = np.bincount(cluster, weights=dr * dc, minlength=count)
    angle = 0.5 * np.arctan2(2 * cov, var_r - var_c)
    along = dr * np.cos(angle)[cluster] + dc * np.sin(angle)[cluster]
    low = np.full(count, np.inf)
    high = np.full(count, -np.inf)
    np.minimum.at(low, cluster, along)
    np.maximum.at(high, cluster, along)
    parts = np.ceil(sizes / max_piece_cells).astype(np.int64)
    span = np.maximum(high - low, 1e-9)[cluster]
    parts = parts[cluster]
    piece = np.floor((along - low[cluster]) / span * parts).astype(np.int64)  # ≥ 0; = parts at the far end
    return np.minimum(piece, parts - 1, out=piece)


def box_counts(mask: np.ndarray, rows: np.ndarray, cols: np.ndarray, half_width: int) -> np.ndarray:
    """int64 [n]: True cells of ``mask`` in the square of ±half_width cells around each (row, col)."""
    height, width = mask.shape
    counts = np.zeros(len(rows), dtype=np.int64)
    for i, (row, col) in enumerate(zip(rows.tolist(), cols.tolist())):
        box = mask[max(row - half_width, 0) : min(row + half_width + 1, height), max(col - half_width, 0) : min(col + half_width + 1, width)]
        counts[i] = np.count_nonzero(box)
    return counts


@dataclass(frozen=True)
class CandidateOptions:
    """How candidate viewpoints are found and described."""

    num_candidates: int = 8  # K
    min_frontier_cells: int = 5
    max_piece_cells: int = 40
    viewpoint_radius_m: float = 2.0  # radius of the unseen-cells count
    search_range_m: float = 15.0  # frontiers within ±this of the robot (a square window)


def candidate_viewpoints(
    grid: OccupancyGrid,
    pose: Pose2D,
    options: CandidateOptions = CandidateOptions(),
    view: LocalView | None = None,
    keep: ViewpointFilter | None = None,
    first: ViewpointFilter | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The K candidate viewpoints of the current map, padded with a mask.

    Candidates are the viewpoints of the frontier pieces within
    ``search_range_m`` of the robot (a square window, which bounds the cost per
    decision on a large map), largest first (ties: nearest first), at most K.
    ``view`` passes a window already computed around the robot (at least as
    large), to share it with the map image. Viewpoints that ``keep`` rules
    out (e.g. a planner's blacklist) are dropped before the K are chosen;
    those ``first`` marks (e.g. the goal being pursued) come before the rest.

    Returns:
        candidates float32 [K, F] with features in
        :data:`opere_rl.keys.CANDIDATE_FEATURES` order (robot-frame x, y,
        distance, bearing, frontier cells, camera-unseen known cells within
        ``viewpoint_radius_m``, counted inside the window; ``current_goal`` 0:
        the map knows no goal), zero rows where invalid; mask bool [K].
    """
    k = options.num_candidates
    candidates = np.zeros((k, NUM_CANDIDATE_FEATURES), dtype=np.float32)
    mask = np.zeros(k, dtype=bool)
    if grid.shape[0] == 0:
        return candidates, mask
    rows, cols, frontier = view or local_view(grid, pose.x, pose.y, options.search_range_m)
    pieces = frontier_pieces(
        frontier,
        min_cells=options.min_frontier_cells,
        max_piece_cells=options.max_piece_cells,
    )
    if len(pieces.size) == 0:
        return candidates, mask
    vrows, vcols, sizes = pieces.row, pieces.col, pieces.size.astype(np.float64)
    wx, wy = grid.cell_centres(vrows + rows.start, vcols + cols.start)
    if keep is not None:
        kept = keep(wx, wy)
        vrows, vcols, sizes, wx, wy = vrows[kept], vcols[kept], sizes[kept], wx[kept], wy[kept]
    fx, fy = pose.to_local(np.stack([wx, wy], axis=-1)).T
    distance = np.hypot(fx, fy)
    pinned = first(wx, wy) if first is not None else np.zeros(len(wx), dtype=bool)
    chosen = np.lexsort((distance, -sizes, ~pinned))[:k]
    unseen = grid.lidar_seen[rows, cols] & ~grid.camera_seen[rows, cols]
    half_width = int(round(options.viewpoint_radius_m / grid.resolution))
    unseen_counts = box_counts(unseen, vrows[chosen], vcols[chosen], half_width)
    n = len(chosen)
    features = [fx[chosen], fy[chosen], distance[chosen], wrap_angle(np.arctan2(fy[chosen], fx[chosen])), sizes[chosen], unseen_counts]
    candidates[:n, : len(features)] = np.stack(features, axis=1)
    mask[:n] = True
    return candidates, mask
