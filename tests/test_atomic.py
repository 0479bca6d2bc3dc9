"""opere_rl.atomic: a file or folder appears whole or not at all, and a failed write leaves the old one."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from opere_rl.atomic import atomic_file, atomic_folder, write_atomic
from opere_rl.errors import OpereError


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "results.json"
    write_atomic(path, b"old", sync=True)
    with pytest.raises(RuntimeError):
        with atomic_file(path) as tmp:
            tmp.write_text("half")
            assert tmp.parent == tmp_path and tmp.suffix == ".json" and tmp.name.startswith(".")
            raise RuntimeError("killed mid-write")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]
    write_atomic(path, "new")
    assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_a_folder_appears_whole_with_a_new_folders_mode(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "run"
    previous = os.umask(0o022)
    try:
        with atomic_folder(out) as work:
            assert not out.exists() and work.parent == out.parent
            (work / "a.txt").write_text("a")
    finally:
        os.umask(previous)
    assert (out / "a.txt").read_text() == "a"
    assert out.stat().st_mode & 0o777 == 0o755  # not mkdtemp's private 0700
    assert [p.name for p in out.parent.iterdir()] == ["run"]


def test_a_failed_folder_build_leaves_the_old_folder_and_nothing_beside(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(OpereError, match="already exists") as caught:
        with atomic_folder(out):
            pass
    assert str(out) in str(caught.value)
    with pytest.raises(RuntimeError):
        with atomic_folder(out, overwrite=True) as work:
            (work / "new.txt").write_text("new")
            raise RuntimeError("interrupted")
    assert [p.name for p in tmp_path.iterdir()] == ["run"] and [p.name for p in out.iterdir()] == ["old.txt"]
    with atomic_folder(out, overwrite=True) as work:
        (work / "new.txt").write_text("new")
    assert [p.name for p in out.iterdir()] == ["new.txt"]
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(OpereError, match="is not a folder"):
        with atomic_folder(a_file, overwrite=True):
            pass
