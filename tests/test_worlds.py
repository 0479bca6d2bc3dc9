"""Worlds: geometry helpers, floor-plan files (ROS map_server semantics), real maps, procedural worlds."""

from __future__ import annotations

import warnings

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from opere_rl import keys
from opere_rl.envs import GENERATORS, ExplorationEnv, TargetPolicy, World, make_world
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.errors import OpereError
from tests.images import png_declaring

EIGHT = np.ones((3, 3), dtype=bool)


def exact_clearance(world: World, x: float, y: float) -> float:
    """Brute force: distance from (x, y) to the nearest non-free cell's square (the grid's outside included)."""
    padded = np.pad(world.free, 1)
    rows, cols = np.nonzero(~padded)
    res = world.resolution
    x0, y0 = world.origin[0] + (cols - 1) * res, world.origin[1] + (rows - 1) * res
    dx = np.maximum(np.maximum(x0 - x, x - (x0 + res)), 0.0)
    dy = np.maximum(np.maximum(y0 - y, y - (y0 + res)), 0.0)
    return float(np.hypot(dx, dy).min())


def write_pgm(path: Path, image_top_first: np.ndarray, *, maxval: int = 255, plain: bool = False) -> Path:
    """A PGM written by hand (header with a comment), image row 0 at the top."""
    height, width = image_top_first.shape
    header = f"{'P2' if plain else 'P5'}\n# written by the test\n{width} {height}\n{maxval}\n".encode()
    if plain:
        body = "\n".join(" ".join(str(v) for v in row) for row in image_top_first).encode()
    else:
        body = image_top_first.astype(">u2" if maxval > 255 else np.uint8).tobytes()
    path.write_bytes(header + body)
    return path


# Image rows top first. ROS map_server defaults on p = (255 - v)/255: 0 and 80 → wall
# (p = 1, 0.686 > 0.65); 254, 255, 206 → free (p = 0.0039, 0, 0.1922 < 0.196); 205 and 100
# → neither (p = 0.19608, 0.608).
IMAGE = np.array([[0, 254, 255, 205], [254, 254, 100, 80], [255, 0, 206, 254]])
F, O, U = "F", "O", "U"
# Expected classes with rows flipped (world row 0 = bottom image row).
EXPECTED = [[F, O, F, F], [F, F, U, O], [O, F, F, U]]
# With negate, p = v/255: 0 free; 254, 255, 205, 206 walls; 100 (0.39), 80 (0.31) neither.
EXPECTED_NEGATED = [[O, F, O, O], [O, O, U, U], [F, O, O, O]]


def classes(world: World) -> list[list[str]]:
    grid = np.where(world.occupied, O, np.where(world.free, F, U))
    return grid.tolist()


# ---- from_array and geometry --------------------------------------------------------
def test_from_array_geometry_matches_hand_computed_cells():
    occupied = np.zeros((4, 6), dtype=bool)
    occupied[0, :] = True
    world = World.from_array(occupied, 0.5, origin=(-1.0, 2.0), name="tiny")
    assert world.shape == (4, 6) and world.size_m == (3.0, 2.0)
    assert np.array_equal(world.free, ~occupied)
    # x = 0.3 is 1.3 m from the origin → col 2; y = 3.1 is 1.1 m up → row 2.
    row, col = world.cell_of(np.array([0.3, -1.0, -1.01]), np.array([3.1, 2.0, 2.0]))
    assert row.tolist() == [2, 0, 0] and col.tolist() == [2, 0, -1]
    x, y = world.centre_of(np.array([2]), np.array([2]))
    assert (x[0], y[0]) == (0.25, 3.25)
    assert world.is_free(np.array([0.3, 0.3, -5.0, 0.3]), np.array([3.1, 2.1, 3.0, 9.0])).tolist() == [True, False, False, False]
    rows, cols = world.free_cells()
    assert len(rows) == 18 and (rows > 0).all()


def test_world_rejects_bad_masks_and_is_read_only():
    with pytest.raises(OpereError, match="both free and occupied"):
        World(np.ones((2, 2), bool), np.ones((2, 2), bool), 0.1)
    with pytest.raises(OpereError, match="2D shape"):
        World(np.ones((2, 2), bool), np.zeros((3, 2), bool), 0.1)
    with pytest.raises(OpereError, match="resolution"):
        World.from_array(np.zeros((2, 2), bool), 0.0)
    world = World.from_array(np.zeros((2, 2), bool), 0.1)
    with pytest.raises(ValueError):
        world.free[0, 0] = False


def test_clearance_is_a_tight_lower_bound_on_the_exact_distance():
    world = make_world("cave", seed=2)
    rng = np.random.default_rng(0)
    rows, cols = world.free_cells()
    for k in rng.choice(len(rows), 40, replace=False):
        x, y = world.centre_of(rows[k], cols[k])
        exact = exact_clearance(world, x, y)
        assert exact - 0.21 * world.resolution <= world.clearance[rows[k], cols[k]] <= exact + 1e-12
    assert (world.clearance[~world.free] == 0).all()


def two_rooms(door_m: float) -> World:
    """Two 3 m × 3 m rooms at 0.1 m (x 0.1–3.1 and 3.3–6.3) joined by a door of ``door_m`` in the 0.2 m wall."""
    free = np.zeros((32, 65), dtype=bool)
    free[1:31, 1:31] = free[1:31, 33:63] = True
    door = int(round(door_m / 0.1))
    free[15 : 15 + door, 31:33] = True
    return World(~free, free, 0.1, name="two rooms")


def test_reachable_from_follows_doors_and_the_robot_radius():
    world = two_rooms(0.5)
    assert world.reachable_from(1.0, 1.0).sum() == world.free.sum()
    # A 0.5 m door passes a robot of radius 0.2 m but not one of 0.3 m.
    narrow = world.reachable_from(1.0, 1.0, radius_m=0.2)
    assert narrow[:, 40:].any()
    blocked = world.reachable_from(1.0, 1.0, radius_m=0.3)
    assert blocked[:, :31].any() and not blocked[:, 33:].any()
    assert not world.reachable_from(3.2, 1.0).any()  # a wall cell
    assert not world.reachable_from(50.0, 1.0).any()  # outside the grid


def test_random_free_pose_keeps_its_clearance_and_follows_the_rng():
    world = two_rooms(1.0)
    poses = [world.random_free_pose(np.random.default_rng(s), 0.4) for s in range(20)]
    for pose in poses:
        assert world.is_free(pose.x, pose.y) and exact_clearance(world, pose.x, pose.y) >= 0.4
        assert -np.pi <= pose.yaw < np.pi
    again = world.random_free_pose(np.random.default_rng(3), 0.4)
    assert (again.x, again.y, again.yaw) == (poses[3].x, poses[3].y, poses[3].yaw)
    with pytest.raises(OpereError, match="clearance"):
        world.random_free_pose(np.random.default_rng(0), 2.0)


def test_random_start_pose_lies_in_the_largest_region_and_keeps_a_first_draw_there():
    """A 6 m × 3 m hall beside a sealed 3 m × 3 m closet (a third of the free space): every start lies in the
    hall; a seed whose plain uniform draw is already there gets that very pose; the others are drawn again."""
    free = np.zeros((32, 97), dtype=bool)
    free[1:31, 1:61] = free[1:31, 63:93] = True  # no door: the closet is its own region
    world = World(~free, free, 0.1, name="hall and closet")
    moved = 0
    for seed in range(60):
        start = world.random_start_pose(np.random.default_rng(seed), 0.3)
        assert 0.1 < start.x < 6.1 and exact_clearance(world, start.x, start.y) >= 0.3
        plain = world.random_free_pose(np.random.default_rng(seed), 0.3)
        if plain.x < 6.1:
            assert (start.x, start.y, start.yaw) == (plain.x, plain.y, plain.yaw)
        else:
            moved += 1
    assert 5 <= moved <= 40  # about a third of the plain draws land in the closet


def test_a_real_plans_start_shut_in_a_closet_is_drawn_again_in_the_building(shared_data):
    """KTH plan 50052748 under world seed 50024 (a start value_signal's leave-plans-out run drew): the plain
    uniform draw lies in a small closed region whose every cell the first scan sees, so the first observation
    has no candidate and no policy can act (an episode from it is one clear error); the start the
    environment draws has candidates."""
    plan = World.from_file(shared_data / "floorplans" / "kth" / "50052748" / "occ_map.npy")
    shut = plan.random_free_pose(np.random.default_rng(50024), 0.3)
    closet = World(plan.occupied, plan.free, plan.resolution, plan.origin, plan.name, start=shut)
    shut_in = ExplorationEnv(closet, camera_size=32, map_size=32)
    observation, _ = shut_in.reset(seed=0)
    assert not observation[keys.CANDIDATE_MASK].any()
    with pytest.raises(OpereError, match="occ_map: nothing to explore from the start"):  # not a policy's traceback
        run_episode(shut_in, candidate_policy(TargetPolicy()), seed=0)
    assert plan.reachable_from(shut.x, shut.y, 0.3).sum() < 0.01 * plan.navigable(0.3).sum()
    observation, _ = ExplorationEnv(plan, world_seed=50024, camera_size=32, map_size=32).reset(seed=0)
    assert observation[keys.CANDIDATE_MASK].any()
    x, y = observation[keys.POSE][:2]
    assert plan.reachable_from(x, y, 0.3).sum() > 0.5 * plan.navigable(0.3).sum()


# ---- files -----------------------------------------------------------------------------
def test_pgm_with_ros_yaml_flips_rows_and_applies_thresholds_and_origin(tmp_path):
    write_pgm(tmp_path / "map.pgm", IMAGE)
    (tmp_path / "map.yaml").write_text(
        "image: map.pgm\nresolution: 0.05\norigin: [-1.5, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    for path in (tmp_path / "map.pgm", tmp_path / "map.yaml"):
        world = World.from_file(path)
        assert classes(world) == EXPECTED
        assert world.resolution == 0.05 and world.origin == (-1.5, 2.0) and world.name == "map"
    x, y = world.centre_of(0, 0)
    assert (x, y) == pytest.approx((-1.475, 2.025))
    row, col = world.cell_of(-1.5 + 0.05 * 3 + 0.01, 2.0 + 0.05 * 2 + 0.01)
    assert (row, col) == (2, 3) and world.free[row, col] == (EXPECTED[2][3] == F)


def test_negate_from_yaml_and_explicit_arguments_override_it(tmp_path):
    write_pgm(tmp_path / "map.pgm", IMAGE)
    (tmp_path / "map.yaml").write_text("image: map.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 1\n")
    assert classes(World.from_file(tmp_path / "map.pgm")) == EXPECTED_NEGATED
    assert classes(World.from_file(tmp_path / "map.pgm", negate=False)) == EXPECTED
    # Thresholds: occupied above 0.6 turns 100 (p = 0.608) into a wall; free below 0.1 drops 206 (0.192).
    strict = World.from_file(tmp_path / "map.pgm", negate=False, occupied_thresh=0.6, free_thresh=0.1)
    assert strict.occupied[1, 2] and not strict.free[0, 2] and not strict.occupied[0, 2]
    assert World.from_file(tmp_path / "map.pgm", resolution=0.2).resolution == 0.2


def test_plain_and_16_bit_pgm_and_png_read_like_the_binary_pgm(tmp_path):
    binary = World.from_file(write_pgm(tmp_path / "a.pgm", IMAGE), resolution=0.1)
    plain = World.from_file(write_pgm(tmp_path / "b.pgm", IMAGE, plain=True), resolution=0.1)
    deep = World.from_file(write_pgm(tmp_path / "c.pgm", IMAGE * 1000 // 255, maxval=1000), resolution=0.1)
    Image.fromarray(IMAGE.astype(np.uint8)).save(tmp_path / "d.png")
    png = World.from_file(tmp_path / "d.png", resolution=0.1)
    for world in (binary, plain, png):
        assert classes(world) == EXPECTED
    # 205·1000//255 = 803 → 204.8 on the 0..255 scale: p = 0.1969, still neither.
    assert classes(deep) == EXPECTED


def test_colour_png_uses_the_mean_of_rgb(tmp_path):
    # Means: red 85 (p = 0.667, wall), yellow 170 (p = 0.333, neither), light grey 250 (free).
    rgb = np.array([[[255, 0, 0], [255, 255, 0], [250, 250, 250]]], dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "colour.png")
    assert classes(World.from_file(tmp_path / "colour.png", resolution=0.1)) == [[O, U, F]]


def test_npy_floor_plan_is_kth_format(tmp_path):
    grid = np.array([[0, 254, 7], [254, 254, 0]], dtype=np.uint8)
    np.save(tmp_path / "occ_map.npy", grid)
    world = World.from_file(tmp_path / "occ_map.npy")
    assert classes(world) == [[O, F, U], [F, F, O]]  # rows as stored
    assert world.resolution == 0.1 and world.origin == (0.0, 0.0)


@pytest.mark.parametrize(
    "content, suffix, message",
    [
        (None, ".pgm", "no such map file"),
        (b"P5\n4 3\n255\n\x00\x00", ".pgm", "truncated"),
        (b"P6\n1 1\n255\n\x00\x00\x00", ".pgm", "not a PGM"),
        (b"P5\n4", ".pgm", "header is incomplete"),
        (b"not an image", ".png", "unreadable map image"),
        (b"P5\n1 1\n255\n\x00", ".pgm", "no resolution known"),
        (b"\x93NUMPY garbage", ".npy", "unreadable .npy"),
    ],
)
def test_bad_files_raise_opere_error_naming_the_file(tmp_path, content, suffix, message):
    path = tmp_path / f"map{suffix}"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(OpereError, match=message) as error:
        World.from_file(path)
    assert str(path) in str(error.value)


@pytest.mark.parametrize(
    "yaml_text, message",
    [
        ("resolution: 0.1\n", "no 'image' field"),
        ("image: missing.pgm\nresolution: 0.1\n", "no such map image"),
        ("image: map.pgm\nresolution: 0.1\norigin: [0, 0, 0.5]\n", "rotated"),
        ("image: map.pgm\nresolution: 0.1\nmode: raw\n", "mode"),
        ("image: map.pgm\nresolution: 0.1\nfree_thresh: 0.9\n", "thresholds"),
        ("image: [unclosed\n", "unreadable map YAML"),
        ("image: map.pgm\nresolution: fine\n", "resolution must be a number"),
        ("image: map.pgm\nresolution: -0.05\n", "resolution must be a positive number of metres per cell, got -0.05"),
        ("image: map.pgm\nresolution: 0\n", "resolution must be a positive number"),
        ("image: map.pgm\nresolution: .inf\n", "resolution must be a positive number"),
        ("image: map.pgm\nresolution: .nan\n", "resolution must be a positive number"),
        ("image: map.pgm\nresolution: 0.1\norigin: [.nan, 0, 0]\n", "origin must be finite"),
        ("image: /etc/hostname\nresolution: 0.1\n", "names an absolute image path /etc/hostname"),
        ("image: elsewhere/missing.pgm\nresolution: 0.1\n", "no such map image elsewhere/missing.pgm beside the YAML"),
    ],
)
def test_bad_yaml_raises_opere_error(tmp_path, yaml_text, message):
    write_pgm(tmp_path / "map.pgm", IMAGE)
    (tmp_path / "map.yaml").write_text(yaml_text)
    with pytest.raises(OpereError, match=message) as caught:
        World.from_file(tmp_path / "map.yaml")
    assert str(caught.value).startswith(str(tmp_path))  # names the YAML (or the image it names)


@pytest.mark.parametrize(
    "suffix, content, message",
    [
        (".pgm", b"P5\n1000000 1000000\n255\n" + bytes(1000), "map of 1000000×1000000 cells, over the 64000000-cell limit"),
        (".pgm", b"P2\n1000000 1000000\n255\n0 0 0\n", "map of 1000000×1000000 cells, over the 64000000-cell limit"),
        (".png", png_declaring(1_000_000, 1_000_000, "L"), "map image over the 64000000-cell limit"),
        (".png", png_declaring(9000, 9000, "L"), "map of 9000×9000 cells, over the 64000000-cell limit"),  # Pillow only warns
    ],
)
def test_floor_plans_declaring_huge_sizes_are_refused_before_reading(tmp_path, suffix, content, message):
    path = tmp_path / f"huge{suffix}"
    path.write_bytes(content)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no DecompressionBombWarning either
        with pytest.raises(OpereError, match=message) as caught:
            World.from_file(path, resolution=0.05)
    assert str(path) in str(caught.value)


# ---- real floor plans -------------------------------------------------------------------
def test_kth_floor_plans_load_with_their_shapes(shared_data):
    plans = sorted((shared_data / "floorplans" / "kth").glob("*/occ_map.npy"))
    assert len(plans) == 8
    for path in plans:
        raw = np.load(path)
        world = make_world(path)
        assert world.shape == raw.shape and world.resolution == 0.1
        assert world.free.sum() == (raw == 254).sum() > 0 and world.occupied.sum() == (raw == 0).sum()
        labels, _ = ndimage.label(world.free, structure=EIGHT)
        largest = np.bincount(labels.ravel())[1:].max()
        assert largest >= 0.8 * world.free.sum()  # one building dominates; small closets aside


def test_willow_slam_map_reads_with_unknown_kept_outside(shared_data):
    path = shared_data / "floorplans" / "willow" / "willow-full.pgm"
    raw = _raw_pgm(path)
    assert raw.shape == (587, 540)  # 540 wide, 587 high
    # README: 255 free, 206 unknown, values under 128 walls. p(127) = 0.502 > 0.5;
    # p(206) = 0.192 is not < 0.19; p(207) = 0.188 is.
    world = World.from_file(path, resolution=0.0435, occupied_thresh=0.5, free_thresh=0.19)
    assert world.shape == (587, 540)
    assert world.occupied.sum() == (raw < 128).sum() and world.free.sum() == (raw >= 207).sum() > 0
    assert np.array_equal(world.occupied, np.flipud(raw < 128))
    labels, _ = ndimage.label(world.free, structure=EIGHT)
    sizes = np.bincount(labels.ravel())[1:]
    assert sizes.max() >= 0.9 * world.free.sum()
    start = world.centre_of(*np.unravel_index(np.argmax(world.clearance), world.shape))
    assert world.reachable_from(*start).sum() == sizes.max()
    # map_server's default free threshold (0.196) takes the unknown grey 206 for free.
    default = World.from_file(path, resolution=0.0435)
    assert default.free.sum() == ((255 - raw) / 255 < 0.196).sum()
    assert default.free[np.flipud(raw == 206)].all() and not world.free[np.flipud(raw == 206)].any()


def _raw_pgm(path: Path) -> np.ndarray:
    """The Willow PGM's pixels by plain byte arithmetic (its header has one comment line)."""
    data = path.read_bytes()
    return np.frombuffer(data[-540 * 587 :], dtype=np.uint8).reshape(587, 540)


# ---- procedural worlds ------------------------------------------------------------------
@pytest.fixture(scope="module", params=sorted(GENERATORS))
def generated(request) -> tuple[str, World]:
    return request.param, make_world(request.param, seed=0)


def test_procedural_world_is_deterministic_by_seed(generated):
    name, world = generated
    again = make_world(name, seed=0)
    assert np.array_equal(world.occupied, again.occupied) and np.array_equal(world.free, again.free)
    assert (world.start.x, world.start.y, world.start.yaw) == (again.start.x, again.start.y, again.start.yaw)
    other = make_world(name, seed=1)
    assert other.shape != world.shape or not np.array_equal(other.free, world.free)


def test_procedural_world_is_one_bordered_component_of_exploration_size(generated):
    name, world = generated
    _, count = ndimage.label(world.free, structure=EIGHT)
    assert count == 1
    assert np.array_equal(world.occupied, ~world.free)
    for edge in (world.occupied[0], world.occupied[-1], world.occupied[:, 0], world.occupied[:, -1]):
        assert edge.all()
    width, height = world.size_m
    assert 40 <= width <= 80 and 40 <= height <= 80 and world.resolution == 0.1
    assert world.free.mean() > 0.2
    # A robot of 0.2 m radius reaches nearly all the free space it fits in from the start.
    reach = world.reachable_from(world.start.x, world.start.y, radius_m=0.2).sum()
    assert reach >= 0.95 * world.navigable(0.2).sum()


def test_procedural_start_pose_is_free_with_half_a_metre_clearance(generated):
    _, world = generated
    assert world.is_free(world.start.x, world.start.y)
    assert exact_clearance(world, world.start.x, world.start.y) >= 0.5


def test_procedural_worlds_have_their_character():
    hall = make_world("room")
    assert hall.clearance.max() >= 2.5  # open floor
    mine = make_world("mine")
    labels, count = ndimage.label(mine.occupied, structure=EIGHT)
    border_label = labels[0, 0]
    pillars = [k for k in range(1, count + 1) if k != border_label and (labels == k).sum() * 0.01 >= 10.0]
    assert len(pillars) >= 12  # pillars of ≥ 10 m² standing free
    cave = make_world("cave")
    assert np.median(cave.clearance[cave.free]) < 1.0  # narrow passages
    office = make_world("corridor")
    # Walls cut the floor into many rooms: doors closed (free space opened by 0.5 m), many pieces.
    _, pieces = ndimage.label(ndimage.binary_opening(office.free, structure=np.ones((11, 11))), structure=EIGHT)
    assert pieces >= 20


def test_make_world_dispatches_names_and_paths(tmp_path):
    np.save(tmp_path / "plan.npy", np.full((5, 5), 254, dtype=np.uint8))
    assert make_world(tmp_path / "plan.npy").free.all()
    assert make_world(str(tmp_path / "plan.npy"), resolution=0.5).resolution == 0.5
    assert make_world("mine", seed=4, size_m=(45.0, 50.0)).size_m == (45.0, 50.0)
    with pytest.raises(OpereError, match="not a world name"):
        make_world("volcano")
