"""Synthetic sensor streams for tests: a robot driving down a straight corridor."""

from __future__ import annotations

import numpy as np

from opere_rl.messages import CameraFrame, Decision, Detection, Detections, LaserScan, Pose2D

HALF_WIDTH = 1.0  # the corridor's walls are at y = ±1 m


def corridor_ranges(x: float, y: float, yaw: float, beams: int = 181, range_max: float = 20.0) -> np.ndarray:
    """Exact ranges to the walls y = ±HALF_WIDTH over -90°..+90°; +inf where nothing is within range_max."""
    angles = yaw + np.linspace(-np.pi / 2, np.pi / 2, beams)
    sin = np.sin(angles)
    with np.errstate(divide="ignore"):
        distance = np.where(sin > 0, (HALF_WIDTH - y) / sin, np.where(sin < 0, (-HALF_WIDTH - y) / sin, np.inf))
    return np.where(distance <= range_max, distance, np.inf).astype(np.float32)


def corridor_stream(
    duration_s: float,
    *,
    hz: float = 10.0,
    speed: float = 0.5,
    silent: tuple[float, float] | None = None,
    camera: bool = False,
    decisions_hz: float | None = None,
    detections: dict[float, tuple[int, ...]] | None = None,
    t0: float = 100.0,
):
    """Poses then scans (then camera frames) at ``hz``; the scan stream is
    silent during ``silent`` (start, end) seconds after t0; decisions at
    ``decisions_hz`` with a 3-candidate choice; detections at given times."""
    period = 1.0 / hz
    decision_period = None if decisions_hz is None else 1.0 / decisions_hz
    next_decision = 0.0
    messages = []
    for i in range(int(round(duration_s * hz)) + 1):
        t = i * period
        stamp = t0 + t
        x, y, yaw = speed * t, 0.0, 0.0
        messages.append(Pose2D(stamp, x, y, yaw))
        if silent is None or not (silent[0] <= t < silent[1]):
            ranges = corridor_ranges(x, y, yaw)
            messages.append(LaserScan(stamp, -np.pi / 2, np.pi / 180, 0.05, 20.0, ranges))
        if camera:
            image = np.full((48, 64, 3), i % 256, dtype=np.uint8)
            messages.append(CameraFrame(stamp, image))
        if detections and round(t, 6) in detections:
            messages.append(Detections(stamp, tuple(Detection(k) for k in detections[round(t, 6)])))
        if decision_period is not None and t + 1e-9 >= next_decision:
            probs = np.array([0.5, 0.3, 0.2], dtype=np.float32)
            candidates = np.arange(18, dtype=np.float32).reshape(3, 6) + i
            messages.append(Decision(stamp, candidates, np.array([True, True, True]), i % 3, probs))
            next_decision += decision_period
    return messages
