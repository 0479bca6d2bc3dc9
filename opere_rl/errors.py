"""The project's one error type for bad input."""

from __future__ import annotations

import sys
from collections.abc import Callable
from os import PathLike


class OpereError(Exception):
    """Bad input or an unusable file: the message names the file and the problem.

    The CLI prints ``str(error)`` on one line and exits non-zero, without a
    traceback.
    """

    def __init__(self, message: str, path: str | PathLike | None = None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


def run_command(program: str, action: Callable[[], object], *, interrupted: str = "nothing was written") -> int:
    """Run a command-line program's ``action``; its exit status: 0, or 2 after one line
    ``program: error: ...`` for an :class:`OpereError`, or 1 after ``program: interrupted; ...``
    on Ctrl-C. No traceback either way."""
    try:
        action()
    except OpereError as error:
        print(f"{program}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{program}: interrupted; {interrupted}", file=sys.stderr)
        return 1
    return 0
