"""The states the candidate viewpoints lead to, built only from what the robot knows.

A planner that ranks the K candidate viewpoints of the current state with a
value network V(s) needs, for each candidate k, the state ŝ_k the robot would
be in at that viewpoint. :func:`candidate_states` builds it from the robot's
*current* occupancy map alone — never from the true world:

- ``pose``: the candidate's position in the world frame, heading along the
  direction of travel from the robot to it (the robot's heading for a
  candidate at the robot's position);
- ``map_image``: the current map seen from that pose, exactly as
  :meth:`~opere_rl.mapping.state.ExplorationMapper.observation` draws it;
- ``coverage``: the current coverage counts (nothing new is assumed seen);
- ``pixels`` (with a camera): the project's camera renderer
  (:func:`~opere_rl.envs.render.render_camera`) run on a world made from the
  known map (:func:`known_map_world`): known-occupied cells are walls, every
  other cell — known free, uncertain or never observed — lets rays through,
  so unexplored space renders as open floor and ceiling.

Wall colours need nothing from the true world: the renderer colours a wall by
the absolute world coordinates of the point a ray hits (a palette colour per
``camera.block_m`` block, stripes along ``x + y``), not by grid indices, so a
known wall renders in the colour the true world gives it.

Objects are not drawn: the map keeps only the ids of detected objects.
"""

from __future__ import annotations

from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from opere_rl import keys
from opere_rl.envs.render import CameraModel, render_camera
from opere_rl.envs.worlds import World
from opere_rl.messages import Pose2D
from opere_rl.mapping.frontiers import LocalView, local_view
from opere_rl.mapping.grid import OccupancyGrid, wrap_angle
from opere_rl.mapping.state import ExplorationMapper, map_image

if TYPE_CHECKING:
    from opere_rl.envs.exploration import ExplorationEnv

__all__ = ["KnownMapWorld", "candidate_poses", "candidate_states", "env_candidate_states", "known_map_world"]

#: A candidate nearer than this (metres) to the robot keeps the robot's heading.
AT_ROBOT_M = 1e-6


class KnownMapWorld(World):
    """A :class:`World` made from a map, for ray casting only: its :attr:`clearance` is 0.

    :func:`~opere_rl.envs.sensors.cast_ranges` skips free space by sphere tracing on
    the clearance, a lower bound of the distance to the nearest non-free cell; 0 is a
    valid (trivial) bound, with which it traverses every cell up to the hit exactly
    and finds the same first non-free cell, so ranges and renders are a plain
    World's (up to rounding: a ray running exactly along a grid line may differ,
    as it may between two plain Worlds whose origins differ). Built afresh at every decision, this world skips the distance
    transform the exact clearance needs, which costs more (≈ 10 ms on a
    400 × 700 window) than the exact traversal does (K = 8 renders, 32–64 columns).
    Do not use its clearance-based queries (:meth:`World.navigable` with a radius,
    :meth:`World.reachable_from`): build a plain World for those.
    """

    @cached_property
    def clearance(self) -> np.ndarray:
        """float64 [rows, cols], read-only: zeros (see the class docstring)."""
        clearance = np.zeros(self.shape)
        clearance.flags.writeable = False
        return clearance


def candidate_poses(pose: Pose2D, candidates: np.ndarray) -> np.ndarray:
    """float64 [K, 3]: world-frame (x, y, yaw) of each candidate viewpoint.

    ``candidates`` [K, F] holds robot-frame (x ahead, y left) in its first two
    columns. The yaw is the direction of travel from the robot to the
    candidate, ``pose.yaw + atan2(y, x)`` (the ``bearing`` feature), wrapped to
    [-π, π]; a candidate at the robot's position keeps ``pose.yaw``.
    """
    xy = np.asarray(candidates, dtype=np.float64).reshape(len(candidates), -1)[:, :2]
    x, y = pose.to_world(xy).T
    at_robot = np.hypot(xy[:, 0], xy[:, 1]) < AT_ROBOT_M
    yaw = np.where(at_robot, pose.yaw, wrap_angle(pose.yaw + np.arctan2(xy[:, 1], xy[:, 0])))
    return np.stack([x, y, yaw], axis=1)


def known_map_world(grid: OccupancyGrid, xy: np.ndarray, reach_m: float) -> KnownMapWorld:
    """The known map as a :class:`World` for ray casting from the points ``xy`` [N, 2].

    Known-occupied cells (``grid.occupied()``) are walls; every other cell is
    free, unknown space included, so rays pass through it. The world covers
    the bounding box of ``xy`` grown by ``reach_m`` (plus two cells), on the
    grid's own cell lattice (same resolution, each cell at the same world
    position as the grid's); the part outside the grid is unknown, hence free.
    The world's edge (where :func:`~opere_rl.envs.sensors.cast_ranges` stops
    every ray) is then farther than ``reach_m`` from every point, so it is
    never drawn as a wall.
    """
    res = grid.resolution
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    origin = np.asarray(grid.origin, dtype=np.float64)
    margin = reach_m / res + 2
    lo = np.floor((xy.min(axis=0) - origin) / res - margin).astype(np.int64)  # (col, row)
    hi = np.ceil((xy.max(axis=0) - origin) / res + margin).astype(np.int64) + 1
    occupied = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), dtype=bool)
    rows, cols = grid.shape
    r0, r1 = max(lo[1], 0), min(hi[1], rows)
    c0, c1 = max(lo[0], 0), min(hi[0], cols)
    if r0 < r1 and c0 < c1:
        occupied[r0 - lo[1] : r1 - lo[1], c0 - lo[0] : c1 - lo[0]] = grid.log_odds[r0:r1, c0:c1] > grid.model.occupied_above
    corner = origin + lo * res
    return KnownMapWorld(occupied, ~occupied, res, (float(corner[0]), float(corner[1])), name="known-map")


def candidate_states(
    mapper: ExplorationMapper,
    pose: Pose2D,
    candidates: np.ndarray,
    mask: np.ndarray,
    *,
    camera: CameraModel | None,
    appearance: World | None = None,
) -> dict[str, np.ndarray]:
    """The state ŝ_k the robot would be in at each candidate viewpoint, from its current map.

    Args:
        mapper: the robot's map (its grid and mapping options).
        pose: the robot's current pose (world frame).
        candidates: float32 [K, F] candidate viewpoints, robot frame
            (:data:`opere_rl.keys.CANDIDATE_FEATURES`: x, y first).
        mask: bool [K], which candidates are valid.
        camera: the camera model to render ``pixels`` with; None: no pixels.
        appearance: accepted and ignored. Wall colours are a function of
            absolute world coordinates, so the known map alone gives the true
            world's colours at known walls; nothing of the true world is read.

    Returns:
        ``pose`` float32 [K, 3] (world x, y, yaw: see :func:`candidate_poses`),
        ``map_image`` uint8 [K, 3, M, M] (:func:`~opere_rl.mapping.state.map_image`
        of the current map at each pose), ``coverage`` float32 [K, 3] (the
        current coverage, repeated) and, with ``camera``, ``pixels`` uint8
        [K, 3, S, S] (the known-map render at each pose). A masked (invalid)
        candidate gets the state of staying put: the current pose, and the map
        image and known-map render there (computed once, shared by every masked
        row); callers ignore these rows.
    """
    del appearance  # colours come from world coordinates: see the docstring
    candidates = np.asarray(candidates)
    mask = np.asarray(mask, dtype=bool).reshape(-1)
    if candidates.ndim != 2 or len(candidates) != len(mask) or candidates.shape[1] < 2:
        raise ValueError(f"candidates must be [K, F ≥ 2] with mask [K]; got {candidates.shape} and {mask.shape}")
    k = len(mask)
    poses = candidate_poses(pose, candidates)
    poses[~mask] = (pose.x, pose.y, pose.yaw)
    # One row per distinct pose to draw: the valid candidates, then (if any is masked) the current pose.
    draw = np.flatnonzero(mask)
    rows_of = np.empty(k, dtype=np.int64)
    rows_of[draw] = np.arange(len(draw))
    if len(draw) < k:
        rows_of[~mask] = len(draw)
        draw = np.r_[draw, np.flatnonzero(~mask)[0]]
    unique = poses[draw]
    pose_list = [Pose2D(pose.stamp, float(x), float(y), float(yaw), pose.frame_id, pose.child_frame_id) for x, y, yaw in unique]

    options, grid = mapper.options, mapper.grid
    size, extent = options.map_size, options.map_extent_m
    maps = np.stack([map_image(grid, p, size=size, extent_m=extent, view=v) for p, v in zip(pose_list, _views(grid, unique, extent))])
    states = {
        keys.POSE: poses.astype(np.float32),
        keys.MAP_IMAGE: maps[rows_of],
        keys.COVERAGE: np.repeat(mapper.coverage()[None], k, axis=0),
    }
    if camera is not None:
        world = known_map_world(grid, unique[:, :2], camera.range_m)
        pixels = np.stack([render_camera(world, p, camera) for p in pose_list])
        states[keys.PIXELS] = pixels[rows_of]
    return states


def _views(grid: OccupancyGrid, poses: np.ndarray, extent_m: float) -> list[LocalView | None]:
    """One :class:`LocalView` per pose [N, 3], as :func:`map_image` draws it by default (the
    window within extent/√2 + a cell), all cut from one window covering every pose, whose
    frontier is computed once (a window's frontier is judged by the cells' real
    neighbours, so a sub-window's is the big window's, cut)."""
    if not grid.shape[0]:
        return [None] * len(poses)
    half = extent_m / np.sqrt(2) + grid.resolution
    (x0, y0), (x1, y1) = poses[:, :2].min(axis=0), poses[:, :2].max(axis=0)
    union = local_view(grid, (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0) / 2 + half + 2 * grid.resolution)
    views = []
    for x, y in poses[:, :2]:
        rows, cols = grid.window(x, y, half)
        rows = slice(max(rows.start, union.rows.start), min(rows.stop, union.rows.stop))
        cols = slice(max(cols.start, union.cols.start), min(cols.stop, union.cols.stop))
        frontier = union.frontier[rows.start - union.rows.start : rows.stop - union.rows.start,
                                  cols.start - union.cols.start : cols.stop - union.cols.start]
        views.append(LocalView(rows, cols, frontier))
    return views


def env_candidate_states(env: ExplorationEnv, observation: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """:func:`candidate_states` for an :class:`~opere_rl.envs.exploration.ExplorationEnv`'s current state.

    Reads the env's map and (full-precision) pose from its sensor state
    (``env.sensors``), its camera model, and the candidates and mask of
    ``observation`` (default: ``env.observation``, what the last
    ``reset``/``step`` returned).
    """
    sensors = env.sensors
    observation = env.observation if observation is None else observation
    return candidate_states(
        sensors.mapper,
        sensors.pose,
        observation[keys.CANDIDATES],
        observation[keys.CANDIDATE_MASK],
        camera=env.camera,
    )
