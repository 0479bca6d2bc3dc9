"""The sensor stream in time order: real logs' messages reordered through a bounded window."""

from __future__ import annotations

import heapq
from typing import Iterator

import numpy as np

from opere_rl.errors import OpereError
from opere_rl.messages import SensorMessage, SensorStream


def reorder_by_stamp(stream: Iterator[SensorMessage], window_s: float, source: str) -> SensorStream:
    """Yield ``stream`` in non-decreasing ``stamp`` order through a bounded window.

    Real logs interleave messages whose stamps step back a little (the Intel
    log's laser stamps go back by up to 0.9 s). Messages are held until the
    newest stamp seen is ``window_s`` past them, so memory is bounded by the
    window. A message older than one already released is out of order by more
    than the window: :class:`~opere_rl.errors.OpereError` naming ``source``.
    """
    heap: list[tuple[float, int, SensorMessage]] = []
    released = -np.inf
    for order, message in enumerate(stream):
        if message.stamp < released:
            raise OpereError(
                f"non-monotonic timestamps: a {type(message).__name__} at t={message.stamp:.6f} s "
                f"comes after t={released:.6f} s, more than the reorder window of {window_s} s",
                source,
            )
        heapq.heappush(heap, (message.stamp, order, message))
        while heap and heap[0][0] < message.stamp - window_s:
            released, _, oldest = heapq.heappop(heap)
            yield oldest
    while heap:
        yield heapq.heappop(heap)[2]
