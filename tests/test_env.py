"""ExplorationEnv: spaces, masking, snapshots, the MCAP round trip, TorchRL."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.policies import FrontierPolicy, NearestFrontierPolicy, TargetPolicy
from opere_rl.envs.render import render_camera
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.envs.sensors import simulate_scan
from opere_rl.envs.sites import site_env
from opere_rl.envs.worlds import World
from opere_rl.io import read_trajectory
from opere_rl.io.mcap import McapSensorWriter


def small_world() -> World:
    """Two 6 × 4 m rooms joined by a 1 m door, walls 0.2 m thick."""
    occupied = np.zeros((44, 124), dtype=bool)
    occupied[:2], occupied[-2:], occupied[:, :2], occupied[:, -2:] = True, True, True, True
    occupied[:, 61:63] = True
    occupied[17:27, 61:63] = False  # the door
    from opere_rl.messages import Pose2D

    world = World.from_array(occupied, 0.1, name="two-rooms")
    return World(world.occupied, world.free, 0.1, name="two-rooms", start=Pose2D(0.0, 2.0, 2.0, 0.0))


@pytest.fixture
def env():
    return ExplorationEnv(small_world(), max_steps=40, num_objects=3, render_mode="rgb_array")


def test_observations_are_in_the_space_and_follow_the_key_contract(env):
    observation, info = env.reset(seed=0)
    assert env.observation_space.contains(observation)
    assert observation[keys.PIXELS].shape == (3, 64, 64) and observation[keys.MAP_IMAGE].shape == (3, 64, 64)
    np.testing.assert_allclose(observation[keys.POSE], [2.0, 2.0, 0.0], atol=1e-6)
    assert observation[keys.CANDIDATE_MASK].any()
    assert 0 < info["lidar_coverage"] < 1 and 0 <= info["camera_coverage"] <= info["lidar_coverage"]
    image = env.render()
    assert image.shape == (44, 124, 3) and image.dtype == np.uint8


def test_a_masked_action_is_a_clear_error(env):
    observation, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="not a valid candidate"):
        env.step(env.action_space.n)  # out of range
    policy = NearestFrontierPolicy()
    while observation[keys.CANDIDATE_MASK].all():  # explore until fewer than K candidates remain
        observation, *_ = env.step(policy(observation))
    masked = int(np.flatnonzero(~observation[keys.CANDIDATE_MASK])[0])
    with pytest.raises(ValueError, match=f"action {masked} is not a valid candidate"):
        env.step(masked)


def test_exploring_gains_coverage_and_ends_when_no_frontier_remains(env):
    observation, _ = env.reset(seed=1)
    policy, total, infos = NearestFrontierPolicy(), 0.0, []
    for _ in range(40):
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        total += reward
        infos.append(info)
        if terminated or truncated:
            break
    assert total > 0 and infos[-1]["lidar_coverage"] > infos[0]["lidar_coverage"]
    assert terminated or truncated
    if terminated:
        assert not observation[keys.CANDIDATE_MASK].any() and infos[-1]["lidar_coverage"] > 0.8


@pytest.mark.parametrize("world", ["corridor", "cave"])
def test_the_known_map_agrees_with_the_true_world_cell_for_cell(world):
    """The simulated LiDAR's returns land on the walls they hit: every cell the map
    believes occupied is a wall of the world, every cell it believes free is free."""
    env = ExplorationEnv(world)
    observation, _ = env.reset(seed=0)
    policy, rng = FrontierPolicy(), np.random.default_rng(0)
    for _ in range(25):
        observation, *_ = env.step(policy(observation, rng))
    grid, truth = env.sensors.mapper.grid, env.world
    assert np.allclose(grid.resolution, truth.resolution)
    for believed, true_layer in ((grid.occupied(), truth.occupied), (grid.free(), truth.free)):
        rows, cols = np.nonzero(believed)
        x, y = grid.cell_centres(rows, cols)
        true_rows = np.floor((y - truth.origin[1]) / truth.resolution).astype(int)
        true_cols = np.floor((x - truth.origin[0]) / truth.resolution).astype(int)
        assert len(rows) > 100
        assert true_layer[true_rows, true_cols].all()


def test_one_cast_for_lidar_and_camera_gives_the_separate_sensors_messages(env):
    observation, _ = env.reset(seed=2)
    policy = FrontierPolicy()
    rng = np.random.default_rng(0)
    for _ in range(6):
        observation, *_ = env.step(policy(observation, rng))
        pose, scan, frame = env.messages[:3]
        alone = simulate_scan(env.world, pose, beams=env.lidar_beams, range_max=env.lidar_range_m)
        np.testing.assert_array_equal(scan.ranges, alone.ranges)
        assert (scan.angle_min, scan.angle_increment, scan.range_min) == (alone.angle_min, alone.angle_increment, alone.range_min)
        image = render_camera(env.world, pose, env.camera, env.objects_xy)
        np.testing.assert_array_equal(frame.image, image.transpose(1, 2, 0))


def test_a_snapshot_replays_identically(env):
    observation, _ = env.reset(seed=2)
    policy = NearestFrontierPolicy()
    for _ in range(3):
        observation, *_ = env.step(policy(observation))
    snapshot = env.get_state()
    first = []
    for _ in range(4):
        observation, reward, *_ = env.step(policy(observation))
        first.append((observation, reward))
    observation = env.set_state(snapshot)
    for expected, expected_reward in first:
        observation, reward, *_ = env.step(policy(observation))
        assert reward == expected_reward
        for key in expected:
            np.testing.assert_array_equal(observation[key], expected[key])


def test_without_images_a_site_mission_has_the_same_dynamics_rewards_and_candidates():
    """What ground-truth rollouts rely on: a mission with ``images`` off, run to its end, is the drawn one less its
    two images, step for step (the same sampled actions, rewards, candidates, coverage and info)."""
    drawn, blind = (site_env("room", 0, camera_size=32, map_size=32) for _ in range(2))
    policy, rngs = TargetPolicy(), (np.random.default_rng(5), np.random.default_rng(5))
    (seen, _), (bare, _) = drawn.reset(seed=11), blind.reset(seed=11)
    blind.images = False
    ended, steps = False, 0
    while not ended:
        drawn_step, blind_step = drawn.step(policy(seen, rngs[0])), blind.step(policy(bare, rngs[1]))
        (seen, *outcome), (bare, *same) = drawn_step, blind_step
        assert outcome == same
        assert set(seen) - set(bare) == {keys.PIXELS, keys.MAP_IMAGE} and set(bare) <= set(seen)
        for key in bare:
            np.testing.assert_array_equal(bare[key], seen[key])
        ended, steps = outcome[1] or outcome[2], steps + 1
    assert steps == drawn.max_steps or not seen[keys.CANDIDATE_MASK].any()
    assert [type(m).__name__ for m in blind.messages] == [type(m).__name__ for m in drawn.messages if type(m).__name__ != "CameraFrame"]


def test_an_episode_read_back_from_mcap_equals_the_env_trajectory(env, tmp_path):
    path = tmp_path / "episode.mcap"
    with McapSensorWriter(path) as writer:
        straight = run_episode(env, candidate_policy(FrontierPolicy()), seed=3, writer=writer)
    read = read_trajectory(path, camera_size=64)
    assert straight.shape == read.shape and straight.shape[0] > 3
    assert set(straight.keys(True, True)) == set(read.keys(True, True))
    for key in straight.keys(True, True):
        assert torch.equal(straight[key], read[key]), key


def test_registered_with_gymnasium_and_runs_under_torchrl_collector():
    import opere_rl.envs  # noqa: F401  (registers the environment)
    from torchrl.collectors import Collector
    from torchrl.envs import GymWrapper

    from opere_rl.envs.policies import as_tensordict_module

    env = gym.make("opere_rl/Exploration-v0", world=small_world(), max_steps=5, num_objects=1)
    torchrl_env = GymWrapper(env.unwrapped, categorical_action_encoding=True)
    policy = as_tensordict_module(FrontierPolicy(), action_key="action", generator=torch.Generator().manual_seed(0))
    collector = Collector(torchrl_env, policy, frames_per_batch=6, total_frames=6, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape[-1] == 6
    chosen = batch["action"].reshape(-1)
    valid = batch[keys.CANDIDATE_MASK].reshape(-1, batch[keys.CANDIDATE_MASK].shape[-1])
    assert valid[torch.arange(len(chosen)), chosen].all()  # the env received the module's valid choices
    assert (batch["next", "reward"] >= 0).all()


def test_explores_a_real_kth_floor_plan(shared_data):
    path = shared_data / "floorplans" / "kth" / "50052749" / "occ_map.npy"
    env = ExplorationEnv(World.from_file(path), max_steps=10, num_objects=2)
    observation, info = env.reset(seed=0)
    start = observation[keys.POSE].copy()
    policy = NearestFrontierPolicy()
    for _ in range(10):
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        if terminated or truncated:
            break
    assert truncated and info["lidar_coverage"] > 0
    assert np.hypot(*(observation[keys.POSE][:2] - start[:2])) > 0.5  # the robot moved through the building


def u_corridor_env() -> ExplorationEnv:
    """A 40 × 8 m hall split by a wall along its length, open only at its far end (x > 38 m): the
    two arms are 3 m apart through the wall and ~75 m apart around it. The map is set to the truth."""
    from opere_rl.messages import Pose2D

    occupied = np.zeros((80, 400), dtype=bool)
    occupied[:2], occupied[-2:], occupied[:, :2], occupied[:, -2:] = True, True, True, True
    occupied[39:41, :380] = True  # the dividing wall, 0.2 m thick, ending 2 m before the far wall
    world = World.from_array(occupied, 0.1, name="u-corridor")
    env = ExplorationEnv(World(world.occupied, world.free, 0.1, name="u-corridor", start=Pose2D(0.0, 2.0, 2.0, 0.0)))
    env.reset(seed=0)
    grid = env.sensors.mapper.grid
    grid.ensure_contains(0.0, 0.0, 40.0, 8.0)
    rows, cols = np.nonzero(np.ones(grid.shape, dtype=bool))
    x, y = grid.cell_centres(rows, cols)
    r, c = np.floor(y / 0.1).astype(int), np.floor(x / 0.1).astype(int)
    inside = (r >= 0) & (r < 80) & (c >= 0) & (c < 400)
    log_odds = np.zeros(grid.shape, dtype=np.float32)
    log_odds[rows[inside], cols[inside]] = np.where(occupied[r[inside], c[inside]], 4.0, -4.0)
    grid.log_odds[:] = log_odds
    return env


def test_the_planner_widens_its_search_only_where_a_wider_box_can_help():
    env = u_corridor_env()
    start, across = np.array([2.0, 2.0]), np.array([2.0, 6.0])  # the other arm, behind the dividing wall
    path, reaches, widen = env._plan(start, across)
    assert not reaches and widen  # the way round leaves the 5 m box: worth the whole map
    path, reaches, _ = env._plan(start, across, margin_m=40.0)
    assert reaches and np.allclose(path[-1], across)
    length = np.hypot(*np.diff(np.vstack([start, path]), axis=0).T).sum()
    assert 70.0 < length < 85.0  # round the end of the wall and back
    in_wall = np.array([2.0, 4.0])  # a goal no box reaches: inside the dividing wall
    _, reaches, widen = env._plan(start, in_wall)
    assert not reaches and not widen


def test_importing_the_package_or_its_keys_does_not_import_gymnasium():
    """Registration is the envs package's job: ``import opere_rl.keys`` (or ``opere_rl``) loads no gymnasium;
    ``import opere_rl.envs`` registers, and gymnasium's ``module:id`` form finds it from a fresh process."""
    code = (
        "import sys; import opere_rl, opere_rl.keys; assert 'gymnasium' not in sys.modules, 'gymnasium imported'; "
        "import gymnasium as gym; assert 'opere_rl/Exploration-v0' not in gym.registry; "
        "env = gym.make('opere_rl.envs:opere_rl/Exploration-v0', world='corridor', max_steps=2); print(type(env.unwrapped).__name__)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "ExplorationEnv"
