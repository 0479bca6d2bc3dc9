"""Losses (TorchRL ``LossModule`` subclasses): MC, TD(0) and TD(λ) state-value regression, and the off-policy baselines FQE, BC, IS and DICE."""

from opere_rl.objectives.bc import BehaviourCloningLoss, masked_log_probs, write_action_log_prob
from opere_rl.objectives.dice import DICE_VARIANTS, DICELoss
from opere_rl.objectives.fqe import FQELoss, fqe_state_value
from opere_rl.objectives.importance import ISValueLoss, importance_weighted_returns
from opere_rl.objectives.value import MCValueLoss, TD0ValueLoss, TDLambdaValueLoss

__all__ = [
    "DICE_VARIANTS",
    "BehaviourCloningLoss",
    "DICELoss",
    "FQELoss",
    "ISValueLoss",
    "MCValueLoss",
    "TD0ValueLoss",
    "TDLambdaValueLoss",
    "fqe_state_value",
    "importance_weighted_returns",
    "masked_log_probs",
    "write_action_log_prob",
]
