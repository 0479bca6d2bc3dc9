"""MC, TD(0) and TD(λ) value losses against hand computations."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives.utils import ValueEstimators

from opere_rl.modules import MinEnsembleValue
from opere_rl.objectives import MCValueLoss, TD0ValueLoss, TDLambdaValueLoss

OBS = ("observation",)
B = 6


def ensemble(**kwargs) -> MinEnsembleValue:
    member = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))
    return MinEnsembleValue(member, num_members=3, in_keys=OBS, seed=0, **kwargs)


def batch() -> TensorDict:
    torch.manual_seed(1)
    terminated = torch.tensor([False, True, False, False, True, False]).unsqueeze(-1)
    truncated = torch.tensor([False, False, True, False, False, False]).unsqueeze(-1)
    return TensorDict(
        observation=torch.randn(B, 3),
        mc_return=torch.randn(B, 1),
        next=TensorDict(
            observation=torch.randn(B, 3),
            reward=torch.randn(B, 1),
            terminated=terminated,
            truncated=truncated,
            done=terminated | truncated,
            batch_size=[B],
        ),
        batch_size=[B],
    )


def member_values(net: MinEnsembleValue, obs: torch.Tensor) -> torch.Tensor:
    return torch.stack([m(obs) for m in net.members], -2)  # [B, E, 1]


def hand_targets(td: TensorDict, next_members: torch.Tensor, gamma: float) -> torch.Tensor:
    """r + gamma (1 - terminated) V_e(s') per member, [B, E, 1]; truncated steps still bootstrap."""
    not_terminated = (~td["next", "terminated"]).float().unsqueeze(-2)
    return td["next", "reward"].unsqueeze(-2) + gamma * not_terminated * next_members


@pytest.mark.parametrize(("loss_function", "vectorize"), [("l2", "loop"), ("l1", "loop"), ("l2", "vmap")])
def test_mc_loss_matches_hand_computation(loss_function: str, vectorize: str) -> None:
    net = ensemble(vectorize=vectorize)
    td = batch()
    out = MCValueLoss(net, loss_function=loss_function)(td)
    error = member_values(net, td["observation"]) - td["mc_return"].unsqueeze(-2)
    per_member = error.square() if loss_function == "l2" else error.abs()
    torch.testing.assert_close(out["loss_value"], per_member.mean(dim=(0, 2)).mean())
    estimate = member_values(net, td["observation"]).min(-2).values
    torch.testing.assert_close(out["mc_error"], (estimate - td["mc_return"]).abs().mean().detach())
    assert not out["mc_error"].requires_grad and out["loss_value"].requires_grad
    assert "state_value" not in td.keys()  # the input is not written to
    out["loss_value"].backward()
    assert all(p.grad is not None for p in net.parameters())
    assert all(m[0].weight.grad.abs().sum() > 0 for m in net.members)


def test_mc_loss_keys_and_reduction() -> None:
    net = ensemble()
    loss = MCValueLoss(net, reduction="none")
    assert set(loss.in_keys) == {"mc_return", "observation"}
    loss.set_keys(mc_return="G")
    assert set(loss.in_keys) == {"G", "observation"}
    td = batch().rename_key_("mc_return", "G")
    assert loss(td)["loss_value"].shape == (B, 1)
    loss_value, mc_error, _ = loss(observation=td["observation"], G=td["G"])  # kwargs call: the out_keys
    assert loss_value.shape == (B, 1) and mc_error.shape == ()


def test_td0_targets_bootstrap_each_member_from_itself() -> None:
    net = ensemble()
    td = batch()
    gamma = 0.9
    loss = TD0ValueLoss(net, gamma=gamma)
    with torch.no_grad():
        next_members = member_values(net, td["next", "observation"])
    expected = hand_targets(td, next_members, gamma)
    targets = loss.targets(td)
    torch.testing.assert_close(targets, expected)
    assert not targets.requires_grad
    out = loss(td)
    members = member_values(net, td["observation"])
    torch.testing.assert_close(out["loss_value"], (members - expected).square().mean())
    torch.testing.assert_close(out["td_error"], (expected - members).abs().mean().detach())


def test_td0_semi_gradient() -> None:
    net = ensemble()
    td = batch()
    TD0ValueLoss(net, gamma=0.9)(td)["loss_value"].backward()
    got = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    with torch.no_grad():
        target = hand_targets(td, member_values(net, td["next", "observation"]), 0.9)
    (member_values(net, td["observation"]) - target).square().mean().backward()
    for a, p in zip(got, net.parameters()):
        torch.testing.assert_close(a, p.grad)


def test_td0_target_in_eval_mode_and_mode_restored() -> None:
    torch.manual_seed(0)
    member = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 1))
    net = MinEnsembleValue(member, in_keys=OBS, seed=0).train()
    td = batch()
    with torch.no_grad():
        expected = hand_targets(td, member_values(net.eval(), td["next", "observation"]), 1.0)
    net.train()
    loss = TD0ValueLoss(net)
    torch.testing.assert_close(loss.targets(td), expected)
    assert all(m.training for m in net.modules())
    assert all(m[1].num_batches_tracked == 0 for m in net.members)  # the target pass touched no statistics
    loss(td)
    assert all(m[1].num_batches_tracked == 1 for m in net.members)  # only the V(s) pass did


def test_td0_value_estimator_interface_and_keys() -> None:
    net = ensemble()
    loss = TD0ValueLoss(net, gamma=0.9)
    assert loss.value_type == ValueEstimators.TD0
    assert float(loss.value_estimator.gamma) == pytest.approx(0.9)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.5)
    assert float(loss.value_estimator.gamma) == pytest.approx(0.5)
    with pytest.raises(NotImplementedError):
        loss.make_value_estimator(ValueEstimators.GAE)
    loss.set_keys(reward="r", terminated="end")
    assert ("next", "r") in loss.in_keys and ("next", "end") in loss.in_keys
    td = batch()
    td["next"].rename_key_("reward", "r").rename_key_("terminated", "end")
    assert torch.isfinite(loss(td)["loss_value"])
    assert loss.value_estimator.tensor_keys.reward == "r"


def test_td0_with_a_plain_value_network() -> None:
    """A network without a members entry counts as an ensemble of one."""
    torch.manual_seed(0)
    value = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    td = batch()
    loss = TD0ValueLoss(value, gamma=1.0)
    with torch.no_grad():
        target = td["next", "reward"] + (~td["next", "terminated"]).float() * value.module(td["next", "observation"])
    torch.testing.assert_close(loss.targets(td), target.unsqueeze(-2))
    torch.testing.assert_close(loss(td)["loss_value"], (value.module(td["observation"]) - target).square().mean())


def test_td0_targets_from_given_next_values() -> None:
    """``targets(td, next_values=...)`` uses (detached) given V(s') instead of running the network."""
    net = ensemble()
    td = batch()
    loss = TD0ValueLoss(net, gamma=0.9)
    next_members = member_values(net, td["next", "observation"])
    torch.testing.assert_close(loss.targets(td, next_values=next_members), loss.targets(td))
    given = torch.randn(B, 3, 1, requires_grad=True)
    targets = loss.targets(td, next_values=given)
    torch.testing.assert_close(targets, hand_targets(td, given.detach(), 0.9))
    assert not targets.requires_grad


@pytest.mark.parametrize("make", [lambda net: MCValueLoss(net), lambda net: TD0ValueLoss(net, gamma=0.9)])
def test_loss_mask_is_honoured(make) -> None:
    """A SliceSampler-style ("collector", "mask"): the loss over the kept steps, whatever the masked ones hold."""
    net = ensemble()
    td = batch()
    mask = torch.tensor([True, False, True, True, False, True])
    kept = make(net)(td[mask].clone())["loss_value"]
    masked = td.clone()
    masked["mc_return"][~mask] = float("nan")  # garbage where masked
    masked["next", "reward"][~mask] = float("nan")
    masked["collector", "mask"] = mask
    torch.testing.assert_close(make(net)(masked)["loss_value"], kept)


def identity_value() -> MinEnsembleValue:
    """Two members with V(x) = x for a scalar observation x (the next values are the next observations)."""
    value = MinEnsembleValue(nn.Linear(1, 1), num_members=2, in_keys=OBS, seed=0)
    with torch.no_grad():
        for member in value.members:
            member.weight.fill_(1.0)
            member.bias.zero_()
    return value


def stretch(done: list[bool], terminated: list[bool]) -> TensorDict:
    """Three consecutive steps: rewards 1, 2, 3; next observations (= next values) 10, 20, 30."""
    flag = lambda xs: torch.tensor(xs).unsqueeze(-1)  # noqa: E731
    return TensorDict(
        observation=torch.zeros(3, 1),
        next=TensorDict(observation=torch.tensor([[10.0], [20.0], [30.0]]), reward=torch.tensor([[1.0], [2.0], [3.0]]),
                        done=flag(done), terminated=flag(terminated), batch_size=[3]),
        batch_size=[3],
    )


@pytest.mark.parametrize(
    "done, terminated, expected",
    [
        # G2 = 3 + .5·30 = 18; G1 = 2 + .5(.5·20 + .5·18) = 11.5; G0 = 1 + .5(.5·10 + .5·11.5) = 6.375
        ([False, False, False], [False, False, False], [6.375, 11.5, 18.0]),
        # truncated after step 1: G1 = 2 + .5·20 = 12 (no λ-chain across the end); G0 = 1 + .5(5 + 6) = 6.5
        ([False, True, False], [False, False, False], [6.5, 12.0, 18.0]),
        # terminated after step 1: G1 = 2; G0 = 1 + .5(5 + .5·2) = 4
        ([False, True, False], [False, True, False], [4.0, 2.0, 18.0]),
    ],
)
def test_td_lambda_targets_by_hand(done, terminated, expected) -> None:
    targets = TDLambdaValueLoss(identity_value(), gamma=0.5, lmbda=0.5).targets(stretch(done, terminated))
    assert targets.shape == (3, 2, 1)
    torch.testing.assert_close(targets[:, :, 0], torch.tensor(expected).unsqueeze(-1).expand(3, 2))


def test_td_lambda_at_zero_is_td0_and_the_loss_regresses_every_step() -> None:
    value, data = ensemble(), batch()
    torch.testing.assert_close(TDLambdaValueLoss(value, gamma=0.9, lmbda=0.0).targets(data), TD0ValueLoss(value, gamma=0.9).targets(data))
    loss = TDLambdaValueLoss(value, gamma=0.9, lmbda=0.7)
    assert loss.value_type == ValueEstimators.TDLambda and loss.value_estimator.lmbda == 0.7
    out = loss(data)
    members = torch.stack([m(data["observation"]) for m in value.members], -2)
    torch.testing.assert_close(out["loss_value"], (members - loss.targets(data)).square().mean())
    with pytest.raises(ValueError, match="lmbda"):
        TDLambdaValueLoss(value, lmbda=1.5)
