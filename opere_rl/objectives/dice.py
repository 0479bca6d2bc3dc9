"""DICE: the policy value from the distribution correction ζ(s, a) = d^π(s, a) / d^D(s, a).

The regularised Lagrangian of Yang et al. (2020, "Off-Policy Evaluation via
the Regularized Lagrangian"), for the data distribution d^D of (s, a, r, s'),
the initial distribution μ₀ and the discount γ' = γ (1 − end) of each step:

    L(ν, ζ, λ) = E_{s₀~μ₀, a₀~π}[ν(s₀, a₀)] + α_λ λ
               + E_D[ζ(s, a) (α_R r + γ' Σ_a' π(a'|s') ν(s', a') − ν(s, a) − α_λ λ n)]
               + α_Q E_D[ν(s, a)² / 2] − α_ζ E_D[ζ(s, a)² / 2],

minimised over ν and λ and maximised over ζ (ζ ≥ 0 with ``positive_zeta``:
ζ is the square of the network's output), with n = 1 − γ'. A step ends
(γ' = 0) where it terminated or, in data that carry the time left, where no
time is left after it (``("next", "time_left") <= 0``: a fixed-budget
mission's end is terminal whatever the truncation flag says). With α_Q = 0
its saddle point has ζ d^D = d^π, the (unnormalised) discounted occupancy
Σ_t γ^t Pr_π(s_t = s, a_t = a) of episodes that end, so V = E_D[ζ r].
Summing the flow equations gives E_D[ζ n] = 1, the normalisation constraint
λ enforces (BestDICE divides its estimate by it). The initial-state term uses
weight 1 instead of the paper's (1 − γ), so that γ = 1 works with episodes
that end: for episodes that never end ζ is the paper's correction divided by
(1 − γ) and E_D[ζ n] = 1 is its E_D[ζ] = 1. With γ = 1 and no step that ends,
the Lagrangian has no saddle point (adding a constant to ν changes no residual).

The variants (:data:`DICE_VARIANTS`):

- ``bestdice`` (dice_rl's recommended setting for the policy value): α_Q = 0,
  α_ζ = 1, α_R = 1, α_λ = 1, ζ ≥ 0. Its ν is Q^π of the shifted reward
  r − ζ* − λ n, not Q^π: read the policy value from ζ.
- ``primal`` (the primal-regularised setting, α_Q = 1, α_ζ = 0, α_R = 1, no λ,
  ζ unconstrained): maximising over ζ forces every residual to 0, so ν is
  Q^π itself and Σ_a π(a|s) ν(s, a) is V^π(s) (:meth:`DICELoss.state_value`).
- ``dualdice``: α_R = 0, α_λ = 0 (no normalisation), ζ unconstrained, f(x) = x²/2 on ζ.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from opere_rl.keys import (
    ACTION, CANDIDATE_MASK, DICE_NU, DICE_ZETA, DONE, NEXT, REWARD, STEP, TARGET_ACTION_PROBS, TERMINATED, TIME_LEFT,
)
from opere_rl.objectives.fqe import fqe_state_value, run_functional
from opere_rl.objectives.keys import InKeysFromTensorKeys, nested_key

#: Regularisation settings of the named DICE estimators (keyword arguments of :class:`DICELoss`).
DICE_VARIANTS: dict[str, dict[str, float | bool]] = {
    "bestdice": {"alpha_q": 0.0, "alpha_zeta": 1.0, "alpha_r": 1.0, "alpha_lambda": 1.0, "positive_zeta": True},
    "primal": {"alpha_q": 1.0, "alpha_zeta": 0.0, "alpha_r": 1.0, "alpha_lambda": 0.0, "positive_zeta": False},
    "dualdice": {"alpha_q": 0.0, "alpha_zeta": 1.0, "alpha_r": 0.0, "alpha_lambda": 0.0, "positive_zeta": False},
}


class DICELoss(InKeysFromTensorKeys, LossModule):
    """The three players of the regularised DICE Lagrangian (module docstring), one gradient step per call.

    Returns ``loss_nu`` (L as a function of ν, ζ and λ held fixed),
    ``loss_zeta`` (−L as a function of ζ), ``loss_lambda`` (L as a function of
    λ) — their sum can be minimised with one optimiser over
    ``loss.parameters()`` (gradient descent–ascent) — and, detached,
    ``value_estimate`` (E_batch[ζ r], divided by E_batch[ζ n] when α_λ > 0) and
    ``normaliser`` (E_batch[ζ n], 1 at the saddle point).

    The initial-state term: with ``first_step_share`` p (the dataset's share of
    steps with ``step == 0``), mean_batch(1[step = 0] Σ_a π(a|s) ν(s, a)) / p,
    an unbiased estimate of E_{μ₀}[Σ_a π ν] from any batch; without it, the
    mean over the batch's first steps (0 where it holds none, so its
    expectation is E_{μ₀} times the chance that a batch holds one).
    ν and ζ are TensorDict modules writing ``nu`` and ``zeta`` ``[..., K]``,
    one value per candidate. Reads their ``in_keys`` at the root and under
    ``"next"``, ``action``, ``step``, ``(target, action_probs)`` ``[..., K]`` at the
    root and under ``"next"``, ``candidate_mask`` (where present, both),
    ``("next", reward)``, ``("next", done)``, ``("next", terminated)`` and
    ``("next", time_left)`` (where present: no time left ends the step).

    Args:
        nu_network: ν (writes ``nu`` ``[..., K]``).
        zeta_network: ζ before positivity (writes ``zeta`` ``[..., K]``).
        gamma: discount.
        alpha_q, alpha_zeta, alpha_r, alpha_lambda: α_Q, α_ζ, α_R, α_λ.
        positive_zeta: ζ = (network output)².
        first_step_share: the dataset's share of first steps (``step == 0``), in (0, 1]; ``None``:
            the batch's first steps averaged.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torch import nn
        >>> nu = TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["nu"])
        >>> zeta = TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["zeta"])
        >>> probs = TensorDict(action_probs=torch.full((4, 2), 0.5), batch_size=[4])
        >>> flags = torch.zeros(4, 1, dtype=torch.bool)
        >>> batch = TensorDict(observation=torch.randn(4, 3), action=torch.tensor([0, 1, 1, 0]),
        ...     step=torch.tensor([0, 1, 0, 1]), target=probs,
        ...     next=TensorDict(observation=torch.randn(4, 3), reward=torch.ones(4, 1), done=flags, terminated=flags,
        ...         target=probs.clone(), batch_size=[4]), batch_size=[4])
        >>> loss = DICELoss(nu, zeta, gamma=0.9)
        >>> out = loss(batch)
        >>> (out["loss_nu"] + out["loss_zeta"] + out["loss_lambda"]).backward()
        >>> sorted(out.keys())
        ['loss_lambda', 'loss_nu', 'loss_zeta', 'normaliser', 'value_estimate']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): nu, zeta (network outputs), action, step, action_probs,
        candidate_mask (both also under "next"), reward / done / terminated / time_left (under "next")."""

        nu: NestedKey = DICE_NU
        zeta: NestedKey = DICE_ZETA
        action: NestedKey = ACTION
        step: NestedKey = STEP
        action_probs: NestedKey = TARGET_ACTION_PROBS
        candidate_mask: NestedKey = CANDIDATE_MASK
        reward: NestedKey = REWARD
        done: NestedKey = DONE
        terminated: NestedKey = TERMINATED
        time_left: NestedKey = TIME_LEFT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_nu", "loss_zeta", "loss_lambda", "value_estimate", "normaliser"]

    nu_network: TensorDictModuleBase
    nu_network_params: TensorDictParams
    target_nu_network_params: TensorDictParams
    zeta_network: TensorDictModuleBase
    zeta_network_params: TensorDictParams
    target_zeta_network_params: TensorDictParams

    def __init__(
        self,
        nu_network: TensorDictModuleBase,
        zeta_network: TensorDictModuleBase,
        *,
        gamma: float,
        alpha_q: float = 0.0,
        alpha_zeta: float = 1.0,
        alpha_r: float = 1.0,
        alpha_lambda: float = 1.0,
        positive_zeta: bool = True,
        first_step_share: float | None = None,
    ):
        super().__init__()
        if first_step_share is not None and not 0 < first_step_share <= 1:
            raise ValueError(f"first_step_share must be in (0, 1], got {first_step_share}")
        self.first_step_share = first_step_share
        self.convert_to_functional(nu_network, "nu_network")
        self.convert_to_functional(zeta_network, "zeta_network")
        self.lagrange = nn.Parameter(torch.zeros(()))  # λ
        self.gamma, self.alpha_q, self.alpha_zeta, self.alpha_r, self.alpha_lambda = gamma, alpha_q, alpha_zeta, alpha_r, alpha_lambda
        self.positive_zeta = positive_zeta

    def _compute_in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        obs = [*self.nu_network.in_keys, *self.zeta_network.in_keys]
        nexts = (k.action_probs, k.candidate_mask, k.reward, k.done, k.terminated, k.time_left, *self.nu_network.in_keys)
        roots = [k.action, k.step, k.action_probs, k.candidate_mask, *obs]
        return [*roots, *(nested_key(NEXT, x) for x in nexts)]

    def _nu(self, tensordict: TensorDictBase) -> torch.Tensor:
        return run_functional(self.nu_network, self.nu_network_params, tensordict).get(self.tensor_keys.nu)

    def fit_first_step_share(self, data: TensorDictBase) -> float:
        """Set ``first_step_share`` to the share of ``data``'s steps (the whole dataset, [N]) whose ``step`` is 0,
        and return it."""
        self.first_step_share = float((data.get(self.tensor_keys.step)[:] == 0).double().mean())
        return self.first_step_share

    def state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Σ_a π(a|s) ν(s, a) ``[..., 1]``: V^π(s) where ν is Q^π (α_R = 1 and a vanishing ζ regulariser); else only a proxy."""
        k = self.tensor_keys
        return fqe_state_value(self._nu(tensordict), tensordict.get(k.action_probs), tensordict.get(k.candidate_mask, default=None))

    def discount(self, next_td: TensorDictBase) -> torch.Tensor:
        """γ' = γ (1 − end) ``[..., 1]`` of each step from its ``"next"`` entries: an end is a termination or,
        where ``time_left`` is present, no time left."""
        k = self.tensor_keys
        end = next_td.get(k.terminated, default=next_td.get(k.done))
        time_left = next_td.get(k.time_left, default=None)
        if time_left is not None:
            end = end | (time_left <= 0)
        return self.gamma * (~end).float()

    def correction(self, tensordict: TensorDictBase) -> torch.Tensor:
        """ζ(s, a) ``[..., 1]`` at the logged actions (after positivity), the estimate of d^π / d^D."""
        k = self.tensor_keys
        zeta = run_functional(self.zeta_network, self.zeta_network_params, tensordict).get(k.zeta)
        zeta = zeta.gather(-1, tensordict.get(k.action).unsqueeze(-1))
        return zeta.square() if self.positive_zeta else zeta

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        next_td = tensordict.get(NEXT)
        nu = self._nu(tensordict)
        nu_taken = nu.gather(-1, tensordict.get(k.action).unsqueeze(-1))
        next_value = fqe_state_value(self._nu(next_td), next_td.get(k.action_probs), next_td.get(k.candidate_mask, default=None))
        discount = self.discount(next_td).to(nu.dtype)
        normaliser = 1.0 - discount
        reward = next_td.get(k.reward)
        first = tensordict.get(k.step) == 0
        initial = fqe_state_value(nu, tensordict.get(k.action_probs), tensordict.get(k.candidate_mask, default=None))
        zeta = self.correction(tensordict)
        lam = self.lagrange
        residual = self.alpha_r * reward + discount * next_value - nu_taken - self.alpha_lambda * lam.detach() * normaliser

        def mean(x: torch.Tensor) -> torch.Tensor:  # over the steps LossModule's mask keeps
            return self._reduce_loss(x, tensordict, reduction="mean")

        if self.first_step_share is not None:
            initial_term = mean(initial * first.unsqueeze(-1).to(initial.dtype)) / self.first_step_share
        else:
            initial_term = initial[first].mean() if first.any() else nu.new_zeros(())

        loss_nu = initial_term + mean(zeta.detach() * residual) + self.alpha_q * mean(nu_taken.square()) / 2
        loss_zeta = -mean(zeta * residual.detach()) + self.alpha_zeta * mean(zeta.square()) / 2
        zeta_mass = mean(zeta.detach() * normaliser)
        loss_lambda = self.alpha_lambda * lam * (1.0 - zeta_mass)
        value = mean(zeta.detach() * reward)
        if self.alpha_lambda > 0:
            value = value / zeta_mass
        return TensorDict(loss_nu=loss_nu, loss_zeta=loss_zeta, loss_lambda=loss_lambda, value_estimate=value, normaliser=zeta_mass)
