"""A frontier explorer's goal guards (as ROS's ``explore_lite`` keeps them), for one episode.

The planner picks a candidate viewpoint every cycle; :class:`GoalGuard` watches
what comes of it and rules out what cannot pay:

- a viewpoint the robot has *been at* (within :data:`VISITED_RADIUS_M` of a
  pose it ended a cycle at) is not offered: its sensors fired there, so a
  frontier still at it is one that standing there cannot clear;
- a goal is blacklisted once it has been pursued for
  :data:`PROGRESS_TIMEOUT_STEPS` cycles in which the robot neither got nearer
  to it along its plan nor saw a new cell (counted since the goal was chosen
  or the map last grew), and so is one reached, or one the planner can take
  the robot no nearer to;
- candidates within :data:`BLACKLIST_RADIUS_M` of a blacklisted goal are never
  offered again this episode;
- the candidate that continues the goal being pursued is always offered
  (first) and flagged (``current_goal`` feature), so that a policy can keep
  its goal until it is reached or given up instead of dithering between two;
- a *stall* is counted when the robot stays within :data:`STALL_RADIUS_M` for
  :data:`STALL_STEPS` cycles without its LiDAR seeing a new cell (the goal then
  pursued is blacklisted too), and so are goal switches (a new goal while the
  current one is still offered).

Positions are world-frame metres; the guard never looks at the true world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from opere_rl.keys import CANDIDATE_FEATURES

#: A goal counts as reached when a cycle ends within this (metres) of it.
ARRIVAL_RADIUS_M = 0.5
#: Viewpoints within this (metres) of a pose the robot ended a cycle at are not offered.
VISITED_RADIUS_M = 0.75
#: Candidates within this (metres) of a blacklisted goal are not offered. A frontier the planner cannot
#: reach comes as a row of pieces (at most 40 cells each); at 1 m the robot tried them one by one
#: (nearest-frontier on the largest KTH plan: 160 goals given up, 0.81 coverage at its budget); at 2 m that
#: mission ends at 0.98 with 1 stall, at 3 m at 0.88 (reachable frontiers near the unreachable ones lost).
BLACKLIST_RADIUS_M = 2.0
#: Cycles a goal may be pursued without getting nearer or seeing a new cell before it is blacklisted.
PROGRESS_TIMEOUT_STEPS = 10
#: Getting nearer means the path left shrank by more than this (metres) since the last cycle.
PROGRESS_EPS_M = 0.05
#: A chosen viewpoint within this (metres) of a tracked goal continues it.
GOAL_MATCH_RADIUS_M = 1.5
#: A stall: this many cycles within :data:`STALL_RADIUS_M` and no new LiDAR cell.
STALL_STEPS = 10
STALL_RADIUS_M = 0.75

_CURRENT_GOAL = CANDIDATE_FEATURES.index("current_goal")

#: Why a goal is blacklisted: the robot arrived within :data:`ARRIVAL_RADIUS_M`; the planner could take
#: it no nearer (its path ends short and the robot is at that end); the progress timeout ran out; a stall.
GIVE_UP_REASONS = ("reached", "cannot_get_nearer", "no_progress", "stalled")


@dataclass
class GoalRecord:
    """The goal being pursued: where it is now, the path left to it after the last cycle, and
    the cycles without progress or map gain since it was chosen or the map last grew."""

    xy: np.ndarray
    path_m: float = np.inf
    stale: int = 0


@dataclass
class GoalGuard:
    """The guards' state for one episode (plain data: it deep-copies with an env snapshot).

    Attributes:
        blacklist: float [B, 2] world (x, y) of the blacklisted goals, in the order blacklisted.
        visited: float [V, 2] the poses the robot ended its cycles at.
        goal: the record of the goal being pursued, or None.
        stalls, switches: counts so far this episode.
        given_up: how many goals were blacklisted for each reason (:data:`GIVE_UP_REASONS`) this episode;
            ``timeouts`` is its ``"no_progress"`` count.
    """

    blacklist: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    visited: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    goal: GoalRecord | None = None
    stalls: int = 0
    switches: int = 0
    recent: list[tuple[float, float, int]] = field(default_factory=list)  # (x, y, LiDAR cells) of the last cycles
    given_up: dict[str, int] = field(default_factory=lambda: dict.fromkeys(GIVE_UP_REASONS, 0))

    @property
    def timeouts(self) -> int:
        """Goals blacklisted by the progress timeout this episode."""
        return self.given_up["no_progress"]

    def choose(self, goal_xy: np.ndarray, offered: np.ndarray) -> None:
        """The planner chose ``goal_xy`` [2] among the ``offered`` valid candidates [K', 2] (world frame)."""
        goal_xy = np.asarray(goal_xy, dtype=np.float64)
        if self.goal is not None and _distance(self.goal.xy, goal_xy) < GOAL_MATCH_RADIUS_M:
            self.goal.xy = goal_xy  # the same goal; its viewpoint may have moved a little with the map
            return
        if self.goal is not None and len(offered) and np.hypot(*(offered - self.goal.xy).T).min() < GOAL_MATCH_RADIUS_M:
            self.switches += 1
        self.goal = GoalRecord(goal_xy)

    def moved(self, position: np.ndarray, remaining_m: float, lidar_cells: int, *, cannot_get_nearer: bool) -> None:
        """After a cycle: the robot is at ``position`` [2] with ``remaining_m`` of path to its goal
        (path length plus the gap to the goal where the path stops short) and ``lidar_cells`` cells seen."""
        position = np.asarray(position, dtype=np.float64)
        self.visited = np.vstack([self.visited, position[None]])
        gained = bool(self.recent) and lidar_cells > self.recent[-1][2]
        self._watch_for_stall(position, lidar_cells)
        goal = self.goal
        if goal is None:
            return
        reached = _distance(position, goal.xy) <= ARRIVAL_RADIUS_M
        if reached or cannot_get_nearer:
            self._give_up("reached" if reached else "cannot_get_nearer")
            return
        nearer, goal.path_m = remaining_m < goal.path_m - PROGRESS_EPS_M, remaining_m
        if gained:
            goal.stale = 0
            return
        if nearer:
            return
        goal.stale += 1
        if goal.stale >= PROGRESS_TIMEOUT_STEPS:
            self._give_up("no_progress")

    def keeps(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """bool [n]: which viewpoints (world x [n], y [n]) may be offered: none near a blacklisted goal or a visited pose."""
        points = np.stack([np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)], axis=1)
        return _farther_than(points, self.blacklist, BLACKLIST_RADIUS_M) & _farther_than(points, self.visited, VISITED_RADIUS_M)

    def continues_goal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """bool [n]: which viewpoints (world x [n], y [n]) lie within :data:`GOAL_MATCH_RADIUS_M` of the current goal."""
        if self.goal is None:
            return np.zeros(len(x), dtype=bool)
        return np.hypot(np.asarray(x) - self.goal.xy[0], np.asarray(y) - self.goal.xy[1]) < GOAL_MATCH_RADIUS_M

    def flag_current(self, candidates: np.ndarray, candidates_xy: np.ndarray, mask: np.ndarray) -> None:
        """Set the ``current_goal`` feature of ``candidates`` [K, F] in place: 1 on the valid candidate
        nearest the current goal if within :data:`GOAL_MATCH_RADIUS_M`, 0 elsewhere."""
        candidates[:, _CURRENT_GOAL] = 0.0
        if self.goal is None or not mask.any():
            return
        distance = np.where(mask, np.hypot(*(candidates_xy - self.goal.xy).T), np.inf)
        nearest = int(np.argmin(distance))
        if distance[nearest] < GOAL_MATCH_RADIUS_M:
            candidates[nearest, _CURRENT_GOAL] = 1.0

    def _give_up(self, reason: str) -> None:
        self.given_up[reason] += 1
        self.blacklist = np.vstack([self.blacklist, self.goal.xy[None]])
        self.goal = None

    def _watch_for_stall(self, position: np.ndarray, lidar_cells: int) -> None:
        self.recent.append((float(position[0]), float(position[1]), int(lidar_cells)))
        if len(self.recent) <= STALL_STEPS:
            return
        self.recent.pop(0)
        xy = np.array([(x, y) for x, y, _ in self.recent])
        still = np.hypot(*(xy - xy.mean(axis=0)).T).max() <= STALL_RADIUS_M
        if still and self.recent[-1][2] == self.recent[0][2]:
            self.stalls += 1
            self.recent.clear()  # one stall per window of cycles
            if self.goal is not None:
                self._give_up("stalled")


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(*(np.asarray(a) - np.asarray(b))))


def _farther_than(points: np.ndarray, others: np.ndarray, radius_m: float) -> np.ndarray:
    """bool [n]: whether each of ``points`` [n, 2] lies farther than ``radius_m`` from all ``others`` [m, 2]."""
    if len(others) == 0 or len(points) == 0:
        return np.ones(len(points), dtype=bool)
    near = others[(others[:, 0] >= points[:, 0].min() - radius_m) & (others[:, 0] <= points[:, 0].max() + radius_m)]
    if len(near) == 0:
        return np.ones(len(points), dtype=bool)
    squared = ((points[:, None, :] - near[None, :, :]) ** 2).sum(axis=-1)
    return squared.min(axis=1) > radius_m**2
