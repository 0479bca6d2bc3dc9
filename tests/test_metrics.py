"""Tests of opere_rl.metrics on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opere_rl.metrics import (
    bootstrap_interval, coverage_fraction, decision_regret, nrmse, path_reversals, path_revisits, r2_score, value_regret,
)


def test_perfect_prediction() -> None:
    true = torch.tensor([1.0, 3.0, 2.0, 5.0])
    assert nrmse(true, true) == 0.0
    assert r2_score(true, true) == 1.0


def test_constant_prediction_at_the_mean_has_r2_zero() -> None:
    true = np.array([1.0, 3.0, 2.0, 6.0])
    assert r2_score(np.full(4, true.mean()), true) == pytest.approx(0.0)
    assert r2_score(np.full(4, 10.0), true) < 0.0


def test_worked_example() -> None:
    true = [0.0, 2.0, 4.0, 6.0]
    pred = [1.0, 2.0, 3.0, 8.0]
    # errors 1, 0, -1, 2: MSE = 6/4 = 1.5; range(true) = 6, range(pred) = 7
    assert nrmse(pred, true) == pytest.approx(np.sqrt(1.5) / 6.0)
    assert nrmse(pred, true, normalise="prediction_range") == pytest.approx(np.sqrt(1.5) / 7.0)
    # SS_res = 6, SS_tot = 9 + 1 + 1 + 9 = 20
    assert r2_score(pred, true) == pytest.approx(1.0 - 6.0 / 20.0)


def test_nrmse_and_r2_errors() -> None:
    with pytest.raises(ValueError, match="shapes differ"):
        nrmse([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="all equal"):
        nrmse([1.0, 2.0], [3.0, 3.0])
    with pytest.raises(ValueError, match="all equal"):
        r2_score([1.0, 2.0], [3.0, 3.0])
    with pytest.raises(ValueError, match="normalise"):
        nrmse([1.0, 2.0], [1.0, 3.0], normalise="std")


def test_decision_regret_by_hand() -> None:
    assert decision_regret([0, 1, 2, 1], [0, 1, 2, 1]) == 0.0
    assert decision_regret([0, 1, 2, 1], [0, 2, 2, 0]) == 0.5
    assert decision_regret(torch.tensor([1]), torch.tensor([0])) == 1.0


def test_value_regret_by_hand() -> None:
    values = [[1.0, 3.0, 2.0], [5.0, 4.0, 0.0]]
    # point 0: expert 1 (3) vs chosen 2 (2): 1; point 1: expert 0 (5) vs chosen 0: 0
    assert value_regret([2, 0], [1, 0], values) == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"\[M, C\]"):
        value_regret([2, 0], [1, 0], [1.0, 2.0])


def test_coverage_fraction() -> None:
    reachable = np.array([[True, True], [True, False]])
    seen = np.array([[True, False], [False, True]])  # the unreachable seen cell does not count
    assert coverage_fraction(seen, reachable) == pytest.approx(1 / 3)
    assert coverage_fraction(30, 120) == 0.25
    with pytest.raises(ValueError, match="no reachable"):
        coverage_fraction(0, 0)


def test_bootstrap_interval_over_two_single_unit_groups_spans_both():
    """Two groups of one unit each: a resample's mean is a, (a+b)/2 or b with chances 1/4, 1/2, 1/4,
    so the 2.5 % and 97.5 % percentiles are a and b exactly."""
    assert bootstrap_interval([[1.0], [3.0]], lambda units: units[0], seed=1) == [1.0, 3.0]
    assert bootstrap_interval([[2.0, 2.0], [2.0]], lambda units: float(np.mean(units))) == [2.0, 2.0]


def test_bootstrap_interval_of_a_mean_matches_the_normal_approximation():
    units = np.random.default_rng(0).normal(10.0, 2.0, size=400).tolist()
    low, high = bootstrap_interval([units], lambda u: float(np.mean(u)), resamples=2000, seed=3)
    half = 1.96 * np.std(units, ddof=1) / np.sqrt(len(units))
    assert (high - low) / 2 == pytest.approx(half, rel=0.1)
    assert (low + high) / 2 == pytest.approx(np.mean(units), abs=0.05)


def test_bootstrap_interval_evaluates_each_distinct_resample_once_and_gives_the_plain_loops_interval():
    """Three seeds of two or three episodes: the statistic runs once per distinct multiset of a group's
    episodes (3, 3 and 10 of them at most), and the interval is the plain two-level loop's, draw for draw."""
    rng = np.random.default_rng(4)
    groups = [rng.normal(size=2).tolist(), rng.normal(size=2).tolist(), rng.normal(size=3).tolist()]
    calls = []

    def mean_of(units: list) -> float:
        calls.append(1)
        return float(np.mean(units))

    got = bootstrap_interval(groups, mean_of, resamples=500, seed=7)
    assert len(calls) <= 3 + 3 + 10
    rng = np.random.default_rng(7)  # the draws it makes: groups [R, G], then uniforms [R, G, largest group]
    picked, uniform = rng.integers(3, size=(500, 3)), rng.random((500, 3, 3))
    estimates = []
    for r in range(500):
        drawn = [groups[g] for g in picked[r]]
        estimates.append(np.mean([np.mean([u[int(x * len(u))] for x in uniform[r, s, : len(u)]]) for s, u in enumerate(drawn)]))
    assert got == pytest.approx(np.percentile(estimates, [2.5, 97.5]).tolist(), abs=1e-12)


def test_bootstrap_interval_leaves_out_undefined_statistics():
    assert bootstrap_interval([[1.0, 2.0]], lambda u: None) is None
    assert bootstrap_interval([], lambda u: 1.0) is None
    # A group whose statistic is undefined on every draw does not drag the others' mean.
    assert bootstrap_interval([[5.0], ["x"]], lambda u: u[0] if u[0] != "x" else None) == [5.0, 5.0]


def test_path_reversals_and_revisits_of_a_shuttle_and_a_spiral():
    shuttle = [[x, 0.0] for x in [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]]  # turns back at x = 3 and at x = 0
    assert path_reversals(shuttle) == 2
    # positions 4..9 lie on earlier ones at least 2 steps back (x = 2 at 4 on 2, ... x = 3 at 9 on 3)
    assert path_revisits(shuttle, radius_m=0.1, min_gap=2) == pytest.approx(6 / 10)
    angles = np.linspace(0, 4 * np.pi, 60)
    spiral = np.stack([(1 + angles) * np.cos(angles), (1 + angles) * np.sin(angles)], axis=1)
    assert path_reversals(spiral) == 0 and path_revisits(spiral, radius_m=0.3) == 0.0
    assert path_reversals([[0, 0], [0, 0.05], [0, 0]]) == 0  # moves below min_move_m are jitter, not reversals
