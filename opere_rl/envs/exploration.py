"""ExplorationEnv: a robot exploring a true world, one global-planner cycle per step.

Each step (0.5 s, the paper's 2 Hz) the action picks one of K candidate
viewpoints; the robot plans on its own map (A* on known free space, obstacles
inflated by its radius; a straight line where that is clear) and drives toward
it at its speed for the cycle. Then its sensors fire on the true world: a
LiDAR scan, a camera frame (column ray casting) and object detections (in the
camera frustum with line of sight). These sensor messages go through the same
:class:`~opere_rl.io.sensor_state.SensorState` that reads real logs, so a state
from the simulator means what a state from a log means, and a recorded
episode read back from MCAP gives the same trajectory.
"""

from __future__ import annotations

import copy
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from opere_rl import keys
from opere_rl.envs.goals import GoalGuard
from opere_rl.envs.inflation import InflatedObstacles
from opere_rl.envs.planning import (
    astar,
    clear_of_sides,
    coarse_centre,
    coarsen,
    connected_component,
    follow_path,
    gap_to_goal,
    polyline_length,
    remaining_waypoints,
    segment_clear,
)
from opere_rl.envs.render import CameraModel, render_camera
from opere_rl.envs.sensors import cast_ranges, objects_in_view, scan_layout, scan_with_ranges
from opere_rl.envs.topdown import render_topdown
from opere_rl.envs.worlds import World, make_world
from opere_rl.messages import CameraFrame, Detection, Detections, LaserScan, Pose2D, SensorMessage
from opere_rl.io.sensor_state import SensorState
from opere_rl.io.trajectory_options import TrajectoryOptions
from opere_rl.mapping.frontiers import CandidateOptions, candidate_viewpoints
from opere_rl.mapping.state import MappingOptions
from opere_rl.rewards import RewardWeights, coverage_reward

#: How far (metres) beyond the start-goal box A* may search.
PLAN_MARGIN_M = 5.0
#: A goal this close (metres) to the last step's keeps the last step's path.
SAME_GOAL_M = 0.3
#: A path ending more than this (metres) short of its goal is worth planning again over the whole map.
UNREACHABLE_RADIUS_M = 1.0
#: The LiDAR's minimum range (metres): nearer returns read -inf.
LIDAR_RANGE_MIN_M = 0.05


class ExplorationEnv(gym.Env):
    """A gymnasium environment of robot exploration (``opere_rl/Exploration-v0``).

    Observation (a ``Dict``, the key contract of docs/design.md): ``pixels`` uint8
    [3, H, W], ``map_image`` uint8 [3, M, M], ``candidates`` float32 [K, F],
    ``candidate_mask`` bool [K], ``pose`` float32 [3], ``coverage`` float32
    [3]. Action: ``Discrete(K)``, a valid candidate. Reward: the coverage
    reward of :mod:`opere_rl.rewards`. Terminated when no frontier candidate
    remains anywhere on the map (blacklisted ones do not count); truncated
    after ``max_steps``. ``info``: ``lidar_coverage`` and ``camera_coverage``
    (fractions of the world's free cells reachable from the start),
    ``objects_found``, ``step``, ``time_s``, and the goal guards' counts so far
    (:mod:`opere_rl.envs.goals`): ``stalls``, ``goal_switches``,
    ``progress_timeouts``, ``blacklisted`` and, by reason, ``blacklisted_reached``,
    ``blacklisted_cannot_get_nearer``, ``blacklisted_no_progress``, ``blacklisted_stalled``.

    Setting :attr:`images` False makes later steps skip drawing ``pixels`` and
    ``map_image`` (and casting the camera's rays): the same dynamics, rewards,
    candidates and coverage, for rollouts that read nothing else (ground
    truth, :mod:`opere_rl.envs.ground_truth`); the observations then lack the
    two images that ``observation_space`` names.

    The goal guards of a frontier explorer hold: a goal reached, not got
    nearer to within a progress timeout, or found unreachable is blacklisted
    for the episode and never offered again, nor is a viewpoint where the
    robot has been; the candidate that continues the goal being pursued is
    always offered and carries ``current_goal`` = 1.

    Args:
        world: a :class:`World`, a procedural world's name ("corridor",
            "room", "mine", "cave") or a floor-plan file.
        world_seed: seed of a procedural world; in a world without a start pose (a floor plan), of the
            start (:meth:`~opere_rl.envs.worlds.World.random_start_pose`: in its largest navigable region).
        num_objects: objects ("artifacts") placed at random reachable free cells per episode.
        robot_radius_m: obstacles are inflated by this for planning.
        random_start: each episode starts from a pose drawn with the episode's generator in the world's
            largest navigable region (:meth:`~opere_rl.envs.worlds.World.random_start_pose`) instead of
            the world's start pose.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        world: World | str = "corridor",
        *,
        world_seed: int = 0,
        camera_size: int = 64,
        map_size: int = 64,
        map_extent_m: float = 20.0,
        lidar_beams: int = 360,
        lidar_range_m: float = 20.0,
        camera_fov_deg: float = 90.0,
        camera_range_m: float = 6.0,
        num_candidates: int = 8,
        step_dt_s: float = 0.5,
        speed_mps: float = 1.0,
        num_objects: int = 10,
        reward_weights: RewardWeights | None = None,
        max_steps: int = 600,
        robot_radius_m: float = 0.3,
        render_mode: str | None = None,
        random_start: bool = False,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.world = world if isinstance(world, World) else make_world(world, seed=world_seed)
        self.render_mode = render_mode
        self.lidar_beams, self.lidar_range_m = lidar_beams, lidar_range_m
        self.camera_fov_rad, self.camera_range_m = float(np.deg2rad(camera_fov_deg)), camera_range_m
        self.step_dt_s, self.speed_mps = step_dt_s, speed_mps
        self.num_objects, self.max_steps, self.robot_radius_m = num_objects, max_steps, robot_radius_m
        self.random_start = random_start
        self.images = True  # draw pixels and map_image at each step (False: rollouts that read neither)
        self.reward_weights = reward_weights or RewardWeights()
        self.trajectory_options = TrajectoryOptions(
            camera_size=camera_size,
            reward_weights=self.reward_weights,
            mapping=MappingOptions(
                resolution=self.world.resolution,
                camera_fov_deg=camera_fov_deg,
                camera_range_m=camera_range_m,
                map_size=map_size,
                map_extent_m=map_extent_m,
                candidates=CandidateOptions(num_candidates=num_candidates),
            ),
        )
        # The camera draws walls out to the LiDAR's range, so both cast their rays in one call:
        # the beams' angles, then the columns', from the heading.
        self.camera = CameraModel(size=camera_size, fov_rad=self.camera_fov_rad, range_m=lidar_range_m)
        self._ray_offsets = np.concatenate([self._scan_layout(0.0).angles, self.camera.column_offsets()])
        k, f = num_candidates, keys.NUM_CANDIDATE_FEATURES
        self.observation_space = gym.spaces.Dict(
            {
                keys.PIXELS: gym.spaces.Box(0, 255, (3, camera_size, camera_size), np.uint8),
                keys.MAP_IMAGE: gym.spaces.Box(0, 255, (3, map_size, map_size), np.uint8),
                keys.CANDIDATES: gym.spaces.Box(-np.inf, np.inf, (k, f), np.float32),
                keys.CANDIDATE_MASK: gym.spaces.Box(0, 1, (k,), np.bool_),
                keys.POSE: gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
                keys.COVERAGE: gym.spaces.Box(0, np.inf, (3,), np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(k)
        self._start = self.world.start or self.world.random_start_pose(np.random.default_rng(world_seed), robot_radius_m)
        reachable = self.world.reachable_from(self._start.x, self._start.y, robot_radius_m) & self.world.free
        self._reachable_xy = np.stack(self.world.centre_of(*np.nonzero(reachable)), axis=1)
        self._reachable_map: tuple[tuple, np.ndarray] | None = None  # (grid extent, reachable cells in it)
        # The map's obstacles grown by the robot's radius: a cache, rebuilt from whatever map it is asked about.
        self._inflated = InflatedObstacles(int(np.ceil(robot_radius_m / self.world.resolution)))
        self._state: dict[str, Any] | None = None

    # ---- gymnasium API --------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """A new episode from the world's start pose, or a random one (``random_start``), or ``options["start"]``
        (a Pose2D)."""
        super().reset(seed=seed)
        rng = self.np_random
        start = (options or {}).get("start")
        if start is None:
            start = self.world.random_start_pose(rng, self.robot_radius_m) if self.random_start else self._start
        picks = rng.choice(len(self._reachable_xy), size=min(self.num_objects, len(self._reachable_xy)), replace=False)
        self._state = {
            "sensors": SensorState(self.trajectory_options),
            "objects": self._reachable_xy[np.sort(picks)].copy(),
            "time": 0.0,
            "step": 0,
            "path": np.zeros((0, 2)),
            "guard": GoalGuard(),
            "plan": (None, np.zeros((0, 2)), False),  # (goal, waypoints still ahead, whether they reach it)
            "messages": [],
        }
        self._sense(Pose2D(0.0, start.x, start.y, start.yaw))
        self._state["observation"] = self._observe()
        return self._copy_observation(), self._info()

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        state = self._require_state()
        observation = state["observation"]
        action = int(action)
        mask = observation[keys.CANDIDATE_MASK]
        if not 0 <= action < len(mask) or not mask[action]:
            raise ValueError(f"action {action} is not a valid candidate: valid ones are {np.flatnonzero(mask).tolist()}")
        pose = state["sensors"].pose
        world_xy = pose.to_world(observation[keys.CANDIDATES][:, :2])
        state["guard"].choose(world_xy[action], world_xy[mask])
        position, yaw, remaining_m, stuck = self._drive_toward(world_xy[action], pose)
        state["time"] += self.step_dt_s
        state["step"] += 1
        state["messages"] = []
        self._sense(Pose2D(state["time"], float(position[0]), float(position[1]), float(yaw)))
        state["observation"] = self._observe(remaining_m=remaining_m, cannot_get_nearer=stuck)
        new = state["observation"]
        before, after = torch.from_numpy(observation[keys.COVERAGE]), torch.from_numpy(new[keys.COVERAGE])
        reward = float(coverage_reward(before, after, self.reward_weights))
        terminated = not bool(new[keys.CANDIDATE_MASK].any())
        truncated = state["step"] >= self.max_steps and not terminated
        return self._copy_observation(), reward, terminated, truncated, self._info()

    def _drive_toward(self, goal: np.ndarray, pose: Pose2D) -> tuple[np.ndarray, float, float, bool]:
        """Plan toward ``goal`` (or keep last step's path to the same goal), drive one
        cycle along it; returns the new position [2], heading, the metres still to go
        (the path left, plus the gap to the goal where it stops short) and whether the
        cycle takes the robot as near to the goal as the known map lets it get."""
        state = self._state
        here = np.array([pose.x, pose.y])
        cached_goal, cached_path, cached_reaches = state["plan"]
        margin = PLAN_MARGIN_M
        if cached_goal is not None and len(cached_path) and np.hypot(*(cached_goal - goal)) < SAME_GOAL_M:
            path, reaches = cached_path, cached_reaches
        else:
            path, reaches, widen = self._plan(here, goal, margin)
            if widen and gap_to_goal(path, here, goal) > UNREACHABLE_RADIUS_M:
                # The way round may leave the search box: look at the whole map.
                margin = float(max(self.world.size_m))
                path, reaches, _ = self._plan(here, goal, margin)
        stride = self.speed_mps * self.step_dt_s

        def ends_here(path: np.ndarray, reaches: bool) -> bool:  # this cycle takes the robot as near as the plan allows
            return not reaches and np.hypot(*((path[-1] if len(path) else here) - here)) < stride

        stuck = ends_here(path, reaches)
        if stuck:
            # A door less than two coarse blocks wide once inflated is shut on the coarse grid: plan cell by
            # cell before giving the goal up.
            fine, fine_reaches, _ = self._plan(here, goal, margin, fine=True)
            if gap_to_goal(fine, here, goal) < gap_to_goal(path, here, goal) - state["sensors"].mapper.grid.resolution:
                path, reaches = fine, fine_reaches
                stuck = ends_here(path, reaches)
        state["path"] = path
        position, yaw, _ = follow_path(path, here, stride, yaw=pose.yaw)
        ahead = remaining_waypoints(path, here, stride)
        state["plan"] = (goal, ahead, reaches)
        to_go = polyline_length(ahead, position) + (0.0 if reaches else gap_to_goal(path, here, goal))
        return position, yaw, to_go, stuck

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the top-down world (walls dark), the known map over it, the
        camera-seen cells, the objects, the path, the candidates and the robot; uint8 [H, W, 3], north up."""
        if self.render_mode != "rgb_array":
            return None
        state = self._require_state()
        return render_topdown(self.world, state["sensors"].mapper.grid, state["sensors"].pose, state["objects"],
                              state["path"], state["observation"])

    @property
    def reachable_free_cells(self) -> int:
        """The world's free cells reachable from the start by the robot's disc: what coverage fractions count."""
        return len(self._reachable_xy)

    # ---- snapshots --------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """An exact snapshot (map, pose, objects, step, time, RNG) for :meth:`set_state`."""
        snapshot = copy.deepcopy(self._require_state())
        snapshot["rng"] = copy.deepcopy(self.np_random.bit_generator.state)
        return snapshot

    def set_state(self, snapshot: dict[str, Any]) -> dict:
        """Restore a :meth:`get_state` snapshot; returns its observation. Stepping on from
        it replays identically, observation for observation."""
        snapshot = copy.deepcopy(snapshot)
        self.np_random.bit_generator.state = snapshot.pop("rng")
        self._state = snapshot
        return self._copy_observation()

    @property
    def sensors(self) -> SensorState:
        """The robot's side of the current state: its map (``sensors.mapper``) and pose (``sensors.pose``).
        What a planner may know; mutating it changes the episode."""
        return self._require_state()["sensors"]

    @property
    def observation(self) -> dict[str, np.ndarray]:
        """A copy of the current observation (what the last ``reset``/``step`` returned)."""
        self._require_state()
        return self._copy_observation()

    @property
    def messages(self) -> list[SensorMessage]:
        """The sensor messages of the last reset or step, in the order they were fed to the map."""
        return list(self._require_state()["messages"])

    @property
    def objects_xy(self) -> np.ndarray:
        """float [N, 2]: this episode's object positions."""
        return self._require_state()["objects"].copy()

    # ---- internals ------------------------------------------------------------------
    def _require_state(self) -> dict[str, Any]:
        if self._state is None:
            raise RuntimeError("call reset() before step(), render() or get_state()")
        return self._state

    def _sense(self, pose: Pose2D) -> None:
        """Fire the sensors at ``pose`` and feed their messages to the map, in stream order."""
        state = self._state
        stamp = pose.stamp
        visible = objects_in_view(self.world, pose, state["objects"], self.camera_fov_rad, self.camera_range_m)
        scan = self._scan_layout(stamp)
        offsets = self._ray_offsets if self.images else self._ray_offsets[: self.lidar_beams]
        ranges = cast_ranges(self.world, pose.x, pose.y, pose.yaw + offsets, self.lidar_range_m)
        messages: list[SensorMessage] = [pose, scan_with_ranges(scan, ranges[: self.lidar_beams])]
        if self.images:
            image = render_camera(self.world, pose, self.camera, state["objects"], distance=ranges[self.lidar_beams :])
            messages.append(CameraFrame(stamp, np.ascontiguousarray(image.transpose(1, 2, 0))))
        if visible.any():
            xy = state["objects"][visible]
            ids = np.flatnonzero(visible)
            messages.append(Detections(stamp, tuple(Detection(int(i), "artifact", float(x), float(y)) for i, (x, y) in zip(ids, xy))))
        for message in messages:
            state["sensors"].feed(message)
        state["messages"].extend(messages)

    def _scan_layout(self, stamp: float) -> LaserScan:
        """The LiDAR's scan at ``stamp`` before its readings: a full circle of ``lidar_beams``."""
        return scan_layout(self.lidar_beams, 2 * np.pi, LIDAR_RANGE_MIN_M, self.lidar_range_m, stamp)

    def _observe(self, *, remaining_m: float = np.inf, cannot_get_nearer: bool = False) -> dict[str, np.ndarray]:
        """The state's observation, after the goal guards have seen the cycle's outcome
        (``remaining_m`` to the goal, whether it ``cannot_get_nearer``). Viewpoints near a
        blacklisted goal or a visited pose are not offered; where none is left near the robot,
        candidates come from the whole map; the one continuing the current goal is always
        among them (first) and flagged."""
        sensors, guard = self._state["sensors"], self._state["guard"]
        lidar_cells = int(np.count_nonzero(sensors.mapper.grid.lidar_seen))
        guard.moved(np.array([sensors.pose.x, sensors.pose.y]), remaining_m, lidar_cells, cannot_get_nearer=cannot_get_nearer)
        observation = sensors.observation(camera=self.images, map_image=self.images, keep=guard.keeps, first=guard.continues_goal)
        if not observation[keys.CANDIDATE_MASK].any():
            options = self.trajectory_options.mapping.candidates
            wide = replace(options, search_range_m=float(max(self.world.size_m)))
            observation[keys.CANDIDATES], observation[keys.CANDIDATE_MASK] = candidate_viewpoints(
                sensors.mapper.grid, sensors.pose, wide, keep=guard.keeps, first=guard.continues_goal
            )
        world_xy = sensors.pose.to_world(observation[keys.CANDIDATES][:, :2])
        guard.flag_current(observation[keys.CANDIDATES], world_xy, observation[keys.CANDIDATE_MASK])
        return observation

    def _plan(
        self, start_xy: np.ndarray, goal_xy: np.ndarray, margin_m: float = PLAN_MARGIN_M, *, fine: bool = False
    ) -> tuple[np.ndarray, bool, bool]:
        """float [P, 2] waypoints toward the goal on the known map (empty: no move
        possible), whether they reach the goal itself, and whether a larger box
        might: the goal is traversable but not reached, and the start's free space
        reaches the box's edge. (Frontier goals are free cells but mostly not in a wholly
        traversable coarse block, so no box's path reaches them: it leads to the nearest
        reachable cell, and a larger box may hold a nearer one.)

        Straight to the goal where the inflated known map is clear along the
        segment. Else A* on known free cells (obstacles inflated by the robot's
        radius) on a grid coarsened to about that radius (a coarse cell is
        traversable when all its cells are; blocks aligned to the grid's own),
        within the start-goal box grown by ``margin_m``; where the goal lies
        outside the start's connected free space (frontier cells hug walls and
        unknown space), the path leads to the reachable cell nearest to it.
        With ``fine``, the grid is not coarsened (slower; passes doors the coarse grid shuts).
        """
        grid = self._state["sensors"].mapper.grid
        margin = margin_m + self.robot_radius_m
        low, high = np.minimum(start_xy, goal_xy) - margin, np.maximum(start_xy, goal_xy) + margin
        factor = 2 if self._inflated.radius >= 2 and not fine else 1  # a 1 m door inflated by 0.3 m still passes 2×2 blocks
        rows, cols = grid.window((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, float(np.max(high - low)) / 2)
        rows, cols = slice(rows.start - rows.start % factor, rows.stop), slice(cols.start - cols.start % factor, cols.stop)
        free = grid.log_odds[rows, cols] < grid.model.free_below
        traversable = free & ~self._inflated.window(grid, rows, cols)
        (su, sv), (gu, gv) = grid.world_to_cell_units(*start_xy), grid.world_to_cell_units(*goal_xy)
        su, sv, gu, gv = su - cols.start, sv - rows.start, gu - cols.start, gv - rows.start
        height, width = traversable.shape
        if not (0 <= sv < height and 0 <= su < width and 0 <= gv < height and 0 <= gu < width):
            return np.zeros((0, 2)), False, True
        start, goal = (int(sv), int(su)), (int(gv), int(gu))
        clear = traversable.copy()
        clear[start] = clear[goal] = True
        if segment_clear(clear, su, sv, gu, gv):
            return goal_xy.reshape(1, 2), True, False
        coarse = coarsen(traversable, factor)
        coarse_start, coarse_goal = (start[0] // factor, start[1] // factor), (goal[0] // factor, goal[1] // factor)
        coarse[coarse_start] = True
        component = connected_component(coarse, coarse_start)
        if np.count_nonzero(component) < 4:  # hemmed in by inflated walls: plan on plain free space to get out
            factor, coarse = 1, free.copy()
            coarse_start, coarse_goal = start, goal
            coarse[coarse_start] = True
            component = connected_component(coarse, coarse_start)
        # Free space reaching the box's edge (its last whole coarse cell, or the part block past it) may go on outside.
        open_sides = (rows.start > 0, rows.stop < grid.shape[0], cols.start > 0, cols.stop < grid.shape[1])
        confined = clear_of_sides(component, 2, open_sides)
        reaches = bool(component[coarse_goal])
        widen = not reaches and bool(traversable[goal]) and not confined  # frontier goals lie on free cells
        if not reaches:
            r, c = np.nonzero(component)
            nearest = int(np.argmin((r - coarse_goal[0]) ** 2 + (c - coarse_goal[1]) ** 2))
            coarse_goal = (int(r[nearest]), int(c[nearest]))
            goal_xy = np.array(grid.cell_centres(*coarse_centre(coarse_goal, factor, rows, cols)))
        cells = astar(coarse, coarse_start, coarse_goal)
        if cells is None:
            return np.zeros((0, 2)), False, widen
        waypoints = np.stack(grid.cell_centres(*coarse_centre(np.array(cells[1:-1]).reshape(-1, 2).T, factor, rows, cols)), axis=1)
        return np.vstack([waypoints, np.reshape(goal_xy, (1, 2))]).astype(np.float64), reaches, widen

    def _info(self) -> dict[str, Any]:
        state = self._state
        grid = state["sensors"].mapper.grid
        reachable = self._reachable_cells_in(grid)
        total = max(len(self._reachable_xy), 1)
        return {
            "lidar_coverage": np.count_nonzero(grid.lidar_seen & reachable) / total,
            "camera_coverage": np.count_nonzero(grid.camera_seen & reachable) / total,
            "objects_found": len(state["sensors"].mapper.objects),
            "step": state["step"],
            "time_s": state["time"],
            "stalls": state["guard"].stalls,
            "goal_switches": state["guard"].switches,
            "progress_timeouts": state["guard"].timeouts,
            "blacklisted": len(state["guard"].blacklist),
            **{f"blacklisted_{reason}": count for reason, count in state["guard"].given_up.items()},
        }

    def _reachable_cells_in(self, grid) -> np.ndarray:
        """bool [grid's shape]: the map's cells that hold a reachable free cell of the world (cached per grid extent)."""
        key = (tuple(grid.origin), grid.shape)
        if self._reachable_map is None or self._reachable_map[0] != key:
            u, v = grid.world_to_cell_units(self._reachable_xy[:, 0], self._reachable_xy[:, 1])
            col, row = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
            inside = (row >= 0) & (row < grid.shape[0]) & (col >= 0) & (col < grid.shape[1])
            reachable = np.zeros(grid.shape, dtype=bool)
            reachable[row[inside], col[inside]] = True
            self._reachable_map = (key, reachable)
        return self._reachable_map[1]

    def _copy_observation(self) -> dict[str, np.ndarray]:
        return {key: value.copy() for key, value in self._state["observation"].items()}

