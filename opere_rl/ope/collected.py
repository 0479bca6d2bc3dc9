"""Logged data as it comes -> flat steps [N] with contiguous, complete episodes in time order.

Accepts the key contract's flat datasets (an episode id per step) and TorchRL
collector output as collected: any batch shape (``[B, T]`` from a batched env,
flattened, or concatenated batches), episodes interleaved across
environments and found by ``("collector", "traj_ids")``, and replay buffers
(read in time order, also after a circular storage has wrapped).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> done = torch.tensor([[False, True, False], [True, False, True]]).unsqueeze(-1)
    >>> data = TensorDict({
    ...     "collector": {"traj_ids": torch.tensor([[0, 0, 2], [1, 3, 3]])},
    ...     "next": {"done": done, "reward": torch.ones(2, 3, 1)}}, batch_size=[2, 3])
    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     steps, lengths = contiguous_episodes(data.reshape(-1), episode_key="episode")
    >>> lengths.tolist(), steps["collector", "traj_ids"].tolist()
    ([2, 1, 2], [0, 0, 1, 3, 3])
    >>> str(caught[0].message)
    'left out 1 episode (1 step) still running when the data ends (no done, terminated or truncated flag at its last step)'
"""

from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer

from opere_rl.errors import OpereError
from opere_rl.keys import DONE, NEXT, TERMINATED, TRUNCATED

TRAJ_IDS = ("collector", "traj_ids")
IS_INIT = "is_init"
END_FLAGS = (DONE, TERMINATED, TRUNCATED)


def time_ordered(data: TensorDictBase | ReplayBuffer) -> tuple[TensorDictBase, bool]:
    """Flat steps [N], each environment's steps in time order, and whether the oldest step may start mid-episode.

    A ``[..., T]`` batch (time last, or on the dimension named ``"time"``) is
    flattened row by row; a replay buffer's storage is read from its oldest
    item (after a circular storage has wrapped, the oldest item's episode began
    before it, which the second value says).
    """
    wrapped = False
    if isinstance(data, ReplayBuffer):
        n = len(data.storage)
        written = _write_count(data)
        wrapped = written > n
        start = written % n if wrapped else 0
        data = data.storage[:]
        if start:
            data = data[torch.arange(start, start + n) % n]
    if "time" in (data.names or []) and data.names.index("time") != data.ndim - 1:
        order = [d for d in range(data.ndim) if d != data.names.index("time")] + [data.names.index("time")]
        data = data.permute(*order)
    return data.reshape(-1), wrapped


def contiguous_episodes(
    data: TensorDictBase | ReplayBuffer,
    *,
    episode_key: NestedKey,
    next_key: NestedKey = NEXT,
    end_flags: tuple[NestedKey, ...] = END_FLAGS,
    complete_episodes: bool = False,
) -> tuple[TensorDictBase, torch.Tensor]:
    """Steps regrouped so each episode's steps are contiguous and in time order, and the episode lengths [E].

    Episodes are found by ``episode_key`` where the data has it (the key
    contract: taken as they are), else by ``("collector", "traj_ids")`` or, with
    neither, by environment (batch row); within each, a step whose
    ``(next_key, flag)`` is set, for any of ``end_flags`` (done, terminated, truncated), ends an episode
    (episodes named by ``episode_key`` are not split at end flags).
    Whichever key names the episodes, an episode with no end flag at its last
    step (still running where the data ends; every episode, where the data
    holds none of the flags) and the oldest episode of a wrapped replay buffer
    (unless ``is_init`` marks its first step) are left out, with a warning
    giving how many steps. ``complete_episodes=True`` says every episode in the
    data is complete, ended or not (e.g. cut at a time limit without a
    truncated flag): none is left out for a missing end flag. Episodes keep the
    order of their first steps in the data.
    """
    data, wrapped = time_ordered(data)
    keys = data.keys(include_nested=True)
    if episode_key in keys:
        stream, given = _ids(data, episode_key), True
    elif TRAJ_IDS in keys:
        stream, given = _ids(data, TRAJ_IDS), False
    else:
        stream, given = torch.zeros(data.shape[0], dtype=torch.int64), False
    n = data.shape[0]
    order = torch.sort(_first_appearance_rank(stream), stable=True).indices
    data, stream = data[order], stream[order]
    ended = _ended(data, next_key, end_flags)
    new_stream = torch.ones(n, dtype=torch.bool)
    new_stream[1:] = stream[1:] != stream[:-1]
    starts = new_stream.clone()
    if not given and ended is not None:
        starts[1:] |= ended[:-1]
    episode = starts.cumsum(0) - 1
    lengths = torch.bincount(episode, minlength=int(episode[-1]) + 1 if n else 0)
    keep = torch.ones(len(lengths), dtype=torch.bool)
    if not complete_episodes:
        keep = ended[lengths.cumsum(0) - 1] if ended is not None else torch.zeros_like(keep)
    if wrapped:
        oldest = episode[(order == 0).nonzero()[0, 0]]
        init = data.get(IS_INIT, default=None)
        if init is None or not bool(init.reshape(n)[lengths.cumsum(0)[oldest] - lengths[oldest]]):
            keep[oldest] = False
    if not keep.all():
        dropped, steps = int((~keep).sum()), int(lengths[~keep].sum())
        warnings.warn(
            f"left out {dropped} episode{'s' * (dropped != 1)} ({steps} step{'s' * (steps != 1)}) still running when the "
            "data ends (no done, terminated or truncated flag at its last step)"
            + (" or begun before the oldest item of a wrapped replay buffer" if wrapped else ""),
            stacklevel=3,
        )
        data = data[keep[episode]]
        lengths = lengths[keep]
    if not len(lengths):
        raise OpereError(
            "the data holds no complete episode (none ends with a done, terminated or truncated flag at its last step); "
            "pass complete_episodes=True if its episodes are complete"
        )
    return data, lengths


def _write_count(buffer: ReplayBuffer) -> int:
    """Items ever written to ``buffer`` (its storage's length for a read-only dataset, which never wraps)."""
    try:
        return buffer.write_count
    except AttributeError:  # an immutable dataset's writer keeps no count
        return len(buffer.storage)


def _first_appearance_rank(ids: torch.Tensor) -> torch.Tensor:
    """int64 [N]: for each step, the rank of its id among the ids ordered by where each first appears."""
    unique, inverse = torch.unique(ids, return_inverse=True)
    first = torch.full((len(unique),), len(ids), dtype=torch.int64).scatter_reduce_(
        0, inverse, torch.arange(len(ids)), "amin"
    )
    return torch.argsort(torch.argsort(first))[inverse]


def _ids(data: TensorDictBase, key: NestedKey) -> torch.Tensor:
    ids = data.get(key).as_subclass(torch.Tensor).cpu()
    if ids.numel() != data.shape[0]:
        raise OpereError(f"{key!r} must hold one id per step, got shape {list(ids.shape)} for {data.shape[0]} steps")
    return ids.reshape(-1).to(torch.int64)


def _ended(data: TensorDictBase, next_key: NestedKey, end_flags: tuple[NestedKey, ...]) -> torch.Tensor | None:
    """bool [N]: any end flag set at the step; None where the data has none of them."""
    if next_key not in data.keys(include_nested=True):
        return None
    nxt = data.get(next_key)
    flags = [nxt.get(k).as_subclass(torch.Tensor).reshape(data.shape[0], -1).any(-1) for k in end_flags if k in nxt.keys(include_nested=True)]
    if not flags:
        return None
    return torch.stack(flags).any(0).cpu()
