"""Behaviour cloning over candidates: fit π_B (or π) where propensities were not logged.

The policy network is a TensorDict module mapping observation keys to
``logits`` ``[..., K]``, one per candidate; masked candidates
(``candidate_mask`` ``[..., K]`` False, where present) get probability 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from opere_rl.keys import ACTION, ACTION_LOG_PROB, CANDIDATE_MASK, LOGITS
from opere_rl.objectives.fqe import run_functional
from opere_rl.objectives.keys import InKeysFromTensorKeys
from opere_rl.objectives.value import Reduction


def masked_log_probs(logits: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """log-softmax ``[..., K]`` of ``logits`` over the valid candidates (−inf where ``mask`` is False)."""
    if mask is not None:
        logits = logits.masked_fill(~mask, float("-inf"))
    return torch.log_softmax(logits, dim=-1)


class BehaviourCloningLoss(InKeysFromTensorKeys, LossModule):
    """Cross-entropy of the logged actions under a policy network's masked logits.

    Minimises ``−log π_θ(a | s)`` with π_θ the softmax of ``logits`` over the
    valid candidates, the maximum-likelihood fit of the logging policy (OPERE
    fits π_B so when propensities are not logged; the same loss fits π from
    the target policy's actions). Reads the network's ``in_keys``, ``action``
    (int64 ``[...]``) and ``candidate_mask`` (where present). Returns
    ``loss_bc`` and, detached, ``accuracy`` (how often the arg-max is the
    logged action).

    Args:
        policy_network: writes ``logits`` ``[..., K]``.
        reduction: over the batch, ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torch import nn
        >>> policy = TensorDictModule(nn.Linear(3, 4), in_keys=["observation"], out_keys=["logits"])
        >>> mask = torch.tensor([[True, True, False, True]]).expand(6, 4)
        >>> batch = TensorDict(observation=torch.randn(6, 3), action=torch.tensor([0, 1, 3, 3, 1, 0]),
        ...     candidate_mask=mask, batch_size=[6])
        >>> out = BehaviourCloningLoss(policy)(batch)
        >>> out["loss_bc"].backward()
        >>> bool(out["loss_bc"] > 0)
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys (``set_keys``): logits (written by the network), action, candidate_mask."""

        logits: NestedKey = LOGITS
        action: NestedKey = ACTION
        candidate_mask: NestedKey = CANDIDATE_MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "accuracy"]

    policy_network: TensorDictModuleBase
    policy_network_params: TensorDictParams
    target_policy_network_params: TensorDictParams

    def __init__(self, policy_network: TensorDictModuleBase, *, reduction: Reduction | None = None):
        super().__init__()
        self.convert_to_functional(policy_network, "policy_network")
        self.reduction = "mean" if reduction is None else reduction

    def _compute_in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.action, keys.candidate_mask, *self.policy_network.in_keys]

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        logits = run_functional(self.policy_network, self.policy_network_params, tensordict).get(keys.logits)
        log_probs = masked_log_probs(logits, tensordict.get(keys.candidate_mask, default=None))
        action = tensordict.get(keys.action).unsqueeze(-1)
        loss = self._reduce_loss(-log_probs.gather(-1, action).squeeze(-1), tensordict)
        accuracy = (log_probs.detach().argmax(-1, keepdim=True) == action).float().mean()
        return TensorDict(loss_bc=loss, accuracy=accuracy)


def write_action_log_prob(
    policy_network: TensorDictModuleBase,
    data: TensorDictBase,
    *,
    logits_key: NestedKey = LOGITS,
    action_key: NestedKey = ACTION,
    mask_key: NestedKey = CANDIDATE_MASK,
    out_key: NestedKey = ACTION_LOG_PROB,
) -> TensorDictBase:
    """Write a fitted policy's log-probability of each logged action to ``out_key`` (float32 ``[...]``) of ``data``.

    The network runs without gradient on a shallow copy (its logits are not
    added to ``data``); returns ``data``.
    """
    with torch.no_grad():
        logits = policy_network(data.copy()).get(logits_key)
        log_probs = masked_log_probs(logits, data.get(mask_key, default=None))
        data.set(out_key, log_probs.gather(-1, data.get(action_key).unsqueeze(-1)).squeeze(-1).float())
    return data
