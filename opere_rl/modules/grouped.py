"""Several encoders of one architecture run as one grouped network: the same outputs, one operator call per layer instead of G.

G encoders of the same MobileNetV3 structure are one network whose
convolutions have G times the channels and groups (encoder j's channels are
block j of each layer's, so block j only ever meets block j) and whose
BatchNorms have G times the features, fed the G images stacked along channels.
:func:`encode_grouped` walks the G encoders side by side and, layer by layer,
concatenates their tensors into that layer's grouped weights: the encoders
stay independent modules (their own state dicts, optimisers, checkpoints),
gradients reach each one's parameters through the concatenation, and
train-mode BatchNorm statistics are written back to each. On CPU an operator
call of a small network costs more than its arithmetic (MobileNetV3-Small at
32–64 px on one transition), so one call for the four encoders of a
2-member ensemble is what makes an online step cheap (``benchmarks/bench_speed.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models.mobilenetv3 import InvertedResidual
from torchvision.ops.misc import SqueezeExcitation

from opere_rl.modules.encoders import DepthwiseConv2d, MobileNetV3SmallEncoder, depthwise_conv2d, to_normalised_float

#: Modules without tensors of their own, applied to the grouped activations as they are (elementwise or per channel).
STATELESS = (nn.ReLU, nn.Hardswish, nn.Hardsigmoid, nn.Identity, nn.AdaptiveAvgPool2d, nn.Dropout)


def can_group(encoders: Sequence[nn.Module], images: Sequence[torch.Tensor]) -> bool:
    """Whether ``encoders`` can run as one grouped network on ``images``: two or more MobileNetV3-Small
    encoders, their images of one shape, dtype and device."""
    return (
        len(encoders) > 1
        and all(type(e) is MobileNetV3SmallEncoder for e in encoders)
        and len({(x.shape, x.dtype, x.device) for x in images}) == 1
    )


def encode_grouped(encoders: Sequence[MobileNetV3SmallEncoder], images: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """``[e(x) for e, x in zip(encoders, images)]`` in one grouped pass: each ``[..., 576]``.

    ``images``: one per encoder, ``[..., 3, H, W]`` all of one shape and dtype (uint8, or float in
    [0, 1]). Equal to the encoders run in turn up to float rounding: outputs, gradients to each
    encoder's parameters and, in train mode, each encoder's BatchNorm running statistics (none where a
    BatchNorm does not track them, as under ``torch.vmap`` in :func:`~opere_rl.modules.value.batch_statistics_only`).
    """
    features = [e.features for e in encoders]
    return _pooled(lambda x: _grouped(features, x), images, encoders[0].out_features)


def _pooled(network: Callable[[torch.Tensor], torch.Tensor], images: Sequence[torch.Tensor],
            width_out: int) -> list[torch.Tensor]:
    """The G ``images`` ``[..., 3, H, W]`` normalised and stacked along channels ``[N, G·3, H, W]``, through the grouped
    feature ``network``, globally average-pooled and split back into each encoder's features ``[..., width_out]``."""
    batch_shape, (height, width) = images[0].shape[:-3], images[0].shape[-2:]
    x = torch.cat([to_normalised_float(image.reshape(-1, 3, height, width)) for image in images], dim=1)
    x = network(x).mean(dim=(-2, -1))
    return [f.reshape(*batch_shape, width_out) for f in x.split(width_out, dim=1)]


def encode_images(encoders: Sequence[nn.Module], images: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """Each image through its own encoder: one grouped pass where :func:`can_group`, else in turn."""
    if can_group(encoders, images):
        return encode_grouped(encoders, images)
    return [encoder(image) for encoder, image in zip(encoders, images)]


def _cat(tensors: list[torch.Tensor | None]) -> torch.Tensor | None:
    return None if tensors[0] is None else torch.cat(tensors)


def _grouped(modules: list[nn.Module], x: torch.Tensor) -> torch.Tensor:
    """The G parallel ``modules`` (one structure) applied as one grouped layer to ``x`` ``[N, G·C, H, W]``."""
    m, groups = modules[0], len(modules)
    if isinstance(m, nn.Conv2d):
        weight, bias = _cat([k.weight for k in modules]), _cat([k.bias for k in modules])
        conv = depthwise_conv2d if isinstance(m, DepthwiseConv2d) else F.conv2d
        return conv(x, weight, bias, m.stride, m.padding, m.dilation, m.groups * groups)
    if isinstance(m, nn.BatchNorm2d):
        return _grouped_batch_norm(modules, x)
    if isinstance(m, InvertedResidual):
        out = _grouped([k.block for k in modules], x)
        return out + x if m.use_res_connect else out
    if isinstance(m, SqueezeExcitation):
        scale = m.avgpool(x)
        scale = m.activation(_grouped([k.fc1 for k in modules], scale))
        scale = m.scale_activation(_grouped([k.fc2 for k in modules], scale))
        return scale * x
    if isinstance(m, nn.Sequential) and type(m).forward is nn.Sequential.forward:  # Conv2dNormActivation too
        for layer in zip(*(k.children() for k in modules)):
            x = _grouped(list(layer), x)
        return x
    if isinstance(m, STATELESS):
        return m(x)
    raise TypeError(f"cannot run {type(m).__name__} grouped")


def _grouped_batch_norm(norms: list[nn.BatchNorm2d], x: torch.Tensor) -> torch.Tensor:
    """``nn.BatchNorm2d.forward`` of G BatchNorms at once (their tensors concatenated), each one's running
    statistics and batch count updated as its own forward would."""
    m = norms[0]
    factor = 0.0 if m.momentum is None else m.momentum
    if m.training and m.track_running_stats:
        for norm in norms:
            norm.num_batches_tracked.add_(1)
        if m.momentum is None:  # a cumulative average
            factor = 1.0 / float(m.num_batches_tracked)
    tracked = not m.training or m.track_running_stats
    mean = _cat([n.running_mean for n in norms]) if tracked else None
    var = _cat([n.running_var for n in norms]) if tracked else None
    batch_stats = m.training or mean is None
    out = F.batch_norm(x, mean, var, _cat([n.weight for n in norms]), _cat([n.bias for n in norms]),
                       batch_stats, factor, m.eps)
    if batch_stats and mean is not None:  # F.batch_norm updated the concatenated statistics in place
        with torch.no_grad():
            for norm, block_mean, block_var in zip(norms, mean.chunk(len(norms)), var.chunk(len(norms))):
                norm.running_mean.copy_(block_mean)
                norm.running_var.copy_(block_var)
    return out


class FrozenGroupedEncoders:
    """:func:`encode_grouped` for G encoders whose tensors do not change, in eval mode, without gradient: each
    layer's grouped weights are concatenated once and the walk over the G networks is done once, into a flat
    list of operator calls. The same outputs as :func:`encode_grouped` to the last bit (the same operators on
    the same tensors); stale once any encoder's parameters or statistics change (build a new one then).

    ``__call__(images)``: as :func:`encode_grouped` (one image ``[..., 3, H, W]`` per encoder, all of one shape).
    """

    def __init__(self, encoders: Sequence[MobileNetV3SmallEncoder]):
        if not (len(encoders) > 1 and all(type(e) is MobileNetV3SmallEncoder for e in encoders)):
            raise TypeError("FrozenGroupedEncoders needs two or more MobileNetV3SmallEncoder")
        if any(m.training for e in encoders for m in e.modules()):
            raise ValueError("FrozenGroupedEncoders needs encoders in eval mode")
        with torch.no_grad():
            self._layers = _frozen([e.features for e in encoders])
        self.width_out = encoders[0].out_features

    def __call__(self, images: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        with torch.no_grad():
            return _pooled(lambda x: _run(self._layers, x), images, self.width_out)


Layer = Callable[[torch.Tensor], torch.Tensor]


def _frozen(modules: list[nn.Module]) -> list[Layer]:
    """:func:`_grouped` of the G parallel ``modules`` (eval mode) as a list of calls on the grouped activations."""
    m, groups = modules[0], len(modules)
    if isinstance(m, nn.Conv2d):
        weight = _cat([k.weight.detach() for k in modules])
        bias = _cat([None if k.bias is None else k.bias.detach() for k in modules])
        conv = depthwise_conv2d if isinstance(m, DepthwiseConv2d) else F.conv2d
        stride, padding, dilation, conv_groups = m.stride, m.padding, m.dilation, m.groups * groups
        return [lambda x: conv(x, weight, bias, stride, padding, dilation, conv_groups)]
    if isinstance(m, nn.BatchNorm2d):
        mean, var = _cat([n.running_mean for n in modules]), _cat([n.running_var for n in modules])
        weight, bias = _cat([n.weight.detach() for n in modules]), _cat([n.bias.detach() for n in modules])
        factor, eps = 0.0 if m.momentum is None else m.momentum, m.eps
        batch_stats = mean is None  # eval mode without running statistics normalises with the batch's, as _grouped does
        return [lambda x: F.batch_norm(x, mean, var, weight, bias, batch_stats, factor, eps)]
    if isinstance(m, InvertedResidual):
        block = _frozen([k.block for k in modules])
        if not m.use_res_connect:
            return block
        return [lambda x: _run(block, x) + x]
    if isinstance(m, SqueezeExcitation):
        fc1, fc2 = _frozen([k.fc1 for k in modules]), _frozen([k.fc2 for k in modules])
        pool, activation, scale_activation = m.avgpool, m.activation, m.scale_activation
        return [lambda x: scale_activation(_run(fc2, activation(_run(fc1, pool(x))))) * x]
    if isinstance(m, nn.Sequential) and type(m).forward is nn.Sequential.forward:
        return [call for layer in zip(*(k.children() for k in modules)) for call in _frozen(list(layer))]
    if isinstance(m, STATELESS):
        return [m]
    raise TypeError(f"cannot run {type(m).__name__} grouped")


def _run(layers: list[Layer], x: torch.Tensor) -> torch.Tensor:
    for layer in layers:
        x = layer(x)
    return x
