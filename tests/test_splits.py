"""World splits (opere_rl.envs.splits): disjoint seed blocks across splits and runs, and clear errors."""

from __future__ import annotations

import pytest

from opere_rl.envs.splits import WORLDS_PER_RUN, check_env_names, world_seeds
from opere_rl.errors import OpereError


def test_splits_are_disjoint_within_and_across_runs_even_at_their_largest() -> None:
    seen: set[int] = set()
    for run in range(3):
        splits = world_seeds(run, {"train": 100, "validation": 100, "test": 100})
        assert [len(v) for v in splits.values()] == [100, 100, 100]
        for seeds in splits.values():
            assert all(WORLDS_PER_RUN * run <= s < WORLDS_PER_RUN * (run + 1) for s in seeds)
            assert not seen & set(seeds)
            seen |= set(seeds)
    assert world_seeds(2, {"train": 2, "validation": 1, "test": 1}) == {"train": [2000, 2001], "validation": [2100], "test": [2200]}


def test_a_split_too_large_to_stay_disjoint_is_an_error_naming_worlds() -> None:
    with pytest.raises(OpereError, match=r"^worlds: at most 100 worlds per split .* \{'train': 101\}"):
        world_seeds(0, {"train": 101, "validation": 1, "test": 1})


def test_unknown_environment_names_are_an_error_naming_the_key() -> None:
    check_env_names(["corridor", "cave"])
    with pytest.raises(OpereError, match=r"^env_name: unknown environments \['moon'\]: choose from corridor"):
        check_env_names(["moon"], "env_name")
