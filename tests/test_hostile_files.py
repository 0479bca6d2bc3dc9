"""Hostile and damaged MCAP containers: decompression bombs, absurd lengths, gigabyte records, a million
tiny chunks, summaries pointing into themselves.

Each file is built record by record here (the MCAP layout written out with ``struct``, independent of the
reader), and each must give an OpereError naming the file, within seconds and bounded memory. Memory is
measured in a fresh interpreter: its peak RSS is reset (``/proc/self/clear_refs``) after the imports, and
the growth of the peak while reading a case is what the case costs.
"""

from __future__ import annotations

import json
import math
import re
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
from opere_rl.messages import CameraFrame, LaserScan, PointCloud, Pose2D
from tests.images import png_declaring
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
    assert re.search(CASES[case][2], error), error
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


# -- payloads ------------------------------------------------------------------------


def payload_file(path: Path, messages: list[tuple[str, str, bytes]]) -> Path:
    """An MCAP of raw CDR ``messages`` (topic, type, payload), one per 10 ms, written by mcap's own writer."""
    from mcap.writer import Writer

    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2")
        channels, schemas = {}, {}
        for number, (topic, type_name, payload) in enumerate(messages):
            if type_name not in schemas:
                text = ros2_msgs.MESSAGE_DEFINITIONS[type_name].encode()
                schemas[type_name] = writer.register_schema(type_name, "ros2msg", text)
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "cdr", schemas[type_name])
            stamp = 10_000_000 * (number + 1)
            writer.add_message(channels[topic], log_time=stamp, data=payload, publish_time=stamp)
        writer.finish()
    return path


def with_pose(topic: str, type_name: str, payload: bytes) -> list[tuple[str, str, bytes]]:
    return [("/odom", ros2_msgs.ODOMETRY, odom_payload(0)), (topic, type_name, payload)]


def jpeg(width: int, height: int) -> bytes:
    """A 16x16 JPEG whose frame header is rewritten to declare ``width`` x ``height``."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (16, 16)).save(buffer, format="JPEG")
    data = bytearray(buffer.getvalue())
    sof = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, sof + 5, height, width)
    return bytes(data)


def compressed(image: bytes) -> bytes:
    return ros2_msgs.encode_compressed_image("camera", 0, "png", image)


def raw_image(height: int, width: int, data: bytes) -> bytes:
    payload = bytearray(ros2_msgs.encode_image(CameraFrame(0.0, np.zeros((2, 2, 3), np.uint8)), 0))
    # header (stamp 8, frame "camera": 4 + 7, pad 1) -> height, width at byte 4 + 20
    struct.pack_into("<II", payload, 24, height, width)
    return bytes(payload[: len(payload) - 4 - 12]) + struct.pack("<I", len(data)) + data


def laser(ranges: int, angle_increment: float = 0.01, data_floats: int | None = None) -> bytes:
    scan = LaserScan(0.0, -1.0, angle_increment, 0.1, 10.0, np.ones(min(ranges, data_floats or ranges), np.float32))
    payload = bytearray(ros2_msgs.encode_laser_scan(scan, 0))
    struct.pack_into("<I", payload, 4 + 8 + 4 + 6 + 2 + 28, ranges)  # header (frame "laser"), 7 floats: the count
    return bytes(payload)


def cloud(points: int, *, point_step: int = 12, row_step: int | None = None, x_offset: int = 0, extra: int = 0) -> bytes:
    payload = bytearray(ros2_msgs.encode_point_cloud(PointCloud(0.0, np.ones((points, 3), np.float32)), 0))
    # header (stamp 8, frame "lidar": 4 + 6, pad 2) = 20, height/width 8, field count 4, field "x": 4+2+(pad 2) -> offset
    struct.pack_into("<I", payload, 4 + 20 + 8 + 4 + 8, x_offset)
    steps = len(payload) - 1 - 4 - 12 * points - 8
    struct.pack_into("<II", payload, steps, point_step, 12 * points if row_step is None else row_step)
    if extra:
        payload = payload[:-1]
        struct.pack_into("<I", payload, steps + 8, 12 * points + extra)
        payload += bytes(extra) + b"\x01"
    return bytes(payload)


def odometry(x: float, qw: float = 1.0) -> bytes:
    payload = bytearray(odom_payload(0))
    offset = len(payload) - len(bytes(8 * (36 + 6 + 36))) - 56  # position x, ..., orientation w
    struct.pack_into("<d", payload, offset, x)
    struct.pack_into("<d", payload, offset + 48, qw)
    return bytes(payload)


def tf(*links: tuple[str, str, float]) -> bytes:
    """A TFMessage of (parent, child, x) links, no rotation."""
    payload = bytearray(struct.pack("<4sI", b"\x00\x01\x00\x00", len(links)))
    for parent, child, x in links:
        for text in (None, parent, child):
            if text is None:
                payload += struct.pack("<iI", 0, 0)
                continue
            payload += bytes(-(len(payload) - 4) % 4) + struct.pack("<I", len(text) + 1) + text.encode() + b"\0"
        payload += bytes(-(len(payload) - 4) % 8) + struct.pack("<7d", x, 0, 0, 0, 0, 0, 1)
    return bytes(payload)


CAMERA = TopicMap(scan=None, odom="/odom", camera="/camera")
CLOUD = TopicMap(scan="/points", odom="/odom")
LASER = TopicMap(scan="/scan", odom="/odom")
TF = TopicMap(scan=None, odom=None, tf="/tf", fixed_frame="map", base_frame="base_link")

#: case -> (messages, topics, what the error says)
PAYLOADS = {
    "PNG declaring 40,000 x 40,000 pixels": (with_pose("/camera", ros2_msgs.COMPRESSED_IMAGE, compressed(png_declaring(40_000, 40_000))), CAMERA, "over the 64000000-pixel limit"),
    "PNG declaring 10,000 x 10,000 pixels (Pillow only warns)": (with_pose("/camera", ros2_msgs.COMPRESSED_IMAGE, compressed(png_declaring(10_000, 10_000))), CAMERA, "image of 10000x10000 pixels, over the 64000000-pixel limit"),
    "JPEG declaring 40,000 x 40,000 pixels": (with_pose("/camera", ros2_msgs.COMPRESSED_IMAGE, compressed(jpeg(40_000, 40_000))), CAMERA, "over the 64000000-pixel limit"),
    "PNG declaring 3 x 3 with 2 x 2 of data": (with_pose("/camera", ros2_msgs.COMPRESSED_IMAGE, compressed(png_declaring(3, 3))), CAMERA, "undecodable compressed image"),
    "raw image 4 x 4 rgb8 with 2 x 2 of data": (with_pose("/camera", ros2_msgs.IMAGE, raw_image(4, 4, bytes(12))), CAMERA, "image data of 12 bytes is not 4 rows of step"),
    "raw image with more data than rows x step": (with_pose("/camera", ros2_msgs.IMAGE, raw_image(2, 2, bytes(13))), CAMERA, "image data of 13 bytes is not 2 rows"),
    "raw image 0 x 0": (with_pose("/camera", ros2_msgs.IMAGE, raw_image(0, 0, b"")), CAMERA, "image of 0x0 pixels is empty"),
    "LaserScan declaring 10^8 ranges (5 present)": (with_pose("/scan", ros2_msgs.LASER_SCAN, laser(10**8, data_floats=5)), LASER, "a sequence of 100000000 elements runs past"),
    "LaserScan of 1,100,000 ranges": (with_pose("/scan", ros2_msgs.LASER_SCAN, laser(1_100_000, angle_increment=1e-6)), LASER, "scan of 1100000 ranges, more than 1000000"),
    "LaserScan with angle_increment = 0": (with_pose("/scan", ros2_msgs.LASER_SCAN, laser(360, angle_increment=0.0)), LASER, "has angle_increment 0"),
    "LaserScan with angle_increment = NaN": (with_pose("/scan", ros2_msgs.LASER_SCAN, laser(360, angle_increment=math.nan)), LASER, "scan angles are not finite"),
    "LaserScan spanning 36 turns": (with_pose("/scan", ros2_msgs.LASER_SCAN, laser(360, angle_increment=math.pi)), LASER, "spans more than one turn"),
    "PointCloud2 point_step 16 for 12-byte points": (with_pose("/points", ros2_msgs.POINT_CLOUD2, cloud(10, point_step=16)), CLOUD, "cloud data of 120 bytes is not 1 rows of row_step 120"),
    "PointCloud2 row_step shorter than width x point_step": (with_pose("/points", ros2_msgs.POINT_CLOUD2, cloud(10, row_step=60)), CLOUD, "is not 1 rows of row_step 60"),
    "PointCloud2 field x past point_step": (with_pose("/points", ros2_msgs.POINT_CLOUD2, cloud(10, x_offset=10)), CLOUD, "do not fit point_step 12"),
    "PointCloud2 with data past its rows": (with_pose("/points", ros2_msgs.POINT_CLOUD2, cloud(10, extra=5)), CLOUD, "cloud data of 125 bytes"),
    "Odometry x = NaN": ([("/odom", ros2_msgs.ODOMETRY, odometry(math.nan))], TopicMap(scan=None, odom="/odom"), "odometry pose is not finite"),
    "Odometry zero quaternion": ([("/odom", ros2_msgs.ODOMETRY, odometry(0.0, qw=0.0))], TopicMap(scan=None, odom="/odom"), "odometry pose has a zero quaternion"),
    "TF translation = inf": ([("/tf", ros2_msgs.TF_MESSAGE, tf(("map", "base_link", math.inf)))], TF, "transform map -> base_link is not finite"),
    "TF cycle map -> odom -> base_link -> map": ([("/tf", ros2_msgs.TF_MESSAGE, tf(("map", "odom", 0.0), ("odom", "base_link", 1.0))), ("/tf", ros2_msgs.TF_MESSAGE, tf(("base_link", "map", 2.0)))], TF, "TF frames form a cycle: map -> base_link -> odom -> map"),
    "TF frame its own parent": ([("/tf", ros2_msgs.TF_MESSAGE, tf(("odom", "odom", 0.0)))], TF, "TF frames form a cycle: odom -> odom"),
}


@pytest.mark.parametrize("case", list(PAYLOADS))
def test_hostile_payload_is_a_clear_error(tmp_path, case):
    messages, topics, expected = PAYLOADS[case]
    path = payload_file(tmp_path / "payload.mcap", messages)
    with pytest.raises(OpereError, match=expected) as caught:
        list(iter_sensor_stream(path, topics))
    assert str(caught.value).startswith(str(path)) and "\n" not in str(caught.value)


def test_the_payload_builders_make_valid_messages_when_left_alone(tmp_path):
    """The patched builders start from valid payloads: untouched, each decodes."""
    messages = [
        ("/odom", ros2_msgs.ODOMETRY, odometry(1.5)),
        ("/camera", ros2_msgs.COMPRESSED_IMAGE, compressed(png_declaring(2, 2))),
        ("/scan", ros2_msgs.LASER_SCAN, laser(5)),
        ("/tf", ros2_msgs.TF_MESSAGE, tf(("map", "odom", 1.0), ("odom", "base_link", 2.0))),
    ]
    read = list(iter_sensor_stream(payload_file(tmp_path / "ok.mcap", messages), TopicMap(scan="/scan", odom=None, camera="/camera", tf="/tf")))
    assert [type(m).__name__ for m in read] == ["CameraFrame", "LaserScan", "Pose2D"]
    assert read[0].image.shape == (2, 2, 3) and len(read[1].ranges) == 5 and read[2].x == 3.0
    assert ros2_msgs.decode_odometry(odometry(1.5), 0.0)[1].x == 1.5
    assert ros2_msgs.decode_image(raw_image(2, 2, bytes(range(12))), 0.0)[1].image.reshape(-1).tolist() == list(range(12))
    assert ros2_msgs.decode_point_cloud(cloud(10), 0.0, (-5, 5))[1].points.shape == (10, 3)
    assert ros2_msgs.decode_compressed_image(compressed(jpeg(16, 16)), 0.0)[1].image.shape == (16, 16, 3)


# -- the CLI: one line, exit 2, nothing written ---------------------------------------

CLI_CASES = {
    "zstd bomb": (lambda p: bomb(p, "zstd"), []),
    "lz4 bomb": (lambda p: bomb(p, "lz4"), []),
    "chunk index pointing at itself": (index_points_at_itself, []),
    "3 GiB schema record": (lambda p: sparse_record(p, 0x03, 3 << 30, in_summary=False), []),
    "PNG declaring 40,000 x 40,000 pixels": (
        lambda p: payload_file(p, PAYLOADS["PNG declaring 40,000 x 40,000 pixels"][0] + [("/scan", ros2_msgs.LASER_SCAN, laser(5))]),
        ["--camera", "/camera"],
    ),
    "LaserScan with angle_increment = 0": (lambda p: payload_file(p, PAYLOADS["LaserScan with angle_increment = 0"][0]), []),
    "TF cycle": (
        lambda p: payload_file(p, PAYLOADS["TF cycle map -> odom -> base_link -> map"][0] + [("/scan", ros2_msgs.LASER_SCAN, laser(5))]),
        ["--tf", "/tf", "--fixed-frame", "map"],
    ),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_ingest_of_a_hostile_file_is_one_line_exit_2_nothing_written(tmp_path, capsys, case):
    from opere_rl.cli import main

    build, options = CLI_CASES[case]
    log = build(tmp_path / "hostile.mcap")
    out = tmp_path / "dataset"
    assert main(["-q", "ingest", str(log), "--out", str(out), *options]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"opere-rl: error: {log}: "), lines
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hostile.mcap"]
