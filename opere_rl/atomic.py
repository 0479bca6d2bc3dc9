"""Outputs whole or not at all: each file or folder is written beside its destination under a hidden
temporary name and moved into place by one rename once complete; on an error the temporary is deleted.

Examples:
    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> write_atomic(folder / "a.txt", "done")
    >>> (folder / "a.txt").read_text(), sorted(p.name for p in folder.iterdir())
    ('done', ['a.txt'])
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from os import PathLike
from pathlib import Path

from opere_rl.errors import OpereError


@contextlib.contextmanager
def atomic_file(path: str | PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to (hidden, this process's, ``path``'s suffix kept so that
    writers that infer the format from it, such as matplotlib's ``savefig``, still do); it replaces
    ``path`` when the block completes and is deleted otherwise. The parent folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(path: str | PathLike, data: bytes | str, *, sync: bool = False) -> None:
    """``data`` (bytes, or text as UTF-8) into ``path`` through :func:`atomic_file`; with ``sync``,
    flushed to the disk (fsync) before the rename, so that a crash leaves the old file or the new one."""
    with atomic_file(path) as tmp, open(tmp, "wb") as file:
        file.write(data.encode() if isinstance(data, str) else data)
        if sync:
            file.flush()
            os.fsync(file.fileno())


def write_results(out: str | PathLike, results: dict, markdown: str) -> None:
    """A recipe's ``out/results.json`` (``results``, indented; NaN allowed) and ``out/results.md``
    (``markdown``), each through :func:`write_atomic`: a reader never finds half of either."""
    write_atomic(Path(out) / "results.json", json.dumps(results, indent=2, allow_nan=True) + "\n")
    write_atomic(Path(out) / "results.md", markdown)


@contextlib.contextmanager
def atomic_folder(out: str | PathLike, *, overwrite: bool = False, suffix: str = ".partial") -> Iterator[Path]:
    """A temporary folder beside ``out`` (``.<name>.XXXX<suffix>``) to build in, moved to ``out`` when the
    block completes (replacing a folder there with ``overwrite``) and deleted otherwise. It gets the mode
    a new folder gets under the process's umask (not the temporary folder's private 0700).

    Raises:
        OpereError: ``out`` exists, and ``overwrite`` is not set or it is not a folder.
    """
    out = Path(out).absolute()
    if out.exists() and not (overwrite and out.is_dir()):
        raise OpereError("already exists" + ("" if out.is_dir() else " and is not a folder") + " (--overwrite replaces a folder)", out)
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=suffix, dir=out.parent))
    try:
        yield work
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(work, 0o777 & ~umask)
        if out.exists():
            shutil.rmtree(out)
        os.replace(work, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
