"""Reindex a bag whose recorder did not close it (``ros2 bag reindex`` for our MCAP bags)."""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos

from .mcap_writer import MCAP_CHUNK_SIZE, MCAP_LIBRARY, MCAP_PROFILE
from .metadata import (
    BagConnection,
    bag_metadata,
    load_yaml_text,
    ros_distro,
    write_metadata_yaml,
    yaml_text,
)


class ReindexError(RuntimeError):
    """No usable MCAP data (not an MCAP file, or nothing in it)."""


def reindex(bag: str | os.PathLike[str]) -> dict[str, Any]:
    """Rebuild ``metadata.yaml`` (and the MCAP summary) of a bag whose recorder did not close it.

    The equivalent of ``ros2 bag reindex`` for our MCAP bags: the records are read in file order
    up to the first incomplete one (a killed writer leaves a cut-off tail); schemas, channels
    (with their ``offered_qos_profiles`` and ``topic_type_hash``), messages and the last
    ``rosbag2`` metadata record (``custom_data``, ``ros_distro``) are collected, then the file is
    written again complete (summary, statistics, indexes; the original is kept as
    ``<name>.mcap.unindexed``) and ``metadata.yaml`` is written. Returns
    ``{"bag", "messages", "topics": {topic: count}, "truncated_bytes"}``.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    bag = Path(bag)
    files = sorted(bag.glob("*.mcap"))
    if not files:
        raise ReindexError(f"{bag}: no .mcap file to reindex")
    if len(files) > 1:
        raise ReindexError(f"{bag}: several .mcap files ({', '.join(f.name for f in files)})")
    source = files[0]
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    bag_record: dict[str, Any] | None = None
    profile, library = MCAP_PROFILE, MCAP_LIBRARY
    size = source.stat().st_size
    consumed = 0
    with source.open("rb") as handle:
        reader = StreamReader(handle, skip_magic=False)
        try:
            for record in reader.records:
                consumed = handle.tell()
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
                elif isinstance(record, Metadata) and record.name == "rosbag2":
                    text = record.metadata.get("serialized_metadata", "")
                    if text:
                        bag_record = load_yaml_text(text)
                elif type(record).__name__ == "Header":
                    profile, library = record.profile, record.library
        except (McapError, EOFError, ValueError, struct.error):
            pass  # the cut-off tail of a killed writer
    if not channels:
        raise ReindexError(f"{source}: no MCAP channel could be read")
    messages.sort(key=lambda m: m.log_time)
    custom = dict((bag_record or {}).get("custom_data") or {})
    distro = (bag_record or {}).get("ros_distro") or ros_distro()
    custom.setdefault("reindexed", "true")

    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter

    unindexed = source.with_name(source.name + ".unindexed")
    source.replace(unindexed)
    by_channel: dict[int, BagConnection] = {}
    with source.open("xb") as out:
        writer = McapWriter(out, chunk_size=MCAP_CHUNK_SIZE, compression=CompressionType.NONE)
        writer.start(profile=profile, library=library)
        schema_ids = {}
        for sid, schema in schemas.items():
            schema_ids[sid] = writer.register_schema(schema.name, schema.encoding, schema.data)
        for cid, channel in channels.items():
            new_id = writer.register_channel(channel.topic, channel.message_encoding,
                                             schema_ids.get(channel.schema_id, 0),
                                             dict(channel.metadata))
            schema = schemas.get(channel.schema_id)
            qos = channel.metadata.get("offered_qos_profiles", "")
            by_channel[cid] = BagConnection(
                new_id, channel.topic, schema.name if schema else "",
                schema.data.decode() if schema else "", channel.metadata.get(
                    "topic_type_hash", ""), _parse_qos_text(qos))
        for message in messages:
            connection = by_channel.get(message.channel_id)
            if connection is None:
                continue
            writer.add_message(connection.id, message.log_time, message.data,
                               message.publish_time, message.sequence)
            connection.count += 1
        start = messages[0].log_time if messages else 0
        end = messages[-1].log_time if messages else 0
        info = bag_metadata(storage="mcap", file_name=source.name,
                            connections=by_channel.values(), start_ns=start, end_ns=end,
                            custom_data=custom, distro=distro)
        writer.add_metadata("rosbag2", {"serialized_metadata": yaml_text(info)})
        writer.finish()
    write_metadata_yaml(bag, info)
    return {
        "bag": str(bag),
        "messages": sum(c.count for c in by_channel.values()),
        "topics": {c.topic: c.count for c in by_channel.values()},
        "truncated_bytes": size - consumed,
        "unindexed": str(unindexed),
    }


def _parse_qos_text(text: str) -> list[Qos]:
    """``offered_qos_profiles`` channel metadata (rosbag2 v9 YAML) back to rosbags ``Qos``."""
    if not text:
        return []
    from rosbags.rosbag2.metadata import parse_qos

    try:
        return list(parse_qos(load_yaml_text(text)))
    except Exception:  # noqa: BLE001 - a bad profile only loses the QoS, not the bag
        return []
