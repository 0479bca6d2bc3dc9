"""The finite-horizon value: time left from the step counter, the time baseline b(τ), the default
MobileNetV3 network b(τ) + residual (exactly b untrained, exactly 0 with no time left), inside
TorchRL's TD(0) estimator at a truncated mission end, and the divergence guard's band around b."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives.value import TD0Estimator

from opere_rl import keys
from opere_rl.data import with_time_left
from opere_rl.errors import OpereError
from opere_rl.modules import FiniteHorizonValueNet, MinEnsembleValue, TimeBaseline, fit_time_baselines, time_baseline_of
from opere_rl.online.guard import ValueBand

HORIZON = 6


def images(n: int, seed: int) -> torch.Tensor:
    return torch.randint(0, 256, (n, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def episode_data(steps: int, budget: int) -> TensorDict:
    """One episode [steps] in the key contract (steps 0..steps-1), as a dataset row block."""
    return TensorDict({
        keys.STEP: torch.arange(steps),
        keys.NEXT: TensorDict({keys.REWARD: torch.ones(steps, 1)}, batch_size=[steps]),
    }, batch_size=[steps])


def test_time_left_counts_down_to_zero_at_the_budget_and_under_next() -> None:
    out = with_time_left(episode_data(4, budget=4), 4)
    assert out[keys.TIME_LEFT].squeeze(-1).tolist() == [4.0, 3.0, 2.0, 1.0]
    assert out[keys.NEXT, keys.TIME_LEFT].squeeze(-1).tolist() == [3.0, 2.0, 1.0, 0.0]
    assert out[keys.TIME_LEFT].dtype == torch.float32 and out[keys.TIME_LEFT].shape == (4, 1)
    short = with_time_left(episode_data(2, budget=5), 5)  # an episode that ended early (terminated) keeps its budget
    assert short[keys.NEXT, keys.TIME_LEFT].squeeze(-1).tolist() == [4.0, 3.0]


def test_time_left_rejects_an_episode_longer_than_the_budget_and_data_without_steps() -> None:
    with pytest.raises(OpereError, match="beyond the mission budget of 3 steps"):
        with_time_left(episode_data(4, budget=3), 3)
    with pytest.raises(OpereError, match="no 'step' key"):
        with_time_left(TensorDict({"x": torch.zeros(2)}, batch_size=[2]), 3)
    with pytest.raises(OpereError, match="at least one step"):
        with_time_left(episode_data(1, budget=1), 0)


def test_time_baseline_means_per_time_left_interpolated_and_zero_with_no_time() -> None:
    # τ = 6 (two rows: 10, 14 → 12), τ = 4 (8), τ = 1 (2); τ = 5, 3, 2 have no rows
    b = TimeBaseline(HORIZON).fit(torch.tensor([6.0, 6.0, 4.0, 1.0]), torch.tensor([10.0, 14.0, 8.0, 2.0]))
    expected = [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0]  # b(0) = 0; 2..3 between 2 and 8; 5 between 8 and 12
    assert b.values.tolist() == pytest.approx(expected)
    tau = torch.tensor([[0.0], [-1.0], [0.5], [3.25], [6.0], [40.0]])
    assert b(tau).squeeze(-1).tolist() == pytest.approx([0.0, 0.0, 1.0, 6.5, 12.0, 12.0])


def finite_horizon_ensemble(members: int = 2) -> MinEnsembleValue:
    torch.manual_seed(0)
    return MinEnsembleValue(lambda: FiniteHorizonValueNet(HORIZON, hidden=32), num_members=members,
                            in_keys=(keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT))


def fitted(value: MinEnsembleValue) -> MinEnsembleValue:
    tau = torch.arange(1, HORIZON + 1, dtype=torch.float32).repeat(3)
    returns = 2.0 * tau + torch.tensor([0.0, 1.0, -1.0]).repeat_interleave(HORIZON)  # b(τ) = 2τ, residual std 0.82
    assert fit_time_baselines(value, tau, returns) == value.num_members
    return value


def test_untrained_value_is_the_time_baseline_and_zero_with_no_time_left() -> None:
    value = fitted(finite_horizon_ensemble()).eval()
    tau = torch.tensor([[6.0], [3.0], [1.0], [0.0]])
    td = TensorDict({keys.PIXELS: images(4, 1), keys.MAP_IMAGE: images(4, 2), keys.TIME_LEFT: tau}, batch_size=[4])
    out = value(td)
    assert out[keys.STATE_VALUE].squeeze(-1).tolist() == pytest.approx([12.0, 6.0, 2.0, 0.0])
    net = value.members[0]
    assert float(net.residual.output.scale) == pytest.approx(float(torch.tensor([0.0, 1.0, -1.0]).repeat(HORIZON).std()))
    assert time_baseline_of(value) is value.members[0].baseline


def test_training_moves_the_residual_never_the_baseline_nor_the_zero_at_the_end() -> None:
    value = fitted(finite_horizon_ensemble(members=1)).train()
    baseline = value.members[0].baseline.values.clone()
    td = TensorDict({keys.PIXELS: images(8, 3), keys.MAP_IMAGE: images(8, 4),
                     keys.TIME_LEFT: torch.tensor([[6.0], [5.0], [4.0], [3.0], [2.0], [1.0], [0.0], [0.0]])}, batch_size=[8])
    optimiser = torch.optim.Adam(value.parameters(), lr=1e-2)
    assert all("baseline" not in name for name, _ in value.named_parameters())
    for _ in range(3):
        optimiser.zero_grad()
        v = value(td.copy())[keys.STATE_VALUE]
        (v - 30.0).pow(2).mean().backward()
        optimiser.step()
    out = value.eval()(td.copy())[keys.STATE_VALUE].squeeze(-1)
    assert torch.equal(value.members[0].baseline.values, baseline)
    assert out[6:].tolist() == [0.0, 0.0]
    assert (out[:6] - torch.tensor([12.0, 10.0, 8.0, 6.0, 4.0, 2.0])).abs().min() > 1e-3  # the residual learnt


def test_td0_target_at_a_truncated_mission_end_is_the_reward_alone() -> None:
    """TorchRL's TD0Estimator with the default network: the last step (next time_left = 0) is truncated, not
    terminated, so the estimator bootstraps; the value there is 0, so the target is r. An inner step's target
    is r + γ V(s'), V(s') computed by calling the module on s' directly."""
    value = fitted(finite_horizon_ensemble()).eval()
    gamma = 0.9
    td = TensorDict({
        keys.PIXELS: images(2, 5), keys.MAP_IMAGE: images(2, 6), keys.TIME_LEFT: torch.tensor([[2.0], [1.0]]),
        keys.NEXT: TensorDict({
            keys.PIXELS: images(2, 7), keys.MAP_IMAGE: images(2, 8), keys.TIME_LEFT: torch.tensor([[1.0], [0.0]]),
            keys.REWARD: torch.tensor([[0.5], [0.7]]),
            keys.DONE: torch.tensor([[False], [True]]), keys.TERMINATED: torch.tensor([[False], [False]]),
            keys.TRUNCATED: torch.tensor([[False], [True]]),
        }, batch_size=[2]),
    }, batch_size=[2])
    estimator = TD0Estimator(gamma=gamma, value_network=value)
    with torch.no_grad():
        target = estimator.value_estimate(td.copy()).squeeze(-1)
        v_next = value(td[keys.NEXT].select(*value.in_keys).copy())[keys.STATE_VALUE].squeeze(-1)
    assert float(v_next[1]) == 0.0
    assert target.tolist() == pytest.approx([0.5 + gamma * float(v_next[0]), 0.7])
    assert float(v_next[0]) == pytest.approx(2.0)  # untrained: b(1) = 2


def test_the_guards_band_is_around_the_baseline_not_around_zero() -> None:
    value = fitted(finite_horizon_ensemble())
    band = ValueBand.from_output_scale(value, k=1.0)
    scale = float(value.members[0].residual.output.scale)
    assert (band.low, band.high) == pytest.approx((0.0 - scale, 12.0 + scale))
    assert band.contains(torch.tensor([0.0, 12.0]))


def test_the_scaling_variant_is_the_baseline_untrained_and_its_units_are_relative() -> None:
    torch.manual_seed(0)
    net = FiniteHorizonValueNet(HORIZON, hidden=16, combine="scale").eval()
    tau = torch.arange(1, HORIZON + 1, dtype=torch.float32).repeat(2)
    returns = torch.cat([2.0 * tau[:HORIZON] * 1.1, 2.0 * tau[HORIZON:] * 0.9])  # b(τ) = 2τ, G / b − 1 = ±0.1
    net.fit_targets(tau, returns)
    assert float(net.residual.output.scale) == pytest.approx(float(torch.tensor([0.1, -0.1]).repeat_interleave(HORIZON).std()), rel=1e-5)
    value = net(images(2, 9), images(2, 10), torch.tensor([[3.0], [0.0]])).detach().squeeze(-1)
    assert value.tolist() == pytest.approx([6.0, 0.0])
    with pytest.raises(ValueError, match="combine"):
        FiniteHorizonValueNet(HORIZON, combine="multiply")


def test_make_value_ensemble_is_the_hand_built_ensemble_and_leaves_the_global_rng_alone() -> None:
    from opere_rl.modules import DualEncoderValueNet, make_value_ensemble

    state = torch.random.get_rng_state()
    built = make_value_ensemble(2, horizon=HORIZON, hidden=32, seed=7)
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.manual_seed(7)
    by_hand = MinEnsembleValue(lambda: FiniteHorizonValueNet(HORIZON, hidden=32), num_members=2,
                               in_keys=(keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT))
    assert built.in_keys == by_hand.in_keys and built.state_dict().keys() == by_hand.state_dict().keys()
    assert all(torch.equal(a, b) for a, b in zip(built.state_dict().values(), by_hand.state_dict().values()))

    image_only = make_value_ensemble(1, image_keys=(keys.MAP_IMAGE,), hidden=32, seed=7)
    assert image_only.in_keys == [keys.MAP_IMAGE] and isinstance(image_only.members[0], DualEncoderValueNet)
    td = TensorDict({keys.MAP_IMAGE: images(3, 4)}, batch_size=[3])
    assert image_only.eval()(td)[keys.STATE_VALUE].shape == (3, 1)
