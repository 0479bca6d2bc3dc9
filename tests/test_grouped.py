"""Grouped encoders against the encoders run in turn: outputs, gradients and BatchNorm statistics, in the default
ensemble, under TorchRL's vmap and in the online adapter."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives.value import TD0Estimator

from opere_rl.modules import MobileNetV3SmallEncoder, make_value_ensemble
from opere_rl.modules.grouped import can_group, encode_grouped
from opere_rl.online import OnlineTDAdapter


def images(shape, px, generator, dtype=torch.uint8):
    """uint8 camera-like images, or float ones in [0, 1] of ``dtype`` (float64 for the exact comparisons)."""
    if dtype == torch.uint8:
        return torch.randint(0, 256, (*shape, 3, px, px), dtype=torch.uint8, generator=generator)
    return torch.rand(*shape, 3, px, px, dtype=dtype, generator=generator)


@pytest.mark.parametrize("momentum", [0.01, None])
def test_encode_grouped_equals_each_encoder(momentum):
    """Four MobileNetV3-Small encoders at 32 px, float64, train mode (BatchNorm momentum 0.01 as torchvision's, or None:
    the cumulative average of precise BN) then eval mode: the grouped pass gives each encoder's features, its
    parameters' gradients and its running statistics and batch count."""
    torch.manual_seed(0)
    encoders = [MobileNetV3SmallEncoder().double() for _ in range(4)]
    for e in encoders:
        for m in e.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.momentum = momentum
    reference = copy.deepcopy(encoders)
    g = torch.Generator().manual_seed(1)
    inputs = [images((2, 3), 32, g, torch.float64) for _ in range(4)]
    assert can_group(encoders, inputs)
    for train in (True, True, False):
        for e, r in zip(encoders, reference):
            e.train(train)
            r.train(train)
        grouped = encode_grouped(encoders, inputs)
        each = [r(x) for r, x in zip(reference, inputs)]
        for a, b in zip(grouped, each):
            assert a.shape == (2, 3, 576)
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    weights = torch.randn(4, 576, dtype=torch.float64, generator=g)
    sum((f * w).sum() for f, w in zip(grouped, weights)).backward()
    sum((f * w).sum() for f, w in zip(each, weights)).backward()
    for e, r in zip(encoders, reference):
        for (name, p), q in zip(e.named_parameters(), r.parameters()):
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-8, atol=1e-10, msg=name)
        for (name, a), b in zip(e.named_buffers(), r.buffers()):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=name)
    assert int(encoders[0].features[0][1].num_batches_tracked) == 2


def test_can_group_needs_one_image_shape():
    encoders = [MobileNetV3SmallEncoder(), MobileNetV3SmallEncoder()]
    g = torch.Generator().manual_seed(0)
    assert not can_group(encoders, [images((1,), 32, g), images((1,), 64, g)])
    assert not can_group(encoders[:1], [images((1,), 32, g)])


def ensemble_pair():
    """The default finite-horizon ensemble (float64, a residual head that is not zero) run in turn and grouped."""
    loop = make_value_ensemble(2, horizon=20, hidden=32, seed=0).double()
    for member in loop.members:
        torch.nn.init.normal_(member.residual.head[-1].weight, 0, 0.1)
    grouped = copy.deepcopy(loop)
    grouped.vectorize = "grouped"
    assert grouped.groupable
    return loop, grouped


def state(batch, px, generator, time_left=10.0, dtype=torch.float64):
    return TensorDict(pixels=images((batch,), px, generator, dtype), map_image=images((batch,), px, generator, dtype),
                      time_left=torch.full((batch, 1), time_left, dtype=torch.float64 if dtype == torch.float64 else torch.float32),
                      batch_size=[batch])


def test_grouped_ensemble_equals_loop():
    loop, grouped = ensemble_pair()
    td = state(5, 32, torch.Generator().manual_seed(2))
    for train in (True, False):
        a, b = loop.train(train)(td.clone()), grouped.train(train)(td.clone())
        for key in ("state_value", "state_value_members", "state_value_std"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-10, atol=1e-10)
    a["state_value"].sum().backward()
    b["state_value"].sum().backward()
    for (name, p), q in zip(loop.named_parameters(), grouped.parameters()):
        if p.grad is None:
            assert q.grad is None, name
        else:
            torch.testing.assert_close(q.grad, p.grad, rtol=1e-8, atol=1e-10, msg=name)


def test_grouped_ensemble_under_torchrl_td0_estimator():
    """TorchRL's TD0Estimator calls the value network under torch.vmap over (s, s'): the grouped ensemble's
    advantages equal the loop's, in train mode (batch statistics) and eval mode."""
    loop, grouped = ensemble_pair()
    g = torch.Generator().manual_seed(3)
    td = state(4, 32, g)
    td["next"] = state(4, 32, g, time_left=9.0).update(
        {"reward": torch.ones(4, 1, dtype=torch.float64), "done": torch.zeros(4, 1, dtype=torch.bool),
         "terminated": torch.zeros(4, 1, dtype=torch.bool)})
    for train in (True, False):
        a = TD0Estimator(gamma=1.0, value_network=loop.train(train))(td.clone())["advantage"]
        b = TD0Estimator(gamma=1.0, value_network=grouped.train(train))(td.clone())["advantage"]
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)


def test_online_adapter_grouped_steps_like_the_loop():
    """The adapter's copy runs grouped by default; over a stream of 6 transitions (weights moving) its predictions
    follow the loop's (grouped=False) up to float32 rounding. The learning rate is small because Adam turns the
    rounding noise of a gradient that is 0 in exact arithmetic into a full step of either sign."""
    offline = make_value_ensemble(2, horizon=20, hidden=32, seed=0).eval()
    for member in offline.members:
        torch.nn.init.normal_(member.residual.head[-1].weight, 0, 0.1)
    grouped, loop = OnlineTDAdapter(offline, lr=1e-5), OnlineTDAdapter(offline, lr=1e-5, grouped=False)
    assert grouped.module.vectorize == "grouped" and loop.module.vectorize == "loop"
    g = torch.Generator().manual_seed(4)
    for t in range(6):
        s, s_next = state(1, 32, g, 20.0 - t, torch.uint8), state(1, 32, g, 19.0 - t, torch.uint8)
        flag = torch.zeros(1, 1, dtype=torch.bool)
        s["next"] = s_next.update({"reward": torch.ones(1, 1), "done": flag, "terminated": flag})
        torch.testing.assert_close(grouped.step(s), loop.step(s), rtol=1e-4, atol=1e-4)
    assert grouped.skipped == loop.skipped == 0
    assert any(not torch.equal(p, q) for p, q in zip(grouped.module.parameters(), offline.parameters()))


def test_frozen_grouped_encoders_equal_the_grouped_pass_to_the_last_bit():
    """The default ensemble's four encoders in eval mode at 32 px, their BatchNorm statistics estimated on images as a
    trained module's are: the frozen plan (weights concatenated once) gives encode_grouped's features exactly, at
    batch 1 and [2, 3]; encoders in train mode are refused."""
    from opere_rl.modules.grouped import FrozenGroupedEncoders
    from opere_rl.training import recalibrate_batchnorm

    value = make_value_ensemble(2, horizon=20, hidden=32, seed=0)
    g = torch.Generator().manual_seed(5)
    calibration = TensorDict(pixels=images((32,), 32, g), map_image=images((32,), 32, g), time_left=torch.ones(32, 1),
                             batch_size=[32])
    recalibrate_batchnorm(value, calibration, value.in_keys, batch_size=16, seed=0)
    encoders = [e for m in value.members for e in m.image_encoders]
    frozen = FrozenGroupedEncoders(encoders)
    for shape in ((1,), (2, 3)):
        inputs = [images(shape, 32, g) for _ in encoders]
        with torch.no_grad():
            expected = encode_grouped(encoders, inputs)
        for a, b in zip(frozen(inputs), expected):
            assert a.shape == (*shape, 576) and torch.equal(a, b)
    with pytest.raises(ValueError, match="eval mode"):
        FrozenGroupedEncoders([e.train() for e in encoders])
    with pytest.raises(TypeError, match="two or more"):
        FrozenGroupedEncoders(encoders[:1])
