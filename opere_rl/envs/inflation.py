"""The robot's obstacles grown by its radius, over a growing occupancy grid, kept up to date
window by window.

Planning asks, every step, which cells of a window lie within the robot's radius
of an occupied cell. Recomputing that dilation for each window costs a few
filter passes over it; yet a scan turns few cells occupied or free (none at all
on most steps). :class:`InflatedObstacles` keeps, for every cell, how many
occupied cells lie within the disc around it, and on each query updates those
counts from the cells whose occupancy changed since it last looked there.
"""

from __future__ import annotations

import numpy as np

from opere_rl.envs.planning import disc
from opere_rl.mapping.grid import OccupancyGrid, true_cells


class InflatedObstacles:
    """The occupied cells of an :class:`OccupancyGrid` grown by a disc of ``radius_cells``.

    :meth:`window` answers for a window exactly as ``inflate(grid.occupied(),
    radius_cells)[window]`` would over the whole grid (walls just outside the
    window count), at the cost of comparing the window's occupancy with the last
    seen. It follows the grid as it grows (its origin moves by whole cells); a
    grid of another layout, or another grid altogether (a restored snapshot), is
    fine too: whatever differs from what was last seen is counted in or out.

    State: ``_occupied`` bool [H, W], the occupancy last seen per cell (False
    where never looked at), and ``_count`` int32 [H + 2r, W + 2r], per cell
    (cell (i, j) at [i + r, j + r], so discs at the edge need no clipping), the
    cells of ``_occupied`` within its disc.
    """

    def __init__(self, radius_cells: int):
        rows, cols = np.nonzero(disc(radius_cells))
        self.radius = radius_cells
        self._disc = (rows - radius_cells, cols - radius_cells)  # offsets of the disc's cells
        self._layout: tuple[float, float, float] | None = None  # (origin x, origin y, resolution) of the arrays
        self._occupied = np.zeros((0, 0), dtype=bool)
        self._count = np.zeros((2 * radius_cells, 2 * radius_cells), dtype=np.int32)

    def __getstate__(self) -> dict:
        return {"radius": self.radius}  # a cache: a pickled copy (a worker's env) starts empty

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["radius"])

    def window(self, grid: OccupancyGrid, rows: slice, cols: slice) -> np.ndarray:
        """bool [window]: the cells of the grid's window ``(rows, cols)`` (slices inside the grid)
        within ``radius_cells`` (centre to centre) of an occupied cell of the grid."""
        self._follow(grid)
        r = self.radius
        height, width = grid.shape
        near_rows = slice(max(rows.start - r, 0), min(rows.stop + r, height))
        near_cols = slice(max(cols.start - r, 0), min(cols.stop + r, width))
        now = grid.log_odds[near_rows, near_cols] > grid.model.occupied_above
        changed_rows, changed_cols = true_cells(now != self._occupied[near_rows, near_cols])
        if len(changed_rows):
            sign = np.where(now[changed_rows, changed_cols], 1, -1).astype(np.int32)
            at_rows = (changed_rows + near_rows.start + r)[:, None] + self._disc[0]
            at_cols = (changed_cols + near_cols.start + r)[:, None] + self._disc[1]
            np.add.at(self._count, (at_rows, at_cols), sign[:, None])
            self._occupied[near_rows, near_cols] = now
        return self._count[rows.start + r : rows.stop + r, cols.start + r : cols.stop + r] > 0

    def _follow(self, grid: OccupancyGrid) -> None:
        """Lay the arrays out as the grid's: shifted into a grown grid, else started afresh."""
        layout = (float(grid.origin[0]), float(grid.origin[1]), grid.resolution)
        if layout == self._layout and grid.shape == self._occupied.shape:
            return
        occupied = np.zeros(grid.shape, dtype=bool)
        count = np.zeros((grid.shape[0] + 2 * self.radius, grid.shape[1] + 2 * self.radius), dtype=np.int32)
        if self._layout is not None and self._layout[2] == grid.resolution:
            # Cells the grid added before the old cell (0, 0), per axis (x: columns, y: rows).
            shift = np.round((np.array(self._layout[:2]) - grid.origin) / grid.resolution).astype(np.int64)
            col, row = int(shift[0]), int(shift[1])
            old_height, old_width = self._occupied.shape
            if row >= 0 and col >= 0 and row + old_height <= grid.shape[0] and col + old_width <= grid.shape[1]:
                occupied[row : row + old_height, col : col + old_width] = self._occupied
                count[row : row + self._count.shape[0], col : col + self._count.shape[1]] = self._count
        self._layout, self._occupied, self._count = layout, occupied, count
