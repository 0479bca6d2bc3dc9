"""The OPERE value ensemble built in one call, as the recipes and other agents use it."""

from __future__ import annotations

from collections.abc import Sequence

from opere_rl.keys import MAP_IMAGE, PIXELS, TIME_LEFT
from opere_rl.modules.encoders import Pretrained
from opere_rl.modules.horizon import FiniteHorizonValueNet
from opere_rl.modules.value import DualEncoderValueNet, MinEnsembleValue
from opere_rl.seeding import seeded


def make_value_ensemble(
    members: int = 2,
    *,
    horizon: int | None = None,
    image_keys: Sequence[str] = (PIXELS, MAP_IMAGE),
    hidden: int = 256,
    pretrained: Pretrained = False,
    seed: int = 0,
) -> MinEnsembleValue:
    """A min-ensemble of ``members`` value networks, one MobileNetV3-Small encoder per image key each,
    initialised under ``seed`` (the global RNG is left as it was).

    With a mission budget of ``horizon`` steps, each member is a finite-horizon
    :class:`FiniteHorizonValueNet` reading ``(*image_keys, "time_left")``; with
    ``horizon=None``, the paper's image-only :class:`DualEncoderValueNet`.
    Writes ``state_value`` [..., 1] and ``state_value_members`` [..., E, 1].
    """
    image_keys = tuple(image_keys)
    with seeded(seed):
        if horizon is None:
            return MinEnsembleValue(
                lambda: DualEncoderValueNet(hidden=hidden, pretrained=pretrained, inputs=image_keys),
                num_members=members, in_keys=image_keys,
            )
        return MinEnsembleValue(
            lambda: FiniteHorizonValueNet(horizon, hidden=hidden, pretrained=pretrained, inputs=image_keys),
            num_members=members, in_keys=(*image_keys, TIME_LEFT),
        )
