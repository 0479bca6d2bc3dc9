"""The offline dataset: memmap-backed TorchRL replay buffers of whole episodes, splits, samplers,
and reading their rows without keeping them mapped, and the time left in a mission."""

from opere_rl.data.dataset import (
    build_dataset,
    episode_ids,
    episodes_of,
    load_dataset,
    read_meta,
    select_episodes,
    slice_sampler,
    split_episodes,
    transition_sampler,
)
from opere_rl.data.horizon import time_left, with_time_left
from opere_rl.data.rows import gather_rows

__all__ = [
    "build_dataset",
    "episode_ids",
    "episodes_of",
    "gather_rows",
    "load_dataset",
    "read_meta",
    "select_episodes",
    "slice_sampler",
    "split_episodes",
    "time_left",
    "transition_sampler",
    "with_time_left",
]
