"""Logs → trajectories: CARMEN read directly equals its converted MCAP; SubT-style MCAP
(PointCloud2, TF, raw images, decisions); real radish logs."""

from __future__ import annotations

import bz2
import itertools

import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.errors import OpereError
from opere_rl.io import TopicMap, read_trajectory, read_trajectory_with_report
from opere_rl.io.convert import carmen_to_mcap
from opere_rl.io.mcap import write_mcap
from opere_rl.messages import PointCloud, Pose2D
from tests.streams import corridor_stream


def assert_same_trajectory(a, b):
    assert a.shape == b.shape
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def intel_excerpt(radish, tmp_path_factory):
    """The first 3,000 lines of the real Intel log (about 3 minutes of robot time)."""
    path = tmp_path_factory.mktemp("intel") / "intel-head.clf"
    with bz2.open(radish / "intel.clf.bz2", "rt") as source:
        path.write_text("".join(itertools.islice(source, 3000)))
    return path


def test_carmen_read_directly_equals_its_converted_mcap(intel_excerpt, tmp_path):
    mcap_path = tmp_path / "intel-head.mcap"
    carmen_to_mcap(intel_excerpt, mcap_path)
    direct, report = read_trajectory_with_report(intel_excerpt)
    via_mcap = read_trajectory(mcap_path)
    assert_same_trajectory(direct, via_mcap)
    assert direct.shape[0] > 100
    assert report.messages["LaserScan"] > 1000 and not report.gaps
    # Real robot data: the robot moves, the map grows, the reward is never negative.
    assert direct[keys.NEXT, keys.COVERAGE][-1, 1] > direct[keys.COVERAGE][0, 1]
    assert (direct[keys.NEXT, keys.REWARD] >= 0).all()
    assert direct[keys.CANDIDATE_MASK].any(dim=-1).float().mean() > 0.9


def test_synthetic_stream_round_trips_through_mcap_with_decisions_and_camera(tmp_path):
    stream = corridor_stream(4.0, camera=True, decisions_hz=2.0, detections={1.0: (4,)})
    path = tmp_path / "run.mcap"
    write_mcap(path, stream)
    trajectory = read_trajectory(path)  # topics=None: finds camera, decisions and detections
    assert trajectory.shape == (8,)
    assert {keys.PIXELS, keys.ACTION, keys.ACTION_LOG_PROB, keys.BEHAVIOUR_ACTION_PROBS} <= set(trajectory.keys())
    assert trajectory[keys.ACTION].tolist() == [(5 * k) % 3 for k in range(8)]
    assert trajectory[keys.NEXT, keys.COVERAGE][-1, 2].item() == 1.0
    assert [int(p.unique().item()) for p in trajectory[keys.PIXELS]] == [5 * k for k in range(8)]


def _write_subt_log(path, seconds: float = 6.0, hz: float = 10.0) -> None:
    """A SubT-style log written with mcap_ros2's own encoder (a second path, not ours):
    a 3D LiDAR (PointCloud2) in a corridor with walls at y = ±1 m, ground and ceiling
    points outside the height band, poses as TF map → odom → base_link, raw rgb8 images."""
    from mcap_ros2.writer import Writer

    from opere_rl.io.ros2_msgs import definition

    def stamp(t):
        ns = int(round(t * 1e9))
        return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}

    along = np.linspace(-8, 8, 161)
    with open(path, "wb") as file:
        writer = Writer(file)
        cloud = writer.register_msgdef("sensor_msgs/msg/PointCloud2", definition("sensor_msgs/msg/PointCloud2"))
        tf = writer.register_msgdef("tf2_msgs/msg/TFMessage", definition("tf2_msgs/msg/TFMessage"))
        image = writer.register_msgdef("sensor_msgs/msg/Image", definition("sensor_msgs/msg/Image"))
        for i in range(int(seconds * hz) + 1):
            t = 50.0 + i / hz
            x = 0.5 * (t - 50.0)  # base_link in odom
            ns = int(round(t * 1e9))
            transforms = [
                {"header": {"stamp": stamp(t), "frame_id": "map"}, "child_frame_id": "odom",
                 "transform": {"translation": {"x": 1.0, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
                {"header": {"stamp": stamp(t), "frame_id": "odom"}, "child_frame_id": "base_link",
                 "transform": {"translation": {"x": x, "y": 0.0, "z": 0.0}, "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}},
            ]
            writer.write_message("/tf", tf, {"transforms": transforms}, log_time=ns, publish_time=ns)
            walls = [np.stack([along, np.full_like(along, side), np.full_like(along, 0.5)], 1) for side in (-1.0, 1.0)]
            ground = np.stack([along, np.zeros_like(along), np.full_like(along, -1.0)], 1)
            ceiling = np.stack([along, np.zeros_like(along), np.full_like(along, 2.0)], 1)
            points = np.concatenate(walls + [ground, ceiling]).astype(np.float32)
            padded = np.zeros((len(points), 4), dtype=np.float32)
            padded[:, :3] = points
            writer.write_message(
                "/velodyne_points", cloud,
                {"header": {"stamp": stamp(t), "frame_id": "base_link"}, "height": 1, "width": len(points),
                 "fields": [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")],
                 "is_bigendian": False, "point_step": 16, "row_step": 16 * len(points),
                 "data": padded.tobytes(), "is_dense": True},
                log_time=ns, publish_time=ns,
            )
            pixels = np.full((6, 8, 3), (i, 2 * i, 3 * i), dtype=np.uint8)
            writer.write_message(
                "/camera/image_raw", image,
                {"header": {"stamp": stamp(t), "frame_id": "camera"}, "height": 6, "width": 8, "encoding": "rgb8",
                 "is_bigendian": 0, "step": 24, "data": pixels.tobytes()},
                log_time=ns, publish_time=ns,
            )
        writer.finish()


def test_an_organized_pointcloud2_keeps_its_no_returns_by_column(tmp_path):
    """An Ouster-style organized PointCloud2 (rings × columns, NaN for a ray without a return, padded
    points), written by mcap_ros2's own encoder: the decoder keeps the finite points in the height band and
    the azimuth of every column holding a NaN, each within float rounding of the sweep's."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    from opere_rl.io.ros2_msgs import decode_point_cloud, definition

    rings, columns = 4, 256
    azimuth = 0.3 - 2 * np.pi * np.arange(columns) / columns  # clockwise, as Ouster's columns
    distance = np.where(np.cos(azimuth) > 0.5, np.nan, 3.0)  # nothing within range ahead (±60°)
    heights = np.array([-2.0, 0.0, 0.5, 3.0])  # two rings outside the height band (-1, 2)
    grid = np.zeros((rings, columns, 4), np.float32)
    grid[..., 0] = distance * np.cos(azimuth)
    grid[..., 1] = distance * np.sin(azimuth)
    grid[..., 2] = np.where(np.isnan(distance), np.nan, heights[:, None])
    path = tmp_path / "ouster.mcap"
    with open(path, "wb") as file:
        writer = Writer(file)
        schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", definition("sensor_msgs/msg/PointCloud2"))
        writer.write_message(
            "/ouster/points", schema,
            {"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "os_lidar"}, "height": rings, "width": columns,
             "fields": [{"name": n, "offset": 4 * k, "datatype": 7, "count": 1} for k, n in enumerate("xyz")],
             "is_bigendian": False, "point_step": 16, "row_step": 16 * columns, "data": grid.tobytes(), "is_dense": False},
            log_time=10**9, publish_time=10**9,
        )
        writer.finish()
    with open(path, "rb") as file:
        (_, _, message), = make_reader(file).iter_messages()
    _, cloud = decode_point_cloud(message.data, 1.0, (-1.0, 2.0))
    open_columns = np.flatnonzero(np.isnan(distance))
    assert len(cloud.points) == 2 * (columns - len(open_columns))
    np.testing.assert_allclose(np.angle(np.exp(1j * (cloud.no_return_azimuths - azimuth[open_columns]))), 0.0, atol=1e-5)


def test_subt_style_log_with_pointcloud_tf_and_raw_images(tmp_path):
    path = tmp_path / "subt.mcap"
    _write_subt_log(path)
    topics = TopicMap(scan="/velodyne_points", odom=None, tf="/tf", camera="/camera/image_raw")
    trajectory = read_trajectory(path, topics, camera_size=6)
    assert trajectory.shape == (12,)  # ticks at 0, 0.5, ..., 6 s
    # Pose: map → odom (+1 m) composed with odom → base_link (0.5 m/s).
    np.testing.assert_allclose(trajectory[keys.POSE][:, 0].numpy(), 1.0 + 0.25 * np.arange(12), atol=1e-5)
    np.testing.assert_allclose(trajectory[keys.POSE][:, 1:].numpy(), 0.0, atol=1e-6)
    # Raw rgb8 frames, centre-cropped to 6×6: the frame of tick k is index 5k.
    first = trajectory[keys.PIXELS][:, :, 0, 0]
    assert first.tolist() == [[5 * k, 10 * k, 15 * k] for k in range(12)]
    # The LiDAR's coverage grows as the robot drives down the corridor.
    lidar = trajectory[keys.NEXT, keys.COVERAGE][:, 1]
    assert (lidar[1:] >= lidar[:-1]).all() and lidar[-1] > lidar[0]


def test_pointcloud_height_band_keeps_ground_and_ceiling_out_of_the_map(tmp_path):
    from opere_rl.io.mcap import iter_sensor_stream
    from opere_rl.mapping import ExplorationMapper
    from opere_rl.mapping.pointcloud import pointcloud_to_scan

    path = tmp_path / "subt.mcap"
    _write_subt_log(path, seconds=0.0)
    topics = TopicMap(scan="/velodyne_points", odom=None, tf="/tf")
    clouds = [m for m in iter_sensor_stream(path, topics) if isinstance(m, PointCloud)]
    assert len(clouds) == 1 and set(np.round(clouds[0].points[:, 2], 3).tolist()) == {0.5}
    mapper = ExplorationMapper()
    mapper.observe_scan(pointcloud_to_scan(clouds[0]), Pose2D(0.0, 1.0, 0.0, 0.0))
    rows, cols = np.nonzero(mapper.grid.occupied())
    _, y = mapper.grid.cell_centres(rows, cols)
    assert len(y) > 0 and np.all(np.abs(np.abs(y) - 1.0) < 0.11)  # only the walls at y = ±1


def test_missing_file_and_foreign_file_are_clear_errors(tmp_path):
    with pytest.raises(OpereError, match="nope.mcap"):
        read_trajectory(tmp_path / "nope.mcap")
    foreign = tmp_path / "notes.txt"
    foreign.write_text("hello, this is not a robot log\n")
    with pytest.raises(OpereError, match="notes.txt"):
        read_trajectory(foreign)


def test_explicit_missing_topic_lists_the_topics_present(tmp_path):
    path = tmp_path / "run.mcap"
    write_mcap(path, corridor_stream(2.0))
    with pytest.raises(OpereError, match=r"/camera/front.*(/scan|/odom)"):
        read_trajectory(path, TopicMap(camera="/camera/front"))


@pytest.mark.slow
@pytest.mark.parametrize("name, scans", [("mit-csail", 1988), ("aces", 7374)])
def test_real_radish_logs_become_trajectories(radish, name, scans):
    trajectory, report = read_trajectory_with_report(radish / f"{name}.clf.bz2")
    assert report.messages["LaserScan"] == scans
    assert trajectory.shape[0] > 400  # minutes of robot time at 2 Hz
    weights = torch.tensor([0.001, 0.0005, 1.0])
    for episode in trajectory[keys.EPISODE].unique():
        steps = trajectory[trajectory[keys.EPISODE] == episode]
        # The rewards of an episode telescope to its weighted coverage gain.
        gain = steps[keys.NEXT, keys.COVERAGE][-1] - steps[keys.COVERAGE][0]
        assert steps[keys.NEXT, keys.REWARD].sum().item() == pytest.approx((gain @ weights).item(), rel=1e-4)
        assert steps[keys.STEP].tolist() == list(range(steps.shape[0]))


def test_poses_from_tf_equal_poses_from_odometry(tmp_path):
    path = tmp_path / "run.mcap"
    write_mcap(path, corridor_stream(4.0))  # the writer mirrors each pose on /tf (odom → base_link)
    from_odom = read_trajectory(path)
    from_tf = read_trajectory(path, TopicMap(odom=None, tf="/tf", fixed_frame="odom", base_frame="base_link"))
    assert_same_trajectory(from_odom, from_tf)
