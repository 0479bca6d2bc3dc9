"""Long exploration missions for the coverage tests: one (world, policy, seed) per task, run in
worker processes (``python -m tests.coverage_missions`` prints the table the tests' budgets come from)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from opere_rl.envs import BehaviourPolicy, ExplorationEnv, FrontierPolicy, NearestFrontierPolicy, TargetPolicy
from opere_rl.envs.worlds import World
from opere_rl.envs.workers import Worker, map_tasks

#: Mission budgets (steps of 0.5 s at 1 m/s) within which every shipped policy is tested to cover ≥ 90 %:
#: on a floor plan, the larger of a floor and a step per 1.5 m² of free space reachable from the start.
PROCEDURAL_BUDGET_STEPS = 3000
KTH_BUDGET_STEPS = 3000
STEPS_PER_M2 = 1 / 1.5
POLICIES = ("nearest", "frontier", "target", "behaviour")


def floor_plan_budget(path: str, seed: int) -> int:
    """The mission budget on a floor plan from the world seed ``seed``'s start pose."""
    env = ExplorationEnv(World.from_file(path), world_seed=seed)
    area_m2 = env.reachable_free_cells * env.world.resolution**2
    return max(KTH_BUDGET_STEPS, int(np.ceil(area_m2 * STEPS_PER_M2)))


@dataclass(frozen=True)
class Mission:
    world: str  # a procedural world's name or a floor-plan path
    policy: str
    seed: int  # the reset seed (objects) and, for procedural worlds and floor plans, the start pose's world seed
    steps: int


def make_policy(name: str, seed: int):
    return {"nearest": NearestFrontierPolicy, "frontier": FrontierPolicy, "target": TargetPolicy}[name]() if name != "behaviour" else BehaviourPolicy(seed)


def run_mission(mission: Mission) -> dict:
    """LiDAR/camera coverage at the end (or when no frontier is left), steps taken and the guards' counts."""
    world = World.from_file(mission.world) if mission.world.endswith(".npy") else mission.world
    env = ExplorationEnv(world, world_seed=mission.seed, max_steps=mission.steps)
    policy = make_policy(mission.policy, mission.seed)
    rng = np.random.default_rng(mission.seed)
    observation, info = env.reset(seed=mission.seed)
    still, longest_still, last = 0, 0, observation["pose"][:2].copy()
    for _ in range(mission.steps):
        action = policy(observation) if mission.policy == "nearest" else policy(observation, rng)
        observation, _, terminated, truncated, info = env.step(action)
        still = still + 1 if np.allclose(observation["pose"][:2], last, atol=1e-3) else 0
        longest_still, last = max(longest_still, still), observation["pose"][:2].copy()
        if terminated or truncated:
            break
    keys = ("lidar_coverage", "camera_coverage", "step", "stalls", "goal_switches", "progress_timeouts", "blacklisted")
    return {"mission": mission, "terminated": bool(terminated), "longest_still": longest_still, **{k: info[k] for k in keys}}


class MissionWorker(Worker):
    def run(self, task: Mission) -> dict:
        return run_mission(task)


def run_missions(missions: list[Mission], processes: int = 2) -> list[dict]:
    return list(map_tasks(MissionWorker, (), missions, processes, ordered=True))


def all_missions(kth_folder: Path | None) -> list[Mission]:
    """Every shipped policy on the four procedural worlds (a start pose per policy), and the KTH plans (policies in turn)."""
    missions = [Mission(world, policy, seed=3 + i, steps=PROCEDURAL_BUDGET_STEPS)
                for world in ("corridor", "room", "mine", "cave") for i, policy in enumerate(POLICIES)]
    if kth_folder is not None:
        plans = sorted(kth_folder.glob("*/occ_map.npy"))
        missions += [Mission(str(plan), POLICIES[i % len(POLICIES)], seed=i, steps=floor_plan_budget(str(plan), i)) for i, plan in enumerate(plans)]
    return missions


if __name__ == "__main__":
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else None
    for row in run_missions(all_missions(folder)):  # printed as they finish, in order
        m = row.pop("mission")
        print(Path(m.world).parent.name or m.world, m.policy, m.seed, {k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
