"""Which procedural worlds a run trains, tunes and tests on: disjoint blocks of world seeds, so that no
test world is ever trained or tuned on, within a run or across runs and recipes."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from opere_rl.envs.worlds import GENERATORS
from opere_rl.errors import OpereError

#: Run s draws its world seeds from [WORLDS_PER_RUN · s, WORLDS_PER_RUN · (s + 1)).
WORLDS_PER_RUN = 1000
#: Where each split's world seeds start within a run's block (at most 100 worlds per split).
SPLIT_OFFSETS = {"train": 0, "validation": 100, "test": 200}


def world_seeds(seed: int, counts: Mapping[str, int]) -> dict[str, list[int]]:
    """The procedural world seeds of run ``seed``: ``counts["train"]`` training, ``counts["validation"]``
    validation and ``counts["test"]`` test worlds (each at most 100), disjoint within the run and from every
    other run's."""
    too_many = {split: int(counts[split]) for split in SPLIT_OFFSETS if int(counts[split]) > 100}
    if too_many:
        raise OpereError(f"at most 100 worlds per split (their seeds would overlap the next split's), got {too_many}", "worlds")
    return {split: [WORLDS_PER_RUN * seed + offset + i for i in range(int(counts[split]))] for split, offset in SPLIT_OFFSETS.items()}


def check_env_names(names: Iterable[str], key: str = "envs") -> None:
    """OpereError naming config ``key`` unless every name in ``names`` is a procedural world's (:data:`GENERATORS`)."""
    unknown = set(names) - set(GENERATORS)
    if unknown:
        raise OpereError(f"unknown environments {sorted(unknown)}: choose from {', '.join(GENERATORS)}", key)
