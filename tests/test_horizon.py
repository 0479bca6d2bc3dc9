"""The finite-horizon value: time left from the step counter, the time baseline b(τ), the default
MobileNetV3 network b(τ) + residual (exactly b untrained, exactly 0 with no time left), inside
TorchRL's TD(0) estimator at a truncated mission end, and the divergence guard's band around b; the
finite-horizon Q alike, inside FQE: its targets by hand and its fit of an off-policy Q^π against
backward induction."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.objectives.value import TD0Estimator

from opere_rl import keys
from opere_rl.data import with_time_left
from opere_rl.errors import OpereError
from opere_rl.modules import (
    FiniteHorizonCandidateNet, FiniteHorizonValueNet, MinEnsembleValue, TimeBaseline, candidate_score_module,
    fit_time_baselines, time_baseline_of,
)
from opere_rl.objectives import FQELoss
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


# ---- the finite-horizon Q (FQE's) -----------------------------------------------------------------
def candidates(n: int, k: int, seed: int) -> torch.Tensor:
    return torch.randn(n, k, keys.NUM_CANDIDATE_FEATURES, generator=torch.Generator().manual_seed(seed))


def fitted_q() -> TensorDictModule:
    torch.manual_seed(0)
    q = candidate_score_module(keys.ACTION_VALUE, horizon=HORIZON, hidden=32)
    tau = torch.arange(1, HORIZON + 1, dtype=torch.float32).repeat(3)
    assert fit_time_baselines(q, tau, 2.0 * tau + torch.tensor([0.0, 1.0, -1.0]).repeat_interleave(HORIZON)) == 1
    return q


def test_untrained_q_is_the_time_baseline_for_every_candidate_and_zero_with_no_time_left() -> None:
    q = fitted_q().eval()
    assert q.in_keys == [keys.PIXELS, keys.MAP_IMAGE, keys.CANDIDATES, keys.TIME_LEFT]
    assert isinstance(q.module, FiniteHorizonCandidateNet) and q.module.horizon == HORIZON
    tau = torch.tensor([[6.0], [2.5], [0.0]])
    td = TensorDict({keys.PIXELS: images(3, 1), keys.MAP_IMAGE: images(3, 2), keys.CANDIDATES: candidates(3, 5, 0),
                     keys.TIME_LEFT: tau}, batch_size=[3])
    scores = q(td)[keys.ACTION_VALUE]
    assert scores.shape == (3, 5)
    torch.testing.assert_close(scores, torch.tensor([12.0, 5.0, 0.0])[:, None].expand(3, 5))
    assert float(q.module.residual.output.scale) == pytest.approx(float(torch.tensor([0.0, 1.0, -1.0]).repeat(HORIZON).std()))


def test_fqe_target_at_a_truncated_mission_end_is_the_reward_alone() -> None:
    """FQE's targets with the finite-horizon Q: r + γ Σ π(a'|s') Q(s', a', τ − 1); at the mission's last step
    (τ' = 0, marked truncated, so the estimator bootstraps) Q is 0 and the target is r."""
    q, gamma = fitted_q(), 0.9
    loss = FQELoss(q, gamma=gamma)
    flags = lambda *v: torch.tensor(v)[:, None]
    td = TensorDict({
        keys.PIXELS: images(2, 5), keys.MAP_IMAGE: images(2, 6), keys.CANDIDATES: candidates(2, 3, 1),
        keys.TIME_LEFT: flags(2.0, 1.0), keys.ACTION: torch.tensor([0, 2]),
        keys.NEXT: TensorDict({
            keys.PIXELS: images(2, 7), keys.MAP_IMAGE: images(2, 8), keys.CANDIDATES: candidates(2, 3, 2),
            keys.TIME_LEFT: flags(1.0, 0.0), keys.REWARD: flags(0.5, 0.7),
            keys.DONE: flags(False, True), keys.TERMINATED: flags(False, False),
            keys.TARGET_ACTION_PROBS: torch.tensor([[0.2, 0.3, 0.5], [0.2, 0.3, 0.5]]),
        }, batch_size=[2]),
    }, batch_size=[2])
    targets = loss.targets(td).squeeze(-1)
    assert targets.tolist() == pytest.approx([0.5 + gamma * 2.0, 0.7])  # untrained: Q(s', ·, 1) = b(1) = 2


def test_finite_horizon_fqe_recovers_the_target_policys_q_by_backward_induction() -> None:
    """Off-policy data of a 4-step mission: two candidates, candidate 0 pays 1 and candidate 1 pays 0, every
    state alike. The behaviour picks uniformly (its mean return with τ steps left, b(τ) = 0.5 τ, is where the
    Q starts); the target picks candidate 0 with probability 0.8, so by backward induction
    Q^π(a, τ) = r(a) + 0.8 (τ − 1) and V^π(τ) = 0.8 τ. Four FQE iterations (a hard copy of the target after
    each: one Bellman backup per step of the horizon) on the default-width network must reach it."""
    horizon, k = 4, 2
    torch.manual_seed(0)
    q = candidate_score_module(keys.ACTION_VALUE, inputs=(), horizon=horizon)
    tau = torch.arange(horizon, 0, -1, dtype=torch.float32).repeat(64)  # 64 episodes, τ = 4, 3, 2, 1
    n = tau.numel()
    action = torch.randint(0, k, (n,), generator=torch.Generator().manual_seed(1))
    reward = (action == 0).float()[:, None]
    features = torch.zeros(n, k, keys.NUM_CANDIDATE_FEATURES)
    features[:, 0, 0] = 1.0  # what tells the two candidates apart
    probs = torch.tensor([0.8, 0.2]).expand(n, k)
    returns = reward.squeeze(-1).reshape(-1, horizon).flip(-1).cumsum(-1).flip(-1).reshape(-1)
    fit_time_baselines(q, tau, returns)
    data = TensorDict({
        keys.CANDIDATES: features, keys.TIME_LEFT: tau[:, None], keys.ACTION: action,
        keys.NEXT: TensorDict({
            keys.CANDIDATES: features, keys.TIME_LEFT: tau[:, None] - 1, keys.REWARD: reward,
            keys.DONE: tau[:, None] == 1, keys.TERMINATED: torch.zeros(n, 1, dtype=torch.bool),
            keys.TARGET_ACTION_PROBS: probs,
        }, batch_size=[n]),
    }, batch_size=[n])
    loss = FQELoss(q, gamma=1.0, hard_update_period=1)
    optimiser = torch.optim.Adam(loss.parameters(), lr=3e-3)
    for _ in range(horizon):
        for _ in range(300):
            optimiser.zero_grad()
            loss(data)["loss_qvalue"].backward()
            optimiser.step()
        loss.update_target()
    grid = torch.arange(1, horizon + 1, dtype=torch.float32)
    states = TensorDict({keys.CANDIDATES: features[:horizon], keys.TIME_LEFT: grid[:, None]}, batch_size=[horizon])
    with torch.no_grad(), loss.q_network_params.to_module(q):
        fitted = q.eval()(states)[keys.ACTION_VALUE]
    exact = torch.stack([1.0 + 0.8 * (grid - 1), 0.8 * (grid - 1)], dim=-1)
    torch.testing.assert_close(fitted, exact, atol=0.05, rtol=0.0)
    v = (probs[:horizon] * fitted).sum(-1)
    assert (v - 0.8 * grid).abs().max() < 0.05 and (v - 0.5 * grid).abs().max() > 0.5  # Q^π, not the behaviour's b
