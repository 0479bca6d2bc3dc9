"""The states candidate viewpoints lead to, built from the known map (opere_rl.envs.lookahead)."""

from __future__ import annotations

import numpy as np
import pytest

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.lookahead import (
    KnownMapWorld,
    candidate_poses,
    candidate_states,
    env_candidate_states,
    known_map_world,
)
from opere_rl.envs.render import CameraModel, render_camera
from opere_rl.envs.sensors import cast_ranges
from opere_rl.envs.worlds import World
from opere_rl.messages import Pose2D
from opere_rl.mapping.state import ExplorationMapper, MappingOptions, map_image
from tests.test_env import small_world

CAMERA = CameraModel(size=32, range_m=20.0)
ROOM_ORIGIN = (0.3, -1.2)


def room() -> World:
    """A closed 7 × 5 m room (walls 0.2 m) with a 0.6 m pillar, its origin off the map's
    block lattice; no wall face lies on a 2 m colour-block boundary."""
    occupied = np.zeros((50, 70), dtype=bool)
    occupied[:2], occupied[-2:], occupied[:, :2], occupied[:, -2:] = True, True, True, True
    occupied[22:28, 30:36] = True  # the pillar: x 3.3..3.9, y 1.0..1.6
    return World.from_array(occupied, 0.1, origin=ROOM_ORIGIN, name="room")


def mapper_knowing(world: World, known: np.ndarray | None = None, **options) -> ExplorationMapper:
    """A mapper whose map is filled by hand: the world's cells where ``known`` (default
    all), walls occupied and the rest free; every other cell never observed."""
    known = np.ones(world.shape, dtype=bool) if known is None else known
    mapper = ExplorationMapper(MappingOptions(resolution=world.resolution, **options))
    grid = mapper.grid
    x0, y0 = world.origin
    width, height = world.size_m
    grid.ensure_contains(x0, y0, x0 + width - 1e-6, y0 + height - 1e-6)
    rows, cols = np.indices(grid.shape)
    wr, wc = world.cell_of(*grid.cell_centres(rows, cols))
    inside = world.inside(wr, wc)
    seen = np.zeros(grid.shape, dtype=bool)
    seen[inside] = known[wr[inside], wc[inside]]
    wall = np.zeros(grid.shape, dtype=bool)
    wall[inside] = world.occupied[wr[inside], wc[inside]]
    grid.log_odds[seen & wall] = grid.model.clamp_max
    grid.log_odds[seen & ~wall] = grid.model.clamp_min
    grid.lidar_seen[:] = seen
    return mapper


def robot_frame(pose: Pose2D, world_xy: list[tuple[float, float]]) -> np.ndarray:
    """float32 [K, F] candidates at world points (x, y, distance, bearing; other features 0)."""
    candidates = np.zeros((len(world_xy), keys.NUM_CANDIDATE_FEATURES), dtype=np.float32)
    for k, (x, y) in enumerate(world_xy):
        dx, dy = x - pose.x, y - pose.y
        ahead = np.cos(pose.yaw) * dx + np.sin(pose.yaw) * dy
        left = -np.sin(pose.yaw) * dx + np.cos(pose.yaw) * dy
        candidates[k, :4] = ahead, left, np.hypot(ahead, left), np.arctan2(left, ahead)
    return candidates


def pose_of(row: np.ndarray) -> Pose2D:
    return Pose2D(0.0, float(row[0]), float(row[1]), float(row[2]))


def open_background(camera: CameraModel) -> np.ndarray:
    """The render of empty space: no wall within the camera's range anywhere."""
    empty = World.from_array(np.zeros((500, 500), dtype=bool), 0.1, origin=(-25.0, -25.0))
    return render_camera(empty, Pose2D(0.0, 0.0, 0.0, 0.0), camera)


# ---- poses ------------------------------------------------------------------------
def test_candidate_pose_is_the_world_position_facing_the_direction_of_travel():
    pose = Pose2D(0.0, 1.0, 2.0, np.pi / 2)
    candidates = np.zeros((3, keys.NUM_CANDIDATE_FEATURES), dtype=np.float32)
    candidates[0, :4] = 3.0, 0.0, 3.0, 0.0  # 3 m ahead
    candidates[1, :4] = 0.0, 2.0, 2.0, np.pi / 2  # 2 m to the left
    candidates[2, :4] = 0.0, 0.0, 0.0, 0.0  # at the robot
    poses = candidate_poses(pose, candidates)
    # Ahead of a robot facing +y at (1, 2) is (1, 5); its left is -x: (-1, 2), heading π.
    np.testing.assert_allclose(poses[0], [1.0, 5.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(poses[1, :2], [-1.0, 2.0], atol=1e-12)
    assert np.cos(poses[1, 2]) == pytest.approx(-1.0) and abs(poses[1, 2]) == pytest.approx(np.pi)
    np.testing.assert_allclose(poses[2], [1.0, 2.0, np.pi / 2], atol=1e-12)  # keeps the robot's heading
    states = candidate_states(mapper_knowing(room()), pose, candidates, np.ones(3, dtype=bool), camera=None)
    assert states[keys.POSE].dtype == np.float32
    np.testing.assert_allclose(states[keys.POSE], poses, atol=1e-6)


# ---- map images -------------------------------------------------------------------
def test_map_images_are_map_image_at_each_candidate_pose():
    world = room()
    known = np.zeros(world.shape, dtype=bool)
    known[:, :40] = True  # the west part: frontier at x ≈ 4.3
    mapper = mapper_knowing(world, known, map_size=32, map_extent_m=12.0)
    pose = Pose2D(0.0, 1.53, 1.27, 0.4)
    candidates = robot_frame(pose, [(4.2, 0.0), (4.2, 3.0), (1.0, -0.5), (2.5, 2.8)])
    states = candidate_states(mapper, pose, candidates, np.ones(4, dtype=bool), camera=None)
    assert set(states) == {keys.POSE, keys.MAP_IMAGE, keys.COVERAGE}
    assert states[keys.MAP_IMAGE].shape == (4, 3, 32, 32) and states[keys.MAP_IMAGE].dtype == np.uint8
    for k, (x, y) in enumerate([(4.2, 0.0), (4.2, 3.0), (1.0, -0.5), (2.5, 2.8)]):
        yaw = np.arctan2(y - pose.y, x - pose.x)  # the direction of travel, computed by hand
        expected = map_image(mapper.grid, Pose2D(0.0, x, y, yaw), size=32, extent_m=12.0)
        np.testing.assert_array_equal(states[keys.MAP_IMAGE][k], expected)
        assert len(np.unique(expected.reshape(3, -1), axis=1).T) >= 3  # not a blank image
    # Each candidate sees the map from its own pose: the images differ.
    assert not np.array_equal(states[keys.MAP_IMAGE][0], states[keys.MAP_IMAGE][1])


# ---- known-map renders --------------------------------------------------------------
def test_a_fully_known_map_renders_as_the_true_world():
    world = room()
    mapper = mapper_knowing(world)
    assert tuple(mapper.grid.origin) != world.origin  # the map's cells are indexed from elsewhere
    pose = Pose2D(0.0, 1.53, 1.27, 0.3)
    points = [(5.52, 0.23), (5.83, 2.97), (1.04, -0.47), (3.62, 2.91), (2.03, 1.31)]
    states = candidate_states(mapper, pose, robot_frame(pose, points), np.ones(len(points), dtype=bool), camera=CAMERA)
    assert states[keys.PIXELS].shape == (len(points), 3, 32, 32) and states[keys.PIXELS].dtype == np.uint8
    for k, (x, y) in enumerate(points):
        truth = render_camera(world, Pose2D(0.0, x, y, np.arctan2(y - pose.y, x - pose.x)), CAMERA)
        # Same walls, same colours by place: the cast distances agree to rounding.
        np.testing.assert_array_equal(states[keys.PIXELS][k], truth)


def test_wall_colours_follow_world_coordinates_not_grid_indices():
    world = room()
    # The same walls in a bigger array indexed from elsewhere (0.5 m west, 0.3 m south).
    occupied = np.pad(world.occupied, ((3, 4), (5, 6)))
    free = np.pad(world.free, ((3, 4), (5, 6)))
    shifted = World(occupied, free, 0.1, origin=(ROOM_ORIGIN[0] - 0.5, ROOM_ORIGIN[1] - 0.3))
    for pose in (Pose2D(0.0, 1.53, 1.27, 0.3), Pose2D(0.0, 5.0, 3.0, -2.5), Pose2D(0.0, 6.5, -0.5, 2.0)):
        image = render_camera(world, pose, CAMERA)
        assert len(np.unique(image.reshape(3, -1), axis=1).T) > 10
        np.testing.assert_array_equal(render_camera(shifted, pose, CAMERA), image)


def test_unknown_space_renders_as_open_background():
    world = room()
    centre_x = world.centre_of(np.zeros(world.shape[1]), np.arange(world.shape[1]))[0]
    known = np.broadcast_to(centre_x < 3.0, world.shape)  # only the west part, not the pillar
    mapper = mapper_knowing(world, known)
    pose = Pose2D(0.0, 1.53, 1.27, np.pi / 4)  # looking north-east: the north wall's west end, then unknown
    states = candidate_states(mapper, pose, np.zeros((1, keys.NUM_CANDIDATE_FEATURES), np.float32), np.ones(1, bool), camera=CAMERA)
    image, truth, background = states[keys.PIXELS][0], render_camera(world, pose, CAMERA), open_background(CAMERA)
    headings = pose.yaw + CAMERA.column_offsets()
    hit_x = pose.x + cast_ranges(world, pose.x, pose.y, headings, CAMERA.range_m) * np.cos(headings)
    seen, unseen = hit_x < 2.9, hit_x > 3.1  # where the true ray meets a known wall, an unknown one
    assert seen.sum() >= 5 and unseen.sum() >= 5
    np.testing.assert_array_equal(image[:, :, seen], truth[:, :, seen])
    # No wall where the map knows none, and none at the map's edge either (rays leave the grid).
    np.testing.assert_array_equal(image[:, :, unseen], background[:, :, unseen])
    assert not np.array_equal(truth[:, :, unseen], background[:, :, unseen])


def test_known_map_world_casts_like_a_plain_world():
    world = room()
    mapper = mapper_knowing(world)
    points = np.array([[1.53, 1.27], [5.01, 3.02], [6.77, -0.82]])
    known = known_map_world(mapper.grid, points, reach_m=20.0)
    assert isinstance(known, KnownMapWorld) and not (known.occupied & known.free).any()
    plain = World(known.occupied, known.free, known.resolution, known.origin)
    headings = np.linspace(-np.pi, np.pi, 180, endpoint=False) + 0.0123  # none along a grid line
    for x, y in points:
        ranges = cast_ranges(known, x, y, headings, 20.0)
        np.testing.assert_allclose(ranges, cast_ranges(plain, x, y, headings, 20.0), rtol=0, atol=1e-9)
        np.testing.assert_allclose(ranges, cast_ranges(world, x, y, headings, 20.0), rtol=0, atol=1e-9)
    # The world reaches 20 m (and two cells) past every point, on the map's cell lattice.
    assert known.origin[0] <= 1.53 - 20.2 and known.origin[0] + known.size_m[0] >= 6.77 + 20.2
    offset = (np.array(known.origin) - mapper.grid.origin) / 0.1
    np.testing.assert_allclose(offset, np.round(offset), atol=1e-9)


# ---- masked candidates, shapes ------------------------------------------------------
def test_masked_candidates_get_the_current_state_and_coverage_is_repeated():
    world = room()
    known = np.zeros(world.shape, dtype=bool)
    known[:, :45] = True
    mapper = mapper_knowing(world, known, map_size=32)
    pose = Pose2D(0.0, 1.53, 1.27, 0.3)
    candidates = robot_frame(pose, [(4.0, 0.0), (9.0, 9.0), (2.5, 2.8), (0.0, 0.0)])
    mask = np.array([True, False, True, False])
    states = candidate_states(mapper, pose, candidates, mask, camera=CAMERA)
    assert set(states) == {keys.POSE, keys.MAP_IMAGE, keys.COVERAGE, keys.PIXELS}
    shapes = {key: (value.shape, value.dtype) for key, value in states.items()}
    assert shapes == {
        keys.POSE: ((4, 3), np.float32),
        keys.MAP_IMAGE: ((4, 3, 32, 32), np.uint8),
        keys.COVERAGE: ((4, 3), np.float32),
        keys.PIXELS: ((4, 3, 32, 32), np.uint8),
    }
    np.testing.assert_array_equal(states[keys.COVERAGE], np.repeat(mapper.coverage()[None], 4, axis=0))
    here = mapper.observation(pose, candidates=False)
    # The known-map render at the current pose, built independently: unknown cells are free,
    # and free space runs on past the camera's range.
    walls = np.pad(world.occupied & known, 250)
    expected_pixels = render_camera(World(walls, ~walls, 0.1, (ROOM_ORIGIN[0] - 25.0, ROOM_ORIGIN[1] - 25.0)), pose, CAMERA)
    for k in (1, 3):
        np.testing.assert_allclose(states[keys.POSE][k], here[keys.POSE])
        np.testing.assert_array_equal(states[keys.MAP_IMAGE][k], here[keys.MAP_IMAGE])
        np.testing.assert_array_equal(states[keys.PIXELS][k], expected_pixels)
    assert not np.array_equal(states[keys.PIXELS][0], expected_pixels)


def test_all_masked_and_an_empty_map_still_give_well_formed_states():
    mapper = ExplorationMapper(MappingOptions(map_size=16))
    pose = Pose2D(0.0, 0.5, -0.5, 1.0)
    states = candidate_states(mapper, pose, np.zeros((3, keys.NUM_CANDIDATE_FEATURES), np.float32), np.zeros(3, bool), camera=CAMERA)
    assert states[keys.MAP_IMAGE].shape == (3, 3, 16, 16) and not states[keys.MAP_IMAGE].any()  # all unknown
    np.testing.assert_array_equal(states[keys.PIXELS], np.repeat(open_background(CAMERA)[None], 3, axis=0))
    np.testing.assert_allclose(states[keys.POSE], np.repeat([[0.5, -0.5, 1.0]], 3, axis=0), atol=1e-6)
    with pytest.raises(ValueError, match="candidates"):
        candidate_states(mapper, pose, np.zeros((3, 6), np.float32), np.zeros(2, bool), camera=None)


# ---- the environment ----------------------------------------------------------------
def _two_rooms_env(world: World) -> ExplorationEnv:
    return ExplorationEnv(world, camera_size=32, map_size=32, num_objects=0)


def test_env_candidate_states_from_the_env_state():
    env = _two_rooms_env(small_world())
    observation, _ = env.reset(seed=0)
    observation, *_ = env.step(int(np.flatnonzero(observation[keys.CANDIDATE_MASK])[0]))
    states = env_candidate_states(env)
    sensors = env._state["sensors"]
    mask = observation[keys.CANDIDATE_MASK]
    assert mask.any()
    direct = candidate_states(sensors.mapper, sensors.pose, observation[keys.CANDIDATES], mask, camera=env.camera)
    assert set(states) == set(direct) == {keys.POSE, keys.MAP_IMAGE, keys.COVERAGE, keys.PIXELS}
    for key in states:
        np.testing.assert_array_equal(states[key], direct[key])
    np.testing.assert_array_equal(states[keys.COVERAGE][0], observation[keys.COVERAGE])
    options = env.trajectory_options.mapping
    for k in np.flatnonzero(mask):
        x, y = observation[keys.CANDIDATES][k, :2].astype(np.float64)
        p = sensors.pose
        wx, wy = p.x + np.cos(p.yaw) * x - np.sin(p.yaw) * y, p.y + np.sin(p.yaw) * x + np.cos(p.yaw) * y
        expected = map_image(sensors.mapper.grid, Pose2D(0.0, wx, wy, p.yaw + np.arctan2(y, x)), size=options.map_size,
                             extent_m=options.map_extent_m)
        np.testing.assert_array_equal(states[keys.MAP_IMAGE][k], expected)
    # A masked row (if any) is the current state's map image.
    for k in np.flatnonzero(~mask):
        np.testing.assert_array_equal(states[keys.MAP_IMAGE][k], observation[keys.MAP_IMAGE])


def test_no_peeking_a_wall_in_unknown_space_changes_nothing():
    plain = small_world()
    occupied = plain.occupied.copy()
    occupied[35:42, 100:110] = True  # a block in the east room's unseen north part: x 10..11, y 3.5..4.2
    walled = World(occupied, plain.free & ~occupied, 0.1, name="two-rooms+block", start=plain.start)
    env_a, env_b = _two_rooms_env(plain), _two_rooms_env(walled)
    observation, _ = env_a.reset(seed=0)
    env_b.reset(seed=0)
    grid_a, grid_b = env_a._state["sensors"].mapper.grid, env_b._state["sensors"].mapper.grid
    assert not grid_a.lidar_seen[35:42, 100:110].any()  # (the grid's origin is the world's: (0, 0))
    np.testing.assert_array_equal(grid_a.log_odds, grid_b.log_odds)  # the block is not seen yet
    states_a = env_candidate_states(env_a)
    states_b = env_candidate_states(env_b)
    for key in states_a:
        np.testing.assert_array_equal(states_a[key], states_b[key])
    states_c = candidate_states(env_a._state["sensors"].mapper, env_a._state["sensors"].pose, observation[keys.CANDIDATES],
                                observation[keys.CANDIDATE_MASK], camera=env_a.camera, appearance=walled)
    np.testing.assert_array_equal(states_c[keys.PIXELS], states_a[keys.PIXELS])
    # ... though the true world's camera would see the block from some candidate.
    truly_differs = [
        not np.array_equal(render_camera(plain, pose_of(p), env_a.camera), render_camera(walled, pose_of(p), env_a.camera))
        for p, valid in zip(states_a[keys.POSE].astype(np.float64), observation[keys.CANDIDATE_MASK]) if valid
    ]
    assert any(truly_differs)
