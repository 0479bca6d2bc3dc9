"""Value networks: image encoders, :class:`DualEncoderValueNet` and the :class:`MinEnsembleValue` TensorDict module."""

from opere_rl.modules.candidates import CandidateScoreNet, squash_features
from opere_rl.modules.horizon import FiniteHorizonCandidateNet, FiniteHorizonValueNet, TimeBaseline, fit_time_baselines, time_baseline_of
from opere_rl.modules.encoders import MobileNetV3SmallEncoder, build_encoder, imagenet_checkpoint_path
from opere_rl.modules.factory import candidate_score_module, make_value_ensemble
from opere_rl.modules.value import DualEncoderValueNet, MinEnsembleValue, OutputScale, eval_mode, set_output_scale

__all__ = [
    "CandidateScoreNet",
    "DualEncoderValueNet",
    "FiniteHorizonCandidateNet",
    "FiniteHorizonValueNet",
    "MinEnsembleValue",
    "MobileNetV3SmallEncoder",
    "OutputScale",
    "TimeBaseline",
    "build_encoder",
    "candidate_score_module",
    "eval_mode",
    "fit_time_baselines",
    "imagenet_checkpoint_path",
    "make_value_ensemble",
    "set_output_scale",
    "squash_features",
    "time_baseline_of",
]
