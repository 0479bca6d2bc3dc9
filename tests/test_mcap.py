"""Tests of opere_rl.io.mcap and opere_rl.io.ros2_msgs.

Files are checked against independent references: mcap_ros2's generic CDR
encoder/decoder (byte for byte), mcap's own reader (chunk layout), and hand
computed values (TF composition, height band, image channels).
"""

from __future__ import annotations

import contextlib
import math
import signal
import struct
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import IndexType
from mcap.writer import Writer as RawMcapWriter
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from opere_rl.errors import OpereError
from opere_rl.keys import NUM_CANDIDATE_FEATURES
from opere_rl.io import ros2_msgs
from opere_rl.io.mcap import (
    DEFAULT_TOPICS,
    McapSensorWriter,
    ReadStats,
    TopicMap,
    iter_sensor_stream,
    list_topics,
    ns_to_stamp,
    stamp_to_ns,
    write_mcap,
)
from opere_rl.messages import CameraFrame, Decision, Detection, Detections, LaserScan, OccupancyMap, PointCloud, Pose2D

T0 = 1_700_000_000.0  # a Unix time: float64 is coarser than 1 ns here, so stamps round-trip exactly


# -- helpers -----------------------------------------------------------------


def same(a, b) -> bool:
    """Dataclass equality, arrays compared by dtype, shape and bytes, NaN equal to NaN."""
    if type(a) is not type(b):
        return False
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not isinstance(y, np.ndarray) or x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif isinstance(x, tuple) and x and hasattr(x[0], "__dataclass_fields__"):
            if len(x) != len(y) or not all(same(p, q) for p, q in zip(x, y)):
                return False
        elif x != y and not (isinstance(x, float) and math.isnan(x) and math.isnan(y)):
            return False
    return True


def same_list(xs: list, ys: list) -> bool:
    return len(xs) == len(ys) and all(same(x, y) for x, y in zip(xs, ys))


def f32(value: float) -> float:
    return float(np.float32(value))


def scan(stamp: float, beams: int = 16, seed: int = 0) -> LaserScan:
    ranges = np.random.default_rng(seed).uniform(0.2, 20.0, beams).astype(np.float32)
    ranges[1], ranges[2] = np.nan, np.inf
    return LaserScan(stamp, f32(-math.pi / 2), f32(math.pi / 180), f32(0.1), f32(30.0), ranges, "laser")


def header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}, "frame_id": frame_id}


def quaternion(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


@contextlib.contextmanager
def time_limit(seconds: float):
    """Fail (rather than hang) when the block runs longer than ``seconds``."""

    def expire(signum, frame):
        raise TimeoutError(f"took longer than {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def read_or_error(path: Path, **options) -> list | OpereError:
    """All messages of ``path``, or the OpereError reading raised (which must name the file)."""
    try:
        return list(iter_sensor_stream(path, **options))
    except OpereError as error:
        assert path.name in str(error)
        return error


def ros2_file(path: Path, messages: list[tuple[str, str, dict, int]]) -> Path:
    """An MCAP written by mcap_ros2's own encoder: (topic, type, message dict, log time ns) each."""
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream)
        schemas = {}
        for topic, type_name, message, log_time in messages:
            if type_name not in schemas:
                schemas[type_name] = writer.register_msgdef(type_name, ros2_msgs.MESSAGE_DEFINITIONS[type_name])
            writer.write_message(topic, schemas[type_name], message, log_time=log_time, publish_time=log_time)
        writer.finish()
    return path


def scan_dict(stamp_ns: int, ranges: list[float]) -> dict:
    return {
        "header": header(stamp_ns, "laser"),
        "angle_min": -1.0,
        "angle_max": 1.0,
        "angle_increment": 0.5,
        "time_increment": 0.0,
        "scan_time": 0.0,
        "range_min": 0.0,
        "range_max": 10.0,
        "ranges": ranges,
        "intensities": [],
    }


def pose_dict(x: float, y: float, orientation: dict) -> dict:
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": orientation}


def odometry_dict(stamp_ns: int, x: float, y: float, yaw: float) -> dict:
    zero3 = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {
        "header": header(stamp_ns, "odom"),
        "child_frame_id": "base_link",
        "pose": {"pose": pose_dict(x, y, quaternion(yaw)), "covariance": [0.0] * 36},
        "twist": {"twist": {"linear": zero3, "angular": zero3}, "covariance": [0.0] * 36},
    }


def every_type_stream() -> list:
    """One message of each type the writer handles, stamps in time order."""
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    grid = rng.integers(-1, 101, (5, 7)).astype(np.int8)
    candidates = rng.normal(size=(3, 6)).astype(np.float32)
    return [
        scan(T0, seed=1),
        Pose2D(T0 + 0.05, 1.25, -3.5, 2.0, "odom", "base_footprint"),
        Pose2D(T0 + 0.1, -0.1, 0.2, -math.pi, "odom", "base_link"),
        CameraFrame(T0 + 0.15, image, "camera"),
        OccupancyMap(T0 + 0.2, f32(0.05), (-12.5, 3.25), grid, "map"),
        Decision(T0 + 0.25, candidates, np.array([True, False, True]), 2, np.array([0.25, np.nan, 0.75], np.float32)),
        Decision(T0 + 0.3, np.zeros((0, NUM_CANDIDATE_FEATURES), np.float32), np.zeros(0, bool), 0),
        Detections(T0 + 0.35, (Detection(4, "survivor", 1.5, -2.0), Detection(9))),
        Detections(T0 + 0.4),
        scan(T0 + 0.45, seed=2),
    ]


# -- message definitions and CDR layout ----------------------------------------


def test_definitions_are_the_standard_ros2_texts():
    odometry = ros2_msgs.MESSAGE_DEFINITIONS[ros2_msgs.ODOMETRY]
    assert odometry.startswith("std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n")
    sections = odometry.split("=" * 80 + "\n")
    names = [section.splitlines()[0] for section in sections[1:]]
    assert names == [
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
        "MSG: geometry_msgs/PoseWithCovariance",
        "MSG: geometry_msgs/Pose",
        "MSG: geometry_msgs/Point",
        "MSG: geometry_msgs/Quaternion",
        "MSG: geometry_msgs/TwistWithCovariance",
        "MSG: geometry_msgs/Twist",
        "MSG: geometry_msgs/Vector3",
    ]
    assert "uint8 FLOAT32=7\n" in ros2_msgs.MESSAGE_DEFINITIONS[ros2_msgs.POINT_CLOUD2]
    assert "MSG: nav_msgs/MapMetaData\n" in ros2_msgs.MESSAGE_DEFINITIONS[ros2_msgs.OCCUPANCY_GRID]
    assert "MSG: geometry_msgs/Transform\n" in ros2_msgs.MESSAGE_DEFINITIONS[ros2_msgs.TF_MESSAGE]


def _reference_codec(type_name: str):
    text = ros2_msgs.MESSAGE_DEFINITIONS[type_name]
    return serialize_dynamic(type_name, text)[type_name], generate_dynamic(type_name, text)[type_name]


STAMP_NS = 1_234_567_890_123_456_789


def test_encoders_match_mcap_ros2_byte_for_byte():
    ranges = np.array([1.5, np.nan, np.inf, 3.25], np.float32)
    encode, _ = _reference_codec(ros2_msgs.LASER_SCAN)
    limits = {"angle_min": -1.5, "angle_max": -0.75, "angle_increment": 0.25}
    reference = encode({**scan_dict(STAMP_NS, ranges.tolist()), **limits})
    reference_scan = LaserScan(0.0, -1.5, 0.25, 0.0, 10.0, ranges, "laser")
    assert ros2_msgs.encode_laser_scan(reference_scan, STAMP_NS) == reference

    encode, _ = _reference_codec(ros2_msgs.ODOMETRY)
    z, w = ros2_msgs.yaw_rotation(0.7)
    orientation = {"x": 0.0, "y": 0.0, "z": z, "w": w}
    pose = {"pose": pose_dict(2.5, -3.25, orientation), "covariance": [0.0] * 36}
    reference = encode({**odometry_dict(STAMP_NS, 0.0, 0.0, 0.0), "pose": pose})
    assert ros2_msgs.encode_odometry(Pose2D(0.0, 2.5, -3.25, 0.7, "odom", "base_link"), STAMP_NS) == reference

    points = np.array([[1, 2, 3], [4, 5, 6]], np.float32)
    encode, _ = _reference_codec(ros2_msgs.POINT_CLOUD2)
    reference = encode({
        "header": header(STAMP_NS, "lidar"), "height": 1, "width": 2,
        "fields": [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")],
        "is_bigendian": False, "point_step": 12, "row_step": 24, "data": points.tobytes(), "is_dense": True})
    assert ros2_msgs.encode_point_cloud(PointCloud(0.0, points, "lidar"), STAMP_NS) == reference

    image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
    encode, _ = _reference_codec(ros2_msgs.IMAGE)
    reference = encode({"header": header(STAMP_NS, "cam"), "height": 2, "width": 3, "encoding": "rgb8",
                        "is_bigendian": 0, "step": 9, "data": image.tobytes()})
    assert ros2_msgs.encode_image(CameraFrame(0.0, image, "cam"), STAMP_NS) == reference

    encode, _ = _reference_codec(ros2_msgs.COMPRESSED_IMAGE)
    reference = encode({"header": header(STAMP_NS, "cam"), "format": "png", "data": b"\x89PNG"})
    assert ros2_msgs.encode_compressed_image("cam", STAMP_NS, "png", b"\x89PNG") == reference

    grid = np.array([[-1, 0, 100], [50, -1, 3]], np.int8)
    encode, _ = _reference_codec(ros2_msgs.OCCUPANCY_GRID)
    reference = encode({
        "header": header(STAMP_NS, "map"),
        "info": {"map_load_time": header(STAMP_NS, "")["stamp"], "resolution": 0.05, "width": 3, "height": 2,
                 "origin": {"position": {"x": 1.5, "y": -2.0, "z": 0.0}, "orientation": quaternion(0.0)}},
        "data": grid.ravel().tolist()})
    assert ros2_msgs.encode_occupancy_grid(OccupancyMap(0.0, 0.05, (1.5, -2.0), grid, "map"), STAMP_NS) == reference


def test_decoders_read_mcap_ros2_payloads():
    encode, _ = _reference_codec(ros2_msgs.LASER_SCAN)
    header_ns, decoded = ros2_msgs.decode_laser_scan(encode(scan_dict(STAMP_NS, [1.0, 2.5, 4.0])), 3.0)
    assert header_ns == STAMP_NS
    assert same(decoded, LaserScan(3.0, -1.0, 0.5, 0.0, 10.0, np.array([1.0, 2.5, 4.0], np.float32), "laser"))

    encode, _ = _reference_codec(ros2_msgs.ODOMETRY)
    header_ns, pose = ros2_msgs.decode_odometry(encode(odometry_dict(STAMP_NS, 4.0, -1.0, 0.5)), 3.0)
    assert header_ns == STAMP_NS
    assert (pose.x, pose.y, pose.frame_id, pose.child_frame_id) == (4.0, -1.0, "odom", "base_link")
    assert pose.yaw == pytest.approx(0.5, abs=1e-15)

    encode, _ = _reference_codec(ros2_msgs.TF_MESSAGE)
    transform = {"header": header(STAMP_NS, "map"), "child_frame_id": "odom",
                 "transform": {"translation": {"x": 1.0, "y": 2.0, "z": 3.0}, "rotation": quaternion(0.0)}}
    assert ros2_msgs.decode_tf_message(encode({"transforms": [transform]})) == [
        ros2_msgs.StampedTransform("map", "odom", STAMP_NS, (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0))
    ]


@settings(max_examples=3000, deadline=None)
@given(st.floats(-math.pi, math.pi, allow_subnormal=False).filter(lambda yaw: yaw == 0 or abs(yaw) >= 4 * sys.float_info.min))
def test_yaw_survives_the_quaternion_bit_for_bit(yaw):
    """Yaws whose half is subnormal (below ~4.5e-308, found by hypothesis) are the documented exception."""
    z, w = ros2_msgs.yaw_rotation(yaw)
    assert math.hypot(z, w) == pytest.approx(1.0, abs=1e-15)
    assert ros2_msgs.yaw_of(0.0, 0.0, z, w) == yaw


_SCAN_PREFIX = b"\x00\x01\x00\x00" + bytes(8) + b"\x01\x00\x00\x00\x00" + bytes(3) + bytes(28)  # header, 7 floats


@pytest.mark.parametrize(
    "payload",
    [
        b"",  # no encapsulation header
        b"\x00\x00\x00\x00" + bytes(60),  # big-endian CDR
        b"\x00\x01\x00\x00" + bytes(8) + b"\x09\x00\x00\x00abc",  # frame_id longer than the payload
        _SCAN_PREFIX + b"\xff\xff\xff\x7f",  # 2**31 - 1 ranges announced
        _SCAN_PREFIX[:30],  # cut inside the floats
    ],
)
def test_malformed_cdr_raises_decode_errors(payload):
    with pytest.raises((ValueError, struct.error)):
        ros2_msgs.decode_laser_scan(payload, 0.0)
    valid = _SCAN_PREFIX + bytes(8)  # no ranges, no intensities
    assert ros2_msgs.decode_laser_scan(valid, 0.0)[1].ranges.shape == (0,)


# -- round trips -----------------------------------------------------------------


def test_every_type_round_trips_exactly(tmp_path):
    stream = every_type_stream()
    path = tmp_path / "run.mcap"
    assert write_mcap(path, stream) == len(stream)
    assert list_topics(path) == {
        "/scan": ros2_msgs.LASER_SCAN,
        "/odom": ros2_msgs.ODOMETRY,
        "/camera/image/compressed": ros2_msgs.COMPRESSED_IMAGE,
        "/map": ros2_msgs.OCCUPANCY_GRID,
        "/exploration/decision": "opere_rl/Decision",
        "/exploration/detections": "opere_rl/Detections",
        "/tf": ros2_msgs.TF_MESSAGE,  # each pose mirrored as odom → base_link
    }
    read = list(iter_sensor_stream(path))
    assert same_list(read, stream)
    assert read[6].candidates.shape == (0, NUM_CANDIDATE_FEATURES)
    assert np.isnan(read[7].objects[1].x)


def test_stream_is_the_same_through_one_or_two_files(tmp_path):
    """reader(writer(x)) is a fixed point, stamps included, even where x's stamps are finer than 1 ns."""
    rng = np.random.default_rng(3)
    stream = []
    for i in range(200):
        stamp = 12.345678912345 + i * 0.0713  # sub-nanosecond digits: quantised once
        stream.append(Pose2D(stamp, *rng.normal(size=2).tolist(), float(rng.uniform(-math.pi, math.pi))))
        if i % 4 == 0:
            stream.append(LaserScan(stamp, -1.57, 0.0175, 0.05, 25.0, rng.uniform(0, 25, 90).astype(np.float32)))
    once = list(iter_sensor_stream(write_and_path(tmp_path / "once.mcap", stream)))
    twice = list(iter_sensor_stream(write_and_path(tmp_path / "twice.mcap", once)))
    assert same_list(once, twice)
    assert [m.stamp for m in once] == [ns_to_stamp(stamp_to_ns(m.stamp)) for m in stream]
    assert [m.yaw for m in once if isinstance(m, Pose2D)] == [m.yaw for m in stream if isinstance(m, Pose2D)]
    assert once[1].angle_increment == f32(0.0175)


def test_trajectory_is_the_same_from_memory_and_from_the_file(tmp_path):
    """The trajectory builder sees the same stream whether it comes from memory or through an MCAP file."""
    from opere_rl.io.logs import read_trajectory
    from opere_rl.io.trajectories import build_episodes, concatenate

    rng = np.random.default_rng(11)
    stream = []
    for i in range(120):
        stamp = ns_to_stamp(1_000_000_000_000 + i * 100_000_000)  # already whole nanoseconds
        stream.append(Pose2D(stamp, 0.03 * i, 0.01 * i, float(rng.uniform(-0.1, 0.1)) + 0.02 * i))
        if i % 2 == 0:
            ranges = (2.0 + rng.uniform(0, 3, 181)).astype(np.float32)
            stream.append(LaserScan(stamp, f32(-math.pi / 2), f32(math.pi / 180), f32(0.1), f32(30.0), ranges))
        if i % 5 == 0:
            stream.append(CameraFrame(stamp, rng.integers(0, 256, (32, 40, 3), dtype=np.uint8)))
    path = write_and_path(tmp_path / "run.mcap", stream)
    from_file = read_trajectory(path)
    from_memory = concatenate(build_episodes(stream, camera=True), "memory")
    assert from_file.shape == from_memory.shape and from_file.shape[0] > 10
    assert "pixels" in from_file.keys()
    assert set(from_file.keys(True, True)) == set(from_memory.keys(True, True))
    for key in from_memory.keys(True, True):
        assert torch.equal(from_file[key], from_memory[key]), key


def write_and_path(path: Path, stream: list, **options) -> Path:
    write_mcap(path, stream, **options)
    return path


@given(st.integers(0, 2**62))
def test_nanosecond_stamps_are_a_fixed_point(ns):
    stamp = ns_to_stamp(ns)
    assert ns_to_stamp(stamp_to_ns(stamp)) == stamp
    assert abs(stamp_to_ns(stamp) - stamp * 1e9) <= 0.5 + abs(stamp) * 1e9 * 2**-52


def test_stamp_conversion_values():
    assert stamp_to_ns(1.5) == 1_500_000_000
    assert stamp_to_ns(0.1) == 100_000_000
    assert stamp_to_ns(T0 + 0.25) == 1_700_000_000_250_000_000
    assert ns_to_stamp(1_700_000_000_250_000_000) == T0 + 0.25


def test_files_decode_with_the_standard_ros2_decoder(tmp_path):
    """mcap_ros2 (what ROS 2 tooling uses) reads our files: field names, stamps, values."""
    path = write_and_path(tmp_path / "run.mcap", every_type_stream())
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = {m.channel.topic: m for m in reader.iter_decoded_messages(topics=["/scan", "/odom", "/map"])}
    odom = decoded["/odom"].decoded_message
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
    assert (odom.pose.pose.position.x, odom.pose.pose.position.y) == (-0.1, 0.2)
    orientation = odom.pose.pose.orientation
    assert (orientation.x, orientation.y, abs(orientation.z)) == (0.0, 0.0, pytest.approx(1.0))
    assert orientation.w == pytest.approx(0.0, abs=1e-15)
    laser = decoded["/scan"]
    assert laser.message.log_time == laser.message.publish_time == stamp_to_ns(T0 + 0.45)
    stamp = laser.decoded_message.header.stamp
    assert (stamp.sec, stamp.nanosec) == divmod(laser.message.log_time, 10**9) == (1_700_000_000, 450_000_048)
    assert np.array_equal(np.array(laser.decoded_message.ranges, np.float32), scan(0, seed=2).ranges, equal_nan=True)
    grid = decoded["/map"].decoded_message
    assert (grid.info.width, grid.info.height, grid.info.origin.position.x) == (7, 5, -12.5)


def test_raw_images_and_point_clouds_round_trip(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8)
    points = np.array([[1.0, -2.0, 0.25], [3.5, 4.0, 100.0], [0.0, 0.0, -7.0]], np.float32)
    stream = [CameraFrame(T0, image, "cam"), PointCloud(T0 + 1, points, "velodyne"), Pose2D(T0 + 2, 0.0, 0.0, 0.0)]
    path = write_and_path(tmp_path / "subt.mcap", stream, image_format="raw",
                          topics=TopicMap(scan="/velodyne_points", camera="/camera/image_raw"))
    assert list_topics(path)["/camera/image_raw"] == ros2_msgs.IMAGE
    assert list_topics(path)["/velodyne_points"] == ros2_msgs.POINT_CLOUD2
    topics = TopicMap(scan="/velodyne_points", camera="/camera/image_raw")
    read = list(iter_sensor_stream(path, topics, height_band=(-math.inf, math.inf)))
    assert same_list(read, stream)


def test_jpeg_frames_come_back_close(tmp_path):
    gradient = np.linspace(0, 255, 64, dtype=np.float32)
    image = np.stack([np.add.outer(gradient, gradient) / 2, np.tile(gradient, (64, 1)), np.full((64, 64), 128.0)], -1)
    frame = CameraFrame(T0, image.astype(np.uint8), "camera")
    path = write_and_path(tmp_path / "jpeg.mcap", [frame], image_format="jpeg")
    (read,) = iter_sensor_stream(path, TopicMap(scan=None, odom=None, camera="/camera/image/compressed"))
    assert read.image.shape == (64, 64, 3) and read.image.dtype == np.uint8
    assert np.abs(read.image.astype(int) - frame.image).mean() < 3


def test_write_topic_override_and_default_topics(tmp_path):
    path = tmp_path / "two_scans.mcap"
    with McapSensorWriter(path) as writer:
        writer.write(scan(T0))
        writer.write(scan(T0 + 1, seed=5), topic="/rear_scan")
    assert list_topics(path) == {"/scan": ros2_msgs.LASER_SCAN, "/rear_scan": ros2_msgs.LASER_SCAN}
    (rear,) = iter_sensor_stream(path, TopicMap(scan="/rear_scan", odom=None))
    assert same(rear, scan(T0 + 1, seed=5))
    assert DEFAULT_TOPICS.camera == "/camera/image/compressed" and DEFAULT_TOPICS.decision == "/exploration/decision"


@pytest.mark.parametrize("layout", ["no summary", "no chunks"])
def test_files_without_a_chunk_index_are_read_front_to_back(tmp_path, layout):
    stream = [scan(T0 + i * 0.1, seed=i) for i in range(5)] + [Pose2D(T0 + 1, 1.0, 2.0, 0.5)]
    path = tmp_path / "unindexed.mcap"
    with open(path, "wb") as file:
        if layout == "no summary":
            writer = RawMcapWriter(file, index_types=IndexType.NONE, repeat_channels=False, repeat_schemas=False,
                                   use_statistics=False, use_summary_offsets=False, chunk_size=200)
        else:
            writer = RawMcapWriter(file, use_chunking=False)
        writer.start("ros2", "test")
        channels = {}
        for topic, type_name in (("/scan", ros2_msgs.LASER_SCAN), ("/odom", ros2_msgs.ODOMETRY)):
            schema = writer.register_schema(type_name, "ros2msg", ros2_msgs.MESSAGE_DEFINITIONS[type_name].encode())
            channels[topic] = writer.register_channel(topic, "cdr", schema)
        for message in stream:
            ns = stamp_to_ns(message.stamp)
            if isinstance(message, LaserScan):
                channel, payload = channels["/scan"], ros2_msgs.encode_laser_scan(message, ns)
            else:
                channel, payload = channels["/odom"], ros2_msgs.encode_odometry(message, ns)
            writer.add_message(channel, log_time=ns, data=payload, publish_time=ns)
        writer.finish()
    with open(path, "rb") as file:
        summary = make_reader(file).get_summary()
    assert summary is None or not summary.chunk_indexes
    assert list_topics(path) == {"/scan": ros2_msgs.LASER_SCAN, "/odom": ros2_msgs.ODOMETRY}
    assert same_list(list(iter_sensor_stream(path)), stream)


# -- files from other writers: images, clouds, TF ---------------------------------


def image_dict(stamp_ns: int, encoding: str, height: int, width: int, step: int, data: bytes) -> dict:
    return {"header": header(stamp_ns, "cam"), "height": height, "width": width, "encoding": encoding,
            "is_bigendian": 0, "step": step, "data": data}


def _png_gray(pixels: np.ndarray) -> bytes:
    """A grey-scale PNG, written with zlib by hand (an encoder independent of the reader's)."""
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    height, width = pixels.shape
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)  # 8-bit grey, no interlace
    rows = b"".join(b"\x00" + row.tobytes() for row in pixels)  # filter type 0 per row
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")


def test_image_encodings_become_rgb(tmp_path):
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    bgr_rows = np.concatenate([rgb[..., ::-1].reshape(2, 9), np.full((2, 3), 255, np.uint8)], axis=1)  # step 12
    mono = np.array([[10, 20, 30, 0], [40, 50, 60, 0]], np.uint8)  # step 4, width 3
    gray_png = _png_gray(np.array([[7, 8], [9, 10]], dtype=np.uint8))
    path = ros2_file(tmp_path / "images.mcap", [
        ("/cam", ros2_msgs.IMAGE, image_dict(1, "bgr8", 2, 3, 12, bgr_rows.tobytes()), 1),
        ("/cam", ros2_msgs.IMAGE, image_dict(2, "mono8", 2, 3, 4, mono.tobytes()), 2),
        ("/cam", ros2_msgs.IMAGE, image_dict(3, "rgb8", 2, 3, 9, rgb.tobytes()), 3),
        ("/gray", ros2_msgs.COMPRESSED_IMAGE, {"header": header(4, "cam"), "format": "png", "data": gray_png}, 4),
    ])
    frames = list(iter_sensor_stream(path, TopicMap(scan=None, odom=None, camera="/cam")))
    assert [f.image.tolist() for f in frames] == [
        rgb.tolist(),
        np.repeat(mono[:, :3, None], 3, axis=2).tolist(),
        rgb.tolist(),
    ]
    assert [f.stamp for f in frames] == [1e-9, 2e-9, 3e-9]
    (gray,) = iter_sensor_stream(path, TopicMap(scan=None, odom=None, camera="/gray"))
    assert gray.image.tolist() == [[[7] * 3, [8] * 3], [[9] * 3, [10] * 3]]


def test_unsupported_image_encoding_is_named(tmp_path):
    path = ros2_file(tmp_path / "depth.mcap", [("/cam", ros2_msgs.IMAGE, image_dict(1, "16UC1", 1, 2, 4, bytes(4)), 1)])
    with pytest.raises(OpereError, match="16UC1") as caught:
        list(iter_sensor_stream(path, TopicMap(scan=None, odom=None, camera="/cam")))
    assert "depth.mcap" in str(caught.value)


def cloud_dict(stamp_ns: int, points: np.ndarray, big_endian: bool) -> dict:
    """A 2x3 organised cloud: fields intensity, x, y, z (float32), ring (uint16); point_step 20; rows padded to 64."""
    order = ">" if big_endian else "<"
    layout = np.dtype({"names": ["intensity", "x", "y", "z", "ring"],
                       "formats": [order + "f4"] * 4 + [order + "u2"], "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
    cells = np.zeros(6, layout)
    cells["x"], cells["y"], cells["z"] = points.T
    cells["intensity"], cells["ring"] = 9.0, 3
    rows = np.concatenate([cells.view(np.uint8).reshape(2, 60), np.full((2, 4), 0xAB, np.uint8)], axis=1)
    kinds = [("intensity", 0, 7), ("x", 4, 7), ("y", 8, 7), ("z", 12, 7), ("ring", 16, 4)]
    return {"header": header(stamp_ns, "os_lidar"), "height": 2, "width": 3,
            "fields": [{"name": n, "offset": o, "datatype": d, "count": 1} for n, o, d in kinds],
            "is_bigendian": big_endian, "point_step": 20, "row_step": 64, "data": rows.tobytes(), "is_dense": False}


@pytest.mark.parametrize("big_endian", [False, True])
def test_point_cloud_keeps_finite_points_in_the_height_band(tmp_path, big_endian):
    points = np.array([
        [1.0, 2.0, 0.0],  # kept
        [3.0, 4.0, -0.6],  # below the band
        [5.0, 6.0, 1.5],  # on the upper edge: kept
        [np.nan, 1.0, 1.0],  # NaN: skipped
        [7.0, 8.0, -0.5],  # on the lower edge: kept
        [9.0, 10.0, 2.0],  # above the band
    ], np.float32)
    message = ("/points", ros2_msgs.POINT_CLOUD2, cloud_dict(5, points, big_endian), 5)
    path = ros2_file(tmp_path / "cloud.mcap", [message])
    (cloud,) = iter_sensor_stream(path, TopicMap(scan="/points", odom=None), height_band=(-0.5, 1.5))
    assert cloud.points.dtype == np.float32
    assert cloud.points.tolist() == [[1.0, 2.0, 0.0], [5.0, 6.0, 1.5], [7.0, 8.0, -0.5]]
    assert cloud.frame_id == "os_lidar"
    (wide,) = iter_sensor_stream(path, TopicMap(scan="/points", odom=None), height_band=(-10, 10))
    assert len(wide.points) == 5


def transform_dict(stamp_ns: int, parent: str, child: str, x: float, y: float, yaw: float) -> dict:
    return {"header": header(stamp_ns, parent), "child_frame_id": child,
            "transform": {"translation": {"x": x, "y": y, "z": 0.0}, "rotation": quaternion(yaw)}}


def tf_file(path: Path, steps: list[tuple[str, int, list[dict]]]) -> Path:
    return ros2_file(path, [(topic, ros2_msgs.TF_MESSAGE, {"transforms": ts}, ns) for topic, ns, ts in steps])


def test_tf_poses_compose_map_odom_base_link(tmp_path):
    s = 10**9
    path = tf_file(tmp_path / "tf.mcap", [
        ("/tf", 1 * s, [transform_dict(1 * s, "odom", "base_link", 1.0, 0.0, math.pi / 4)]),  # no map->odom yet
        ("/tf", 2 * s, [transform_dict(2 * s, "map", "odom", 2.0, 1.0, math.pi / 2)]),
        ("/tf", 3 * s, [transform_dict(3 * s, "base_link", "camera", 0.3, 0.0, 0.0)]),  # off the chain
        ("/tf", 4 * s, [transform_dict(4 * s, "odom", "base_link", 0.0, 1.0, 0.0)]),
        ("/tf", 5 * s, [transform_dict(5 * s, "map", "odom", -1.0, 0.0, math.pi),
                        transform_dict(5 * s, "odom", "base_link", 2.0, 0.5, -math.pi / 2)]),
    ])
    poses = list(iter_sensor_stream(path, TopicMap(scan=None, odom=None, tf="/tf")))
    # map->odom = (2, 1, 90deg), odom->base = (1, 0, 45deg): base = (2 + 0, 1 + 1), yaw 135deg
    # then odom->base = (0, 1, 0): base = (2 - 1, 1 + 0), yaw 90deg
    # then map->odom = (-1, 0, 180deg), odom->base = (2, 0.5, -90deg): base = (-1 - 2, 0 - 0.5), yaw 90deg
    expected = [(2.0, 2.0, 2.0, 3 * math.pi / 4), (4.0, 1.0, 1.0, math.pi / 2), (5.0, -3.0, -0.5, math.pi / 2)]
    assert [p.stamp for p in poses] == [e[0] for e in expected]
    for pose, (_, x, y, yaw) in zip(poses, expected):
        assert (pose.x, pose.y, pose.yaw) == pytest.approx((x, y, yaw), abs=1e-12)
        assert (pose.frame_id, pose.child_frame_id) == ("map", "base_link")


def test_tf_static_links_and_custom_frames(tmp_path):
    s = 10**9
    path = tf_file(tmp_path / "tf_static.mcap", [
        ("/tf_static", 1 * s, [transform_dict(0, "world", "odom", 10.0, 0.0, 0.0)]),
        ("/tf", 2 * s, [transform_dict(2 * s, "odom", "body", 1.0, 2.0, 0.5)]),
        ("/tf", 3 * s, [transform_dict(3 * s, "odom", "body", 1.5, 2.0, 0.25)]),
    ])
    topics = TopicMap(scan=None, odom=None, tf="/tf", fixed_frame="world", base_frame="body")
    poses = [(p.stamp, p.x, p.y, p.yaw, p.frame_id, p.child_frame_id) for p in iter_sensor_stream(path, topics)]
    assert poses == [
        (2.0, 11.0, 2.0, pytest.approx(0.5), "world", "body"),
        (3.0, 11.5, 2.0, pytest.approx(0.25), "world", "body"),
    ]


def test_tf_stamps_going_back_on_one_link_raise(tmp_path):
    s = 10**9
    path = tf_file(tmp_path / "tf_back.mcap", [
        ("/tf", 1 * s, [transform_dict(5 * s, "map", "odom", 0.0, 0.0, 0.0)]),
        ("/tf", 2 * s, [transform_dict(2 * s, "odom", "base_link", 0.0, 0.0, 0.0)]),  # another link: fine
        ("/tf", 3 * s, [transform_dict(4 * s, "map", "odom", 0.0, 0.0, 0.0)]),  # back from 5 s to 4 s
    ])
    with pytest.raises(OpereError, match=r"non-monotonic.*map->odom.*4\.0+ s") as caught:
        list(iter_sensor_stream(path, TopicMap(scan=None, odom=None, tf="/tf")))
    assert "tf_back.mcap" in str(caught.value)


def test_topic_map_rejects_odom_and_tf_together():
    with pytest.raises(ValueError, match="odom=None"):
        TopicMap(tf="/tf")
    with pytest.raises(ValueError, match="two roles"):
        TopicMap(scan="/x", odom="/x")


# -- topic selection -------------------------------------------------------------


def test_topics_none_reads_scan_odom_and_the_default_topics_present(tmp_path):
    grid = OccupancyMap(T0 + 0.5, 0.25, (0.0, 0.0), np.zeros((2, 2), np.int8))
    stream = [scan(T0), Pose2D(T0 + 0.1, 1.0, 2.0, 0.5), grid]
    path = tmp_path / "auto.mcap"
    with McapSensorWriter(path) as writer:
        for message in stream:
            writer.write(message)
        writer.write(scan(T0 + 0.2, seed=3), topic="/other_scan")  # not a default topic: ignored
    assert same_list(list(iter_sensor_stream(path)), stream)


def test_topics_none_needs_scan_and_odom(tmp_path):
    path = write_and_path(tmp_path / "no_odom.mcap", [scan(T0)])
    with pytest.raises(OpereError, match=r"/odom.*not in the file.*/scan \(sensor_msgs/msg/LaserScan\)") as caught:
        iter_sensor_stream(path)
    assert "no_odom.mcap" in str(caught.value)


def test_missing_named_topic_lists_the_topics_present(tmp_path):
    path = write_and_path(tmp_path / "plain.mcap", [scan(T0), Pose2D(T0, 0.0, 0.0, 0.0)])
    with pytest.raises(OpereError) as caught:
        iter_sensor_stream(path, TopicMap(camera="/front_camera"))
    message = str(caught.value)
    assert "plain.mcap" in message and "/front_camera" in message
    assert "/odom (nav_msgs/msg/Odometry)" in message and "/scan (sensor_msgs/msg/LaserScan)" in message


def test_topic_of_the_wrong_type_is_refused(tmp_path):
    path = write_and_path(tmp_path / "types.mcap", [scan(T0), Pose2D(T0, 0.0, 0.0, 0.0)])
    with pytest.raises(OpereError, match="/scan carries sensor_msgs/msg/LaserScan.*Odometry") as caught:
        iter_sensor_stream(path, TopicMap(scan=None, odom="/scan"))
    assert "types.mcap" in str(caught.value)


def test_stats_report_what_was_read(tmp_path):
    stream = [scan(T0), Pose2D(T0 + 0.5, 0, 0, 0), Pose2D(T0 + 1.0, 0, 0, 0), scan(T0 + 2.0)]
    path = write_and_path(tmp_path / "stats.mcap", stream)
    stats = ReadStats()
    assert len(list(iter_sensor_stream(path, stats=stats))) == 4
    assert stats.messages == {"/scan": 2, "/odom": 2}
    assert (stats.bytes_used, stats.bytes_total) == (path.stat().st_size, path.stat().st_size)
    assert not stats.recovered and stats.stop_reason is None
    assert (stats.first_time, stats.last_time, stats.seconds) == (T0, T0 + 2.0, 2.0)


def test_messages_come_in_log_time_order_across_topics(tmp_path):
    path = tmp_path / "order.mcap"
    with McapSensorWriter(path, chunk_size=300) as writer:  # many chunks
        for i in range(30):
            writer.write(scan(T0 + i, seed=i))
        for i in range(30):  # odometry written after every scan, stamps interleaved
            writer.write(Pose2D(T0 + i + 0.5, float(i), 0.0, 0.0))
    stamps = [m.stamp for m in iter_sensor_stream(path)]
    assert stamps == sorted(T0 + i + offset for i in range(30) for offset in (0.0, 0.5))


# -- bad input ---------------------------------------------------------------------


def small_file(path: Path, compression: str = "zstd") -> tuple[Path, list]:
    """A few scans, poses and a decision, in several chunks."""
    stream = []
    for i in range(12):
        stream += [scan(T0 + i * 0.1, beams=8, seed=i), Pose2D(T0 + i * 0.1 + 0.05, i * 0.5, -i * 0.25, 0.1 * i)]
    probs = np.array([0.5, 0.5], np.float32)
    stream.append(Decision(T0 + 2, np.ones((2, 6), np.float32), np.array([True, True]), 1, probs))
    write_mcap(path, stream, chunk_size=400, compression=compression, tf_topic=None)
    return path, stream


ALL_TOPICS = TopicMap(decision="/exploration/decision")


def test_missing_file(tmp_path):
    with pytest.raises(OpereError, match="no such file") as caught:
        iter_sensor_stream(tmp_path / "absent.mcap")
    assert "absent.mcap" in str(caught.value)


def test_empty_file(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(OpereError, match="empty file") as caught:
        iter_sensor_stream(tmp_path / "empty.mcap")
    assert "empty.mcap" in str(caught.value)


def test_folder(tmp_path):
    (tmp_path / "bag.mcap").mkdir()
    with pytest.raises(OpereError, match="folder") as caught:
        iter_sensor_stream(tmp_path / "bag.mcap")
    assert "bag.mcap" in str(caught.value)


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n" + bytes(100), b"# CARMEN Logfile\nODOM 1 2 3\n", b"\x89MX"])
def test_foreign_file(tmp_path, content):
    (tmp_path / "foreign.mcap").write_bytes(content)
    for read in (iter_sensor_stream, list_topics):
        with pytest.raises(OpereError, match="not an MCAP file") as caught:
            read(tmp_path / "foreign.mcap")
        assert "foreign.mcap" in str(caught.value)


@pytest.mark.parametrize("keep", [3, 8, 100, -1])
def test_truncated_file_points_at_recover(tmp_path, keep):
    path, _ = small_file(tmp_path / "full.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:keep])
    for read in (iter_sensor_stream, list_topics):
        with pytest.raises(OpereError, match=r"truncated.*recover=True") as caught:
            read(cut)
        assert "cut.mcap" in str(caught.value)


def chunk_offsets(path: Path) -> list:
    """The chunk indexes of ``path``, by mcap's own reader."""
    with open(path, "rb") as stream:
        return sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def test_flipped_byte_in_a_chunk_fails_the_crc(tmp_path):
    path, _ = small_file(tmp_path / "flip.mcap", compression="none")
    data = bytearray(path.read_bytes())
    chunk = chunk_offsets(path)[2]
    data[chunk.chunk_start_offset + chunk.chunk_length - 3] ^= 0x40  # inside the last message's payload
    path.write_bytes(bytes(data))
    with pytest.raises(OpereError, match="corrupted.*CRC") as caught:
        list(iter_sensor_stream(path, ALL_TOPICS))
    assert "flip.mcap" in str(caught.value)


def test_flipped_byte_in_the_summary_fails_its_crc(tmp_path):
    path, _ = small_file(tmp_path / "summary.mcap")
    data = bytearray(path.read_bytes())
    data[-40] ^= 0x01  # the last summary byte before the footer
    path.write_bytes(bytes(data))
    with pytest.raises(OpereError, match="corrupted.*summary.*CRC") as caught:
        iter_sensor_stream(path)
    assert "summary.mcap" in str(caught.value)


def test_undecodable_cdr_is_reported(tmp_path):
    path = tmp_path / "garbage.mcap"
    with open(path, "wb") as stream:
        writer = RawMcapWriter(stream)
        writer.start("ros2", "test")
        text = ros2_msgs.MESSAGE_DEFINITIONS[ros2_msgs.LASER_SCAN].encode()
        schema = writer.register_schema(ros2_msgs.LASER_SCAN, "ros2msg", text)
        channel = writer.register_channel("/scan", "cdr", schema)
        writer.add_message(channel, log_time=5, data=b"\x00\x01\x00\x00\x07\x00", publish_time=5)
        writer.finish()
    expected = r"undecodable sensor_msgs/msg/LaserScan message on /scan at t=0\.000000005 s"
    with pytest.raises(OpereError, match=expected) as caught:
        list(iter_sensor_stream(path, TopicMap(odom=None)))
    assert "garbage.mcap" in str(caught.value)


def test_header_stamps_going_back_raise(tmp_path):
    path = ros2_file(tmp_path / "backwards.mcap", [
        ("/scan", ros2_msgs.LASER_SCAN, scan_dict(2 * 10**9, [1.0]), 2 * 10**9),
        ("/scan", ros2_msgs.LASER_SCAN, scan_dict(1 * 10**9, [1.0]), 3 * 10**9),  # logged later, stamped earlier
    ])
    expected = r"non-monotonic timestamps on /scan: header stamp 1\.0+ s comes after 2\.0+ s"
    with pytest.raises(OpereError, match=expected) as caught:
        list(iter_sensor_stream(path, TopicMap(odom=None)))
    assert "backwards.mcap" in str(caught.value)


def test_writer_refuses_bad_messages(tmp_path):
    path = tmp_path / "refused.mcap"
    with pytest.raises(OpereError, match="before the previous") as caught:
        write_mcap(path, [scan(T0 + 1), scan(T0)])
    assert "refused.mcap" in str(caught.value)
    with pytest.raises(OpereError, match=r"uint8 \[H, W, 3\]"):
        write_mcap(path, [CameraFrame(T0, np.zeros((4, 4), np.uint8))])
    with pytest.raises(OpereError, match="negative"):
        write_mcap(path, [scan(-1.0)])
    with pytest.raises(OpereError, match="already carries"):
        write_mcap(path, [scan(T0), PointCloud(T0, np.zeros((1, 3), np.float32))])
    assert list(tmp_path.iterdir()) == []


def test_exception_inside_with_leaves_nothing(tmp_path):
    path = tmp_path / "aborted.mcap"
    with pytest.raises(RuntimeError, match="stop"):
        with McapSensorWriter(path) as writer:
            writer.write(scan(T0))
            assert not path.exists()  # only the temporary file exists while writing
            assert len(list(tmp_path.iterdir())) == 1
            raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []


def test_writer_makes_a_missing_folder_and_names_the_file_where_it_cannot(tmp_path):
    path = tmp_path / "no" / "such" / "run.mcap"
    with McapSensorWriter(path) as writer:
        writer.write(scan(T0))
    assert list_topics(path) == {"/scan": ros2_msgs.LASER_SCAN}
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(OpereError, match="cannot create") as caught:
        McapSensorWriter(blocker / "run.mcap")
    assert "run.mcap" in str(caught.value)


# -- recovery ------------------------------------------------------------------------


def test_recover_reads_exactly_the_complete_chunks(tmp_path):
    stream = [scan(T0 + i * 0.1, beams=16, seed=i) for i in range(100)]
    path = write_and_path(tmp_path / "long.mcap", stream, chunk_size=1000)
    chunks = chunk_offsets(path)
    assert len(chunks) >= 8
    cut_chunk = chunks[5]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2])
    expected = [m for m in stream if stamp_to_ns(m.stamp) <= chunks[4].message_end_time]
    assert 0 < len(expected) < len(stream)

    with pytest.raises(OpereError, match="recover=True"):
        iter_sensor_stream(cut, TopicMap(odom=None))  # raises before yielding anything
    stats = ReadStats()
    recovered = list(iter_sensor_stream(cut, TopicMap(odom=None), recover=True, stats=stats))
    assert same_list(recovered, expected)
    assert stats.recovered and "cut off" in stats.stop_reason
    assert stats.messages == {"/scan": len(expected)}
    assert stats.bytes_used == cut_chunk.chunk_start_offset  # the chunk before and its message indexes are intact
    assert stats.bytes_total == cut.stat().st_size
    assert stats.seconds == pytest.approx(expected[-1].stamp - expected[0].stamp)


def test_recover_on_an_intact_file_reads_it_all(tmp_path):
    path, stream = small_file(tmp_path / "intact.mcap")
    stats = ReadStats()
    assert same_list(list(iter_sensor_stream(path, ALL_TOPICS, recover=True, stats=stats)), stream)
    assert not stats.recovered and stats.bytes_used == stats.bytes_total == path.stat().st_size


def test_recover_without_a_needed_topic_in_the_prefix(tmp_path):
    path, _ = small_file(tmp_path / "prefix.mcap")
    cut = tmp_path / "short.mcap"
    cut.write_bytes(path.read_bytes()[: chunk_offsets(path)[1].chunk_start_offset + 5])
    expected = r"topics .*/exploration/decision.* are not in the intact part of the file"
    with pytest.raises(OpereError, match=expected) as caught:
        list(iter_sensor_stream(cut, ALL_TOPICS, recover=True))
    assert "short.mcap" in str(caught.value)


# -- damaged bytes: an error or the original messages, never other data ---------------


@pytest.fixture(scope="module", params=["zstd", "none"])
def pristine(request, tmp_path_factory) -> tuple[bytes, list, Path]:
    folder = tmp_path_factory.mktemp(f"damage_{request.param}")
    path, _ = small_file(folder / "pristine.mcap", compression=request.param)
    original = list(iter_sensor_stream(path, ALL_TOPICS))
    return path.read_bytes(), original, folder / "damaged.mcap"


FUZZ = settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(data=st.data())
def test_cut_files_raise_or_recover_a_prefix(pristine, data):
    content, original, path = pristine
    keep = data.draw(st.integers(0, len(content) - 1))
    path.write_bytes(content[:keep])
    with time_limit(10):
        assert isinstance(read_or_error(path, topics=ALL_TOPICS), OpereError)
        recovered = read_or_error(path, topics=ALL_TOPICS, recover=True)
    if not isinstance(recovered, OpereError):
        assert same_list(recovered, original[: len(recovered)])


@FUZZ
@given(data=st.data())
def test_corrupted_files_raise_or_read_the_original(pristine, data):
    content, original, path = pristine
    damaged = bytearray(content)
    flip = st.tuples(st.integers(0, len(content) - 1), st.integers(1, 255))  # position, XOR mask
    flips = data.draw(st.lists(flip, min_size=1, max_size=4))
    for position, mask in flips:
        damaged[position] ^= mask
    path.write_bytes(bytes(damaged))
    with time_limit(10):
        result = read_or_error(path, topics=ALL_TOPICS)
    assert isinstance(result, OpereError) or same_list(result, original)


# -- field-by-field mutation of valid records ---------------------------------------------


def record_fields(content: bytes) -> list[tuple[int, int]]:
    """(offset, size) of each integer field of every record of a valid file (with the records inside
    uncompressed chunks and the 4-byte words of each message payload), from the MCAP layout."""
    fields = []

    def u32(at: int) -> int:
        return struct.unpack_from("<I", content, at)[0]

    def walk(position: int, end: int) -> None:
        while position + 9 <= end:
            opcode, length = struct.unpack_from("<BQ", content, position)
            body, fields_here = position + 9, [(position, 1), (position + 1, 8)]
            if opcode == 0x06:  # chunk: times, uncompressed size, CRC, compression, records length
                compression_length = u32(body + 28)
                records = body + 32 + compression_length
                fields_here += [(body, 8), (body + 8, 8), (body + 16, 8), (body + 24, 4), (body + 28, 4), (records, 8)]
                if compression_length == 0:
                    walk(records + 8, body + length)
            elif opcode == 0x05:  # message: channel, sequence, log and publish time, payload words
                fields_here += [(body, 2), (body + 2, 4), (body + 6, 8), (body + 14, 8)]
                fields_here += [(at, 4) for at in range(body + 22, body + length - 3, 4)]
            elif opcode == 0x03:  # schema: id, name length
                fields_here += [(body, 2), (body + 2, 4)]
            elif opcode == 0x04:  # channel: id, schema id, topic length
                fields_here += [(body, 2), (body + 2, 2), (body + 4, 4)]
            elif opcode == 0x08:  # chunk index: times, offset, length, channel map length
                fields_here += [(body + 8 * i, 8) for i in range(4)] + [(body + 32, 4)]
            elif opcode == 0x02:  # footer: summary start, summary offset start, CRC
                fields_here += [(body, 8), (body + 8, 8), (body + 16, 4)]
            fields.extend(fields_here)
            position = body + length

    walk(8, len(content) - 8)
    return fields


def crcs_cleared(content: bytearray) -> None:
    """Zero the chunk and summary CRCs (0 = not checked), as a file built to get past them would."""
    position = 8
    while position + 9 <= len(content) - 8:
        opcode, length = struct.unpack_from("<BQ", content, position)
        if opcode == 0x06:
            struct.pack_into("<I", content, position + 9 + 24, 0)
        elif opcode == 0x02:
            struct.pack_into("<I", content, position + 9 + 16, 0)
        if length > len(content):
            return
        position += 9 + length


STREAM_TYPES = (LaserScan, Pose2D, CameraFrame, OccupancyMap, PointCloud, Decision, Detections)


@FUZZ
@given(data=st.data())
def test_mutated_fields_raise_or_read_stream_messages(pristine, data):
    """A valid file with one integer field (any record's, a payload's word) set to an edge or random
    value, CRCs cleared so the change reaches the decoders: an OpereError naming the file, or stream
    messages; never another exception or a hang."""
    content, original, path = pristine
    fields = record_fields(content)
    offset, size = data.draw(st.sampled_from(fields))
    top = 2 ** (8 * size) - 1
    old = int.from_bytes(content[offset : offset + size], "little")
    value = data.draw(st.one_of(st.sampled_from([0, 1, top, top // 2 + 1, (old + 1) & top, (old - 1) & top]), st.integers(0, top)))
    mutated = bytearray(content)
    mutated[offset : offset + size] = value.to_bytes(size, "little")
    crcs_cleared(mutated)
    path.write_bytes(bytes(mutated))
    with time_limit(10):
        for options in ({}, {"recover": True}):
            result = read_or_error(path, topics=ALL_TOPICS, **options)
            assert isinstance(result, OpereError) or all(isinstance(m, STREAM_TYPES) for m in result)


def test_record_fields_cover_every_record_kind(pristine):
    """Header, schema, channel, chunk, chunk index and footer fields, and, where chunks are uncompressed,
    the message records inside them and their payload words."""
    content, _, path = pristine
    fields = record_fields(content)
    opcodes = {content[offset] for offset, size in fields if size == 1}
    assert {0x01, 0x02, 0x03, 0x04, 0x06, 0x08} <= opcodes
    assert (0x05 in opcodes) == (path.parent.name.startswith("damage_none"))
    assert len(fields) == len(set(fields))


def test_a_copy_with_a_json_channel_keeps_every_original_message_and_replaces_an_old_one(tmp_path):
    from mcap.reader import make_reader

    from opere_rl.io.mcap_annotate import copy_with_json_channel

    source = write_and_path(tmp_path / "log.mcap", every_type_stream())
    schema = {"type": "object", "properties": {"v": {"type": "number"}}}
    first = [(1_500_000_000, b'{"v": 1.0}'), (2_000_000_000, b'{"v": 2.0}')]
    once = copy_with_json_channel(source, tmp_path / "once.mcap", "/value", "test/Value", schema, first)
    # a second pass replaces the channel: only the new records are on it
    again = copy_with_json_channel(tmp_path / "once.mcap", tmp_path / "twice.mcap", "/value", "test/Value", schema, [(3, b'{"v": 3.0}')])

    def messages(path):
        with open(path, "rb") as f:
            return [(c.topic, c.message_encoding, s.name if s else None, m.log_time, m.publish_time, m.sequence, m.data)
                    for s, c, m in make_reader(f).iter_messages(log_time_order=True)]

    original = messages(source)
    copied = messages(tmp_path / "twice.mcap")
    assert [m for m in copied if m[0] != "/value"] == original
    assert [(m[1], m[2], m[3], m[5], m[6]) for m in copied if m[0] == "/value"] == [("json", "test/Value", 3, 0, b'{"v": 3.0}')]
    assert once["/value"] == 2 and again["/value"] == 1 and sum(again.values()) == len(original) + 1
    log_times = [m[3] for m in copied]
    assert log_times == sorted(log_times)
