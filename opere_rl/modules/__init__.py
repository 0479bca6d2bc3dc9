"""Value networks: image encoders, :class:`DualEncoderValueNet` and the :class:`MinEnsembleValue` TensorDict module."""

from opere_rl.modules.candidates import CandidateScoreNet, candidate_score_module, squash_features
from opere_rl.modules.encoders import MobileNetV3SmallEncoder, build_encoder, imagenet_checkpoint_path
from opere_rl.modules.value import DualEncoderValueNet, MinEnsembleValue, eval_mode

__all__ = [
    "CandidateScoreNet",
    "DualEncoderValueNet",
    "MinEnsembleValue",
    "MobileNetV3SmallEncoder",
    "build_encoder",
    "candidate_score_module",
    "eval_mode",
    "imagenet_checkpoint_path",
    "squash_features",
]
