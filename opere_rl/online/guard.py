"""A divergence guard for online adaptation: a band of plausible values and the last weights that stayed in it."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from opere_rl.modules.horizon import TimeBaseline
from opere_rl.modules.value import OutputScale

#: Half-width of the default band in standard deviations of the training returns
#: (:meth:`ValueBand.from_output_scale`): far outside anything a sane value reaches.
DEFAULT_BAND_STDS = 10.0


@dataclass(frozen=True)
class ValueBand:
    """The closed interval ``[low, high]`` of values a value module may produce."""

    low: float
    high: float

    def __post_init__(self):
        if not self.low < self.high:
            raise ValueError(f"a value band needs low < high, got [{self.low}, {self.high}]")

    @classmethod
    def from_returns(cls, returns: torch.Tensor, k: float = 1.0) -> ValueBand:
        """The training returns' range ``[min, max]`` widened by ``k`` times its width on each side."""
        returns = returns.detach().double()
        low, high = float(returns.min()), float(returns.max())
        width = max(high - low, 1e-6)
        return cls(low - k * width, high + k * width)

    @classmethod
    def from_output_scale(cls, module: nn.Module, k: float = DEFAULT_BAND_STDS) -> ValueBand | None:
        """``shift ± k · scale`` of the module's :class:`~opere_rl.modules.OutputScale` layers (the training
        returns' mean and std, as ``set_output_scale`` sets them), the widest over its members; ``None``
        where it has none, or only identity ones (never set: nothing known of the returns). A
        finite-horizon module's scale is that of its residual around the time baseline b(τ): the band
        then runs from ``min b − k · scale`` to ``max b + k · scale``."""
        scales = [m for m in module.modules() if isinstance(m, OutputScale)]
        if not scales or all(float(m.shift) == 0.0 and float(m.scale) == 1.0 for m in scales):
            return None
        baselines = [m.values for m in module.modules() if isinstance(m, TimeBaseline)]
        floor = min(float(b.min()) for b in baselines) if baselines else 0.0
        ceiling = max(float(b.max()) for b in baselines) if baselines else 0.0
        return cls(floor + min(float(m.shift - k * m.scale) for m in scales), ceiling + max(float(m.shift + k * m.scale) for m in scales))

    def contains(self, values: torch.Tensor) -> bool:
        """Whether every entry of ``values`` is finite and inside the band."""
        values = values.detach()
        return bool(torch.isfinite(values).all() and (values >= self.low).all() and (values <= self.high).all())

    def clamp(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` clamped into the band (±inf to its edges); NaN becomes the band's middle."""
        middle = torch.full_like(values, (self.low + self.high) / 2)
        return torch.where(torch.isnan(values), middle, values).clamp(self.low, self.high)


class WeightSnapshot:
    """A copy of some tensors of a module (its parameters, or one flat parameter, and any buffers that
    change), saved and restored in place: one ``copy_`` per tensor each way."""

    def __init__(self, tensors: list[torch.Tensor]):
        self.tensors = [t.detach() for t in tensors]
        self.saved = [t.clone() for t in self.tensors]

    @torch.no_grad()
    def save(self) -> None:
        for saved, tensor in zip(self.saved, self.tensors):
            saved.copy_(tensor)

    @torch.no_grad()
    def restore(self) -> None:
        for saved, tensor in zip(self.saved, self.tensors):
            tensor.copy_(saved)
