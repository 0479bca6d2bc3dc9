"""Sensor stream → TensorDict trajectories at the decision rate.

:class:`TrajectoryBuilder` folds a time-ordered sensor stream into the mapping
core and cuts it into decision steps:

- with a decision channel, one step per :class:`~opere_rl.messages.Decision`
  (the planner's own clock; its candidates and chosen index become the step's
  ``candidates``, ``candidate_mask``, ``action``, ``action_log_prob`` and
  ``action_probs``); the last decision of an episode gives its final state;
- without one, one step every 1/``rate_hz`` seconds, starting once every
  required stream has spoken. Each step sees the latest message of each stream
  at or before its tick.

Required streams are the scan, the pose and (where present) the camera. A
required stream silent for longer than ``max_gap_s`` is a gap, handled by
``on_gap``: ``"split"`` ends the episode at the last step before the gap and
starts a new one (with a fresh map) once every stream speaks again; ``"hold"``
keeps the last message; ``"error"`` raises :class:`~opere_rl.errors.OpereError`.
An episode's last step has ``("next", "done")``; it is ``terminated`` where the
log ends and ``truncated`` where a gap cut it.

``episode_steps`` cuts a long run into episodes of that many steps: each cut
ends the episode (``terminated``, as at the log's end: the run's budget is
spent, so its Monte-Carlo returns stop there and TD(0) does not bootstrap past
it) and the next one starts at the following tick with a fresh map. With
``stamps`` each step also holds its log time, ``stamp`` float64 [] (s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

import numpy as np
import torch
from tensordict import TensorDict

from opere_rl import keys
from opere_rl.errors import OpereError
from opere_rl.messages import Decision, SensorMessage
from opere_rl.io.images import square_image
from opere_rl.io.sensor_state import SensorState
from opere_rl.io.stream import reorder_by_stamp
from opere_rl.io.trajectory_options import Gap, GapPolicy, ReadReport, TrajectoryOptions, trajectory_options
from opere_rl.rewards import RewardWeights, coverage_reward

#: This module's own names and, kept importable from here, those of the modules it was split into.
__all__ = [
    "Gap",
    "GapPolicy",
    "ReadReport",
    "SensorState",
    "Tick",
    "TrajectoryBuilder",
    "TrajectoryOptions",
    "build_episodes",
    "concatenate",
    "episode_tensordict",
    "square_image",
    "trajectory_options",
]


@dataclass
class Tick:
    """One decision step's observation (and the decision taken there, if logged), and its log time where kept."""

    observation: dict[str, np.ndarray]
    decision: Decision | None
    stamp: float | None = None


class TrajectoryBuilder:
    """Feeds a sensor stream message by message; yields whole episodes.

    Args:
        options: rates, gap policy, image size, reward and mapping options.
        source: the log's name, for errors and the report.
        camera: whether the stream carries a camera (then ``pixels`` is
            required at every step).
        decisions: whether the stream carries planner decisions (then steps
            follow them instead of the clock; a decision with ``end`` set is
            an episode's final state).
        first_episode: id of the first episode produced.
    """

    def __init__(
        self,
        options: TrajectoryOptions = TrajectoryOptions(),
        *,
        source: str = "<stream>",
        camera: bool = False,
        decisions: bool = False,
        first_episode: int = 0,
    ):
        self.options = options
        self.report = ReadReport(source)
        self._camera = camera
        self._decisions = decisions
        self._next_episode = first_episode
        self._required = ("scan", "pose") + (("camera",) if camera else ())
        self._sensors = SensorState(options)
        self._last = self._sensors.last
        self._next_tick: float | None = None
        self._in_gap = False
        self._ticks: list[Tick] = []

    # ---- feeding ------------------------------------------------------------
    def feed(self, message: SensorMessage) -> list[TensorDict]:
        """Process one message; returns the episodes it completed (often none)."""
        finished: list[TensorDict] = []
        if not self._decisions:
            finished += self._clock_until(message.stamp, inclusive=False)
        self.report.messages[type(message).__name__] += 1
        self._sensors.feed(message)
        if isinstance(message, Decision):
            finished += self._tick(message.stamp, message)
            if message.end is not None:
                finished += self._close_episode(truncated=message.end == "truncated")
        return finished

    def finish(self) -> list[TensorDict]:
        """End of the log: the open episode ends, terminated."""
        finished: list[TensorDict] = []
        if not self._decisions and self._last:
            finished += self._clock_until(max(self._last.values()), inclusive=True)
        finished += self._close_episode(truncated=False)
        self.report.scans_without_pose = self._sensors.scans_without_pose
        return finished

    # ---- internals ------------------------------------------------------------
    def _clock_until(self, stamp: float, *, inclusive: bool) -> list[TensorDict]:
        """Emit the clock's ticks before ``stamp`` (or at it, if inclusive)."""
        finished: list[TensorDict] = []
        if self._next_tick is None:
            if not self._ready(stamp):
                return finished
            self._next_tick = stamp if inclusive else max(self._last.values())
        period = 1.0 / self.options.rate_hz
        while self._next_tick < stamp or (inclusive and self._next_tick <= stamp):
            tick = self._next_tick
            finished += self._tick(tick, None)
            if self._next_tick is None:  # a gap reset the clock
                break
            self._next_tick = tick + period
        return finished

    def _ready(self, stamp: float) -> bool:
        """Every required stream has spoken recently enough."""
        return all(name in self._last and stamp - self._last[name] <= self.options.max_gap_s for name in self._required)

    def _tick(self, stamp: float, decision: Decision | None) -> list[TensorDict]:
        """One decision step at ``stamp``: gap handling, then the observation."""
        finished: list[TensorDict] = []
        silent = [
            name for name in self._required if name not in self._last or stamp - self._last[name] > self.options.max_gap_s
        ]
        if any(name not in self._last for name in silent):
            return finished  # a stream has not started yet: wait for it
        if silent and self.options.on_gap != "hold":
            if not self._in_gap:
                self._in_gap = True
                self.report.gaps.extend(Gap(name, self._last[name], stamp) for name in silent)
                if self.options.on_gap == "error":
                    raise OpereError(
                        f"{silent[0]} stream silent for {stamp - self._last[silent[0]]:.1f} s, more than "
                        f"max_gap_s={self.options.max_gap_s} (last message at t={self._last[silent[0]]:.3f} s)",
                        self.report.source,
                    )
                finished += self._close_episode(truncated=True)
            self._next_tick = None
            return finished
        self._in_gap = False
        if self._sensors.pose is None or (self._camera and self._sensors.frame is None):
            return finished
        observation = self._sensors.observation(camera=self._camera, decision=decision)
        self._ticks.append(Tick(observation, decision, stamp if self.options.stamps else None))
        if self.options.episode_steps is not None and len(self._ticks) > self.options.episode_steps:
            finished += self._close_episode(truncated=False)
        return finished

    def _close_episode(self, *, truncated: bool) -> list[TensorDict]:
        ticks = self._ticks
        self._ticks = []
        self._sensors.reset_map()
        if len(ticks) < 2:
            if ticks:
                self.report.dropped_episodes += 1
            return []
        episode = episode_tensordict(
            ticks, episode=self._next_episode, truncated=truncated, weights=self.options.reward_weights
        )
        self._next_episode += 1
        self.report.episodes += 1
        self.report.steps += episode.shape[0]
        return [episode]


def episode_tensordict(ticks: list[Tick], *, episode: int, truncated: bool, weights: RewardWeights) -> TensorDict:
    """Stack T+1 ticks into T transitions (flat [T], the key contract).

    Step t holds tick t's observation, the decision taken there (if logged),
    its ``stamp`` (where the ticks have one), and under ``"next"`` tick t+1's
    observation and R(t). The last step is done, and terminated or truncated.
    """
    obs_keys = list(ticks[0].observation)
    stacked = {key: torch.from_numpy(np.stack([tick.observation[key] for tick in ticks])) for key in obs_keys}
    steps = len(ticks) - 1
    current = {key: value[:-1] for key, value in stacked.items()}
    following = {key: value[1:] for key, value in stacked.items()}
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = True
    data = TensorDict(
        {
            **current,
            keys.EPISODE: torch.full((steps,), episode, dtype=torch.int64),
            keys.STEP: torch.arange(steps, dtype=torch.int64),
            keys.NEXT: {
                **following,
                keys.REWARD: coverage_reward(current[keys.COVERAGE], following[keys.COVERAGE], weights),
                keys.DONE: done,
                keys.TERMINATED: done & (not truncated),
                keys.TRUNCATED: done & truncated,
            },
        },
        batch_size=[steps],
    )
    if all(tick.stamp is not None for tick in ticks):
        data[keys.STAMP] = torch.tensor([tick.stamp for tick in ticks[:-1]], dtype=torch.float64)
    decisions = [tick.decision for tick in ticks[:-1]]
    if all(d is not None for d in decisions):
        data[keys.ACTION] = torch.tensor([d.action for d in decisions], dtype=torch.int64)
        data[keys.ACTION_LOG_PROB] = torch.tensor([d.action_log_prob for d in decisions], dtype=torch.float32)
        if all(d.probs.size for d in decisions):
            data[keys.BEHAVIOUR_ACTION_PROBS] = torch.from_numpy(np.stack([d.probs for d in decisions]).astype(np.float32))
    return data


def build_episodes(
    stream: Iterable[SensorMessage],
    options: TrajectoryOptions = TrajectoryOptions(),
    *,
    source: str = "<stream>",
    camera: bool = False,
    decisions: bool = False,
    first_episode: int = 0,
    report: ReadReport | None = None,
    on_message: Callable[[SensorMessage], None] | None = None,
) -> Iterator[TensorDict]:
    """Episodes of a sensor stream, one at a time (memory bounded by an episode).

    The stream is first put in time order through a window of
    ``options.reorder_window_s``. Pass ``report`` to collect what was met,
    ``on_message`` to follow progress (called for each message).
    """
    builder = TrajectoryBuilder(options, source=source, camera=camera, decisions=decisions, first_episode=first_episode)
    if report is not None:
        builder.report = report
        report.source = source
    for message in reorder_by_stamp(iter(stream), options.reorder_window_s, source):
        if on_message is not None:
            on_message(message)
        yield from builder.feed(message)
    yield from builder.finish()


def concatenate(episodes: Iterable[TensorDict], source: str) -> TensorDict:
    """One flat trajectory from episodes; OpereError if there are none."""
    episodes = list(episodes)
    if not episodes:
        raise OpereError("no episode of at least two decision steps could be read", source)
    return torch.cat(episodes)

