"""The frozen encoders' features of a stream's latest states, so that an adapter whose encoders do not change
encodes each state once."""

from __future__ import annotations

from collections import deque

import torch
from tensordict import TensorDictBase

from opere_rl.modules.grouped import FrozenGroupedEncoders, can_group
from opere_rl.modules.value import MinEnsembleValue


class FeatureCache:
    """Encoder features of the ``capacity`` latest states a :class:`~opere_rl.modules.MinEnsembleValue` met,
    found again by their images (exact equality), for a module whose encoders do not change (in eval mode).

    A state's features are then a function of its images alone, and a stream meets each state more than
    once: as s' of one step and s of the next, and in a window of T steps T + 1 times. Only the states not
    held are encoded, in one pass: the same features as a pass over all of them up to float rounding (a
    state encoded alone and in a pair differ by ~1e-6: the kernels for one sample and for two sum in other
    orders); under ``vectorize="grouped"`` through
    :class:`~opere_rl.modules.grouped.FrozenGroupedEncoders` (the grouped weights concatenated once: the
    grouped pass's outputs to the last bit). Held images are copies: a caller may overwrite its buffers in
    place. The caller keeps the encoders fixed while the cache lives (:meth:`clear` otherwise).

    Args:
        module: the value module (members with ``image_encoders`` and ``from_features``: ``groupable``).
        capacity: states held (the oldest dropped first); a window of T steps needs T + 1.
    """

    def __init__(self, module: MinEnsembleValue, capacity: int):
        if not getattr(module, "groupable", False):
            raise ValueError("a FeatureCache needs a MinEnsembleValue whose members expose image_encoders and from_features")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.module = module
        self._encoders = [e for m in module.members for e in m.image_encoders]
        self._images = module.in_keys[: module.image_inputs]
        self._rest = module.in_keys[module.image_inputs:]
        self._held: deque[tuple[list[torch.Tensor], list[torch.Tensor]]] = deque(maxlen=capacity)  # (images, features)
        self._frozen: FrozenGroupedEncoders | None = None
        self.encoded = 0  # states encoded since the last clear

    def clear(self) -> None:
        """Forget every state (and the frozen grouped weights): needed once the encoders change."""
        self._held.clear()
        self._frozen = None
        self.encoded = 0

    def _find(self, images: list[torch.Tensor]) -> list[torch.Tensor] | None:
        """The features held for a state with exactly these ``images`` (one ``[3, H, W]`` per image input), else None."""
        for held_images, features in reversed(self._held):
            if all(torch.equal(a, b) for a, b in zip(held_images, images)):
                return features
        return None

    def _encode(self, images: list[torch.Tensor]) -> list[torch.Tensor]:
        """:meth:`~opere_rl.modules.MinEnsembleValue.image_features` of ``images`` ``[N, 3, H, W]``, without gradient."""
        every = images * self.module.num_members
        if self.module.vectorize == "grouped" and can_group(self._encoders, every):
            if self._frozen is None:
                self._frozen = FrozenGroupedEncoders(self._encoders)
            return self._frozen(every)
        with torch.no_grad():
            return self.module.image_features(images)

    def features(self, states: TensorDictBase) -> list[torch.Tensor]:
        """:meth:`~opere_rl.modules.MinEnsembleValue.image_features` of ``states`` ``[N]`` (``E · n`` tensors
        ``[N, F]``, no gradient): the states not held encoded in one pass, then held."""
        images = [states.get(key) for key in self._images]
        rows = [self._find([x[i] for x in images]) for i in range(states.shape[0])]
        missing = [i for i, row in enumerate(rows) if row is None]
        if missing:
            encoded = self._encode([x[missing] for x in images])
            for j, i in enumerate(missing):
                rows[i] = [f[j] for f in encoded]
                self._held.append(([x[i].clone() for x in images], rows[i]))
            self.encoded += len(missing)
        return [torch.stack(column) for column in zip(*rows)]

    def member_values(self, states: TensorDictBase) -> torch.Tensor:
        """The module's member values ``[N, E, 1]`` of ``states`` ``[N]`` from :meth:`features` (gradients reach the heads)."""
        return self.module.member_values_from_features(self.features(states), [states.get(key) for key in self._rest])
