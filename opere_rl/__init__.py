"""opere_rl: off-policy evaluation with online adaptation for robot exploration, on TorchRL.

Subpackages: ``opere_rl.io`` (robot logs, MCAP, CARMEN, trajectories),
``opere_rl.mapping`` (the mapping core), ``opere_rl.data`` (offline datasets),
``opere_rl.rewards`` (coverage reward, MC returns), ``opere_rl.keys`` (the
TensorDict key contract). The trivial baselines (:mod:`opere_rl.predictors`)
are exported here. Importing the package has no side effect: the gymnasium
environment ``opere_rl/Exploration-v0`` is registered by ``import opere_rl.envs``
(or ``gym.make("opere_rl.envs:opere_rl/Exploration-v0")``).
"""

__version__ = "0.1.0"

from opere_rl.predictors import CoverageOnlyPredictor, TimeOnlyPredictor, fit_baselines

__all__ = ["CoverageOnlyPredictor", "TimeOnlyPredictor", "fit_baselines"]
