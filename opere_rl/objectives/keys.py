"""Key plumbing shared by the losses: nested keys and ``in_keys`` derived from ``tensor_keys``."""

from __future__ import annotations

from tensordict.utils import NestedKey


def nested_key(prefix: str, key: NestedKey) -> tuple[str, ...]:
    """``key`` under ``prefix``: ``("next", "reward")`` from ``"next"`` and ``"reward"`` (or a nested key)."""
    return (prefix, key) if isinstance(key, str) else (prefix, *key)


class InKeysFromTensorKeys:
    """Mixin for a ``LossModule``: ``in_keys`` computed by :meth:`_compute_in_keys`
    from the current ``tensor_keys``, cached, and recomputed after ``set_keys``."""

    _in_keys: list[NestedKey] | None = None

    def _compute_in_keys(self) -> list[NestedKey]:
        raise NotImplementedError

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._in_keys = list(dict.fromkeys(self._compute_in_keys()))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values
