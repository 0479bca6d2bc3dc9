"""Tests of opere_rl.io.carmen: a hand-written log (plain and bzip2), the error cases, the real Radish logs."""

from __future__ import annotations

import bz2
import math
import time
from pathlib import Path

import numpy as np
import pytest

from opere_rl.errors import OpereError
from opere_rl.io.carmen import CarmenStats, is_carmen, iter_carmen
from opere_rl.messages import LaserScan, Pose2D
from opere_rl.io.stream import reorder_by_stamp


def flaser(ranges: list[float], laser: tuple[float, float, float], odom: tuple[float, float, float], stamp: float) -> str:
    """A FLASER line."""
    values = " ".join(f"{r:.2f}" for r in ranges)
    pose = " ".join(f"{v:.6f}" for v in (*laser, *odom))
    return f"FLASER {len(ranges)} {values} {pose} {stamp:.6f} nohost {stamp - 100:.6f}"


def odom(x: float, y: float, theta: float, stamp: float) -> str:
    """An ODOM line."""
    return f"ODOM {x:.6f} {y:.6f} {theta:.6f} 0.300000 0.010000 0.000000 {stamp:.6f} nohost {stamp - 100:.6f}"


RANGES_180 = [1.0 + 0.01 * i for i in range(180)]
RANGES_180[5] = 81.91  # SICK's no-return reading
RANGES_361 = [2.0] * 361
RANGES_361[360] = 81.0  # exactly the no-return threshold
RANGES_360 = [3.5] * 360

LOG_LINES = [
    "# CARMEN Logfile",
    "# message formats defined: PARAM SYNC ODOM FLASER RLASER",
    "PARAM robot_frontlaser_offset 0.0 nohost 0",
    "PARAM laser_front_laser_resolution 1.0 1071078718.462310 merci 1071078718.462309",
    "",
    "SYNC start 100.000000 nohost 0.000000",
    odom(1.0, 2.0, 0.5, 100.0),
    flaser(RANGES_180, (1.1, 2.1, 0.5), (1.0, 2.0, 0.5), 100.05),
    "RLASER 2 1.0 1.0 0 0 0 0 0 0 100.06 nohost 0.06",
    "TRUEPOS 0 0 0 0 0 0 100.07 nohost 0.07",
    odom(1.5, 2.5, -0.25, 100.1),
    flaser(RANGES_361, (1.6, 2.6, -0.25), (1.5, 2.5, -0.25), 100.2),
    flaser(RANGES_360, (1.7, 2.7, 3.0), (1.6, 2.6, 3.0), 99.9),  # a stamp that steps back
]


def expected_messages() -> list[Pose2D | LaserScan]:
    """The messages LOG_LINES must yield, in order."""
    ranges_180 = np.array(RANGES_180, dtype=np.float32)
    ranges_180[5] = np.inf
    ranges_361 = np.array(RANGES_361, dtype=np.float32)
    ranges_361[360] = np.inf
    ranges_360 = np.array(RANGES_360, dtype=np.float32)
    return [
        Pose2D(100.0, 1.0, 2.0, 0.5),
        Pose2D(100.05, 1.0, 2.0, 0.5),
        LaserScan(100.05, -math.pi / 2, math.radians(1.0), 0.0, 50.0, ranges_180),
        Pose2D(100.1, 1.5, 2.5, -0.25),
        Pose2D(100.2, 1.5, 2.5, -0.25),
        LaserScan(100.2, -math.pi / 2, math.radians(0.5), 0.0, 50.0, ranges_361),
        Pose2D(99.9, 1.6, 2.6, 3.0),
        LaserScan(99.9, -math.pi / 2, math.radians(0.5), 0.0, 50.0, ranges_360),
    ]


def assert_same_message(got: Pose2D | LaserScan, want: Pose2D | LaserScan) -> None:
    """Field-by-field equality (LaserScan holds an array, so == is not enough)."""
    assert type(got) is type(want)
    if isinstance(want, Pose2D):
        assert (got.stamp, got.x, got.y, got.yaw) == pytest.approx((want.stamp, want.x, want.y, want.yaw))
        assert (got.frame_id, got.child_frame_id) == ("odom", "base_link")
        return
    assert got.stamp == pytest.approx(want.stamp)
    assert got.angle_min == pytest.approx(want.angle_min)
    assert got.angle_increment == pytest.approx(want.angle_increment)
    assert (got.range_min, got.range_max, got.frame_id) == (want.range_min, want.range_max, want.frame_id)
    assert got.ranges.dtype == np.float32
    np.testing.assert_array_equal(got.ranges, want.ranges)


def write_log(path: Path, lines: list[str], compress: bool = False) -> Path:
    """Write ``lines`` as a log, bzip2-compressed if asked."""
    text = ("\n".join(lines) + "\n").encode("latin-1")
    path.write_bytes(bz2.compress(text) if compress else text)
    return path


@pytest.fixture(params=["plain", "bz2"])
def small_log(request, tmp_path: Path) -> Path:
    """LOG_LINES as a plain file and as bzip2 without a telling suffix (detection is by magic)."""
    return write_log(tmp_path / "small.log", LOG_LINES, compress=request.param == "bz2")


def test_small_log_yields_exact_messages(small_log: Path) -> None:
    got = list(iter_carmen(small_log))
    want = expected_messages()
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert_same_message(g, w)


def test_small_log_stats(small_log: Path) -> None:
    stats = CarmenStats()
    list(iter_carmen(small_log, stats=stats))
    assert stats.lines == len(LOG_LINES)
    assert stats.counts == {"PARAM": 2, "SYNC": 1, "ODOM": 2, "FLASER": 3, "RLASER": 1, "TRUEPOS": 1}
    assert stats.skipped == 5
    assert stats.params == {"robot_frontlaser_offset": "0.0", "laser_front_laser_resolution": "1.0"}
    assert stats.first_stamp == pytest.approx(100.0)
    assert stats.last_stamp == pytest.approx(99.9)  # file order, not sorted


def test_beam_angles(small_log: Path) -> None:
    """180 beams: -90..89 by 1°; 361 beams: -90..+90 by 0.5°; 360 beams: -90..89.5 by 0.5°."""
    scans = [m for m in iter_carmen(small_log) if isinstance(m, LaserScan)]
    a180, a361, a360 = (np.degrees(scan.angles) for scan in scans)
    # LaserScan holds its angle limits at float32 precision (as the ROS message does).
    np.testing.assert_allclose(a180, np.arange(-90.0, 90.0, 1.0), atol=1e-4)
    np.testing.assert_allclose(a361, np.linspace(-90.0, 90.0, 361), atol=1e-4)
    np.testing.assert_allclose(a360, np.arange(-90.0, 90.0, 0.5), atol=1e-4)
    assert [scan.angle_increment for scan in scans] == [float(np.float32(np.pi / n)) for n in (180, 360, 360)]


def test_no_return_and_range_max_options(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log", [flaser([1.0, 5.0, 10.0, 81.91], (0, 0, 0), (0, 0, 0), 1.0)])
    scan = [m for m in iter_carmen(path, range_max=8.0, no_return_m=9.0) if isinstance(m, LaserScan)][0]
    np.testing.assert_array_equal(scan.ranges, np.array([1.0, 5.0, np.inf, np.inf], dtype=np.float32))
    assert scan.range_max == 8.0
    assert scan.angle_increment == pytest.approx(math.pi / 4)


def test_flaser_pose_is_odometry_not_laser(tmp_path: Path) -> None:
    path = write_log(tmp_path / "log", [flaser([1.0, 2.0], (9.0, 9.0, 1.0), (3.0, 4.0, -1.0), 7.5)])
    pose, scan = list(iter_carmen(path))
    assert (pose.stamp, pose.x, pose.y, pose.yaw) == pytest.approx((7.5, 3.0, 4.0, -1.0))
    assert scan.stamp == pose.stamp


GOOD_ODOM = odom(0.0, 0.0, 0.0, 1.0)
GOOD_FLASER = flaser([1.0, 2.0, 3.0], (0, 0, 0), (0, 0, 0), 1.1)


@pytest.mark.parametrize(
    ("bad_line", "expected"),
    [
        (GOOD_FLASER.replace("FLASER 3 ", "FLASER 4 "), r"line 3: FLASER with n=4 readings expects 15 fields.*got 14"),
        (GOOD_FLASER + " extra", r"line 3: FLASER with n=3 readings expects 14 fields.*got 15"),
        (GOOD_FLASER.replace("FLASER 3 1.00", "FLASER 3 abc"), r"line 3: FLASER: bad field.*abc"),
        (GOOD_FLASER.replace("FLASER 3 ", "FLASER three "), r"line 3: FLASER: the reading count must be an integer"),
        ("FLASER", r"line 3: FLASER: the reading count n is missing"),
        ("FLASER 1 1.0 0 0 0 0 0 0 1.0 nohost 1.0", r"line 3: FLASER: expected at least 2 readings, got n=1"),
        (GOOD_ODOM.replace(" nohost", ""), r"line 3: ODOM expects 10 fields.*got 9"),
        (GOOD_ODOM.replace("ODOM 0.000000", "ODOM x"), r"line 3: ODOM: bad field.*'x'"),
        (GOOD_ODOM.replace("nohost -99", "nohost later"), r"line 3: ODOM: bad field.*later"),
        ("PARAM lonely", r"line 3: PARAM expects at least 3 fields"),
        (GOOD_ODOM.replace("ODOM 0.000000", "ODOM nan"), r"line 3: ODOM: bad field \(a pose or stamp field is not finite: nan"),
        (GOOD_ODOM.replace("ODOM 0.000000 0.000000", "ODOM 0.000000 inf"), r"line 3: ODOM: bad field .*not finite"),
        (flaser([1.0, 2.0], (0, 0, 0), (0, float("nan"), 0), 1.1), r"line 3: FLASER: bad field .*not finite"),
        (flaser([1.0, 2.0], (0, 0, 0), (0, 0, 0), float("inf")), r"line 3: FLASER: bad field .*not finite"),
    ],
)
@pytest.mark.parametrize("compress", [False, True])
def test_malformed_line_names_file_and_line(tmp_path: Path, bad_line: str, expected: str, compress: bool) -> None:
    path = write_log(tmp_path / "bad.clf", ["# header", GOOD_FLASER, bad_line, GOOD_ODOM], compress=compress)
    with pytest.raises(OpereError, match=expected) as info:
        list(iter_carmen(path))
    assert str(path) in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(OpereError, match="no such CARMEN log file"):
        iter_carmen(tmp_path / "absent.clf")  # raised at the call, not at the first next()


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.clf"
    path.write_bytes(b"")
    with pytest.raises(OpereError, match="empty file"):
        iter_carmen(path)


@pytest.mark.parametrize("compress", [False, True])
def test_comments_only_is_empty(tmp_path: Path, compress: bool) -> None:
    path = write_log(tmp_path / "comments.clf", ["# CARMEN Logfile", "", "# nothing else"], compress=compress)
    with pytest.raises(OpereError, match="empty log"):
        list(iter_carmen(path))


def test_no_flaser_line(tmp_path: Path) -> None:
    path = write_log(tmp_path / "odom_only.clf", ["PARAM a 1 nohost 0", GOOD_ODOM, GOOD_ODOM])
    messages = []
    with pytest.raises(OpereError, match=r"no FLASER line.*\['ODOM', 'PARAM'\]") as info:
        for message in iter_carmen(path):
            messages.append(message)
    assert str(path) in str(info.value)
    assert len(messages) == 2  # the poses stream before the end reveals the missing scans


def test_truncated_bz2(tmp_path: Path) -> None:
    lines = [GOOD_FLASER, GOOD_ODOM] * 2000
    data = bz2.compress(("\n".join(lines) + "\n").encode())
    path = tmp_path / "truncated.clf.bz2"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(OpereError, match="corrupt or truncated"):
        list(iter_carmen(path))


def test_is_carmen(tmp_path: Path, small_log: Path) -> None:
    assert is_carmen(small_log)
    assert is_carmen(write_log(tmp_path / "odom.txt", ["# c", "ODOM 0 0 0 0 0 0 1 h 1"]))
    assert not is_carmen(write_log(tmp_path / "text.txt", ["# a comment", "hello world"]))
    assert not is_carmen(write_log(tmp_path / "comments.txt", ["# only comments"]))
    assert not is_carmen(write_log(tmp_path / "other.bz2", ["x,y,z", "1,2,3"], compress=True))
    (tmp_path / "binary.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)))
    assert not is_carmen(tmp_path / "binary.mcap")
    (tmp_path / "fake.bz2").write_bytes(b"BZh9 not really bzip2")
    assert not is_carmen(tmp_path / "fake.bz2")
    assert not is_carmen(tmp_path / "absent.clf")


# The real Radish logs: the counts are those of shared/data/README.md's table.
REAL_LOGS = {
    "intel.clf.bz2": {"FLASER": 13_631, "ODOM": 26_915, "beams": 180},
    "aces.clf.bz2": {"FLASER": 7_374, "ODOM": 7_375, "beams": 180},
    "fr079.clf.bz2": {"FLASER": 4_934, "ODOM": 8_951, "beams": 360},
    "mit-csail.clf.bz2": {"FLASER": 1_988, "ODOM": 0, "beams": 361},
}


@pytest.mark.parametrize("name", sorted(REAL_LOGS))
def test_real_log_counts(radish: Path, name: str) -> None:
    path = radish / name
    want = REAL_LOGS[name]
    assert is_carmen(path)
    stats = CarmenStats()
    scans = poses = 0
    beams: set[int] = set()
    finite_max = 0.0
    for message in iter_carmen(path, stats=stats):
        if isinstance(message, LaserScan):
            scans += 1
            beams.add(len(message.ranges))
            assert not np.isnan(message.ranges).any()
            finite = message.ranges[np.isfinite(message.ranges)]
            finite_max = max(finite_max, float(finite.max(initial=0.0)))
        else:
            assert isinstance(message, Pose2D)
            poses += 1
    assert stats.counts.get("FLASER", 0) == scans == want["FLASER"]
    assert stats.counts.get("ODOM", 0) == want["ODOM"]
    assert poses == want["FLASER"] + want["ODOM"]
    assert beams == {want["beams"]}
    assert finite_max < 81.0
    assert stats.first_stamp is not None and stats.last_stamp > stats.first_stamp


def test_intel_speed_and_reorder(radish: Path) -> None:
    """The Intel log streams in a few seconds; its stamps step back by < 0.9 s, so a 1 s window reorders them."""
    path = radish / "intel.clf.bz2"
    stats = CarmenStats()
    start = time.perf_counter()
    stamps = np.array([m.stamp for m in iter_carmen(path, stats=stats)])
    elapsed = time.perf_counter() - start
    assert elapsed < 20.0, f"{stats.lines / elapsed:.0f} lines/s is far too slow"
    steps_back = -np.diff(stamps)
    assert 0.0 < steps_back.max() < 0.9
    ordered = np.array([m.stamp for m in reorder_by_stamp(iter_carmen(path), window_s=1.0, source=str(path))])
    assert len(ordered) == len(stamps)
    assert (np.diff(ordered) >= 0).all()
