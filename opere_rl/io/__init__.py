"""Robot log I/O: the sensor stream in time order, ROS 2 MCAP, CARMEN logs, trajectories.

``read_trajectory``, ``iter_log_episodes``, ``TopicMap`` and friends are
imported lazily: importing one reader does not load the others. The message
types they yield live below, in :mod:`opere_rl.messages`.
"""

from importlib import import_module

_EXPORTS = {
    "read_trajectory": "opere_rl.io.logs",
    "read_trajectory_with_report": "opere_rl.io.logs",
    "iter_log_episodes": "opere_rl.io.logs",
    "open_log": "opere_rl.io.logs",
    "TopicMap": "opere_rl.io.mcap",
    "DEFAULT_TOPICS": "opere_rl.io.mcap",
    "McapSensorWriter": "opere_rl.io.mcap",
    "write_mcap": "opere_rl.io.mcap",
    "iter_sensor_stream": "opere_rl.io.mcap",
    "list_topics": "opere_rl.io.mcap",
    "iter_carmen": "opere_rl.io.carmen",
    "TrajectoryOptions": "opere_rl.io.trajectories",
    "ReadReport": "opere_rl.io.trajectories",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'opere_rl.io' has no attribute {name!r}")
