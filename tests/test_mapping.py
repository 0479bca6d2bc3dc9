"""The mapping core against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from opere_rl import keys
from opere_rl.messages import Detection, Detections, LaserScan, PointCloud, Pose2D
from opere_rl.mapping import (
    CandidateOptions,
    ExplorationMapper,
    MappingOptions,
    OccupancyGrid,
    candidate_viewpoints,
    frontier_mask,
    frontier_pieces,
    map_image,
    traverse,
)
from opere_rl.mapping.pointcloud import pointcloud_to_scan
from opere_rl.mapping.raycast import first_blocked_prefix
from opere_rl.mapping.state import MAP_COLOURS

HIT, MISS = 1.2, -0.85  # LogOddsModel defaults


def scan(ranges, angle_min=0.0, increment=np.pi / 2, range_min=0.1, range_max=50.0) -> LaserScan:
    return LaserScan(0.0, angle_min, increment, range_min, range_max, np.asarray(ranges, dtype=np.float32))


def cells_of(result, ray=0):
    sel = result.ray == ray
    return list(zip(result.row[sel].tolist(), result.col[sel].tolist()))


# ---- traversal ------------------------------------------------------------------
def test_traverse_horizontal_ray_visits_each_column():
    result = traverse(np.array([0.5]), np.array([0.5]), np.array([3.5]), np.array([0.5]))
    assert cells_of(result) == [(0, 0), (0, 1), (0, 2), (0, 3)]
    assert result.last.tolist() == [False, False, False, True]


def test_traverse_oblique_ray_matches_hand_computed_crossings():
    # u crosses 1 at t=0.32, v crosses 1 at t≈0.4545, u crosses 2 at t=0.72.
    forward = traverse(np.array([0.2]), np.array([0.5]), np.array([2.7]), np.array([1.6]))
    assert cells_of(forward) == [(0, 0), (0, 1), (1, 1), (1, 2)]
    backward = traverse(np.array([2.7]), np.array([1.6]), np.array([0.2]), np.array([0.5]))
    assert cells_of(backward) == [(1, 2), (1, 1), (0, 1), (0, 0)]


def test_traverse_many_rays_at_once_equals_one_by_one():
    rng = np.random.default_rng(0)
    u0, v0, u1, v1 = (rng.uniform(-20, 20, 50) for _ in range(4))
    together = traverse(u0, v0, u1, v1)
    for i in range(50):
        alone = traverse(u0[i : i + 1], v0[i : i + 1], u1[i : i + 1], v1[i : i + 1])
        assert cells_of(together, i) == cells_of(alone, 0)
        expected = abs(np.floor(u1[i]) - np.floor(u0[i])) + abs(np.floor(v1[i]) - np.floor(v0[i])) + 1
        assert len(cells_of(together, i)) == expected
        assert cells_of(together, i)[0] == (int(np.floor(v0[i])), int(np.floor(u0[i])))
        assert cells_of(together, i)[-1] == (int(np.floor(v1[i])), int(np.floor(u1[i])))


def test_first_blocked_prefix_keeps_up_to_the_first_blocked_cell_per_ray():
    rays = traverse(np.array([0.5, 0.5]), np.array([0.5, 2.5]), np.array([5.5, 5.5]), np.array([0.5, 2.5]))
    blocked = np.zeros(len(rays.ray), dtype=bool)
    blocked[(rays.ray == 0) & (rays.col == 2)] = True  # ray 0 stops at column 2
    blocked[(rays.ray == 1) & (rays.col == 4)] = True  # ray 1 at column 4
    keep = first_blocked_prefix(rays, blocked)
    assert rays.col[keep & (rays.ray == 0)].tolist() == [0, 1, 2]
    assert rays.col[keep & (rays.ray == 1)].tolist() == [0, 1, 2, 3, 4]


# ---- laser updates --------------------------------------------------------------------
def test_a_ray_into_a_wall_frees_the_cells_before_it_and_hits_the_wall_cell():
    grid = OccupancyGrid(0.1)
    grid.integrate_scan(scan([1.0]), Pose2D(0.0, 0.05, 0.05, 0.0))
    row, col = _cell(grid, 0.05, 0.05)
    line = grid.log_odds[row, col : col + 12]
    np.testing.assert_allclose(line[:10], MISS)  # x ∈ [0, 1.0): passed
    assert line[10] == pytest.approx(HIT)  # x ∈ [1.0, 1.1) holds the end point 1.05
    assert line[11] == 0.0
    assert grid.lidar_seen.sum() == 11
    assert grid.occupied().sum() == 1 and grid.free().sum() == 10


@pytest.mark.parametrize("yaw", [0.0, np.pi, np.pi / 2, -np.pi / 2, np.pi / 4])
def test_a_return_on_a_cell_boundary_hits_the_cell_beyond_it(yaw):
    """A wall face lies on a cell boundary: the reading ending there marks the struck cell, not the one before."""
    grid = OccupancyGrid(0.1)
    pose = Pose2D(0.0, 0.05, 0.05, yaw)
    # From the cell centre, 0.45 m to the 5th boundary along an axis; along the diagonal, to the corner 5 cells out.
    distance = 0.45 * (np.sqrt(2.0) if yaw == np.pi / 4 else 1.0)
    grid.integrate_scan(scan([distance]), pose)
    end = np.array([0.05, 0.05]) + (distance + 0.05 * (np.sqrt(2.0) if yaw == np.pi / 4 else 1.0)) * np.array([np.cos(yaw), np.sin(yaw)])
    row, col = _cell(grid, *end)  # the centre of the cell past the boundary
    assert grid.log_odds[row, col] == pytest.approx(HIT)
    assert grid.occupied().sum() == 1


def test_each_cell_changes_once_per_scan_and_a_hit_beats_a_pass():
    grid = OccupancyGrid(0.1)
    # Beam 0 ends at 0.5 m (cell 5); beam 1, almost parallel, passes cell 5 and ends at cell 10.
    grid.integrate_scan(scan([0.5, 1.0], increment=1e-4), Pose2D(0.0, 0.05, 0.05, 0.0))
    row, col = _cell(grid, 0.05, 0.05)
    line = grid.log_odds[row, col : col + 11]
    expected = np.full(11, MISS)
    expected[5] = expected[10] = HIT
    np.testing.assert_allclose(line, expected, rtol=1e-6)


def test_a_scan_into_a_corner_marks_both_walls_and_the_corner_cell():
    # Wall cells x ∈ [1.0, 1.1) and y ∈ [1.0, 1.1) meet in the corner cell around (1.05, 1.05); the
    # robot at (0.05, 0.05) scans 0°..90° by 1°, each beam ending on the walls' centre lines.
    angles = np.deg2rad(np.arange(91.0))
    with np.errstate(divide="ignore"):
        ranges = np.minimum(1.0 / np.cos(angles), 1.0 / np.sin(angles))
    grid = OccupancyGrid(0.1)
    grid.integrate_scan(scan(ranges, increment=np.deg2rad(1.0)), Pose2D(0.0, 0.05, 0.05, 0.0))
    x, y = grid.cell_centres(*np.nonzero(grid.occupied()))
    on_wall = np.isclose(x, 1.05) | np.isclose(y, 1.05)
    assert on_wall.all()  # every hit lies on one of the two walls
    assert (1.05, 1.05) in set(zip(np.round(x, 6).tolist(), np.round(y, 6).tolist()))  # the 45° beam
    fx, fy = grid.cell_centres(*np.nonzero(grid.free()))
    assert (fx < 1.0).all() and (fy < 1.0).all()  # nothing behind the walls is free


def test_scan_with_nan_inf_and_out_of_range_readings_follows_rep_117():
    # Beams at 0°, 60°, ..., 300°: +inf, NaN, -inf, 1.0 m, below range_min, above range_max.
    ranges = [np.inf, np.nan, -np.inf, 1.0, 0.05, 60.0]
    grid = OccupancyGrid(0.1)
    grid.integrate_scan(scan(ranges, increment=np.pi / 3, range_max=2.0), Pose2D(0.0, 0.05, 0.05, 0.0))
    row, col = _cell(grid, 0.05, 0.05)
    # +inf: free space along +x up to range_max (x ∈ [0, 2.1): 21 cells, no hit);
    # 1.0 m at 180°: x ∈ [-1.0, 0.1), 11 cells, the last one hit. Nothing else.
    expected = {(row, c) for c in range(col - 10, col + 21)}
    assert set(zip(*np.nonzero(grid.lidar_seen))) == expected
    assert set(zip(*np.nonzero(grid.occupied()))) == {(row, col - 10)}


def test_no_return_free_range_caps_only_infinite_beams():
    grid = OccupancyGrid(0.1)
    grid.integrate_scan(scan([np.inf, 3.0], increment=np.pi), Pose2D(0.0, 0.05, 0.05, 0.0), no_return_free_m=0.5)
    # +inf along +x: cells 0..5 (0.05 → 0.55); the 3 m beam along -x: 31 cells, one hit.
    assert grid.lidar_seen.sum() == 6 + 31 - 1  # the robot's own cell is shared
    assert grid.occupied().sum() == 1


def test_grid_growth_keeps_every_cells_world_position():
    grid = OccupancyGrid(0.1, block_m=1.0)
    grid.integrate_scan(scan([0.5]), Pose2D(0.0, 0.05, 0.05, 0.0))

    def occupied_centres():
        x, y = grid.cell_centres(*np.nonzero(grid.occupied()))
        return set(zip(np.round(x, 6).tolist(), np.round(y, 6).tolist()))

    before = occupied_centres()
    assert before == {(0.55, 0.05)}
    grid.integrate_scan(scan([0.3]), Pose2D(0.0, -7.0, -3.0, 0.0))  # far to the lower left
    assert grid.origin[0] <= -7.0 and grid.origin[1] <= -3.0
    assert occupied_centres() == {(0.55, 0.05), (-6.65, -2.95)}


# ---- camera coverage ----------------------------------------------------------------
def _open_grid() -> OccupancyGrid:
    grid = OccupancyGrid(0.1)
    grid.ensure_contains(-3, -3, 3, 3)
    return grid


def _cell(grid: OccupancyGrid, x: float, y: float) -> tuple[int, int]:
    u, v = grid.world_to_cell_units(x, y)
    return int(np.floor(v)), int(np.floor(u))


def test_frustum_edges_and_range():
    grid = _open_grid()
    pose = Pose2D(0.0, 0.05, 0.05, 0.0)
    grid.integrate_camera_frustum(pose, np.deg2rad(90), 2.0)
    seen = grid.camera_seen

    def at(angle_deg, distance):
        a = np.deg2rad(angle_deg)
        return seen[_cell(grid, 0.05 + distance * np.cos(a), 0.05 + distance * np.sin(a))]

    assert at(0, 1.0) and at(40, 1.5) and at(-40, 1.5)  # inside
    assert not at(55, 1.5) and not at(-55, 1.5)  # outside the ±45° field of view
    assert not at(180, 1.0)  # behind
    assert at(0, 1.95) and not at(0, 2.3)  # range


def test_frustum_stops_at_the_first_occupied_cell_which_is_seen():
    grid = _open_grid()
    wall_col = _cell(grid, 1.05, 0.0)[1]
    grid.log_odds[:, wall_col] = 3.0  # a wall across x ∈ [1.0, 1.1)
    grid.integrate_camera_frustum(Pose2D(0.0, 0.05, 0.05, 0.0), np.deg2rad(90), 3.0)
    row = _cell(grid, 0.05, 0.05)[0]
    assert grid.camera_seen[row, wall_col]
    assert grid.camera_seen[row, wall_col - 1]
    assert not grid.camera_seen[:, wall_col + 1 :].any()


def test_camera_coverage_from_the_scan_front_sector():
    grid = OccupancyGrid(0.1)
    # Beams at -90°, 0°, +90°; a 90° camera only sees along the 0° beam, up to 0.6 m.
    grid.integrate_scan(
        scan([1.0, 1.0, 1.0], angle_min=-np.pi / 2, increment=np.pi / 2),
        Pose2D(0.0, 0.05, 0.05, 0.0),
        camera_fov_rad=np.deg2rad(90),
        camera_range_m=0.65,
    )
    rows, cols = np.nonzero(grid.camera_seen)
    xs, ys = grid.cell_centres(rows, cols)
    np.testing.assert_allclose(ys, 0.05)
    np.testing.assert_allclose(np.sort(xs), 0.05 + 0.1 * np.arange(7))  # centres within 0.65 m


# ---- frontiers and candidates -----------------------------------------------------
def test_frontier_cells_are_free_cells_touching_unknown():
    free = np.zeros((5, 6), dtype=bool)
    unknown = np.zeros((5, 6), dtype=bool)
    free[1:4, 1:4] = True
    unknown[:, 5] = True  # unknown column on the right
    free[1:4, 4] = True  # free column next to it: the frontier
    frontier = frontier_mask(free, unknown)
    assert set(zip(*np.nonzero(frontier))) == {(1, 4), (2, 4), (3, 4)}


def test_frontier_pieces_cut_a_long_frontier_and_drop_small_clusters():
    frontier = np.zeros((10, 120), dtype=bool)
    frontier[2, 0:100] = True  # 100 cells: cut into 3 pieces of 33, 33, 34
    frontier[8, 110:113] = True  # 3 cells: noise, dropped
    pieces = frontier_pieces(frontier, min_cells=5, max_piece_cells=40)
    assert pieces.size.tolist() == [33, 33, 34]
    assert pieces.row.tolist() == [2, 2, 2]
    assert pieces.col.tolist() == [16, 49, 82]  # nearest each piece's centroid (16, 49, 82.5)


def test_candidates_in_the_robot_frame():
    # A walled room x ∈ [-1, 2.1), y ∈ [-1, 1.1) whose right side opens onto unknown space.
    grid = _open_grid()
    box_rows = slice(_cell(grid, 0, -1.0)[0], _cell(grid, 0, 1.05)[0] + 1)  # 21 rows
    box_cols = slice(_cell(grid, -0.95, 0)[1], _cell(grid, 2.05, 0)[1] + 1)  # 31 columns
    wall_rows = (box_rows.start - 1, box_rows.stop)
    wall_cols = slice(box_cols.start - 1, box_cols.stop)
    grid.log_odds[box_rows, box_cols] = -2.0
    grid.lidar_seen[box_rows, box_cols] = True
    for wall_row in wall_rows:
        grid.log_odds[wall_row, wall_cols] = 3.0
        grid.lidar_seen[wall_row, wall_cols] = True
    grid.log_odds[box_rows, box_cols.start - 1] = 3.0
    grid.lidar_seen[box_rows, box_cols.start - 1] = True
    pose = Pose2D(0.0, 0.05, 0.05, np.pi / 2)  # facing +y: the opening is to the robot's right
    candidates, mask = candidate_viewpoints(grid, pose, CandidateOptions(num_candidates=4, max_piece_cells=1000))
    assert mask.tolist() == [True, False, False, False]
    x, y, distance, bearing, size, unseen, current_goal = candidates[0].tolist()
    assert current_goal == 0.0  # the map knows no goal
    # The frontier is the room's right column (21 cells); its middle cell is at (2.05, 0.05).
    assert (x, y) == (pytest.approx(0.0, abs=1e-5), pytest.approx(-2.0, abs=1e-5))
    assert distance == pytest.approx(2.0, abs=1e-5)
    assert bearing == pytest.approx(-np.pi / 2, abs=1e-5)
    assert size == 21
    # Known, camera-unseen cells within ±20 cells of it: columns x = 0.05..2.05 (21),
    # rows of the room and its two walls (23).
    assert unseen == 21 * 23
    assert not candidates[1:].any()
    # A filter (a planner's blacklist) drops the viewpoint it rules out before the K are chosen, and only that.
    _, none_left = candidate_viewpoints(grid, pose, CandidateOptions(num_candidates=4, max_piece_cells=1000),
                                        keep=lambda wx, wy: np.hypot(wx - 2.05, wy - 0.05) > 0.5)
    assert not none_left.any()
    same, same_mask = candidate_viewpoints(grid, pose, CandidateOptions(num_candidates=4, max_piece_cells=1000),
                                           keep=lambda wx, wy: np.hypot(wx - 5.0, wy) > 0.5)
    np.testing.assert_array_equal(same, candidates)
    np.testing.assert_array_equal(same_mask, mask)


def test_a_pinned_viewpoint_is_offered_first_even_when_the_k_largest_leave_it_out():
    # Known free 20 × 20 m with three unknown square holes of different sizes: three frontier pieces.
    grid = OccupancyGrid(0.1)
    grid.ensure_contains(-10.0, -10.0, 10.0, 10.0)
    grid.log_odds[:] = -2.0
    grid.lidar_seen[:] = True
    holes = {(60, 60): 10, (140, 60): 6, (60, 140): 3}  # (row, col) of a corner: side in cells
    for (r, c), side in holes.items():
        grid.log_odds[r : r + side, c : c + side] = 0.0
        grid.lidar_seen[r : r + side, c : c + side] = False
    pose = Pose2D(0.0, 0.0, 0.0, 0.0)
    options = CandidateOptions(num_candidates=2, min_frontier_cells=3, max_piece_cells=1000)
    candidates, mask = candidate_viewpoints(grid, pose, options)
    sizes = candidates[mask, 4].tolist()
    assert sorted(sizes, reverse=True) == sizes and len(sizes) == 2  # the two largest: the smallest hole is left out
    smallest_xy = np.array(grid.cell_centres(61, 141))
    near_smallest = lambda x, y: np.hypot(x - smallest_xy[0], y - smallest_xy[1]) < 1.0
    pinned, pinned_mask = candidate_viewpoints(grid, pose, options, first=near_smallest)
    assert pinned_mask.tolist() == [True, True]
    x, y = pinned[0, 0], pinned[0, 1]  # robot frame = world frame here
    assert near_smallest(np.array([x]), np.array([y]))[0] and pinned[0, 4] < sizes[-1]
    np.testing.assert_array_equal(pinned[1], candidates[0])  # then the largest, as before


# ---- the state image ----------------------------------------------------------------
def test_map_image_is_robot_centred_with_heading_up():
    grid = _open_grid()
    grid.ensure_contains(-8, -8, 8, 8)
    # One occupied cell 5.15 m ahead of a robot facing +y, 0.15 m to its left (world -x).
    pose = Pose2D(0.0, 0.05, 0.05, np.pi / 2)
    r, c = _cell(grid, 0.05 - 0.15, 0.05 + 5.15)
    grid.log_odds[r, c] = 3.0
    grid.lidar_seen[r, c] = True
    image = map_image(grid, pose, size=64, extent_m=20.0)
    assert image.shape == (3, 64, 64) and image.dtype == np.uint8
    occupied = np.all(image.transpose(1, 2, 0) == MAP_COLOURS["occupied"], axis=-1)
    # Row r covers 10 - (r+1)·0.3125 .. 10 - r·0.3125 m ahead: 5.1..5.2 → row 15; left 0.1..0.2 → column 31.
    assert set(zip(*np.nonzero(occupied))) == {(15, 31)}
    assert np.all(image[:, ~occupied] == 0)  # everything else unknown (black)


def test_mapper_observation_keys_coverage_and_objects():
    mapper = ExplorationMapper(MappingOptions(camera_range_m=0.65))
    pose = Pose2D(0.0, 0.05, 0.05, 0.0)
    mapper.observe_scan(scan([1.0, 1.0, 1.0], angle_min=-np.pi / 2, increment=np.pi / 2), pose)
    mapper.observe_detections(Detections(0.0, (Detection(3), Detection(5))))
    mapper.observe_detections(Detections(0.5, (Detection(3),)))
    observation = mapper.observation(pose)
    assert set(observation) == {keys.POSE, keys.COVERAGE, keys.MAP_IMAGE, keys.CANDIDATES, keys.CANDIDATE_MASK}
    # Three 1 m beams share the robot's cell: 3·11 − 2 LiDAR cells; the camera saw 7 along the 0° beam.
    np.testing.assert_array_equal(observation[keys.COVERAGE], [7, 31, 2])
    assert observation[keys.CANDIDATES].shape == (8, keys.NUM_CANDIDATE_FEATURES)


def test_pointcloud_to_scan_keeps_the_nearest_point_per_azimuth_bin():
    points = np.array([[2.0, 0.0, 0.3], [1.0, 0.0, 0.0], [0.0, 3.0, 0.5], [0.05, 0.0, 0.0]], dtype=np.float32)
    result = pointcloud_to_scan(PointCloud(1.0, points), beams=4, range_min=0.1, range_max=30.0)
    # Bins of 90° from -180°: [-180,-90), [-90,0), [0,90), [90,180). 0° lands in bin 2, 90° in bin 3;
    # bins 0 and 1 hold no point: no beam there (NaN), not "no return" (+inf).
    np.testing.assert_array_equal(result.ranges, np.array([np.nan, np.nan, 1.0, 3.0], np.float32))
    assert result.angles.tolist() == pytest.approx([-3 * np.pi / 4, -np.pi / 4, np.pi / 4, 3 * np.pi / 4])


def test_traverse_steps_to_a_4_neighbour_and_crosses_a_corner_by_its_column_first():
    rng = np.random.default_rng(1)
    u0, v0, u1, v1 = (np.round(rng.uniform(-30, 30, 200) * 2) / 2 for _ in range(4))  # many exact corners
    cells = traverse(u0, v0, u1, v1)
    same_ray = cells.ray[1:] == cells.ray[:-1]
    steps = np.abs(np.diff(cells.row)) + np.abs(np.diff(cells.col))
    assert (steps[same_ray] == 1).all()
    # Through the corner (3, 3) between cells (2, 3) and (3, 2): the cell across the column line comes first.
    assert cells_of(traverse(np.array([2.5]), np.array([2.5]), np.array([3.5]), np.array([3.5]))) == [(2, 2), (2, 3), (3, 3)]
    assert cells_of(traverse(np.array([3.5]), np.array([3.5]), np.array([2.5]), np.array([2.5]))) == [(3, 3), (3, 2), (2, 2)]
