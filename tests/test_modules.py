"""Value modules: DualEncoderValueNet, MinEnsembleValue (loop / vmap), TorchRL drop-in use."""

from __future__ import annotations

import pytest
import torch
import torchvision
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import TD0Estimator

from opere_rl.errors import OpereError
from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue, eval_mode, imagenet_checkpoint_path

OBS = ("observation",)


def mlp() -> nn.Module:
    return nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 1))


def bn_conv() -> nn.Module:
    """A small conv member with BatchNorm (as MobileNetV3 has), for loop/vmap equivalence."""
    return nn.Sequential(
        nn.Conv2d(3, 4, 3, stride=2), nn.BatchNorm2d(4), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(-3), nn.Linear(4, 1),
    )


def images(batch: tuple[int, ...], size: int = 32, dtype: torch.dtype = torch.uint8) -> torch.Tensor:
    if dtype == torch.uint8:
        return torch.randint(0, 256, (*batch, 3, size, size), dtype=torch.uint8)
    return torch.rand(*batch, 3, size, size)


def grads(module: nn.Module) -> list[torch.Tensor]:
    return [p.grad for p in module.parameters()]


def test_dual_encoder_ensemble_forward_backward_32px() -> None:
    torch.manual_seed(0)
    ensemble = MinEnsembleValue(DualEncoderValueNet(hidden=16), num_members=2, seed=0)
    td = TensorDict(pixels=images((3,)), map_image=images((3,), dtype=torch.float32), batch_size=[3])
    out = ensemble(td)
    assert out is td
    assert td["state_value"].shape == (3, 1)
    assert td["state_value_members"].shape == (3, 2, 1)
    assert td["state_value_std"].shape == (3, 1)
    torch.testing.assert_close(td["state_value"], td["state_value_members"].min(-2).values)
    td["state_value"].sum().backward()
    # the min picks members per sample; every member's head gets a gradient from somewhere over the batch
    heads = [m.head[0].weight.grad for m in ensemble.members]
    assert all(g is not None and torch.isfinite(g).all() for g in heads)
    assert sum(g.abs().sum() > 0 for g in heads) >= 1


def test_map_only_subset_and_any_batch_shape() -> None:
    torch.manual_seed(0)
    net = DualEncoderValueNet(hidden=16, inputs=("map_image",))
    ensemble = MinEnsembleValue(net, in_keys=("map_image",), seed=0)
    td = TensorDict(map_image=images((2,)), batch_size=[2])
    ensemble(td)["state_value_members"].sum().backward()
    assert td["state_value"].shape == (2, 1)
    assert all(m.encoders[0].features[0][0].weight.grad is not None for m in ensemble.members)
    with torch.no_grad(), eval_mode(net):
        assert net(images((2, 3))).shape == (2, 3, 1)
        uint8 = images((1,))
        torch.testing.assert_close(net(uint8), net(uint8.float() / 255))


def test_pretrained_from_hub_cache_only(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    expected = tmp_path / "checkpoints" / "mobilenet_v3_small-047dcff4.pth"
    assert imagenet_checkpoint_path() == expected
    with pytest.raises(OpereError, match=str(expected)):
        DualEncoderValueNet(pretrained=True, inputs=("map_image",))
    expected.parent.mkdir()
    reference = torchvision.models.mobilenet_v3_small(weights=None)
    torch.save(reference.state_dict(), expected)
    net = DualEncoderValueNet(pretrained=True, hidden=8)
    for encoder in net.encoders:
        torch.testing.assert_close(encoder.features[0][0].weight, reference.features[0][0].weight)
    # independent members keep the pretrained encoders and get their own heads
    ensemble = MinEnsembleValue(net, seed=0)
    a, b = ensemble.members
    torch.testing.assert_close(a.encoders[1].features[3].block[0][0].weight, reference.features[3].block[0][0].weight)
    assert not torch.equal(a.head[0].weight, b.head[0].weight)


def test_pretrained_from_file(tmp_path) -> None:
    source = DualEncoderValueNet(inputs=("pixels",), hidden=8)
    path = tmp_path / "encoder.pth"
    torch.save(source.encoders[0].state_dict(), path)
    net = DualEncoderValueNet(pretrained=str(path), inputs=("pixels",), hidden=8)
    torch.testing.assert_close(net.encoders[0].state_dict(), source.encoders[0].state_dict())
    with pytest.raises(OpereError, match="does not exist"):
        DualEncoderValueNet(pretrained=str(tmp_path / "missing.pth"))
    torch.save(nn.Linear(2, 2).state_dict(), tmp_path / "linear.pth")
    with pytest.raises(OpereError, match="linear.pth"):
        DualEncoderValueNet(pretrained=str(tmp_path / "linear.pth"))
    torch.save({"features.0.0.weight": torch.zeros(1)}, tmp_path / "partial.pth")
    with pytest.raises(OpereError, match="do not match"):
        DualEncoderValueNet(pretrained=str(tmp_path / "partial.pth"))


def test_members_are_independent() -> None:
    torch.manual_seed(0)
    from_module = MinEnsembleValue(mlp(), num_members=3, in_keys=OBS, seed=5)
    weights = [m[0].weight for m in from_module.members]
    assert not torch.equal(weights[0], weights[1]) and not torch.equal(weights[1], weights[2])
    same_seed = MinEnsembleValue(mlp(), num_members=3, in_keys=OBS, seed=5)
    for a, b in zip(from_module.parameters(), same_seed.parameters()):
        assert torch.equal(a, b)
    from_factory = MinEnsembleValue(mlp, num_members=2, in_keys=OBS)
    assert not torch.equal(from_factory.members[0][0].weight, from_factory.members[1][0].weight)
    td = TensorDict(observation=torch.randn(4, 3), batch_size=[4])
    expected = torch.stack([m(td["observation"]) for m in from_module.members], -2)
    torch.testing.assert_close(from_module.member_values(td), expected)
    assert "state_value" not in td.keys()
    value, members, std = from_module(observation=td["observation"])  # the tensor interface
    torch.testing.assert_close(members, from_module.member_values(td))


@pytest.mark.parametrize("member", [mlp, bn_conv])
def test_loop_and_vmap_agree(member) -> None:
    torch.manual_seed(0)
    loop = MinEnsembleValue(member(), in_keys=OBS, vectorize="loop", seed=3)
    vmap = MinEnsembleValue(member(), in_keys=OBS, vectorize="vmap", seed=3)
    shape = (4, 3, 9, 9) if member is bn_conv else (4, 3)
    td = TensorDict(observation=torch.randn(*shape), batch_size=[4])
    for module in (loop, vmap):  # a train step: forward, backward
        module(td)["state_value_members"].square().sum().backward()
        assert td["state_value_members"].shape == (4, 2, 1)
    for a, b in zip(loop.buffers(), vmap.buffers()):  # BatchNorm running statistics
        torch.testing.assert_close(a, b)
    for a, b in zip(grads(loop), grads(vmap)):
        torch.testing.assert_close(a, b)
    with torch.no_grad():
        torch.testing.assert_close(loop.eval()(td.clone())["state_value"], vmap.eval()(td.clone())["state_value"])


def test_vmap_with_mobilenet() -> None:
    torch.manual_seed(0)
    net = DualEncoderValueNet(hidden=8, inputs=("map_image",))
    loop = MinEnsembleValue(net, in_keys=("map_image",), vectorize="loop", seed=1)
    vmap = MinEnsembleValue(net, in_keys=("map_image",), vectorize="vmap", seed=1)
    td = TensorDict(map_image=images((2,)), batch_size=[2])
    outs = [m(td.clone())["state_value_members"] for m in (loop, vmap)]
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-3, atol=1e-4)  # batched and per-member convolutions round apart
    for a, b in zip(loop.buffers(), vmap.buffers()):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("vectorize", ["loop", "vmap"])
def test_td0_estimator_value_network(vectorize: str) -> None:
    torch.manual_seed(0)
    ensemble = MinEnsembleValue(mlp(), in_keys=OBS, vectorize=vectorize, seed=0)
    gamma = 0.9
    obs, next_obs = torch.randn(2, 5, 3)
    reward = torch.randn(5, 1)
    terminated = torch.tensor([[False], [True], [False], [False], [True]])
    done = terminated | torch.tensor([[False], [False], [True], [False], [False]])  # step 2 truncated
    td = TensorDict(
        observation=obs,
        next=TensorDict(observation=next_obs, reward=reward, done=done, terminated=terminated, batch_size=[5]),
        batch_size=[5],
    )
    TD0Estimator(gamma=gamma, value_network=ensemble)(td)
    with torch.no_grad():
        value_next = torch.stack([m(next_obs) for m in ensemble.members]).min(0).values
        value = torch.stack([m(obs) for m in ensemble.members]).min(0).values
    expected = reward + gamma * (~terminated).float() * value_next
    torch.testing.assert_close(td["value_target"], expected)
    torch.testing.assert_close(td["advantage"], expected - value)


def test_td0_estimator_with_batchnorm_members_in_eval_mode() -> None:
    """Estimators vmap over (s, s'): BatchNorm members run there in eval mode."""
    torch.manual_seed(0)
    ensemble = MinEnsembleValue(bn_conv(), in_keys=OBS, seed=0).eval()
    flags = torch.zeros(3, 1, dtype=torch.bool)
    obs, next_obs = torch.randn(2, 3, 3, 9, 9)
    td = TensorDict(
        observation=obs,
        next=TensorDict(observation=next_obs, reward=torch.ones(3, 1), done=flags, terminated=flags, batch_size=[3]),
        batch_size=[3],
    )
    TD0Estimator(gamma=0.5, value_network=ensemble)(td)
    with torch.no_grad():
        value_next = torch.stack([m(next_obs) for m in ensemble.members]).min(0).values
    torch.testing.assert_close(td["value_target"], 1 + 0.5 * value_next)


def test_clip_ppo_critic_gets_gradients() -> None:
    torch.manual_seed(0)
    n_obs, n_act, batch = 3, 4, 6
    actor = ProbabilisticActor(
        TensorDictModule(nn.Linear(n_obs, n_act), in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    critic = MinEnsembleValue(mlp(), in_keys=OBS, seed=0)
    td = TensorDict(observation=torch.randn(batch, n_obs), batch_size=[batch])
    with torch.no_grad():
        actor(td)
    td.set("advantage", torch.randn(batch, 1))
    td.set("value_target", torch.randn(batch, 1))
    loss = ClipPPOLoss(actor, critic)
    out = loss(td)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    for member in critic.members:
        assert all(p.grad is not None for p in member.parameters())
    assert sum(p.grad.abs().sum() for p in critic.parameters()) > 0


class CountingTrain(nn.Linear):
    """A submodule whose own ``train()`` does more than set the flag (counts its calls)."""

    calls = 0

    def train(self, mode: bool = True) -> CountingTrain:
        type(self).calls += 1
        return super().train(mode)


def test_eval_mode_switches_every_submodule_off_and_restores_each_ones_mode() -> None:
    """Inside: every submodule in eval mode. After: each back to its own mode (a mix of train and eval), on the
    plain path (only the training ones switched) and where a submodule overrides ``train()`` (which then runs)."""
    for override in (False, True):
        CountingTrain.calls = 0
        net = nn.Sequential(nn.Linear(2, 2), nn.Sequential(nn.BatchNorm1d(2), CountingTrain(2, 1) if override else nn.Linear(2, 1)))
        net[1][0].eval()
        before = [m.training for m in net.modules()]
        assert before == [True, True, True, False, True]
        with eval_mode(net) as inside:
            assert inside is net and not any(m.training for m in net.modules())
        assert [m.training for m in net.modules()] == before
        assert CountingTrain.calls == (1 if override else 0)  # net.eval() ran the override once
        net.eval()
        with eval_mode(net):
            assert not any(m.training for m in net.modules())
        assert not any(m.training for m in net.modules())
