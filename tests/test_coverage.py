"""Every shipped policy explores to the end: ≥ 90 % of the reachable free space of the four procedural
worlds and of the real KTH floor plans within the stated mission budgets (tests/coverage_missions.py),
no stall the guards do not resolve (the robot never stands still for more than two cycles)."""

from __future__ import annotations

import pytest

from tests.coverage_missions import all_missions, run_missions

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def procedural() -> list[dict]:
    return run_missions(all_missions(None))


@pytest.fixture(scope="module")
def floor_plans(shared_data) -> list[dict]:
    return run_missions(all_missions(shared_data / "floorplans" / "kth")[len(all_missions(None)) :])


def check(outcomes: list[dict]) -> None:
    failures = [(o["mission"], round(float(o["lidar_coverage"]), 3)) for o in outcomes if o["lidar_coverage"] < 0.9]
    assert not failures, failures
    for outcome in outcomes:
        assert outcome["longest_still"] <= 2, outcome
        assert outcome["terminated"] or outcome["step"] == outcome["mission"].steps, outcome


def test_every_policy_covers_the_procedural_worlds(procedural):
    assert {(o["mission"].world, o["mission"].policy) for o in procedural} == {
        (w, p) for w in ("corridor", "room", "mine", "cave") for p in ("nearest", "frontier", "target", "behaviour")}
    check(procedural)


def test_the_policies_cover_the_kth_floor_plans(floor_plans):
    assert len(floor_plans) == 8 and {o["mission"].policy for o in floor_plans} == {"nearest", "frontier", "target", "behaviour"}
    check(floor_plans)
