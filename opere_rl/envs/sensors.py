"""Simulated sensors on the true world: a planar laser scanner, the camera's
frustum, and object visibility.

All of them cast rays with the mapping core's exact grid traversal
(:func:`opere_rl.mapping.raycast.traverse`). Rays stop at the first cell that
is not free: a wall, or the outside of the world (unknown space of a SLAM map,
or beyond the grid).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from weakref import WeakKeyDictionary

import numpy as np

from opere_rl.envs.worlds import World
from opere_rl.messages import LaserScan, Pose2D
from opere_rl.mapping.grid import visible_cells, wrap_angle
from opere_rl.mapping.raycast import RayCells, first_blocked_prefix, traverse

#: Ray marching rounds: (sphere-tracing jumps, then metres traversed exactly) for the
#: beams still unblocked; the last round traverses on to range_max.
ROUNDS: tuple[tuple[int, float], ...] = ((16, 0.5), (16, np.inf))


@dataclass(frozen=True)
class _Fields:
    """A world's ray-casting lookups over its grid padded by one ring of outside cells:
    ``blocked`` bool [rows + 2, cols + 2] (not free), ``skip`` float64 flat (a free radius,
    in cells, around any point of each cell)."""

    blocked: np.ndarray
    skip: np.ndarray

    @property
    def width(self) -> int:
        return self.blocked.shape[1]

    @property
    def height(self) -> int:
        return self.blocked.shape[0]


_FIELDS: WeakKeyDictionary[World, _Fields] = WeakKeyDictionary()


def _fields(world: World) -> _Fields:
    """The world's :class:`_Fields`, computed once per world."""
    if world not in _FIELDS:
        # The clearance is measured from the cell centre; a point lies up to half a diagonal away.
        skip = np.maximum(np.pad(world.clearance, 1) / world.resolution - np.sqrt(0.5) - 1e-9, 0.0)
        _FIELDS[world] = _Fields(~np.pad(world.free, 1), skip.reshape(-1))
    return _FIELDS[world]


def simulate_scan(
    world: World,
    pose: Pose2D,
    *,
    beams: int = 360,
    fov_rad: float = 2 * np.pi,
    range_max: float = 20.0,
    range_min: float = 0.05,
    stamp: float | None = None,
) -> LaserScan:
    """An ideal laser scan taken at ``pose`` (ROS REP 117 readings).

    Beams spread evenly over ``fov_rad`` centred on the heading (a full circle
    has no duplicate end beam). Each reading is the exact distance from the
    pose to where the beam enters its first non-free cell, +inf where it
    meets none within ``range_max``, -inf where that is nearer than
    ``range_min`` (the pose inside a wall reads -inf). ``stamp`` defaults to
    the pose's.
    """
    scan = scan_layout(beams, fov_rad, range_min, range_max, pose.stamp if stamp is None else stamp)
    return scan_with_ranges(scan, cast_ranges(world, pose.x, pose.y, pose.yaw + scan.angles, range_max))


def scan_layout(beams: int, fov_rad: float, range_min: float, range_max: float, stamp: float) -> LaserScan:
    """A scan of ``beams`` zero readings spread evenly over ``fov_rad`` centred on the heading
    (a full circle has no duplicate end beam): its ``angles`` are where to cast."""
    full_circle = fov_rad >= 2 * np.pi - 1e-9
    increment = fov_rad / (beams if full_circle else max(beams - 1, 1))
    return LaserScan(stamp, -fov_rad / 2, increment, range_min, range_max, np.zeros(beams))


def scan_with_ranges(layout: LaserScan, ranges: np.ndarray) -> LaserScan:
    """``layout`` holding the cast distances ``ranges`` [B] (+inf: no return), those nearer than its range_min as -inf."""
    ranges = np.array(ranges, dtype=np.float64)
    ranges[ranges < layout.range_min] = -np.inf
    return dataclasses.replace(layout, ranges=ranges)


def cast_ranges(world: World, x: float, y: float, heading: np.ndarray, range_max: float) -> np.ndarray:
    """float64 [B]: distance from (x, y) along each heading [B] to the first non-free cell, +inf past ``range_max``.

    Free space is skipped by sphere tracing on the world's clearance (a lower
    bound, so nothing that could block is skipped); the cells near walls are
    traversed exactly with :func:`traverse`, in a few rounds over all beams.
    From a point off free space every distance is 0.
    """
    fields = _fields(world)
    # Padded cell units: the grid's cell (0, 0) is padded cell (1, 1).
    start = np.array([[(x - world.origin[0]) / world.resolution + 1], [(y - world.origin[1]) / world.resolution + 1]])
    col, row = int(min(max(start[0, 0], 0.0), fields.width - 1)), int(min(max(start[1, 0], 0.0), fields.height - 1))
    if fields.blocked[row, col]:  # the start's padded cell (off the grid: the ring)
        return np.zeros(len(heading))
    unit, reach = np.stack([np.cos(heading), np.sin(heading)]), range_max / world.resolution
    ranges, along, todo = np.full(len(heading), np.inf), np.zeros(len(heading)), np.arange(len(heading))
    for steps, stretch in ROUNDS:
        d, near = unit[:, todo], along[todo]
        for _ in range(steps):
            # Jumps stay on free cells or their edge, inside the padded grid: floor is a cast.
            cell = (start + near * d).astype(np.int64)
            near = near + fields.skip.take(cell[1] * fields.width + cell[0])
        near = np.minimum(near, reach)
        far = np.minimum(near + stretch / world.resolution, reach)
        a, b = start + near * d, start + far * d
        cells = traverse(a[0], a[1], b[0], b[1])
        first = _first_blocked(cells, fields.blocked.reshape(-1)[_flat(fields, cells.col, cells.row)])
        hit = cells.ray[first]
        # Measured from this round's start a (on the ray, ``near`` cells out): from the origin, a ray
        # along a grid line would take its slab entry from a column it never crossed.
        entry = _entry_distance(a[:, hit], d[:, hit], cells.row[first], cells.col[first]) + near[hit]
        ranges[todo[hit]] = entry * world.resolution
        along[todo] = far
        todo = todo[np.isinf(ranges[todo]) & (far < reach)]
        if not todo.size:
            break
    return ranges


def _flat(fields: _Fields, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """int64: flat index of the padded cell holding each point (u, v) (padded cell units; outside → the ring)."""
    col = np.clip(u, 0, fields.width - 1).astype(np.int64, copy=False)
    row = np.clip(v, 0, fields.height - 1).astype(np.int64, copy=False)
    return row * fields.width + col


def _first_blocked(cells: RayCells, blocked: np.ndarray) -> np.ndarray:
    """int64 [H]: index into ``cells`` of each ray's first blocked cell, for the rays that meet one."""
    at = np.flatnonzero(blocked)
    ray = cells.ray[at]
    return at[np.concatenate(([True], ray[1:] != ray[:-1]))] if len(at) else at


def _entry_distance(start: np.ndarray, unit: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
    """float64 [H]: cells from ``start`` (u, v) [2, 1] or [2, H] along ``unit`` [2, H] to where each ray enters
    cell (row, col) [H] (slab method: the later of its entries into the cell's column and row), ≥ 0."""
    near_side = np.stack([col, row]) + (unit < 0)
    t = np.divide(near_side - start, unit, out=np.full(unit.shape, -np.inf), where=unit != 0)
    return t.max(axis=0, initial=0.0)


def camera_visible_cells(world: World, pose: Pose2D, fov_rad: float, range_m: float, rays: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """int64 (rows [V], cols [V]): the distinct world cells the camera sees from ``pose``.

    Rays spread evenly over ±fov/2 about the heading (by default about one per
    cell of arc at ``range_m``) and stop at their first non-free cell, which
    is seen if it is a wall (the outside of the world is not returned).
    """
    count = rays or max(2, int(np.ceil(fov_rad * range_m / world.resolution)) + 1)
    angles = pose.yaw + np.linspace(-fov_rad / 2, fov_rad / 2, count)
    u0, v0 = (pose.x - world.origin[0]) / world.resolution, (pose.y - world.origin[1]) / world.resolution
    reach = range_m / world.resolution
    blocked = _fields(world).blocked[1:-1, 1:-1]
    cells = visible_cells(traverse(u0, v0, u0 + reach * np.cos(angles), v0 + reach * np.sin(angles)), blocked)
    rows, cols = np.divmod(np.unique(cells.row * world.shape[1] + cells.col), world.shape[1])
    in_world = world.free[rows, cols] | world.occupied[rows, cols]
    return rows[in_world], cols[in_world]


def objects_in_view(world: World, pose: Pose2D, objects_xy: np.ndarray, fov_rad: float, range_m: float) -> np.ndarray:
    """bool [N]: which objects (world x, y [N, 2]) the camera sees: within ``range_m``,
    within ±fov/2 of the heading, and no non-free cell between the camera and the
    object's own cell (an object in a wall cell is seen)."""
    xy = np.asarray(objects_xy, dtype=np.float64).reshape(-1, 2)
    dx, dy = xy[:, 0] - pose.x, xy[:, 1] - pose.y
    bearing = wrap_angle(np.arctan2(dy, dx) - pose.yaw)
    seen = (np.hypot(dx, dy) <= range_m) & (np.abs(bearing) <= fov_rad / 2)
    candidates = np.flatnonzero(seen)
    if not len(candidates):
        return seen
    u0, v0 = (pose.x - world.origin[0]) / world.resolution, (pose.y - world.origin[1]) / world.resolution
    u1, v1 = (xy[candidates, 0] - world.origin[0]) / world.resolution, (xy[candidates, 1] - world.origin[1]) / world.resolution
    cells = traverse(u0, v0, u1, v1)
    blocked = _fields(world).blocked.reshape(-1)[_flat(_fields(world), cells.col + 1, cells.row + 1)]
    seen[candidates] = first_blocked_prefix(cells, blocked)[cells.last]
    return seen
