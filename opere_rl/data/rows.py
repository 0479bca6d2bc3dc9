"""Reading rows of memmap-backed TensorDicts without keeping them mapped (bounded resident memory).

Indexing a :class:`~tensordict.MemoryMappedTensor` copies the rows out of the
file's mapping, and every page it touched stays mapped in the process: Linux
counts those pages in its resident set (``RssFile``) until the mapping goes,
so one epoch of minibatches over a memmap dataset ends with the whole dataset
in the process's RSS. :func:`gather_rows` reads such leaves' rows from their
files with ``preadv`` into fresh tensors instead: the data passes through the
page cache (shared, reclaimable, in no process's RSS) and the mapping is
never touched.
"""

from __future__ import annotations

import os

import torch
from tensordict import MemoryMappedTensor, TensorDictBase


def gather_rows(data: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    """``data[index]``: the rows ``index`` of flat ``data`` [N], as a TensorDict [B] of plain tensors.

    Every leaf backed by a file (a :class:`~tensordict.MemoryMappedTensor`
    with a ``filename``, rows contiguous in it) is read from the file, the
    others are indexed; the result equals ``data[index]``. The file is read
    as it is now: a dataset is immutable, so this is what its mapping holds
    (not so for a file replaced since, or a copy-on-write mapping written in
    place, whose writes never reach the file).

    Args:
        data: a TensorDict [N] (nested keys allowed), e.g. a dataset's ``buffer.storage[:]``.
        index: int64 [B] row numbers in ``[-N, N)``.

    Raises:
        IndexError: an index is out of range.
        OSError: a file is shorter than its tensor.
    """
    leaves = list(data.values(include_nested=True, leaves_only=True))
    if not any(_file_rows(leaf) is not None for leaf in leaves):
        return data[index]
    n = data.shape[0]
    index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
    if index.numel() and (int(index.min()) < -n or int(index.max()) >= n):
        raise IndexError(f"row index out of range for {n} rows: [{int(index.min())}, {int(index.max())}]")
    index = torch.where(index < 0, index + n, index)
    return data.apply(lambda leaf: _read_rows(leaf, index), batch_size=[index.numel()])


def _file_rows(leaf: torch.Tensor) -> tuple[str, int, int, int] | None:
    """(file, byte offset of row 0, bytes from one row to the next, bytes per row) of a leaf [N, ...]
    whose rows are contiguous spans of the file it maps; None for any other leaf.

    ``torch.from_file`` (how tensordict maps a file) maps it from byte 0, so
    an element's file offset is its offset in the tensor's storage.
    """
    if not isinstance(leaf, MemoryMappedTensor) or leaf.ndim == 0 or leaf.is_nested or leaf.shape[0] == 0:
        return None
    try:
        filename = leaf.filename
    except RuntimeError:  # anonymous shared memory
        return None
    plain = leaf.as_subclass(torch.Tensor)
    row = plain[0]
    if not row.is_contiguous() or row.numel() == 0 or plain.stride(0) < 0:
        return None
    size = plain.element_size()
    return filename, plain.storage_offset() * size, plain.stride(0) * size, row.numel() * size


def _read_rows(leaf: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``leaf[index]`` as a fresh tensor [B, ...], read with one ``preadv`` per row where the leaf is file-backed."""
    layout = _file_rows(leaf)
    if layout is None or index.numel() == 0:
        return leaf[index].as_subclass(torch.Tensor)
    filename, start, stride, row_bytes = layout
    out = torch.empty((index.numel(), *leaf.shape[1:]), dtype=leaf.dtype)
    rows = out.view(index.numel(), -1).view(torch.uint8).numpy()  # [B, row_bytes], a view of ``out``
    fd = os.open(filename, os.O_RDONLY)
    try:
        for row, i in zip(rows, index.tolist()):
            offset = start + i * stride
            if os.preadv(fd, [row], offset) != row_bytes:
                raise OSError(f"{filename}: short read of {row_bytes} bytes at offset {offset} (file truncated?)")
    finally:
        os.close(fd)
    return out
