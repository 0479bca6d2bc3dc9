"""Closed-loop missions: a planner flies a whole mission by a scorer's candidate scores (the paper's Table 3),
optionally adapting a value online on every real transition, and the coverage it reaches.

Examples:
    >>> time_to_coverage([0.0, 0.3, 0.75, 0.9], 0.7, step_s=0.5)
    1.0
    >>> time_to_coverage([0.0, 0.3, 0.5], 0.7, step_s=0.5)  # never reached: censored at the mission's 1 s
    1.0
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.value_planning import Scorer, ValueGuidedPlanner, with_mission_time
from opere_rl.metrics import path_reversals, path_revisits
from opere_rl.online import OnlineTDAdapter

#: What an online transition carries of each observation (those of them an observation has).
TRANSITION_KEYS = (keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT)


def online_transition(observation: dict, next_observation: dict, reward: float, terminated: bool,
                      truncated: bool) -> TensorDict:
    """One real transition [1] for the online TD update: the images (and ``time_left`` where the observations
    carry it) at s and, under ``"next"``, at s', with ``reward`` [1, 1] and the ``done`` / ``terminated`` /
    ``truncated`` flags [1, 1]."""
    inputs = [k for k in TRANSITION_KEYS if k in observation]
    td = TensorDict({k: torch.as_tensor(observation[k])[None] for k in inputs}, batch_size=[1])
    td[keys.NEXT] = TensorDict({
        **{k: torch.as_tensor(next_observation[k])[None] for k in inputs},
        keys.REWARD: torch.tensor([[reward]], dtype=torch.float32),
        keys.DONE: torch.tensor([[terminated or truncated]]),
        keys.TERMINATED: torch.tensor([[terminated]]),
        keys.TRUNCATED: torch.tensor([[truncated]]),
    }, batch_size=[1])
    return td


def time_to_coverage(series: list[float], level: float, step_s: float) -> float:
    """Seconds until a coverage curve ``series`` [T+1] (one value a step of ``step_s``) first reaches ``level``;
    the mission's whole duration T · ``step_s`` where it never does (censored at the budget)."""
    reached = np.flatnonzero(np.asarray(series) >= level)
    return float((reached[0] if reached.size else len(series) - 1) * step_s)


def closed_loop_mission(env: ExplorationEnv, scorer: Scorer, *, seed: int, adapter: OnlineTDAdapter | None = None,
                        hysteresis: float | None = None, replan_every: int = 1, desc: str = "",
                        progress: bool = False) -> dict[str, Any]:
    """One mission of ``env.max_steps`` steps from ``env.reset(seed=seed)`` where the planner goes to the
    best-scored candidate (with ``hysteresis``, it keeps its current goal unless another scores that much higher;
    it reconsiders a goal it pursues every ``replan_every`` cycles:
    :class:`~opere_rl.envs.value_planning.ValueGuidedPlanner`). Observations carry the mission's ``time_left``.

    With ``adapter``, its module adapts online on every real transition (TD(0), :func:`online_transition`) and
    is the one that scores. Returns the camera and LiDAR coverage fractions after each step (``camera``,
    ``lidar``: [max_steps + 1], held at their last values once exploration ends early), the areas under those
    curves (``camera_auc``, ``lidar_auc``: fraction × seconds, trapezoids over the mission), the seconds to 70 %
    LiDAR coverage (``lidar_time_to_70``, censored at the mission's duration: :func:`time_to_coverage`), the
    env's goal-guard counts at the end (``stalls``, ``goal_switches``), and the path's ``reversals`` and
    ``revisits`` (:func:`~opere_rl.metrics.path_reversals`, :func:`~opere_rl.metrics.path_revisits`).
    """
    observation, info = env.reset(seed=seed)
    observation = with_mission_time(observation, env.max_steps)
    coverage = {"camera": [info["camera_coverage"]], "lidar": [info["lidar_coverage"]]}
    path = [observation[keys.POSE][:2].copy()]
    if adapter is not None:
        adapter.reset()
    planner = ValueGuidedPlanner(scorer, hysteresis, replan_every)
    for t in tqdm(range(env.max_steps), desc=desc, unit="step", disable=not progress, leave=False):
        action = planner(env, observation)
        next_observation, reward, terminated, truncated, info = env.step(action)
        next_observation = with_mission_time(next_observation, env.max_steps - t - 1)
        coverage["camera"].append(info["camera_coverage"])
        coverage["lidar"].append(info["lidar_coverage"])
        path.append(next_observation[keys.POSE][:2].copy())
        if adapter is not None:
            adapter.step(online_transition(observation, next_observation, reward, terminated, truncated))
        if terminated or truncated:
            break
        observation = next_observation
    for series in coverage.values():
        series.extend([series[-1]] * (env.max_steps + 1 - len(series)))
    return {
        **coverage,
        **{f"{sensor}_auc": float(np.trapezoid(coverage[sensor], dx=env.step_dt_s)) for sensor in ("camera", "lidar")},
        "lidar_time_to_70": time_to_coverage(coverage["lidar"], 0.7, env.step_dt_s),
        "stalls": int(info["stalls"]), "goal_switches": int(info["goal_switches"]),
        "reversals": path_reversals(path), "revisits": path_revisits(path),
    }
