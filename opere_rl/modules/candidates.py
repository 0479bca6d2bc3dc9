"""Per-candidate networks for the baselines: one score per candidate viewpoint from the state images and the candidate's features.

The same network is FQE's Q(s, a) (``action_value``), behaviour cloning's
logits and DICE's ν(s, a) / ζ(s, a): the action set of a state is its K
candidates, so a score is a function of the state's encoding and of the
candidate's features (:data:`opere_rl.keys.CANDIDATE_FEATURES`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from opere_rl.keys import CANDIDATES, MAP_IMAGE, NUM_CANDIDATE_FEATURES, PIXELS
from opere_rl.modules.encoders import Pretrained, build_encoder
from opere_rl.modules.value import OutputScale


def squash_features(candidates: torch.Tensor) -> torch.Tensor:
    """sign(x)·log(1 + |x|): metres, radians and cell counts brought to one scale, order kept."""
    return candidates.sign() * candidates.abs().log1p()


class CandidateScoreNet(nn.Module):
    """Scores ``[..., K]`` of the K candidates of a state.

    ``forward(*images, candidates)``: the images in the order of ``inputs``
    (uint8 or float ``[..., 3, H, W]``), ``candidates`` float ``[..., K, F]``.
    Each image goes through its own encoder; the concatenated state features
    and each candidate's squashed features (:func:`squash_features`) go through
    one MLP giving that candidate's score (through an :class:`~opere_rl.modules.value.OutputScale`,
    identity unless set). With ``inputs=()`` the scores read
    the candidates only (a policy of the candidates' features, e.g. a cloned
    planner).

    Args:
        encoder: encoder name (``"mobilenet_v3_small"``).
        pretrained: as for :class:`~opere_rl.modules.DualEncoderValueNet`.
        hidden: width of the MLP's two hidden layers.
        inputs: names of the image inputs.
        candidate_features: F.

    Examples:
        >>> import torch
        >>> from opere_rl.keys import NUM_CANDIDATE_FEATURES as F
        >>> net = CandidateScoreNet()
        >>> images = lambda: torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
        >>> net(images(), images(), torch.randn(4, 7, F)).shape  # 7 candidates of F features
        torch.Size([4, 7])
    """

    def __init__(
        self,
        encoder: str = "mobilenet_v3_small",
        pretrained: Pretrained = False,
        hidden: int = 256,
        inputs: Sequence[str] = (PIXELS, MAP_IMAGE),
        candidate_features: int = NUM_CANDIDATE_FEATURES,
    ):
        super().__init__()
        self.inputs = tuple(inputs)
        self.encoders = nn.ModuleList(build_encoder(encoder, pretrained) for _ in self.inputs)
        state_features = sum(e.out_features for e in self.encoders)
        self.head = nn.Sequential(
            nn.Linear(state_features + candidate_features, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )
        self.output = OutputScale()

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        *images, candidates = args
        if len(images) != len(self.inputs):
            raise TypeError(f"expected {len(self.inputs)} images {self.inputs} and the candidates, got {len(args)} tensors")
        features = squash_features(candidates.float())
        if images:
            state = torch.cat([enc(img) for enc, img in zip(self.encoders, images)], dim=-1)
            features = torch.cat([state.unsqueeze(-2).expand(*features.shape[:-1], state.shape[-1]), features], dim=-1)
        return self.output(self.head(features)).squeeze(-1)


def candidate_score_module(
    out_key: NestedKey,
    *,
    inputs: Sequence[str] = (PIXELS, MAP_IMAGE),
    candidates_key: NestedKey = CANDIDATES,
    **net_kwargs,
) -> TensorDictModule:
    """A :class:`CandidateScoreNet` as a TensorDict module reading ``(*inputs, candidates_key)`` and writing ``out_key`` ``[..., K]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from opere_rl.keys import NUM_CANDIDATE_FEATURES as F
        >>> q = candidate_score_module("action_value", inputs=("map_image",))
        >>> td = TensorDict(map_image=torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8),
        ...     candidates=torch.randn(4, 7, F), batch_size=[4])
        >>> q(td)["action_value"].shape
        torch.Size([4, 7])
    """
    net = CandidateScoreNet(inputs=inputs, **net_kwargs)
    return TensorDictModule(net, in_keys=[*inputs, candidates_key], out_keys=[out_key])
