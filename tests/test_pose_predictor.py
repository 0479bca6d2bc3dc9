"""The Pose baseline (a site's image-free predictor that knows where the robot is), against a second
path through numpy: its design built by hand and solved by least squares."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.predictors import POSE, CoverageOnlyPredictor, PosePredictor, fit_baselines
from tests.test_predictors import trajectories


def with_positions(data, seed: int = 1):
    """``data`` with poses: x in [0, 20), y in [0, 10) metres, a yaw."""
    generator = torch.Generator().manual_seed(seed)
    n = data.shape[0]
    data[keys.POSE] = torch.rand(n, 3, generator=generator) * torch.tensor([20.0, 10.0, 6.28])
    return data


def standardise(train: np.ndarray, columns: np.ndarray) -> np.ndarray:
    std = train.std(axis=0)
    return (columns - train.mean(axis=0)) / np.where(std > 0, std, 1.0)


def hand_design(train_base: np.ndarray, base: np.ndarray, spacing: float) -> np.ndarray:
    """The Pose design written out: quadratic terms of the standardised base, then bumps on the grid over the
    training positions, alone and times the standardised step, each block standardised on the training rows."""
    def quadratic(rows):
        z = standardise(train_base, rows)
        pairs = [z[:, i] * z[:, j] for i in range(z.shape[1]) for j in range(i, z.shape[1])]
        return np.column_stack([z, *pairs])

    low, high = train_base[:, -2:].min(0), train_base[:, -2:].max(0)
    xs, ys = np.arange(low[0], high[0] + spacing, spacing), np.arange(low[1], high[1] + spacing, spacing)
    centres = np.array([(x, y) for x in xs for y in ys])

    def bumps(rows):
        d2 = ((rows[:, None, -2:] - centres[None]) ** 2).sum(-1)
        b = np.exp(-d2 / (2 * spacing**2))
        step = standardise(train_base, rows)[:, :1]
        return np.column_stack([b, b * step])

    return np.column_stack([standardise(quadratic(train_base), quadratic(base)), standardise(bumps(train_base), bumps(base))])


def test_pose_predictor_is_least_squares_on_its_design_written_by_hand():
    train = with_positions(trajectories([30, 25, 40], seed=3))
    test = with_positions(trajectories([12], seed=4), seed=5)
    predictor = PosePredictor(alphas=(0.5,), spacing_m=5.0).fit(train)
    base = predictor.base_features(train).numpy()
    # the base: Coverage-only's features, then x and y
    np.testing.assert_array_equal(base[:, :-2], CoverageOnlyPredictor().base_features(train).numpy())
    np.testing.assert_array_equal(base[:, -2:], train[keys.POSE][:, :2].double().numpy())
    design = hand_design(base, base, 5.0)
    assert design.shape[1] == predictor.design(torch.from_numpy(base)).shape[1]
    # ridge with an unpenalised intercept, solved on the centred design
    target = train[keys.MC_RETURN][:, 0].double().numpy()
    centred = design - design.mean(0)
    weights = np.linalg.solve(centred.T @ centred + 0.5 * np.eye(design.shape[1]), centred.T @ (target - target.mean()))
    intercept = target.mean() - design.mean(0) @ weights
    test_base = predictor.base_features(test).numpy()
    expected = hand_design(base, test_base, 5.0) @ weights + intercept
    np.testing.assert_allclose(predictor.predict(test).numpy(), expected, rtol=1e-7, atol=1e-7)


def test_pose_predictor_learns_a_value_that_depends_on_where_the_robot_is():
    """Returns that are a bump of the position (the part of a site still unseen lies in one corner) are fitted by Pose,
    not by Coverage-only, on held-out episodes."""
    def site_missions(lengths, seed):
        data = with_positions(trajectories(lengths, seed=seed), seed=seed + 10)
        xy = data[keys.POSE][:, :2].double()
        returns = 10 * torch.exp(-((xy - torch.tensor([15.0, 7.0])) ** 2).sum(-1) / 18.0)
        data[keys.MC_RETURN] = returns.float()[:, None]
        return data

    train, test = site_missions([40] * 8, seed=0), site_missions([40] * 3, seed=50)
    truth = test[keys.MC_RETURN][:, 0].double()
    pose = PosePredictor(folds=4).fit(train)
    coverage = CoverageOnlyPredictor(folds=4).fit(train)
    pose_mse = float(((pose.predict(test) - truth) ** 2).mean())
    coverage_mse = float(((coverage.predict(test) - truth) ** 2).mean())
    variance = float(truth.var(correction=0))
    assert pose_mse < 0.1 * variance and coverage_mse > 0.8 * variance


def test_fit_baselines_adds_pose_at_a_site_and_pose_needs_positive_spacing():
    train = with_positions(trajectories([10, 12, 9]))
    assert POSE not in fit_baselines(train)
    assert isinstance(fit_baselines(train, pose=True)[POSE], PosePredictor)
    with pytest.raises(ValueError, match="spacing_m"):
        PosePredictor(spacing_m=0.0)
