"""Importance-sampling estimators as pure functions on padded episodes.

Inputs are zero-padded [E, T] tensors (see :mod:`opere_rl.data.episodes`):
``reward`` r_t, ``log_ratio`` log π(a_t|s_t) − log μ(a_t|s_t) (target over
behaviour), ``mask`` (real steps), and for the doubly robust estimators the
model's ``q`` = Q̂(s_t, a_t) and ``v`` = Σ_a π(a|s_t) Q̂(s_t, a). Padded steps
must hold zeros in ``reward``, ``q`` and ``v``.

The mean-type estimators (``*_returns``) give one unbiased term per episode
[E]; their estimate is the mean. The weighted estimators take episode weights
[B, E] (ones for the estimate, bootstrap counts for resamples) and give [B]
estimates; they are consistent but biased. All estimate E_π[Σ_t γ^t r_t].

References: Precup, Sutton, Singh (2000) for IS/PDIS and their weighted forms;
Jiang & Li (2016) for DR; Thomas & Brunskill (2016) for WDR.
"""

from __future__ import annotations

import torch

from opere_rl.data.episodes import discounted_returns, discounts


def cumulative_ratios(log_ratio: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[E, T]: w_t = Π_{t' ≤ t} π(a_t'|s_t') / μ(a_t'|s_t').

    After an episode ends its last weight carries on over the padding, so that
    the per-step normalisers of the weighted estimators count every episode.
    """
    return log_ratio.masked_fill(~mask, 0.0).cumsum(-1).exp()


def previous_ratios(ratios: torch.Tensor) -> torch.Tensor:
    """[E, T]: w_{t-1}, with w_{-1} = 1."""
    return torch.cat([torch.ones_like(ratios[:, :1]), ratios[:, :-1]], dim=-1)


def is_returns(reward: torch.Tensor, log_ratio: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """[E]: trajectory-wise IS terms w_{T-1} Σ_t γ^t r_t (for horizon 1: IPW)."""
    return cumulative_ratios(log_ratio, mask)[:, -1] * discounted_returns(reward, gamma)


def pdis_returns(reward: torch.Tensor, log_ratio: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """[E]: per-decision IS terms Σ_t γ^t w_t r_t."""
    return discounted_returns(cumulative_ratios(log_ratio, mask) * reward, gamma)


def dr_returns(
    reward: torch.Tensor, log_ratio: torch.Tensor, mask: torch.Tensor, q: torch.Tensor, v: torch.Tensor, gamma: float
) -> torch.Tensor:
    """[E]: doubly robust terms Σ_t γ^t (w_t (r_t − Q̂(s_t, a_t)) + w_{t-1} V̂(s_t))."""
    ratios = cumulative_ratios(log_ratio, mask)
    return discounted_returns(ratios * (reward - q) + previous_ratios(ratios) * v, gamma)


def weighted_mean(terms: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """[B]: Σ_i c_i x_i / Σ_i c_i of per-episode ``terms`` [E] under episode weights [B, E]."""
    return weights @ terms / weights.sum(-1)


def wis(reward: torch.Tensor, log_ratio: torch.Tensor, mask: torch.Tensor, gamma: float, weights: torch.Tensor) -> torch.Tensor:
    """[B]: weighted IS Σ_i c_i w_i G_i / Σ_i c_i w_i (for horizon 1: SNIPW); 0 where every weight is 0."""
    final = cumulative_ratios(log_ratio, mask)[:, -1]
    return _safe_ratio(weights @ (final * discounted_returns(reward, gamma)), weights @ final)


def wpdis(reward: torch.Tensor, log_ratio: torch.Tensor, mask: torch.Tensor, gamma: float, weights: torch.Tensor) -> torch.Tensor:
    """[B]: weighted per-decision IS Σ_t γ^t Σ_i c_i w_{i,t} r_{i,t} / Σ_i c_i w_{i,t}."""
    ratios = cumulative_ratios(log_ratio, mask)
    per_step = _safe_ratio(weights @ (ratios * reward), weights @ ratios)
    return per_step @ discounts(reward.shape[-1], gamma, reward.dtype)


def wdr(
    reward: torch.Tensor,
    log_ratio: torch.Tensor,
    mask: torch.Tensor,
    q: torch.Tensor,
    v: torch.Tensor,
    gamma: float,
    weights: torch.Tensor,
) -> torch.Tensor:
    """[B]: weighted doubly robust: DR with w_t and w_{t-1} normalised over episodes at each step."""
    ratios = cumulative_ratios(log_ratio, mask)
    previous = previous_ratios(ratios)
    correction = _safe_ratio(weights @ (ratios * (reward - q)), weights @ ratios)
    baseline = _safe_ratio(weights @ (previous * v), weights @ previous)
    return (correction + baseline) @ discounts(reward.shape[-1], gamma, reward.dtype)


def _safe_ratio(numerator: torch.Tensor, denominator: torch.Tensor) -> torch.Tensor:
    """numerator / denominator, 0 where the denominator is 0 (no episode has weight there)."""
    return torch.where(denominator > 0, numerator / denominator.where(denominator > 0, 1.0), 0.0)
