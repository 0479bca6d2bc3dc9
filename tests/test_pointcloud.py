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


def wall_distance(azimuth: np.ndarray, room: tuple[float, float, float, float] = ROOM) -> np.ndarray:
    """Horizontal distance from the origin to the room's walls along ``azimuth`` (hand geometry; a wall
    at ±inf is no wall: +inf)."""
    x_min, x_max, y_min, y_max = room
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


OPEN_ROOM = (ROOM[0], np.inf, ROOM[2], np.inf)  # no walls on the +x and +y sides
SENSOR_RANGE = 8.0  # m: a ray finding no wall nearer comes back with nothing (short: few long grazing rays)


def organized_sweep(count: int, room=OPEN_ROOM) -> np.ndarray:
    """float32 [rings, count, 3]: an organized sweep (Ouster/Velodyne layout) of ``room``, NaN where a ray
    finds no wall within SENSOR_RANGE, the columns sweeping clockwise from OFFSET as Ouster's do."""
    azimuth = OFFSET - 2 * np.pi * np.arange(count) / count
    distance = wall_distance(azimuth, room)
    distance[distance > SENSOR_RANGE] = np.inf
    rings = [np.stack([distance * np.cos(azimuth), distance * np.sin(azimuth), np.full(count, z)], 1) for z in RINGS]
    grid = np.stack(rings).astype(np.float32)
    grid[~np.isfinite(grid).all(axis=-1)] = np.nan
    return grid


def open_planar_scan(count: int) -> LaserScan:
    """The LaserScan of the same sweep: +inf (no return, REP 117) where the room is open."""
    azimuth = OFFSET - 2 * np.pi * np.arange(count)[::-1] / count  # increasing, as a scan's beams are
    distance = wall_distance(azimuth, OPEN_ROOM)
    distance[distance > SENSOR_RANGE] = np.inf
    return LaserScan(0.0, azimuth[0], 2 * np.pi / count, 0.1, SENSOR_RANGE, distance.astype(np.float32))


@pytest.mark.parametrize("count", [512, 1024, 2048])
def test_an_organized_clouds_no_returns_clear_what_the_planar_scans_do(count):
    """The NaN points of an organized cloud are rays that found nothing: their bins read +inf, and the map
    clears along them what the LaserScan's +inf beams clear; dropped (an unorganized reading) the open side
    would stay unknown."""
    organized = PointCloud.from_organized(0.0, organized_sweep(count), (-1.0, 2.0))
    expected = lidar_cells(open_planar_scan(min(count, 720)))  # as many beams as the reduction keeps
    assert abs(lidar_cells(pointcloud_to_scan(organized)) - expected) <= 0.02 * expected
    dropped = PointCloud(0.0, organized.points)
    assert lidar_cells(pointcloud_to_scan(dropped)) < 0.8 * expected
    if count < 720:  # the coarse sweep's empty bins stay "no beam"
        assert np.isnan(pointcloud_to_scan(organized).ranges).sum() == 720 - count


def test_column_azimuths_of_columns_without_a_single_return_come_from_the_sweep():
    """A column whose rays all found nothing has no point to take its azimuth from: the sweep's pace gives it."""
    grid = organized_sweep(64)
    no_return = np.flatnonzero(np.isnan(grid[0, :, 0]))
    assert len(no_return) > 3  # whole columns without a return
    cloud = PointCloud.from_organized(0.0, grid, (-1.0, 2.0))
    truth = OFFSET - 2 * np.pi * no_return / 64
    np.testing.assert_allclose(np.angle(np.exp(1j * (cloud.no_return_azimuths - truth))), 0.0, atol=1e-5)
    assert len(cloud.points) == np.isfinite(grid).all(axis=-1).sum()


def test_an_organized_cloud_with_a_single_observed_column_keeps_no_no_returns():
    grid = np.full((2, 8, 3), np.nan, np.float32)
    grid[:, 0] = [1.0, 0.0, 0.0]
    cloud = PointCloud.from_organized(0.0, grid, (-1.0, 1.0))
    assert len(cloud.points) == 2 and cloud.no_return_azimuths.size == 0
    with pytest.raises(ValueError, match="rings, columns, 3"):
        PointCloud.from_organized(0.0, grid.reshape(-1, 3), (-1.0, 1.0))
