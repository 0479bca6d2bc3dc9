"""The goal guards (opere_rl.envs.goals) alone and inside ExplorationEnv: blacklisting, the
current-goal flag, stalls; and the stall the issue measured (nearest-frontier, corridor, seed 3)."""

from __future__ import annotations

import numpy as np

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.goals import (
    ARRIVAL_RADIUS_M,
    BLACKLIST_RADIUS_M,
    GOAL_MATCH_RADIUS_M,
    PROGRESS_TIMEOUT_STEPS,
    STALL_STEPS,
    VISITED_RADIUS_M,
    GoalGuard,
)
from opere_rl.envs.policies import FrontierPolicy, NearestFrontierPolicy

CURRENT_GOAL = keys.CANDIDATE_FEATURES.index("current_goal")
FAR = np.array([[100.0, 100.0]])  # an offered candidate nowhere near anything


def pursue(guard: GoalGuard, goal, positions, remaining, cells) -> None:
    """Choose ``goal`` every cycle and report each cycle's position, path left and LiDAR cells."""
    for position, left, seen in zip(positions, remaining, cells):
        guard.choose(np.array(goal), FAR)
        guard.moved(np.array(position), left, seen, cannot_get_nearer=False)


def test_a_goal_is_blacklisted_after_the_progress_timeout_and_not_one_cycle_before():
    guard = GoalGuard()
    n = PROGRESS_TIMEOUT_STEPS
    # Cycle 1 sets the path left (progress from nothing); then n - 1 cycles of no progress and no gain
    # (the robot moves, so this is no stall: a plan that keeps changing, say).
    pursue(guard, (10.0, 0.0), [(0.0, 2.0 * i) for i in range(n)], [5.0] * n, [100] * n)
    assert len(guard.blacklist) == 0 and guard.goal is not None and guard.goal.stale == n - 1
    pursue(guard, (10.0, 0.0), [(0.0, 2.0 * n)], [5.0], [100])
    np.testing.assert_array_equal(guard.blacklist, [[10.0, 0.0]])
    assert guard.goal is None and guard.timeouts == 1 and guard.stalls == 0
    assert guard.given_up == {"reached": 0, "cannot_get_nearer": 0, "no_progress": 1, "stalled": 0}


def test_getting_nearer_or_seeing_new_cells_is_progress():
    guard = GoalGuard()
    steps = 3 * PROGRESS_TIMEOUT_STEPS
    pursue(guard, (50.0, 0.0), [(0.5 * i, 0.0) for i in range(steps)], [50.0 - 0.5 * i for i in range(steps)], [100] * steps)
    assert len(guard.blacklist) == 0 and guard.goal.stale == 0  # nearer every cycle
    # The path left does not shrink (a frontier that recedes as the robot drives), but the map grows every cycle.
    pursue(guard, (50.0, 0.0), [(0.0, 0.5 * i) for i in range(steps)], [4.5] * steps, [200 + i for i in range(steps)])
    assert len(guard.blacklist) == 0 and guard.goal.stale == 0


def test_a_reached_goal_or_one_the_plan_gets_no_nearer_to_is_blacklisted_at_once():
    guard = GoalGuard()
    guard.choose(np.array([3.0, 0.0]), FAR)
    guard.moved(np.array([3.0 - 0.9 * ARRIVAL_RADIUS_M, 0.0]), 0.4, 10, cannot_get_nearer=False)
    np.testing.assert_array_equal(guard.blacklist, [[3.0, 0.0]])
    guard.choose(np.array([0.0, 8.0]), FAR)
    guard.moved(np.array([0.0, 1.0]), 7.0, 11, cannot_get_nearer=True)
    np.testing.assert_array_equal(guard.blacklist, [[3.0, 0.0], [0.0, 8.0]])
    assert guard.timeouts == 0 and guard.goal is None
    assert guard.given_up == {"reached": 1, "cannot_get_nearer": 1, "no_progress": 0, "stalled": 0}


def test_offered_viewpoints_keep_clear_of_the_blacklist_and_of_visited_poses():
    guard = GoalGuard()
    guard.choose(np.array([5.0, 5.0]), FAR)
    guard.moved(np.array([0.0, 0.0]), 7.0, 10, cannot_get_nearer=True)  # (5, 5) blacklisted, (0, 0) visited
    x = np.array([5.0 + 0.99 * BLACKLIST_RADIUS_M, 5.0 + 1.01 * BLACKLIST_RADIUS_M, 0.99 * VISITED_RADIUS_M, 1.01 * VISITED_RADIUS_M, 2.5])
    y = np.array([5.0, 5.0, 0.0, 0.0, 2.5])
    assert guard.keeps(x, y).tolist() == [False, True, False, True, True]


def test_the_candidate_continuing_the_goal_is_flagged_and_switches_are_counted():
    guard = GoalGuard()
    candidates = np.zeros((3, keys.NUM_CANDIDATE_FEATURES), np.float32)
    world_xy = np.array([[2.0, 0.0], [10.0 + 0.5 * GOAL_MATCH_RADIUS_M, 0.0], [10.0 + 0.2 * GOAL_MATCH_RADIUS_M, 0.0]])
    mask = np.array([True, True, False])
    guard.flag_current(candidates, world_xy, mask)
    assert not candidates[:, CURRENT_GOAL].any()  # no goal yet
    guard.choose(np.array([10.0, 0.0]), world_xy[mask])
    guard.flag_current(candidates, world_xy, mask)
    assert candidates[:, CURRENT_GOAL].tolist() == [0.0, 1.0, 0.0]  # the nearest valid one; the masked one is nearer
    guard.choose(world_xy[1], world_xy[mask])  # the same goal, moved a little with the map
    assert guard.switches == 0
    guard.choose(world_xy[0], world_xy[mask])  # another goal while the current one is still offered
    assert guard.switches == 1
    guard.choose(np.array([30.0, 0.0]), np.array([[30.0, 0.0]]))  # the old goal is gone from the offer: no switch
    assert guard.switches == 1


def test_a_robot_that_stays_put_without_seeing_anything_new_is_a_stall():
    guard = GoalGuard()
    guard.choose(np.array([20.0, 0.0]), FAR)
    for i in range(STALL_STEPS):  # two poses 0.5 m apart (dithering), the map unchanged
        guard.moved(np.array([0.5 * (i % 2), 0.0]), 19.0 - 0.5 * (i % 2), 100, cannot_get_nearer=False)
    assert guard.stalls == 0
    guard.moved(np.array([0.0, 0.0]), 19.0, 100, cannot_get_nearer=False)
    assert guard.stalls == 1 and guard.goal is None
    np.testing.assert_array_equal(guard.blacklist, [[20.0, 0.0]])
    assert guard.given_up["stalled"] == 1 and sum(guard.given_up.values()) == 1
    moving = GoalGuard()
    for i in range(3 * STALL_STEPS):  # still, but seeing new cells: no stall
        moving.moved(np.array([0.0, 0.0]), 5.0, 100 + i, cannot_get_nearer=False)
    assert moving.stalls == 0


def test_the_nearest_frontier_planner_no_longer_stalls_in_the_corridor():
    """The issue's case: NearestFrontierPolicy, corridor, reset seed 3 stopped after < 60 steps at 0.048 LiDAR coverage."""
    env = ExplorationEnv("corridor", max_steps=300)
    observation, info = env.reset(seed=3)
    policy, still, longest, last = NearestFrontierPolicy(), 0, 0, observation[keys.POSE][:2].copy()
    for _ in range(300):
        observation, _, terminated, truncated, info = env.step(policy(observation))
        still = still + 1 if np.allclose(observation[keys.POSE][:2], last, atol=1e-3) else 0
        longest, last = max(longest, still), observation[keys.POSE][:2].copy()
        if terminated or truncated:
            break
    assert truncated and info["lidar_coverage"] > 0.3
    assert longest <= 2 and info["stalls"] == 0
    assert {"stalls", "goal_switches", "progress_timeouts", "blacklisted"} <= set(info)
    reasons = [info[f"blacklisted_{r}"] for r in ("reached", "cannot_get_nearer", "no_progress", "stalled")]
    assert sum(reasons) == info["blacklisted"] and info["blacklisted_no_progress"] == info["progress_timeouts"]


def test_the_env_never_offers_a_blacklisted_or_visited_viewpoint():
    env = ExplorationEnv("cave", max_steps=200)
    observation, info = env.reset(seed=1)
    policy, rng = FrontierPolicy(), np.random.default_rng(1)
    for _ in range(200):
        observation, _, terminated, truncated, info = env.step(policy(observation, rng))
        guard = env.get_state()["guard"]  # what the env itself holds
        pose = observation[keys.POSE]
        cos, sin = np.cos(pose[2]), np.sin(pose[2])
        xy = observation[keys.CANDIDATES][observation[keys.CANDIDATE_MASK], :2].astype(np.float64)
        world_xy = np.stack([pose[0] + cos * xy[:, 0] - sin * xy[:, 1], pose[1] + sin * xy[:, 0] + cos * xy[:, 1]], axis=1)
        for point in world_xy:
            if len(guard.blacklist):
                assert np.hypot(*(guard.blacklist - point).T).min() > BLACKLIST_RADIUS_M - 1e-4
            assert np.hypot(*(guard.visited - point).T).min() > VISITED_RADIUS_M - 1e-4
        assert observation[keys.CANDIDATES][:, CURRENT_GOAL].sum() <= 1
        if terminated or truncated:
            break
    assert info["blacklisted"] == len(guard.blacklist) and len(guard.visited) == info["step"] + 1
