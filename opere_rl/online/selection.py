"""Choosing the online adaptation setting on validation data: adapt only where it clearly beats not adapting."""

from __future__ import annotations

#: The name of "no online adaptation" (learning rate 0) among the settings to choose from.
NO_ADAPTATION = "none"


def pick_online_setting(scores: dict[str, float], min_gain: float, per_group: dict[str, list[float]] | None = None) -> str:
    """The name of the online setting to use, from validation NRMSE ``scores`` by name.

    The lowest of the settings that beat no adaptation (:data:`NO_ADAPTATION`) by the relative margin
    ``min_gain`` (``score <= scores["none"] * (1 - min_gain)``: validation NRMSE moves by a few percent
    between settings that do the same) and, given ``per_group`` (each setting's NRMSE on each validation
    group, e.g. episode or log, in one order), do no worse than it on any group; ``"none"`` where no
    setting does (a setting that blows up on one group is not kept for a gain on the others). Without
    ``"none"`` among ``scores``, simply the lowest.

    Raises:
        ValueError: ``min_gain`` outside [0, 1), or a setting scored on another number of groups than ``"none"``.
    """
    if not 0 <= min_gain < 1:
        raise ValueError(f"min_gain must be in [0, 1), got {min_gain}")
    if NO_ADAPTATION not in scores:
        return min(scores, key=scores.get)
    baseline = scores[NO_ADAPTATION]

    def safe(name: str) -> bool:
        return per_group is None or all(a <= b for a, b in zip(per_group[name], per_group[NO_ADAPTATION], strict=True))

    passing = [name for name in scores if name != NO_ADAPTATION and scores[name] <= baseline * (1 - min_gain) and safe(name)]
    return min(passing, key=scores.get) if passing else NO_ADAPTATION
