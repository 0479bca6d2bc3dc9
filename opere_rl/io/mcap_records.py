"""Reading the MCAP container, checked: records, chunks and the summary.

Every record read is checked (CRCs of the chunks and of the summary, bounds on
what one record may make the reader hold); damage raises :class:`Damaged`
(:class:`Truncated` where the file ends early). :func:`check_file`,
:func:`read_summary` (the :class:`Directory` of schemas and channels and the
:class:`ChunkEntry` chunk index), :func:`indexed_batches` and
:func:`linear_batches` (the messages of the wanted topics, a chunk at a time)
and :func:`merge` (their log-time order) serve :mod:`opere_rl.io.mcap_reader`,
which decodes the payloads. :class:`ReadStats` records what was read. Part of
:mod:`opere_rl.io.mcap`.
"""

from __future__ import annotations

import heapq
import itertools
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema

from opere_rl.errors import OpereError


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
Batch = tuple[int, list[_RawMessage]]  # start time (ns; no message is earlier), messages
_RECOVER_HINT = "pass recover=True (--recover) to read its intact prefix"


class ChunkEntry(NamedTuple):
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


class Damaged(Exception):
    """A record that cannot be read (the message says where and why)."""


class Truncated(Damaged):
    """The file ends before its footer."""


#: What parsing a damaged record can raise, from mcap, zstandard, lz4, struct and numpy.
PARSE_ERRORS = (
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
class Directory:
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


def check_file(path: Path) -> int:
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
            raise Damaged(f"a record header at byte {base + position} is cut off")
        opcode, length = _RECORD_HEAD.unpack_from(data, position)
        start = position + _RECORD_HEAD.size
        if start + length > len(data):
            raise Damaged(f"the record at byte {base + position} runs past its container")
        yield opcode, start, start + length
        position = start + length


def read_summary(file, size: int) -> tuple[Directory, list[ChunkEntry]] | None:
    """The summary's directory and chunk indexes, checked against the footer's CRC.

    None when the footer says there is no summary. Raises Truncated without
    a footer, Damaged when the summary does not check out: over
    ``_MAX_SUMMARY``, chunk indexes pointing outside the data section
    (between the magic and the summary) or at overlapping bytes.
    """
    if size < len(_MAGIC) + _FOOTER_AND_MAGIC:
        raise Truncated(f"truncated MCAP file ({size} bytes, no footer); {_RECOVER_HINT}")
    footer_offset = size - _FOOTER_AND_MAGIC
    file.seek(footer_offset)
    tail = file.read(_FOOTER_AND_MAGIC)
    opcode, length, summary_start, _, summary_crc = _FOOTER.unpack_from(tail)
    if tail[-len(_MAGIC) :] != _MAGIC or opcode != Opcode.FOOTER or length != _FOOTER.size - _RECORD_HEAD.size:
        raise Truncated(f"truncated MCAP file (no footer: the writer did not finish it); {_RECOVER_HINT}")
    if summary_start == 0:
        return None
    if not len(_MAGIC) <= summary_start <= footer_offset:
        raise Damaged(f"the footer points at a summary at byte {summary_start}, outside the file")
    if footer_offset - summary_start > _MAX_SUMMARY:
        raise Damaged(f"the summary section is {footer_offset - summary_start} bytes, over the {_mib(_MAX_SUMMARY)} limit")
    file.seek(summary_start)
    summary = file.read(footer_offset - summary_start)
    if summary_crc and zlib.crc32(tail[: _FOOTER.size - 4], zlib.crc32(summary)) != summary_crc:
        raise Damaged("the summary section fails its CRC check")
    directory, chunks = Directory(), []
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
                    raise Damaged(problem)
    _check_chunk_layout(chunks, summary_start)
    return directory, chunks


_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")  # message start time, end time, chunk offset, chunk length, map bytes
_MAP_ENTRY = struct.Struct("<HQ")  # channel id, message index offset


def _chunk_entry(summary: bytes, start: int, end: int) -> ChunkEntry:
    """The Chunk Index record body ``summary[start:end]`` as a :class:`ChunkEntry`."""
    start_time, _, offset, length, map_bytes = _CHUNK_INDEX_HEAD.unpack_from(summary, start)
    first = start + _CHUNK_INDEX_HEAD.size
    if map_bytes % _MAP_ENTRY.size or first + map_bytes > end:
        raise Damaged(f"a chunk index at byte {start} has a malformed channel map")
    channels = frozenset(channel for channel, _ in _MAP_ENTRY.iter_unpack(summary[first : first + map_bytes]))
    return ChunkEntry(start_time, offset, length, channels)


def _check_chunk_layout(chunks: list[ChunkEntry], data_end: int) -> None:
    """Damaged unless each chunk lies in the data section and no two overlap."""
    previous_end = len(_MAGIC)
    for chunk in sorted(chunks, key=lambda c: c.offset):
        end = chunk.offset + chunk.length
        if chunk.offset < previous_end or end > data_end or chunk.length < _RECORD_HEAD.size + _CHUNK_HEAD.size:
            where = "overlapping another chunk" if chunk.offset < previous_end and end <= data_end else "outside the data section"
            raise Damaged(f"the chunk index points at bytes {chunk.offset}..{end}, {where}")
        if chunk.length > _RECORD_HEAD.size + _MAX_CHUNK:
            raise Damaged(f"the chunk at byte {chunk.offset} is {chunk.length} bytes long, over the {_mib(_MAX_CHUNK)} limit")
        previous_end = end


def _chunk_content(body: bytes, offset: int) -> tuple[int, bytes]:
    """(message start time, decompressed records) of the Chunk record body at file ``offset``, CRC-checked."""
    start_time, _, uncompressed_size, crc, compression_length = _CHUNK_HEAD.unpack_from(body)
    position = _CHUNK_HEAD.size + compression_length
    compression = body[_CHUNK_HEAD.size : position].decode()
    (data_length,) = struct.unpack_from("<Q", body, position)
    data = body[position + 8 :]
    if data_length != len(data):
        raise Damaged(f"the chunk at byte {offset} has inconsistent lengths")
    if uncompressed_size > _MAX_CHUNK:
        raise Damaged(f"the chunk at byte {offset} declares {uncompressed_size} bytes, over the {_mib(_MAX_CHUNK)} limit")
    if compression not in ("zstd", "lz4", ""):
        raise Damaged(f"the chunk at byte {offset} has unknown compression {compression!r}")
    content = _decompress(compression, data, uncompressed_size + 1)
    if len(content) > uncompressed_size:
        raise Damaged(f"the chunk at byte {offset} expands past its declared {uncompressed_size} bytes")
    if len(content) != uncompressed_size or (crc and zlib.crc32(content) != crc):
        raise Damaged(f"the chunk at byte {offset} fails its CRC check")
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


def _chunk_messages(content: bytes, directory: Directory, topics: Iterable[str]) -> list[_RawMessage]:
    """(log time, channel id, payload) of the messages on ``topics`` in a chunk; registers its schemas and channels."""
    messages = []
    for opcode, start, end in _records(content):
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(content, start)
            channel = directory.channels.get(channel_id)
            if channel is None:
                raise Damaged(f"a message names channel {channel_id}, which the file never defines")
            if channel.topic in topics:
                messages.append((log_time, channel_id, content[start + _MESSAGE_HEAD.size : end]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            directory.add(opcode, content[start:end])
    return messages


def indexed_batches(
    path: Path,
    size: int,
    directory: Directory,
    chunks: list[ChunkEntry],
    topics: frozenset[str],
    stats: ReadStats,
) -> Iterator[Batch]:
    """(chunk start time, messages) of the chunks that hold ``topics``, by start time, through the chunk index
    (whose entries :func:`read_summary` checked to lie in the file, apart)."""
    wanted = frozenset(channel.id for channel in directory.channels.values() if channel.topic in topics)
    chosen = [c for c in chunks if not c.channels or not wanted.isdisjoint(c.channels)]
    chosen.sort(key=lambda c: (c.start_time, c.offset))
    with open(path, "rb") as file:
        for chunk in chosen:
            file.seek(chunk.offset)
            yield chunk.start_time, _indexed_chunk(file.read(chunk.length), chunk.offset, directory, topics)
            stats.bytes_used = max(stats.bytes_used, chunk.offset + chunk.length)
    stats.bytes_used = size


def _indexed_chunk(record: bytes, offset: int, directory: Directory, topics: frozenset[str]) -> list[_RawMessage]:
    """The messages on ``topics`` of the Chunk ``record`` the chunk index points at (file ``offset``)."""
    opcode, body_length = _RECORD_HEAD.unpack_from(record)
    if opcode != Opcode.CHUNK or body_length != len(record) - _RECORD_HEAD.size:
        raise Damaged(f"no chunk record at byte {offset}, where the chunk index points")
    try:
        _, content = _chunk_content(record[_RECORD_HEAD.size :], offset)
        return _chunk_messages(content, directory, topics)
    except PARSE_ERRORS as error:
        raise Damaged(f"the chunk at byte {offset} does not decode ({type(error).__name__}: {error})") from None


def linear_batches(
    path: Path, size: int, directory: Directory, topics: frozenset[str], recover: bool, stats: ReadStats
) -> Iterator[Batch]:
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
            except Damaged as error:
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


def _next_batch(file, position: int, size: int, directory: Directory, topics: frozenset[str]):
    """Read the record at ``position``: (its batch of messages and whether it is a chunk, or None; its end
    offset, None after the footer)."""
    head = file.read(_RECORD_HEAD.size)
    if len(head) < _RECORD_HEAD.size:
        raise Truncated(f"the file ends at byte {size}, before its footer")
    opcode, length = _RECORD_HEAD.unpack(head)
    end = position + _RECORD_HEAD.size + length
    if end > size:
        raise Truncated(f"the record at byte {position} is cut off by the end of the file at byte {size}")
    if opcode == Opcode.FOOTER:
        file.seek(end)
        if file.read(len(_MAGIC) + 1) != _MAGIC:
            raise Damaged("the footer is not followed by the closing magic")
        return None, None
    if opcode in _SKIPPED_OPCODES or opcode >= 0x80:
        file.seek(end)
        return None, end
    if opcode not in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
        raise Damaged(f"unknown record type {opcode:#04x} at byte {position}")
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
    except PARSE_ERRORS as error:
        raise Damaged(f"the record at byte {position} does not decode ({type(error).__name__}: {error})") from None


def _check_record_length(opcode: int, length: int, position: int) -> None:
    """Damaged when a Chunk, Message, Schema or Channel record is longer than the reader holds."""
    limit = _MAX_DIRECTORY_RECORD if opcode in (Opcode.SCHEMA, Opcode.CHANNEL) else _MAX_CHUNK
    if length > limit:
        kind = {Opcode.SCHEMA: "schema", Opcode.CHANNEL: "channel", Opcode.CHUNK: "chunk"}.get(opcode, "message")
        raise Damaged(f"the {kind} record at byte {position} is {length} bytes long, over the {_mib(limit)} limit")


def merge(batches: Iterable[Batch]) -> Iterator[tuple[int, int, int, bytes]]:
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
                raise Damaged("messages are out of log-time order across chunks")
            heapq.heappush(heap, (log_time, next(order), channel_id, payload))
            held += len(payload) + _MESSAGE_OVERHEAD
        if held > _MAX_HELD:
            raise Damaged(
                f"chunks overlapping in time hold more than {_mib(_MAX_HELD)} of messages "
                f"({len(heap)} messages not yet in log-time order)"
            )
    while heap:
        yield heapq.heappop(heap)
