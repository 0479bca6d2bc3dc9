"""A top-down picture of an exploration episode (``ExplorationEnv.render``)."""

from __future__ import annotations

import numpy as np

from opere_rl import keys
from opere_rl.envs.worlds import World
from opere_rl.messages import Pose2D
from opere_rl.mapping.grid import OccupancyGrid

_WALL, _FREE, _OUTSIDE = (60, 60, 60), (235, 235, 235), (255, 255, 255)
_LIDAR, _CAMERA, _MAP_WALL = (170, 200, 240), (120, 210, 120), (30, 60, 200)
_OBJECT, _PATH, _CANDIDATE, _ROBOT = (255, 140, 0), (200, 0, 200), (230, 200, 0), (220, 0, 0)


def render_topdown(
    world: World, grid: OccupancyGrid, pose: Pose2D, objects_xy: np.ndarray, path_xy: np.ndarray, observation: dict
) -> np.ndarray:
    """uint8 [H, W, 3], one pixel per world cell, north (+y) up: the true world with the
    robot's LiDAR-seen and camera-seen cells and mapped walls over it, then the objects,
    the planned path, the valid candidates and the robot."""
    image = np.empty(world.shape + (3,), dtype=np.uint8)
    image[:] = _OUTSIDE
    image[world.free] = _FREE
    image[world.occupied] = _WALL
    rows, cols = np.nonzero(np.ones(world.shape, dtype=bool))
    x, y = world.centre_of(rows, cols)
    u, v = grid.world_to_cell_units(x, y)
    gc, gr = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (gr >= 0) & (gr < grid.shape[0]) & (gc >= 0) & (gc < grid.shape[1])
    rows, cols, gr, gc = rows[inside], cols[inside], gr[inside], gc[inside]
    for layer, colour in ((grid.lidar_seen, _LIDAR), (grid.camera_seen, _CAMERA), (grid.occupied(), _MAP_WALL)):
        hit = layer[gr, gc]
        image[rows[hit], cols[hit]] = colour

    def mark(points_xy: np.ndarray, colour, radius: int = 2) -> None:
        for px, py in np.asarray(points_xy, dtype=np.float64).reshape(-1, 2):
            r, c = world.cell_of(np.array([px]), np.array([py]))
            image[max(int(r[0]) - radius, 0) : int(r[0]) + radius + 1, max(int(c[0]) - radius, 0) : int(c[0]) + radius + 1] = colour

    mark(objects_xy, _OBJECT, 3)
    mark(path_xy, _PATH, 1)
    mark(pose.to_world(observation[keys.CANDIDATES][observation[keys.CANDIDATE_MASK], :2]), _CANDIDATE, 2)
    mark(np.array([[pose.x, pose.y]]), _ROBOT, 4)
    return np.ascontiguousarray(image[::-1])
