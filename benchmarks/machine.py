"""What a benchmark ran on, and where its JSON goes: the machine description and the write every benchmark shares."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

from opere_rl.atomic import write_atomic


def describe_machine(**extra: Any) -> dict[str, Any]:
    """Platform, processor, CPU count, Python and torch versions, torch threads and the
    1-minute load average (this workplace's machines are shared: read figures against it),
    plus ``extra`` entries."""
    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],
        **extra,
    }


def write_json(result: dict[str, Any], out: Path | None) -> None:
    """``result`` as indented JSON into ``out`` (nothing without one), through a temporary file moved into place."""
    if out is not None:
        write_atomic(out, json.dumps(result, indent=2) + "\n")
