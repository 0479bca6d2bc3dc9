"""Image encoders for the value networks: torchvision MobileNetV3-Small feature extractors.

Images arrive as uint8 ``[..., 3, H, W]`` (converted to float and scaled to
[0, 1]) or float ``[..., 3, H, W]`` already in [0, 1]; both are normalised
with the ImageNet mean and std inside the encoder.

Pretrained weights are read from local files only (no download):
``pretrained=True`` loads torchvision's ImageNet checkpoint from the torch hub
cache (:func:`imagenet_checkpoint_path`), ``pretrained="file.pth"`` loads a
local state dict (a whole torchvision MobileNetV3-Small or an encoder's own;
the ``features.*`` entries are used).
"""

from __future__ import annotations

import functools
from os import PathLike
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from opere_rl.errors import OpereError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Encoder names :func:`build_encoder` knows, with their feature size.
ENCODER_FEATURES = {"mobilenet_v3_small": 576}

Pretrained = bool | str | PathLike


def imagenet_checkpoint_path() -> Path:
    """Where torchvision's MobileNetV3-Small ImageNet weights must lie: ``torch.hub.get_dir()/checkpoints/<file>``."""
    url = torchvision.models.MobileNet_V3_Small_Weights.IMAGENET1K_V1.url
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(url).name


def to_normalised_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images (0..255) or float images (0..1) ``[..., 3, H, W]`` -> ImageNet-normalised float32."""
    if images.dtype == torch.uint8:
        images = images.float() / 255.0
    elif not images.is_floating_point():
        raise TypeError(f"expected uint8 or floating-point images, got {images.dtype}")
    mean = images.new_tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = images.new_tensor(IMAGENET_STD).view(3, 1, 1)
    return (images - mean) / std


def reachable_taps(size: int, kernel: int, stride: int, padding: int) -> tuple[int, int]:
    """The first and last kernel taps (0..kernel-1) that meet the input anywhere on a ``size``-long axis
    (zero padding ``padding`` each side, ``stride``): the taps outside them only ever multiply padding."""
    out = conv_output_size(size, kernel, stride, padding)
    return max(0, padding - (out - 1) * stride), min(kernel - 1, padding + size - 1)


def conv_output_size(size: int, kernel: int, stride: int, padding: int) -> int:
    """The output length of a convolution along an axis of ``size`` (zero padding ``padding`` each side, dilation 1)."""
    return (size + 2 * padding - kernel) // stride + 1


def dense_depthwise_pays(batch: int, height: int, width: int, kernel: tuple[int, int], backward: bool) -> bool:
    """Whether a depthwise convolution of ``batch`` maps ``height`` × ``width`` runs faster as each channel's dense
    matrix (:func:`tap_selector`) than as oneDNN's convolution on one CPU thread, forward alone or (``backward``)
    with its backward pass. oneDNN's forward pass is fast, its backward pass slow on small maps, with 5 × 5
    kernels most of all. Measured on MobileNetV3-Small's layers at 32 and 64 px (``benchmarks/bench_depthwise.py``):

    - maps of at most 4 pixels: the matrix always (forward and backward 3.5–27 × at batch 1–64; forward
      alone 0.9–71 ×);
    - with a backward pass and 5 × 5 or larger kernels, maps of at most 16 pixels from batch 2 (1.5–14 ×;
      0.6–1.4 × at batch 1) and of at most 64 pixels from batch 8 (3.5–4.2 × at 8 × 8, batch 32–64);
    - otherwise the convolution (the matrix 0.02–0.7 × there, and forward alone 0.2–0.9 × on the 16- and
      64-pixel maps).
    """
    pixels, taps = height * width, kernel[0] * kernel[1]
    if pixels <= 4:
        return True
    return backward and taps >= 25 and ((batch >= 2 and pixels <= 16) or (batch >= 8 and pixels <= 64))


@functools.lru_cache(maxsize=64)
def tap_selector(height: int, width: int, kernel: tuple[int, int], stride: tuple[int, int], padding: tuple[int, int],
                 dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """One-hot ``[kh·kw, Ho·Wo·H·W]``: entry (tap, (o, i)) is 1 where kernel tap ``tap`` multiplies input pixel i
    for output pixel o of a zero-padded convolution of an ``height`` × ``width`` map, so that a depthwise
    weight ``[C, kh·kw]`` times it is each channel's dense ``[Ho·Wo, H·W]`` matrix."""
    (kh, kw), (sh, sw), (ph, pw) = kernel, stride, padding
    out_h, out_w = conv_output_size(height, kh, sh, ph), conv_output_size(width, kw, sw, pw)
    with torch.inference_mode(False):  # cached: an ordinary tensor, usable by autograd wherever it was first made
        row_tap = torch.arange(height)[None, :] - sh * torch.arange(out_h)[:, None] + ph  # [Ho, H]
        col_tap = torch.arange(width)[None, :] - sw * torch.arange(out_w)[:, None] + pw  # [Wo, W]
        tap = row_tap[:, None, :, None] * kw + col_tap[None, :, None, :]  # [Ho, Wo, H, W]
        valid = ((row_tap >= 0) & (row_tap < kh))[:, None, :, None] & ((col_tap >= 0) & (col_tap < kw))[None, :, None, :]
        selector = torch.zeros(kh * kw, tap.numel(), dtype=dtype)
        selector[tap[valid], torch.arange(tap.numel()).reshape(tap.shape)[valid]] = 1.0
        return selector.to(device)


def dense_depthwise(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: tuple[int, int],
                    padding: tuple[int, int]) -> torch.Tensor:
    """A zero-padded depthwise convolution (dilation 1) of ``x`` ``[N, C, H, W]`` by ``weight`` ``[C, 1, kh, kw]``
    as each channel's dense ``[Ho·Wo, H·W]`` matrix (:func:`tap_selector`) applied to its pixels, one ``bmm``:
    ``[N, C, Ho, Wo]``."""
    (batch, channels, height, width), (kh, kw) = x.shape, weight.shape[-2:]
    out_h, out_w = conv_output_size(height, kh, stride[0], padding[0]), conv_output_size(width, kw, stride[1], padding[1])
    selector = tap_selector(height, width, (kh, kw), tuple(stride), tuple(padding), x.dtype, x.device)
    matrices = (weight.reshape(channels, kh * kw) @ selector).reshape(channels, out_h * out_w, height * width)
    y = torch.bmm(matrices, x.reshape(batch, channels, height * width).permute(1, 2, 0))  # [C, Ho·Wo, N]
    y = y.permute(2, 0, 1).reshape(batch, channels, out_h, out_w)
    return y if bias is None else y + bias.reshape(-1, 1, 1)


def depthwise_conv2d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: tuple[int, int],
                     padding: tuple[int, int], dilation: tuple[int, int], groups: int) -> torch.Tensor:
    """``F.conv2d`` of a zero-padded depthwise convolution (dilation 1) of ``x`` ``[N, C, H, W]``, computed as
    what it is on a small map: the per-channel product where one kernel tap alone meets the input (stride
    1: the other taps only ever see padding), else, where it is faster (:func:`dense_depthwise_pays`),
    each channel's dense matrix (:func:`dense_depthwise`)."""
    (kh, kw), (height, width) = weight.shape[-2:], x.shape[-2:]
    if stride == (1, 1):
        top, bottom = reachable_taps(height, kh, 1, padding[0])
        left, right = reachable_taps(width, kw, 1, padding[1])
        if top == bottom and left == right:
            y = x * weight[:, 0, top, left].reshape(-1, 1, 1)
            return y if bias is None else y + bias.reshape(-1, 1, 1)
    backward = torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)
    if x.ndim == 4 and dense_depthwise_pays(x.shape[0], height, width, (kh, kw), backward):
        return dense_depthwise(x, weight, bias, stride, padding)
    return F.conv2d(x, weight, bias, stride, padding, dilation, groups)


class DepthwiseConv2d(nn.Conv2d):
    """A zero-padded depthwise ``nn.Conv2d`` (``groups`` = channels) computed by :func:`depthwise_conv2d`: the
    per-channel product it is where one kernel tap alone meets the input (a map no wider than the padding
    allows, at stride 1), a dense per-channel matrix on other small maps, elsewhere an ordinary convolution.
    The same outputs and gradients up to float rounding (exactly, for the product: the other taps only ever
    see padding, so theirs are 0); the full ``[C, 1, k, k]`` weight kept.

    At 32 px MobileNetV3-Small's last blocks run 5 × 5 depthwise convolutions on 1 × 1 and 2 × 2 maps, which
    oneDNN computes at 3–100 × the time of the product or the matrix (``benchmarks/bench_depthwise.py``,
    ``benchmarks/bench_speed.py``).
    """

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        return depthwise_conv2d(x, weight, bias, self.stride, self.padding, self.dilation, self.groups)

    @classmethod
    def like(cls, conv: nn.Conv2d) -> DepthwiseConv2d:
        """A :class:`DepthwiseConv2d` with ``conv``'s shape and (shared) parameters."""
        new = cls(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation,
                  conv.groups, conv.bias is not None, device="meta")
        new.weight, new.bias = conv.weight, conv.bias
        return new


def _with_fast_depthwise(module: nn.Module) -> nn.Module:
    """``module`` with every zero-padded depthwise ``nn.Conv2d`` (kernel > 1, dilation 1) replaced in place by a
    :class:`DepthwiseConv2d` sharing its parameters."""
    for name, child in module.named_children():
        depthwise = (isinstance(child, nn.Conv2d) and child.groups == child.in_channels == child.out_channels > 1
                     and child.kernel_size != (1, 1) and child.dilation == (1, 1) and child.padding_mode == "zeros")
        if depthwise and type(child) is nn.Conv2d:
            setattr(module, name, DepthwiseConv2d.like(child))
        else:
            _with_fast_depthwise(child)
    return module


class MobileNetV3SmallEncoder(nn.Module):
    """MobileNetV3-Small features + global average pooling: ``[..., 3, H, W]`` -> ``[..., 576]``.

    Its state dict keys (``features.*``) are those of torchvision's whole model,
    so a torchvision checkpoint loads into it directly. Convolutions run in
    the default (contiguous) memory format: ``channels_last`` measured no
    faster on CPU (``benchmarks/bench_value.py``) and cannot run under
    ``torch.vmap``, which TorchRL's value estimators apply to the value network.
    Its depthwise convolutions are :class:`DepthwiseConv2d`: the same maths,
    a product where only the centre tap meets a 1 × 1 map, a small dense
    matrix on the other small maps.

    Examples:
        >>> import torch
        >>> encoder = MobileNetV3SmallEncoder()
        >>> encoder(torch.randint(0, 256, (2, 3, 3, 32, 32), dtype=torch.uint8)).shape
        torch.Size([2, 3, 576])
    """

    out_features = ENCODER_FEATURES["mobilenet_v3_small"]

    def __init__(self):
        super().__init__()
        self.features = _with_fast_depthwise(torchvision.models.mobilenet_v3_small(weights=None).features)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        batch_shape = images.shape[:-3]
        x = to_normalised_float(images.reshape(-1, *images.shape[-3:]))
        x = self.features(x).mean(dim=(-2, -1))  # global average pooling
        return x.reshape(*batch_shape, self.out_features)

    def load_weights(self, pretrained: Pretrained) -> None:
        """Load ImageNet weights (``True``) or a local state dict file; OpereError where missing or mismatched."""
        if pretrained is True:
            path = imagenet_checkpoint_path()
            if not path.is_file():
                raise OpereError(
                    "pretrained MobileNetV3-Small ImageNet weights are not in the local torch hub cache "
                    "(no download is attempted): place torchvision's checkpoint there or pass a local file",
                    path,
                )
        else:
            path = Path(pretrained)
            if not path.is_file():
                raise OpereError("encoder weights file does not exist", path)
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # noqa: BLE001 - any unreadable file is bad input
            raise OpereError(f"cannot read encoder weights ({error})", path) from error
        if not isinstance(state, dict):
            raise OpereError(f"expected a state dict, found {type(state).__name__}", path)
        features = {k: v for k, v in state.items() if isinstance(k, str) and k.startswith("features.")}
        if not features:
            raise OpereError("no 'features.*' entries: not a MobileNetV3-Small state dict", path)
        try:
            self.load_state_dict(features, strict=True)
        except RuntimeError as error:
            raise OpereError(f"weights do not match MobileNetV3-Small: {error}", path) from error


def build_encoder(name: str = "mobilenet_v3_small", pretrained: Pretrained = False) -> nn.Module:
    """A fresh image encoder by name (only ``"mobilenet_v3_small"``), optionally with local pretrained weights."""
    if name != "mobilenet_v3_small":
        raise OpereError(f"unknown encoder {name!r}; known: {sorted(ENCODER_FEATURES)}")
    encoder = MobileNetV3SmallEncoder()
    if pretrained:
        encoder.load_weights(pretrained)
    return encoder
