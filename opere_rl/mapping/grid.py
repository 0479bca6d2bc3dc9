"""A growing 2D log-odds occupancy grid with LiDAR- and camera-coverage layers.

Cell (row, col) covers world x in [origin_x + col·res, origin_x + (col+1)·res)
and y in [origin_y + row·res, ...). The grid grows (in whole blocks, keeping
every cell's world position) whenever a sensor reaches past its edge.

Layers, all [rows, cols]:
- ``log_odds`` float32: occupancy evidence, 0 where never observed;
- ``lidar_seen`` bool: cells any laser beam has observed (the L(t) count);
- ``camera_seen`` bool: cells inside the camera frustum before an occupied
  cell (the C(t) count).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opere_rl.messages import LaserScan, Pose2D
from opere_rl.mapping.raycast import RayCells, first_blocked_prefix, traverse


#: Metres a hit's end point lies past its range (see :meth:`OccupancyGrid.beam_segments`):
#: far above the rounding error of a beam's end in cell units, far below a cell.
HIT_DEPTH_M = 1e-6


@dataclass(frozen=True)
class LogOddsModel:
    """Inverse sensor model of the laser, in log-odds."""

    hit: float = 1.2  # added to a cell holding a beam end (p ≈ 0.77)
    miss: float = -0.85  # added to a cell a beam passes through (p ≈ 0.30)
    clamp_min: float = -4.0
    clamp_max: float = 4.0
    occupied_above: float = 0.5  # log-odds above which a cell is occupied
    free_below: float = -0.5  # log-odds below which a cell is free


@dataclass(frozen=True)
class BeamSegments:
    """Scan beams as segments in cell units: start (u0, v0), end (u1, v1) [B];
    ``hit`` bool [B] whether the segment ends on an obstacle."""

    u0: np.ndarray
    v0: np.ndarray
    u1: np.ndarray
    v1: np.ndarray
    hit: np.ndarray


class OccupancyGrid:
    """The map a robot builds: occupancy, LiDAR coverage and camera coverage.

    Args:
        resolution: metres per cell (default 0.1 m).
        block_m: the grid grows by whole blocks of this size (metres).
        model: the laser's inverse sensor model.
    """

    def __init__(self, resolution: float = 0.1, *, block_m: float = 10.0, model: LogOddsModel = LogOddsModel()):
        if resolution <= 0:
            raise ValueError(f"resolution must be positive, got {resolution}")
        self.resolution = float(resolution)
        self.model = model
        self._block = max(1, int(round(block_m / resolution)))
        self.origin = np.zeros(2, dtype=np.float64)  # world (x, y) of cell (0, 0)'s corner
        self.log_odds = np.zeros((0, 0), dtype=np.float32)
        self.lidar_seen = np.zeros((0, 0), dtype=bool)
        self.camera_seen = np.zeros((0, 0), dtype=bool)

    # ---- geometry -------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.log_odds.shape

    def world_to_cell_units(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World metres → continuous (u = col, v = row) cell coordinates."""
        return (np.asarray(x) - self.origin[0]) / self.resolution, (np.asarray(y) - self.origin[1]) / self.resolution

    def cell_centres(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of cell centres."""
        return (
            self.origin[0] + (np.asarray(cols) + 0.5) * self.resolution,
            self.origin[1] + (np.asarray(rows) + 0.5) * self.resolution,
        )

    def ensure_contains(self, x_min: float, y_min: float, x_max: float, y_max: float) -> None:
        """Grow the grid (by whole blocks) so the world box lies inside it."""
        res, block = self.resolution, self._block
        rows, cols = self.shape
        origin_x, origin_y = float(self.origin[0]), float(self.origin[1])
        inside = (0 <= (x_min - origin_x) / res and 0 <= (y_min - origin_y) / res
                  and (x_max - origin_x) / res < cols and (y_max - origin_y) / res < rows)
        if rows and inside:
            return  # what follows would grow nothing: floor(a) ≥ 0 ⇔ a ≥ 0, floor(a) < n ⇔ a < n
        if rows == 0:
            # First use: a block-aligned grid around the box.
            self.origin = np.floor(np.array([x_min, y_min]) / (block * res)) * block * res
        lo = np.floor((np.array([x_min, y_min]) - self.origin) / res).astype(np.int64)
        hi = np.floor((np.array([x_max, y_max]) - self.origin) / res).astype(np.int64)
        grow_lo = np.where(lo < 0, -(lo // block) * block, 0)  # cells to add before col/row 0
        extent = np.array([cols, rows])
        grow_hi = np.where(hi >= extent, ((hi - extent) // block + 1) * block, 0)
        if rows and not (grow_lo.any() or grow_hi.any()):
            return
        new_cols = cols + grow_lo[0] + grow_hi[0]
        new_rows = rows + grow_lo[1] + grow_hi[1]
        for name in ("log_odds", "lidar_seen", "camera_seen"):
            old = getattr(self, name)
            new = np.zeros((new_rows, new_cols), dtype=old.dtype)
            new[grow_lo[1] : grow_lo[1] + rows, grow_lo[0] : grow_lo[0] + cols] = old
            setattr(self, name, new)
        self.origin = self.origin - grow_lo * res

    def window(self, x: float, y: float, half_extent_m: float) -> tuple[slice, slice]:
        """(row slice, col slice) of the cells within ±half_extent_m of (x, y), clipped to the grid."""
        u, v = self.world_to_cell_units(x, y)
        half = half_extent_m / self.resolution
        rows, cols = self.shape
        r0, r1 = int(np.clip(np.floor(v - half), 0, rows)), int(np.clip(np.ceil(v + half) + 1, 0, rows))
        c0, c1 = int(np.clip(np.floor(u - half), 0, cols)), int(np.clip(np.ceil(u + half) + 1, 0, cols))
        return slice(r0, r1), slice(c0, c1)

    # ---- cell classes -----------------------------------------------------
    def occupied(self) -> np.ndarray:
        """bool [rows, cols]: cells believed occupied."""
        return self.log_odds > self.model.occupied_above

    def free(self) -> np.ndarray:
        """bool [rows, cols]: cells believed free."""
        return self.log_odds < self.model.free_below

    def unknown(self) -> np.ndarray:
        """bool [rows, cols]: cells no laser beam has observed."""
        return ~self.lidar_seen

    # ---- sensor updates -----------------------------------------------------
    def beam_segments(
        self,
        ranges: np.ndarray,
        angles: np.ndarray,
        range_min: float,
        range_max: float,
        pose: Pose2D,
        max_range: float | None = None,
        no_return_free_m: float | None = None,
    ) -> BeamSegments:
        """Usable beams as segments in this grid's cell units (the grid grows to hold them).

        REP 117: finite readings in [range_min, range_max] end on a hit; +inf
        means free space up to range_max; NaN, -inf and other readings are
        dropped. ``max_range`` (e.g. a camera's range) additionally shortens
        every beam; a beam cut short ends without a hit. ``no_return_free_m``
        shortens only the +inf beams (Cartographer's missing-data ray length):
        real scanners also report "no return" at glass and black surfaces.
        A hit ends :data:`HIT_DEPTH_M` past its range, so a return on a cell
        boundary (a wall's face in a grid world) marks the cell beyond it, the
        one the beam struck, not the free cell in front.

        Args:
            ranges, angles: float [B] readings and their angles in the robot frame.
        """
        ranges = np.asarray(ranges, dtype=np.float64)
        keep = usable_beams(ranges, range_min, range_max)
        hit = np.isfinite(ranges) & keep
        no_return = range_max if no_return_free_m is None else min(range_max, no_return_free_m)
        length = np.where(hit, ranges, no_return)[keep]
        hit, heading = hit[keep], pose.yaw + np.asarray(angles, dtype=np.float64)[keep]
        if max_range is not None:
            hit = hit & (length <= max_range)
            length = np.minimum(length, max_range)
        length = np.where(hit, length + HIT_DEPTH_M, length)
        x1 = pose.x + length * np.cos(heading)
        y1 = pose.y + length * np.sin(heading)
        self.ensure_contains(
            min(pose.x, x1.min(initial=pose.x)),
            min(pose.y, y1.min(initial=pose.y)),
            max(pose.x, x1.max(initial=pose.x)),
            max(pose.y, y1.max(initial=pose.y)),
        )
        u0, v0 = self.world_to_cell_units(np.full(len(length), pose.x), np.full(len(length), pose.y))
        u1, v1 = self.world_to_cell_units(x1, y1)
        return BeamSegments(u0, v0, u1, v1, hit)

    def integrate_scan(
        self,
        scan: LaserScan,
        pose: Pose2D,
        *,
        no_return_free_m: float | None = None,
        camera_fov_rad: float | None = None,
        camera_range_m: float = 6.0,
    ) -> None:
        """Update occupancy and LiDAR coverage from one scan taken at ``pose``.

        Each cell changes at most once per scan: a cell holding any beam's end
        point gains ``model.hit``; every other cell a beam passes gains
        ``model.miss``; both are clamped.

        With ``camera_fov_rad``, the scan also marks camera coverage: the camera
        looks along the robot's heading and sees what the beams within ±fov/2
        reached (their hit cells included), up to ``camera_range_m``. This keeps
        C(t) defined for logs without a camera.
        """
        ranges, angles = np.asarray(scan.ranges), scan.angles
        beams = self.beam_segments(ranges, angles, scan.range_min, scan.range_max, pose, no_return_free_m=no_return_free_m)
        cells = traverse(beams.u0, beams.v0, beams.u1, beams.v1)
        flat = cells.row * self.shape[1] + cells.col
        end_hit = cells.last & beams.hit[cells.ray]
        hit_cells, passed = flat[end_hit], flat[~end_hit]
        # Fancy-index assignment is idempotent under repeated indices, so each
        # cell changes once; hits are computed from the values before the scan.
        log_odds = self.log_odds.reshape(-1)
        hit_values = np.clip(log_odds[hit_cells] + self.model.hit, self.model.clamp_min, self.model.clamp_max)
        log_odds[passed] = np.clip(log_odds[passed] + self.model.miss, self.model.clamp_min, self.model.clamp_max)
        log_odds[hit_cells] = hit_values
        seen = self.lidar_seen.reshape(-1)
        seen[passed] = True
        seen[hit_cells] = True
        if camera_fov_rad is not None:
            used = usable_beams(ranges, scan.range_min, scan.range_max)
            in_view = np.flatnonzero((np.abs(wrap_angle(angles[used])) <= camera_fov_rad / 2 + 1e-9)[cells.ray])
            u0, v0 = self.world_to_cell_units(pose.x, pose.y)  # where every beam starts
            reach = np.hypot(cells.col[in_view] + 0.5 - u0, cells.row[in_view] + 0.5 - v0)
            self.camera_seen.reshape(-1)[flat[in_view[reach * self.resolution <= camera_range_m]]] = True

    def integrate_camera_frustum(self, pose: Pose2D, fov_rad: float, range_m: float, *, rays: int | None = None) -> None:
        """Mark camera coverage by casting the frustum through this grid's own map.

        Rays spread evenly over ±fov/2 (by default about one per cell of arc
        at the far range) and stop at their first occupied cell, which is seen.
        """
        count = rays or max(2, int(np.ceil(fov_rad * range_m / self.resolution)) + 1)
        angles = pose.yaw + np.linspace(-fov_rad / 2, fov_rad / 2, count)
        x1, y1 = pose.x + range_m * np.cos(angles), pose.y + range_m * np.sin(angles)
        self.ensure_contains(min(pose.x, x1.min()), min(pose.y, y1.min()), max(pose.x, x1.max()), max(pose.y, y1.max()))
        u0, v0 = self.world_to_cell_units(np.full(count, pose.x), np.full(count, pose.y))
        u1, v1 = self.world_to_cell_units(x1, y1)
        cells = visible_cells(traverse(u0, v0, u1, v1), self.occupied())
        self.camera_seen[cells.row, cells.col] = True


def usable_beams(ranges: np.ndarray, range_min: float, range_max: float) -> np.ndarray:
    """bool [B]: readings a map uses (REP 117): finite ones in [range_min, range_max], and +inf."""
    ranges = np.asarray(ranges, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return (np.isfinite(ranges) & (ranges >= range_min) & (ranges <= range_max)) | np.isposinf(ranges)


def visible_cells(cells: RayCells, blocked: np.ndarray) -> RayCells:
    """The part of each ray up to and including its first blocked cell.

    Args:
        cells: rays' cells as from :func:`traverse`.
        blocked: bool [rows, cols]; cells outside it count as blocked and are dropped.
    """
    rows, cols = blocked.shape
    inside = (cells.row >= 0) & (cells.row < rows) & (cells.col >= 0) & (cells.col < cols)
    is_blocked = np.ones(len(cells.ray), dtype=bool)
    is_blocked[inside] = blocked[cells.row[inside], cells.col[inside]]
    keep = first_blocked_prefix(cells, is_blocked) & inside
    return RayCells(*(a[keep] for a in cells))


def true_cells(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int64 (rows [n], cols [n]): the True cells of a 2-D mask in row-major order, as
    ``np.nonzero`` gives them (which is ~10× slower on a 2-D array than on a flat one)."""
    return np.divmod(np.flatnonzero(mask), mask.shape[1])


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-π, π]."""
    return np.arctan2(np.sin(angle), np.cos(angle))
