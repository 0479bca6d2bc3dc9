"""Shared fixtures: the real data beside the checkout (``../shared/data``), one torch thread for small-tensor modules;
one torch thread per pytest-xdist worker (and its subprocesses)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from opere_rl.training import torch_threads

SHARED_DATA = Path(os.environ.get("OPERE_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (``-n 2`` in pyproject.toml) two workers share the machine's cores: each runs
    torch, and the programs its tests start, on one intra-op thread unless a test asks for more."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch's intra-op threads at 1 for a module of small-tensor tests (two threads spin-wait against
    each other on a busy 2-core machine: 50x slower seen); restored after."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real robot logs and floor plans; skips the test where they are absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent (set OPERE_SHARED_DATA to point at it)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def radish(shared_data: Path) -> Path:
    """The folder of real CARMEN laser logs."""
    path = shared_data / "radish"
    if not path.is_dir():
        pytest.skip(f"real CARMEN logs folder {path} is absent")
    return path
