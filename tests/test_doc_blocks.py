"""Every fenced ``python`` and ``bash`` block of the README and of ``docs/`` runs as a reader would run it.

A page's blocks run in order in one fresh interpreter, in an empty working folder laid out as a checkout is
(``recipes/`` linked in, ``../shared`` the project's shared data where present), so that a block may use what
an earlier block of the same page made, and nothing else: bash blocks through ``bash -e``, python blocks as one script, sharing their names. A block
preceded by ``<!-- doc-test: illustrative -->`` (a placeholder file name, a run of many minutes) is not run;
one preceded by ``<!-- doc-test: shared-data -->`` runs only where ``../shared/data`` is present (the page's
later blocks then too). Every other block runs: a shell command shown is either run here or marked, and the
marked ones and those written inline in prose are checked as written by tests/test_doc_commands.py.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OPERE_SHARED_DATA", ROOT.parent / "shared" / "data")).parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"(?:<!-- doc-test: (?P<mark>[a-z-]+) -->\n)?```(?P<lang>[a-z]*)\n(?P<code>.*?)\n```", re.S)
MARKS = {"illustrative", "shared-data"}


@dataclass(frozen=True)
class Block:
    page: Path
    lang: str
    code: str
    mark: str | None


def blocks(page: Path) -> list[Block]:
    """The ``python`` and ``bash`` blocks of ``page``, in order, with their marks."""
    found = [Block(page, m["lang"], m["code"], m["mark"]) for m in FENCE.finditer(page.read_text(encoding="utf-8"))]
    for block in found:
        if block.mark is not None and block.mark not in MARKS:
            raise ValueError(f"{page.name}: unknown doc-test mark {block.mark!r}")
    return [b for b in found if b.lang in ("python", "bash")]


def script(page_blocks: list[Block]) -> str:
    """One python script running the blocks in order (bash blocks through subprocess, failing on error)."""
    parts = ["import subprocess"]
    for index, block in enumerate(page_blocks):
        parts.append(f"print('--- block {index} ({block.lang})', flush=True)")
        if block.lang == "bash":
            parts.append(f"subprocess.run(['bash', '-e', '-c', {block.code!r}], check=True)")
        else:
            parts.append(block.code)
    return "\n".join(parts) + "\n"


def runnable(page: Path) -> list[Block]:
    """The blocks of ``page`` a test runs here: not illustrative, and none from the first shared-data block on
    where the shared data is absent."""
    chosen = []
    for block in blocks(page):
        if block.mark == "shared-data" and not (SHARED / "data").is_dir():
            break
        if block.mark != "illustrative":
            chosen.append(block)
    return chosen


def test_marks_and_fences_are_read(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("text\n\n```bash\necho one\n```\n\n<!-- doc-test: illustrative -->\n```bash\nrun-for-hours\n```\n\n"
                    "```yaml\nkey: 1\n```\n\n<!-- doc-test: shared-data -->\n```python\nprint(2)\n```\n")
    found = blocks(page)
    assert [(b.lang, b.code, b.mark) for b in found] == [
        ("bash", "echo one", None), ("bash", "run-for-hours", "illustrative"), ("python", "print(2)", "shared-data")]
    ran = subprocess.run([sys.executable, "-c", script([found[0], found[2]])], capture_output=True, text=True, cwd=tmp_path)
    assert ran.returncode == 0 and ran.stdout.split() == ["---", "block", "0", "(bash)", "one", "---", "block", "1", "(python)", "2"]
    failing = Block(page, "bash", "false", None)
    assert subprocess.run([sys.executable, "-c", script([failing])], capture_output=True, cwd=tmp_path).returncode != 0
    page.write_text("<!-- doc-test: sometimes -->\n```bash\necho\n```\n")
    with pytest.raises(ValueError, match="unknown doc-test mark"):
        blocks(page)


@pytest.mark.parametrize("page", [p for p in PAGES if any(b.mark != "illustrative" for b in blocks(p))],
                         ids=lambda p: p.name)
def test_the_pages_blocks_run(page: Path, tmp_path: Path) -> None:
    chosen = runnable(page)
    if not chosen:
        pytest.skip(f"{page.name}: its blocks need the shared data ({SHARED / 'data'} absent)")
    work = tmp_path / "work"
    work.mkdir()
    (work / "recipes").symlink_to(ROOT / "recipes", target_is_directory=True)
    if (SHARED / "data").is_dir():
        (tmp_path / "shared").symlink_to(SHARED, target_is_directory=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    ran = subprocess.run([sys.executable, "-c", script(chosen)], capture_output=True, text=True, cwd=work, env=env,
                         timeout=900)
    assert ran.returncode == 0, f"{page.name}:\n{ran.stdout[-3000:]}\n{ran.stderr[-3000:]}"
