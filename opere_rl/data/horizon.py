"""The mission's time budget as part of the state: ``time_left`` from the step counter.

A finite-horizon value V(s, τ) is the return still to come with τ decision
steps left; with none left it is 0, whatever gymnasium calls the end
(terminated or truncated). :func:`with_time_left` writes τ at s and s' of
every step of a flat trajectory [N] (the key contract, :mod:`opere_rl.keys`),
from its step index and the mission budget: τ(s_t) = budget − t and
τ(s'_t) = budget − t − 1, so the last step of a full-budget episode leads to
τ = 0. It works on any TorchRL data with a step counter (TorchRL's
``StepCounter`` transform writes ``step_count``: pass ``step_key``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from opere_rl import keys
from opere_rl.errors import OpereError


def time_left(steps: torch.Tensor, mission_steps: int) -> torch.Tensor:
    """float32 [N, 1]: ``mission_steps − steps`` (steps int [N] or [N, 1], each in [0, mission_steps]).

    Raises:
        OpereError: where the budget is not positive or a step lies outside it.

    Examples:
        >>> time_left(torch.tensor([0, 1, 99]), 100).squeeze(-1)
        tensor([100.,  99.,   1.])
    """
    if mission_steps < 1:
        raise OpereError(f"the mission budget must be at least one step, got {mission_steps}")
    steps = steps.reshape(-1)
    if steps.dtype.is_floating_point or steps.dtype == torch.bool:
        raise OpereError(f"step indices must be integers, got {steps.dtype}")
    if steps.numel() and (int(steps.min()) < 0 or int(steps.max()) > mission_steps):
        raise OpereError(
            f"step {int(steps.max()) if int(steps.max()) > mission_steps else int(steps.min())} lies outside "
            f"the mission budget of {mission_steps} steps"
        )
    return (mission_steps - steps).to(torch.float32).unsqueeze(-1)


def with_time_left(data: TensorDictBase, mission_steps: int, *, step_key: NestedKey = keys.STEP,
                   out_key: NestedKey = keys.TIME_LEFT) -> TensorDictBase:
    """A shallow copy of ``data`` [N] with ``out_key`` [N, 1] at s and under ``"next"`` (one step less).

    Reads ``step_key`` (int [N] or [N, 1]: the decision step of each row, 0 at an episode's start).

    Raises:
        OpereError: no ``step_key``, or a step at or beyond the budget (an episode longer than the mission).
    """
    if step_key not in data.keys(include_nested=True):
        raise OpereError(f"the data has no {step_key!r} key to count the mission's time from")
    steps = data.get(step_key)[:].reshape(-1)
    if mission_steps >= 1 and steps.numel() and int(steps.max()) >= mission_steps:
        raise OpereError(f"an episode has a step {int(steps.max())}, beyond the mission budget of {mission_steps} steps")
    left = time_left(steps, mission_steps)
    out = data.copy()
    out.set(out_key, left)
    following = data.get(keys.NEXT).copy() if keys.NEXT in data.keys() else None
    if following is not None:
        following.set(out_key, left - 1)
        out.set(keys.NEXT, following)
    return out
