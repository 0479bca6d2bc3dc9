"""The evaluation protocols the recipes share: where a run's missions happen (:mod:`.layouts`, a site the robot
has explored before or worlds it has never seen) and closed-loop missions flown by a scorer (:mod:`.closed_loop`)."""

from opere_rl.evaluation.closed_loop import closed_loop_mission, online_transition, time_to_coverage
from opere_rl.evaluation.layouts import (
    TRANSFER_TEST_SEED_OFFSET, Missions, RunLayout, site_layout, transfer_layout, world_env,
)

__all__ = [
    "Missions", "RunLayout", "TRANSFER_TEST_SEED_OFFSET", "closed_loop_mission", "online_transition", "site_layout",
    "time_to_coverage", "transfer_layout", "world_env",
]
