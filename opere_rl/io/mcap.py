"""ROS 2 MCAP files <-> the sensor stream.

Writing: :class:`McapSensorWriter` (or :func:`write_mcap`) writes stream
messages as standard ROS 2 messages (CDR) that Foxglove and ``ros2 bag`` read,
plus two JSON channels for the planner's decisions and detections, into a
temporary file that is renamed into place only when complete.

Reading: :func:`iter_sensor_stream` streams the messages of the chosen topics
in log-time order, one chunk at a time, as stream dataclasses. Every record
read is checked (CRCs of the chunks and of the summary, bounds, CDR layout),
so a damaged file raises :class:`~opere_rl.errors.OpereError` rather than
yielding different data; ``recover=True`` reads the intact prefix of a
truncated file instead.

Stamps: a message's stamp is its log time, integer nanoseconds on disk. The
writer rounds ``stamp`` to the nearest nanosecond and the reader returns
``ns / 1e9`` correctly rounded (:func:`stamp_to_ns`, :func:`ns_to_stamp`), so a
stamp that came from an MCAP file, or any stamp past about 52 days (where a
float64 is coarser than 1 ns), round-trips bit for bit; other stamps come back
quantised to 1 ns once, then stay fixed. Float32 fields on the wire (LaserScan
angles and ranges, the map resolution) come back as the float32 values.
"""

from __future__ import annotations

import io

import dataclasses
import functools
import heapq
import itertools
import json
import math
import os
import struct
import tempfile
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from os import PathLike
from pathlib import Path
from typing import Callable, Iterable, Iterator, NamedTuple

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer

from opere_rl.errors import OpereError
from opere_rl.io import ros2_msgs
from opere_rl.messages import CameraFrame, Decision, Detection, Detections, LaserScan, OccupancyMap, PointCloud, Pose2D, SensorMessage
from opere_rl.keys import NUM_CANDIDATE_FEATURES

_NS_PER_S = 1_000_000_000
_ROLES = ("scan", "odom", "camera", "map", "decision", "detections", "tf")


@dataclass(frozen=True)
class TopicMap:
    """Which topic carries what.

    ``scan``: a LaserScan or a PointCloud2 topic. ``camera``: a CompressedImage
    (PNG/JPEG) or an Image (rgb8, bgr8, mono8) topic. The pose comes from
    ``odom`` (Odometry), or, with ``odom=None`` and ``tf`` set, from the TF
    tree: the transform ``fixed_frame`` -> ``base_frame`` composed from the
    latest transform of each frame (``tf_static`` joins in where the file has
    it), reduced to (x, y, yaw) and yielded at each TF message that moves it.
    A scan or cloud in another frame linked to ``base_frame`` by TF (e.g.
    ``base_link -> laser`` on ``tf_static``) carries that link as its ``mount``.
    ``decision`` and ``detections`` are the JSON channels of the writer.
    """

    scan: str | None = "/scan"
    odom: str | None = "/odom"
    camera: str | None = None
    map: str | None = None
    decision: str | None = None
    detections: str | None = None
    tf: str | None = None
    fixed_frame: str = "map"
    base_frame: str = "base_link"
    tf_static: str = "/tf_static"

    def __post_init__(self) -> None:
        if self.odom is not None and self.tf is not None:
            raise ValueError("the pose comes from odom or from tf: pass odom=None to use tf")
        named = [getattr(self, role) for role in _ROLES if getattr(self, role) is not None]
        if self.tf is not None:
            named.append(self.tf_static)
        if len(set(named)) != len(named):
            raise ValueError(f"a topic is named for two roles in {self}")

    def roles(self) -> dict[str, str]:
        """topic -> role (``"scan"``, ..., ``"tf"``, ``"tf_static"``) of each topic read."""
        roles = {getattr(self, role): role for role in _ROLES if getattr(self, role) is not None}
        if self.tf is not None:
            roles[self.tf_static] = "tf_static"
        return roles


#: The topics :class:`McapSensorWriter` writes to, and those ``topics=None`` reads.
DEFAULT_TOPICS = TopicMap(
    camera="/camera/image/compressed",
    map="/map",
    decision="/exploration/decision",
    detections="/exploration/detections",
)


def stamp_to_ns(stamp: float) -> int:
    """``stamp`` (seconds) as the nearest integer nanosecond, computed exactly."""
    numerator, denominator = float(stamp).as_integer_ratio()
    return (2 * numerator * _NS_PER_S + denominator) // (2 * denominator)


def ns_to_stamp(ns: int) -> float:
    """Nanoseconds as seconds, correctly rounded to float64."""
    return ns / _NS_PER_S


# ---------------------------------------------------------------------------
# The JSON channels


_DECISION_SCHEMA = "opere_rl/Decision"
_DETECTIONS_SCHEMA = "opere_rl/Detections"
_NUMBERS = {"type": "array", "items": {"type": ["number", "null"]}}
_JSON_SCHEMAS = {
    _DECISION_SCHEMA: {
        "title": _DECISION_SCHEMA,
        "description": "A global-planner decision: candidate viewpoints (robot frame), validity, choice, "
        "behaviour probabilities (null: NaN)",
        "type": "object",
        "properties": {
            "candidates": {"type": "array", "items": _NUMBERS},
            "mask": {"type": "array", "items": {"type": "boolean"}},
            "action": {"type": "integer"},
            "probs": _NUMBERS,
            "end": {"type": ["string", "null"], "enum": ["terminated", "truncated", None]},
        },
        "required": ["candidates", "mask", "action", "probs"],
    },
    _DETECTIONS_SCHEMA: {
        "title": _DETECTIONS_SCHEMA,
        "description": "Objects detected at this time, world positions (null: unknown)",
        "type": "object",
        "properties": {
            "objects": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "object_id": {"type": "integer"},
                        "label": {"type": "string"},
                        "x": {"type": ["number", "null"]},
                        "y": {"type": ["number", "null"]},
                    },
                    "required": ["object_id", "label", "x", "y"],
                },
            }
        },
        "required": ["objects"],
    },
}


def _json_numbers(array: np.ndarray) -> list:
    """Nested lists of Python floats, NaN as None (JSON has no NaN)."""
    array = np.asarray(array)
    return np.where(np.isnan(array), None, array.astype(object)).tolist()


def _json_float(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _encode_decision(decision: Decision, stamp_ns: int) -> bytes:
    record = {
        "candidates": _json_numbers(np.asarray(decision.candidates, dtype=np.float32)),
        "mask": np.asarray(decision.mask, dtype=bool).tolist(),
        "action": int(decision.action),
        "probs": _json_numbers(np.asarray(decision.probs, dtype=np.float32)),
    }
    if decision.end is not None:
        record["end"] = decision.end
    return json.dumps(record, allow_nan=False).encode()


def _decode_decision(payload: bytes, stamp: float) -> Decision:
    """Candidates float32 [K, F] (F = NUM_CANDIDATE_FEATURES when K = 0), mask bool [K], probs float32 [K']."""
    record = json.loads(payload)
    mask = np.array(record["mask"], dtype=bool).reshape(-1)
    candidates = np.array(record["candidates"], dtype=np.float32)
    candidates = candidates.reshape(len(mask), -1) if len(mask) else candidates.reshape(0, NUM_CANDIDATE_FEATURES)
    probs = np.array(record["probs"], dtype=np.float32).reshape(-1)
    return Decision(stamp, candidates, mask, int(record["action"]), probs, record.get("end"))


def _encode_detections(detections: Detections, stamp_ns: int) -> bytes:
    objects = [
        {"object_id": int(o.object_id), "label": o.label, "x": _json_numbers(o.x), "y": _json_numbers(o.y)}
        for o in detections.objects
    ]
    return json.dumps({"objects": objects}, allow_nan=False).encode()


def _decode_detections(payload: bytes, stamp: float) -> Detections:
    objects = json.loads(payload)["objects"]
    return Detections(
        stamp,
        tuple(
            Detection(int(o["object_id"]), str(o["label"]), _json_float(o["x"]), _json_float(o["y"])) for o in objects
        ),
    )


# ---------------------------------------------------------------------------
# Writing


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
            if schema_name in _JSON_SCHEMAS:
                encoding, text = "jsonschema", json.dumps(_JSON_SCHEMAS[schema_name])
            else:
                encoding, text = "ros2msg", ros2_msgs.MESSAGE_DEFINITIONS[schema_name]
            self._schemas[schema_name] = self._writer.register_schema(schema_name, encoding, text.encode())
        message_encoding = "json" if schema_name in _JSON_SCHEMAS else "cdr"
        channel_id = self._writer.register_channel(topic, message_encoding, self._schemas[schema_name])
        self._channels[topic] = (channel_id, schema_name)
        return channel_id


_OUTPUTS: dict[type, tuple[str, str, Callable]] = {
    LaserScan: ("scan", ros2_msgs.LASER_SCAN, ros2_msgs.encode_laser_scan),
    PointCloud: ("scan", ros2_msgs.POINT_CLOUD2, ros2_msgs.encode_point_cloud),
    Pose2D: ("odom", ros2_msgs.ODOMETRY, ros2_msgs.encode_odometry),
    OccupancyMap: ("map", ros2_msgs.OCCUPANCY_GRID, ros2_msgs.encode_occupancy_grid),
    Decision: ("decision", _DECISION_SCHEMA, _encode_decision),
    Detections: ("detections", _DETECTIONS_SCHEMA, _encode_detections),
}


def write_mcap(path: str | PathLike, stream: Iterable[SensorMessage], **writer_options) -> int:
    """Write ``stream`` to ``path`` (options: :class:`McapSensorWriter`'s); returns the messages written."""
    with McapSensorWriter(path, **writer_options) as writer:
        for message in stream:
            writer.write(message)
    return writer.count


# ---------------------------------------------------------------------------
# Reading the MCAP container


_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start time, end time, uncompressed size, CRC, compression length
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary CRC
_FOOTER_AND_MAGIC = _FOOTER.size + len(_MAGIC)
#: Bounds on what one record may make the reader hold, so that a hostile file stays within memory:
#: a chunk's compressed and uncompressed bytes, a schema or channel record, the summary section, and the
#: messages of chunks that overlap in time (payload bytes plus ~160 bytes of bookkeeping each).
_MAX_CHUNK = 128 << 20
_MAX_DIRECTORY_RECORD = 16 << 20
_MAX_SUMMARY = 256 << 20
_MAX_HELD = 256 << 20
_MESSAGE_OVERHEAD = 160
#: A file of more than this many chunks that average under _MIN_MEAN_CHUNK bytes is refused: reading it
#: costs per chunk, not per byte (a writer with a tiny chunk size, or a file built to stall the reader).
_MAX_TINY_CHUNKS = 100_000
_MIN_MEAN_CHUNK = 4096
_SKIPPED_OPCODES = frozenset(
    {
        Opcode.HEADER,
        Opcode.MESSAGE_INDEX,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT,
        Opcode.ATTACHMENT_INDEX,
        Opcode.STATISTICS,
        Opcode.METADATA,
        Opcode.METADATA_INDEX,
        Opcode.SUMMARY_OFFSET,
        Opcode.DATA_END,
    }
)
_RawMessage = tuple[int, int, bytes]  # log time (ns), channel id, payload
_Batch = tuple[int, list[_RawMessage]]  # start time (ns; no message is earlier), messages
_RECOVER_HINT = "pass recover=True (--recover) to read its intact prefix"


class _ChunkEntry(NamedTuple):
    """What the reader uses of a Chunk Index record: where the chunk is and which channels it holds."""

    start_time: int  # ns: no message of the chunk is earlier
    offset: int  # file offset of the Chunk record
    length: int  # bytes of the Chunk record
    channels: frozenset[int]  # channel ids with messages in it (empty: not indexed)


def _mib(size: int) -> str:
    return f"{size / 2**20:.0f} MiB"


def _too_many_tiny_chunks(count: int, size: int) -> str | None:
    """Why ``count`` chunks in ``size`` bytes are refused, or None."""
    if count > _MAX_TINY_CHUNKS and size < count * _MIN_MEAN_CHUNK:
        return (
            f"{count} chunks averaging {size // count} bytes: more than {_MAX_TINY_CHUNKS} chunks under "
            f"{_MIN_MEAN_CHUNK} bytes on average are not read (rewrite the file with larger chunks)"
        )
    return None


class _Damaged(Exception):
    """A record that cannot be read (the message says where and why)."""


class _Truncated(_Damaged):
    """The file ends before its footer."""


#: What parsing a damaged record can raise, from mcap, zstandard, lz4, struct and numpy.
_PARSE_ERRORS = (
    McapError,
    zstandard.ZstdError,
    struct.error,
    ValueError,
    KeyError,
    IndexError,
    RuntimeError,
    MemoryError,
    OverflowError,
)


@dataclass
class ReadStats:
    """What :func:`iter_sensor_stream` read, filled in as it goes.

    ``messages``: messages read per topic. ``bytes_used`` of ``bytes_total``:
    the length of the intact part of the file the messages came from.
    ``recovered``: recovery stopped at a damaged record (``stop_reason``) and
    only the prefix before it was read. ``first_time``/``last_time``: log
    times (s) of the first and last message read.
    """

    messages: dict[str, int] = field(default_factory=dict)
    bytes_used: int = 0
    bytes_total: int = 0
    recovered: bool = False
    stop_reason: str | None = None
    first_time: float | None = None
    last_time: float | None = None

    @property
    def seconds(self) -> float:
        """Seconds of log read."""
        return 0.0 if self.first_time is None else self.last_time - self.first_time

    def count_message(self, topic: str, stamp: float) -> None:
        """Note one message read on ``topic`` at log time ``stamp``."""
        self.messages[topic] = self.messages.get(topic, 0) + 1
        if self.first_time is None:
            self.first_time = stamp
        self.last_time = stamp


@dataclass
class _Directory:
    """The schemas and channels of a file, by id."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)

    def add(self, opcode: int, body: bytes) -> None:
        """Register a Schema or Channel record's ``body``."""
        stream = ReadDataStream(BytesIO(body))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(stream)
            self.schemas[schema.id] = schema
        else:
            channel = Channel.read(stream)
            self.channels[channel.id] = channel

    def topics(self) -> dict[str, str]:
        """topic -> schema name ("" without a schema)."""
        return {
            channel.topic: getattr(self.schemas.get(channel.schema_id), "name", "")
            for channel in self.channels.values()
        }


def _check_file(path: Path) -> int:
    """The size of ``path``, which must be a file that starts like an MCAP file."""
    if not path.exists():
        raise OpereError("no such file", path)
    if path.is_dir():
        raise OpereError("is a folder, not an MCAP file (a rosbag2 bag folder holds .mcap files)", path)
    size = path.stat().st_size
    if size == 0:
        raise OpereError("empty file (0 bytes), not an MCAP file", path)
    try:
        with open(path, "rb") as file:
            head = file.read(len(_MAGIC))
    except OSError as error:
        raise OpereError(f"cannot read the file ({error.strerror})", path) from None
    if head != _MAGIC[: len(head)]:
        raise OpereError(f"not an MCAP file (bad magic {head.hex(' ')})", path)
    if size < len(_MAGIC):
        raise OpereError(f"truncated MCAP file ({size} bytes, no footer); {_RECOVER_HINT}", path)
    return size


def _records(data: bytes, base: int = 0) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record in ``data`` (``base``: its file offset, for errors)."""
    position = 0
    while position < len(data):
        if position + _RECORD_HEAD.size > len(data):
            raise _Damaged(f"a record header at byte {base + position} is cut off")
        opcode, length = _RECORD_HEAD.unpack_from(data, position)
        start = position + _RECORD_HEAD.size
        if start + length > len(data):
            raise _Damaged(f"the record at byte {base + position} runs past its container")
        yield opcode, start, start + length
        position = start + length


def _read_summary(file, size: int) -> tuple[_Directory, list[_ChunkEntry]] | None:
    """The summary's directory and chunk indexes, checked against the footer's CRC.

    None when the footer says there is no summary. Raises _Truncated without
    a footer, _Damaged when the summary does not check out: over
    ``_MAX_SUMMARY``, chunk indexes pointing outside the data section
    (between the magic and the summary) or at overlapping bytes.
    """
    if size < len(_MAGIC) + _FOOTER_AND_MAGIC:
        raise _Truncated(f"truncated MCAP file ({size} bytes, no footer); {_RECOVER_HINT}")
    footer_offset = size - _FOOTER_AND_MAGIC
    file.seek(footer_offset)
    tail = file.read(_FOOTER_AND_MAGIC)
    opcode, length, summary_start, _, summary_crc = _FOOTER.unpack_from(tail)
    if tail[-len(_MAGIC) :] != _MAGIC or opcode != Opcode.FOOTER or length != _FOOTER.size - _RECORD_HEAD.size:
        raise _Truncated(f"truncated MCAP file (no footer: the writer did not finish it); {_RECOVER_HINT}")
    if summary_start == 0:
        return None
    if not len(_MAGIC) <= summary_start <= footer_offset:
        raise _Damaged(f"the footer points at a summary at byte {summary_start}, outside the file")
    if footer_offset - summary_start > _MAX_SUMMARY:
        raise _Damaged(f"the summary section is {footer_offset - summary_start} bytes, over the {_mib(_MAX_SUMMARY)} limit")
    file.seek(summary_start)
    summary = file.read(footer_offset - summary_start)
    if summary_crc and zlib.crc32(tail[: _FOOTER.size - 4], zlib.crc32(summary)) != summary_crc:
        raise _Damaged("the summary section fails its CRC check")
    directory, chunks = _Directory(), []
    channel_sets: dict[frozenset[int], frozenset[int]] = {}  # one object per distinct set
    for opcode, start, end in _records(summary, summary_start):
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            _check_record_length(opcode, end - start, summary_start + start - _RECORD_HEAD.size)
            directory.add(opcode, summary[start:end])
        elif opcode == Opcode.CHUNK_INDEX:
            entry = _chunk_entry(summary, start, end)
            chunks.append(entry._replace(channels=channel_sets.setdefault(entry.channels, entry.channels)))
            if len(chunks) > _MAX_TINY_CHUNKS:
                problem = _too_many_tiny_chunks(len(chunks), size)
                if problem is not None:
                    raise _Damaged(problem)
    _check_chunk_layout(chunks, summary_start)
    return directory, chunks


_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")  # message start time, end time, chunk offset, chunk length, map bytes
_MAP_ENTRY = struct.Struct("<HQ")  # channel id, message index offset


def _chunk_entry(summary: bytes, start: int, end: int) -> _ChunkEntry:
    """The Chunk Index record body ``summary[start:end]`` as a :class:`_ChunkEntry`."""
    start_time, _, offset, length, map_bytes = _CHUNK_INDEX_HEAD.unpack_from(summary, start)
    first = start + _CHUNK_INDEX_HEAD.size
    if map_bytes % _MAP_ENTRY.size or first + map_bytes > end:
        raise _Damaged(f"a chunk index at byte {start} has a malformed channel map")
    channels = frozenset(channel for channel, _ in _MAP_ENTRY.iter_unpack(summary[first : first + map_bytes]))
    return _ChunkEntry(start_time, offset, length, channels)


def _check_chunk_layout(chunks: list[_ChunkEntry], data_end: int) -> None:
    """_Damaged unless each chunk lies in the data section and no two overlap."""
    previous_end = len(_MAGIC)
    for chunk in sorted(chunks, key=lambda c: c.offset):
        end = chunk.offset + chunk.length
        if chunk.offset < previous_end or end > data_end or chunk.length < _RECORD_HEAD.size + _CHUNK_HEAD.size:
            where = "overlapping another chunk" if chunk.offset < previous_end and end <= data_end else "outside the data section"
            raise _Damaged(f"the chunk index points at bytes {chunk.offset}..{end}, {where}")
        if chunk.length > _RECORD_HEAD.size + _MAX_CHUNK:
            raise _Damaged(f"the chunk at byte {chunk.offset} is {chunk.length} bytes long, over the {_mib(_MAX_CHUNK)} limit")
        previous_end = end


def _chunk_content(body: bytes, offset: int) -> tuple[int, bytes]:
    """(message start time, decompressed records) of the Chunk record body at file ``offset``, CRC-checked."""
    start_time, _, uncompressed_size, crc, compression_length = _CHUNK_HEAD.unpack_from(body)
    position = _CHUNK_HEAD.size + compression_length
    compression = body[_CHUNK_HEAD.size : position].decode()
    (data_length,) = struct.unpack_from("<Q", body, position)
    data = body[position + 8 :]
    if data_length != len(data):
        raise _Damaged(f"the chunk at byte {offset} has inconsistent lengths")
    if uncompressed_size > _MAX_CHUNK:
        raise _Damaged(f"the chunk at byte {offset} declares {uncompressed_size} bytes, over the {_mib(_MAX_CHUNK)} limit")
    if compression not in ("zstd", "lz4", ""):
        raise _Damaged(f"the chunk at byte {offset} has unknown compression {compression!r}")
    content = _decompress(compression, data, uncompressed_size + 1)
    if len(content) > uncompressed_size:
        raise _Damaged(f"the chunk at byte {offset} expands past its declared {uncompressed_size} bytes")
    if len(content) != uncompressed_size or (crc and zlib.crc32(content) != crc):
        raise _Damaged(f"the chunk at byte {offset} fails its CRC check")
    return start_time, content


def _decompress(compression: str, data: bytes, limit: int) -> bytes:
    """At most ``limit`` bytes of ``data`` decompressed ("zstd", "lz4" or "" for none): a payload that
    expands further (whatever its own frame header says) stops there."""
    if compression == "":
        return data[:limit]
    if compression == "lz4":
        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=limit)
    parts, remaining = [], limit
    with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as reader:
        while remaining:
            part = reader.read(remaining)
            if not part:
                break
            parts.append(part)
            remaining -= len(part)
    return b"".join(parts)


def _chunk_messages(content: bytes, directory: _Directory, topics: Iterable[str]) -> list[_RawMessage]:
    """(log time, channel id, payload) of the messages on ``topics`` in a chunk; registers its schemas and channels."""
    messages = []
    for opcode, start, end in _records(content):
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(content, start)
            channel = directory.channels.get(channel_id)
            if channel is None:
                raise _Damaged(f"a message names channel {channel_id}, which the file never defines")
            if channel.topic in topics:
                messages.append((log_time, channel_id, content[start + _MESSAGE_HEAD.size : end]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            directory.add(opcode, content[start:end])
    return messages


def _indexed_batches(
    path: Path,
    size: int,
    directory: _Directory,
    chunks: list[_ChunkEntry],
    topics: frozenset[str],
    stats: ReadStats,
) -> Iterator[_Batch]:
    """(chunk start time, messages) of the chunks that hold ``topics``, by start time, through the chunk index
    (whose entries :func:`_read_summary` checked to lie in the file, apart)."""
    wanted = frozenset(channel.id for channel in directory.channels.values() if channel.topic in topics)
    chosen = [c for c in chunks if not c.channels or not wanted.isdisjoint(c.channels)]
    chosen.sort(key=lambda c: (c.start_time, c.offset))
    with open(path, "rb") as file:
        for chunk in chosen:
            file.seek(chunk.offset)
            yield chunk.start_time, _indexed_chunk(file.read(chunk.length), chunk.offset, directory, topics)
            stats.bytes_used = max(stats.bytes_used, chunk.offset + chunk.length)
    stats.bytes_used = size


def _indexed_chunk(record: bytes, offset: int, directory: _Directory, topics: frozenset[str]) -> list[_RawMessage]:
    """The messages on ``topics`` of the Chunk ``record`` the chunk index points at (file ``offset``)."""
    opcode, body_length = _RECORD_HEAD.unpack_from(record)
    if opcode != Opcode.CHUNK or body_length != len(record) - _RECORD_HEAD.size:
        raise _Damaged(f"no chunk record at byte {offset}, where the chunk index points")
    try:
        _, content = _chunk_content(record[_RECORD_HEAD.size :], offset)
        return _chunk_messages(content, directory, topics)
    except _PARSE_ERRORS as error:
        raise _Damaged(f"the chunk at byte {offset} does not decode ({type(error).__name__}: {error})") from None


def _linear_batches(
    path: Path, size: int, directory: _Directory, topics: frozenset[str], recover: bool, stats: ReadStats
) -> Iterator[_Batch]:
    """(start time, messages) of each chunk (or lone message) front to back, registering schemas and channels.

    With ``recover``, a damaged or cut-off record ends the read (noted in
    ``stats``) instead of raising.
    """
    position, chunks = len(_MAGIC), 0
    with open(path, "rb") as file:
        file.seek(position)
        while True:
            try:
                batch, end = _next_batch(file, position, size, directory, topics)
            except _Damaged as error:
                if not recover:
                    raise
                stats.recovered, stats.stop_reason = True, str(error)
                return
            chunks += batch is not None and batch[2]
            problem = _too_many_tiny_chunks(chunks, position) if chunks > _MAX_TINY_CHUNKS else None
            if problem is not None:
                raise OpereError(problem, path)
            if batch is not None:
                yield batch[:2]
            if end is None:  # past the footer
                stats.bytes_used = size
                return
            position = stats.bytes_used = end


def _next_batch(file, position: int, size: int, directory: _Directory, topics: frozenset[str]):
    """Read the record at ``position``: (its batch of messages and whether it is a chunk, or None; its end
    offset, None after the footer)."""
    head = file.read(_RECORD_HEAD.size)
    if len(head) < _RECORD_HEAD.size:
        raise _Truncated(f"the file ends at byte {size}, before its footer")
    opcode, length = _RECORD_HEAD.unpack(head)
    end = position + _RECORD_HEAD.size + length
    if end > size:
        raise _Truncated(f"the record at byte {position} is cut off by the end of the file at byte {size}")
    if opcode == Opcode.FOOTER:
        file.seek(end)
        if file.read(len(_MAGIC) + 1) != _MAGIC:
            raise _Damaged("the footer is not followed by the closing magic")
        return None, None
    if opcode in _SKIPPED_OPCODES or opcode >= 0x80:
        file.seek(end)
        return None, end
    if opcode not in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
        raise _Damaged(f"unknown record type {opcode:#04x} at byte {position}")
    _check_record_length(opcode, length, position)
    body = file.read(length)
    try:
        if opcode == Opcode.CHUNK:
            start_time, content = _chunk_content(body, position)
            return (start_time, _chunk_messages(content, directory, topics), True), end
        if opcode == Opcode.MESSAGE:
            messages = _chunk_messages(head + body, directory, topics)
            return (_MESSAGE_HEAD.unpack_from(body)[2], messages, False), end
        directory.add(opcode, body)
        return None, end
    except _PARSE_ERRORS as error:
        raise _Damaged(f"the record at byte {position} does not decode ({type(error).__name__}: {error})") from None


def _check_record_length(opcode: int, length: int, position: int) -> None:
    """_Damaged when a Chunk, Message, Schema or Channel record is longer than the reader holds."""
    limit = _MAX_DIRECTORY_RECORD if opcode in (Opcode.SCHEMA, Opcode.CHANNEL) else _MAX_CHUNK
    if length > limit:
        kind = {Opcode.SCHEMA: "schema", Opcode.CHANNEL: "channel", Opcode.CHUNK: "chunk"}.get(opcode, "message")
        raise _Damaged(f"the {kind} record at byte {position} is {length} bytes long, over the {_mib(limit)} limit")


def _merge(batches: Iterable[_Batch]) -> Iterator[tuple[int, int, int, bytes]]:
    """(log time, order, channel id, payload) of the batches' messages in log-time order (ties: file order).

    Batches come in order of their start time (no message in a batch is
    earlier), so a message is released once a batch starts after it; memory
    holds the batches that overlap in time.
    """
    heap: list[tuple[int, int, int, bytes]] = []
    order = itertools.count()
    released = -1
    held = 0  # bytes the heap holds, bookkeeping included
    for start_time, messages in batches:
        while heap and heap[0][0] < start_time:
            item = heapq.heappop(heap)
            released = item[0]
            held -= len(item[3]) + _MESSAGE_OVERHEAD
            yield item
        for log_time, channel_id, payload in messages:
            if log_time < released:
                raise _Damaged("messages are out of log-time order across chunks")
            heapq.heappush(heap, (log_time, next(order), channel_id, payload))
            held += len(payload) + _MESSAGE_OVERHEAD
        if held > _MAX_HELD:
            raise _Damaged(
                f"chunks overlapping in time hold more than {_mib(_MAX_HELD)} of messages "
                f"({len(heap)} messages not yet in log-time order)"
            )
    while heap:
        yield heapq.heappop(heap)


# ---------------------------------------------------------------------------
# Decoding to the sensor stream


_CDR_CODECS = {
    ("scan", ros2_msgs.LASER_SCAN): ros2_msgs.decode_laser_scan,
    ("scan", ros2_msgs.POINT_CLOUD2): ros2_msgs.decode_point_cloud,
    ("odom", ros2_msgs.ODOMETRY): ros2_msgs.decode_odometry,
    ("camera", ros2_msgs.COMPRESSED_IMAGE): ros2_msgs.decode_compressed_image,
    ("camera", ros2_msgs.IMAGE): ros2_msgs.decode_image,
    ("map", ros2_msgs.OCCUPANCY_GRID): ros2_msgs.decode_occupancy_grid,
}
_JSON_CODECS = {"decision": _decode_decision, "detections": _decode_detections}
_TF_ROLES = ("tf", "tf_static")


def _full_type_name(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    package, _, message = name.rpartition("/")
    return name if package.endswith("/msg") else f"{package}/msg/{message}"


def _compose(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    """The rigid transform ``a`` then ``b`` (each tx, ty, tz, qx, qy, qz, qw): the pose of b's child in a's parent."""
    ax, ay, az, qx, qy, qz, qw = a
    bx, by, bz, rx, ry, rz, rw = b
    # b's translation rotated by a's rotation: v + 2w (u x v) + 2 u x (u x v)
    cx, cy, cz = qy * bz - qz * by, qz * bx - qx * bz, qx * by - qy * bx
    dx, dy, dz = qy * cz - qz * cy, qz * cx - qx * cz, qx * cy - qy * cx
    return (
        ax + bx + 2.0 * (qw * cx + dx),
        ay + by + 2.0 * (qw * cy + dy),
        az + bz + 2.0 * (qw * cz + dz),
        qw * rx + qx * rw + qy * rz - qz * ry,
        qw * ry - qx * rz + qy * rw + qz * rx,
        qw * rz + qx * ry - qy * rx + qz * rw,
        qw * rw - qx * rx - qy * ry - qz * rz,
    )


class _TfTree:
    """The latest transform of each frame to its parent, and the pose of ``base`` in ``fixed``."""

    def __init__(self, fixed: str, base: str):
        self.fixed, self.base = fixed, base
        self.edges: dict[str, tuple[str, tuple[float, ...]]] = {}

    def link(self, parent: str, child: str, transform: tuple[float, ...]) -> None:
        """Set ``child``'s transform to ``parent``; ValueError where the link would close a cycle."""
        frames, frame = [child], parent
        while frame in self.edges and frame != child:
            frames.append(frame)
            frame = self.edges[frame][0]
        if frame == child:
            raise ValueError(f"TF frames form a cycle: {' -> '.join([*frames, child])}")
        self.edges[child] = (parent, transform)

    def chain(self, frame: str | None = None, root: str | None = None) -> list[str] | None:
        """The frames from ``frame`` (default ``base``) up to (not including) ``root`` (default ``fixed``);
        None while a link is missing."""
        frame, root = frame or self.base, root or self.fixed
        frames = []
        while frame != root:
            if frame not in self.edges or frame in frames:
                return None
            frames.append(frame)
            frame = self.edges[frame][0]
        return frames

    def mount(self, frame: str) -> tuple[float, float, float]:
        """(x, y, yaw) of ``frame`` in ``base`` (a sensor's mount); zeros where TF does not link them."""
        frames = self.chain(frame, self.base) if frame != self.base else None
        if not frames:
            return (0.0, 0.0, 0.0)
        x, y, _, qx, qy, qz, qw = self.pose(frames)
        return (x, y, ros2_msgs.yaw_of(qx, qy, qz, qw))

    def pose(self, frames: list[str]) -> tuple[float, ...]:
        """The transform root -> frame along ``frames`` (from :meth:`chain`)."""
        transform = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
        for frame in reversed(frames):
            transform = _compose(transform, self.edges[frame][1])
        return transform


class _StreamDecoder:
    """Turns the payloads of the planned topics into stream messages, checking header-stamp order."""

    def __init__(self, path: Path, roles: dict[str, str], topics: TopicMap, height_band: tuple[float, float]):
        self._path, self._roles, self._band = path, roles, height_band
        self._decoders: dict[int, Callable[[bytes, float], SensorMessage | None]] = {}
        self._last_ns: dict[str, int] = {}
        self._tf = _TfTree(topics.fixed_frame, topics.base_frame)
        self._mounts = topics.tf is not None  # scans in another frame get their mount from TF

    def check_type(self, channel: Channel, schema: Schema | None) -> None:
        """OpereError unless ``channel`` carries a type its role reads."""
        role = self._roles[channel.topic]
        type_name = _full_type_name(schema.name) if schema is not None else ""
        if role in _JSON_CODECS:
            if channel.message_encoding != "json":
                raise OpereError(f"topic {channel.topic} is {channel.message_encoding}-encoded, not json", self._path)
            return
        expected = [ros2_msgs.TF_MESSAGE] if role in _TF_ROLES else [name for (r, name) in _CDR_CODECS if r == role]
        if channel.message_encoding != "cdr" or type_name not in expected:
            raise OpereError(
                f"topic {channel.topic} carries {type_name or 'no schema'} ({channel.message_encoding}); "
                f"a {role} topic must carry {' or '.join(expected)}",
                self._path,
            )

    def __call__(self, channel: Channel, schema: Schema | None, log_time: int, payload: bytes) -> SensorMessage | None:
        decode = self._decoders.get(channel.id) or self._decoder(channel, schema)
        stamp = ns_to_stamp(log_time)
        try:
            return decode(payload, stamp)
        except (struct.error, ValueError, KeyError, TypeError, OverflowError) as error:
            raise OpereError(
                f"undecodable {getattr(schema, 'name', channel.message_encoding)} message on {channel.topic} "
                f"at t={stamp:.9f} s: {error}",
                self._path,
            ) from None

    def _decoder(self, channel: Channel, schema: Schema | None) -> Callable[[bytes, float], SensorMessage | None]:
        self.check_type(channel, schema)
        role, topic = self._roles[channel.topic], channel.topic
        if role in _JSON_CODECS:
            decoder = _JSON_CODECS[role]
        elif role in _TF_ROLES:
            decoder = self._tf_decoder(topic, static=role == "tf_static")
        else:
            codec = _CDR_CODECS[role, _full_type_name(schema.name)]
            if codec is ros2_msgs.decode_point_cloud:
                codec = functools.partial(codec, height_band=self._band)
            decoder = self._ordered(topic, codec)
        self._decoders[channel.id] = decoder
        return decoder

    def _ordered(self, topic: str, codec: Callable[[bytes, float], tuple[int, SensorMessage]]):
        """``codec`` that also checks its header stamps do not go back on ``topic``."""

        def decode(payload: bytes, stamp: float) -> SensorMessage:
            header_ns, message = codec(payload, stamp)
            self._check_order(topic, header_ns)
            if self._mounts and isinstance(message, (LaserScan, PointCloud)) and message.frame_id != self._tf.base:
                message = dataclasses.replace(message, mount=self._tf.mount(message.frame_id))
            return message

        return decode

    def _tf_decoder(self, topic: str, static: bool):
        """Updates the TF tree; returns the new base pose when the message moved a link of its chain."""
        tree = self._tf

        def decode(payload: bytes, stamp: float) -> Pose2D | None:
            transforms = ros2_msgs.decode_tf_message(payload)
            for transform in transforms:
                if not static:
                    self._check_order(f"{topic} {transform.parent}->{transform.child}", transform.stamp_ns)
                tree.link(transform.parent, transform.child, transform.transform)
            frames = tree.chain()
            if frames is None or not any(transform.child in frames for transform in transforms):
                return None
            x, y, _, qx, qy, qz, qw = tree.pose(frames)
            return Pose2D(stamp, x, y, ros2_msgs.yaw_of(qx, qy, qz, qw), tree.fixed, tree.base)

        return decode

    def _check_order(self, key: str, header_ns: int) -> None:
        """OpereError if ``header_ns`` is before the last header stamp seen on ``key`` (a topic or a TF link)."""
        last = self._last_ns.get(key)
        if last is not None and header_ns < last:
            raise OpereError(
                f"non-monotonic timestamps on {key}: header stamp {ns_to_stamp(header_ns):.9f} s "
                f"comes after {ns_to_stamp(last):.9f} s",
                self._path,
            )
        self._last_ns[key] = header_ns


def _missing_topics(required: Iterable[str], directory: _Directory, path: Path, where: str = "the file") -> None:
    """OpereError naming the required topics ``where`` lacks, and those it has."""
    present = directory.topics()
    missing = sorted(set(required) - present.keys())
    if missing:
        listing = ", ".join(f"{topic} ({name or 'no schema'})" for topic, name in sorted(present.items())) or "none"
        raise OpereError(f"topics {', '.join(missing)} are not in {where}; topics present: {listing}", path)


def _stream(
    batches: Iterator[_Batch],
    directory: _Directory,
    decoder: _StreamDecoder,
    required: Iterable[str],
    path: Path,
    stats: ReadStats,
) -> Iterator[SensorMessage]:
    """The decoded messages of ``batches``, in log-time order; damage becomes OpereError."""
    try:
        for log_time, _, channel_id, payload in _merge(batches):
            channel = directory.channels[channel_id]
            message = decoder(channel, directory.schemas.get(channel.schema_id), log_time, payload)
            stats.count_message(channel.topic, ns_to_stamp(log_time))
            if message is not None:
                yield message
    except _Damaged as error:
        message = str(error) if isinstance(error, _Truncated) else f"corrupted MCAP file: {error}"
        raise OpereError(message, path) from None
    _missing_topics(required, directory, path, "the intact part of the file" if stats.recovered else "the file")


def iter_sensor_stream(
    path: str | PathLike,
    topics: TopicMap | None = None,
    *,
    height_band: tuple[float, float] = (-0.5, 1.5),
    recover: bool = False,
    stats: ReadStats | None = None,
) -> Iterator[SensorMessage]:
    """Stream the messages of ``topics`` in ``path``, in log-time order (stamp = log time, s).

    ``topics=None``: /scan and /odom, and each other topic of
    :data:`DEFAULT_TOPICS` the file has. PointCloud2 scans keep their finite
    points with z in ``height_band`` (m, cloud frame). Reads one chunk at a
    time. Raises :class:`OpereError` (naming the file) for a missing, empty,
    foreign, truncated or corrupted file, a named topic it lacks, a topic of
    the wrong type, an undecodable message, or header stamps that go back on a
    topic. ``recover=True`` reads a damaged file front to back and stops at
    the first damaged record instead (``stats`` says how much it used).
    File-level problems are raised here; damage found later, while iterating.
    """
    path = Path(path)
    size = _check_file(path)
    plan = DEFAULT_TOPICS if topics is None else topics
    roles = plan.roles()
    required = ("/scan", "/odom") if topics is None else [t for t, role in roles.items() if role != "tf_static"]
    stats = ReadStats() if stats is None else stats
    stats.bytes_total = size
    decoder = _StreamDecoder(path, roles, plan, height_band)
    wanted = frozenset(roles)
    summary = None if recover else _summary_or_raise(path, size)
    if summary is None:
        directory = _Directory()
        batches = _linear_batches(path, size, directory, wanted, recover, stats)
    else:
        directory, chunk_indexes = summary
        _missing_topics(required, directory, path)
        for channel in directory.channels.values():
            if channel.topic in wanted:
                decoder.check_type(channel, directory.schemas.get(channel.schema_id))
        batches = _indexed_batches(path, size, directory, chunk_indexes, wanted, stats)
    return _stream(batches, directory, decoder, required, path, stats)


def _summary_or_raise(path: Path, size: int) -> tuple[_Directory, list[_ChunkEntry]] | None:
    """The file's summary (None without one, or without chunk indexes); OpereError when truncated or damaged."""
    try:
        with open(path, "rb") as file:
            summary = _read_summary(file, size)
    except _Truncated as error:
        raise OpereError(str(error), path) from None
    except (_Damaged, *_PARSE_ERRORS) as error:
        raise OpereError(f"corrupted MCAP file: {error}", path) from None
    return summary if summary is not None and summary[1] else None


def list_topics(path: str | PathLike) -> dict[str, str]:
    """topic -> schema name (e.g. ``"sensor_msgs/msg/LaserScan"``) of each channel in ``path``."""
    path = Path(path)
    size = _check_file(path)
    summary = _summary_or_raise(path, size)
    if summary is not None:
        return summary[0].topics()
    directory = _Directory()
    try:
        for _ in _linear_batches(path, size, directory, frozenset(), False, ReadStats()):
            pass
    except _Damaged as error:
        raise OpereError(f"corrupted MCAP file: {error}", path) from None
    return directory.topics()
