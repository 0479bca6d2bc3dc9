"""The offline dataset: memmap-backed TorchRL replay buffers of whole episodes, splits, samplers,
reading their rows without keeping them mapped, the time left in a mission, and random image shifts for training."""

from opere_rl.data.augment import random_shift, shift_images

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
    "random_shift",
    "read_meta",
    "select_episodes",
    "shift_images",
    "slice_sampler",
    "split_episodes",
    "time_left",
    "transition_sampler",
    "with_time_left",
]
