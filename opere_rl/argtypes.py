"""argparse value types shared by the ``opere-rl`` command and the recipes' command lines (a bad number is a
usage error, exit 2, at parse time, not a failure deep in the pipeline), and the type checks the recipes' YAML
configs share."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def discount(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def is_integer(value: object) -> bool:
    """An int and not a bool: YAML's ``true`` is Python's ``True``, an int, and must not pass for a count of 1."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value: object) -> bool:
    """An int or a float and not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)
