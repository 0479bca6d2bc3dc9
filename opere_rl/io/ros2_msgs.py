"""Standard ROS 2 messages: their definitions and fast CDR codecs.

The codecs convert between CDR payloads and the sensor-stream dataclasses of
:mod:`opere_rl.messages` with ``struct`` and ``numpy.frombuffer`` (about ten
times faster than mcap_ros2's generic decoder); container handling is in
:mod:`opere_rl.io.mcap`.

A schema's text (``ros2msg`` encoding) is the main definition followed by each
type it depends on, each after a line of 80 ``=`` and a ``MSG: pkg/Type``
line. Field names and types are the standard ones (comments dropped), so
Foxglove, ``ros2 bag`` and mcap_ros2 decode the files written with them.
"""

from __future__ import annotations

import io

import itertools
import math
import struct
import warnings
from typing import NamedTuple

import numpy as np

from opere_rl.messages import CameraFrame, LaserScan, OccupancyMap, PointCloud, Pose2D

LASER_SCAN = "sensor_msgs/msg/LaserScan"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
ODOMETRY = "nav_msgs/msg/Odometry"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

#: The body of each message type (``pkg/Type``), without its dependencies.
_BODIES: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular\n",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    "sensor_msgs/LaserScan": (
        "std_msgs/Header header\n"
        "float32 angle_min\nfloat32 angle_max\nfloat32 angle_increment\n"
        "float32 time_increment\nfloat32 scan_time\n"
        "float32 range_min\nfloat32 range_max\n"
        "float32[] ranges\nfloat32[] intensities\n"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n"
    ),
    "sensor_msgs/PointField": (
        "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\n"
        "uint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\n"
        "string name\nuint32 offset\nuint8 datatype\nuint32 count\n"
    ),
    "sensor_msgs/PointCloud2": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n"
    ),
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"
    ),
    "nav_msgs/MapMetaData": (
        "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\nuint32 height\n"
        "geometry_msgs/Pose origin\n"
    ),
    "nav_msgs/OccupancyGrid": "std_msgs/Header header\nMapMetaData info\nint8[] data\n",
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
}

_SEPARATOR = "=" * 80


def _short(type_name: str) -> str:
    """``pkg/msg/Type`` -> ``pkg/Type`` (the form of ``MSG:`` lines and field types)."""
    return type_name.replace("/msg/", "/")


def _field_types(short_name: str) -> list[str]:
    """The complex (non-primitive) field types of a body, as ``pkg/Type``, in order."""
    package = short_name.split("/")[0]
    types = []
    for line in _BODIES[short_name].splitlines():
        field_type = line.split()[0].split("[")[0]
        if "=" in line or (field_type[0].islower() and "/" not in field_type):
            continue  # a constant or a primitive
        types.append(field_type if "/" in field_type else f"{package}/{field_type}")
    return types


def _dependencies(short_name: str) -> list[str]:
    """Every type ``short_name`` depends on, depth first, each once."""
    seen: list[str] = []

    def visit(name: str) -> None:
        for dependency in _field_types(name):
            if dependency not in seen:
                seen.append(dependency)
                visit(dependency)

    visit(short_name)
    return seen


def definition(type_name: str) -> str:
    """The full ``ros2msg`` schema text of ``type_name`` (``pkg/msg/Type``)."""
    short_name = _short(type_name)
    parts = [_BODIES[short_name]]
    parts += [f"{_SEPARATOR}\nMSG: {name}\n{_BODIES[name]}" for name in _dependencies(short_name)]
    return "".join(parts)


#: Schema text per supported message type (``pkg/msg/Type``).
MESSAGE_DEFINITIONS: dict[str, str] = {
    name: definition(name)
    for name in (LASER_SCAN, POINT_CLOUD2, COMPRESSED_IMAGE, IMAGE, ODOMETRY, OCCUPANCY_GRID, TF_MESSAGE)
}


# ---------------------------------------------------------------------------
# CDR (XCDR1, little endian): the fast codecs for the types above.
#
# A message is a 4-byte encapsulation header (00 01 00 00) followed by its
# fields in order, each primitive aligned to its size counted from the end of
# the header; strings are a uint32 length (with the terminating NUL) and the
# bytes; sequences a uint32 count then the elements.

_CDR_LE = b"\x00\x01\x00\x00"
_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")
_F32x7 = struct.Struct("<7f")
_F64x7 = struct.Struct("<7d")
_IMAGE_SHAPE = struct.Struct("<II")
_POINT_FIELD_TAIL = struct.Struct("<IBxxxI")  # offset, datatype, (pad), count
_MAP_INFO = struct.Struct("<iIfII")  # map_load_time (sec, nanosec), resolution, width, height
_NS_PER_S = 1_000_000_000
_ZERO_COVARIANCE_TWIST = bytes(8 * (36 + 6 + 36))  # pose covariance, twist, twist covariance
_IDENTITY_ROTATION = (0.0, 0.0, 0.0, 1.0)
_BOOL = struct.Struct("<?")
_FLOAT32 = 7  # sensor_msgs/PointField datatypes
_FLOAT_FORMATS = {_FLOAT32: "f4", 8: "f8"}
_IMAGE_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
#: Bounds a message must keep to be decoded: pixels of an image (8K is 33 M), beams of a scan.
MAX_IMAGE_PIXELS = 64_000_000
MAX_SCAN_BEAMS = 1_000_000
#: The fewest payload bytes one element of these sequences takes (bounds a declared count by the payload).
_MIN_POINT_FIELD_BYTES = 4 + 1 + 4 + 1 + 3 + 4  # name (length, NUL), offset, datatype, pad, count
_MIN_TRANSFORM_BYTES = 8 + 5 + 5 + 56  # stamp, two frame names (length, NUL), 7 float64


class MessageDecodeError(ValueError):
    """A CDR payload that does not decode as its declared type (or an unsupported variant)."""


class StampedTransform(NamedTuple):
    """One ``geometry_msgs/TransformStamped``: the pose of ``child`` in ``parent``.

    ``transform``: tx, ty, tz, qx, qy, qz, qw (metres; unit quaternion).
    """

    parent: str
    child: str
    stamp_ns: int
    transform: tuple[float, float, float, float, float, float, float]


class _CdrWriter:
    """Builds one CDR little-endian payload."""

    __slots__ = ("buffer",)

    def __init__(self) -> None:
        self.buffer = bytearray(_CDR_LE)

    def align(self, size: int) -> None:
        self.buffer += bytes(-(len(self.buffer) - 4) % size)

    def pack(self, layout: struct.Struct, alignment: int, *values: float | int) -> None:
        self.align(alignment)
        self.buffer += layout.pack(*values)

    def string(self, text: str) -> None:
        encoded = text.encode()
        self.pack(_U32, 4, len(encoded) + 1)
        self.buffer += encoded + b"\0"

    def sequence(self, array: np.ndarray) -> None:
        """A sequence of primitives; ``array`` already has the little-endian wire dtype."""
        self.pack(_U32, 4, array.size)
        if array.size:
            self.align(array.itemsize)
            self.buffer += array.tobytes()

    def header(self, stamp_ns: int, frame_id: str) -> None:
        sec, nanosec = divmod(stamp_ns, _NS_PER_S)
        self.pack(_TIME, 4, sec, nanosec)
        self.string(frame_id)


class _CdrReader:
    """Reads one CDR little-endian payload, checking every bound."""

    __slots__ = ("data", "pos")

    def __init__(self, data: bytes):
        if len(data) < 4 or data[:2] != _CDR_LE[:2]:
            raise MessageDecodeError(f"not a little-endian CDR payload (header {bytes(data[:4]).hex()})")
        self.data = data
        self.pos = 4

    def align(self, size: int) -> None:
        self.pos += -(self.pos - 4) % size

    def unpack(self, layout: struct.Struct, alignment: int) -> tuple:
        self.align(alignment)
        values = layout.unpack_from(self.data, self.pos)
        self.pos += layout.size
        return values

    def skip(self, size: int, alignment: int) -> None:
        self.align(alignment)
        self.pos += size
        if self.pos > len(self.data):
            raise MessageDecodeError("payload ends inside a field")

    def count(self, min_bytes: int) -> int:
        """A sequence's element count, checked against the bytes left (each element takes ``min_bytes``)."""
        (count,) = self.unpack(_U32, 4)
        if count * min_bytes > len(self.data) - self.pos:
            raise MessageDecodeError(f"a sequence of {count} elements runs past the {len(self.data)}-byte payload")
        return count

    def string(self) -> str:
        (length,) = self.unpack(_U32, 4)
        raw = self.data[self.pos : self.pos + length]
        if len(raw) != length or (length and raw[-1] != 0):
            raise MessageDecodeError("malformed string")
        self.pos += length
        return raw[:-1].decode()

    def sequence(self, dtype: str) -> np.ndarray:
        """A sequence of primitives of numpy ``dtype`` (a read-only view of the payload)."""
        (count,) = self.unpack(_U32, 4)
        itemsize = np.dtype(dtype).itemsize
        if count:
            self.align(itemsize)
            if self.pos + count * itemsize > len(self.data):
                raise MessageDecodeError(f"a sequence of {count} elements runs past the {len(self.data)}-byte payload")
        array = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos) if count else np.zeros(0, dtype)
        self.pos += count * itemsize
        return array

    def header(self) -> tuple[int, str]:
        """std_msgs/Header: (stamp in ns, frame_id)."""
        sec, nanosec = self.unpack(_TIME, 4)
        return sec * _NS_PER_S + nanosec, self.string()


def _f32(value: float) -> float:
    """``value`` as the float32 the wire holds."""
    return float(np.float32(value))


# -- encoders: (stream message, stamp in ns) -> CDR payload -------------------


def encode_laser_scan(scan: LaserScan, stamp_ns: int) -> bytes:
    """sensor_msgs/msg/LaserScan (no intensities; time_increment = scan_time = 0)."""
    ranges = np.ascontiguousarray(scan.ranges, dtype="<f4")
    angle_max = _f32(scan.angle_min) + _f32(scan.angle_increment) * max(ranges.size - 1, 0)
    writer = _CdrWriter()
    writer.header(stamp_ns, scan.frame_id)
    writer.pack(_F32x7, 4, scan.angle_min, angle_max, scan.angle_increment, 0.0, 0.0, scan.range_min, scan.range_max)
    writer.sequence(ranges)
    writer.sequence(np.zeros(0, "<f4"))
    return bytes(writer.buffer)


def encode_odometry(pose: Pose2D, stamp_ns: int) -> bytes:
    """nav_msgs/msg/Odometry: position (x, y, 0), orientation :func:`yaw_rotation`; zero twist and covariances."""
    writer = _CdrWriter()
    writer.header(stamp_ns, pose.frame_id)
    writer.string(pose.child_frame_id)
    writer.pack(_F64x7, 8, pose.x, pose.y, 0.0, 0.0, 0.0, *yaw_rotation(pose.yaw))
    writer.buffer += _ZERO_COVARIANCE_TWIST
    return bytes(writer.buffer)


def encode_tf_message(pose: Pose2D, stamp_ns: int) -> bytes:
    """tf2_msgs/msg/TFMessage with one transform: ``pose.frame_id`` → ``pose.child_frame_id``
    (translation (x, y, 0), rotation :func:`yaw_rotation`)."""
    writer = _CdrWriter()
    writer.pack(_U32, 4, 1)
    writer.header(stamp_ns, pose.frame_id)
    writer.string(pose.child_frame_id)
    writer.pack(_F64x7, 8, pose.x, pose.y, 0.0, 0.0, 0.0, *yaw_rotation(pose.yaw))
    return bytes(writer.buffer)


def encode_compressed_image(frame_id: str, stamp_ns: int, image_format: str, data: bytes) -> bytes:
    """sensor_msgs/msg/CompressedImage holding already-encoded ``data`` ("png" or "jpeg")."""
    writer = _CdrWriter()
    writer.header(stamp_ns, frame_id)
    writer.string(image_format)
    writer.sequence(np.frombuffer(data, np.uint8))
    return bytes(writer.buffer)


def encode_image(frame: CameraFrame, stamp_ns: int) -> bytes:
    """sensor_msgs/msg/Image, encoding rgb8, rows packed (step = 3 W)."""
    image = np.ascontiguousarray(frame.image, dtype=np.uint8)
    height, width = image.shape[:2]
    writer = _CdrWriter()
    writer.header(stamp_ns, frame.frame_id)
    writer.pack(_IMAGE_SHAPE, 4, height, width)
    writer.string("rgb8")
    writer.buffer += b"\0"  # is_bigendian
    writer.pack(_U32, 4, 3 * width)
    writer.sequence(image.reshape(-1))
    return bytes(writer.buffer)


def encode_point_cloud(cloud: PointCloud, stamp_ns: int) -> bytes:
    """sensor_msgs/msg/PointCloud2: one row of float32 x, y, z points (point_step 12)."""
    points = np.ascontiguousarray(cloud.points, dtype="<f4").reshape(-1, 3)
    writer = _CdrWriter()
    writer.header(stamp_ns, cloud.frame_id)
    writer.pack(_IMAGE_SHAPE, 4, 1, len(points))
    writer.pack(_U32, 4, 3)
    for offset, name in enumerate("xyz"):
        writer.string(name)
        writer.pack(_POINT_FIELD_TAIL, 4, 4 * offset, _FLOAT32, 1)
    writer.buffer += b"\0"  # is_bigendian
    writer.pack(_IMAGE_SHAPE, 4, 12, 12 * len(points))  # point_step, row_step
    writer.sequence(points.view(np.uint8).reshape(-1))
    writer.buffer += bytes([bool(np.isfinite(points).all())])  # is_dense
    return bytes(writer.buffer)


def encode_occupancy_grid(grid: OccupancyMap, stamp_ns: int) -> bytes:
    """nav_msgs/msg/OccupancyGrid, origin unrotated at (origin x, origin y, 0)."""
    data = np.ascontiguousarray(grid.data, dtype=np.int8)
    height, width = data.shape
    sec, nanosec = divmod(stamp_ns, _NS_PER_S)
    writer = _CdrWriter()
    writer.header(stamp_ns, grid.frame_id)
    writer.pack(_MAP_INFO, 4, sec, nanosec, grid.resolution, width, height)
    writer.pack(_F64x7, 8, grid.origin[0], grid.origin[1], 0.0, *_IDENTITY_ROTATION)
    writer.sequence(data.reshape(-1))
    return bytes(writer.buffer)


# -- decoders: (CDR payload, stream stamp in s) -> (header stamp in ns, stream message)


def decode_laser_scan(data: bytes, stamp: float) -> tuple[int, LaserScan]:
    """sensor_msgs/msg/LaserScan -> LaserScan (ranges float32 [N]; intensities dropped)."""
    reader = _CdrReader(data)
    header_ns, frame_id = reader.header()
    angle_min, _, angle_increment, _, _, range_min, range_max = reader.unpack(_F32x7, 4)
    ranges = reader.sequence("<f4")
    reader.sequence("<f4")  # intensities
    scan = LaserScan(stamp, angle_min, angle_increment, range_min, range_max, ranges.copy(), frame_id)
    problem = scan_problem(scan)
    if problem is not None:
        raise MessageDecodeError(problem)
    return header_ns, scan


def scan_problem(scan: LaserScan) -> str | None:
    """Why ``scan``'s geometry cannot be mapped, or None: at most :data:`MAX_SCAN_BEAMS` beams, finite
    angles, a non-zero ``angle_increment`` (with more than one beam) and beams spanning at most one turn,
    ``0 <= range_min <= range_max``, range_min finite."""
    beams = len(scan.ranges)
    if beams > MAX_SCAN_BEAMS:
        return f"scan of {beams} ranges, more than {MAX_SCAN_BEAMS}"
    if not (math.isfinite(scan.angle_min) and math.isfinite(scan.angle_increment)):
        return f"scan angles are not finite (angle_min {scan.angle_min}, angle_increment {scan.angle_increment})"
    if beams > 1 and scan.angle_increment == 0:
        return f"scan of {beams} ranges has angle_increment 0 (every beam in one direction)"
    if abs(scan.angle_increment) * (beams - 1) > 2 * math.pi * (1 + 1e-6):
        return f"scan of {beams} ranges at angle_increment {scan.angle_increment} spans more than one turn"
    if not (0 <= scan.range_min <= scan.range_max) or math.isinf(scan.range_min):
        return f"scan range limits must satisfy 0 <= range_min <= range_max, got {scan.range_min}, {scan.range_max}"
    return None


def decode_odometry(data: bytes, stamp: float) -> tuple[int, Pose2D]:
    """nav_msgs/msg/Odometry -> Pose2D (x, y and the yaw of the orientation)."""
    reader = _CdrReader(data)
    header_ns, frame_id = reader.header()
    child_frame_id = reader.string()
    pose = reader.unpack(_F64x7, 8)
    reader.skip(len(_ZERO_COVARIANCE_TWIST), 8)
    _check_transform(pose, "odometry pose")
    x, y, _, qx, qy, qz, qw = pose
    return header_ns, Pose2D(stamp, x, y, yaw_of(qx, qy, qz, qw), frame_id, child_frame_id)


def _check_transform(transform: tuple[float, ...], what: str) -> None:
    """MessageDecodeError unless (tx, ty, tz, qx, qy, qz, qw) is finite (its sum too: no value near
    1e308) with a non-zero quaternion."""
    if not math.isfinite(sum(transform)):
        raise MessageDecodeError(f"{what} is not finite: {transform}")
    if not any(transform[3:]):
        raise MessageDecodeError(f"{what} has a zero quaternion")


def decode_compressed_image(data: bytes, stamp: float) -> tuple[int, CameraFrame]:
    """sensor_msgs/msg/CompressedImage (PNG or JPEG, any colour type) -> CameraFrame RGB [H, W, 3]."""
    from PIL import Image, UnidentifiedImageError

    reader = _CdrReader(data)
    header_ns, frame_id = reader.header()
    reader.string()  # format: the bytes' own signature tells PNG from JPEG
    encoded = reader.sequence("u1").tobytes()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the size is checked below
            with Image.open(io.BytesIO(encoded)) as image:
                _check_pixels(*image.size)
                pixels = np.asarray(image.convert("RGB"))
    except Image.DecompressionBombError as error:  # over twice Pillow's own limit, raised while opening
        raise MessageDecodeError(f"compressed image over the {MAX_IMAGE_PIXELS}-pixel limit ({error})") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as error:
        raise MessageDecodeError(f"undecodable compressed image ({error})") from None
    if pixels.shape[:2] != (image.size[1], image.size[0]):
        raise MessageDecodeError(f"compressed image decodes to {pixels.shape[:2]}, not its declared {image.size}")
    return header_ns, CameraFrame(stamp, np.ascontiguousarray(pixels), frame_id)


def _check_pixels(width: int, height: int) -> None:
    """MessageDecodeError for an empty image or one over :data:`MAX_IMAGE_PIXELS`."""
    if width < 1 or height < 1:
        raise MessageDecodeError(f"image of {width}x{height} pixels is empty")
    if width * height > MAX_IMAGE_PIXELS:
        raise MessageDecodeError(f"image of {width}x{height} pixels, over the {MAX_IMAGE_PIXELS}-pixel limit")


def decode_image(data: bytes, stamp: float) -> tuple[int, CameraFrame]:
    """sensor_msgs/msg/Image (rgb8, bgr8 or mono8) -> CameraFrame RGB [H, W, 3]."""
    reader = _CdrReader(data)
    header_ns, frame_id = reader.header()
    height, width = reader.unpack(_IMAGE_SHAPE, 4)
    encoding = reader.string()
    reader.skip(1, 1)  # is_bigendian: irrelevant for 8-bit channels
    (step,) = reader.unpack(_U32, 4)
    pixels = reader.sequence("u1")
    channels = _IMAGE_CHANNELS.get(encoding)
    if channels is None:
        raise MessageDecodeError(
            f"unsupported image encoding {encoding!r} (supported: {', '.join(_IMAGE_CHANNELS)})"
        )
    _check_pixels(width, height)
    if step < width * channels or pixels.size != step * height:
        raise MessageDecodeError(
            f"image data of {pixels.size} bytes is not {height} rows of step {step} "
            f"({width} pixels x {channels} channels of {encoding} a row)"
        )
    rows = pixels[: step * height].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if encoding == "bgr8":
        rows = rows[..., ::-1]
    elif encoding == "mono8":
        rows = np.repeat(rows, 3, axis=2)
    return header_ns, CameraFrame(stamp, np.ascontiguousarray(rows), frame_id)


def _point_fields(reader: _CdrReader) -> dict[str, tuple[int, int]]:
    """The PointField[] sequence: name -> (offset, datatype)."""
    fields = {}
    for _ in range(reader.count(_MIN_POINT_FIELD_BYTES)):
        name = reader.string()
        offset, datatype, _ = reader.unpack(_POINT_FIELD_TAIL, 4)
        fields[name] = (offset, datatype)
    return fields


def _xyz_dtype(fields: dict[str, tuple[int, int]], point_step: int, big_endian: bool) -> np.dtype:
    """A structured dtype reading the x, y, z fields of one point."""
    order = ">" if big_endian else "<"
    formats, offsets = [], []
    for name in "xyz":
        if name not in fields or fields[name][1] not in _FLOAT_FORMATS:
            raise MessageDecodeError(f"point cloud has no float32/float64 field {name!r} (fields: {sorted(fields)})")
        offset, datatype = fields[name]
        formats.append(order + _FLOAT_FORMATS[datatype])
        offsets.append(offset)
    try:
        return np.dtype({"names": list("xyz"), "formats": formats, "offsets": offsets, "itemsize": point_step})
    except ValueError:
        raise MessageDecodeError(f"point fields at offsets {offsets} do not fit point_step {point_step}") from None


def decode_point_cloud(data: bytes, stamp: float, height_band: tuple[float, float]) -> tuple[int, PointCloud]:
    """sensor_msgs/msg/PointCloud2 -> PointCloud float32 [N, 3]: the finite points with
    ``height_band[0] <= z <= height_band[1]`` (metres, cloud frame). An organized cloud (``height`` > 1:
    rings × columns, as Ouster and Velodyne drivers publish) also gives the azimuths of its no-returns
    (NaN points, :meth:`PointCloud.from_organized`)."""
    reader = _CdrReader(data)
    header_ns, frame_id = reader.header()
    height, width = reader.unpack(_IMAGE_SHAPE, 4)
    fields = _point_fields(reader)
    (big_endian,) = reader.unpack(_BOOL, 1)
    point_step, row_step = reader.unpack(_IMAGE_SHAPE, 4)
    raw = reader.sequence("u1")
    dtype = _xyz_dtype(fields, point_step, big_endian)
    if row_step < width * point_step or raw.size != row_step * height:
        raise MessageDecodeError(
            f"cloud data of {raw.size} bytes is not {height} rows of row_step {row_step} "
            f"({width} points of point_step {point_step} a row)"
        )
    rows = np.ascontiguousarray(raw[: row_step * height].reshape(height, row_step)[:, : width * point_step])
    structured = rows.view(dtype).reshape(-1)
    points = np.stack([structured["x"], structured["y"], structured["z"]], axis=1).astype(np.float32)
    if height > 1:
        return header_ns, PointCloud.from_organized(stamp, points.reshape(height, width, 3), height_band, frame_id)
    low, high = height_band
    keep = np.isfinite(points).all(axis=1) & (points[:, 2] >= low) & (points[:, 2] <= high)
    return header_ns, PointCloud(stamp, points[keep], frame_id)


def decode_occupancy_grid(data: bytes, stamp: float) -> tuple[int, OccupancyMap]:
    """nav_msgs/msg/OccupancyGrid -> OccupancyMap (data int8 [H, W]; the origin must be unrotated)."""
    reader = _CdrReader(data)
    header_ns, frame_id = reader.header()
    _, _, resolution, width, height = reader.unpack(_MAP_INFO, 4)
    x, y, _, qx, qy, qz, _ = reader.unpack(_F64x7, 8)
    cells = reader.sequence("i1")
    if max(abs(qx), abs(qy), abs(qz)) > 1e-9:
        raise MessageDecodeError("rotated map origins are not supported")
    if cells.size != width * height:
        raise MessageDecodeError(f"map of {width}x{height} cells holds {cells.size} values")
    return header_ns, OccupancyMap(stamp, resolution, (x, y), cells.reshape(height, width).copy(), frame_id)


def decode_tf_message(data: bytes) -> list[StampedTransform]:
    """tf2_msgs/msg/TFMessage -> its transforms."""
    reader = _CdrReader(data)
    transforms = []
    for _ in range(reader.count(_MIN_TRANSFORM_BYTES)):
        stamp_ns, parent = reader.header()
        child = reader.string()
        transform = reader.unpack(_F64x7, 8)
        _check_transform(transform, f"transform {parent} -> {child}")
        transforms.append(StampedTransform(parent, child, stamp_ns, transform))
    return transforms


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """The heading (radians, [-pi, pi]) of a rotation: the angle of its x axis projected on the xy plane."""
    return math.atan2(2.0 * (qw * qz + qx * qy), qw * qw + qx * qx - qy * qy - qz * qz)



def yaw_rotation(yaw: float) -> tuple[float, float]:
    """The (z, w) of a rotation by ``yaw`` about z that :func:`yaw_of` maps back to exactly ``yaw``.

    sin/cos of yaw/2 miss by an ulp about one time in six; the nearest
    quaternion within a few ulps that decodes exactly is taken instead, so a
    yaw in [-pi, pi] (those below ~4.5e-308, whose half is subnormal, aside) survives the Odometry round trip
    bit for bit. (A yaw outside [-pi, pi] comes back wrapped into it.)
    """
    z0, w0 = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
    for z_steps, w_steps in _ULP_STEPS:
        z, w = _ulp_step(z0, z_steps), _ulp_step(w0, w_steps)
        if yaw_of(0.0, 0.0, z, w) == yaw:
            return z, w
    return z0, w0


def _ulp_step(value: float, steps: int) -> float:
    """``value`` moved by ``steps`` units in the last place."""
    for _ in range(abs(steps)):
        value = math.nextafter(value, math.copysign(math.inf, steps))
    return value


_ULP_STEPS = sorted(itertools.product(range(-4, 5), repeat=2), key=lambda steps: abs(steps[0]) + abs(steps[1]))
