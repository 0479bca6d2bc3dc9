"""Flat steps [N] with contiguous episodes <-> padded episode tensors [E, T].

The estimators work on padded tensors: row ``i`` is episode ``i`` in storage
order, column ``t`` its step ``t``; ``mask`` [E, T] marks the real steps.
"""

from __future__ import annotations

import torch

from opere_rl.errors import OpereError


def episode_lengths(episode: torch.Tensor) -> torch.Tensor:
    """int64 [E]: the number of steps of each episode, in storage order.

    Args:
        episode: int [N], the episode id of each step; episodes contiguous.

    Raises:
        OpereError: if an episode's steps are not contiguous.
    """
    ids, lengths = torch.unique_consecutive(episode.reshape(-1), return_counts=True)
    values, counts = torch.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise OpereError(f"the steps of episode {int(values[counts > 1][0])} are not contiguous "
                         "(its rows are interleaved with another episode's)")
    return lengths


def episode_of_step(lengths: torch.Tensor) -> torch.Tensor:
    """int64 [N]: the episode index (0 .. E-1) of each step."""
    return torch.arange(len(lengths), device=lengths.device).repeat_interleave(lengths)


def step_in_episode(lengths: torch.Tensor) -> torch.Tensor:
    """int64 [N]: the position of each step within its episode (0 at its first step)."""
    starts = lengths.cumsum(0) - lengths
    return torch.arange(int(lengths.sum()), device=lengths.device) - starts.repeat_interleave(lengths)


def first_steps(lengths: torch.Tensor) -> torch.Tensor:
    """bool [N]: True at the first step of each episode."""
    return step_in_episode(lengths) == 0


def pad_episodes(values: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Scatter flat per-step ``values`` [N, ...] into a zero-padded [E, T, ...] (T the longest episode)."""
    padded = values.new_zeros((len(lengths), int(lengths.max()), *values.shape[1:]))
    padded[episode_of_step(lengths), step_in_episode(lengths)] = values
    return padded


def episode_mask(lengths: torch.Tensor) -> torch.Tensor:
    """bool [E, T]: True at the real (not padded) steps."""
    return torch.arange(int(lengths.max()), device=lengths.device) < lengths[:, None]


def discounts(horizon: int, gamma: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """[T]: γ^t for t = 0 .. horizon-1."""
    return gamma ** torch.arange(horizon, dtype=dtype)


def discounted_returns(reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """[E]: Σ_t γ^t r_t of each episode, from zero-padded rewards [E, T]."""
    return (reward * discounts(reward.shape[-1], gamma, reward.dtype)).sum(-1)
