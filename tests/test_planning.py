"""Tests of opere_rl.envs.planning: inflation, A*, distance fields, path following."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scipy import ndimage

from opere_rl.envs.planning import astar, disc, disc_rectangles, follow_path, inflate, octile, path_distance_field, path_length


def grid(drawing: str) -> np.ndarray:
    """bool [H, W] traversable from a drawing: '#' blocked, anything else free."""
    return np.array([[ch != "#" for ch in line] for line in drawing.strip().splitlines()])


def assert_valid_path(traversable: np.ndarray, path: list[tuple[int, int]], start, goal) -> None:
    """The path runs from start to goal over traversable cells in 8-connected steps without cutting corners."""
    assert path[0] == tuple(start) and path[-1] == tuple(goal)
    for (r0, c0), (r1, c1) in zip(path, path[1:]):
        assert traversable[r1, c1]
        assert max(abs(r1 - r0), abs(c1 - c0)) == 1
        assert traversable[r0, c1] and traversable[r1, c0]  # no corner cutting (trivially true for straight steps)


# ---- inflate --------------------------------------------------------------


def test_inflate_single_cell_is_a_disc():
    occupied = np.zeros((9, 9), dtype=bool)
    occupied[4, 4] = True
    grown = inflate(occupied, 2)
    rows, cols = np.mgrid[:9, :9]
    expected = (rows - 4) ** 2 + (cols - 4) ** 2 <= 4
    np.testing.assert_array_equal(grown, expected)
    assert grown.sum() == 13  # the radius-2 disc: 1 + 4 + 4 + 4 cells


@pytest.mark.parametrize("radius", [1, 2, 3, 4, 7])
def test_inflate_equals_binary_dilation_by_the_disc(radius):
    """The separable rectangles give exactly scipy's dilation by the disc, walls at the edges included."""
    rng = np.random.default_rng(radius)
    for _ in range(10):
        occupied = rng.random((int(rng.integers(1, 40)), int(rng.integers(1, 40)))) < rng.uniform(0.0, 0.2)
        occupied[0, :] |= rng.random(occupied.shape[1]) < 0.3
        np.testing.assert_array_equal(inflate(occupied, radius), ndimage.binary_dilation(occupied, structure=disc(radius)))


def test_disc_rectangles_cover_the_disc_exactly():
    # r = 3: rows 0 reach ±3 columns, rows ±1..±2 reach ±2, rows ±3 reach 0 (3² − 3² = 0).
    assert disc_rectangles(3) == [(0, 3), (2, 2), (3, 0)]
    for radius in range(8):
        union = np.zeros((2 * radius + 1,) * 2, dtype=bool)
        for half_height, half_width in disc_rectangles(radius):
            union[radius - half_height : radius + half_height + 1, radius - half_width : radius + half_width + 1] = True
        np.testing.assert_array_equal(union, disc(radius))


def test_inflate_radius_zero_is_a_copy_and_disc_rejects_negative():
    occupied = np.eye(4, dtype=bool)
    grown = inflate(occupied, 0)
    np.testing.assert_array_equal(grown, occupied)
    assert grown is not occupied
    with pytest.raises(ValueError, match="radius_cells"):
        disc(-1)


# ---- A* ---------------------------------------------------------------------

WALL_WITH_GAP = """
..........
..........
#####.####
..........
..........
"""


def test_astar_goes_through_the_only_gap():
    traversable = grid(WALL_WITH_GAP)
    path = astar(traversable, (0, 0), (4, 0))
    assert path is not None
    assert_valid_path(traversable, path, (0, 0), (4, 0))
    assert (1, 5) in path and (2, 5) in path and (3, 5) in path  # the gap is entered and left straight
    # (0, 0) -> (1, 5): 4 + √2; through the gap: 2; (3, 5) -> (4, 0): 4 + √2.
    assert path_length(path) == pytest.approx(10 + 2 * math.sqrt(2))


@pytest.mark.parametrize("goal", [(0, 0), (7, 3), (0, 9), (9, 9), (2, 8), (5, 5)])
def test_astar_in_open_space_has_octile_length(goal):
    traversable = np.ones((10, 10), dtype=bool)
    start = (5, 5)
    path = astar(traversable, start, goal)
    assert_valid_path(traversable, path, start, goal)
    assert path_length(path) == pytest.approx(octile(start, goal))
    assert len(path) == max(abs(goal[0] - start[0]), abs(goal[1] - start[1])) + 1


def test_astar_without_diagonals_has_manhattan_length():
    traversable = np.ones((6, 6), dtype=bool)
    path = astar(traversable, (0, 0), (4, 3), diagonal=False)
    assert len(path) == 4 + 3 + 1
    assert all(abs(r1 - r0) + abs(c1 - c0) == 1 for (r0, c0), (r1, c1) in zip(path, path[1:]))


def test_astar_unreachable_or_blocked_ends_give_none():
    traversable = grid(
        """
...#...
...#...
...#...
"""
    )
    assert astar(traversable, (0, 0), (0, 6)) is None
    assert astar(traversable, (0, 0), (0, 3)) is None  # goal blocked
    assert astar(traversable, (1, 3), (0, 0)) is None  # start blocked


def test_astar_does_not_cut_corners():
    # The only diagonal link between the two halves squeezes between two blocked cells.
    traversable = grid(
        """
..#
#..
"""
    )
    # (0, 1) -> (1, 2) is diagonal past (0, 2) blocked and (1, 1) free: not allowed; go around via (1, 1).
    path = astar(traversable, (0, 1), (1, 2))
    assert path == [(0, 1), (1, 1), (1, 2)]
    diagonal_only = grid(
        """
.#
#.
"""
    )
    assert astar(diagonal_only, (0, 0), (1, 1)) is None


def test_astar_is_deterministic_and_start_equals_goal():
    rng = np.random.default_rng(3)
    traversable = rng.random((30, 30)) > 0.25
    traversable[0, 0] = traversable[29, 29] = True
    assert astar(traversable, (0, 0), (29, 29)) == astar(traversable.copy(), (0, 0), (29, 29))
    assert astar(traversable, (0, 0), (0, 0)) == [(0, 0)]


def test_astar_rejects_cells_outside_the_grid():
    with pytest.raises(ValueError, match="outside"):
        astar(np.ones((3, 3), dtype=bool), (0, 0), (3, 0))


# ---- distance field ------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_distance_field_matches_astar_lengths(seed):
    rng = np.random.default_rng(seed)
    traversable = rng.random((25, 30)) > 0.3
    start = (int(rng.integers(25)), int(rng.integers(30)))
    traversable[start] = True
    field = path_distance_field(traversable, start)
    assert field[start] == 0.0
    assert np.isinf(field[~traversable]).all()
    goals = [(int(r), int(c)) for r, c in zip(rng.integers(25, size=40), rng.integers(30, size=40))]
    reachable = 0
    for goal in goals:
        path = astar(traversable, start, goal)
        if path is None:
            assert np.isinf(field[goal])
        else:
            reachable += 1
            assert_valid_path(traversable, path, start, goal)
            assert field[goal] == pytest.approx(path_length(path), abs=1e-9)
    assert reachable > 5


def test_distance_field_open_space_is_octile_and_blocked_start_is_all_inf():
    traversable = np.ones((7, 9), dtype=bool)
    field = path_distance_field(traversable, (3, 2))
    rows, cols = np.mgrid[:7, :9]
    dr, dc = np.abs(rows - 3), np.abs(cols - 2)
    np.testing.assert_allclose(field, np.maximum(dr, dc) + (math.sqrt(2) - 1) * np.minimum(dr, dc))
    traversable[3, 2] = False
    assert np.isinf(path_distance_field(traversable, (3, 2))).all()


# ---- follow_path ------------------------------------------------------------------

L_PATH = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 3.0]])  # east 2 m, then north 3 m


@pytest.mark.parametrize(
    ("distance", "xy", "yaw", "reached"),
    [
        (0.0, (0.0, 0.0), 0.0, False),
        (0.5, (0.5, 0.0), 0.0, False),
        (2.0, (2.0, 0.0), 0.0, False),  # at the corner: the segment just travelled
        (2.5, (2.0, 0.5), math.pi / 2, False),
        (4.75, (2.0, 2.75), math.pi / 2, False),
        (5.0, (2.0, 3.0), math.pi / 2, True),
        (9.0, (2.0, 3.0), math.pi / 2, True),
    ],
)
def test_follow_path_on_an_l_shaped_path(distance, xy, yaw, reached):
    new_xy, new_yaw, new_reached = follow_path(L_PATH, np.array([0.0, 0.0]), distance)
    np.testing.assert_allclose(new_xy, xy, atol=1e-12)
    assert new_yaw == pytest.approx(yaw)
    assert new_reached is reached


def test_follow_path_starts_off_the_path_and_handles_no_length():
    # From (0, -1) the robot first drives north 1 m to the path's first waypoint.
    xy, yaw, reached = follow_path(L_PATH, (0.0, -1.0), 1.5)
    np.testing.assert_allclose(xy, (0.5, 0.0))
    assert yaw == pytest.approx(0.0) and not reached
    xy, yaw, reached = follow_path(L_PATH, (0.0, -1.0), 0.0)
    assert yaw == pytest.approx(math.pi / 2) and not reached
    xy, yaw, reached = follow_path(np.zeros((0, 2)), (1.0, 1.0), 0.3, yaw=0.7)
    np.testing.assert_allclose(xy, (1.0, 1.0))
    assert yaw == 0.7 and reached
    with pytest.raises(ValueError, match="distance_m"):
        follow_path(L_PATH, (0.0, 0.0), -0.1)
