"""The time-only and coverage-only baselines, against hand computations, numpy least squares and
fits recomputed by a second code path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from opere_rl import keys
from opere_rl.errors import OpereError
from opere_rl.predictors import (
    COVERAGE_ONLY,
    TIME_ONLY,
    CoverageOnlyPredictor,
    TimeOnlyPredictor,
    episode_index,
    fit_baselines,
    ridge,
)

K = 4


def trajectories(lengths, returns=None, *, ids=None, seed=0, start=None) -> TensorDict:
    """Flat [N] episodes of ``lengths`` steps (episode ids ``ids``, default 0, 1, ...) with random
    coverage counts and candidates; ``returns`` [N] or random."""
    generator = torch.Generator().manual_seed(seed)
    ids = range(len(lengths)) if ids is None else ids
    first = [0] * len(lengths) if start is None else start
    step = torch.cat([torch.arange(s, s + n) for s, n in zip(first, lengths)])
    n = step.shape[0]
    candidates = torch.rand(n, K, keys.NUM_CANDIDATE_FEATURES, generator=generator) * 10
    mask = torch.rand(n, K, generator=generator) > 0.3
    candidates[~mask] = 0.0
    data = TensorDict(
        {
            keys.STEP: step,
            keys.EPISODE: torch.cat([torch.full((m,), i) for i, m in zip(ids, lengths)]),
            keys.COVERAGE: torch.rand(n, 3, generator=generator) * torch.tensor([100.0, 300.0, 5.0]),
            keys.CANDIDATES: candidates,
            keys.CANDIDATE_MASK: mask,
        },
        batch_size=[n],
    )
    if returns is None:
        returns = torch.randn(n, generator=generator)
    data[keys.MC_RETURN] = torch.as_tensor(returns, dtype=torch.float32).reshape(n, 1)
    return data


def with_steps(steps) -> TensorDict:
    steps = torch.as_tensor(steps)
    return TensorDict({keys.STEP: steps}, batch_size=[steps.shape[0]])


# ---------------------------------------------------------------------------
# Time-only

#: Three episodes of 3, 5 and 2 steps; their returns (exact in float32).
RETURNS = [6.0, 4.0, 1.0, 10.0, 8.0, 5.0, 3.0, 2.0, 2.0, 0.5]


def test_time_only_is_the_mean_return_of_the_episodes_at_each_step():
    predictor = TimeOnlyPredictor().fit(trajectories([3, 5, 2], RETURNS))
    # By hand: step 0: (6 + 10 + 2) / 3, step 1: (4 + 8 + 0.5) / 3, step 2: (1 + 5) / 2, steps 3, 4: one episode.
    expected = [18 / 3, 12.5 / 3, 3.0, 3.0, 2.0]
    np.testing.assert_allclose(predictor.means, expected, rtol=0, atol=1e-15)
    predicted = predictor.predict(with_steps([4, 0, 2, 1, 3]))
    assert predicted.dtype == torch.float64 and predicted.shape == (5,)
    assert predicted.tolist() == [expected[4], expected[0], expected[2], expected[1], expected[3]]
    # Beyond the longest training episode (5 steps): the mean at its last step.
    assert predictor.predict(with_steps([5, 9, 1000])).tolist() == [2.0, 2.0, 2.0]


def test_time_only_over_all_episodes_counts_ended_ones_as_zero():
    predictor = TimeOnlyPredictor(reached_only=False).fit(trajectories([3, 5, 2], RETURNS))
    expected = [18 / 3, 12.5 / 3, 6 / 3, 3 / 3, 2 / 3]
    np.testing.assert_allclose(predictor.means, expected, rtol=0, atol=1e-15)
    # Beyond the longest: every training episode had ended.
    assert predictor.predict(with_steps([2, 5, 50])).tolist() == [expected[2], 0.0, 0.0]


def test_episodes_of_several_logs_that_reuse_ids_stay_apart():
    """Two logs' episodes, ids 0, 1 each: four episodes, found by id changes and step resets."""
    data = trajectories([2, 3, 2, 1], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0], ids=[0, 1, 0, 1])
    assert episode_index(data).tolist() == [0, 0, 1, 1, 1, 2, 2, 3]
    same_id = data.clone()
    same_id[keys.EPISODE] = torch.zeros(8, dtype=torch.int64)  # one id everywhere: the step resets still split
    assert episode_index(same_id).tolist() == [0, 0, 1, 1, 1, 2, 2, 3]
    predictor = TimeOnlyPredictor(reached_only=False).fit(data)
    np.testing.assert_allclose(predictor.means, [(1 + 3 + 6 + 8) / 4, (2 + 4 + 7) / 4, 5 / 4], rtol=0, atol=1e-15)


def test_time_only_fills_steps_no_training_row_has_from_the_nearest_step_below():
    # Pieces of episodes starting at steps 2 and 5: no row has steps 0, 1 or 4.
    data = trajectories([2, 2], [4.0, 3.0, 1.0, 0.0], start=[2, 5])
    predictor = TimeOnlyPredictor().fit(data)
    assert predictor.predict(with_steps([0, 1, 2, 3, 4, 5, 6, 7])).tolist() == [4.0, 4.0, 4.0, 3.0, 3.0, 1.0, 0.0, 0.0]


# ---------------------------------------------------------------------------
# Ridge regression


@pytest.mark.parametrize("alpha", [0.0, 0.3, 25.0])
def test_ridge_matches_numpy_least_squares_on_the_augmented_system(alpha):
    rng = np.random.default_rng(1)
    features, target = rng.normal(size=(30, 4)) * [1.0, 5.0, 0.1, 2.0] + [3.0, -1.0, 0.0, 7.0], rng.normal(size=30)
    weights, intercept = ridge(torch.from_numpy(features), torch.from_numpy(target), alpha)
    weights = weights.numpy()
    # Independent: [1 X] [b; w] ≈ y with rows √α·e_j penalising w only, solved by numpy's least squares.
    system = np.block([[np.ones((30, 1)), features], [np.zeros((4, 1)), np.sqrt(alpha) * np.eye(4)]])
    solution = np.linalg.lstsq(system, np.concatenate([target, np.zeros(4)]), rcond=None)[0]
    np.testing.assert_allclose(weights, solution[1:], rtol=1e-10, atol=1e-12)
    assert intercept == pytest.approx(solution[0], rel=1e-10, abs=1e-12)
    # The closed form's normal equations hold: Xᶜᵀ(yᶜ − Xᶜw) = αw.
    centred = features - features.mean(axis=0)
    np.testing.assert_allclose(centred.T @ (target - target.mean() - centred @ weights), alpha * weights, atol=1e-9)


def test_ridge_without_penalty_on_a_constant_column_gives_it_no_weight():
    rng = np.random.default_rng(2)
    features = np.concatenate([rng.normal(size=(20, 2)), np.full((20, 1), 4.0)], axis=1)
    target = features[:, 0] - 2 * features[:, 1] + 0.5
    weights, intercept = ridge(torch.from_numpy(features), torch.from_numpy(target), 0.0)
    np.testing.assert_allclose(weights.numpy(), [1.0, -2.0, 0.0], atol=1e-12)
    assert intercept == pytest.approx(0.5, abs=1e-12)


# ---------------------------------------------------------------------------
# Coverage-only


def frontier_count(data: TensorDict) -> torch.Tensor:
    """The frontier cells of the valid candidates, summed by a loop over rows and candidates."""
    column = keys.CANDIDATE_FEATURES.index("frontier_cells")
    totals = []
    for row, mask in zip(data[keys.CANDIDATES].tolist(), data[keys.CANDIDATE_MASK].tolist()):
        totals.append(sum(c[column] for c, valid in zip(row, mask) if valid))
    return torch.tensor(totals, dtype=torch.float64)


def linear_truth(data: TensorDict) -> torch.Tensor:
    coverage = data[keys.COVERAGE].double()
    return (3.0 + 0.5 * data[keys.STEP].double() + 0.01 * coverage[:, 0] - 0.02 * coverage[:, 1]
            + 2.0 * coverage[:, 2] + 0.1 * frontier_count(data))


def test_base_features_are_step_coverage_and_the_frontier_count_of_the_valid_candidates():
    data = trajectories([4, 3])
    base = CoverageOnlyPredictor().base_features(data)
    assert CoverageOnlyPredictor().feature_names == ["step", "camera", "lidar", "objects", "frontier_cells"]
    np.testing.assert_array_equal(base[:, 0], data[keys.STEP].numpy())
    np.testing.assert_array_equal(base[:, 1:4], data[keys.COVERAGE].double().numpy())
    np.testing.assert_allclose(base[:, 4], frontier_count(data).numpy(), rtol=1e-12)


def test_a_linear_truth_is_recovered_exactly_by_least_squares():
    train = trajectories([30, 25, 20, 28], seed=3)
    train[keys.MC_RETURN] = linear_truth(train).float()[:, None]
    predictor = CoverageOnlyPredictor().fit(train)
    assert predictor.alpha == 0.0 and predictor.cv_errors[0.0] < 1e-8
    assert all(predictor.cv_errors[a] > predictor.cv_errors[0.0] for a in predictor.alphas[1:])
    test = trajectories([40], seed=4)
    torch.testing.assert_close(predictor.predict(test), linear_truth(test), rtol=0, atol=2e-5)  # float32 targets


def test_squares_and_products_are_in_the_design():
    def truth(data):
        coverage = data[keys.COVERAGE].double()
        return 1.0 + 0.01 * data[keys.STEP].double() ** 2 - 1e-4 * coverage[:, 0] * coverage[:, 1]

    train = trajectories([30, 25, 20, 28], seed=5)
    train[keys.MC_RETURN] = truth(train).float()[:, None]
    predictor = CoverageOnlyPredictor(alphas=[0.0]).fit(train)
    test = trajectories([35], seed=6)
    torch.testing.assert_close(predictor.predict(test), truth(test), rtol=0, atol=2e-5)


def test_cross_validation_errors_are_those_of_fits_without_each_episode():
    """Each strength's CV error recomputed by fitting the public predictor on all episodes but one."""
    lengths = [12, 9, 15, 10, 11]
    data = trajectories(lengths, seed=7)
    noise = torch.randn(sum(lengths), generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    data[keys.MC_RETURN] = (linear_truth(data) + 3.0 * noise).float()[:, None]
    alphas = (0.0, 1.0, 30.0, 1e3)
    predictor = CoverageOnlyPredictor(alphas=alphas).fit(data)
    episodes = data[keys.EPISODE]
    truth = data[keys.MC_RETURN][:, 0].double()
    for alpha in alphas:
        squared = 0.0
        for e in range(len(lengths)):
            held = episodes == e
            fold = CoverageOnlyPredictor(alphas=[alpha]).fit(data[~held])
            squared += float(((fold.predict(data[held]) - truth[held]) ** 2).sum())
        assert predictor.cv_errors[alpha] == pytest.approx(squared / truth.shape[0], rel=1e-9)
    assert predictor.alpha == min(alphas, key=lambda a: predictor.cv_errors[a])
    # Heavy noise on 57 rows and 20 design columns: least squares overfits, shrinkage wins.
    assert predictor.alpha > 0.0
    # The final fit is the fit on every row at the chosen strength.
    refit = CoverageOnlyPredictor(alphas=[predictor.alpha]).fit(data)
    assert torch.equal(refit.predict(data), predictor.predict(data))


def test_returns_unrelated_to_the_features_get_the_strongest_shrinkage():
    """Each episode's returns are one random constant: nothing in the features predicts a held-out
    episode. Least squares overfits the training episodes; a huge strength predicts (nearly) the mean
    of the other episodes, whose leave-one-episode-out error is computed here by hand."""
    lengths = [20] * 6
    data = trajectories(lengths, seed=9)
    offsets = torch.randn(6, generator=torch.Generator().manual_seed(10)).double()  # exact in float32
    data[keys.MC_RETURN] = offsets.repeat_interleave(20)[:, None].float()
    predictor = CoverageOnlyPredictor(alphas=(0.0, 1.0, 1e6)).fit(data)
    assert predictor.alpha == 1e6
    others = torch.stack([torch.cat([offsets[:e], offsets[e + 1 :]]).mean() for e in range(6)])
    mean_error = float(((others - offsets) ** 2).mean())
    assert predictor.cv_errors[1e6] == pytest.approx(mean_error, rel=1e-3)
    assert predictor.cv_errors[0.0] > predictor.cv_errors[1.0] > predictor.cv_errors[1e6]


def test_a_time_left_key_is_used_where_named():
    """Episodes with different budgets: the return is the time left, which step alone cannot tell."""
    lengths = [10, 14, 8, 12]
    data = trajectories(lengths, seed=11)
    budgets = torch.tensor([25.0, 14.0, 30.0, 12.0]).repeat_interleave(torch.tensor(lengths))
    data["time_left"] = (budgets - data[keys.STEP])[:, None]
    data[keys.MC_RETURN] = 2.0 * data["time_left"]
    with_key = CoverageOnlyPredictor(time_left_key="time_left").fit(data)
    assert with_key.feature_names[-1] == "time_left"
    assert with_key.alpha == 0.0
    test = trajectories([9], seed=12)
    test["time_left"] = (40.0 - test[keys.STEP].float())[:, None]
    torch.testing.assert_close(with_key.predict(test), 2.0 * test["time_left"][:, 0].double(), rtol=0, atol=1e-9)
    without = CoverageOnlyPredictor().fit(data)
    assert without.cv_errors[without.alpha] > 1.0
    with pytest.raises(OpereError, match="'time_left'"):
        with_key.predict(test.exclude("time_left"))


def test_the_package_exports_the_predictors():
    import opere_rl

    assert (opere_rl.TimeOnlyPredictor, opere_rl.CoverageOnlyPredictor, opere_rl.fit_baselines) == (
        TimeOnlyPredictor, CoverageOnlyPredictor, fit_baselines)


def test_fits_are_deterministic():
    data = trajectories([15, 12, 18], seed=13)
    first, second = fit_baselines(data), fit_baselines(data.clone())
    assert list(first) == [TIME_ONLY, COVERAGE_ONLY] == ["Time-only", "Coverage-only"]
    for name in first:
        assert torch.equal(first[name].predict(data), second[name].predict(data))
    assert first[COVERAGE_ONLY].cv_errors == second[COVERAGE_ONLY].cv_errors


# ---------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    "make, predictor, message",
    [
        (lambda d: d.exclude(keys.STEP), TimeOnlyPredictor, "no 'step' key"),
        (lambda d: d.exclude(keys.MC_RETURN), TimeOnlyPredictor, "no 'mc_return' key"),
        (lambda d: d.exclude(keys.STEP), CoverageOnlyPredictor, "no 'step' key"),
        (lambda d: d.exclude(keys.MC_RETURN), CoverageOnlyPredictor, "no 'mc_return' key"),
        (lambda d: d.exclude(keys.COVERAGE), CoverageOnlyPredictor, "no 'coverage' key"),
        (lambda d: d.exclude(keys.CANDIDATES), CoverageOnlyPredictor, "no 'candidates' key"),
        (lambda d: d.exclude(keys.CANDIDATE_MASK), CoverageOnlyPredictor, "no 'candidate_mask' key"),
        (lambda d: d.set(keys.COVERAGE, d[keys.COVERAGE][:, :2]), CoverageOnlyPredictor, r"'coverage' must be \[N, 3\]"),
        (lambda d: d.set(keys.STEP, d[keys.STEP].float()), TimeOnlyPredictor, "'step' must be an integer"),
        (lambda d: d.set(keys.STEP, d[keys.STEP] - 1), TimeOnlyPredictor, "negative step"),
        (lambda d: d.set(keys.MC_RETURN, d[keys.MC_RETURN] * float("nan")), TimeOnlyPredictor, "'mc_return' holds NaN"),
        (lambda d: d[:0], TimeOnlyPredictor, "no rows"),
        (lambda d: d[:7], CoverageOnlyPredictor, "at least 2 training episodes"),
    ],
)
def test_bad_training_data_gets_an_error_naming_the_problem(make, predictor, message):
    with pytest.raises(OpereError, match=message):
        predictor().fit(make(trajectories([7, 6])))


def test_without_the_frontier_count_no_candidates_are_needed_and_predict_needs_fit():
    data = trajectories([7, 6]).exclude(keys.CANDIDATES, keys.CANDIDATE_MASK)
    assert CoverageOnlyPredictor(frontier=False).fit(data).predict(data).shape == (13,)
    for predictor in (TimeOnlyPredictor(), CoverageOnlyPredictor()):
        with pytest.raises(RuntimeError, match="call fit before predict"):
            predictor.predict(data)
    with pytest.raises(ValueError, match="alphas"):
        CoverageOnlyPredictor(alphas=[-1.0])
