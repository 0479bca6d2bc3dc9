"""Copy an MCAP file with one JSON channel added: results (e.g. a value per step) beside the log they describe."""

from __future__ import annotations

import heapq
import json
from collections import Counter
from collections.abc import Iterable
from os import PathLike

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from tqdm.auto import tqdm


def copy_with_json_channel(
    source: str | PathLike,
    target: str | PathLike,
    topic: str,
    schema_name: str,
    schema: dict,
    records: Iterable[tuple[int, bytes]],
    *,
    library: str = "opere_rl",
    progress: bool = False,
    desc: str = "",
) -> Counter:
    """Copy ``source`` to ``target`` with every message, metadata record and attachment, plus ``records``
    (log time ns, JSON payload; in time order) on ``topic``, a ``json`` channel of the JSON schema
    ``schema`` named ``schema_name`` (a ``topic`` channel already in ``source`` is replaced).

    Messages go out in log-time order (an added record after the original messages of the same time),
    with their channels, schemas, log and publish times, sequence numbers and bytes unchanged; the added
    records' sequence numbers count from 0. ``target`` is written in place: write to a temporary path
    and rename it when this returns for an all-or-nothing output.

    Returns:
        messages written per topic.
    """
    counts: Counter = Counter()
    with open(source, "rb") as src, open(target, "wb") as dst:
        reader = make_reader(src)
        writer = Writer(dst, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile=reader.get_header().profile, library=library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        added_channel = writer.register_channel(topic, "json", writer.register_schema(schema_name, "jsonschema", json.dumps(schema).encode()))
        originals = (
            (message.log_time, 0, schema_record, channel, message)
            for schema_record, channel, message in reader.iter_messages(log_time_order=True)
            if channel.topic != topic
        )
        added = ((ns, 1, None, None, payload) for ns, payload in records)
        with tqdm(desc=f"write {desc}".strip(), unit="msg", disable=not progress, leave=False) as bar:
            for log_time, is_added, schema_record, channel, message in heapq.merge(originals, added, key=lambda m: m[:2]):
                if is_added:
                    writer.add_message(added_channel, log_time, message, log_time, counts[topic])
                    counts[topic] += 1
                else:
                    channel_id = channels.get(channel.id)
                    if channel_id is None:
                        if schema_record is not None and schema_record.id not in schemas:
                            schemas[schema_record.id] = writer.register_schema(schema_record.name, schema_record.encoding, schema_record.data)
                        schema_id = 0 if schema_record is None else schemas[schema_record.id]
                        channel_id = channels[channel.id] = writer.register_channel(
                            channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
                        )
                    writer.add_message(channel_id, message.log_time, message.data, message.publish_time, message.sequence)
                    counts[channel.topic] += 1
                bar.update()
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, dict(metadata.metadata))
        for attachment in reader.iter_attachments():
            writer.add_attachment(attachment.create_time, attachment.log_time, attachment.name, attachment.media_type, attachment.data)
        writer.finish()
    return counts
