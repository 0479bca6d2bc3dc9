"""The state builder: the robot-centred map image and the coverage counts.

:class:`ExplorationMapper` is what both the log reader and the simulator drive:
it folds laser scans, camera poses and detections into an
:class:`~opere_rl.mapping.grid.OccupancyGrid` and, at each decision, returns
the observation keys of the key contract.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from opere_rl import keys
from opere_rl.messages import Detections, LaserScan, Pose2D
from opere_rl.mapping.frontiers import CandidateOptions, LocalView, ViewpointFilter, candidate_viewpoints, local_view
from opere_rl.mapping.grid import LogOddsModel, OccupancyGrid

#: Colours of the map image, RGB, by rising priority (a pixel shows the highest
#: class among its sub-samples).
MAP_COLOURS = {
    "unknown": (0, 0, 0),
    "free": (90, 90, 90),
    "camera": (0, 200, 0),
    "occupied": (40, 80, 255),
    "frontier": (255, 255, 255),
}
_PALETTE = np.array(list(MAP_COLOURS.values()), dtype=np.uint8).T.copy()  # [3, classes]


def map_classes(image: np.ndarray) -> np.ndarray:
    """int64 [..., M, M]: each pixel's index into :data:`MAP_COLOURS` (the nearest colour) of map images
    uint8 [..., 3, M, M] (:func:`map_image`'s output, batched or not): the inverse of its palette."""
    image = np.asarray(image)
    if image.ndim < 3 or image.shape[-3] != 3:
        raise ValueError(f"map images must be [..., 3, M, M], got {list(image.shape)}")
    pixels = np.moveaxis(image, -3, -1).astype(np.int32)[..., None, :]  # [..., M, M, 1, 3]
    return ((pixels - _PALETTE.T.astype(np.int32)) ** 2).sum(-1).argmin(-1)


def cell_classes(grid: OccupancyGrid, view: LocalView, out: np.ndarray | None = None) -> np.ndarray:
    """uint8 [window]: each cell's index into :data:`MAP_COLOURS` in the view's window (written into ``out`` if given)."""
    log_odds = grid.log_odds[view.rows, view.cols]
    free = log_odds < grid.model.free_below
    classes = np.add(free, free & grid.camera_seen[view.rows, view.cols], out=out, dtype=np.uint8)  # free 1, camera 2
    # Occupied (3) and free are exclusive; the frontier (4) is free and outranks the rest.
    np.maximum(classes, np.multiply(log_odds > grid.model.occupied_above, 3, dtype=np.uint8), out=classes)
    return np.maximum(classes, np.multiply(view.frontier, 4, dtype=np.uint8), out=classes)


@lru_cache(maxsize=8)
def _sample_offsets(size: int, extent_m: float, subsamples: int) -> np.ndarray:
    """float64 [size·s]: the sub-sample points' offsets (metres) from the image's centre, ahead
    (rows, top first) and to the left (columns, left first) alike."""
    offsets = extent_m / 2 - (np.arange(size * subsamples) + 0.5) / subsamples * (extent_m / size)
    offsets.flags.writeable = False
    return offsets


def map_image(
    grid: OccupancyGrid,
    pose: Pose2D,
    *,
    size: int = 64,
    extent_m: float = 20.0,
    subsamples: int = 3,
    view: LocalView | None = None,
) -> np.ndarray:
    """The robot-centred local map image.

    The image covers ``extent_m`` × ``extent_m`` around the robot, rotated so
    the robot's heading points up (row 0 is ahead, column 0 is to its left).
    Each pixel shows the highest-priority class among ``subsamples``²
    evenly spread sample points (so thin walls and frontiers survive the
    down-sampling): frontier white, occupied blue, camera-observed free green,
    free grey, unknown black. ``view`` passes a window around the robot
    already computed (it must reach ``extent_m / √2``).

    Returns:
        uint8 [3, size, size].
    """
    offsets = _sample_offsets(size, float(extent_m), subsamples)
    samples = len(offsets)
    classes = np.zeros((samples, samples), dtype=np.uint8)
    if grid.shape[0]:
        view = view or local_view(grid, pose.x, pose.y, extent_m / np.sqrt(2) + grid.resolution)
        # A ring of unknown (class 0) around the window: samples outside it clip onto the ring.
        height, width = view.frontier.shape[0] + 2, view.frontier.shape[1] + 2
        window = np.zeros((height, width), dtype=np.uint8)
        cell_classes(grid, view, out=window[1:-1, 1:-1])
        cos, sin = np.cos(pose.yaw) / grid.resolution, np.sin(pose.yaw) / grid.resolution
        u0, v0 = grid.world_to_cell_units(pose.x, pose.y)
        # Sample (i, j) lies `offsets[i]` ahead and `offsets[j]` to the left: its cell coordinates are
        # a sum of one term per image axis. Clipped into the padded window first, truncation is the floor.
        col = np.add.outer(u0 - view.cols.start + 1 + cos * offsets, -sin * offsets)
        row = np.add.outer(v0 - view.rows.start + 1 + sin * offsets, cos * offsets)
        col = np.clip(col, 0, width - 1, out=col).astype(np.int64)
        row = np.clip(row, 0, height - 1, out=row).astype(np.int64)
        row *= width
        row += col
        classes = window.ravel().take(row)
    pooled = classes[::subsamples, ::subsamples].copy()
    for dr in range(subsamples):
        for dc in range(subsamples):
            np.maximum(pooled, classes[dr::subsamples, dc::subsamples], out=pooled)
    return _PALETTE.take(pooled, axis=1)


@dataclass(frozen=True)
class MappingOptions:
    """Everything that shapes the map and the state built from it."""

    resolution: float = 0.1
    #: +inf (no-return) beams clear free space this far at most (None: up to
    #: range_max, pure REP 117). Real scanners also report no return at glass.
    no_return_free_m: float | None = 5.0
    camera_fov_deg: float = 90.0
    camera_range_m: float = 6.0
    map_size: int = 64
    map_extent_m: float = 20.0
    candidates: CandidateOptions = field(default_factory=CandidateOptions)
    log_odds: LogOddsModel = field(default_factory=LogOddsModel)


class ExplorationMapper:
    """Folds a sensor stream into the map and builds observations from it."""

    def __init__(self, options: MappingOptions = MappingOptions()):
        self.options = options
        self.grid = OccupancyGrid(options.resolution, model=options.log_odds)
        self.objects: set[int] = set()

    @property
    def camera_fov_rad(self) -> float:
        return float(np.deg2rad(self.options.camera_fov_deg))

    def observe_scan(self, scan: LaserScan, pose: Pose2D, *, camera_from_scan: bool = True) -> None:
        """Integrate a laser scan taken at ``pose``; with ``camera_from_scan`` the
        camera coverage is taken from the scan's front sector under the camera's FOV."""
        self.grid.integrate_scan(
            scan,
            pose,
            no_return_free_m=self.options.no_return_free_m,
            camera_fov_rad=self.camera_fov_rad if camera_from_scan else None,
            camera_range_m=self.options.camera_range_m,
        )

    def observe_camera(self, pose: Pose2D) -> None:
        """Mark the camera frustum at ``pose``, cast through the current map."""
        self.grid.integrate_camera_frustum(pose, self.camera_fov_rad, self.options.camera_range_m)

    def observe_detections(self, detections: Detections) -> None:
        self.objects.update(d.object_id for d in detections.objects)

    def coverage(self) -> np.ndarray:
        """float32 [3]: camera-observed cells C, LiDAR-observed cells L, objects O."""
        grid = self.grid
        return np.array([np.count_nonzero(grid.camera_seen), np.count_nonzero(grid.lidar_seen), len(self.objects)], dtype=np.float32)

    def observation(
        self, pose: Pose2D, *, candidates: bool = True, image: bool = True, keep: ViewpointFilter | None = None,
        first: ViewpointFilter | None = None,
    ) -> dict[str, np.ndarray]:
        """The map part of a state at ``pose``: ``pose``, ``coverage``, with
        ``image`` ``map_image`` uint8 [3, M, M], and with ``candidates``,
        ``candidates`` float32 [K, F] and ``candidate_mask`` bool [K] (a logged
        decision may bring its own), none of them ruled out by ``keep``, those ``first`` marks first."""
        options = self.options
        half_extent = options.map_extent_m / np.sqrt(2) + options.resolution
        if candidates:
            half_extent = max(options.candidates.search_range_m, half_extent)
        view = local_view(self.grid, pose.x, pose.y, half_extent) if self.grid.shape[0] else None
        observation = {keys.POSE: pose.as_array(), keys.COVERAGE: self.coverage()}
        if image:
            observation[keys.MAP_IMAGE] = map_image(self.grid, pose, size=options.map_size, extent_m=options.map_extent_m, view=view)
        if candidates:
            observation[keys.CANDIDATES], observation[keys.CANDIDATE_MASK] = candidate_viewpoints(
                self.grid, pose, options.candidates, view, keep, first
            )
        return observation
