"""Planning with a learned value: score each candidate viewpoint by the value of the state it leads to,
and go to the best one without dithering (hysteresis, a planning period).

A *scorer* maps the current observation (and, where it needs them, the states the candidates lead to,
:func:`~opere_rl.envs.lookahead.env_candidate_states`) to one score per candidate. For a finite-horizon
value (one that reads ``time_left``) the score of candidate k is

    V(ŝ_k, τ − d_k) + b(τ) − b(τ − d_k),

the value on arrival, d_k = ceil(distance_k / stride) decision steps later, plus the return the time
baseline b expects on the way there (:class:`~opere_rl.modules.TimeBaseline`): without that term every
far candidate would look worse only because less time is left once there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.lookahead import env_candidate_states
from opere_rl.modules import MinEnsembleValue, eval_mode, time_baseline_of
from opere_rl.training import module_device

#: Index of the ``current_goal`` feature (1 for the candidate that continues the goal being pursued).
CURRENT_GOAL = keys.CANDIDATE_FEATURES.index("current_goal")
_DISTANCE = keys.CANDIDATE_FEATURES.index("distance")


@dataclass(frozen=True)
class Scorer:
    """A method's scores float [K] of the current state's candidates: ``score(observation, lookahead)``,
    ``lookahead`` the states the candidates lead to (:func:`env_candidate_states`) where ``needs_lookahead``, else None."""

    score: Callable[[dict, dict | None], np.ndarray]
    needs_lookahead: bool


def travel_steps(candidates: np.ndarray, stride_m: float) -> torch.Tensor:
    """float32 [K]: the decision steps to reach each candidate of ``candidates`` [K, F], ``ceil(distance / stride_m)``."""
    if not stride_m > 0:
        raise ValueError(f"stride_m must be positive, got {stride_m}")
    distance = torch.as_tensor(np.asarray(candidates))[:, _DISTANCE]
    return torch.ceil(distance / stride_m).to(torch.float32)


def with_mission_time(observation: dict, time_left: float) -> dict:
    """``observation`` with ``time_left`` (float32 [1], decision steps left in the mission) added."""
    return {**observation, keys.TIME_LEFT: np.array([time_left], dtype=np.float32)}


def value_scorer(value: MinEnsembleValue, stride_m: float) -> Scorer:
    """Scores of the states ŝ_k the candidates lead to, by ``value`` (module docstring).

    Reads the value's image keys from the lookahead states. A value that reads ``time_left`` needs it in
    the observation (τ, :func:`with_mission_time`); arrival times are clamped at 0 (V = 0 there).
    """
    reads_time = keys.TIME_LEFT in value.in_keys
    image_keys = [k for k in value.in_keys if k != keys.TIME_LEFT]
    baseline = time_baseline_of(value) if reads_time else None
    device = module_device(value)

    def score(observation: dict, lookahead: dict | None) -> np.ndarray:
        if lookahead is None:
            raise ValueError("a value scorer needs the candidates' lookahead states")
        batch = TensorDict({k: torch.from_numpy(lookahead[k]) for k in image_keys}, batch_size=[len(lookahead[image_keys[0]])])
        with torch.inference_mode(), eval_mode(value):
            if not reads_time:
                return value(batch.to(device)).get(keys.STATE_VALUE)[:, 0].cpu().numpy()
            if keys.TIME_LEFT not in observation:
                raise KeyError(f"the value reads {keys.TIME_LEFT!r} but the observation has none (with_mission_time adds it)")
            now = torch.as_tensor(np.asarray(observation[keys.TIME_LEFT], dtype=np.float32).reshape(1))
            arrival = (now - travel_steps(observation[keys.CANDIDATES], stride_m)).clamp(min=0)[:, None]
            batch.set(keys.TIME_LEFT, arrival)
            scores = value(batch.to(device)).get(keys.STATE_VALUE)
            if baseline is not None:
                scores = scores + baseline(now[:, None].to(device)) - baseline(arrival.to(device))
            return scores[:, 0].cpu().numpy()

    return Scorer(score, needs_lookahead=True)


def best_valid(scores: np.ndarray, mask: np.ndarray) -> int:
    """The valid candidate with the highest score (the first among ties)."""
    if not np.any(mask):
        raise ValueError("no valid candidate to choose from")
    return int(np.argmax(np.where(mask, scores, -np.inf)))


def current_goal(observation: dict) -> int | None:
    """The valid candidate that continues the goal being pursued (feature ``current_goal``), or None."""
    current = np.flatnonzero(observation[keys.CANDIDATE_MASK] & (observation[keys.CANDIDATES][:, CURRENT_GOAL] > 0.5))
    return int(current[0]) if current.size else None


def keep_or_switch(scores: np.ndarray, observation: dict, margin: float) -> int:
    """Hysteresis: the candidate that continues the current goal (feature ``current_goal``) unless the best
    valid one beats its score by more than ``margin``; the best valid one where no goal is being pursued."""
    best = best_valid(scores, observation[keys.CANDIDATE_MASK])
    current = current_goal(observation)
    if current is not None and scores[best] - scores[current] <= margin:
        return current
    return best


class ValueGuidedPlanner:
    """Goes to the best-scored valid candidate of an :class:`ExplorationEnv`'s observation, keeping the
    current goal unless another scores more than ``hysteresis`` higher (``None``: no hysteresis), and
    reconsidering a goal it pursues only every ``replan_every`` cycles (a frontier explorer's planning
    period): a goal reached or given up is replaced at once, but a scorer whose scores jump from cycle to
    cycle cannot turn the robot on each. The env never offers a blacklisted viewpoint (its goal guards),
    so neither does the planner. One planner per mission (or :meth:`reset` between missions).

    Examples:
        planner = ValueGuidedPlanner(value_scorer(value, stride_m=env.speed_mps * env.step_dt_s), hysteresis=0.1, replan_every=4)
        action = planner(env, with_mission_time(observation, time_left))
    """

    def __init__(self, scorer: Scorer, hysteresis: float | None = None, replan_every: int = 1):
        if hysteresis is not None and hysteresis < 0:
            raise ValueError(f"hysteresis must be non-negative, got {hysteresis}")
        if not isinstance(replan_every, int) or replan_every < 1:
            raise ValueError(f"replan_every must be a positive integer, got {replan_every!r}")
        self.scorer = scorer
        self.hysteresis = hysteresis
        self.replan_every = replan_every
        self.since_planned = 0

    def reset(self) -> None:
        """Forget the planning period's count (a new mission)."""
        self.since_planned = 0

    def __call__(self, env: ExplorationEnv, observation: dict) -> int:
        current = current_goal(observation)
        self.since_planned += 1
        if current is not None and self.since_planned < self.replan_every:
            return current
        self.since_planned = 0
        lookahead = env_candidate_states(env, observation) if self.scorer.needs_lookahead else None
        scores = self.scorer.score(observation, lookahead)
        if self.hysteresis is None:
            return best_valid(scores, observation[keys.CANDIDATE_MASK])
        return keep_or_switch(scores, observation, self.hysteresis)
