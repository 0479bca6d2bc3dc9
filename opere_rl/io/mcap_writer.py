"""Writing the sensor stream to a ROS 2 MCAP file, atomically: :class:`McapSensorWriter`, :func:`write_mcap`.

Part of :mod:`opere_rl.io.mcap`.
"""

from __future__ import annotations

import io
import json
import os
import struct
import tempfile
from os import PathLike
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from mcap.writer import CompressionType, Writer

from opere_rl.errors import OpereError
from opere_rl.io import ros2_msgs
from opere_rl.io.mcap_json import DECISION_SCHEMA, DETECTIONS_SCHEMA, JSON_SCHEMAS, encode_decision, encode_detections
from opere_rl.io.mcap_topics import DEFAULT_TOPICS, TopicMap, stamp_to_ns
from opere_rl.messages import CameraFrame, Decision, Detections, LaserScan, OccupancyMap, PointCloud, Pose2D, SensorMessage


def _encode_compressed(frame: CameraFrame, stamp_ns: int, image_format: str, jpeg_quality: int) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    image = Image.fromarray(np.ascontiguousarray(frame.image, dtype=np.uint8), mode="RGB")
    if image_format == "png":
        image.save(buffer, format="PNG", compress_level=1)
    else:
        image.save(buffer, format="JPEG", quality=jpeg_quality)
    return ros2_msgs.encode_compressed_image(frame.frame_id, stamp_ns, image_format, buffer.getvalue())


def _check_shape(message: SensorMessage) -> str | None:
    """Why ``message``'s arrays cannot be written, or None."""
    if isinstance(message, CameraFrame):
        image = np.asarray(message.image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            return f"a camera image must be uint8 [H, W, 3], not {image.dtype} {list(image.shape)}"
    if isinstance(message, LaserScan) and np.ndim(message.ranges) != 1:
        return f"scan ranges must be [N], not {list(np.shape(message.ranges))}"
    if isinstance(message, OccupancyMap) and np.ndim(message.data) != 2:
        return f"map data must be [H, W], not {list(np.shape(message.data))}"
    if isinstance(message, PointCloud) and (np.ndim(message.points) != 2 or np.shape(message.points)[1] != 3):
        return f"cloud points must be [N, 3], not {list(np.shape(message.points))}"
    return None


def _new_file_mode() -> int:
    """The permissions a new file gets under the process umask (mkstemp's are 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_IMAGE_FORMATS = ("png", "jpeg", "raw")


class McapSensorWriter:
    """Writes stream messages to a ROS 2 MCAP file, atomically.

    ::

        with McapSensorWriter("run.mcap") as writer:
            for message in stream:
                writer.write(message)

    Each message type goes to its topic of ``topics`` unless ``write`` names
    one: LaserScan and PointCloud -> ``scan`` (sensor_msgs/msg/LaserScan,
    PointCloud2 of float32 x, y, z), Pose2D -> ``odom`` (nav_msgs/msg/Odometry,
    yaw as a z rotation), CameraFrame -> ``camera`` (CompressedImage with
    ``image_format`` "png" or "jpeg" at ``jpeg_quality``; ``"raw"``:
    sensor_msgs/msg/Image rgb8), OccupancyMap -> ``map`` (OccupancyGrid),
    Decision -> ``decision`` and Detections -> ``detections`` (JSON).
    Each Pose2D is also written as a TF transform (its frame → its child frame)
    on ``tf_topic`` (None: no TF), so Foxglove and RViz place the robot.
    Log time = publish time = header stamp = the message's stamp.

    The file is written beside ``path`` under a temporary name and renamed
    into place when the ``with`` block ends; an exception inside it deletes
    the temporary file and leaves ``path`` untouched. ``chunk_size`` (bytes)
    and ``compression`` ("zstd", "lz4", "none") set the MCAP chunking.
    """

    def __init__(
        self,
        path: str | PathLike,
        *,
        image_format: str = "png",
        topics: TopicMap = DEFAULT_TOPICS,
        jpeg_quality: int = 90,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        tf_topic: str | None = "/tf",
    ):
        if image_format not in _IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {_IMAGE_FORMATS}, not {image_format!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {tuple(_COMPRESSION)}, not {compression!r}")
        self.path = Path(path)
        self.count = 0
        self._topics = topics
        self._image_format = image_format
        self._jpeg_quality = jpeg_quality
        self._tf_topic = tf_topic
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._schemas: dict[str, int] = {}
        self._last_ns: dict[str, int] = {}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)  # as ``ingest --out`` makes its folder
            descriptor, temporary = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".part")
        except OSError as error:
            raise OpereError(f"cannot create the file ({error.strerror})", self.path) from None
        self._temporary = Path(temporary)
        self._file = os.fdopen(descriptor, "wb")
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression], enable_data_crcs=True
        )
        self._writer.start(profile="ros2", library="opere_rl")

    def __enter__(self) -> McapSensorWriter:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()

    def write(self, message: SensorMessage, topic: str | None = None) -> None:
        """Append ``message`` on ``topic`` (default: its type's topic in ``topics``)."""
        role, schema_name, encode = self._output(message)
        topic = topic or getattr(self._topics, role)
        if topic is None:
            kind = type(message).__name__
            raise OpereError(f"no topic for {kind} messages: set topics.{role} or pass topic=", self.path)
        stamp_ns, problem = self._checked_stamp_ns(message, topic)
        if problem is None:
            try:
                payload = encode(message, stamp_ns)
            except (struct.error, ValueError, TypeError, OverflowError) as error:
                problem = str(error)
        if problem is not None:
            raise OpereError(f"cannot write a {type(message).__name__}: {problem}", self.path)
        self._add(topic, schema_name, payload, stamp_ns)
        if isinstance(message, Pose2D) and self._tf_topic is not None:
            self._add(self._tf_topic, ros2_msgs.TF_MESSAGE, ros2_msgs.encode_tf_message(message, stamp_ns), stamp_ns)
        self.count += 1  # stream messages written (their TF mirrors are not counted)

    def _add(self, topic: str, schema_name: str, payload: bytes, stamp_ns: int) -> None:
        self._last_ns[topic] = stamp_ns
        channel_id = self._channel(topic, schema_name)
        self._writer.add_message(
            channel_id, log_time=stamp_ns, data=payload, publish_time=stamp_ns, sequence=self.count
        )

    def close(self) -> None:
        """Finish the file and move it to ``path``."""
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.chmod(self._temporary, _new_file_mode())
            os.replace(self._temporary, self.path)
        except BaseException:
            self.discard()
            raise

    def discard(self) -> None:
        """Abandon the file: delete the temporary file, leave ``path`` as it was."""
        self._file.close()
        self._temporary.unlink(missing_ok=True)

    def _checked_stamp_ns(self, message: SensorMessage, topic: str) -> tuple[int, str | None]:
        """``message``'s stamp in ns, and why it cannot be written on ``topic`` (None if it can)."""
        try:
            stamp_ns = stamp_to_ns(message.stamp)
        except (ValueError, OverflowError):
            return 0, f"stamp {message.stamp} is not a finite time"
        if stamp_ns < 0:
            return stamp_ns, f"stamp {message.stamp} s is negative"
        if stamp_ns < self._last_ns.get(topic, 0):
            return stamp_ns, f"stamp {message.stamp:.9f} s on {topic} comes before the previous message's"
        return stamp_ns, _check_shape(message)

    def _output(self, message: SensorMessage) -> tuple[str, str, Callable[[SensorMessage, int], bytes]]:
        """(role, schema name, encoder) for ``message``'s type."""
        if isinstance(message, CameraFrame):
            if self._image_format == "raw":
                return "camera", ros2_msgs.IMAGE, ros2_msgs.encode_image
            return "camera", ros2_msgs.COMPRESSED_IMAGE, self._encode_compressed
        try:
            return _OUTPUTS[type(message)]
        except KeyError:
            kind = type(message).__name__
            raise OpereError(f"cannot write a {kind}: not a sensor-stream message", self.path) from None

    def _encode_compressed(self, frame: CameraFrame, stamp_ns: int) -> bytes:
        return _encode_compressed(frame, stamp_ns, self._image_format, self._jpeg_quality)

    def _channel(self, topic: str, schema_name: str) -> int:
        """The channel of ``topic``, registered with its schema on first use."""
        if topic in self._channels:
            channel_id, registered = self._channels[topic]
            if registered != schema_name:
                raise OpereError(f"topic {topic} already carries {registered}, not {schema_name}", self.path)
            return channel_id
        if schema_name not in self._schemas:
            if schema_name in JSON_SCHEMAS:
                encoding, text = "jsonschema", json.dumps(JSON_SCHEMAS[schema_name])
            else:
                encoding, text = "ros2msg", ros2_msgs.MESSAGE_DEFINITIONS[schema_name]
            self._schemas[schema_name] = self._writer.register_schema(schema_name, encoding, text.encode())
        message_encoding = "json" if schema_name in JSON_SCHEMAS else "cdr"
        channel_id = self._writer.register_channel(topic, message_encoding, self._schemas[schema_name])
        self._channels[topic] = (channel_id, schema_name)
        return channel_id


_OUTPUTS: dict[type, tuple[str, str, Callable]] = {
    LaserScan: ("scan", ros2_msgs.LASER_SCAN, ros2_msgs.encode_laser_scan),
    PointCloud: ("scan", ros2_msgs.POINT_CLOUD2, ros2_msgs.encode_point_cloud),
    Pose2D: ("odom", ros2_msgs.ODOMETRY, ros2_msgs.encode_odometry),
    OccupancyMap: ("map", ros2_msgs.OCCUPANCY_GRID, ros2_msgs.encode_occupancy_grid),
    Decision: ("decision", DECISION_SCHEMA, encode_decision),
    Detections: ("detections", DETECTIONS_SCHEMA, encode_detections),
}


def write_mcap(path: str | PathLike, stream: Iterable[SensorMessage], **writer_options) -> int:
    """Write ``stream`` to ``path`` (options: :class:`McapSensorWriter`'s); returns the messages written."""
    with McapSensorWriter(path, **writer_options) as writer:
        for message in stream:
            writer.write(message)
    return writer.count
