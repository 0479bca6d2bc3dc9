"""The OPERE value ensemble and the per-candidate score module, each built in one call, as the recipes and other agents use them."""

from __future__ import annotations

from collections.abc import Sequence

from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

from opere_rl.keys import CANDIDATES, MAP_IMAGE, PIXELS, TIME_LEFT
from opere_rl.modules.candidates import CandidateScoreNet
from opere_rl.modules.encoders import Pretrained
from opere_rl.modules.horizon import FiniteHorizonCandidateNet, FiniteHorizonValueNet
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


def candidate_score_module(
    out_key: NestedKey,
    *,
    inputs: Sequence[str] = (PIXELS, MAP_IMAGE),
    candidates_key: NestedKey = CANDIDATES,
    horizon: int | None = None,
    **net_kwargs,
) -> TensorDictModule:
    """Per-candidate scores as a TensorDict module writing ``out_key`` ``[..., K]``: a :class:`CandidateScoreNet`
    reading ``(*inputs, candidates_key)``, or, with a mission budget of ``horizon`` steps, a finite-horizon
    :class:`FiniteHorizonCandidateNet` reading ``(*inputs, candidates_key, "time_left")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from opere_rl.keys import NUM_CANDIDATE_FEATURES as F
        >>> q = candidate_score_module("action_value", inputs=("map_image",))
        >>> td = TensorDict(map_image=torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8),
        ...     candidates=torch.randn(4, 7, F), batch_size=[4])
        >>> q(td)["action_value"].shape
        torch.Size([4, 7])
        >>> q = candidate_score_module("action_value", inputs=("map_image",), horizon=100)
        >>> q.in_keys
        ['map_image', 'candidates', 'time_left']
    """
    if horizon is None:
        return TensorDictModule(CandidateScoreNet(inputs=inputs, **net_kwargs), in_keys=[*inputs, candidates_key], out_keys=[out_key])
    net = FiniteHorizonCandidateNet(horizon, inputs=inputs, **net_kwargs)
    return TensorDictModule(net, in_keys=[*inputs, candidates_key, TIME_LEFT], out_keys=[out_key])
