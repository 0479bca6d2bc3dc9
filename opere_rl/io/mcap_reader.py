"""Reading the sensor stream from a ROS 2 MCAP file: :func:`iter_sensor_stream`, :func:`list_topics`.

Decodes the payloads that :mod:`opere_rl.io.mcap_records` reads (CDR through
:mod:`opere_rl.io.ros2_msgs`, the JSON channels through
:mod:`opere_rl.io.mcap_json`), builds the pose from the TF tree where asked, and
checks header-stamp order. Part of :mod:`opere_rl.io.mcap`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import struct
from os import PathLike
from pathlib import Path
from typing import Callable, Iterable, Iterator

from mcap.records import Channel, Schema

from opere_rl.errors import OpereError
from opere_rl.io import ros2_msgs
from opere_rl.io.mcap_json import decode_decision, decode_detections
from opere_rl.io.mcap_records import (
    PARSE_ERRORS,
    Batch,
    ChunkEntry,
    Damaged,
    Directory,
    ReadStats,
    Truncated,
    check_file,
    indexed_batches,
    linear_batches,
    merge,
    read_summary,
)
from opere_rl.io.mcap_topics import DEFAULT_TOPICS, TopicMap, ns_to_stamp
from opere_rl.messages import LaserScan, PointCloud, Pose2D, SensorMessage


_CDR_CODECS = {
    ("scan", ros2_msgs.LASER_SCAN): ros2_msgs.decode_laser_scan,
    ("scan", ros2_msgs.POINT_CLOUD2): ros2_msgs.decode_point_cloud,
    ("odom", ros2_msgs.ODOMETRY): ros2_msgs.decode_odometry,
    ("camera", ros2_msgs.COMPRESSED_IMAGE): ros2_msgs.decode_compressed_image,
    ("camera", ros2_msgs.IMAGE): ros2_msgs.decode_image,
    ("map", ros2_msgs.OCCUPANCY_GRID): ros2_msgs.decode_occupancy_grid,
}
_JSON_CODECS = {"decision": decode_decision, "detections": decode_detections}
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

    def in_base(self, frame: str) -> tuple[float, ...]:
        """The transform (tx, ty, tz, qx, qy, qz, qw) of ``frame`` in ``base``; the identity where TF does not link them."""
        frames = self.chain(frame, self.base) if frame != self.base else None
        return self.pose(frames) if frames else (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)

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
            if codec is ros2_msgs.decode_point_cloud:  # with TF, the band is cut once the cloud is level
                codec = functools.partial(codec, height_band=(-math.inf, math.inf) if self._mounts else self._band)
            decoder = self._ordered(topic, codec)
        self._decoders[channel.id] = decoder
        return decoder

    def _ordered(self, topic: str, codec: Callable[[bytes, float], tuple[int, SensorMessage]]):
        """``codec`` that also checks its header stamps do not go back on ``topic``."""

        def decode(payload: bytes, stamp: float) -> SensorMessage:
            header_ns, message = codec(payload, stamp)
            self._check_order(topic, header_ns)
            if self._mounts and isinstance(message, (LaserScan, PointCloud)):
                x, y, _, *rotation = self._tf.in_base(message.frame_id)  # the identity in the base frame or unlinked
                if isinstance(message, PointCloud):
                    message = message.levelled(rotation, self._band)  # a tilted 3D LiDAR
                if message.frame_id != self._tf.base:
                    message = dataclasses.replace(message, mount=(x, y, ros2_msgs.yaw_of(*rotation)))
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


def _missing_topics(required: Iterable[str], directory: Directory, path: Path, where: str = "the file") -> None:
    """OpereError naming the required topics ``where`` lacks, and those it has."""
    present = directory.topics()
    missing = sorted(set(required) - present.keys())
    if missing:
        listing = ", ".join(f"{topic} ({name or 'no schema'})" for topic, name in sorted(present.items())) or "none"
        raise OpereError(f"topics {', '.join(missing)} are not in {where}; topics present: {listing}", path)


def _stream(
    batches: Iterator[Batch],
    directory: Directory,
    decoder: _StreamDecoder,
    required: Iterable[str],
    path: Path,
    stats: ReadStats,
) -> Iterator[SensorMessage]:
    """The decoded messages of ``batches``, in log-time order; damage becomes OpereError."""
    try:
        for log_time, _, channel_id, payload in merge(batches):
            channel = directory.channels[channel_id]
            message = decoder(channel, directory.schemas.get(channel.schema_id), log_time, payload)
            stats.count_message(channel.topic, ns_to_stamp(log_time))
            if message is not None:
                yield message
    except Damaged as error:
        message = str(error) if isinstance(error, Truncated) else f"corrupted MCAP file: {error}"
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
    points with z in ``height_band`` (m, about the sensor; with a TF topic,
    along gravity: a tilted mount's roll and pitch are undone first,
    :meth:`~opere_rl.messages.PointCloud.levelled`). Reads one chunk at a
    time. Raises :class:`OpereError` (naming the file) for a missing, empty,
    foreign, truncated or corrupted file, a named topic it lacks, a topic of
    the wrong type, an undecodable message, or header stamps that go back on a
    topic. ``recover=True`` reads a damaged file front to back and stops at
    the first damaged record instead (``stats`` says how much it used).
    File-level problems are raised here; damage found later, while iterating.
    """
    path = Path(path)
    size = check_file(path)
    plan = DEFAULT_TOPICS if topics is None else topics
    roles = plan.roles()
    required = ("/scan", "/odom") if topics is None else [t for t, role in roles.items() if role != "tf_static"]
    stats = ReadStats() if stats is None else stats
    stats.bytes_total = size
    decoder = _StreamDecoder(path, roles, plan, height_band)
    wanted = frozenset(roles)
    summary = None if recover else _summary_or_raise(path, size)
    if summary is None:
        directory = Directory()
        batches = linear_batches(path, size, directory, wanted, recover, stats)
    else:
        directory, chunk_indexes = summary
        _missing_topics(required, directory, path)
        for channel in directory.channels.values():
            if channel.topic in wanted:
                decoder.check_type(channel, directory.schemas.get(channel.schema_id))
        batches = indexed_batches(path, size, directory, chunk_indexes, wanted, stats)
    return _stream(batches, directory, decoder, required, path, stats)


def _summary_or_raise(path: Path, size: int) -> tuple[Directory, list[ChunkEntry]] | None:
    """The file's summary (None without one, or without chunk indexes); OpereError when truncated or damaged."""
    try:
        with open(path, "rb") as file:
            summary = read_summary(file, size)
    except Truncated as error:
        raise OpereError(str(error), path) from None
    except (Damaged, *PARSE_ERRORS) as error:
        raise OpereError(f"corrupted MCAP file: {error}", path) from None
    return summary if summary is not None and summary[1] else None


def list_topics(path: str | PathLike) -> dict[str, str]:
    """topic -> schema name (e.g. ``"sensor_msgs/msg/LaserScan"``) of each channel in ``path``."""
    path = Path(path)
    size = check_file(path)
    summary = _summary_or_raise(path, size)
    if summary is not None:
        return summary[0].topics()
    directory = Directory()
    try:
        for _ in linear_batches(path, size, directory, frozenset(), False, ReadStats()):
            pass
    except Damaged as error:
        raise OpereError(f"corrupted MCAP file: {error}", path) from None
    return directory.topics()
