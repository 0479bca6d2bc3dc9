"""Simulated sensors against hand-computed geometry and an independent slow ray marcher."""

from __future__ import annotations

import numpy as np
import pytest

from opere_rl.envs import World, make_world
from opere_rl.envs.sensors import camera_visible_cells, cast_ranges, objects_in_view, simulate_scan
from opere_rl.messages import Pose2D

RES = 0.1
# Readings are stored as float32 (LaserScan): half an ulp at 32 m is 1.9e-6 m. Where a wall's
# face lies on a cell boundary the simulated distance is exact, so this is the whole tolerance.
EXACT = 1e-5


def box(width_m: float, height_m: float) -> World:
    """A closed room: one ring of wall cells around free cells; the inner faces are at
    x = 0.1 and width - 0.1, y = 0.1 and height - 0.1."""
    occupied = np.zeros((int(round(height_m / RES)), int(round(width_m / RES))), dtype=bool)
    occupied[[0, -1], :] = occupied[:, [0, -1]] = True
    return World.from_array(occupied, RES, name="box")


def planes_range(x: float, y: float, heading: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """Distance from (x, y) inside the rectangle [x0, x1] × [y0, y1] to its boundary along each heading."""
    cos, sin = np.cos(heading), np.sin(heading)
    with np.errstate(divide="ignore"):
        tx = np.where(cos > 0, (x1 - x) / cos, np.where(cos < 0, (x0 - x) / cos, np.inf))
        ty = np.where(sin > 0, (y1 - y) / sin, np.where(sin < 0, (y0 - y) / sin, np.inf))
    return np.minimum(tx, ty)


def marched_range(world: World, pose: Pose2D, heading: np.ndarray, range_max: float, step: float = 0.001) -> np.ndarray:
    """Reference: walk each beam in ``step`` increments; the first sample off free space (or +inf)."""
    s = np.arange(0.0, range_max + step / 2, step)
    out = np.full(len(heading), np.inf)
    for i, angle in enumerate(heading):
        off = np.flatnonzero(~world.is_free(pose.x + s * np.cos(angle), pose.y + s * np.sin(angle)))
        if len(off):
            out[i] = s[off[0]]
    return out


# ---- laser scan: hand-computed cases ------------------------------------------------------
def test_robot_facing_a_wall_reads_its_distance():
    world = box(10.0, 6.0)  # east wall's face at x = 9.9
    scan = simulate_scan(world, Pose2D(0.0, 9.9 - 2.35, 3.05, 0.0))
    ahead = np.argmin(np.abs(scan.angles))
    assert abs(scan.angles[ahead]) < 1e-6
    assert scan.ranges[ahead] == pytest.approx(2.35, abs=EXACT)
    # Knowing the wall only as "the cell holding the point 2.35 m ahead", the reading lies within
    # one cell before that point: the face is at most one cell width nearer.
    scan = simulate_scan(world, Pose2D(0.0, 9.95 - 2.35, 3.05, 0.0))  # 9.95 is the wall cell's centre
    assert 2.35 - RES <= scan.ranges[ahead] <= 2.35
    assert scan.ranges[ahead] == pytest.approx(2.35 - RES / 2, abs=EXACT)


def test_scan_in_a_closed_room_matches_the_wall_planes():
    world = box(10.0, 6.0)
    pose = Pose2D(3.2, 7.55, 3.05, 0.3)
    scan = simulate_scan(world, pose)
    expected = planes_range(pose.x, pose.y, pose.yaw + scan.angles, 0.1, 9.9, 0.1, 5.9)
    np.testing.assert_allclose(scan.ranges, expected, atol=EXACT, rtol=0)
    assert scan.stamp == 3.2 and scan.ranges.dtype == np.float32


def test_beams_along_a_corridor_of_known_width():
    corridor = box(30.2, 2.0)  # free for y in [0.1, 1.9]: 1.8 m wide; end walls at x = 0.1 and 30.1
    pose = Pose2D(0.0, 5.0, 1.0, 0.0)
    scan = simulate_scan(corridor, pose, beams=181, fov_rad=np.pi, range_max=20.0)
    assert scan.angle_increment == pytest.approx(np.pi / 180)
    side = np.abs(np.sin(scan.angles))
    expected = np.where(0.9 / side <= 20.0, 0.9 / side, np.inf)  # the end wall is 25.1 m away
    np.testing.assert_allclose(scan.ranges, expected, atol=EXACT, rtol=0)
    assert scan.ranges[0] == pytest.approx(0.9, abs=EXACT) and scan.ranges[-1] == pytest.approx(0.9, abs=EXACT)
    assert np.isposinf(scan.ranges[90])
    longer = simulate_scan(corridor, pose, beams=181, fov_rad=np.pi, range_max=30.0)
    assert longer.ranges[90] == pytest.approx(25.1, abs=EXACT)


def test_open_world_reads_inf_within_range_and_the_grid_edge_beyond():
    world = World.from_array(np.zeros((600, 600), dtype=bool), RES)  # 60 m × 60 m, no walls
    pose = Pose2D(0.0, 30.0, 30.0, 0.0)
    assert np.isposinf(simulate_scan(world, pose, range_max=20.0).ranges).all()
    scan = simulate_scan(world, pose, range_max=45.0)  # past the grid is outside the world
    expected = planes_range(pose.x, pose.y, scan.angles, 0.0, 60.0, 0.0, 60.0)
    np.testing.assert_allclose(scan.ranges, expected, atol=EXACT, rtol=0)


def test_beam_into_a_corner():
    world = box(6.0, 6.0)  # inner corner at (5.9, 5.9)
    pose = Pose2D(0.0, 3.9, 3.9, np.pi / 4)
    scan = simulate_scan(world, pose)
    ahead = np.argmin(np.abs(scan.angles))
    assert scan.ranges[ahead] == pytest.approx(2 * np.sqrt(2), abs=EXACT)
    # Beams either side of the corner hit the two walls.
    assert scan.ranges[ahead + 5] == pytest.approx(2.0 / np.sin(np.pi / 4 + scan.angles[ahead + 5]), abs=EXACT)
    assert scan.ranges[ahead - 5] == pytest.approx(2.0 / np.cos(np.pi / 4 + scan.angles[ahead - 5]), abs=EXACT)


def test_outside_of_the_world_stops_beams_like_a_wall():
    free = np.zeros((60, 100), dtype=bool)
    free[:, :50] = True  # beyond x = 5 m: neither free nor a wall (unmapped)
    world = World(np.zeros_like(free), free, RES)
    scan = simulate_scan(world, Pose2D(0.0, 2.0, 3.05, 0.0))
    assert scan.ranges[np.argmin(np.abs(scan.angles))] == pytest.approx(3.0, abs=EXACT)


def test_readings_nearer_than_range_min_and_a_pose_in_a_wall_read_minus_inf():
    world = box(10.0, 6.0)
    scan = simulate_scan(world, Pose2D(0.0, 9.9 - 0.03, 3.05, 0.0), range_min=0.05)
    ahead = np.argmin(np.abs(scan.angles))
    assert np.isneginf(scan.ranges[ahead]) and np.isfinite(scan.ranges[ahead + 90])
    inside_wall = simulate_scan(world, Pose2D(0.0, 9.95, 3.05, 0.0))
    assert np.isneginf(inside_wall.ranges).all()


def test_scan_layout_follows_fov_and_beams():
    world = box(10.0, 6.0)
    pose = Pose2D(1.5, 5.0, 3.0, 0.0)
    full = simulate_scan(world, pose, beams=360)
    assert len(full.ranges) == 360 and full.angle_min == pytest.approx(-np.pi)
    assert full.angles[-1] == pytest.approx(np.pi - 2 * np.pi / 360)  # no duplicate end beam
    part = simulate_scan(world, pose, beams=91, fov_rad=np.pi / 2, stamp=7.0)
    assert part.angles[0] == pytest.approx(-np.pi / 4) and part.angles[-1] == pytest.approx(np.pi / 4)
    assert part.stamp == 7.0 and full.stamp == 1.5
    assert part.range_max == 20.0 and part.range_min == pytest.approx(0.05)


# ---- laser scan: against a slow reference ------------------------------------------------
@pytest.mark.parametrize("name", ["corridor", "room", "mine", "cave"])
def test_scan_agrees_with_millimetre_ray_marching(name):
    world = make_world(name, seed=5)
    rng = np.random.default_rng(11)
    for _ in range(2):
        pose = world.random_free_pose(rng, 0.2)
        scan = simulate_scan(world, pose, beams=180, range_max=20.0)
        heading = pose.yaw + scan.angles
        exact = cast_ranges(world, pose.x, pose.y, heading, 20.0)  # the float64 distances behind the scan
        np.testing.assert_allclose(scan.ranges, exact, rtol=1e-7, atol=0)
        reference = marched_range(world, pose, heading, 20.0)
        assert np.isfinite(reference).sum() > 100
        with np.errstate(invalid="ignore"):
            difference = np.where(np.isinf(reference) & np.isinf(exact), 0.0, reference - exact)
        # Never past the marcher's first sample off free space; that sample lies up to one
        # step (1 mm) past the entry...
        assert (difference >= -1e-9).all()
        close = difference <= 0.001 + 1e-9
        assert close.mean() >= 0.97
        # ...unless the beam cuts a cell's corner for less than a step, which the marcher
        # steps over: there the reading is still an entry from free space into a blocked cell.
        r = exact[~close]
        c, s = np.cos(heading[~close]), np.sin(heading[~close])
        assert not world.is_free(pose.x + (r + 1e-7) * c, pose.y + (r + 1e-7) * s).any()
        assert world.is_free(pose.x + (r - 1e-7) * c, pose.y + (r - 1e-7) * s).all()


# ---- camera ---------------------------------------------------------------------------------
def cells_set(rows: np.ndarray, cols: np.ndarray) -> set[tuple[int, int]]:
    return set(zip(rows.tolist(), cols.tolist()))


def walled_box() -> World:
    """box(10, 6) with an inner wall in column 30 (x in [3.0, 3.1)) over y in [1.0, 5.0)."""
    occupied = box(10.0, 6.0).occupied.copy()
    occupied[10:50, 30] = True
    return World.from_array(occupied, RES)


def test_camera_sees_up_to_and_including_the_first_wall():
    world = walled_box()
    pose = Pose2D(0.0, 0.55, 3.05, 0.0)
    seen = cells_set(*camera_visible_cells(world, pose, fov_rad=0.4, range_m=8.0))
    assert max(col for _, col in seen) == 30
    assert all(world.occupied[r, c] == (c == 30) for r, c in seen)
    assert (30, 5) in seen  # the camera's own cell
    # Independent check by cell geometry: a cell lies within RES/√2 of its centre, so it spans
    # at most ±asin(RES/√2 / distance) about its centre's bearing. Cells before the wall whose
    # span is well inside ±0.2 rad are seen; cells whose span lies wholly outside are not.
    rows, cols = np.mgrid[0:60, 0:100]
    x, y = world.centre_of(rows, cols)
    distance = np.hypot(x - pose.x, y - pose.y)
    bearing = np.abs(np.arctan2(y - pose.y, x - pose.x))
    half_span = np.arcsin(np.minimum(1.0, RES / np.sqrt(2) / np.maximum(distance, 1e-9)))
    inside = (bearing + half_span < 0.19) & (cols < 30)
    assert cells_set(rows[inside], cols[inside]) <= seen
    outside = (bearing - half_span > 0.2) | (distance - RES / np.sqrt(2) > 8.0)
    assert not (cells_set(rows[outside], cols[outside]) & seen)


def test_camera_does_not_return_the_outside_of_the_world():
    free = np.zeros((60, 100), dtype=bool)
    free[1:-1, 1:30] = True
    occupied = np.zeros_like(free)
    occupied[0, :30] = occupied[-1, :30] = occupied[:, 0] = True
    world = World(occupied, free, RES)
    rows, cols = camera_visible_cells(world, Pose2D(0.0, 0.55, 3.05, 0.0), fov_rad=0.4, range_m=8.0)
    assert len(rows) > 0 and cols.max() == 29 and world.free[rows, cols].all()


def test_objects_in_view_need_the_frustum_range_and_line_of_sight():
    occupied = box(10.0, 6.0).occupied.copy()
    occupied[:, 50] = True  # a wall across the room at x in [5.0, 5.1)
    world = World.from_array(occupied, RES)
    pose = Pose2D(0.0, 2.05, 3.05, 0.0)
    objects = np.array(
        [
            [4.0, 3.0],  # ahead, 1.95 m: seen
            [4.0, 4.5],  # bearing 0.64 rad > 0.5: outside the frustum
            [1.0, 3.0],  # behind
            [6.0, 3.0],  # behind the wall
            [5.05, 3.0],  # in the wall's first cell: seen
            [4.8, 4.2],  # bearing 0.40 rad, 2.98 m: seen
        ]
    )
    assert objects_in_view(world, pose, objects, fov_rad=1.0, range_m=6.0).tolist() == [True, False, False, False, True, True]
    assert objects_in_view(world, pose, objects, fov_rad=1.0, range_m=2.5).tolist() == [True, False, False, False, False, False]
    assert objects_in_view(world, pose, np.zeros((0, 2)), fov_rad=1.0, range_m=6.0).shape == (0,)


def test_cast_ranges_along_a_grid_line():
    # A 7 x 5 m room (walls 0.2 m) with a pillar at x 3.3..3.9, y 1.0..1.6. Rays along cell
    # boundaries (x = 1.5, y = 1.3 are grid lines) once took their wall's entry distance from a
    # column they never crossed (2.901 instead of 2.3 straight down).
    occupied = np.zeros((50, 70), dtype=bool)
    occupied[:2], occupied[-2:], occupied[:, :2], occupied[:, -2:] = True, True, True, True
    occupied[22:28, 30:36] = True
    world = World.from_array(occupied, 0.1, origin=(0.3, -1.2))
    ranges = cast_ranges(world, 1.5, 1.3, np.array([-np.pi / 2, np.pi / 2, np.pi, 0.0]), 20.0)
    # down to y = -1.0, up to y = 3.6, left to x = 0.5, right to the pillar's face at x = 3.3
    np.testing.assert_allclose(ranges, [2.3, 2.3, 1.0, 1.8], atol=1e-9)


def test_no_beam_slips_between_wall_cells_that_touch_at_a_corner():
    # A wall of single cells along the anti-diagonal row + col = 39: neighbours touch only at
    # corners. A beam at 45° from a cell centre on the main diagonal meets it exactly at such a
    # corner, (u, v) = (20, 20) in cells from the world's origin, whatever its start.
    occupied = np.zeros((40, 40), dtype=bool)
    occupied[np.arange(40), 39 - np.arange(40)] = True
    world = World(occupied, ~occupied, RES)
    for start in (5.5, 10.5, 17.5):
        x = y = start * RES
        ranges = cast_ranges(world, x, y, np.array([np.pi / 4]), 20.0)
        np.testing.assert_allclose(ranges, [np.hypot(2.0 - x, 2.0 - y)], atol=1e-9)
        scan = simulate_scan(world, Pose2D(0.0, x, y, np.pi / 4), beams=8)  # beam 4 points along the heading
        assert abs(scan.ranges[4] - np.hypot(2.0 - x, 2.0 - y)) < EXACT
