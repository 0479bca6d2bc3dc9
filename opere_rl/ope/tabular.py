"""Exact tabular estimators on the empirical MDP: FQE, the flow-equation occupancy and DICE's Lagrangian.

The empirical MDP of logged transitions (s, a, r, s', terminated) over S
states and K actions: visit counts n(s, a), mean rewards r̂(s, a),
transition probabilities P̂(s'|s, a) from the non-terminal transitions (a
terminated transition goes to an absorbing, zero-reward state, so its row of
P̂ sums to less than 1) and the initial distribution μ̂₀ of the episodes' first
states. A truncated, not terminated, last step is an ordinary transition to
its next state: the value continues past the cut, so these estimators value
the (stationary) MDP, not the truncated episode; for a finite horizon put the
time step into the state index (or terminate at the horizon). Pairs (s, a)
never visited are absorbing with zero reward.

Every function takes a leading batch of B weightings of the data (episode
bootstrap counts, ones for the estimate) and works on dense [B, SK, SK]
matrices: meant for small tables (SK up to a few thousand).
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class EmpiricalMDP(NamedTuple):
    """The empirical MDP of a weighting of the data (B weightings, S states, K actions)."""

    counts: torch.Tensor  # [B, S, K] weighted visits n(s, a)
    reward: torch.Tensor  # [B, S, K] mean reward r̂(s, a), 0 where unvisited
    transition: torch.Tensor  # [B, S, K, S] P̂(s'|s, a), rows summing to P̂(not terminated|s, a)
    initial: torch.Tensor  # [B, S] μ̂₀(s)


def empirical_mdp(
    state: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    next_state: torch.Tensor,
    terminated: torch.Tensor,
    first: torch.Tensor,
    step_weights: torch.Tensor,
    n_states: int,
    n_actions: int,
) -> EmpiricalMDP:
    """The empirical MDP under B weightings of the N logged steps.

    Args:
        state, action, next_state: int64 [N] indices (states in 0 .. S-1, actions in 0 .. K-1).
        reward: float [N].
        terminated: bool [N], True where the step ended the episode in a terminal state.
        first: bool [N], True at the first step of each episode.
        step_weights: float [B, N], the weight of each step (its episode's bootstrap count).
        n_states, n_actions: S and K.
    """
    batch, dtype = step_weights.shape[0], step_weights.dtype
    pair = state * n_actions + action
    counts = step_weights.new_zeros(batch, n_states * n_actions).index_add_(1, pair, step_weights)
    reward_sum = step_weights.new_zeros(batch, n_states * n_actions).index_add_(1, pair, step_weights * reward.to(dtype))
    continuing = step_weights * (~terminated).to(dtype)
    flow = step_weights.new_zeros(batch, n_states * n_actions * n_states).index_add_(1, pair * n_states + next_state, continuing)
    start = step_weights.new_zeros(batch, n_states).index_add_(1, state, step_weights * first.to(dtype))
    visited = counts.clamp(min=torch.finfo(dtype).tiny)
    return EmpiricalMDP(
        counts=counts.reshape(batch, n_states, n_actions),
        reward=(reward_sum / visited).reshape(batch, n_states, n_actions),
        transition=(flow.reshape(batch, -1, n_states) / visited[..., None]).reshape(batch, n_states, n_actions, n_states),
        initial=start / start.sum(-1, keepdim=True),
    )


def policy_transition(transition: torch.Tensor, policy: torch.Tensor) -> torch.Tensor:
    """[B, SK, SK]: P̂π((s, a) → (s', a')) = P̂(s'|s, a) π(a'|s') from P̂ [B, S, K, S] and π [S, K]."""
    batch, n_states, n_actions, _ = transition.shape
    return (transition[..., None] * policy).reshape(batch, n_states * n_actions, n_states * n_actions)


def tabular_fqe(mdp: EmpiricalMDP, policy: torch.Tensor, gamma: float) -> torch.Tensor:
    """[B, S, K]: Q^π of the empirical MDP, the solution of (I − γ P̂π) Q = r̂ (FQE's fixed point).

    Raises:
        ValueError: where the system is singular (γ = 1 and a recurrent class that never terminates).
    """
    batch, n_states, n_actions = mdp.reward.shape
    system = _identity_minus(gamma * policy_transition(mdp.transition, policy))
    q = _solve(system, mdp.reward.reshape(batch, -1, 1))
    return q.reshape(batch, n_states, n_actions)


def discounted_occupancy(mdp: EmpiricalMDP, policy: torch.Tensor, gamma: float) -> torch.Tensor:
    """[B, S, K]: d^π(s, a) = Σ_t γ^t Pr_π(s_t = s, a_t = a) on the empirical MDP from μ̂₀.

    The solution of the flow equations d = μ̂₀π + γ (P̂π)ᵀ d: a model-based
    answer, the dual of :func:`tabular_fqe`'s system (its value Σ d^π r̂ is
    FQE's). :func:`dice_saddle_point` solves DICE's own Lagrangian.
    """
    batch, n_states, n_actions = mdp.reward.shape
    system = _identity_minus(gamma * policy_transition(mdp.transition, policy)).transpose(-1, -2)
    start = (mdp.initial[..., None] * policy).reshape(batch, -1, 1)
    return _solve(system, start).reshape(batch, n_states, n_actions)


class DICESaddlePoint(NamedTuple):
    """The tabular DICE solution: the correction ζ [B, S, K] (0 on pairs the data never visit) and the value E_D[ζ r̂] [B]."""

    zeta: torch.Tensor
    value: torch.Tensor


def dice_saddle_point(
    mdp: EmpiricalMDP,
    policy: torch.Tensor,
    gamma: float,
    *,
    alpha_q: float,
    alpha_zeta: float,
    alpha_r: float,
    alpha_lambda: float,
) -> DICESaddlePoint:
    """The saddle point of the regularised DICE Lagrangian over the empirical MDP, ζ unconstrained, in float64.

    With d = d^D(s, a) the data's per-step distribution (D = diag d), μ = μ̂₀π,
    F = γP̂π − I [SK, SK] and n = 1 − γ Σ_s' P̂(s'|s, a), this is the Lagrangian
    of :mod:`opere_rl.objectives.dice` with ν and ζ tabular:

        L(ν, ζ, λ) = μᵀν + α_λ λ + ζᵀD (α_R r̂ + F ν − α_λ λ n) + α_Q/2 νᵀDν − α_ζ/2 ζᵀDζ,

    min over ν, λ and max over ζ. ν and ζ range over the pairs the data visit;
    ν is 0 elsewhere (the value the empirical MDP gives a pair never tried:
    L has no term that pins ν there, and left free it makes L unbounded below
    wherever π reaches such a pair). Its stationarity conditions, in ν̃ = α_Q ν
    and λ̃ = α_Q α_λ λ, are one linear system, solved exactly:

        D ν̃ + FᵀD ζ = −μ,   F ν̃ − α_Q α_ζ ζ − λ̃ n = −α_Q α_R r̂,   nᵀD ζ = 1 (α_λ > 0; else λ̃ = 0).

    For α_Q > 0 it is the saddle point itself. At α_Q = 0 (DualDICE's and
    BestDICE's setting) it is the α_Q → 0⁺ limit of the saddle points: D ζ is
    the point nearest (in ‖·‖_{D⁻¹}) to solving the flow equations
    (I − γP̂πᵀ) D ζ = μ restricted to the visited pairs, under nᵀD ζ = 1 when
    α_λ > 0. So the value E_D[ζ r̂]:

    - equals tabular FQE's whenever α_Q = 0 and the data visit every pair π
      reaches (D ζ = d^π solves the flow equations, and nᵀd^π = 1);
    - equals it for DualDICE (α_Q = 0, α_λ = 0) always: the restricted flow
      equations are FQE's with Q = 0 on pairs never tried;
    - departs from it for BestDICE (α_λ > 0) where π reaches pairs never
      tried: the normalisation moves their missing mass onto the visited pairs;
    - departs from it for α_Q > 0, coverage or not: the ν regulariser biases it.

    ζ ≥ 0 (BestDICE's positivity) is not imposed. α_R and α_ζ matter only for α_Q > 0.

    Args:
        mdp: the empirical MDP of B weightings of the data.
        policy: π [S, K].
        gamma: discount.
        alpha_q, alpha_zeta, alpha_r, alpha_lambda: α_Q, α_ζ, α_R, α_λ, all but α_R ≥ 0.

    Raises:
        ValueError: on a negative α_Q, α_ζ or α_λ, or a singular system (γ = 1 and π loops forever in the visited pairs).
    """
    if min(alpha_q, alpha_zeta, alpha_lambda) < 0:
        raise ValueError(f"need alpha_q, alpha_zeta, alpha_lambda >= 0; got {alpha_q}, {alpha_zeta}, {alpha_lambda}")
    mdp = EmpiricalMDP(*(x.to(torch.float64) for x in mdp))
    batch, n_states, n_actions = mdp.reward.shape
    size = n_states * n_actions
    d = mdp.counts.reshape(batch, size) / mdp.counts.sum((-2, -1))[:, None]
    system, rhs = _dice_system(mdp, policy.to(torch.float64), gamma, d, alpha_q, alpha_zeta, alpha_r, alpha_lambda > 0)
    zeta = _solve(system, rhs[..., None])[:, size : 2 * size, 0]
    value = (d * zeta * mdp.reward.reshape(batch, size)).sum(-1)
    return DICESaddlePoint(zeta=zeta.reshape(batch, n_states, n_actions), value=value)


def _dice_system(
    mdp: EmpiricalMDP,
    policy: torch.Tensor,
    gamma: float,
    d: torch.Tensor,
    alpha_q: float,
    alpha_zeta: float,
    alpha_r: float,
    normalised: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The stationarity system of :func:`dice_saddle_point` in (ν̃, ζ, λ̃): matrix [B, 2SK+1, 2SK+1], right side [B, 2SK+1].

    d [B, SK] is d^D. Rows of a pair the data never visit set its ν̃ and ζ to 0;
    without normalisation the last row sets λ̃ to 0.
    """
    batch, size = d.shape
    seen = (d > 0).to(d.dtype)
    mask = seen[:, :, None] * seen[:, None, :]
    eye = torch.eye(size, dtype=d.dtype).expand(batch, size, size)
    flow = (gamma * policy_transition(mdp.transition, policy) - eye) * mask  # F on the visited pairs
    n = (1.0 - gamma * mdp.transition.sum(-1)).reshape(batch, size) * seen
    unseen = torch.diag_embed(1.0 - seen)
    column = torch.zeros(batch, size, 1, dtype=d.dtype)
    nu_rows = torch.cat([torch.diag_embed(d) + unseen, flow.transpose(-1, -2) * d[:, None, :], column], -1)
    zeta_rows = torch.cat([flow, unseen - alpha_q * alpha_zeta * torch.diag_embed(seen), -n[..., None]], -1)
    if normalised:
        last = torch.cat([column.transpose(-1, -2), (d * n)[:, None, :], torch.zeros(batch, 1, 1, dtype=d.dtype)], -1)
    else:
        last = torch.cat([column.transpose(-1, -2), column.transpose(-1, -2), torch.ones(batch, 1, 1, dtype=d.dtype)], -1)
    mu = (mdp.initial[..., None] * policy).reshape(batch, size) * seen
    reward = mdp.reward.reshape(batch, size) * seen
    rhs = torch.cat([-mu, -alpha_q * alpha_r * reward, torch.full((batch, 1), float(normalised), dtype=d.dtype)], -1)
    return torch.cat([nu_rows, zeta_rows, last], -2), rhs


def state_values(q: torch.Tensor, policy: torch.Tensor) -> torch.Tensor:
    """[B, S]: V^π(s) = Σ_a π(a|s) Q(s, a)."""
    return (q * policy).sum(-1)


def initial_value(mdp: EmpiricalMDP, q: torch.Tensor, policy: torch.Tensor) -> torch.Tensor:
    """[B]: Σ_s μ̂₀(s) V^π(s), the expected discounted return from the initial distribution."""
    return (mdp.initial * state_values(q, policy)).sum(-1)


def _identity_minus(matrix: torch.Tensor) -> torch.Tensor:
    """I − matrix for a batch of square matrices [B, M, M]."""
    return torch.eye(matrix.shape[-1], dtype=matrix.dtype, device=matrix.device) - matrix


def _solve(system: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """torch.linalg.solve, with a ValueError that says why the empirical MDP's system can be singular."""
    try:
        return torch.linalg.solve(system, rhs)
    except torch.linalg.LinAlgError as error:
        raise ValueError(
            "the empirical MDP's Bellman system is singular: with gamma = 1 the target policy can loop "
            "forever in the logged states without terminating; use gamma < 1 or data whose episodes terminate"
        ) from error
