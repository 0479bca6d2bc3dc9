"""What reading a sensor stream is told and what it tells back.

:class:`TrajectoryOptions` (rates, gap policy, image size, reward and mapping
options; :func:`trajectory_options` builds one from flat keyword options) and
:class:`ReadReport` (what reading one log met, its :class:`Gap` s included), as
used by :mod:`opere_rl.io.trajectories`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Literal

from opere_rl.mapping.state import MappingOptions
from opere_rl.rewards import RewardWeights

GapPolicy = Literal["split", "hold", "error"]


@dataclass(frozen=True)
class TrajectoryOptions:
    """How a sensor stream becomes decision steps."""

    rate_hz: float = 2.0  # the paper's global-planner rate
    max_gap_s: float = 5.0
    on_gap: GapPolicy = "split"
    camera_size: int = 64  # pixels is uint8 [3, camera_size, camera_size]
    reward_weights: RewardWeights = field(default_factory=RewardWeights)
    mapping: MappingOptions = field(default_factory=MappingOptions)
    reorder_window_s: float = 1.0  # see opere_rl.io.stream.reorder_by_stamp
    cloud_beams: int = 720  # PointCloud2 → scan azimuth bins
    episode_steps: int | None = None  # cut episodes after this many steps (fresh map); None: no cut
    stamps: bool = False  # store each step's log time as ``stamp``

    def __post_init__(self) -> None:
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        if self.episode_steps is not None and self.episode_steps < 1:
            raise ValueError(f"episode_steps must be at least 1, got {self.episode_steps}")
        if self.on_gap not in ("split", "hold", "error"):
            raise ValueError(f"on_gap must be 'split', 'hold' or 'error', got {self.on_gap!r}")


@dataclass(frozen=True)
class Gap:
    """A required stream's silence longer than ``max_gap_s``: from its last
    message at ``start`` to the tick at ``end`` where it was noticed."""

    stream: str
    start: float
    end: float

    def __str__(self) -> str:
        return f"{self.stream} silent for {self.end - self.start:.1f} s (t={self.start:.3f}..{self.end:.3f})"


@dataclass
class ReadReport:
    """What reading one log met: messages per type, gaps, episodes and steps."""

    source: str
    messages: Counter = field(default_factory=Counter)
    gaps: list[Gap] = field(default_factory=list)
    episodes: int = 0
    steps: int = 0
    dropped_episodes: int = 0  # too short to hold a transition
    scans_without_pose: int = 0
    mcap_stats: object | None = None  # opere_rl.io.mcap.ReadStats of an MCAP log

    def summary(self) -> str:
        gaps = "; ".join(str(g) for g in self.gaps) or "none"
        text = (
            f"{self.source}: {self.episodes} episodes, {self.steps} steps from "
            f"{sum(self.messages.values())} messages; gaps: {gaps}"
        )
        stats = self.mcap_stats
        if stats is not None and stats.recovered:
            text += (
                f"; recovered the readable part: {stats.bytes_used} of {stats.bytes_total} bytes, "
                f"{sum(stats.messages.values())} messages, {stats.seconds:.1f} s of log ({stats.stop_reason})"
            )
        return text


def trajectory_options(**options) -> TrajectoryOptions:
    """:class:`TrajectoryOptions` from flat keyword options: its own fields, plus
    :class:`~opere_rl.mapping.state.MappingOptions` fields (``camera_fov_deg``,
    ``resolution``, ``map_size``, ...) which go to ``mapping``."""
    mapping_fields = set(MappingOptions.__dataclass_fields__)
    own_fields = set(TrajectoryOptions.__dataclass_fields__)
    unknown = set(options) - mapping_fields - own_fields
    if unknown:
        raise TypeError(f"unknown trajectory options: {', '.join(sorted(unknown))}")
    mapping = options.pop("mapping", MappingOptions())
    mapping = replace(mapping, **{k: options.pop(k) for k in list(options) if k in mapping_fields})
    return TrajectoryOptions(mapping=mapping, **options)
