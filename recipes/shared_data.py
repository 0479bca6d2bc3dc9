"""Where the recipes find the project's real data: ``../shared/data`` beside the checkout (``$OPERE_SHARED_DATA`` moves it)."""

from __future__ import annotations

import os
from pathlib import Path

#: The project's shared data folder.
SHARED_DATA = Path(os.environ.get("OPERE_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def floor_plan_folder(folder: str | None) -> Path:
    """``folder`` (``~`` expanded), or the KTH floor plans of the shared data where None."""
    return Path(folder).expanduser() if folder else SHARED_DATA / "floorplans" / "kth"
