"""The message and sensor types at the bottom of the package: what a robot log and the simulator both produce.

A sensor stream is an iterator of these messages in time order (non-decreasing
``stamp``, seconds). Readers (:mod:`opere_rl.io.carmen`, :mod:`opere_rl.io.mcap`)
yield them, the MCAP writer writes them, the mapping core (:mod:`opere_rl.mapping`)
consumes them and :mod:`opere_rl.io.trajectories` turns them into TensorDict
trajectories. No I/O here: this module imports nothing of the package.

Every message is a small frozen dataclass holding numpy arrays; angles are
radians, distances metres, poses 2D in the world (odometry or map) frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Iterator, Union

import numpy as np


@dataclass(frozen=True)
class LaserScan:
    """A planar range scan (``sensor_msgs/msg/LaserScan`` semantics, ROS REP 117).

    ``ranges`` float32 [N]: beam i points at ``angle_min + i * angle_increment``
    in the sensor frame. NaN: invalid reading. +inf: no return within
    ``range_max``. -inf: too close. Values outside [range_min, range_max] are
    not hits. The angle and range limits are held at float32 precision, as the
    ROS message stores them, so a scan means the same before and after an
    MCAP round trip.

    ``mount``: the sensor's pose (x, y, yaw) in the robot's base frame (from
    TF ``base_link -> laser`` where the log has it; the MCAP writer does not
    store it); maps are built from the robot's pose composed with it.
    """

    stamp: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    frame_id: str = "laser"
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("angle_min", "angle_increment", "range_min", "range_max"):
            object.__setattr__(self, name, float(np.float32(getattr(self, name))))
        object.__setattr__(self, "ranges", np.asarray(self.ranges, dtype=np.float32))

    @property
    def angles(self) -> np.ndarray:
        """float64 [N] beam angles in the sensor frame."""
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))


@dataclass(frozen=True)
class PointCloud:
    """A 3D LiDAR sweep (from ``sensor_msgs/msg/PointCloud2``): points float32 [N, 3]
    in the sensor frame, whose pose (x, y, yaw) in the robot's base frame is
    ``mount`` (as :class:`LaserScan`'s).

    ``no_return_azimuths`` float64 [M]: sensor-frame azimuths (rad) of rays
    that came back with nothing (an organized cloud's NaN points, which carry
    no position: see :meth:`from_organized`); empty for an unorganized cloud,
    which carries no point for a ray without a return.
    """

    stamp: float
    points: np.ndarray
    frame_id: str = "lidar"
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    no_return_azimuths: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def from_organized(cls, stamp: float, grid: np.ndarray, height_band: tuple[float, float], frame_id: str = "lidar") -> PointCloud:
        """An organized sweep ``grid`` [rings, columns, 3] (a column: one azimuth, a NaN point: a ray
        without a return) → its finite points with ``height_band[0] <= z <= height_band[1]`` and the
        azimuths of the columns holding a no-return.

        A column's azimuth is the circular mean of its finite points'; a column with none takes its
        nearest such column's plus the sweep's step per column times their distance in columns (a
        spinning sensor sweeps its columns at an even pace). With fewer than two columns holding a
        finite point no azimuth can be told and no no-return is kept.

        Examples:
            >>> azimuth = np.radians(45.0 * np.arange(8))  # one ring of 8 columns, 45° apart
            >>> ring = np.stack([np.cos(azimuth), np.sin(azimuth), np.zeros(8)], -1)[None]
            >>> ring[0, 3] = np.nan  # no return at 135°
            >>> cloud = PointCloud.from_organized(0.0, ring, (-1.0, 1.0))
            >>> len(cloud.points), np.degrees(cloud.no_return_azimuths).round(6)
            (7, array([135.]))
        """
        grid = np.asarray(grid, dtype=np.float32)
        if grid.ndim != 3 or grid.shape[-1] != 3:
            raise ValueError(f"an organized cloud is [rings, columns, 3], got {grid.shape}")
        finite = np.isfinite(grid).all(axis=-1)
        flat, keep = grid.reshape(-1, 3), finite.reshape(-1)
        in_band = keep & (flat[:, 2] >= height_band[0]) & (flat[:, 2] <= height_band[1])
        no_return = ~finite.all(axis=0)
        azimuths = _column_azimuths(grid, finite)
        told = no_return & np.isfinite(azimuths)
        return cls(stamp, flat[in_band], frame_id, no_return_azimuths=azimuths[told])

    def levelled(self, rotation: tuple[float, float, float, float], height_band: tuple[float, float]) -> PointCloud:
        """The cloud of a sensor mounted tilted, turned level, then cut to ``height_band``: its points rotated
        by the mount's roll and pitch (``rotation``, the sensor frame's quaternion x, y, z, w in the base
        frame; its heading is kept, as :attr:`mount` carries it), then only those with
        ``height_band[0] <= z <= height_band[1]`` (metres about the sensor, along gravity) kept. An
        untilted mount leaves the points as they are, so the band is then the sensor frame's. The
        no-return azimuths are kept as they are (a column's azimuth moves little under a small tilt).

        Examples:
            >>> tilted = (0.0, np.sin(np.radians(10)), 0.0, np.cos(np.radians(10)))  # pitched 20° down
            >>> ahead = np.array([[np.cos(np.radians(20)), 0.0, np.sin(np.radians(20))]], np.float32)  # 20° up: level in the base frame
            >>> PointCloud(0.0, ahead).levelled(tilted, (-0.1, 0.1)).points.round(6)
            array([[1., 0., 0.]], dtype=float32)
        """
        qx, qy, qz, qw = (float(v) for v in rotation)
        norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not np.isfinite(norm) or norm < 1e-9:
            raise ValueError(f"the mount's rotation must be a finite non-zero quaternion, got {rotation}")
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
        matrix = np.array([
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ])
        yaw = np.arctan2(matrix[1, 0], matrix[0, 0])
        c, s = np.cos(yaw), np.sin(yaw)
        level = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ matrix  # the base rotation less its heading
        points = (np.asarray(self.points, dtype=np.float64).reshape(-1, 3) @ level.T).astype(np.float32)
        keep = (points[:, 2] >= height_band[0]) & (points[:, 2] <= height_band[1])
        return replace(self, points=points[keep])


@dataclass(frozen=True)
class Pose2D:
    """The robot's planar pose at ``stamp`` (from Odometry, TF or a CARMEN line)."""

    stamp: float
    x: float
    y: float
    yaw: float
    frame_id: str = "odom"
    child_frame_id: str = "base_link"

    def as_array(self) -> np.ndarray:
        """float32 [3]: x, y, yaw."""
        return np.array([self.x, self.y, self.yaw], dtype=np.float32)

    def to_world(self, local_xy: np.ndarray) -> np.ndarray:
        """float64 [..., 2]: points given in this pose's frame (x ahead, y left) [..., 2], in its parent frame.

        Examples:
            >>> Pose2D(0.0, 1.0, 2.0, np.pi / 2).to_world(np.array([[1.0, 0.0], [0.0, 1.0]])).round(6) + 0.0
            array([[1., 3.],
                   [0., 2.]])
        """
        xy = np.asarray(local_xy, dtype=np.float64)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([self.x + c * xy[..., 0] - s * xy[..., 1], self.y + s * xy[..., 0] + c * xy[..., 1]], axis=-1)

    def to_local(self, world_xy: np.ndarray) -> np.ndarray:
        """float64 [..., 2]: parent-frame points [..., 2] in this pose's frame (x ahead, y left); :meth:`to_world`'s inverse."""
        xy = np.asarray(world_xy, dtype=np.float64)
        dx, dy = xy[..., 0] - self.x, xy[..., 1] - self.y
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)

    def then(self, mount: tuple[float, float, float], child_frame_id: str) -> Pose2D:
        """The pose of a frame mounted at ``mount`` (x, y, yaw in this pose's child frame)."""
        x, y, yaw = mount
        if x == y == yaw == 0.0:
            return self
        heading = float(np.arctan2(np.sin(self.yaw + yaw), np.cos(self.yaw + yaw)))
        world_x, world_y = self.to_world(np.array([x, y]))
        return Pose2D(self.stamp, float(world_x), float(world_y), heading, self.frame_id, child_frame_id)


@dataclass(frozen=True)
class CameraFrame:
    """A camera image: ``image`` uint8 [H, W, 3] RGB (mono images are repeated)."""

    stamp: float
    image: np.ndarray
    frame_id: str = "camera"


@dataclass(frozen=True)
class Detection:
    """One detected object: a stable id, a label, and its world position."""

    object_id: int
    label: str = "object"
    x: float = float("nan")
    y: float = float("nan")


@dataclass(frozen=True)
class Detections:
    """The objects detected at ``stamp`` (JSON channel ``/exploration/detections``)."""

    stamp: float
    objects: tuple[Detection, ...] = ()


@dataclass(frozen=True)
class Decision:
    """A global-planner decision (JSON channel ``/exploration/decision``).

    ``candidates`` float32 [K, F] (robot frame, features in
    :data:`opere_rl.keys.CANDIDATE_FEATURES` order), ``mask`` bool [K],
    ``action`` the chosen index, ``probs`` float32 [K] the behaviour policy's
    probabilities (empty where not logged).

    A decision with ``end`` set ("terminated" or "truncated") marks the final
    state of an episode: no action is taken there (``action`` is -1).
    """

    stamp: float
    candidates: np.ndarray
    mask: np.ndarray
    action: int
    probs: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    end: str | None = None

    def __post_init__(self) -> None:
        if self.end not in (None, "terminated", "truncated"):
            raise ValueError(f"Decision.end must be None, 'terminated' or 'truncated', got {self.end!r}")

    @property
    def action_log_prob(self) -> float:
        """log π_B(action), NaN where the probabilities were not logged."""
        if self.probs.size == 0:
            return float("nan")
        return float(np.log(max(float(self.probs[self.action]), 1e-38)))


@dataclass(frozen=True)
class OccupancyMap:
    """A map snapshot (``nav_msgs/msg/OccupancyGrid`` semantics).

    ``data`` int8 [H, W], row-major from the origin: -1 unknown, 0..100
    occupancy probability in percent. ``origin`` is the world (x, y) of cell
    (0, 0)'s corner, ``resolution`` metres per cell.
    """

    stamp: float
    resolution: float
    origin: tuple[float, float]
    data: np.ndarray
    frame_id: str = "map"


SensorMessage = Union[LaserScan, PointCloud, Pose2D, CameraFrame, Detections, Decision, OccupancyMap]
SensorStream = Iterator[SensorMessage]


def _column_azimuths(grid: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """float64 [columns]: each column's azimuth in [-π, π] (see :meth:`PointCloud.from_organized`); NaN
    throughout when fewer than two columns hold a finite point.

    The sweep's step per column is the median wrapped difference between neighbouring observed columns
    (over their index gap where no two are adjacent); a column without a finite point takes its nearest
    observed column's azimuth plus that step times their index difference."""
    x = np.where(finite, grid[..., 0], 0.0).astype(np.float64)
    y = np.where(finite, grid[..., 1], 0.0).astype(np.float64)
    norm = np.hypot(x, y)
    scale = np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0)
    sum_x, sum_y = (x * scale).sum(axis=0), (y * scale).sum(axis=0)
    seen = np.flatnonzero(np.hypot(sum_x, sum_y) > 1e-9)
    if len(seen) < 2:
        return np.full(grid.shape[1], np.nan)
    observed = np.arctan2(sum_y[seen], sum_x[seen])
    gaps = np.diff(seen)
    steps = np.angle(np.exp(1j * np.diff(observed))) / gaps
    step = float(np.median(steps[gaps == 1] if (gaps == 1).any() else steps))
    columns = np.arange(grid.shape[1])
    after = np.searchsorted(seen, columns).clip(1, len(seen) - 1)  # seen[after - 1] <= column <= seen[after], inside
    nearest = np.where(columns - seen[after - 1] <= seen[after] - columns, after - 1, after)
    azimuths = observed[nearest] + step * (columns - seen[nearest])
    return np.angle(np.exp(1j * azimuths))
