"""The 3D LiDAR reduction (opere_rl.mapping.pointcloud) against planar scans of the same geometry."""

from __future__ import annotations

import numpy as np
import pytest

from opere_rl.messages import LaserScan, PointCloud, Pose2D
from opere_rl.mapping.pointcloud import pointcloud_to_scan
from opere_rl.mapping.state import ExplorationMapper, MappingOptions

ROOM = (-2.46, 3.53, -1.47, 2.54)  # x min, x max, y min, y max (m): walls nearer than no_return_free_m = 5 m,
# off the 0.1 m cell boundaries (a wall on one puts each beam end in either cell by a rounding)
RINGS = (-0.3, 0.0, 0.3, 0.6, 1.0)  # ring heights inside the default height band (m)
OFFSET = 0.0123  # azimuth of the first column (rad)


def wall_distance(azimuth: np.ndarray) -> np.ndarray:
    """Horizontal distance from the origin to the room's walls along ``azimuth`` (hand geometry)."""
    x_min, x_max, y_min, y_max = ROOM
    c, s = np.cos(azimuth), np.sin(azimuth)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, x_max / c, np.where(c < 0, x_min / c, np.inf))
        ty = np.where(s > 0, y_max / s, np.where(s < 0, y_min / s, np.inf))
    return np.minimum(tx, ty)


def columns(count: int) -> np.ndarray:
    return OFFSET + 2 * np.pi * np.arange(count) / count


def ring_cloud(count: int) -> PointCloud:
    """A spinning LiDAR's sweep of the room: ``count`` columns per ring, every ring hitting the walls."""
    azimuth = columns(count)
    distance = wall_distance(azimuth)
    points = [np.stack([distance * np.cos(azimuth), distance * np.sin(azimuth), np.full(count, z)], 1) for z in RINGS]
    return PointCloud(0.0, np.concatenate(points).astype(np.float32))


def planar_scan(count: int) -> LaserScan:
    """The LaserScan of the same sensor: one beam per column."""
    return LaserScan(0.0, OFFSET, 2 * np.pi / count, 0.1, 30.0, wall_distance(columns(count)).astype(np.float32))


def lidar_cells(scan: LaserScan) -> int:
    mapper = ExplorationMapper(MappingOptions())
    mapper.observe_scan(scan, Pose2D(0.0, 0.0, 0.0, 0.0))
    return int(np.count_nonzero(mapper.grid.lidar_seen))


@pytest.mark.parametrize("count", [64, 256, 512, 1024, 2048])
def test_clouds_of_any_density_cover_what_the_planar_scan_covers(count):
    """Same LiDAR-covered cells within 2 % as the LaserScan of as many beams as the reduction keeps
    (the sensor's columns, at most its 720 bins): coarser clouds leave bins empty, and an empty bin is no
    beam (NaN), not a no-return that would clear 5 m of free space through the walls."""
    reduced = pointcloud_to_scan(ring_cloud(count))
    expected = lidar_cells(planar_scan(min(count, 720)))
    assert abs(lidar_cells(reduced) - expected) <= 0.02 * expected
    if count < 720:
        assert np.isnan(reduced.ranges).sum() == 720 - count  # one occupied bin per column
        assert not np.isinf(reduced.ranges).any()


def test_empty_bins_as_no_returns_would_clear_through_the_walls():
    """The check above can fail: reading the coarse cloud's empty bins as +inf adds the cells past the walls."""
    reduced = pointcloud_to_scan(ring_cloud(512))
    as_no_return = LaserScan(0.0, reduced.angle_min, reduced.angle_increment, reduced.range_min, reduced.range_max,
                             np.where(np.isnan(reduced.ranges), np.inf, reduced.ranges))
    assert lidar_cells(as_no_return) > 1.2 * lidar_cells(planar_scan(512))


def test_bins_read_the_nearest_return_no_return_too_close_or_no_beam():
    points = np.array(
        [
            [2.0, 0.1, 0.0], [1.0, 0.0, 0.5],  # bin 2 ([0, 90°)): nearest in range, 1.0
            [-0.1, 40.0, 0.0], [-0.01, 0.02, 0.0],  # bin 3 ([90°, 180°)): beyond range_max and too close: no return, +inf
            [-0.02, -0.05, 0.0],  # bin 0 ([-180°, -90°)): only too close, -inf; bin 1 empty: NaN
            [np.nan, 1.0, 0.0],  # not a point
        ],
        dtype=np.float32,
    )
    scan = pointcloud_to_scan(PointCloud(0.0, points), beams=4, range_min=0.1, range_max=30.0)
    np.testing.assert_array_equal(scan.ranges, np.array([-np.inf, np.nan, 1.0, np.inf], np.float32))
