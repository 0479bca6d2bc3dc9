"""CARMEN logs (the Radish / Freiburg ``.clf`` format), plain or bzip2.

One message a line, ``#`` lines are comments. Two message types are read:

- ``FLASER n r1 .. rn x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp``:
  a front laser scan over 180°, first beam at -90°, with the laser and the
  odometry pose. It yields a :class:`~opere_rl.messages.Pose2D` (the odometry
  pose at the scan's stamp), then a :class:`~opere_rl.messages.LaserScan`.
- ``ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp``:
  a :class:`~opere_rl.messages.Pose2D` in the ``odom`` frame.

``PARAM name value ...`` lines are kept in :class:`CarmenStats`; ``SYNC`` and
every other message type (``RLASER``, ``RAWLASER1``, ``TRUEPOS``, ...) are
counted and skipped. Stamps are the ``ipc_timestamp`` (seconds), yielded in
file order: they may step back a little (the Intel log's do, by up to 0.9 s),
so consumers that need order use :func:`opere_rl.io.stream.reorder_by_stamp`.
"""

from __future__ import annotations

import bz2
import io
import math
import os
from dataclasses import dataclass, field
from os import PathLike
from typing import IO, Iterator

import numpy as np

from opere_rl.errors import OpereError
from opere_rl.messages import LaserScan, Pose2D, SensorMessage

_BZ2_MAGIC = b"BZh"
#: Fields after the readings of a FLASER line: laser pose, odometry pose, ipc_timestamp, ipc_hostname, logger_timestamp.
_FLASER_TAIL = 9
#: ODOM: name, x, y, theta, tv, rv, accel, ipc_timestamp, ipc_hostname, logger_timestamp.
_ODOM_FIELDS = 10
#: Message names that mark a file as a CARMEN log (the first non-comment line starts with one).
_CARMEN_MESSAGES = frozenset(
    {
        "FLASER", "RLASER", "LASER3", "LASER4", "REMISSIONFLASER", "REMISSIONRLASER",
        "RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4",
        "ROBOTLASER0", "ROBOTLASER1", "ROBOTLASER2",
        "ODOM", "TRUEPOS", "PARAM", "SYNC", "NMEA-GGA", "NMEA-RMC", "SONAR", "BUMPER", "GPSNMEA",
    }
)
_SNIFF_CHARS = 1 << 16  # is_carmen reads at most this much
_BUFFER = 1 << 20


@dataclass
class CarmenStats:
    """What :func:`iter_carmen` read; complete once the stream is exhausted.

    ``counts``: lines per message type (skipped types included); ``lines``:
    lines read (comments and blank lines included); ``params``: ``PARAM``
    name -> value (as written); ``first_stamp``/``last_stamp``: the stamps of
    the first and last message yielded, in file order.
    """

    lines: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    params: dict[str, str] = field(default_factory=dict)
    first_stamp: float | None = None
    last_stamp: float | None = None

    @property
    def skipped(self) -> int:
        """Number of message lines that yielded nothing (every type but FLASER and ODOM)."""
        return sum(n for kind, n in self.counts.items() if kind not in ("FLASER", "ODOM"))


def iter_carmen(
    path: str | PathLike,
    *,
    range_max: float = 50.0,
    no_return_m: float = 81.0,
    stats: CarmenStats | None = None,
) -> Iterator[SensorMessage]:
    """Stream a CARMEN log line by line as sensor messages, in file order.

    Args:
        path: the log, plain text or bzip2 (detected by its magic bytes).
        range_max: ``LaserScan.range_max`` of every scan (metres).
        no_return_m: readings at or beyond this become +inf (SICK writes
            81.91 m for no return).
        stats: filled in while streaming (counts, params, stamps).

    Yields:
        ``Pose2D`` for every ODOM line; ``Pose2D`` then ``LaserScan`` for every
        FLASER line.

    Raises:
        OpereError: a missing or empty file (at the call), a malformed line
            (its line number and what was expected), a corrupt bzip2 stream,
            or a log without any FLASER line (when the stream ends).
    """
    if not os.path.isfile(path):
        raise OpereError("no such CARMEN log file", path)
    if os.path.getsize(path) == 0:
        raise OpereError("empty file: not a CARMEN log", path)
    return _stream(path, range_max, no_return_m, stats if stats is not None else CarmenStats())


def is_carmen(path: str | PathLike) -> bool:
    """Whether ``path`` looks like a CARMEN log: its first non-comment line starts with a CARMEN message name."""
    try:
        with _open_text(path) as text:
            head = text.read(_SNIFF_CHARS)
    except (OSError, EOFError, ValueError):
        return False
    for line in head.splitlines():
        fields = line.split(maxsplit=1)
        if fields and not fields[0].startswith("#"):
            return fields[0] in _CARMEN_MESSAGES
    return False


def _open_text(path: str | PathLike) -> IO[str]:
    """Open a plain or bzip2 log as text (latin-1, so foreign bytes never fail to decode)."""
    with open(path, "rb") as raw:
        magic = raw.read(len(_BZ2_MAGIC))
    if magic == _BZ2_MAGIC:
        # A large BufferedReader over BZ2File reads lines about 2x faster than bz2.open(path, "rt").
        return io.TextIOWrapper(io.BufferedReader(bz2.BZ2File(path), buffer_size=_BUFFER), encoding="latin-1")
    return open(path, encoding="latin-1", buffering=_BUFFER)


def _stream(path: str | PathLike, range_max: float, no_return_m: float, stats: CarmenStats) -> Iterator[SensorMessage]:
    """The generator behind :func:`iter_carmen`."""
    lineno = 0
    try:
        with _open_text(path) as lines:
            for lineno, line in enumerate(lines, 1):
                stats.lines = lineno
                fields = line.split()
                if not fields or fields[0].startswith("#"):
                    continue
                kind = fields[0]
                stats.counts[kind] = stats.counts.get(kind, 0) + 1
                if kind == "FLASER":
                    pose, scan = _parse_flaser(fields, range_max, no_return_m, path, lineno)
                    _note_stamp(stats, pose.stamp)
                    yield pose
                    yield scan
                elif kind == "ODOM":
                    pose = _parse_odom(fields, path, lineno)
                    _note_stamp(stats, pose.stamp)
                    yield pose
                elif kind == "PARAM":
                    _parse_param(fields, stats.params, path, lineno)
    except (EOFError, OSError) as error:
        raise OpereError(f"corrupt or truncated log after line {lineno}: {error}", path) from error
    if not stats.counts:
        raise OpereError("empty log: no CARMEN message line", path)
    if "FLASER" not in stats.counts:
        raise OpereError(f"no FLASER line in {stats.lines} lines (message types seen: {sorted(stats.counts)})", path)


def _note_stamp(stats: CarmenStats, stamp: float) -> None:
    """Record ``stamp`` as the last (and, if first, the first) stamp yielded."""
    if stats.first_stamp is None:
        stats.first_stamp = stamp
    stats.last_stamp = stamp


def _parse_flaser(
    fields: list[str], range_max: float, no_return_m: float, path: str | PathLike, lineno: int
) -> tuple[Pose2D, LaserScan]:
    """One FLASER line -> (odometry Pose2D at the scan's stamp, LaserScan)."""
    if len(fields) < 2:
        raise OpereError(f"line {lineno}: FLASER: the reading count n is missing", path)
    try:
        n = int(fields[1])
    except ValueError:
        raise OpereError(f"line {lineno}: FLASER: the reading count must be an integer, got {fields[1]!r}", path) from None
    if n < 2:
        raise OpereError(f"line {lineno}: FLASER: expected at least 2 readings, got n={n}", path)
    expected = 2 + n + _FLASER_TAIL
    if len(fields) != expected:
        raise OpereError(
            f"line {lineno}: FLASER with n={n} readings expects {expected} fields "
            f"(FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp), "
            f"got {len(fields)}",
            path,
        )
    tail = 2 + n
    try:
        ranges = np.array(fields[2:tail], dtype=np.float32)
        _x, _y, _theta, odom_x, odom_y, odom_theta, stamp, _logger_stamp = _numbers(fields[tail : tail + 7] + fields[-1:])
    except ValueError as error:
        raise OpereError(f"line {lineno}: FLASER: bad field ({error})", path) from None
    ranges[ranges >= no_return_m] = np.inf
    increment = math.pi / n if n % 2 == 0 else math.pi / (n - 1)
    pose = Pose2D(stamp=stamp, x=odom_x, y=odom_y, yaw=odom_theta)
    scan = LaserScan(
        stamp=stamp,
        angle_min=-math.pi / 2,
        angle_increment=increment,
        range_min=0.0,
        range_max=range_max,
        ranges=ranges,
    )
    return pose, scan


def _parse_odom(fields: list[str], path: str | PathLike, lineno: int) -> Pose2D:
    """One ODOM line -> Pose2D in the ``odom`` frame."""
    if len(fields) != _ODOM_FIELDS:
        raise OpereError(
            f"line {lineno}: ODOM expects {_ODOM_FIELDS} fields "
            f"(ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp), got {len(fields)}",
            path,
        )
    try:
        x, y, theta, _tv, _rv, _accel, stamp, _logger_stamp = _numbers(fields[1:8] + fields[9:])
    except ValueError as error:
        raise OpereError(f"line {lineno}: ODOM: bad field ({error})", path) from None
    return Pose2D(stamp=stamp, x=x, y=y, yaw=theta)


def _numbers(fields: list[str]) -> list[float]:
    """The fields as finite floats (ValueError on a non-numeric, NaN or infinite one)."""
    numbers = [float(v) for v in fields]
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(f"a pose or stamp field is not finite: {' '.join(fields)}")
    return numbers


def _parse_param(fields: list[str], params: dict[str, str], path: str | PathLike, lineno: int) -> None:
    """One PARAM line -> ``params[name] = value``."""
    if len(fields) < 3:
        raise OpereError(f"line {lineno}: PARAM expects at least 3 fields (PARAM name value ...), got {len(fields)}", path)
    params[fields[1]] = fields[2]
