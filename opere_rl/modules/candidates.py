"""Per-candidate networks for the baselines: one score per candidate viewpoint from the state images and the candidate's features.

The same network is FQE's Q(s, a) (``action_value``; finite-horizon, it is the
residual of :class:`~opere_rl.modules.FiniteHorizonCandidateNet`), behaviour
cloning's logits and DICE's ν(s, a) / ζ(s, a): the action set of a state is its
K candidates, so a score is a function of the state's encoding (and of any extra
state features, such as the time left) and of the candidate's features
(:data:`opere_rl.keys.CANDIDATE_FEATURES`). :func:`~opere_rl.modules.candidate_score_module`
wraps either as a TensorDict module.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from opere_rl.keys import MAP_IMAGE, NUM_CANDIDATE_FEATURES, PIXELS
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
        extra_features: width of a float ``extra`` input ``[..., extra_features]`` of the state (e.g.
            the time left), given to every candidate's MLP beside the images' features (0: none).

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
        extra_features: int = 0,
    ):
        super().__init__()
        self.inputs = tuple(inputs)
        self.extra_features = extra_features
        self.encoders = nn.ModuleList(build_encoder(encoder, pretrained) for _ in self.inputs)
        state_features = sum(e.out_features for e in self.encoders) + extra_features
        self.head = nn.Sequential(
            nn.Linear(state_features + candidate_features, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 1),
        )
        self.output = OutputScale()

    def forward(self, *args: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        *images, candidates = args
        if len(images) != len(self.inputs):
            raise TypeError(f"expected {len(self.inputs)} images {self.inputs} and the candidates, got {len(args)} tensors")
        if (extra is None) != (self.extra_features == 0):
            raise TypeError(f"expected an extra input of {self.extra_features} features, got {'none' if extra is None else list(extra.shape)}")
        features = squash_features(candidates.float())
        parts = [enc(img) for enc, img in zip(self.encoders, images)] + ([extra.to(features.dtype)] if extra is not None else [])
        if parts:
            state = torch.cat(parts, dim=-1)
            features = torch.cat([state.unsqueeze(-2).expand(*features.shape[:-1], state.shape[-1]), features], dim=-1)
        return self.output(self.head(features)).squeeze(-1)
