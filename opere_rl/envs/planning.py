"""Grid path planning for the simulated robot: obstacle inflation, A*, Dijkstra
distance fields, the coarse-grid and straight-line checks a planner makes
(coarsening, connected components, clear segments) and following a planned
polyline (how far along it, how much of it is left, how short of its goal it ends).

Grids are bool [H, W] arrays indexed (row, col); ``True`` marks a traversable
cell. Moves go to the 8 neighbours, straight ones cost 1 and diagonal ones
√2 (in cells); a diagonal move is allowed only when both cells it passes
between are traversable too (no cutting corners), i.e. when its whole 2×2
block is traversable.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from opere_rl.mapping.raycast import traverse

Cell = tuple[int, int]

_SQRT2 = math.sqrt(2.0)
_STRAIGHT = ((-1, 0), (1, 0), (0, -1), (0, 1))
_DIAGONAL = ((-1, -1), (-1, 1), (1, -1), (1, 1))
# A* counts lengths in integer units, a straight step _UNIT and a diagonal one
# round(√2·_UNIT), so sums of equal steps tie exactly (and fall to the heuristic
# tie-break) and float rounding never decides between equal paths. Each diagonal
# step errs by at most ½ unit, while two distinct lengths a + b√2 of paths with at
# most n steps differ by at least about _UNIT / (2.9 n), so the order of lengths is
# exact for paths of fewer than about 18,000 steps.
_UNIT = 10**9
_DIAGONAL_UNITS = round(_SQRT2 * _UNIT)

#: Where along a segment (fractions of its length) a straight-line check looks first.
_SEGMENT_SAMPLES = np.linspace(0.0, 1.0, 10)[1:-1]


def disc(radius_cells: int) -> np.ndarray:
    """bool [2r+1, 2r+1]: the cells within ``radius_cells`` of the centre (Euclidean, centre to centre)."""
    if radius_cells < 0:
        raise ValueError(f"radius_cells must be >= 0, got {radius_cells}")
    offsets = np.arange(-radius_cells, radius_cells + 1)
    return offsets[:, None] ** 2 + offsets[None, :] ** 2 <= radius_cells**2


def disc_rectangles(radius_cells: int) -> list[tuple[int, int]]:
    """The (half height, half width) of centred rectangles whose union is :func:`disc`.

    Row offset k reaches half width w(k) = ⌊√(r² − k²)⌋, which falls with k, so the
    rectangle |row| ≤ k, |col| ≤ w(k) holds every row |i| ≤ k of the disc's columns
    |j| ≤ w(k); one rectangle per distinct w (the tallest) covers the disc.
    """
    widths = [math.isqrt(radius_cells**2 - k * k) for k in range(radius_cells + 1)]
    return [(k, w) for k, w in enumerate(widths) if k == radius_cells or widths[k + 1] != w]


def inflate(occupied: np.ndarray, radius_cells: int) -> np.ndarray:
    """bool [H, W]: ``occupied`` [H, W] grown by a disc of ``radius_cells`` (0 returns a copy).

    Equal to ``ndimage.binary_dilation(occupied, disc(r))`` (cells past the edge
    are free), computed as the union of the dilations by :func:`disc_rectangles`,
    each two separable 1-D maximum filters.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if radius_cells < 0:
        raise ValueError(f"radius_cells must be >= 0, got {radius_cells}")
    if radius_cells == 0:
        return occupied.copy()
    cells = occupied.view(np.uint8)
    grown = np.zeros_like(cells)
    for half_height, half_width in disc_rectangles(radius_cells):
        rectangle = cells
        for axis, half in ((0, half_height), (1, half_width)):
            if half:
                rectangle = ndimage.maximum_filter1d(rectangle, 2 * half + 1, axis=axis, mode="constant")
        np.maximum(grown, rectangle, out=grown)
    return grown.view(bool)


def octile(a: Cell, b: Cell) -> float:
    """The 8-connected path length between two cells in open space (cells)."""
    dr, dc = abs(a[0] - b[0]), abs(a[1] - b[1])
    return max(dr, dc) + (_SQRT2 - 1.0) * min(dr, dc)


def _check_cell(traversable: np.ndarray, cell: Cell, name: str) -> tuple[int, int]:
    """``cell`` as ints; a ValueError naming it if it lies outside the grid."""
    row, col = int(cell[0]), int(cell[1])
    height, width = traversable.shape
    if not (0 <= row < height and 0 <= col < width):
        raise ValueError(f"{name} {cell} lies outside the {height}×{width} grid")
    return row, col


def _moves(width: int) -> list[tuple[int, int, int, int]]:
    """The 8 moves on a flat grid of row stride ``width``: (offset, cost in units, side offset a, side offset b).

    A straight move's side offsets are its own offset (nothing extra to check);
    a diagonal move's are the two straight moves it passes between.
    """
    moves = [(dr * width + dc, _UNIT, dr * width + dc, dr * width + dc) for dr, dc in _STRAIGHT]
    moves += [(dr * width + dc, _DIAGONAL_UNITS, dr * width, dc) for dr, dc in _DIAGONAL]
    return moves


def astar(traversable: np.ndarray, start: Cell, goal: Cell, *, diagonal: bool = True) -> list[Cell] | None:
    """The shortest path from ``start`` to ``goal`` over traversable cells, or None.

    A* with the octile heuristic (Manhattan with ``diagonal=False``), which is
    consistent, so the path is optimal. Ties in f are broken by the smaller
    heuristic (nearer the goal), then by the smaller flat cell index, so the
    result is deterministic.

    Args:
        traversable: bool [H, W].
        start, goal: (row, col) cells inside the grid.
        diagonal: allow the 4 diagonal moves (no corner cutting).

    Returns:
        The cells [(row, col), ...] from start to goal inclusive; None when the
        goal is unreachable or either end is not traversable.
    """
    traversable = np.asarray(traversable, dtype=bool)
    start, goal = _check_cell(traversable, start, "start"), _check_cell(traversable, goal, "goal")
    if not (traversable[start] and traversable[goal]):
        return None
    # A blocked border of one cell removes every bounds check from the loop.
    padded = np.pad(traversable, 1, constant_values=False)
    width = padded.shape[1]
    free = padded.tobytes()  # indexing bytes gives 0/1 ints, as fast as a list and made by one copy
    source, target = (start[0] + 1) * width + start[1] + 1, (goal[0] + 1) * width + goal[1] + 1
    came_from = _search(free, width, source, target, diagonal)
    if came_from is None:
        return None
    return [(flat // width - 1, flat % width - 1) for flat in _unwind(came_from, target)]


def _search(free: bytes, width: int, source: int, target: int, diagonal: bool) -> dict[int, int] | None:
    """The A* loop on a flat padded grid: each reached cell's predecessor, or None if ``target`` is unreachable."""
    moves = _moves(width) if diagonal else _moves(width)[: len(_STRAIGHT)]
    goal_row, goal_col = divmod(target, width)
    diag_step = _DIAGONAL_UNITS - 2 * _UNIT if diagonal else 0

    unreached = 1 << 62
    cost = [unreached] * len(free)
    cost[source] = 0
    came_from = {source: source}
    closed = bytearray(len(free))
    row, col = divmod(source, width)
    dr, dc = abs(row - goal_row), abs(col - goal_col)
    h0 = _UNIT * (dr + dc) + diag_step * (dr if dr < dc else dc)  # the heuristic, inlined here and below (the hot loop)
    frontier = [(h0, h0, source)]
    pop, push = heapq.heappop, heapq.heappush
    while frontier:
        _, _, current = pop(frontier)
        if current == target:
            return came_from
        if closed[current]:
            continue
        closed[current] = 1
        base = cost[current]
        for offset, step, side_a, side_b in moves:
            neighbour = current + offset
            new_cost = base + step
            if new_cost < cost[neighbour] and free[neighbour] and free[current + side_a] and free[current + side_b]:
                cost[neighbour] = new_cost
                came_from[neighbour] = current
                row, col = divmod(neighbour, width)
                dr, dc = abs(row - goal_row), abs(col - goal_col)
                h = _UNIT * (dr + dc) + diag_step * (dr if dr < dc else dc)
                push(frontier, (new_cost + h, h, neighbour))
    return None


def _unwind(came_from: dict[int, int], target: int) -> list[int]:
    """The flat cells from the search's source to ``target``."""
    path = [target]
    while came_from[path[-1]] != path[-1]:
        path.append(came_from[path[-1]])
    return path[::-1]


def path_length(path: list[Cell]) -> float:
    """The length of a cell path (cells): 1 per straight step, √2 per diagonal one."""
    steps = np.abs(np.diff(np.asarray(path, dtype=np.int64).reshape(-1, 2), axis=0)).sum(axis=1)
    return float(np.count_nonzero(steps == 1) + _SQRT2 * np.count_nonzero(steps == 2))


def grid_graph(traversable: np.ndarray) -> tuple[csr_matrix, np.ndarray]:
    """The 8-connected grid graph of the traversable cells (no corner cutting).

    Returns:
        the symmetric sparse weight matrix [N, N] of the N traversable cells
        (in row-major order), and the node id of every cell int64 [H, W] (-1
        where blocked).
    """
    height, width = traversable.shape
    node = np.full(traversable.shape, -1, dtype=np.int64)
    node[traversable] = np.arange(np.count_nonzero(traversable))
    padded_node = np.pad(node, 1, constant_values=-1)
    padded = padded_node >= 0

    def shifted(array: np.ndarray, dr: int, dc: int) -> np.ndarray:
        """[H, W]: ``array`` (padded by one) at each cell's neighbour (dr, dc)."""
        return array[1 + dr : 1 + dr + height, 1 + dc : 1 + dc + width]

    moves = _STRAIGHT + _DIAGONAL
    neighbour = np.stack([shifted(padded_node, dr, dc)[traversable] for dr, dc in moves], axis=1)  # [N, 8]
    open_ = np.stack(
        [(shifted(padded, dr, dc) & shifted(padded, dr, 0) & shifted(padded, 0, dc))[traversable] for dr, dc in moves], axis=1
    )
    costs = np.broadcast_to(np.array([1.0] * len(_STRAIGHT) + [_SQRT2] * len(_DIAGONAL)), open_.shape)
    indptr = np.concatenate([[0], np.cumsum(open_.sum(axis=1))])
    n = len(neighbour)
    return csr_matrix((costs[open_], neighbour[open_], indptr), shape=(n, n)), node


def path_distance_field(traversable: np.ndarray, start: Cell) -> np.ndarray:
    """float64 [H, W]: the 8-connected path distance (cells) from ``start`` to every cell.

    ``inf`` where unreachable or blocked (everywhere if ``start`` is blocked).
    Same moves and costs as :func:`astar`; computed with
    ``scipy.sparse.csgraph.dijkstra`` on :func:`grid_graph`.
    """
    traversable = np.asarray(traversable, dtype=bool)
    start = _check_cell(traversable, start, "start")
    field = np.full(traversable.shape, np.inf)
    if not traversable[start]:
        return field
    graph, node = grid_graph(traversable)
    field[traversable] = dijkstra(graph, directed=True, indices=int(node[start]))
    return field


def coarsen(traversable: np.ndarray, factor: int) -> np.ndarray:
    """bool [ceil(H/f), ceil(W/f)]: blocks of f×f cells that are wholly traversable (cells past the edge are not)."""
    height, width = traversable.shape
    padded = np.zeros((-(-height // factor) * factor, -(-width // factor) * factor), dtype=bool)
    padded[:height, :width] = traversable
    coarse = padded[::factor, ::factor].copy()
    for dr in range(factor):
        for dc in range(factor):
            coarse &= padded[dr::factor, dc::factor]
    return coarse


def connected_component(traversable: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """bool [H, W]: the cells 4-connected to ``cell`` through traversable cells (A*, which
    cuts no corners, reaches exactly these)."""
    labels = ndimage.label(traversable)[0]
    return labels == labels[cell]


def clear_of_sides(mask: np.ndarray, band: int, sides: tuple[bool, bool, bool, bool]) -> bool:
    """Whether ``mask`` [H, W] has no True cell within ``band`` cells of the chosen sides (top, bottom, left, right)."""
    top, bottom, left, right = sides
    return not (
        (top and mask[:band].any()) or (bottom and mask[-band:].any())
        or (left and mask[:, :band].any()) or (right and mask[:, -band:].any())
    )


def coarse_centre(cell: tuple | np.ndarray, factor: int, rows: slice, cols: slice) -> tuple:
    """Fine-grid (row, col) coordinates of a coarse cell's centre (or of cells: rows [N], cols [N]), in the full grid."""
    return (cell[0] + 0.5) * factor - 0.5 + rows.start, (cell[1] + 0.5) * factor - 0.5 + cols.start


def segment_clear(clear: np.ndarray, u0: float, v0: float, u1: float, v1: float) -> bool:
    """Whether every cell of ``clear`` [H, W] that the segment (u0, v0) → (u1, v1) (cell units)
    passes is True. The cells under a few points along it are looked at first: one of them
    blocked settles it (the usual case) without the whole traversal."""
    t = _SEGMENT_SAMPLES
    if not clear[np.floor(v0 + t * (v1 - v0)).astype(np.int64), np.floor(u0 + t * (u1 - u0)).astype(np.int64)].all():
        return False
    line = traverse(np.array([u0]), np.array([v0]), np.array([u1]), np.array([v1]))
    return bool(clear[line.row, line.col].all())


def follow_path(
    path_xy: np.ndarray, start_xy: np.ndarray, distance_m: float, *, yaw: float = 0.0
) -> tuple[np.ndarray, float, bool]:
    """Advance ``distance_m`` along the polyline start → path_xy[0] → … → path_xy[-1].

    The motion is stateless: to move along one path over several steps, keep
    ``path_xy`` and ``start_xy`` and pass the cumulative distance (speed ×
    elapsed time). Zero-length segments (e.g. a path starting at the robot)
    are skipped.

    Args:
        path_xy: float [P, 2] waypoints (metres), P >= 0.
        start_xy: float [2] where the robot starts.
        distance_m: distance to travel, >= 0.
        yaw: the heading returned when the polyline has no length.

    Returns:
        the new position float64 [2]; the yaw (radians) of the segment it
        travels on (at a vertex: the segment just travelled; at distance 0:
        the first segment); whether it reached the end of the path.
    """
    if distance_m < 0:
        raise ValueError(f"distance_m must be >= 0, got {distance_m}")
    points = np.vstack([np.asarray(start_xy, dtype=np.float64).reshape(1, 2), np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)])
    segments = np.diff(points, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    travelled = np.concatenate([[0.0], np.cumsum(lengths)])
    total = travelled[-1]
    reached = bool(distance_m >= total)
    along = min(float(distance_m), total)
    if along <= 0.0:
        moving = np.flatnonzero(lengths > 0)
        heading = yaw if len(moving) == 0 else _heading(segments[moving[0]])
        return points[0].copy(), heading, reached
    index = int(np.searchsorted(travelled, along, side="left")) - 1  # travelled[i] < along <= travelled[i + 1]
    fraction = (along - travelled[index]) / lengths[index]
    return points[index] + fraction * segments[index], _heading(segments[index]), reached


def _heading(segment: np.ndarray) -> float:
    """The yaw (radians) of a 2D direction."""
    return float(math.atan2(segment[1], segment[0]))


def remaining_waypoints(path: np.ndarray, start: np.ndarray, distance: float) -> np.ndarray:
    """float [P', 2]: the waypoints of ``path`` (from ``start``) not yet reached after ``distance`` metres."""
    points = np.vstack([start.reshape(1, 2), path])
    reached_at = np.cumsum(np.hypot(*np.diff(points, axis=0).T))
    return path[reached_at > distance + 1e-9]


def polyline_length(waypoints: np.ndarray, start: np.ndarray) -> float:
    """Metres along start → waypoints[0] → … → waypoints[-1] (0 without waypoints)."""
    points = np.vstack([np.reshape(start, (1, 2)), waypoints])
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


def gap_to_goal(path: np.ndarray, start: np.ndarray, goal: np.ndarray) -> float:
    """Metres between the goal and where ``path`` (from ``start``) ends."""
    return float(np.hypot(*(goal - (path[-1] if len(path) else start))))
