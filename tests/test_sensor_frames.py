"""Scans whose frame is not the robot's base frame: a laser mounted 0.3 m ahead and turned 0.5 rad,
placed by TF ``base_link -> laser`` (on /tf_static), is mapped from its own pose."""

from __future__ import annotations

import math

import numpy as np
from mcap.writer import Writer

from opere_rl.io import ros2_msgs
from opere_rl.io.mcap import TopicMap, iter_sensor_stream
from opere_rl.messages import LaserScan, Pose2D
from opere_rl.io.trajectories import SensorState

ROOM = (-3.04, 4.03, -2.47, 3.06)  # walls (x min, x max, y min, y max), off the 0.1 m cell boundaries
MOUNT = (0.3, 0.0, 0.5)  # laser in base_link: x, y, yaw
ROBOT = [(0.0, 0.0, 0.0), (0.5, 0.2, 0.7), (1.0, -0.4, 2.0), (-0.8, 1.0, -2.5)]  # map -> base_link at 1 Hz
BEAMS = 360


def wall_distance(x: float, y: float, azimuth: np.ndarray) -> np.ndarray:
    """Distance from (x, y) inside the room to its walls along ``azimuth`` (hand geometry)."""
    x_min, x_max, y_min, y_max = ROOM
    c, s = np.cos(azimuth), np.sin(azimuth)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (x_max - x) / c, np.where(c < 0, (x_min - x) / c, np.inf))
        ty = np.where(s > 0, (y_max - y) / s, np.where(s < 0, (y_min - y) / s, np.inf))
    return np.minimum(tx, ty)


def sensor_pose(robot: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, yaw = robot
    mx, my, myaw = MOUNT
    return x + math.cos(yaw) * mx - math.sin(yaw) * my, y + math.sin(yaw) * mx + math.cos(yaw) * my, yaw + myaw


def laser_scan(stamp: float, frame_id: str, pose: tuple[float, float, float]) -> LaserScan:
    """The room as a laser at world ``pose`` sees it, beams over a full turn in its own frame."""
    increment = 2 * math.pi / BEAMS
    angles = -math.pi + increment * np.arange(BEAMS, dtype=np.float64)
    ranges = wall_distance(pose[0], pose[1], pose[2] + angles)
    return LaserScan(stamp, -math.pi, increment, 0.1, 30.0, ranges.astype(np.float32), frame_id)


def mounted_log(path) -> str:
    """/tf_static base_link -> laser, /tf map -> base_link, /scan in the laser frame (ROS 2 CDR)."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2")
        ids = {}
        for topic, type_name in (("/tf_static", ros2_msgs.TF_MESSAGE), ("/tf", ros2_msgs.TF_MESSAGE), ("/scan", ros2_msgs.LASER_SCAN)):
            schema = ids.get(type_name) or writer.register_schema(type_name, "ros2msg", ros2_msgs.MESSAGE_DEFINITIONS[type_name].encode())
            ids[type_name] = schema
            ids[topic] = writer.register_channel(topic, "cdr", schema)
        mount = Pose2D(0.0, *MOUNT, "base_link", "laser")
        writer.add_message(ids["/tf_static"], log_time=1, publish_time=1, data=ros2_msgs.encode_tf_message(mount, 1))
        for second, robot in enumerate(ROBOT, start=1):
            ns = second * 1_000_000_000
            pose = Pose2D(float(second), *robot, "map", "base_link")
            writer.add_message(ids["/tf"], log_time=ns, publish_time=ns, data=ros2_msgs.encode_tf_message(pose, ns))
            scan = laser_scan(float(second), "laser", sensor_pose(robot))
            writer.add_message(ids["/scan"], log_time=ns + 1, publish_time=ns + 1, data=ros2_msgs.encode_laser_scan(scan, ns + 1))
        writer.finish()
    return path


TOPICS = TopicMap(scan="/scan", odom=None, tf="/tf")


def test_scans_carry_their_mount_from_tf(tmp_path):
    scans = [m for m in iter_sensor_stream(mounted_log(tmp_path / "mounted.mcap"), TOPICS) if isinstance(m, LaserScan)]
    assert len(scans) == len(ROBOT)
    for scan in scans:
        assert scan.frame_id == "laser"
        np.testing.assert_allclose(scan.mount, MOUNT, atol=1e-12)


def test_the_map_is_the_same_scan_taken_with_the_robot_where_the_sensor_is(tmp_path):
    """Mapped through the mount, the log gives the map of the same scans expressed in a base frame at the
    sensor's pose; and its walls are where the room's are (the mount ignored, they are not)."""
    mounted = SensorState()
    for message in iter_sensor_stream(mounted_log(tmp_path / "mounted.mcap"), TOPICS):
        mounted.feed(message)
    reference = SensorState()
    for second, robot in enumerate(ROBOT, start=1):
        reference.feed(Pose2D(float(second), *sensor_pose(robot), "map", "base_link"))
        reference.feed(laser_scan(float(second), "base_link", sensor_pose(robot)))
    got, expected = mounted.mapper.grid, reference.mapper.grid
    assert got.shape == expected.shape and np.array_equal(got.origin, expected.origin)
    assert np.count_nonzero(got.lidar_seen != expected.lidar_seen) <= 0.001 * np.count_nonzero(expected.lidar_seen)
    assert np.count_nonzero(got.occupied() != expected.occupied()) <= 0.01 * np.count_nonzero(expected.occupied())

    def off_the_walls(grid) -> float:
        """Largest distance (m) of an occupied cell's centre from the nearest wall."""
        rows, cols = np.nonzero(grid.occupied())
        x, y = grid.cell_centres(rows, cols)
        x_min, x_max, y_min, y_max = ROOM
        return float(np.max(np.minimum.reduce([abs(x - x_min), abs(x - x_max), abs(y - y_min), abs(y - y_max)])))

    assert off_the_walls(got) <= 0.1 * math.sqrt(0.5) + 1e-9  # a hit cell holds the wall
    ignored = SensorState()
    for message in iter_sensor_stream(mounted_log(tmp_path / "mounted.mcap"), TOPICS):
        ignored.feed(message if not isinstance(message, LaserScan) else LaserScan(**{**message.__dict__, "mount": (0.0, 0.0, 0.0)}))
    assert off_the_walls(ignored.mapper.grid) > 0.3
