"""State-value losses: Monte-Carlo regression, semi-gradient TD(0) and TD(λ), per ensemble member.

Both take a value network that writes ``state_value`` ``[..., 1]`` and, for an
ensemble (:class:`~opere_rl.modules.MinEnsembleValue`),
``state_value_members`` ``[..., E, 1]``; a plain value network (no members
entry) counts as an ensemble of one. Every member is regressed on its own
target and the loss is the mean over members of each member's loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, dispatch_value_estimator, distance_loss

from opere_rl.keys import DONE, MC_RETURN, NEXT, REWARD, STATE_VALUE, STATE_VALUE_MEMBERS, TERMINATED
from opere_rl.modules.value import eval_mode
from opere_rl.objectives.keys import InKeysFromTensorKeys, nested_key

LossFunction = Literal["l1", "l2", "smooth_l1"]
Reduction = Literal["mean", "sum", "none"]


def member_values_of(tensordict: TensorDictBase, value_key: NestedKey, members_key: NestedKey) -> torch.Tensor:
    """``[..., E, 1]`` member values; a lone ``value`` ``[..., 1]`` is one member."""
    members = tensordict.get(members_key, default=None)
    return tensordict.get(value_key).unsqueeze(-2) if members is None else members


class ValueLossBase(InKeysFromTensorKeys, LossModule):
    """Shared plumbing: the functional value network, its in_keys and the member regression."""

    value_network: TensorDictModuleBase
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(self, value_network: TensorDictModuleBase, loss_function: LossFunction, reduction: Reduction | None):
        super().__init__()
        self.convert_to_functional(value_network, "value_network")
        self.loss_function = loss_function
        self.reduction = "mean" if reduction is None else reduction

    def _target_keys(self) -> list[NestedKey]:
        raise NotImplementedError

    def _compute_in_keys(self) -> list[NestedKey]:
        return [*self._target_keys(), *self.value_network.in_keys]

    def _values(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Run the value network (its current mode, with gradients) on a shallow copy: ``[..., E, 1]``."""
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            out = self.value_network(tensordict.copy())
        return member_values_of(out, self.tensor_keys.value, self.tensor_keys.value_members)

    def _regression(self, members: torch.Tensor, targets: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """Per-member distance to ``targets`` (both ``[..., E, 1]``), mean over members, then reduced
        (over the steps LossModule's mask keeps, e.g. a SliceSampler's ``("collector", "mask")``)."""
        loss = distance_loss(members, targets, self.loss_function).mean(dim=-2)
        return self._reduce_loss(loss, tensordict)


class MCValueLoss(ValueLossBase):
    """Monte-Carlo value regression: every member on ``mc_return``.

    Reads the value network's ``in_keys`` and ``mc_return`` ``[..., 1]``.
    Returns ``loss_value`` (mean over members of each member's loss) and,
    detached, ``mc_error`` (mean |min-ensemble estimate - mc_return|) and
    ``value_std`` (mean member disagreement).

    Args:
        value_network: writes ``state_value`` (and ``state_value_members``).
        loss_function: ``"l2"``, ``"l1"`` or ``"smooth_l1"``.
        reduction: over the batch, ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue
        >>> value = MinEnsembleValue(lambda: DualEncoderValueNet(hidden=16), num_members=2)
        >>> images = lambda: torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
        >>> batch = TensorDict(pixels=images(), map_image=images(), mc_return=torch.randn(4, 1), batch_size=[4])
        >>> out = MCValueLoss(value)(batch)
        >>> out["loss_value"].backward()
        >>> sorted(out.keys())
        ['loss_value', 'mc_error', 'value_std']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): value, value_members (read from the network), mc_return."""

        value: NestedKey = STATE_VALUE
        value_members: NestedKey = STATE_VALUE_MEMBERS
        mc_return: NestedKey = MC_RETURN

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_value", "mc_error", "value_std"]

    def __init__(
        self,
        value_network: TensorDictModuleBase,
        *,
        loss_function: LossFunction = "l2",
        reduction: Reduction | None = None,
    ):
        super().__init__(value_network, loss_function, reduction)

    def _target_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.mc_return]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        members = self._values(tensordict)
        mc_return = tensordict.get(self.tensor_keys.mc_return).unsqueeze(-2).expand_as(members)
        loss = self._regression(members, mc_return, tensordict)
        estimate = members.detach().min(dim=-2).values
        return TensorDict(
            loss_value=loss,
            mc_error=(estimate - mc_return[..., 0, :]).abs().mean(),
            value_std=members.detach().std(dim=-2, correction=0).mean(),
        )


class TD0ValueLoss(ValueLossBase):
    """Semi-gradient TD(0): member e regresses on ``r + gamma (1 - terminated) V_e(s')``.

    Each member bootstraps from itself. Next-state values are computed under
    ``torch.no_grad`` with the network in eval mode (its modes restored after),
    so gradients flow only through V_e(s). Targets come from the TorchRL value
    estimator (:class:`~torchrl.objectives.value.TD0Estimator`, built by
    :meth:`make_value_estimator`), applied with the members as an extra batch
    dimension.

    Reads the network's ``in_keys`` at the root and under ``"next"``,
    ``("next", reward)``, ``("next", done)`` and ``("next", terminated)``
    (``done`` where absent). Returns ``loss_value`` and, detached,
    ``td_error`` (mean |target - V_e(s)| over members and batch).

    Args:
        value_network: writes ``state_value`` (and ``state_value_members``).
        gamma: discount.
        loss_function: ``"l2"``, ``"l1"`` or ``"smooth_l1"``.
        reduction: over the batch, ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from opere_rl.modules import MinEnsembleValue
        >>> value = MinEnsembleValue(nn.Linear(3, 1), num_members=2, in_keys=["observation"], seed=0)
        >>> flags = torch.zeros(5, 1, dtype=torch.bool)
        >>> batch = TensorDict(observation=torch.randn(5, 3), next=TensorDict(observation=torch.randn(5, 3),
        ...     gain=torch.ones(5, 1), done=flags, terminated=flags, batch_size=[5]), batch_size=[5])
        >>> loss = TD0ValueLoss(value, gamma=0.9)
        >>> loss.set_keys(reward="gain")  # the data's own key names
        >>> out = loss(batch)
        >>> out["loss_value"].backward()
        >>> loss.targets(batch).shape  # r + γ V_e(s') per member
        torch.Size([5, 2, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): value, value_members; reward, done, terminated (under "next")."""

        value: NestedKey = STATE_VALUE
        value_members: NestedKey = STATE_VALUE_MEMBERS
        reward: NestedKey = REWARD
        done: NestedKey = DONE
        terminated: NestedKey = TERMINATED

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    out_keys = ["loss_value", "td_error"]

    def __init__(
        self,
        value_network: TensorDictModuleBase,
        *,
        gamma: float = 1.0,
        loss_function: LossFunction = "l2",
        reduction: Reduction | None = None,
    ):
        super().__init__(value_network, loss_function, reduction)
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> TD0ValueLoss:
        """Build the TD(0) target estimator (``gamma`` among ``hyperparams``); only TD0 is supported."""
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        hp["value_network"] = None  # next values are computed here, per member
        keys = {k: getattr(self.tensor_keys, k) for k in ("value", "reward", "done", "terminated")}
        dispatch_value_estimator(self, value_type, supported={ValueEstimators.TD0}, tensor_keys=keys, **hp)
        return self

    def _target_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [nested_key(NEXT, k) for k in (keys.reward, keys.done, keys.terminated, *self.value_network.in_keys)]

    def targets(self, tensordict: TensorDictBase, next_values: torch.Tensor | None = None) -> torch.Tensor:
        """Per-member TD(0) targets ``[..., E, 1]`` (no gradient; network in eval mode meanwhile).

        ``next_values`` (``[..., E, 1]``), where given, are used as the members'
        V(s') instead of running the network on ``tensordict["next"]`` (they are
        detached); :class:`~opere_rl.online.OnlineTDAdapter` passes them from
        its fused (s, s') forward pass.
        """
        keys = self.tensor_keys
        next_td = tensordict.get(NEXT)
        next_values = self._next_values(next_td, next_values)
        batch = (*tensordict.batch_size, next_values.shape[-2])
        done = next_td.get(keys.done)
        terminated = next_td.get(keys.terminated, default=done)
        flags = {keys.reward: next_td.get(keys.reward), keys.done: done, keys.terminated: terminated}
        estimator_input = TensorDict(batch_size=batch)
        for key, value in flags.items():  # members as an extra batch dimension
            estimator_input.set(nested_key(NEXT, key), value.unsqueeze(-2).expand(*batch, *value.shape[len(batch) - 1 :]))
        with torch.no_grad():
            return self.value_estimator.value_estimate(estimator_input, next_value=next_values)

    def _next_values(self, next_td: TensorDictBase, next_values: torch.Tensor | None) -> torch.Tensor:
        """The members' V(s') ``[..., E, 1]``, detached: ``next_values`` where given, else the network on
        ``next_td`` under ``no_grad`` in eval mode (its modes restored)."""
        if next_values is not None:
            return next_values.detach()
        with torch.no_grad(), eval_mode(self.value_network):
            return self._values(next_td)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        targets = self.targets(tensordict)
        members = self._values(tensordict)
        loss = self._regression(members, targets, tensordict)
        return TensorDict(loss_value=loss, td_error=(targets - members.detach()).abs().mean())


class TDLambdaValueLoss(TD0ValueLoss):
    """Semi-gradient TD(λ) over stretches of consecutive steps: member e regresses on its λ-return.

    The batch's last dimension is time (TorchRL's layout, ``[*B, T]``): with
    per-member next values V_e(s'_t) (no gradient, eval mode),

        G^λ_t = r_t + γ (1 − terminated_t) [(1 − λ) V_e(s'_t) + λ G^λ_{t+1}],

    cut at every ``done`` (a truncated end bootstraps from V_e(s'_t), a
    terminated one from 0) and bootstrapped from V_e(s'_T) at the stretch's
    last step: an online adapter's window of the latest transitions. λ = 0 is
    TD(0) on every step, λ = 1 the n-step return to the stretch's end. Targets
    come from TorchRL's :class:`~torchrl.objectives.value.TDLambdaEstimator`
    with the members as a batch dimension before time. Reads and returns what
    :class:`TD0ValueLoss` does.

    Args:
        value_network: writes ``state_value`` (and ``state_value_members``).
        gamma: discount.
        lmbda: λ in [0, 1].
        loss_function, reduction: as :class:`TD0ValueLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torch import nn
        >>> from opere_rl.modules import MinEnsembleValue
        >>> value = MinEnsembleValue(nn.Linear(3, 1), num_members=2, in_keys=["observation"], seed=0)
        >>> flags = torch.zeros(4, 1, dtype=torch.bool)
        >>> stretch = TensorDict(observation=torch.randn(4, 3), next=TensorDict(observation=torch.randn(4, 3),
        ...     reward=torch.ones(4, 1), done=flags, terminated=flags, batch_size=[4]), batch_size=[4])
        >>> TDLambdaValueLoss(value, gamma=0.9, lmbda=0.8).targets(stretch).shape
        torch.Size([4, 2, 1])
    """

    default_value_estimator = ValueEstimators.TDLambda

    def __init__(
        self,
        value_network: TensorDictModuleBase,
        *,
        gamma: float = 1.0,
        lmbda: float = 0.9,
        loss_function: LossFunction = "l2",
        reduction: Reduction | None = None,
    ):
        if not 0.0 <= lmbda <= 1.0:
            raise ValueError(f"lmbda must be in [0, 1], got {lmbda}")
        self._lmbda, self._gamma = float(lmbda), float(gamma)
        super().__init__(value_network, gamma=gamma, loss_function=loss_function, reduction=reduction)

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams) -> TDLambdaValueLoss:
        """Build the TD(λ) target estimator (``gamma`` and ``lmbda`` among ``hyperparams``); only TDLambda is supported."""
        if value_type in (None, ValueEstimators.TD0):  # TD0ValueLoss.__init__ asks for its own kind
            value_type = ValueEstimators.TDLambda
        hyperparams.setdefault("gamma", self._gamma)
        hyperparams.setdefault("lmbda", self._lmbda)
        # TorchRL's vectorised kernel fails at λ = 0 (an empty filter); the recursion serves that case
        hyperparams.setdefault("vectorized", hyperparams["lmbda"] > 0)
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        hp["value_network"] = None  # next values are computed here, per member
        keys = {k: getattr(self.tensor_keys, k) for k in ("value", "reward", "done", "terminated")}
        dispatch_value_estimator(self, value_type, supported={ValueEstimators.TDLambda}, tensor_keys=keys, **hp)
        return self

    def targets(self, tensordict: TensorDictBase, next_values: torch.Tensor | None = None) -> torch.Tensor:
        """Per-member λ-returns ``[*B, T, E, 1]`` of the steps of ``tensordict`` ``[*B, T]`` (no gradient)."""
        if tensordict.ndim < 1:
            raise ValueError("TD(λ) needs a time dimension: a batch [*B, T] of consecutive steps")
        keys = self.tensor_keys
        next_td = tensordict.get(NEXT)
        next_values = self._next_values(next_td, next_values).transpose(-2, -3)  # [*B, E, T, 1]: time last among the batch dims
        *outer, members, steps, _ = next_values.shape
        done = next_td.get(keys.done)
        terminated = next_td.get(keys.terminated, default=done)
        estimator_input = TensorDict(batch_size=[*outer, members, steps])
        for key, value in {keys.reward: next_td.get(keys.reward), keys.done: done, keys.terminated: terminated}.items():
            estimator_input.set(nested_key(NEXT, key), value.unsqueeze(-3).expand(*outer, members, *value.shape[-2:]))
        with torch.no_grad():
            return self.value_estimator.value_estimate(estimator_input, next_value=next_values).transpose(-2, -3)
