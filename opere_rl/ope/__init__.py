"""Policy-value estimators: importance sampling, doubly robust, FQE and DICE (tabular or neural), with bootstrap intervals; off-policy selection.

:func:`estimate` is the entry point; :mod:`~opere_rl.ope.importance`,
:mod:`~opere_rl.ope.tabular`, :mod:`~opere_rl.data.episodes` and
:mod:`~opere_rl.ope.bootstrap` hold the maths as pure functions on tensors.
"""

from opere_rl.ope.estimate import METHODS, OPEResult, estimate, log_importance_ratios, target_action_probs
from opere_rl.ope.keys import OPEKeys
from opere_rl.ope.neural import NeuralTraining
from opere_rl.ope.select import Metric, Selection, estimate_rows, metric_rows, plot_selection, select, selection_metrics

__all__ = [
    "METHODS",
    "Metric",
    "NeuralTraining",
    "OPEKeys",
    "OPEResult",
    "Selection",
    "estimate",
    "log_importance_ratios",
    "estimate_rows",
    "metric_rows",
    "plot_selection",
    "select",
    "selection_metrics",
    "target_action_probs",
]
