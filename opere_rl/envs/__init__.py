"""The exploration simulator: true worlds (floor plans, procedural worlds), simulated
sensors, the gymnasium environment, planners and policies.

Importing it registers the environment with gymnasium as ``opere_rl/Exploration-v0``.
"""

from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.ground_truth import ExpertChoice, GroundTruth, expert_choice, ground_truth_values
from opere_rl.envs.policies import BehaviourPolicy, FrontierPolicy, NearestFrontierPolicy, TargetPolicy
from opere_rl.envs.registration import ENV_ID, register_envs
from opere_rl.envs.worlds import GENERATORS, World, cave, corridor, make_world, mine, room

__all__ = [
    "ENV_ID",
    "GENERATORS",
    "BehaviourPolicy",
    "ExpertChoice",
    "ExplorationEnv",
    "FrontierPolicy",
    "GroundTruth",
    "NearestFrontierPolicy",
    "TargetPolicy",
    "World",
    "cave",
    "corridor",
    "expert_choice",
    "ground_truth_values",
    "make_world",
    "mine",
    "room",
]

register_envs()
