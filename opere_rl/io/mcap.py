"""ROS 2 MCAP files <-> the sensor stream.

Writing: :class:`McapSensorWriter` (or :func:`write_mcap`) writes stream
messages as standard ROS 2 messages (CDR) that Foxglove and ``ros2 bag`` read,
plus two JSON channels for the planner's decisions and detections, into a
temporary file that is renamed into place only when complete.

Reading: :func:`iter_sensor_stream` streams the messages of the chosen topics
in log-time order, one chunk at a time, as stream dataclasses. Every record
read is checked (CRCs of the chunks and of the summary, bounds, CDR layout),
so a damaged file raises :class:`~opere_rl.errors.OpereError` rather than
yielding different data; ``recover=True`` reads the intact prefix of a
truncated file instead.

Stamps: a message's stamp is its log time, integer nanoseconds on disk. The
writer rounds ``stamp`` to the nearest nanosecond and the reader returns
``ns / 1e9`` correctly rounded (:func:`stamp_to_ns`, :func:`ns_to_stamp`), so a
stamp that came from an MCAP file, or any stamp past about 52 days (where a
float64 is coarser than 1 ns), round-trips bit for bit; other stamps come back
quantised to 1 ns once, then stay fixed. Float32 fields on the wire (LaserScan
angles and ranges, the map resolution) come back as the float32 values.

This module gathers the public names; the parts live in:

- :mod:`opere_rl.io.mcap_topics`: :class:`TopicMap`, :data:`DEFAULT_TOPICS`,
  :func:`stamp_to_ns`, :func:`ns_to_stamp`;
- :mod:`opere_rl.io.mcap_json`: the two JSON channels (schemas, encoding and
  decoding of decisions and detections);
- :mod:`opere_rl.io.mcap_writer`: :class:`McapSensorWriter`, :func:`write_mcap`;
- :mod:`opere_rl.io.mcap_records`: the checked reading of the MCAP container
  (records, chunks, summary, CRC and bounds checks) and :class:`ReadStats`;
- :mod:`opere_rl.io.mcap_reader`: decoding to the sensor stream (CDR, JSON, the
  TF tree), :func:`iter_sensor_stream`, :func:`list_topics`.
"""

from __future__ import annotations

from opere_rl.io.mcap_reader import iter_sensor_stream, list_topics
from opere_rl.io.mcap_records import ReadStats
from opere_rl.io.mcap_topics import DEFAULT_TOPICS, TopicMap, ns_to_stamp, stamp_to_ns
from opere_rl.io.mcap_writer import McapSensorWriter, write_mcap

__all__ = [
    "DEFAULT_TOPICS",
    "McapSensorWriter",
    "ReadStats",
    "TopicMap",
    "iter_sensor_stream",
    "list_topics",
    "ns_to_stamp",
    "stamp_to_ns",
    "write_mcap",
]
