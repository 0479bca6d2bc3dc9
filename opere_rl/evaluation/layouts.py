"""Where one (environment, seed) run's missions happen, under either evaluation protocol.

- :func:`site_layout`, the paper's: one site (:mod:`opere_rl.envs.sites`) per run; behaviour missions from the
  site's start train, target-policy missions under seeds of their own validate and test, and the closed loop
  flies further missions there, every mission with the site's budget.
- :func:`transfer_layout`: disjoint training, validation and test worlds (:func:`~opere_rl.envs.splits.world_seeds`)
  and, where given, a real floor plan: a building never seen.

Examples:
    >>> layout = site_layout("mine", 0, behaviour_missions=12, validation_missions=2, test_missions=4,
    ...                      closed_loop_missions=4)
    >>> layout.protocol, layout.horizon, layout.splits["train"], layout.splits["test"]
    ('site', 100, [('site', 'behaviour', 12, 0)], [('site', 'target', 4, 500000)])
    >>> transfer_layout("cave", 1, worlds={"train": 2, "validation": 1, "test": 1}, episodes=(1, 1, 2),
    ...                 max_steps=100, closed_loop_steps=60, closed_loop_seed=7).splits["test"]
    [(1200, 'target', 2, 500001)]
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.sites import SITE_SPECS, mission_reset_seeds, mission_seeds, site_env, site_seed
from opere_rl.envs.splits import world_seeds
from opere_rl.envs.worlds import World

#: Test (and validation) missions of the transfer protocol are simulated under seed + this (never a training seed).
TRANSFER_TEST_SEED_OFFSET = 500_000

#: One dataset's missions in one world: (world, policy, count, simulation seed); ``world`` a procedural world
#: seed, ``"kth"`` (the floor plan) or ``"site"``; ``policy`` ``"behaviour"`` or ``"target"``.
Missions = tuple[Any, str, int, int]


@dataclass(frozen=True)
class RunLayout:
    """Where one (environment, seed) run's missions happen.

    ``env(world, max_steps=None)`` makes the env of a world; ``splits`` holds each dataset's
    :data:`Missions` (the training split may list several worlds); ``evaluation_world`` hosts the regret's
    decision points (replaying the test missions, simulated under ``test_seed``) and the closed loop, whose
    missions start from ``closed_loop_seeds`` and last ``closed_loop_steps``; ``horizon`` is the missions'
    budget (what ``time_left`` counts down from); ``record`` is what a results file keeps of the worlds.
    """

    protocol: str
    env: Callable[..., ExplorationEnv]
    horizon: int
    splits: dict[str, list[Missions]]
    evaluation_world: Any
    test_seed: int
    closed_loop_seeds: list[int]
    closed_loop_steps: int
    record: dict[str, Any]


def world_env(env_name: str, world: str | int, *, seed: int, max_steps: int, kth_plan: str | None = None,
              **env_kwargs: Any) -> ExplorationEnv:
    """The env of procedural world seed ``world`` (an int) of kind ``env_name``, or, for ``world="kth"``, of the
    floor plan file ``kth_plan`` under world seed ``seed``; ``env_kwargs`` (image sizes) go to :class:`ExplorationEnv`."""
    if world == "kth":
        if kth_plan is None:
            raise ValueError("world 'kth' needs kth_plan, the floor plan's file")
        return ExplorationEnv(World.from_file(kth_plan), world_seed=seed, max_steps=max_steps, **env_kwargs)
    return ExplorationEnv(env_name, world_seed=int(world), max_steps=max_steps, **env_kwargs)


def transfer_layout(env_name: str, seed: int, *, worlds: Mapping[str, int], episodes: tuple[int, int, int],
                    max_steps: int, closed_loop_steps: int, closed_loop_seed: int, kth_plan: str | None = None,
                    kth_episodes: int = 1, **env_kwargs: Any) -> RunLayout:
    """Run ``seed``'s transfer layout: ``worlds[split]`` worlds per split, ``episodes`` = (behaviour episodes per
    training world, target episodes per validation world, per test world), a KTH split of ``kth_episodes`` on
    ``kth_plan`` where given; the first test world hosts regret and one closed-loop mission of
    ``closed_loop_steps`` from ``closed_loop_seed``. ``env_kwargs`` (image sizes) go to every env."""
    seeds = world_seeds(seed, worlds)
    train, validation, test = (int(n) for n in episodes)
    held_out = seed + TRANSFER_TEST_SEED_OFFSET
    splits = {
        "train": [(w, "behaviour", train, seed) for w in seeds["train"]],
        "validation": [(w, "target", validation, held_out) for w in seeds["validation"]],
        "test": [(w, "target", test, held_out) for w in seeds["test"]],
    }
    if kth_plan is not None:
        splits["kth"] = [("kth", "target", int(kth_episodes), held_out)]

    env = partial(_transfer_env, env_name, seed, int(max_steps), kth_plan, env_kwargs)
    record = {**seeds, "kth": Path(kth_plan).parent.name if kth_plan else None}
    return RunLayout("transfer", env, int(max_steps), splits, seeds["test"][0], held_out, [int(closed_loop_seed)],
                     int(closed_loop_steps), record)


def site_layout(env_name: str, seed: int, *, behaviour_missions: int, validation_missions: int, test_missions: int,
                closed_loop_missions: int, starts: str = "fixed", budget: int | None = None,
                **env_kwargs: Any) -> RunLayout:
    """Run ``seed``'s site of ``env_name`` (:data:`~opere_rl.envs.sites.SITE_SPECS`): the mission counts per split,
    ``starts`` ``"fixed"`` (every mission from the site's one start pose) or ``"random"`` (one drawn per mission),
    missions of ``budget`` steps (None: the site's own). ``env_kwargs`` (image sizes) go to every env."""
    if starts not in ("fixed", "random"):
        raise ValueError(f"starts must be 'fixed' or 'random', got {starts!r}")
    spec = SITE_SPECS[env_name]
    steps = int(budget or spec.budget)
    seeds = mission_seeds(seed)
    splits = {
        "train": [("site", "behaviour", int(behaviour_missions), seeds["train"])],
        "validation": [("site", "target", int(validation_missions), seeds["validation"])],
        "test": [("site", "target", int(test_missions), seeds["test"])],
    }
    closed_loop = mission_reset_seeds(seed, {"closed_loop": int(closed_loop_missions)})["closed_loop"]
    env = partial(_site_env, env_name, seed, steps, starts == "random", env_kwargs)
    record = {"site": site_seed(seed), "size": dict(spec.world), "budget": steps, "missions": seeds, "starts": starts}
    return RunLayout("site", env, steps, splits, "site", seeds["test"], closed_loop, steps, record)


def _transfer_env(env_name: str, seed: int, budget: int, kth_plan: str | None, env_kwargs: dict, world: Any,
                  max_steps: int | None = None) -> ExplorationEnv:
    """A transfer layout's env of ``world``, missions of ``max_steps`` or ``budget`` steps."""
    return world_env(env_name, world, seed=seed, max_steps=max_steps or budget, kth_plan=kth_plan, **env_kwargs)


def _site_env(env_name: str, seed: int, budget: int, random_start: bool, env_kwargs: dict, world: Any = "site",
              max_steps: int | None = None) -> ExplorationEnv:
    """The site's env (every ``world`` of a site layout is the site), missions of ``max_steps`` or ``budget`` steps."""
    return site_env(env_name, seed, budget=max_steps or budget, random_start=random_start, **env_kwargs)
