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


# --- a 3D LiDAR mounted raised and tilted -----------------------------------------------------------------
TILTED_AT = (0.3, 0.0, 0.6)  # lidar in base_link: x, y, z (m)
TILT = (np.radians(4.0), np.radians(15.0), 0.5)  # roll, pitch (nose down), yaw (rad)
CEILING_M = 2.5


def tilted_sweep(origin: np.ndarray, rotation) -> np.ndarray:
    """float32 [rings · columns, 3]: a 5-ring sweep in the sensor frame (elevations −10°…10°, 720 columns)
    of the room, its floor (z = 0) and ceiling, from a sensor at world ``origin`` turned by ``rotation``."""
    elevation, azimuth = np.meshgrid(np.radians([-10.0, -5.0, 0.0, 5.0, 10.0]), np.linspace(-np.pi, np.pi, 720, endpoint=False), indexing="ij")
    rays = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1).reshape(-1, 3)
    world = rotation.apply(rays)
    x_min, x_max, y_min, y_max = ROOM
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = [np.where(world[:, k] > 0, (high - origin[k]) / world[:, k], np.where(world[:, k] < 0, (low - origin[k]) / world[:, k], np.inf))
                 for k, (low, high) in enumerate(((x_min, x_max), (y_min, y_max), (0.0, CEILING_M)))]
    return (np.minimum.reduce(steps)[:, None] * rays).astype(np.float32)  # the hit, seen from the sensor


def tilted_log(path) -> tuple[str, np.ndarray, float]:
    """/tf_static base_link -> lidar (raised, rolled, pitched, turned), /tf map -> base_link, one PointCloud2, written
    by mcap_ros2's own encoder; with the sensor's world position and heading."""
    from mcap_ros2.writer import Writer
    from scipy.spatial.transform import Rotation

    from opere_rl.io.ros2_msgs import definition

    robot = (0.4, -0.3, 0.2)
    mount = Rotation.from_euler("ZYX", [TILT[2], TILT[1], TILT[0]])  # yaw, then pitch, then roll, about the moving axes
    base = Rotation.from_euler("z", robot[2])
    origin = np.array([robot[0], robot[1], 0.0]) + base.apply(TILTED_AT)
    points = tilted_sweep(origin, base * mount)
    qx, qy, qz, qw = mount.as_quat()
    stamp = {"sec": 1, "nanosec": 0}
    with open(path, "wb") as file:
        writer = Writer(file)
        tf = writer.register_msgdef("tf2_msgs/msg/TFMessage", definition("tf2_msgs/msg/TFMessage"))
        cloud = writer.register_msgdef("sensor_msgs/msg/PointCloud2", definition("sensor_msgs/msg/PointCloud2"))

        def transform(parent, child, xyz, q):
            return {"header": {"stamp": stamp, "frame_id": parent}, "child_frame_id": child, "transform": {
                "translation": dict(zip("xyz", map(float, xyz))), "rotation": dict(zip("xyzw", map(float, q)))}}

        writer.write_message("/tf_static", tf, {"transforms": [transform("base_link", "lidar", TILTED_AT, (qx, qy, qz, qw))]},
                             log_time=1, publish_time=1)
        writer.write_message("/tf", tf, {"transforms": [transform("map", "base_link", (robot[0], robot[1], 0.0), base.as_quat())]},
                             log_time=10**9, publish_time=10**9)
        writer.write_message("/points", cloud, {
            "header": {"stamp": stamp, "frame_id": "lidar"}, "height": 1, "width": len(points),
            "fields": [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")],
            "is_bigendian": False, "point_step": 12, "row_step": 12 * len(points), "data": points.tobytes(), "is_dense": True},
            log_time=10**9 + 1, publish_time=10**9 + 1)
        writer.finish()
    return path, origin, robot[2] + TILT[2]


def test_a_tilted_3d_lidar_is_levelled_before_its_height_band(tmp_path):
    """A 3D LiDAR 0.6 m up, pitched 15° down and rolled 4°: once levelled (TF's full rotation), its
    height band (−0.5, 1.5 m about the sensor) drops the floor and the ceiling and its reduced scan is the
    room's walls as a level laser at the sensor's position sees them (hand geometry). Cut in the sensor's
    own tilted frame instead, as before, the floor comes through as walls."""
    from scipy.spatial.transform import Rotation

    from opere_rl.mapping.pointcloud import pointcloud_to_scan
    from opere_rl.messages import PointCloud

    path, origin, heading = tilted_log(tmp_path / "tilted.mcap")
    clouds = [m for m in iter_sensor_stream(path, TopicMap(scan="/points", odom=None, tf="/tf")) if isinstance(m, PointCloud)]
    assert len(clouds) == 1 and clouds[0].frame_id == "lidar"
    np.testing.assert_allclose(clouds[0].mount, (TILTED_AT[0], TILTED_AT[1], TILT[2]), atol=1e-9)

    def wall_error(scan) -> np.ndarray:
        hit = np.isfinite(scan.ranges)
        return np.abs(scan.ranges[hit] - wall_distance(origin[0], origin[1], heading + scan.angles[hit]))

    levelled = wall_error(pointcloud_to_scan(clouds[0]))
    assert len(levelled) >= 700 and np.median(levelled) < 0.01 and np.quantile(levelled, 0.99) < 0.1
    raw = tilted_sweep(origin, Rotation.from_euler("ZYX", [heading, TILT[1], TILT[0]]))  # the same sweep, as logged
    in_sensor_band = raw[(raw[:, 2] >= -0.5) & (raw[:, 2] <= 1.5)]
    unlevelled = wall_error(pointcloud_to_scan(PointCloud(1.0, in_sensor_band, "lidar")))
    assert np.mean(unlevelled > 0.3) > 0.2  # the floor (and the tilt) read as obstacles
