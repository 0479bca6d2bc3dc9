"""Every shipped policy explores to the end: ≥ 90 % of the reachable free space of the four procedural
worlds and of the real KTH floor plans within the stated mission budgets (tests/coverage_missions.py),
and the robot never stands still for a stall's length (the guards move it on)."""

from __future__ import annotations

from pathlib import Path

import pytest

from opere_rl.envs.goals import STALL_STEPS
from tests.coverage_missions import POLICIES, all_missions, run_missions

pytestmark = pytest.mark.slow


def plan(outcome: dict) -> tuple[str, str]:
    mission = outcome["mission"]
    return Path(mission.world).parent.name or mission.world, mission.policy


@pytest.fixture(scope="module")
def procedural() -> list[dict]:
    return run_missions(all_missions(None))


@pytest.fixture(scope="module")
def floor_plans(shared_data) -> list[dict]:
    return run_missions(all_missions(shared_data / "floorplans" / "kth")[len(all_missions(None)) :])


def check(outcomes: list[dict]) -> None:
    failures = [(plan(o), round(float(o["lidar_coverage"]), 3)) for o in outcomes if o["lidar_coverage"] < 0.9]
    assert not failures, failures
    for outcome in outcomes:
        assert outcome["longest_still"] < STALL_STEPS, outcome
        assert outcome["terminated"] or outcome["step"] == outcome["mission"].steps, outcome


def test_every_policy_covers_the_procedural_worlds(procedural):
    assert {plan(o) for o in procedural} == {(w, p) for w in ("corridor", "room", "mine", "cave") for p in POLICIES}
    check(procedural)


def test_the_policies_cover_the_kth_floor_plans(floor_plans):
    """All eight plans, the largest (50010535_PLAN1, 9,300 m² reachable, nearest-frontier) included."""
    assert len(floor_plans) == 8 and {o["mission"].policy for o in floor_plans} == set(POLICIES)
    assert ("50010535_PLAN1", "nearest") in {plan(o) for o in floor_plans}
    check(floor_plans)
