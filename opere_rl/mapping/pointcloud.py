"""3D LiDAR points → a planar scan (the ROS ``pointcloud_to_laserscan`` reduction)."""

from __future__ import annotations

import numpy as np

from opere_rl.messages import LaserScan, PointCloud


def pointcloud_to_scan(cloud: PointCloud, *, beams: int = 720, range_min: float = 0.1, range_max: float = 30.0) -> LaserScan:
    """Bin a cloud's points (already cut to a height band) by azimuth; each
    beam reads its nearest point's horizontal range.

    Beams cover [-π, π) in ``beams`` equal steps. A beam whose points all lie
    beyond ``range_max`` (or closer than ``range_min``, at least one beyond),
    or that holds only a no-return ray (``cloud.no_return_azimuths``: an
    organized cloud's NaN points), reads +inf (no return within range, REP
    117); one whose points all lie closer than ``range_min`` reads -inf, and
    a beam with no point and no no-return at all reads NaN: no beam was there
    (a sensor with fewer columns than ``beams`` leaves bins empty, and an
    unorganized cloud carries no point for a ray without a return), so the
    map learns nothing along it.
    """
    points = np.asarray(cloud.points, dtype=np.float64).reshape(-1, 3)
    distance = np.hypot(points[:, 0], points[:, 1])
    finite = np.isfinite(distance)
    azimuth = np.arctan2(points[finite, 1], points[finite, 0])
    distance = distance[finite]
    increment = 2 * np.pi / beams
    beam = _bins(azimuth, increment, beams)
    counts = np.bincount(beam, minlength=beams)
    beyond = np.bincount(beam, weights=distance > range_max, minlength=beams) > 0
    beyond[_bins(np.asarray(cloud.no_return_azimuths, dtype=np.float64), increment, beams)] = True
    usable = (distance >= range_min) & (distance <= range_max)
    nearest = np.full(beams, np.inf)
    np.minimum.at(nearest, beam[usable], distance[usable])
    ranges = np.full(beams, np.nan)
    ranges[counts > 0] = -np.inf  # every point closer than range_min, unless ...
    ranges[beyond] = np.inf  # ... one lies beyond range_max, unless ...
    hit = np.isfinite(nearest)
    ranges[hit] = nearest[hit]  # ... one lies in range: the nearest
    return LaserScan(
        stamp=cloud.stamp,
        angle_min=-np.pi + increment / 2,
        angle_increment=increment,
        range_min=range_min,
        range_max=range_max,
        ranges=ranges.astype(np.float32),
        frame_id=cloud.frame_id,
        mount=cloud.mount,
    )


def _bins(azimuth: np.ndarray, increment: float, beams: int) -> np.ndarray:
    """int64: the beam index of each azimuth (rad) in [-π, π]."""
    return np.clip(np.floor((azimuth + np.pi) / increment).astype(np.int64), 0, beams - 1)
