"""Seeded construction without side effects: :func:`seeded` runs a block under its own torch seed and
gives the global random state back as it was, so that building a module under a seed neither depends
on nor changes what the caller's random draws are.

Examples:
    >>> import torch
    >>> with seeded(0):
    ...     a = torch.rand(2)
    >>> with seeded(0):
    ...     b = torch.rand(2)
    >>> torch.equal(a, b)
    True
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """The block runs with torch's CPU generator seeded ``seed``; the global CPU random state is restored after."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield
