"""The simulated camera: a first-person image of the true world by column ray casting.

Each image column casts one ray through the world (``cast_ranges``); the wall it
meets is drawn as a vertical span whose height falls with the perpendicular
distance (no fish-eye), coloured by *place* — a palette colour per 2 m block
of the world, with a stripe texture along the wall — so that images taken in
different places differ. Floor and ceiling are shaded gradients; walls and
objects darken with distance. Objects in view are drawn as upright coloured
boxes, hidden where a wall is nearer in their column.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from opere_rl.envs.sensors import cast_ranges
from opere_rl.envs.worlds import World
from opere_rl.messages import Pose2D

_PALETTE = np.array(
    [
        [180, 70, 60], [70, 130, 180], [200, 170, 60], [90, 160, 90], [150, 90, 170], [200, 120, 50],
        [80, 170, 170], [170, 170, 170], [120, 100, 70], [210, 110, 150], [100, 110, 200], [150, 180, 80],
    ],
    dtype=np.float64,
)
_OBJECT_COLOUR = np.array([255.0, 140.0, 0.0])  # safety orange, like SubT artifacts
_FLOOR, _CEILING = np.array([110.0, 100.0, 90.0]), np.array([60.0, 70.0, 90.0])


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera at ``height_m`` looking along the robot's heading."""

    size: int = 64  # square image, pixels
    fov_rad: float = np.pi / 2
    range_m: float = 20.0  # nothing is drawn beyond it
    height_m: float = 1.0
    wall_height_m: float = 2.5
    block_m: float = 2.0  # walls change colour every block
    object_height_m: float = 0.6
    object_width_m: float = 0.4

    @property
    def focal_px(self) -> float:
        return (self.size / 2) / np.tan(self.fov_rad / 2)

    def column_offsets(self) -> np.ndarray:
        """float [W]: each column's angle from the heading, left edge positive."""
        return self.fov_rad / 2 - (np.arange(self.size) + 0.5) / self.size * self.fov_rad


def render_camera(
    world: World,
    pose: Pose2D,
    camera: CameraModel = CameraModel(),
    objects_xy: np.ndarray | None = None,
    *,
    distance: np.ndarray | None = None,
) -> np.ndarray:
    """The camera image at ``pose``: uint8 [3, size, size].

    Args:
        world: the true world.
        pose: the robot's pose.
        camera: the camera model.
        objects_xy: float [N, 2] world positions of the objects to draw where visible.
        distance: float [size], each column's range as ``cast_ranges`` gives it along
            ``pose.yaw + camera.column_offsets()`` to ``camera.range_m`` (for a caller
            casting other rays from the same pose in the same call); cast here when None.
    """
    size = camera.size
    offsets = camera.column_offsets()
    headings = pose.yaw + offsets
    if distance is None:
        distance = cast_ranges(world, pose.x, pose.y, headings, camera.range_m)
    depth = distance * np.cos(offsets)  # perpendicular distance: straight walls look straight
    rows = (np.arange(size) + 0.5)[:, None]  # [H, 1]
    horizon = size / 2
    with np.errstate(divide="ignore"):
        top = horizon - camera.focal_px * (camera.wall_height_m - camera.height_m) / depth
        bottom = horizon + camera.focal_px * camera.height_m / depth
    wall = (rows >= top[None, :]) & (rows < bottom[None, :]) & np.isfinite(depth)[None, :]
    colours = _pixels(_wall_colours(world, pose, headings, distance, camera))  # [W, 3]
    image = np.where(wall[..., None], colours[None, :, :], _background(size))  # [H, W, 3]
    if objects_xy is not None and len(objects_xy):
        image = _draw_objects(image, pose, np.asarray(objects_xy, dtype=np.float64), depth, camera)
    return np.ascontiguousarray(image.transpose(2, 0, 1))


def _pixels(colour: np.ndarray) -> np.ndarray:
    """uint8: float colours clipped to [0, 255] and truncated."""
    return np.clip(colour, 0, 255).astype(np.uint8)


@lru_cache(maxsize=8)
def _background(size: int) -> np.ndarray:
    """uint8 [H, 1, 3] (read-only; the same in every column): ceiling above the horizon, floor
    below, both lighter away from it."""
    horizon = size / 2
    rows = (np.arange(size) + 0.5)[:, None, None]
    away = np.abs(rows - horizon) / horizon  # 0 at the horizon, 1 at the image edge
    shade = 0.45 + 0.55 * away
    background = _pixels(np.where(rows < horizon, _CEILING, _FLOOR) * shade)
    background.flags.writeable = False
    return background


def _wall_colours(world: World, pose: Pose2D, headings: np.ndarray, distance: np.ndarray, camera: CameraModel) -> np.ndarray:
    """float [W, 3]: the colour of the wall each column meets (by place, striped, darkened with distance)."""
    hit_x = pose.x + np.where(np.isfinite(distance), distance, 0.0) * np.cos(headings)
    hit_y = pose.y + np.where(np.isfinite(distance), distance, 0.0) * np.sin(headings)
    block_x = np.floor(hit_x / camera.block_m).astype(np.int64)
    block_y = np.floor(hit_y / camera.block_m).astype(np.int64)
    place = (block_x * 73856093 ^ block_y * 19349663) % len(_PALETTE)
    along = hit_x + hit_y  # stripes every 0.5 m along the wall
    stripe = 0.85 + 0.15 * (np.floor(along / 0.5) % 2)
    fade = 1.0 / (1.0 + 0.12 * np.where(np.isfinite(distance), distance, camera.range_m))
    return _PALETTE[place] * (stripe * (0.35 + 0.65 * fade))[:, None]


def _draw_objects(image: np.ndarray, pose: Pose2D, objects_xy: np.ndarray, depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """``image`` uint8 [H, W, 3] with upright boxes drawn for the objects in front of the camera, depth-tested per column."""
    size = camera.size
    ahead, left = pose.to_local(objects_xy).T
    columns = np.arange(size) + 0.5
    rows = (np.arange(size) + 0.5)[:, None]
    horizon = size / 2
    # Which objects show in some column: in range, and nearer than the wall there.
    ahead_clipped = np.maximum(ahead, 0.1)  # the columns of objects too near are never used
    centre = horizon - camera.focal_px * left / ahead_clipped
    half_width = 0.5 * camera.focal_px * camera.object_width_m / ahead_clipped
    in_columns = (np.abs(columns[None, :] - centre[:, None]) <= half_width[:, None]) & (ahead[:, None] < depth[None, :])
    shown = (ahead > 0.1) & (ahead <= camera.range_m) & in_columns.any(axis=1)
    # Farthest first, so nearer objects paint over farther ones.
    for index in np.argsort(-ahead):
        if not shown[index]:
            continue
        floor_row = horizon + camera.focal_px * camera.height_m / ahead[index]
        top_row = horizon + camera.focal_px * (camera.height_m - camera.object_height_m) / ahead[index]
        box = (rows >= top_row) & (rows < floor_row) & in_columns[index][None, :]
        fade = 1.0 / (1.0 + 0.12 * ahead[index])
        image = np.where(box[..., None], _pixels(_OBJECT_COLOUR * (0.4 + 0.6 * fade)), image)
    return image
