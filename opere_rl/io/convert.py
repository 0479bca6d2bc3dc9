"""CARMEN log → ROS 2 MCAP file."""

from __future__ import annotations

from os import PathLike
from typing import Callable

from opere_rl.io.carmen import CarmenStats, iter_carmen
from opere_rl.io.mcap import write_mcap
from opere_rl.messages import SensorMessage
from opere_rl.io.stream import reorder_by_stamp


def carmen_to_mcap(
    source: str | PathLike,
    destination: str | PathLike,
    *,
    reorder_window_s: float = 1.0,
    stats: CarmenStats | None = None,
    on_message: Callable[[SensorMessage], None] | None = None,
    **writer_options,
) -> int:
    """Write a CARMEN log's laser scans and odometry as a ROS 2 MCAP file.

    Messages are put in time order first (real logs step back by up to a
    second; see :func:`~opere_rl.io.stream.reorder_by_stamp`), so reading the
    MCAP file and reading the log directly give the same sensor stream.
    ``writer_options`` go to :class:`~opere_rl.io.mcap.McapSensorWriter`.

    Returns:
        the number of messages written.
    """
    stream = reorder_by_stamp(iter_carmen(source, stats=stats), reorder_window_s, str(source))
    if on_message is not None:
        stream = _tapped(stream, on_message)
    return write_mcap(destination, stream, **writer_options)


def _tapped(stream, on_message):
    for message in stream:
        on_message(message)
        yield message
