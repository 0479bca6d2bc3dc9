"""Tests of opere_rl.envs.inflation: obstacles grown incrementally equal a whole-grid dilation."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from opere_rl.envs.inflation import InflatedObstacles
from opere_rl.envs.planning import inflate
from opere_rl.mapping.grid import OccupancyGrid


def random_window(rng: np.random.Generator, shape: tuple[int, int]) -> tuple[slice, slice]:
    """A random non-empty window inside the grid (the whole grid one time in four)."""
    if rng.random() < 0.25:
        return slice(0, shape[0]), slice(0, shape[1])
    r0, c0 = int(rng.integers(0, shape[0])), int(rng.integers(0, shape[1]))
    return slice(r0, int(rng.integers(r0 + 1, shape[0] + 1))), slice(c0, int(rng.integers(c0 + 1, shape[1] + 1)))


def scribble(grid: OccupancyGrid, rng: np.random.Generator, cells: int) -> None:
    """Set random cells occupied, free or unknown (flips both ways)."""
    rows, cols = rng.integers(0, grid.shape[0], cells), rng.integers(0, grid.shape[1], cells)
    grid.log_odds[rows, cols] = rng.choice([2.0, -2.0, 0.0], cells)


@pytest.mark.parametrize("radius", [0, 1, 3])
def test_windows_equal_the_whole_grid_dilation_as_the_grid_changes_and_grows(radius):
    rng = np.random.default_rng(radius)
    grid = OccupancyGrid(0.1, block_m=1.0)
    grid.ensure_contains(0.0, 0.0, 2.0, 2.0)
    inflated = InflatedObstacles(radius)
    for step in range(60):
        if step % 7 == 3:  # grow on all sides: the origin moves
            (x0, y0), (x1, y1) = grid.origin, grid.origin + grid.resolution * np.array(grid.shape[::-1])
            grid.ensure_contains(x0 - rng.uniform(0, 1.5), y0 - rng.uniform(0, 1.5), x1 + rng.uniform(0, 1.5), y1 + rng.uniform(0, 1.5))
        scribble(grid, rng, int(rng.integers(0, 40)))
        whole = inflate(grid.occupied(), radius)
        for _ in range(3):
            rows, cols = random_window(rng, grid.shape)
            np.testing.assert_array_equal(inflated.window(grid, rows, cols), whole[rows, cols])


def test_a_restored_grid_and_a_grid_of_another_layout_are_answered_exactly():
    rng = np.random.default_rng(7)
    grid = OccupancyGrid(0.1, block_m=1.0)
    grid.ensure_contains(0.0, 0.0, 3.0, 3.0)
    inflated = InflatedObstacles(2)
    scribble(grid, rng, 200)
    snapshot = copy.deepcopy(grid)
    everything = (slice(0, grid.shape[0]), slice(0, grid.shape[1]))
    inflated.window(grid, *everything)
    scribble(grid, rng, 200)
    np.testing.assert_array_equal(inflated.window(grid, *everything), inflate(grid.occupied(), 2))
    np.testing.assert_array_equal(inflated.window(snapshot, *everything), inflate(snapshot.occupied(), 2))
    elsewhere = OccupancyGrid(0.05, block_m=1.0)  # another resolution, far away
    elsewhere.ensure_contains(40.0, 40.0, 41.0, 42.0)
    scribble(elsewhere, rng, 100)
    window = (slice(3, 30), slice(0, elsewhere.shape[1]))
    np.testing.assert_array_equal(inflated.window(elsewhere, *window), inflate(elsewhere.occupied(), 2)[window])


def test_only_walls_within_the_radius_count_and_walls_outside_the_window_do():
    grid = OccupancyGrid(0.1, block_m=1.0)
    grid.ensure_contains(0.0, 0.0, 1.9, 1.9)  # 20 × 20 cells
    grid.log_odds[10, 4] = 3.0
    window = InflatedObstacles(3).window(grid, slice(0, 20), slice(6, 20))  # the wall is 2 columns left of it
    assert window[10, 0] and window[10, 1] and not window[10, 2]  # 2 and 3 cells from the wall; 4 is past the radius
    assert window[8, 0] and not window[7, 0]  # (8, 6): √(4 + 4) ≤ 3 from (10, 4); (7, 6): √(9 + 4) > 3
    assert np.count_nonzero(window) == np.count_nonzero(inflate(grid.occupied(), 3)[:, 6:])


def test_a_pickled_copy_starts_empty_and_answers_the_same():
    rng = np.random.default_rng(3)
    grid = OccupancyGrid(0.1, block_m=1.0)
    grid.ensure_contains(0.0, 0.0, 3.0, 3.0)
    scribble(grid, rng, 300)
    inflated = InflatedObstacles(3)
    everything = (slice(0, grid.shape[0]), slice(0, grid.shape[1]))
    expected = inflated.window(grid, *everything)
    data = pickle.dumps(inflated)
    assert len(data) < 200  # the per-cell counts and occupancy are not carried
    copied = pickle.loads(data)
    assert copied.radius == 3
    np.testing.assert_array_equal(copied.window(grid, *everything), expected)
