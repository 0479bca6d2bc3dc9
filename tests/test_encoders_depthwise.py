"""DepthwiseConv2d against nn.Conv2d: the same outputs and gradients on the maps MobileNetV3-Small meets,
by each of its three paths (the one-tap product, the dense per-channel matrix, the convolution)."""

import copy

import pytest
import torch
import torchvision
from torch import nn

import opere_rl.modules.encoders as encoders
from opere_rl.modules.encoders import (
    DepthwiseConv2d,
    MobileNetV3SmallEncoder,
    dense_depthwise_pays,
    reachable_taps,
    tap_selector,
    to_normalised_float,
)


def path_taken(batch: int, size: int, kernel: int, stride: int) -> str:
    """Which of depthwise_conv2d's paths a map of ``size`` × ``size`` takes, by its own rules."""
    top, bottom = reachable_taps(size, kernel, 1, kernel // 2)
    if stride == 1 and top == bottom:
        return "product"
    return "dense" if dense_depthwise_pays(batch, size, size, (kernel, kernel), backward=True) else "conv"


@pytest.mark.parametrize("batch,size", [(3, 1), (3, 2), (3, 3), (3, 4), (3, 7), (1, 4), (4, 4), (8, 7), (8, 8), (8, 9)])
@pytest.mark.parametrize("kernel,stride", [(3, 1), (5, 1), (3, 2), (5, 2)])
def test_depthwise_matches_conv2d(batch, size, kernel, stride, monkeypatch):
    torch.manual_seed(size * 10 + kernel + stride + batch)
    conv = nn.Conv2d(6, 6, kernel, stride, kernel // 2, groups=6, bias=True)
    fast = DepthwiseConv2d.like(copy.deepcopy(conv))
    x = torch.randn(batch, 6, size, size, dtype=torch.float64, requires_grad=True)
    x_fast = x.detach().clone().requires_grad_(True)
    conv, fast = conv.double(), fast.double()
    y = conv(x)
    calls, conv2d = [], torch.nn.functional.conv2d
    monkeypatch.setattr(encoders.F, "conv2d", lambda *a: calls.append(a) or conv2d(*a))
    y_fast = fast(x_fast)
    monkeypatch.undo()
    assert bool(calls) == (path_taken(batch, size, kernel, stride) == "conv")
    torch.testing.assert_close(y_fast, y, rtol=0, atol=1e-12)
    grad = torch.randn_like(y)
    y.backward(grad)
    y_fast.backward(grad)
    torch.testing.assert_close(x_fast.grad, x.grad, rtol=0, atol=1e-12)
    torch.testing.assert_close(fast.weight.grad, conv.weight.grad, rtol=0, atol=1e-12)
    torch.testing.assert_close(fast.bias.grad, conv.bias.grad, rtol=0, atol=1e-12)


def test_the_paths_cover_the_cases():
    """The parametrised cases above meet every path, the dense one at strides 1 and 2 and both kernels."""
    assert path_taken(3, 1, 5, 1) == "product"
    assert {path_taken(3, 2, k, s) for k in (3, 5) for s in (1, 2)} == {"dense"}
    assert path_taken(8, 8, 5, 2) == path_taken(4, 4, 5, 1) == "dense"
    assert path_taken(8, 9, 5, 1) == path_taken(1, 4, 5, 1) == path_taken(8, 8, 3, 1) == "conv"


def test_forward_alone_keeps_the_convolution_where_its_forward_is_the_faster(monkeypatch):
    """A 4 × 4 map with a 5 × 5 kernel at batch 8: the matrix when a backward pass follows, the convolution
    under no_grad; the same values either way."""
    torch.manual_seed(0)
    fast = DepthwiseConv2d.like(nn.Conv2d(6, 6, 5, 1, 2, groups=6)).double()
    x = torch.randn(8, 6, 4, 4, dtype=torch.float64)
    calls, conv2d = [], torch.nn.functional.conv2d
    monkeypatch.setattr(encoders.F, "conv2d", lambda *a: calls.append(a) or conv2d(*a))
    with torch.no_grad():
        alone = fast(x)
    assert len(calls) == 1
    trained = fast(x)
    assert len(calls) == 1 and trained.requires_grad
    torch.testing.assert_close(trained.detach(), alone, rtol=0, atol=1e-12)


def test_a_selector_first_made_under_inference_mode_serves_training():
    """The cached selector of a shape first met in inference mode (the recipe's predictions) is an ordinary
    tensor: a later training pass through the same shape backpropagates."""
    encoders.tap_selector.cache_clear()
    fast = DepthwiseConv2d.like(nn.Conv2d(6, 6, 5, 1, 2, groups=6))
    x = torch.randn(2, 6, 2, 2)
    with torch.inference_mode():
        fast(x)
    fast(x).sum().backward()
    assert fast.weight.grad is not None and fast.weight.grad.abs().sum() > 0


def test_dense_matrix_by_hand():
    """A 3 × 3 kernel (padding 1) on a 2 × 2 map: output (0, 0) meets the kernel's lower right 2 × 2 taps,
    output (1, 1) its upper left ones; at stride 2 only output (0, 0) remains."""
    w = torch.arange(1.0, 10.0).reshape(1, 9)  # taps (a, b) row-major: w[a, b] = 3a + b + 1
    matrix = (w @ tap_selector(2, 2, (3, 3), (1, 1), (1, 1), torch.float32, torch.device("cpu"))).reshape(4, 4)
    # rows: outputs (0,0) (0,1) (1,0) (1,1); columns: inputs likewise; entry: the tap w[p - i + 1, q - j + 1]
    expected = torch.tensor([[5.0, 6, 8, 9], [4, 5, 7, 8], [2, 3, 5, 6], [1, 2, 4, 5]])
    torch.testing.assert_close(matrix, expected, rtol=0, atol=0)
    strided = (w @ tap_selector(2, 2, (3, 3), (2, 2), (1, 1), torch.float32, torch.device("cpu"))).reshape(1, 4)
    torch.testing.assert_close(strided, expected[:1], rtol=0, atol=0)


def test_reachable_taps_by_hand():
    # a 5-tap kernel with padding 2 at stride 1: a 1-wide axis meets only the centre, a 2-wide one taps 1..3
    assert reachable_taps(1, 5, 1, 2) == (2, 2)
    assert reachable_taps(2, 5, 1, 2) == (1, 3)
    assert reachable_taps(8, 5, 1, 2) == (0, 4)
    # stride 2 on a 2-wide axis: one output, at input 0, taps 2..3 (input 0 and 1)
    assert reachable_taps(2, 5, 2, 2) == (2, 3)


@pytest.mark.parametrize("px", [32, 64])
def test_encoder_equals_torchvision_features(px):
    """The encoder (its depthwise convolutions DepthwiseConv2d) and torchvision's own MobileNetV3-Small
    features, with the same weights, agree in train and eval mode, gradients included."""
    encoder = MobileNetV3SmallEncoder().double()
    assert sum(isinstance(m, DepthwiseConv2d) for m in encoder.modules()) == 11
    reference = torchvision.models.mobilenet_v3_small(weights=None).features.double()
    reference.load_state_dict(encoder.features.state_dict())
    images = torch.rand(4, 3, px, px, dtype=torch.float64)
    for train in (True, False):
        encoder.train(train)
        reference.train(train)
        ours = encoder(images)
        theirs = reference(to_normalised_float(images)).mean(dim=(-2, -1))
        torch.testing.assert_close(ours, theirs, rtol=1e-10, atol=1e-10)
    ours.square().sum().backward()
    theirs.square().sum().backward()
    for (name, p), q in zip(encoder.features.named_parameters(), reference.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-8, atol=1e-10, msg=name)

