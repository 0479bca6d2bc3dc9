"""Sites: the paper's protocol of repeated exploration (Hu et al. 2023, Sec. V-A).

A site is one procedural world, explored again and again from its one start
pose: the behaviour missions logged there train a value, further target-policy
missions there validate and test it, and the closed loop flies the same site.
A mission ends when the site is explored (no candidate left: terminated) or at
the site's budget (truncated). Sizes and budgets (:data:`SITE_SPECS`) are
chosen so that the budget binds: the target policy ends a mission with roughly
70-90 % of the reachable area seen by the LiDAR, as the frontier planners of
the paper's Table 3 do. Where every mission finished, the return would be the
site's total less what was seen, a function of the coverage counts alone.

Every mission is a function of its split's seed and its index
(:func:`~opere_rl.envs.simulate.episode_seed`), and the splits' seeds
(:func:`mission_seeds`) are disjoint, so no test mission is ever simulated
for training, validation or the closed loop.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from opere_rl.envs.exploration import ExplorationEnv
from opere_rl.envs.simulate import episode_seed
from opere_rl.envs.splits import WORLDS_PER_RUN
from opere_rl.envs.worlds import World, make_world
from opere_rl.errors import OpereError

#: Where a run's site seed lies within its block of world seeds (the transfer splits use offsets 0-299).
SITE_OFFSET = 300
#: The mission splits at a site, each simulated under ``seed + offset`` (``seed``: the run's).
MISSION_OFFSETS = {"train": 0, "validation": 250_000, "test": 500_000, "closed_loop": 750_000}
#: Missions per split are indices below this, so that splits never share an episode seed.
MAX_MISSIONS = 250_000


@dataclass(frozen=True)
class SiteSpec:
    """How a procedural environment's sites are made: the generator's ``world`` options (its size) and the
    mission ``budget`` (decision steps of 0.5 s)."""

    world: dict[str, Any] = field(default_factory=dict)
    budget: int = 150


#: Each environment's site size and budget (50 s), chosen on probe worlds (world seeds 1100-1102, no run's
#: site; 2 target-policy missions each, 32 px): the target policy's mean LiDAR coverage at step 100 was
#: 81 % (corridor), 84 % (room), 78 % (mine) and 85 % (cave), and 1 of its 24 missions ended before the budget.
SITE_SPECS: dict[str, SiteSpec] = {
    "corridor": SiteSpec({"length_m": 20.0, "corridors": 1}, 100),
    "room": SiteSpec({"size_m": (35.0, 30.0)}, 100),
    "mine": SiteSpec({"size_m": (35.0, 35.0)}, 100),
    "cave": SiteSpec({"size_m": (25.0, 25.0)}, 100),
}


def site_seed(seed: int) -> int:
    """The procedural world seed of run ``seed``'s site (its own block: never a transfer world of any run)."""
    return WORLDS_PER_RUN * seed + SITE_OFFSET


def site_world(env_name: str, seed: int, spec: SiteSpec | None = None) -> World:
    """Run ``seed``'s site of environment ``env_name`` (:data:`SITE_SPECS` unless ``spec``)."""
    if spec is None:
        if env_name not in SITE_SPECS:
            raise OpereError(f"no site spec for {env_name!r}: choose from {', '.join(SITE_SPECS)}", "envs")
        spec = SITE_SPECS[env_name]
    return make_world(env_name, seed=site_seed(seed), **spec.world)


def site_env(env_name: str, seed: int, *, budget: int | None = None, spec: SiteSpec | None = None,
             random_start: bool = False, **env_kwargs: Any) -> ExplorationEnv:
    """The exploration env of run ``seed``'s site: missions of ``budget`` steps (the spec's by default) from the
    site's one start pose, or, with ``random_start``, from a start drawn per mission; ``env_kwargs`` go to
    :class:`~opere_rl.envs.ExplorationEnv` (image sizes, ...)."""
    spec = spec or SITE_SPECS.get(env_name)
    world = site_world(env_name, seed, spec)
    steps = budget if budget is not None else spec.budget
    return ExplorationEnv(world, world_seed=site_seed(seed), max_steps=steps, random_start=random_start, **env_kwargs)


def mission_seeds(seed: int) -> dict[str, int]:
    """The simulation seed of each mission split of run ``seed``'s site (:data:`MISSION_OFFSETS`): mission i of
    split s starts from ``env.reset(seed=episode_seed(mission_seeds(seed)[s], i))``."""
    return {split: seed + offset for split, offset in MISSION_OFFSETS.items()}


def mission_reset_seeds(seed: int, counts: dict[str, int]) -> dict[str, list[int]]:
    """The ``env.reset`` seeds of ``counts[split]`` missions of each split of run ``seed`` (disjoint across
    splits and runs of seeds below :data:`MAX_MISSIONS`' spacing)."""
    too_many = {split: n for split, n in counts.items() if n > MAX_MISSIONS}
    if too_many:
        raise OpereError(f"at most {MAX_MISSIONS} missions per split, got {too_many}", "site")
    base = mission_seeds(seed)
    return {split: [episode_seed(base[split], i) for i in range(int(n))] for split, n in counts.items()}
