"""Which MCAP topic carries which sensor-stream role, and the stamp <-> nanosecond conversions.

Part of :mod:`opere_rl.io.mcap` (see there for the stamp round-trip rules).
"""

from __future__ import annotations

from dataclasses import dataclass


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
