"""Resident-memory checks of datasets, measured in a fresh interpreter (the test process's own memory
is no clean baseline)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from opere_rl.data import read_meta

#: Python source of ``rss_mb(field)``: megabytes of one ``/proc/self/status`` field (e.g. "VmRSS:"), for the scripts.
RSS_MB_SOURCE = """
def rss_mb(field="VmRSS:"):
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(field)) / 1024
"""

NEEDS_PROC = "needs /proc to read the RSS"
HAS_PROC = Path("/proc/self/status").exists()


def dataset_mb(path: Path) -> float:
    """Megabytes of the dataset at ``path``: its keys' bytes, as its metadata records them."""
    return sum(entry["bytes"] for entry in read_meta(path)["keys"]) / 2**20


def figures_in_fresh_process(script: str, path: Path) -> tuple[float, float]:
    """The last two numbers ``script`` prints, run with ``rss_mb`` defined and ``sys.argv[1]`` = ``path``."""
    result = subprocess.run([sys.executable, "-c", RSS_MB_SOURCE + script, str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    first, second = map(float, result.stdout.split()[-2:])
    return first, second
