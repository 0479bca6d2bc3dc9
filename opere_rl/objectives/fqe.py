"""Fitted Q-Evaluation: Q(s, a) regressed on r + γ (1 − terminated) Σ_a' π(a'|s') Q_target(s', a').

The Q network is a TensorDict module mapping observation keys to
``action_value`` ``[..., K]`` (one value per candidate). The target
policy's probabilities of the next state, ``("next", "target",
"action_probs")`` ``[..., K]``, are computed beforehand (by the caller or the
estimator); masked candidates (``("next", "candidate_mask")`` ``[..., K]``,
where present) get no probability.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import HardUpdate, LossModule, SoftUpdate
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator, distance_loss

from opere_rl.keys import ACTION, ACTION_VALUE, CANDIDATE_MASK, DONE, NEXT, REWARD, TARGET_ACTION_PROBS, TERMINATED
from opere_rl.modules.value import eval_mode
from opere_rl.objectives.keys import InKeysFromTensorKeys, nested_key
from opere_rl.objectives.value import LossFunction, Reduction


def fqe_state_value(action_value: torch.Tensor, action_probs: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """V(s) = Σ_a π(a|s) Q(s, a) ``[..., 1]`` from Q ``[..., K]`` and π ``[..., K]``.

    With a candidate ``mask`` ``[..., K]`` π is restricted to the valid
    candidates and renormalised over them (a valid target policy already puts
    no mass elsewhere); Q on masked candidates is ignored, even if not finite.
    A state with no valid candidate has value 0.
    """
    if mask is not None:
        action_probs = action_probs * mask
        total = action_probs.sum(-1, keepdim=True)
        action_probs = action_probs / total.where(total > 0, 1.0)
        action_value = action_value.where(mask, 0.0)
    return (action_probs * action_value).sum(-1, keepdim=True)


def run_functional(module: TensorDictModuleBase, params: TensorDictParams, tensordict: TensorDictBase) -> TensorDictBase:
    """``module`` with ``params`` on a shallow copy of ``tensordict`` (its current mode)."""
    with params.to_module(module, preserve_module_state=False):
        return module(tensordict.copy())


class FQELoss(InKeysFromTensorKeys, LossModule):
    """Fitted Q-Evaluation of a target policy (Le, Voloshin, Yue 2019), one regression step per call.

    Target (no gradient): ``y = r + γ (1 − terminated) V_target(s')`` with
    ``V_target(s') = Σ_a' π(a'|s') Q_target(s', a')`` (:func:`fqe_state_value`,
    masked candidates respected), built by TorchRL's
    :class:`~torchrl.objectives.value.TD0Estimator` (:meth:`make_value_estimator`);
    the loss is ``distance(Q(s, a), y)``. Truncated, not terminated, steps bootstrap.

    The target network is a frozen copy of the Q network's parameters
    (``target_q_network_params``), run in eval mode. Call :meth:`update_target`
    after every optimiser step: it moves the copy softly
    (:class:`~torchrl.objectives.SoftUpdate`, ``θ' ← (1 − τ) θ' + τ θ``) or, with
    ``hard_update_period``, copies θ every that many calls
    (:class:`~torchrl.objectives.HardUpdate`).

    Reads the network's ``in_keys`` at the root and under ``"next"``,
    ``action`` (int64 ``[...]``), ``("next", action_probs)`` ``[..., K]``,
    ``("next", candidate_mask)`` (where present), ``("next", reward)``,
    ``("next", done)``, ``("next", terminated)``. Returns ``loss_qvalue`` and,
    detached, ``td_error`` (mean |y − Q(s, a)|).

    Args:
        q_network: writes ``action_value`` ``[..., K]``.
        target_q_network: initial target parameters (same architecture); a copy of
            ``q_network``'s when ``None``.
        gamma: discount.
        tau: soft-update rate.
        hard_update_period: hard copies every this many :meth:`update_target`
            calls instead of soft updates.
        loss_function: ``"l2"``, ``"l1"`` or ``"smooth_l1"``.
        reduction: over the batch, ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torch import nn
        >>> q = TensorDictModule(nn.Linear(3, 2), in_keys=["observation"], out_keys=["action_value"])
        >>> flags = torch.zeros(4, 1, dtype=torch.bool)
        >>> batch = TensorDict(observation=torch.randn(4, 3), action=torch.tensor([0, 1, 1, 0]),
        ...     next=TensorDict(observation=torch.randn(4, 3), reward=torch.ones(4, 1), done=flags, terminated=flags,
        ...         target=TensorDict(action_probs=torch.full((4, 2), 0.5), batch_size=[4]), batch_size=[4]),
        ...     batch_size=[4])
        >>> loss = FQELoss(q, gamma=0.9)
        >>> out = loss(batch)
        >>> out["loss_qvalue"].backward()
        >>> sorted(out.keys())
        ['loss_qvalue', 'td_error']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): action_value (written by the network), action;
        action_probs, candidate_mask, reward, done, terminated (under "next")."""

        action_value: NestedKey = ACTION_VALUE
        action: NestedKey = ACTION
        action_probs: NestedKey = TARGET_ACTION_PROBS
        candidate_mask: NestedKey = CANDIDATE_MASK
        reward: NestedKey = REWARD
        done: NestedKey = DONE
        terminated: NestedKey = TERMINATED

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    out_keys = ["loss_qvalue", "td_error"]

    q_network: TensorDictModuleBase
    q_network_params: TensorDictParams
    target_q_network_params: TensorDictParams

    def __init__(
        self,
        q_network: TensorDictModuleBase,
        target_q_network: TensorDictModuleBase | None = None,
        *,
        gamma: float,
        tau: float = 0.005,
        hard_update_period: int | None = None,
        loss_function: LossFunction = "l2",
        reduction: Reduction | None = None,
    ):
        super().__init__()
        self.convert_to_functional(q_network, "q_network", create_target_params=True)
        self.loss_function = loss_function
        self.reduction = "mean" if reduction is None else reduction
        if hard_update_period is None:
            self.target_updater = SoftUpdate(self, tau=tau)
        else:
            self.target_updater = HardUpdate(self, value_network_update_interval=hard_update_period)
        if target_q_network is not None:
            self.target_q_network_params.data.update_(TensorDict.from_module(target_q_network).data)
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def update_target(self) -> None:
        """Move the target parameters toward the Q network's (soft) or copy them when due (hard)."""
        self.target_updater.step()

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> FQELoss:
        """Build the TD(0) target estimator (``gamma`` among ``hyperparams``); only TD0 is supported."""
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        hp["value_network"] = None  # next values are the policy-weighted target Q, computed here
        keys = {k: getattr(self.tensor_keys, k) for k in ("reward", "done", "terminated")}
        dispatch_value_estimator(self, value_type, supported={ValueEstimators.TD0}, tensor_keys=keys, **hp)
        return self

    def _compute_in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        nexts = (keys.action_probs, keys.reward, keys.done, keys.terminated, *self.q_network.in_keys)
        return [keys.action, *self.q_network.in_keys, *(nested_key(NEXT, k) for k in nexts)]

    def targets(self, tensordict: TensorDictBase) -> torch.Tensor:
        """FQE targets ``[..., 1]`` (no gradient; target network in eval mode meanwhile)."""
        keys = self.tensor_keys
        next_td = tensordict.get(NEXT)
        with torch.no_grad(), eval_mode(self.q_network):
            next_q = run_functional(self.q_network, self.target_q_network_params, next_td).get(keys.action_value)
            next_value = fqe_state_value(next_q, next_td.get(keys.action_probs), next_td.get(keys.candidate_mask, default=None))
            done = next_td.get(keys.done)
            flags = {keys.reward: next_td.get(keys.reward), keys.done: done, keys.terminated: next_td.get(keys.terminated, default=done)}
            estimator_input = TensorDict({nested_key(NEXT, k): v for k, v in flags.items()}, batch_size=tensordict.batch_size)
            return self.value_estimator.value_estimate(estimator_input, next_value=next_value)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        targets = self.targets(tensordict)
        q = run_functional(self.q_network, self.q_network_params, tensordict).get(self.tensor_keys.action_value)
        q_taken = q.gather(-1, tensordict.get(self.tensor_keys.action).unsqueeze(-1))
        loss = self._reduce_loss(distance_loss(q_taken, targets, self.loss_function).squeeze(-1), tensordict)
        return TensorDict(loss_qvalue=loss, td_error=(targets - q_taken.detach()).abs().mean())
