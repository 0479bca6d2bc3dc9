"""Hostile and damaged MCAP containers: decompression bombs, absurd lengths, gigabyte records, a million
tiny chunks, summaries pointing into themselves.

Each file is built record by record here (the MCAP layout written out with ``struct``, independent of the
reader), and each must give an OpereError naming the file, within seconds and bounded memory. Memory is
measured in a fresh interpreter: its peak RSS is reset (``/proc/self/clear_refs``) after the imports, and
the growth of the peak while reading a case is what the case costs.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard

from opere_rl.errors import OpereError
from opere_rl.io import ros2_msgs
from opere_rl.io.mcap import TopicMap, iter_sensor_stream, list_topics
from opere_rl.io.stream import LaserScan, Pose2D
from tests.memory import HAS_PROC, NEEDS_PROC, RSS_MB_SOURCE

MAGIC = b"\x89MCAP0\r\n"
SCAN, ODOM = 1, 2  # channel ids
SCAN_TOPICS = TopicMap(scan="/scan", odom="/odom")
GROWTH_LIMIT_MB = 512  # the reader's own bounds allow ~400 MB at worst (a 128 MiB chunk, its messages)
SECONDS_LIMIT = 15.0


# -- the MCAP layout, written out -----------------------------------------------


def string(text: str) -> bytes:
    data = text.encode()
    return struct.pack("<I", len(data)) + data


def record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def header() -> bytes:
    return record(0x01, string("ros2") + string("test"))


def schema(schema_id: int, name: str) -> bytes:
    data = ros2_msgs.MESSAGE_DEFINITIONS[name].encode()
    return record(0x03, struct.pack("<H", schema_id) + string(name) + string("ros2msg") + struct.pack("<I", len(data)) + data)


def channel(channel_id: int, schema_id: int, topic: str) -> bytes:
    return record(0x04, struct.pack("<HH", channel_id, schema_id) + string(topic) + string("cdr") + struct.pack("<I", 0))


def directory() -> bytes:
    """Schemas and channels of /scan (LaserScan) and /odom (Odometry)."""
    return schema(1, ros2_msgs.LASER_SCAN) + schema(2, ros2_msgs.ODOMETRY) + channel(SCAN, 1, "/scan") + channel(ODOM, 2, "/odom")


def message(channel_id: int, log_time: int, payload: bytes) -> bytes:
    return record(0x05, struct.pack("<HIQQ", channel_id, 0, log_time, log_time) + payload)


def chunk(content: bytes, *, compression: str = "", data: bytes | None = None, declared: int | None = None,
          start: int = 0, end: int = 0) -> bytes:
    """A Chunk record of ``content`` (``data``: its compressed bytes, ``declared``: the uncompressed size it
    claims; CRC 0 = unchecked)."""
    data = content if data is None else data
    declared = len(content) if declared is None else declared
    body = struct.pack("<QQQI", start, end, declared, 0) + string(compression) + struct.pack("<Q", len(data)) + data
    return record(0x06, body)


def chunk_index(offset: int, length: int, channels=(SCAN, ODOM), start: int = 0) -> bytes:
    entries = b"".join(struct.pack("<HQ", c, 0) for c in channels)
    body = struct.pack("<QQQQI", start, start, offset, length, len(entries)) + entries
    return record(0x08, body + struct.pack("<Q", 0) + string("") + struct.pack("<QQ", length, length))


def footer(summary_start: int) -> bytes:
    return record(0x02, struct.pack("<QQI", summary_start, 0, 0)) + MAGIC


def mcap_file(path: Path, chunks: list[bytes], *, indexes: list[bytes] | None = None) -> Path:
    """Magic, header, directory, ``chunks``, data end, then a summary (directory + ``indexes``, by default
    one index per chunk) and the footer."""
    data = MAGIC + header() + directory()
    offsets = []
    for c in chunks:
        offsets.append(len(data))
        data += c
    data += record(0x0F, struct.pack("<I", 0))
    if indexes is None:
        indexes = [chunk_index(o, len(c)) for o, c in zip(offsets, chunks)]
    summary_start = len(data)
    path.write_bytes(data + directory() + b"".join(indexes) + footer(summary_start))
    return path


def scan_payload(stamp_ns: int) -> bytes:
    return ros2_msgs.encode_laser_scan(LaserScan(stamp_ns / 1e9, -1.0, 0.5, 0.1, 10.0, np.ones(5, np.float32)), stamp_ns)


def odom_payload(stamp_ns: int) -> bytes:
    return ros2_msgs.encode_odometry(Pose2D(stamp_ns / 1e9, 0.0, 0.0, 0.0), stamp_ns)


def valid_content(count: int = 4) -> bytes:
    return b"".join(message(SCAN, i, scan_payload(i)) + message(ODOM, i, odom_payload(i)) for i in range(count))


def zeros_compressed(compression: str, size: int) -> bytes:
    """``size`` zero bytes compressed as one zstd frame (declaring its content size) or one lz4 frame."""
    piece = bytes(64 << 20)
    parts = []
    if compression == "zstd":
        compressor = zstandard.ZstdCompressor(level=1).compressobj(size=size)
    else:
        compressor = lz4.frame.LZ4FrameCompressor(content_checksum=False)
        parts.append(compressor.begin(source_size=size))
    for _ in range(size // len(piece)):
        parts.append(compressor.compress(piece))
    parts.append(compressor.flush())
    return b"".join(parts)


# -- the cases ---------------------------------------------------------------------


def bomb(path: Path, compression: str) -> Path:
    """A chunk declaring 1,000 uncompressed bytes whose payload expands to 1 GiB."""
    return mcap_file(path, [chunk(bytes(1000), compression=compression, data=zeros_compressed(compression, 1 << 30))])


def huge_record_length(path: Path) -> Path:
    """A record in the data section declaring 2^63 - 1 bytes (no summary: read front to back)."""
    path.write_bytes(MAGIC + header() + directory() + struct.pack("<BQ", 0x06, 2**63 - 1) + bytes(64) + footer(0))
    return path


def huge_uncompressed_size(path: Path) -> Path:
    """A chunk whose header declares 2^63 uncompressed bytes."""
    return mcap_file(path, [chunk(valid_content(), declared=2**63)])


def huge_chunk_index_length(path: Path) -> Path:
    """A chunk index giving its chunk 2^63 bytes."""
    content = chunk(valid_content())
    return mcap_file(path, [content], indexes=[chunk_index(len(MAGIC + header() + directory()), 2**63)])


def sparse_record(path: Path, opcode: int, length: int, *, in_summary: bool) -> Path:
    """A schema (0x03) or channel (0x04) record ``length`` bytes long, in the data section (no summary) or
    in the summary, written sparse so the test does not fill the disk."""
    start = MAGIC + header() + directory()
    with open(path, "wb") as file:
        file.write(start)
        if in_summary:
            file.write(chunk(valid_content()))
            summary_start = file.tell()
        file.write(struct.pack("<BQ", opcode, length))
        file.seek(length, 1)
        file.write(footer(summary_start if in_summary else 0))
    return path


def tiny_chunks(path: Path, count: int) -> Path:
    """``count`` chunks of one small /scan message each, and their chunk indexes (built with numpy)."""
    lead = MAGIC + header() + directory()
    one = chunk(message(SCAN, 0, scan_payload(0)))
    offsets = len(lead) + len(one) * np.arange(count, dtype=np.uint64)
    chunks = np.frombuffer(one, np.uint8)[None, :].repeat(count, 0)
    # log time of the message and the chunk's start/end times: its index
    times = np.arange(count, dtype="<u8").view(np.uint8).reshape(count, 8)
    for at in (9, 17, 9 + 8 + 8 + 8 + 4 + 4 + 8 + 9 + 6):  # chunk start, end, message log time
        chunks[:, at : at + 8] = times
    index = np.frombuffer(chunk_index(0, len(one), channels=(SCAN,)), np.uint8)[None, :].repeat(count, 0)
    index[:, 9:17] = times
    index[:, 17:25] = times
    index[:, 25:33] = offsets.astype("<u8").view(np.uint8).reshape(count, 8)
    data_end = len(lead) + len(one) * count + 13
    with open(path, "wb") as file:
        file.write(lead)
        file.write(chunks.tobytes())
        file.write(record(0x0F, struct.pack("<I", 0)))
        file.write(directory())
        file.write(index.tobytes())
        file.write(footer(data_end))
    return path


def summary_into_itself(path: Path) -> Path:
    """The footer's summary starts at byte 8: the whole file is 'the summary', and its chunk index points
    at a chunk inside it."""
    path = mcap_file(path, [chunk(valid_content())])
    content = bytearray(path.read_bytes())
    struct.pack_into("<Q", content, len(content) - len(MAGIC) - 20, len(MAGIC))
    path.write_bytes(bytes(content))
    return path


def index_points_at_itself(path: Path) -> Path:
    """A chunk index pointing at its own bytes in the summary."""
    content = chunk(valid_content())
    data_end = len(MAGIC + header() + directory() + content) + 13
    own_offset = data_end + len(directory())
    return mcap_file(path, [content], indexes=[chunk_index(own_offset, 100)])


def repeated_chunk(path: Path) -> Path:
    """100,000 chunk indexes pointing at one chunk (a 1 MiB zstd payload 128 MiB uncompressed)."""
    big = message(SCAN, 0, bytes((128 << 20) - 40))
    content = chunk(big, compression="zstd", data=zstandard.ZstdCompressor(level=1).compress(big))
    offset = len(MAGIC + header() + directory())
    return mcap_file(path, [content], indexes=[chunk_index(offset, len(content))] * 100_000)


def overlapping_chunks(path: Path) -> Path:
    """Six chunks, each one 50 MiB /scan message at the same log time (zstd: a few KB each): holding
    them all to merge them by time would take 300 MiB."""
    chunks = []
    for _ in range(6):
        big = message(SCAN, 10**9, bytes(50 << 20))
        chunks.append(chunk(big, compression="zstd", data=zstandard.ZstdCompressor(level=1).compress(big), end=10**9))
    return mcap_file(path, chunks)


def two_million_tiny_chunks(path: Path) -> Path:
    return tiny_chunks(path, 2_000_000)


#: case -> (builder, reader options, what the error says)
CASES = {
    "zstd bomb (1 GiB from a chunk declaring 1 kB)": (lambda p: bomb(p, "zstd"), {}, "expands past its declared 1000 bytes"),
    "lz4 bomb (1 GiB from a chunk declaring 1 kB)": (lambda p: bomb(p, "lz4"), {}, "expands past its declared 1000 bytes"),
    "record length 2^63 - 1": (huge_record_length, {}, "is cut off by the end of the file"),
    "chunk declaring 2^63 uncompressed bytes": (huge_uncompressed_size, {}, "declares 9223372036854775808 bytes, over the 128 MiB limit"),
    "chunk index length 2^63": (huge_chunk_index_length, {}, "outside the data section"),
    "3 GiB schema record (data section)": (lambda p: sparse_record(p, 0x03, 3 << 30, in_summary=False), {}, "schema record at byte .* over the 16 MiB limit"),
    "3 GiB channel record (summary)": (lambda p: sparse_record(p, 0x04, 3 << 30, in_summary=True), {}, "the summary section is .* over the 256 MiB limit"),
    "2,000,000 tiny chunks (summary)": (two_million_tiny_chunks, {}, "more than 100000 chunks under 4096 bytes"),
    "2,000,000 tiny chunks (read front to back)": (two_million_tiny_chunks, {"recover": True}, "more than 100000 chunks under 4096 bytes"),
    "summary starting at byte 8 (the whole file)": (summary_into_itself, {}, "outside the data section"),
    "chunk index pointing at itself": (index_points_at_itself, {}, "outside the data section"),
    "100,000 chunk indexes on one 128 MiB chunk": (repeated_chunk, {}, "overlapping another chunk"),
    "6 chunks of 50 MiB overlapping in time": (overlapping_chunks, {}, "chunks overlapping in time hold more than 256 MiB"),
}

MEASURE = RSS_MB_SOURCE + """
import json, sys, time
from pathlib import Path
from opere_rl.errors import OpereError
from opere_rl.io.mcap import TopicMap, iter_sensor_stream
results = {}
for name, path, options in json.loads(sys.argv[1]):
    open("/proc/self/clear_refs", "w").write("5")  # the peak restarts at the current RSS
    before, start = rss_mb(), time.perf_counter()
    try:
        for _ in iter_sensor_stream(path, TopicMap(scan="/scan", odom="/odom"), **options):
            pass
        error = None
    except OpereError as caught:
        error = str(caught)
    results[name] = [error, rss_mb("VmHWM:") - before, time.perf_counter() - start, before]
print(json.dumps(results))
"""


@pytest.fixture(scope="module")
def measured(tmp_path_factory) -> dict[str, list]:
    """case -> [error message or None, peak RSS growth (MB), seconds, RSS before (MB)], from a fresh interpreter."""
    if not HAS_PROC:
        pytest.skip(NEEDS_PROC)
    folder = tmp_path_factory.mktemp("hostile")
    jobs, built = [], {}  # built: builder -> path (a file two cases share is built once)
    for number, (name, (build, options, _)) in enumerate(CASES.items()):
        if build not in built:
            built[build] = build(folder / f"case{number}.mcap")
        jobs.append((name, str(built[build]), options))
    result = subprocess.run([sys.executable, "-c", MEASURE, json.dumps(jobs)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    measured = json.loads(result.stdout.splitlines()[-1])
    for name, (_, growth, seconds, before) in measured.items():
        print(f"{name}: peak RSS +{growth:.0f} MB over {before:.0f} MB, {seconds:.2f} s")
    return {name: measured[name] + [path] for name, (_, path, _) in zip(measured, jobs)}


@pytest.mark.parametrize("case", list(CASES))
def test_hostile_file_is_a_clear_error_in_bounded_memory_and_time(measured, case):
    error, growth, seconds, _, path = measured[case]
    assert error is not None, "read without an error"
    assert error.startswith(path) and "\n" not in error
    assert __import__("re").search(CASES[case][2], error), error
    assert growth < GROWTH_LIMIT_MB
    assert seconds < SECONDS_LIMIT


def test_a_valid_file_built_here_reads(tmp_path):
    """The hand-built layout is a real MCAP file: the reader (both paths) and mcap's own read it."""
    path = mcap_file(tmp_path / "valid.mcap", [chunk(valid_content(2)), chunk(valid_content(3), compression="lz4",
                     data=lz4.frame.compress(valid_content(3)))])
    assert list_topics(path) == {"/scan": ros2_msgs.LASER_SCAN, "/odom": ros2_msgs.ODOMETRY}
    indexed = list(iter_sensor_stream(path, SCAN_TOPICS))
    linear = list(iter_sensor_stream(path, SCAN_TOPICS, recover=True))
    assert [type(m).__name__ for m in indexed] == [type(m).__name__ for m in linear]
    assert len(indexed) == 10 and sum(isinstance(m, LaserScan) for m in indexed) == 5


def test_fewer_tiny_chunks_still_read(tmp_path):
    """The tiny-chunk bound refuses only beyond 100,000 chunks: 1,000 one-scan chunks read, through the
    index and front to back."""
    path = tiny_chunks(tmp_path / "few.mcap", 1000)
    for options in ({}, {"recover": True}):
        stamps = [m.stamp for m in iter_sensor_stream(path, SCAN_TOPICS, **options)]
        assert stamps == [i / 1e9 for i in range(1000)]
