"""Sites (opere_rl.envs.sites): the paper's repeated exploration of one world, its mission splits' seeds, the
one start pose (or a random one), and missions that end at the site's budget."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from opere_rl import keys
from opere_rl.envs import TargetPolicy
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.envs.sites import SITE_SPECS, mission_reset_seeds, site_env, site_seed, site_world
from opere_rl.envs.splits import world_seeds
from opere_rl.errors import OpereError

COUNTS = {"train": 15, "validation": 4, "test": 6, "closed_loop": 6}


def test_mission_seeds_are_disjoint_across_splits_and_runs() -> None:
    """Every env.reset seed of every split of runs 0-9 is its own: no test mission is ever simulated for
    training, validation or the closed loop, of its run or another."""
    seen: dict[int, tuple[int, str]] = {}
    for run in range(10):
        for split, seeds in mission_reset_seeds(run, COUNTS).items():
            assert len(seeds) == COUNTS[split]
            for seed in seeds:
                assert seed not in seen, (run, split, seen.get(seed))
                seen[seed] = (run, split)


def test_site_worlds_are_never_a_transfer_world() -> None:
    """The site of run s is no world of any run's transfer splits (at their 100-world maximum), nor another run's site."""
    transfer = set(itertools.chain.from_iterable(
        seeds for run in range(10) for seeds in world_seeds(run, {"train": 100, "validation": 100, "test": 100}).values()))
    sites = [site_seed(run) for run in range(10)]
    assert len(set(sites)) == 10 and not set(sites) & transfer


def test_too_many_missions_are_refused() -> None:
    with pytest.raises(OpereError, match="site: at most"):
        mission_reset_seeds(0, {"test": 10**6})


def test_unknown_environment_has_no_site() -> None:
    with pytest.raises(OpereError, match="envs: no site spec for 'moon'"):
        site_world("moon", 0)


@pytest.mark.parametrize("env_name", sorted(SITE_SPECS))
def test_every_mission_starts_from_the_sites_one_pose(env_name: str) -> None:
    """Missions under different seeds start from the same pose in the same world (its spec's size), and differ
    in what the seed draws (the objects); with random_start the poses differ, each on a reachable free cell."""
    env = site_env(env_name, 3, camera_size=16, map_size=16)
    world = site_world(env_name, 3)
    assert np.array_equal(env.world.free, world.free) and env.world.resolution == world.resolution
    seeds = mission_reset_seeds(3, {"train": 3})["train"]
    poses = [env.reset(seed=s)[0][keys.POSE].copy() for s in seeds]
    assert all(np.array_equal(poses[0], p) for p in poses[1:])
    randomised = site_env(env_name, 3, random_start=True, camera_size=16, map_size=16)
    drawn = [randomised.reset(seed=s)[0][keys.POSE].copy() for s in seeds]
    assert len({tuple(np.round(p[:2], 6)) for p in drawn}) == 3
    for pose in drawn:
        col, row = ((pose[:2] - np.asarray(world.origin)) / world.resolution).astype(int)
        assert world.free[row, col], pose


def test_a_mission_ends_at_the_budget_unless_the_site_is_explored() -> None:
    """A target-policy mission of a 6-step budget in a site it cannot finish in 3 s: decisions at steps 0-5,
    truncated (not terminated) at the last."""
    env = site_env("cave", 0, budget=6, camera_size=16, map_size=16)
    episode = run_episode(env, candidate_policy(TargetPolicy()), seed=mission_reset_seeds(0, {"test": 1})["test"][0])
    assert episode.shape[0] == 6
    assert bool(episode.get(("next", keys.TRUNCATED))[-1]) and not bool(episode.get(("next", keys.TERMINATED)).any())
    assert episode.get(keys.STEP).tolist() == list(range(6))
