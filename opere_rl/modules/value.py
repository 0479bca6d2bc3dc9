"""Value networks: the dual-encoder V(s) network and the min-ensemble TensorDict module.

:class:`DualEncoderValueNet` is a plain ``nn.Module`` on image tensors;
:class:`MinEnsembleValue` wraps independent members of any such module into a
TorchRL-compatible value network that reads ``in_keys`` from a TensorDict and
writes the ensemble minimum (the OPERE estimate) to ``state_value``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, is_batchedtensor
from torch import nn

from opere_rl.errors import OpereError
from opere_rl.keys import MAP_IMAGE, PIXELS, STATE_VALUE
from opere_rl.modules.encoders import Pretrained, build_encoder
from opere_rl.modules.grouped import encode_images
from opere_rl.seeding import seeded


@contextmanager
def eval_mode(module: nn.Module) -> Iterator[nn.Module]:
    """Put ``module`` (all submodules) in eval mode, restoring each submodule's own mode afterwards.

    Only the submodules in train mode are switched (and switched back), so a module already in eval
    mode costs one walk over its submodules: ``module.eval()`` and the restore set the flag of every one
    through ``nn.Module.__setattr__``, ~13 ms a call for a 2-member MobileNetV3 ensemble (832
    submodules), more than its batch-1 forward pass. Where a submodule overrides ``train()``, that
    override runs, as under ``module.eval()``.
    """
    training = [m for m in module.modules() if m.training]
    if any(type(m).train is not nn.Module.train for m in training):
        modes = [(m, m.training) for m in module.modules()]
        module.eval()
    else:
        modes = [(m, True) for m in training]
        for m in training:
            m.training = False
    try:
        yield module
    finally:
        for m, mode in modes:
            m.training = mode


BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


@contextmanager
def batch_statistics_only(module: nn.Module) -> Iterator[nn.Module]:
    """Train-mode BatchNorm layers of ``module`` normalise with batch statistics without updating their running ones.

    What ``torch.vmap`` allows: it cannot write a batched update into an
    unbatched running-statistics buffer.
    """
    layers = [m for m in module.modules() if isinstance(m, BATCH_NORMS) and m.training and m.track_running_stats]
    for m in layers:
        m.track_running_stats = False
    try:
        yield module
    finally:
        for m in layers:
            m.track_running_stats = True


def _init_like_torchvision(module: nn.Module) -> None:
    """Re-initialise conv / norm / linear layers the way torchvision's MobileNetV3 does (fresh running stats)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            m.reset_parameters()
        elif isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0, 0.01)
            nn.init.zeros_(m.bias)


class DualEncoderValueNet(nn.Module):
    """V(s) from images: one encoder per image input, features concatenated into an MLP.

    ``forward(*images)`` takes the images in the order of ``inputs``, each
    uint8 or float in [0, 1], ``[..., 3, H, W]`` (any batch shape, equal
    across inputs), and returns ``[..., 1]``.

    Args:
        encoder: encoder name (``"mobilenet_v3_small"``: 576 features per image).
        pretrained: ``False`` (random init), ``True`` (torchvision's ImageNet
            weights from the local torch hub cache only) or a local state dict
            file; loaded into every encoder.
        hidden: width of the MLP's hidden layer.
        inputs: names of the image inputs (a subset such as ``("map_image",)`` works).
        extra_features: width of a float ``extra`` input ``[..., extra_features]``
            (e.g. the time left) concatenated to the image features; 0: none.

    Examples:
        >>> import torch
        >>> net = DualEncoderValueNet()
        >>> images = lambda: torch.randint(0, 256, (2, 5, 3, 32, 32), dtype=torch.uint8)
        >>> net(images(), images()).shape  # any batch shape
        torch.Size([2, 5, 1])
    """

    def __init__(
        self,
        encoder: str = "mobilenet_v3_small",
        pretrained: Pretrained = False,
        hidden: int = 256,
        inputs: Sequence[str] = (PIXELS, MAP_IMAGE),
        extra_features: int = 0,
    ):
        super().__init__()
        if not inputs:
            raise OpereError("DualEncoderValueNet needs at least one image input")
        self.inputs = tuple(inputs)
        self.pretrained = pretrained
        self.encoders = nn.ModuleList(
            build_encoder(encoder, pretrained) for _ in self.inputs
        )
        self.extra_features = extra_features
        features = sum(e.out_features for e in self.encoders) + extra_features
        self.head = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.output = OutputScale()

    def forward(self, *images: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        if len(images) != len(self.inputs):
            raise TypeError(f"expected {len(self.inputs)} images {self.inputs}, got {len(images)}")
        if (extra is None) != (self.extra_features == 0):
            raise TypeError(f"expected an extra input of {self.extra_features} features, got {'none' if extra is None else list(extra.shape)}")
        return self.from_features([encoder(image) for encoder, image in zip(self.encoders, images)], extra)

    @property
    def image_encoders(self) -> list[nn.Module]:
        """The encoders, in the order of ``inputs``."""
        return list(self.encoders)

    def from_features(self, features: list[torch.Tensor], extra: torch.Tensor | None = None) -> torch.Tensor:
        """The value ``[..., 1]`` from the encoders' features (one ``[..., F]`` per input, in order) and ``extra``."""
        if extra is not None:
            features = [*features, extra.to(features[0].dtype)]
        return self.output(self.head(torch.cat(features, dim=-1)))

    def reset_parameters(self) -> None:
        """Fresh random head; fresh encoders too unless they hold pretrained weights."""
        for layer in self.head:
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
        if not self.pretrained:
            _init_like_torchvision(self.encoders)


class OutputScale(nn.Module):
    """``y = shift + scale · x``: a network's output in the units of its targets.

    Regressing returns of tens or hundreds with a freshly initialised head
    (outputs near 0) spends most of a short training budget on the output
    level; setting ``shift`` and ``scale`` to the targets' mean and std
    (:meth:`set`, buffers saved with the weights) lets the head learn a
    standardised target instead. Identity by default.

    Examples:
        >>> import torch
        >>> scale = OutputScale()
        >>> scale.set(shift=10.0, scale=2.0)
        >>> scale(torch.tensor([0.0, 1.0]))
        tensor([10., 12.])
    """

    def __init__(self):
        super().__init__()
        self.register_buffer("shift", torch.zeros(()))
        self.register_buffer("scale", torch.ones(()))

    def set(self, shift: float, scale: float) -> None:
        if not scale > 0:
            raise ValueError(f"scale must be positive, got {scale}")
        self.shift.fill_(float(shift))
        self.scale.fill_(float(scale))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.shift + self.scale * x


def set_output_scale(module: nn.Module, shift: float, scale: float) -> None:
    """Set every :class:`OutputScale` inside ``module`` (all members of an ensemble) to ``shift``, ``scale``."""
    found = [m for m in module.modules() if isinstance(m, OutputScale)]
    if not found:
        raise ValueError(f"{type(module).__name__} has no OutputScale")
    for m in found:
        m.set(shift, scale)


def _reinitialise(module: nn.Module) -> None:
    """``module.reset_parameters()`` where defined, else that of every submodule that has one."""
    if hasattr(module, "reset_parameters"):
        module.reset_parameters()
        return
    for m in module.modules():
        if m is not module and hasattr(m, "reset_parameters"):
            m.reset_parameters()


def _suffixed(key: NestedKey, suffix: str) -> NestedKey:
    if isinstance(key, str):
        return key + suffix
    return (*key[:-1], key[-1] + suffix)


class MinEnsembleValue(TensorDictModuleBase):
    """A min-ensemble of independent value networks, usable as any TorchRL value network.

    Each member is a plain module ``member(*[td[k] for k in in_keys]) -> [..., 1]``.

    Reads ``in_keys``; writes ``out_key`` ``[..., 1]`` (min over members, the
    OPERE estimate), ``<out_key>_members`` ``[..., E, 1]`` and ``<out_key>_std``
    ``[..., 1]`` (population std over members); returns the TensorDict. Called
    with tensors as keyword arguments (``observation=x``), returns the three
    outputs as a tuple.

    Args:
        member: a factory returning a fresh module (called ``num_members``
            times), or a module (deep-copied ``num_members`` times, each copy
            re-initialised under its own seed ``seed + i``).
        num_members: E.
        in_keys: TensorDict keys of the member's inputs, in argument order.
        out_key: where the ensemble estimate goes.
        vectorize: ``"loop"`` calls members in turn; ``"vmap"`` stacks their
            parameters and buffers and calls one functional copy under
            ``torch.vmap`` (BatchNorm running statistics are written back to
            the members); ``"grouped"`` runs every member's encoders as one
            grouped network (:mod:`~opere_rl.modules.grouped`), then each
            member's head (members with ``image_encoders`` and
            ``from_features``). All give the same outputs, statistics and
            gradients; for a training batch ``"loop"`` is as fast as any on CPU,
            for one transition ``"grouped"`` the fastest (MobileNetV3 members,
            32–64 px; ``benchmarks/bench_speed.py``).
        seed: base seed for re-initialising copies of a module; drawn from
            torch's RNG when ``None``.

    TorchRL's value estimators (``TD0Estimator``, ``GAE``, ...) call the value
    network under ``torch.vmap`` over (s, s'). There, members in train mode
    normalise with batch statistics as usual but leave their BatchNorm running
    statistics unchanged (vmap cannot write them); outputs are those of the
    estimator's ``deactivate_vmap=True`` path, which does update them.
    ``select_out_keys("state_value")`` keeps only the estimate.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives.value import TD0Estimator
        >>> from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue
        >>> value = MinEnsembleValue(lambda: DualEncoderValueNet(), num_members=2).eval()
        >>> images = lambda: torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
        >>> td = TensorDict(pixels=images(), map_image=images(), batch_size=[4])
        >>> out = value(td.copy())
        >>> out["state_value"].shape, out["state_value_members"].shape
        (torch.Size([4, 1]), torch.Size([4, 2, 1]))
        >>> td["next"] = TensorDict(
        ...     pixels=images(), map_image=images(), reward=torch.ones(4, 1),
        ...     done=torch.zeros(4, 1, dtype=torch.bool), terminated=torch.zeros(4, 1, dtype=torch.bool),
        ...     batch_size=[4])
        >>> TD0Estimator(gamma=0.9, value_network=value)(td)["advantage"].shape
        torch.Size([4, 1])
    """

    def __init__(
        self,
        member: nn.Module | Callable[[], nn.Module],
        num_members: int = 2,
        in_keys: Sequence[NestedKey] = (PIXELS, MAP_IMAGE),
        out_key: NestedKey = STATE_VALUE,
        vectorize: Literal["loop", "vmap", "grouped"] = "loop",
        seed: int | None = None,
    ):
        super().__init__()
        if num_members < 1:
            raise ValueError(f"num_members must be >= 1, got {num_members}")
        if vectorize not in ("loop", "vmap", "grouped"):
            raise ValueError(f"vectorize must be 'loop', 'vmap' or 'grouped', got {vectorize!r}")
        self.members = nn.ModuleList(self._build_members(member, num_members, seed))
        if vectorize == "grouped" and not self.groupable:
            raise ValueError("vectorize='grouped' needs members with image_encoders and from_features "
                             "(DualEncoderValueNet, FiniteHorizonValueNet)")
        self.in_keys = list(in_keys)
        self.out_keys = [out_key, _suffixed(out_key, "_members"), _suffixed(out_key, "_std")]
        self._written_keys = tuple(self.out_keys)  # out_keys shrinks under select_out_keys
        self.vectorize = vectorize
        # Stateless structure for the vmap path: not registered (no params of its own).
        self.__dict__["_template"] = copy.deepcopy(self.members[0]).to("meta")

    @staticmethod
    def _build_members(member: nn.Module | Callable[[], nn.Module], n: int, seed: int | None) -> list[nn.Module]:
        if not isinstance(member, nn.Module):
            return [member() for _ in range(n)]
        if seed is None:
            seed = int(torch.randint(2**31 - n, ()))
        members = []
        for i in range(n):
            copy_i = copy.deepcopy(member)
            with seeded(seed + i):
                _reinitialise(copy_i)
            members.append(copy_i)
        return members

    @property
    def groupable(self) -> bool:
        """Whether the members' encoders can run as one grouped network (``vectorize="grouped"``): members
        with ``image_encoders`` and ``from_features``."""
        return all(hasattr(m, "image_encoders") and hasattr(m, "from_features") for m in self.members)

    @property
    def num_members(self) -> int:
        return len(self.members)

    def _member_values_vmap(self, inputs: list[torch.Tensor], under_vmap: bool) -> torch.Tensor:
        members, template = self.members, self._template
        for t, m in zip(template.modules(), members[0].modules()):
            t.training = m.training
            if isinstance(m, BATCH_NORMS):
                t.track_running_stats = m.track_running_stats
        # A differentiable stack: gradients reach each member's own parameters.
        state = torch.stack([TensorDict.from_module(m) for m in members])

        def call(state_e: TensorDictBase, *x: torch.Tensor) -> torch.Tensor:
            with state_e.to_module(template):
                return template(*x)

        values = torch.vmap(call, (0,) + (None,) * len(inputs), randomness="different")(state, *inputs)
        if not under_vmap and any(m.training for m in members[0].modules()):
            with torch.no_grad():  # BatchNorm updated the stacked running stats in place
                for i, m in enumerate(members):
                    for name, buffer in m.named_buffers():
                        buffer.copy_(state.get(tuple(name.split(".")))[i])
        return values.movedim(0, -2)

    @property
    def image_inputs(self) -> int:
        """How many of ``in_keys`` (the first ones) are images read by the members' encoders (groupable members)."""
        return len(self.members[0].image_encoders)

    def image_features(self, images: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        """Every member's encoder features of ``images`` (one ``[..., 3, H, W]`` per image input, in ``in_keys``
        order): ``E · n`` tensors ``[..., F]``, member by member. One grouped pass under ``vectorize="grouped"``
        (:func:`~opere_rl.modules.grouped.encode_images`), else the encoders in turn (groupable members)."""
        encoders = [e for m in self.members for e in m.image_encoders]
        if self.vectorize == "grouped":
            return encode_images(encoders, list(images) * len(self.members))
        return [encoder(image) for encoder, image in zip(encoders, list(images) * len(self.members))]

    def member_values_from_features(self, features: Sequence[torch.Tensor],
                                    rest: Sequence[torch.Tensor] = ()) -> torch.Tensor:
        """Every member's value ``[..., E, 1]`` from :meth:`image_features`' output and the inputs after the
        images (``rest``: e.g. the time left), each member's own head."""
        n = self.image_inputs
        return torch.stack([m.from_features(list(features[i * n:(i + 1) * n]), *rest) for i, m in enumerate(self.members)], dim=-2)

    def _member_values_grouped(self, inputs: list[torch.Tensor]) -> torch.Tensor:
        """Every member's encoders in one grouped pass, then each member's own head: ``[..., E, 1]``."""
        n = self.image_inputs
        return self.member_values_from_features(self.image_features(inputs[:n]), inputs[n:])

    def member_values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Every member's value of the state in ``tensordict``: ``[..., E, 1]`` (nothing written)."""
        inputs = [tensordict.get(k) for k in self.in_keys]
        under_vmap = any(is_batchedtensor(x) for x in inputs)
        with batch_statistics_only(self.members) if under_vmap else nullcontext():
            if self.vectorize == "vmap":
                return self._member_values_vmap(inputs, under_vmap)
            if self.vectorize == "grouped":
                return self._member_values_grouped(inputs)
            return torch.stack([m(*inputs) for m in self.members], dim=-2)

    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = self.member_values(tensordict)
        key, members_key, std_key = self._written_keys
        tensordict.set(members_key, values)
        tensordict.set(key, values.min(dim=-2).values)
        tensordict.set(std_key, values.std(dim=-2, correction=0))
        return tensordict
