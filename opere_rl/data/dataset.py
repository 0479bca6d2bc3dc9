"""The offline dataset: flat TensorDict trajectories in a memmap-backed TorchRL replay buffer.

A dataset is a folder::

    path/
      meta.json     opere_rl's description (format version, gamma, episodes, steps, keys)
      storage/      the LazyMemmapStorage (a memmap TensorDict directory, TorchRL's
                    checkpoint layout: tensordict's own meta.json + storage_metadata.json)

Its rows are steps in the key contract (:mod:`opere_rl.keys`): ``episode`` int64,
``step`` int64, ``("next", "reward")`` float32 [1], ``("next", "done")`` bool [1],
observations, ... and ``mc_return`` float32 [1], computed per whole episode before
storing (a :class:`~torchrl.data.SliceSampler` marks every slice end truncated,
so returns cannot be computed from samples). The steps of one episode are
contiguous, in time order.

:func:`build_dataset` writes one atomically (built beside ``path``, renamed into
place when complete); :func:`load_dataset` reopens it in any process without
reading it into memory.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Iterable
from os import PathLike
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers import (
    ImmutableDatasetWriter,
    RandomSampler,
    Sampler,
    SamplerWithoutReplacement,
    SliceSampler,
)
from tqdm import tqdm

from opere_rl.data.episodes import episode_lengths, step_in_episode
from opere_rl.errors import OpereError
from opere_rl.keys import DONE, EPISODE, MC_RETURN, NEXT, REWARD, STEP
from opere_rl.rewards import mc_returns

FORMAT = "opere_rl.dataset"
FORMAT_VERSION = 1
META_FILE = "meta.json"
STORAGE_DIR = "storage"

#: Keys every trajectory must hold, with their dtype and per-step shape.
REQUIRED_KEYS: dict[tuple[str, ...], tuple[torch.dtype, tuple[int, ...]]] = {
    (EPISODE,): (torch.int64, ()),
    (STEP,): (torch.int64, ()),
    (NEXT, REWARD): (torch.float32, (1,)),
    (NEXT, DONE): (torch.bool, (1,)),
}

Schema = dict[tuple[str, ...], tuple[torch.dtype, tuple[int, ...]]]


def build_dataset(
    trajectories: TensorDictBase | Iterable[TensorDictBase],
    path: str | PathLike,
    *,
    gamma: float = 1.0,
    overwrite: bool = False,
    batch_size: int | None = None,
    sampler: Sampler | None = None,
) -> TensorDictReplayBuffer:
    """Write trajectories to a memmap dataset at ``path`` and return it opened (see :func:`load_dataset`).

    Args:
        trajectories: one flat TensorDict [N] or an iterable of them, each
            holding whole episodes (contiguous steps ``0, 1, ...`` with
            ``("next", "done")`` True at the last one only). An iterable is
            consumed one item at a time: each goes to a memmap chunk on disk,
            so memory stays bounded by the largest item.
        path: the dataset folder to create.
        gamma: discount of the stored ``mc_return``.
        overwrite: replace an existing dataset (or empty folder) at ``path``.
        batch_size, sampler: passed to the returned buffer.

    Reads ``episode``, ``step``, ``("next", "reward")``, ``("next", "done")``;
    stores every key given plus ``mc_return`` float32 [N, 1].

    Raises:
        OpereError: ``path`` exists (without ``overwrite``, or is not a
            dataset), the input breaks the key contract, or the disk cannot take
            the files (full, or a file size limit). Nothing is left at
            ``path`` then, nor any temporary folder.
    """
    path = Path(path).absolute()
    _check_destination(path, overwrite)
    if isinstance(trajectories, TensorDictBase):
        trajectories = [trajectories]
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_abandoned_builds(path)
    work = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=BUILDING_SUFFIX, dir=path.parent))
    (work / BUILDER_FILE).write_text(f"{socket.gethostname()} {os.getpid()}")
    try:
        chunks, schema, num_episodes = _write_chunks(trajectories, work / "chunks", gamma, path)
        built = work / "dataset"
        storage = _merge_chunks(chunks, built / STORAGE_DIR)
        _write_meta(built, storage, gamma=gamma, num_episodes=num_episodes, schema=schema)
        _move_into_place(built, path, work)
    except OSError as error:
        if error.errno not in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):  # a full disk, a file size limit
            raise
        raise OpereError(f"cannot write the dataset: {error.strerror}", path) from error
    except RuntimeError as error:  # a memmap file that cannot grow (ENOSPC, EFBIG), as tensordict reports it
        if "unable to resize file" not in str(error):
            raise
        raise OpereError(f"cannot write the dataset: {str(error).rsplit(': ', 1)[-1]}", path) from error
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return load_dataset(path, batch_size=batch_size, sampler=sampler)


def load_dataset(
    path: str | PathLike, *, batch_size: int | None = None, sampler: Sampler | None = None
) -> TensorDictReplayBuffer:
    """Open the dataset at ``path`` as a read-only, memmap-backed replay buffer.

    Nothing is read into memory: the storage's leaves are
    :class:`~tensordict.MemoryMappedTensor` views of the files, and sampling
    reads only the rows drawn. Writing to the buffer raises (TorchRL's
    :class:`~torchrl.data.replay_buffers.ImmutableDatasetWriter`).

    Args:
        path: a folder written by :func:`build_dataset`.
        batch_size: default ``sample()`` size.
        sampler: e.g. :func:`transition_sampler` or :func:`slice_sampler`;
            TorchRL's ``RandomSampler`` if None.

    Raises:
        OpereError: ``path`` is not a complete opere_rl dataset.
    """
    path = Path(path)
    meta = read_meta(path)
    storage_dir = path / STORAGE_DIR
    if not (storage_dir / "storage_metadata.json").is_file():
        raise OpereError(f"incomplete dataset: {STORAGE_DIR}/storage_metadata.json is missing", path)
    _check_files(path, meta)
    storage = LazyMemmapStorage(meta["num_steps"], scratch_dir=storage_dir)
    try:
        storage.loads(storage_dir)
    except Exception as error:  # tensordict/torchrl raise many types on damaged files
        raise OpereError(f"unreadable dataset storage: {type(error).__name__}: {error}", path) from error
    _check_storage(storage, meta, path)
    return TensorDictReplayBuffer(
        storage=storage, sampler=sampler, writer=ImmutableDatasetWriter(), batch_size=batch_size
    )


def read_meta(path: str | PathLike) -> dict:
    """The ``meta.json`` of the dataset at ``path``; OpereError if ``path`` is not an opere_rl dataset."""
    meta_path = Path(path) / META_FILE
    if not meta_path.is_file():
        raise OpereError(f"not an opere_rl dataset: no {META_FILE}", path)
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise OpereError(f"unreadable {META_FILE}: {error}", path) from error
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise OpereError(f"not an opere_rl dataset: {META_FILE} has no format {FORMAT!r}", path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise OpereError(
            f"dataset format version {meta.get('format_version')!r}; this opere_rl reads version {FORMAT_VERSION}", path
        )
    missing = [field for field in ("gamma", "num_episodes", "num_steps", "keys") if field not in meta]
    entries = meta.get("keys")
    if missing or not isinstance(entries, list) or not all(isinstance(e, dict) and {"key", "file", "bytes"} <= e.keys() for e in entries):
        raise OpereError(f"damaged {META_FILE}: missing fields {missing or 'in keys'}", path)
    return meta


def episode_ids(data: TensorDictBase | ReplayBuffer) -> torch.Tensor:
    """int64 [E]: the episode ids of ``data`` (steps [N] with contiguous episodes), in storage order."""
    return torch.unique_consecutive(_episode_column(data))


def split_episodes(
    data: TensorDictBase | ReplayBuffer, fractions: tuple[float, ...] = (0.8, 0.2), seed: int = 0
) -> list[torch.Tensor]:
    """Split the episodes of ``data`` at random into parts of about ``fractions`` of the episodes.

    Returns one int64 index tensor of steps per fraction, ascending (so each
    part's episodes stay contiguous and in time order). Every episode falls
    whole into exactly one part; the split depends only on ``seed``.
    """
    if any(f < 0 for f in fractions) or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(f"fractions must be non-negative and sum to 1, got {fractions}")
    lengths = episode_lengths(_episode_column(data))
    num_episodes = len(lengths)
    bounds = torch.tensor([0.0, *torch.tensor(fractions, dtype=torch.float64).cumsum(0).tolist()])
    bounds = (bounds * num_episodes).round().long().clamp(max=num_episodes)
    bounds[-1] = num_episodes
    order = torch.randperm(num_episodes, generator=torch.Generator().manual_seed(seed))
    part_of_episode = torch.empty(num_episodes, dtype=torch.long)
    for part, (start, stop) in enumerate(zip(bounds[:-1].tolist(), bounds[1:].tolist())):
        part_of_episode[order[start:stop]] = part
    part_of_step = part_of_episode.repeat_interleave(lengths)
    return [torch.nonzero(part_of_step == part).squeeze(1) for part in range(len(fractions))]


def episodes_of(data: TensorDictBase) -> list[TensorDictBase]:
    """The episodes of flat steps ``data`` [N] (contiguous episodes), each [T_e] in memory, in storage order.

    Raises:
        OpereError: if an episode's steps are not contiguous.
    """
    bounds = [0, *episode_lengths(_episode_column(data)).cumsum(0).tolist()]
    return [data[start:stop].clone() for start, stop in zip(bounds[:-1], bounds[1:])]


def select_episodes(data: TensorDictBase | ReplayBuffer, ids: torch.Tensor | Iterable[int]) -> TensorDictBase:
    """The steps [M] of the episodes ``ids``, in storage order (read into memory)."""
    ids = torch.as_tensor(list(ids) if not isinstance(ids, torch.Tensor) else ids, dtype=torch.int64)
    column = _episode_column(data)
    missing = ids[~torch.isin(ids, column)]
    if len(missing):
        raise ValueError(f"episodes not in the data: {missing.tolist()}")
    table = data.storage[:] if isinstance(data, ReplayBuffer) else data
    return table[torch.isin(column, ids)]


def transition_sampler(*, without_replacement: bool = True) -> Sampler:
    """A sampler of single steps: each epoch visits every step once (``SamplerWithoutReplacement``), or ``RandomSampler``."""
    return SamplerWithoutReplacement() if without_replacement else RandomSampler()


def slice_sampler(slice_len: int, *, traj_key: str = EPISODE) -> SliceSampler:
    """A sampler of contiguous same-episode slices of ``slice_len`` steps (shorter at episode ends).

    The buffer's ``batch_size`` must be a multiple of ``slice_len``. Slices are
    found from ``traj_key``; the boundaries are cached (the dataset is
    immutable). Each slice's first step gets ``is_init`` True and its last
    ``("next", "truncated")`` True, so use the stored ``mc_return``, not
    returns recomputed from samples.
    """
    return SliceSampler(slice_len=slice_len, traj_key=traj_key, strict_length=False, cache_values=True)


def _episode_column(data: TensorDictBase | ReplayBuffer) -> torch.Tensor:
    """int64 [N] ``episode`` of a TensorDict or of a replay buffer's storage (no other column is read)."""
    table = data.storage[:] if isinstance(data, ReplayBuffer) else data
    return table.get(EPISODE).as_subclass(torch.Tensor)


BUILDING_SUFFIX = ".building"
BUILDER_FILE = "builder"  # "<host> <pid>" of the process building into the folder


def remove_abandoned_builds(path: Path) -> list[Path]:
    """Delete the hidden ``.<name>.*.building`` folders beside ``path`` left by a build that was killed:
    those whose builder (named in their ``builder`` file) was a process of this host that is gone, or
    with no builder file (killed before writing it) that have not changed for an hour. A build of
    another host (a shared disk) or of a live process is left alone. Returns the folders removed."""
    removed = []
    for folder in path.parent.glob(f".{path.name}.*{BUILDING_SUFFIX}"):
        if folder.is_dir() and _abandoned(folder):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _abandoned(folder: Path) -> bool:
    try:
        host, pid = (folder / BUILDER_FILE).read_text().split()
    except (OSError, ValueError):
        try:
            return time.time() - folder.stat().st_mtime > 3600
        except OSError:
            return False
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    return False


def _check_destination(path: Path, overwrite: bool) -> None:
    """OpereError unless ``path`` is free, or replaceable (a dataset or an empty folder) with ``overwrite``."""
    if not path.exists():
        return
    if not overwrite:
        raise OpereError("already exists (pass overwrite=True to replace the dataset)", path)
    if path.is_dir() and ((path / META_FILE).is_file() or not any(path.iterdir())):
        return
    raise OpereError("exists and is not an opere_rl dataset: refusing to overwrite it", path)


def _write_chunks(
    trajectories: Iterable[TensorDictBase], folder: Path, gamma: float, path: Path
) -> tuple[list[Path], Schema, int]:
    """Validate each trajectory, add ``mc_return``, write it as a memmap chunk.

    Returns the chunk folders, the schema (key -> dtype, per-step shape) and the number of episodes.
    """
    chunks: list[Path] = []
    schema: Schema | None = None
    seen: set[int] = set()
    for index, trajectory in enumerate(tqdm(trajectories, desc="dataset: writing trajectories", unit="traj", disable=None)):
        where = f"trajectory {index}"
        if not isinstance(trajectory, TensorDictBase):
            raise OpereError(f"{where}: expected a TensorDict, got {type(trajectory).__name__}", path)
        if trajectory.batch_dims != 1:
            raise OpereError(f"{where}: expected a flat TensorDict of shape [N], got {list(trajectory.batch_size)}", path)
        if trajectory.shape[0] == 0:
            continue
        trajectory_schema = _schema(trajectory)
        _check_required(trajectory_schema, where, path)
        schema = _check_same_schema(schema, trajectory_schema, where, path)
        episodes = _check_episodes(trajectory, where, path)
        if not torch.isfinite(trajectory.get((NEXT, REWARD))).all():
            raise OpereError(f"{where}: ('next', 'reward') has non-finite values (NaN or inf)", path)
        repeated = seen.intersection(episodes)
        if repeated:
            raise OpereError(
                f"{where}: episodes {sorted(repeated)[:10]} also appear in an earlier trajectory "
                "(each TensorDict must hold whole episodes, with ids unique across the input)",
                path,
            )
        seen.update(episodes)
        chunk = trajectory.cpu().copy()
        chunk.set(MC_RETURN, mc_returns(chunk.get((NEXT, REWARD)), chunk.get((NEXT, DONE)), gamma))
        chunks.append(folder / f"{index:06d}")
        chunk.memmap(chunks[-1], copy_existing=True)
    if schema is None:
        raise OpereError("no steps to store: the trajectories are empty", path)
    schema[(MC_RETURN,)] = (torch.float32, (1,))
    return chunks, schema, len(seen)


def _schema(data: TensorDictBase) -> Schema:
    """Key (a tuple) -> (dtype, per-step shape) of every leaf of ``data`` [N]."""
    schema = {}
    for key, value in data.items(include_nested=True, leaves_only=True):
        key = key if isinstance(key, tuple) else (key,)
        schema[key] = (value.dtype, tuple(value.shape[1:]))
    return schema


def _check_required(schema: Schema, where: str, path: Path) -> None:
    """OpereError naming the first required key that is missing or has the wrong dtype/shape."""
    for key, (dtype, shape) in REQUIRED_KEYS.items():
        if key not in schema:
            raise OpereError(f"{where}: missing required key {_name(key)}", path)
        if schema[key] != (dtype, shape):
            raise OpereError(
                f"{where}: key {_name(key)} must be {_describe(dtype, shape)} per step, got {_describe(*schema[key])}", path
            )


def _check_same_schema(first: Schema | None, schema: Schema, where: str, path: Path) -> Schema:
    """The schema all trajectories must share (the first one's); OpereError on a difference."""
    if first is None:
        return dict(schema)
    missing, extra = first.keys() - schema.keys(), schema.keys() - first.keys()
    if missing or extra:
        raise OpereError(
            f"{where}: keys differ from the first trajectory's: "
            f"missing {sorted(map(_name, missing))}, extra {sorted(map(_name, extra))}",
            path,
        )
    for key, spec in schema.items():
        if spec != first[key]:
            raise OpereError(
                f"{where}: key {_name(key)} is {_describe(*spec)} per step but {_describe(*first[key])} in the first trajectory",
                path,
            )
    return first


def _check_episodes(data: TensorDictBase, where: str, path: Path) -> list[int]:
    """The episode ids of ``data``; OpereError unless every episode is contiguous, steps 0, 1, ... and done only at its end."""
    episode = data.get(EPISODE)
    step = data.get(STEP)
    done = data.get((NEXT, DONE)).reshape(-1)
    try:
        lengths = episode_lengths(episode)
    except OpereError as error:
        raise OpereError(f"{where}: {error}", path) from None
    ids = episode[lengths.cumsum(0) - lengths]
    expected_step = step_in_episode(lengths)
    wrong = torch.nonzero(step != expected_step)
    if len(wrong):
        row = int(wrong[0])
        raise OpereError(
            f"{where}: episode {int(episode[row])} has step {int(step[row])} at row {row}, expected "
            f"{int(expected_step[row])} (steps must be 0, 1, 2, ... in time order)",
            path,
        )
    is_last = torch.zeros_like(done)
    is_last[lengths.cumsum(0) - 1] = True
    wrong = torch.nonzero(done != is_last)
    if len(wrong):
        row = int(wrong[0])
        problem = "does not end with done=True" if is_last[row] else f"has done=True at step {int(step[row])}, before its last step"
        raise OpereError(f"{where}: episode {int(episode[row])} {problem} (MC returns need whole episodes)", path)
    return ids.tolist()


def _merge_chunks(chunks: list[Path], storage_dir: Path) -> LazyMemmapStorage:
    """Copy the chunks, in order, into one LazyMemmapStorage at ``storage_dir`` (saved in TorchRL's layout)."""
    sizes = [TensorDict.load_memmap(chunk).shape[0] for chunk in chunks]
    storage = LazyMemmapStorage(sum(sizes), scratch_dir=storage_dir)
    start = 0
    for chunk, size in zip(chunks, sizes):
        storage.set(slice(start, start + size), TensorDict.load_memmap(chunk))
        start += size
    storage.dumps(storage_dir)
    return storage


def _write_meta(folder: Path, storage: LazyMemmapStorage, *, gamma: float, num_episodes: int, schema: Schema) -> None:
    """Write ``folder/meta.json``: format, gamma, counts, and per key its dtype, per-step shape, file and size."""
    files = {}
    for key, leaf in storage[:].items(include_nested=True, leaves_only=True):
        files[key if isinstance(key, tuple) else (key,)] = Path(leaf.filename)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "gamma": gamma,
        "num_episodes": num_episodes,
        "num_steps": len(storage),
        "keys": [
            {
                "key": list(key),
                "dtype": str(dtype).removeprefix("torch."),
                "shape": list(shape),
                "file": files[key].relative_to(folder).as_posix(),
                "bytes": files[key].stat().st_size,
            }
            for key, (dtype, shape) in sorted(schema.items())
        ],
    }
    (folder / META_FILE).write_text(json.dumps(meta, indent=1))


def _move_into_place(built: Path, path: Path, work: Path) -> None:
    """Rename ``built`` to ``path``; an existing ``path`` moves into ``work`` (deleted with it), restored on failure."""
    replaced = work / "replaced"
    if path.exists():
        os.rename(path, replaced)
    try:
        os.rename(built, path)
    except BaseException:
        if replaced.exists():
            os.rename(replaced, path)
        raise


def _check_files(path: Path, meta: dict) -> None:
    """OpereError unless every storage file ``meta.json`` lists is there, whole.

    Checked before opening: mapping a short file would silently extend it with zeros.
    """
    for entry in meta["keys"]:
        file = path / entry["file"]
        if not file.is_file():
            raise OpereError(f"incomplete dataset: {entry['file']} is missing", path)
        if file.stat().st_size != entry["bytes"]:
            raise OpereError(
                f"damaged dataset: {entry['file']} has {file.stat().st_size} bytes, expected {entry['bytes']}", path
            )


def _check_storage(storage: LazyMemmapStorage, meta: dict, path: Path) -> None:
    """OpereError unless the opened storage has the steps and keys ``meta.json`` lists."""
    if len(storage) != meta["num_steps"]:
        raise OpereError(f"storage holds {len(storage)} steps but {META_FILE} says {meta['num_steps']}", path)
    stored = {key if isinstance(key, tuple) else (key,) for key in storage[:].keys(include_nested=True, leaves_only=True)}
    listed = {tuple(entry["key"]) for entry in meta["keys"]}
    if stored != listed:
        raise OpereError(
            f"storage keys do not match {META_FILE}: missing {sorted(map(_name, listed - stored))}, "
            f"unexpected {sorted(map(_name, stored - listed))}",
            path,
        )


def _name(key: tuple[str, ...]) -> str:
    """A key as written in messages: ``episode`` or ``("next", "done")``."""
    return key[0] if len(key) == 1 else str(key)


def _describe(dtype: torch.dtype, shape: tuple[int, ...]) -> str:
    """``float32 [1]``."""
    return f"{str(dtype).removeprefix('torch.')} {list(shape)}"
