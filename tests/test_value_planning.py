"""Planning with a learned value (opere_rl.envs.value_planning): the finite-horizon score V(ŝ_k, τ − d_k)
+ b(τ) − b(τ − d_k) of the default MobileNetV3 ensemble on a simulator's real lookahead states, against
the value evaluated candidate by candidate and the travel times and baseline by hand; hysteresis; and a
value-guided mission run to its end without a stall."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from opere_rl import keys
from opere_rl.envs import ExplorationEnv
from opere_rl.envs.lookahead import env_candidate_states
from opere_rl.envs.value_planning import (
    CURRENT_GOAL, Scorer, ValueGuidedPlanner, best_valid, keep_or_switch, travel_steps, value_scorer, with_mission_time,
)
from opere_rl.modules import FiniteHorizonValueNet, MinEnsembleValue, fit_time_baselines

HORIZON = 40
DISTANCE = keys.CANDIDATE_FEATURES.index("distance")


def finite_horizon_value(horizon: int = HORIZON) -> MinEnsembleValue:
    """The default two-member ensemble, b(τ) = 0.5 τ, residual output layers made non-zero (as after training)."""
    torch.manual_seed(0)
    value = MinEnsembleValue(lambda: FiniteHorizonValueNet(horizon, hidden=32), num_members=2,
                             in_keys=(keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT))
    tau = torch.arange(1, horizon + 1, dtype=torch.float32).repeat(2)
    fit_time_baselines(value, tau, 0.5 * tau + torch.tensor([1.0, -1.0]).repeat_interleave(horizon))
    with torch.no_grad():
        for member in value.members:
            torch.nn.init.normal_(member.residual.head[-1].weight, std=0.5)
    return value.eval()


def observation_with_choices(env: ExplorationEnv, seed: int, min_valid: int = 2) -> dict:
    """A real observation with at least ``min_valid`` valid candidates (the nearest-frontier drive until one)."""
    observation, _ = env.reset(seed=seed)
    for t in range(env.max_steps):
        if observation[keys.CANDIDATE_MASK].sum() >= min_valid:
            return with_mission_time(observation, env.max_steps - t)
        observation, *_ = env.step(int(np.argmin(np.where(observation[keys.CANDIDATE_MASK], observation[keys.CANDIDATES][:, DISTANCE], np.inf))))
    pytest.fail("no observation with two valid candidates")


def test_travel_steps_round_distance_over_stride_up() -> None:
    candidates = np.zeros((3, len(keys.CANDIDATE_FEATURES)), dtype=np.float32)
    candidates[:, DISTANCE] = [0.0, 1.0, 1.01]
    assert travel_steps(candidates, 0.5).tolist() == [0.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="stride_m"):
        travel_steps(candidates, 0.0)


def test_finite_horizon_score_is_the_value_on_arrival_plus_the_baseline_on_the_way() -> None:
    env = ExplorationEnv("corridor", max_steps=HORIZON, camera_size=32, map_size=32)
    value = finite_horizon_value()
    stride = env.speed_mps * env.step_dt_s
    observation = observation_with_choices(env, seed=3)
    lookahead = env_candidate_states(env, observation)
    got = value_scorer(value, stride).score(observation, lookahead)

    tau = float(observation[keys.TIME_LEFT][0])
    expected = []
    for k, distance in enumerate(observation[keys.CANDIDATES][:, DISTANCE]):
        arrival = max(tau - math.ceil(distance / stride), 0.0)
        state = TensorDict({keys.PIXELS: torch.from_numpy(lookahead[keys.PIXELS][k : k + 1]),
                            keys.MAP_IMAGE: torch.from_numpy(lookahead[keys.MAP_IMAGE][k : k + 1]),
                            keys.TIME_LEFT: torch.tensor([[arrival]])}, batch_size=[1])
        with torch.no_grad():
            on_arrival = float(value(state)[keys.STATE_VALUE])
        expected.append(on_arrival + 0.5 * tau - 0.5 * arrival)  # b(τ) = 0.5 τ
    assert got.shape == (observation[keys.CANDIDATES].shape[0],)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert np.ptp(got[observation[keys.CANDIDATE_MASK]]) > 1e-3  # the images make the candidates differ

    with pytest.raises(KeyError, match="time_left"):
        value_scorer(value, stride).score({k: v for k, v in observation.items() if k != keys.TIME_LEFT}, lookahead)


def test_hysteresis_keeps_the_current_goal_unless_another_beats_it_by_the_margin() -> None:
    candidates = np.zeros((3, len(keys.CANDIDATE_FEATURES)), dtype=np.float32)
    candidates[0, CURRENT_GOAL] = 1.0
    observation = {keys.CANDIDATES: candidates, keys.CANDIDATE_MASK: np.array([True, True, False])}
    scores = np.array([1.0, 1.25, 9.0])  # candidate 2 is the highest but invalid
    assert best_valid(scores, observation[keys.CANDIDATE_MASK]) == 1
    assert keep_or_switch(scores, observation, margin=0.3) == 0  # 1.25 − 1.0 ≤ 0.3: keep
    assert keep_or_switch(scores, observation, margin=0.2) == 1  # beats it by more: switch
    candidates[0, CURRENT_GOAL] = 0.0  # no goal pursued: the best valid one
    assert keep_or_switch(scores, observation, margin=0.3) == 1
    with pytest.raises(ValueError, match="no valid candidate"):
        best_valid(scores, np.zeros(3, dtype=bool))


def test_a_value_guided_mission_runs_to_its_end_without_a_stall() -> None:
    """The default ensemble drives a whole 120-step mission: the planner only ever picks valid candidates,
    the env reports no stall and the robot explores."""
    env = ExplorationEnv("cave", max_steps=120, camera_size=32, map_size=32)  # the recipe's image size
    planner = ValueGuidedPlanner(value_scorer(finite_horizon_value(120), env.speed_mps * env.step_dt_s), hysteresis=0.1)
    observation, info = env.reset(seed=5)
    start = info["lidar_coverage"]
    for t in range(env.max_steps):
        observation = with_mission_time(observation, env.max_steps - t)
        action = planner(env, observation)
        assert observation[keys.CANDIDATE_MASK][action]
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert truncated or terminated
    assert info["stalls"] == 0 and info["lidar_coverage"] > start


def noise_scorer(seed: int) -> tuple[Scorer, list[int]]:
    """Scores drawn afresh on every call (a value that is noise): the worst case for dithering; with the list of calls."""
    rng, calls = np.random.default_rng(seed), []

    def score(observation: dict, lookahead: dict | None) -> np.ndarray:
        calls.append(1)
        return rng.normal(size=len(observation[keys.CANDIDATE_MASK]))

    return Scorer(score, needs_lookahead=False), calls


def noisy_mission(replan_every: int, steps: int = 200) -> tuple[dict, list[tuple[bool, int]]]:
    """A whole mission in cave behind the noise scorer; the final info and, per cycle, whether a goal
    was being pursued (a ``current_goal`` candidate offered) and the scorer's calls so far."""
    env = ExplorationEnv("cave", max_steps=steps, camera_size=32, map_size=32)
    scorer, calls = noise_scorer(3)
    planner = ValueGuidedPlanner(scorer, hysteresis=0.0, replan_every=replan_every)
    observation, info = env.reset(seed=4)
    cycles = []
    for _ in range(steps):
        pursuing = bool(np.any(observation[keys.CANDIDATE_MASK] & (observation[keys.CANDIDATES][:, CURRENT_GOAL] > 0.5)))
        action = planner(env, observation)
        cycles.append((pursuing, len(calls)))
        assert observation[keys.CANDIDATE_MASK][action]
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info, cycles


def test_a_planning_period_keeps_a_noise_scorer_from_turning_the_robot_every_cycle() -> None:
    """Behind scores that are pure noise, replanning every cycle switches goal on most cycles; with a
    planning period of 4 the scorer is consulted only every 4th cycle of a pursued goal (or when no goal
    is pursued), the goal switches stay under a quarter of the cycles, the 200-step mission has no stall
    and it covers more than the planner that turned every cycle."""
    every_cycle, _ = noisy_mission(replan_every=1)
    info, cycles = noisy_mission(replan_every=4)
    assert every_cycle["goal_switches"] > 200 // 4  # the case is hard: noise alone switches this often
    last_call = 0
    for t, (pursuing, calls) in enumerate(cycles):
        called = calls > (cycles[t - 1][1] if t else 0)
        if called:
            assert not pursuing or t - last_call >= 4, f"scored at cycle {t}, {t - last_call} after the last, while pursuing a goal"
            last_call = t
        else:
            assert pursuing, f"cycle {t}: no goal pursued, yet the scorer was not consulted"
    assert info["goal_switches"] <= len(cycles) // 4
    assert info["stalls"] == 0
    assert info["lidar_coverage"] > every_cycle["lidar_coverage"]  # measured 0.27 against 0.23: less ground lost to turning


def test_a_planning_period_must_be_a_positive_integer() -> None:
    scorer, _ = noise_scorer(0)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="replan_every"):
            ValueGuidedPlanner(scorer, replan_every=bad)
