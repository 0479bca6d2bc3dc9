"""Registers ``opere_rl/Exploration-v0`` with gymnasium (done on ``import opere_rl.envs``)."""

from __future__ import annotations

ENV_ID = "opere_rl/Exploration-v0"


def register_envs() -> None:
    """Register the exploration environment once (safe to call again)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point="opere_rl.envs.exploration:ExplorationEnv")
