"""A rosbag2 bag with MCAP storage, written as rosbag2's MCAP storage plugin writes it.

Header profile :data:`MCAP_PROFILE` and library :data:`MCAP_LIBRARY`, one ``ros2msg`` schema
per type, ``cdr`` channels with the metadata ``offered_qos_profiles`` and ``topic_type_hash``
(RIHS01), uncompressed chunks of :data:`MCAP_CHUNK_SIZE`, and a ``rosbag2`` metadata record
holding the serialised bag metadata, written at open and again at close.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from importlib.metadata import version as _version
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos

from .metadata import (
    BagConnection,
    RecorderError,
    bag_metadata,
    dump_qos,
    write_metadata_yaml,
    yaml_text,
)

#: The MCAP header's library field: the library that wrote the file, as rosbag2 fills it in
#: (its plugin writes through libmcap, so its bags say ``"libmcap <version>"``; ours are written
#: by the Python ``mcap`` package, in rosbag2's layout, and say so).
MCAP_LIBRARY = f"mcap-python {_version('mcap')} (flexarm recorder, rosbag2 layout)"
#: MCAP profile of ROS 2 bags.
MCAP_PROFILE = "ros2"
#: Chunk size (bytes): libmcap's default, which rosbag2 keeps (768 KiB).
MCAP_CHUNK_SIZE = 768 * 1024


class McapBagWriter:
    """A rosbag2 bag directory with MCAP storage, laid out as rosbag2's MCAP plugin writes it.

    ``bag/`` gets ``bag.mcap`` at :meth:`open` and ``metadata.yaml`` at :meth:`close`. Not
    thread-safe (the recorder writes under its lock).
    """

    storage = "mcap"

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = MCAP_CHUNK_SIZE):
        self.path = Path(path)
        self.file_path = self.path / f"{self.path.name}.mcap"
        self.chunk_size = int(chunk_size)
        self.custom_data: dict[str, str] = {}
        self.connections: list[BagConnection] = []
        self._schemas: dict[str, int] = {}
        self._stream = None
        self._mcap = None
        self.start_ns: int | None = None
        self.end_ns = 0

    def set_custom_data(self, key: str, value: str) -> None:
        self.custom_data[str(key)] = str(value)

    def _metadata(self) -> dict[str, Any]:
        return bag_metadata(storage=self.storage, file_name=self.file_path.name,
                            connections=self.connections, start_ns=self.start_ns or 0,
                            end_ns=self.end_ns, custom_data=self.custom_data)

    def _write_bag_record(self) -> None:
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": yaml_text(self._metadata())})

    def open(self) -> None:
        from mcap.writer import CompressionType
        from mcap.writer import Writer as McapWriter

        self.path.mkdir(parents=True, exist_ok=False)
        self._stream = open(self.file_path, "xb")  # noqa: SIM115 - closed in close()
        self._mcap = McapWriter(self._stream, chunk_size=self.chunk_size,
                                compression=CompressionType.NONE)
        self._mcap.start(profile=MCAP_PROFILE, library=MCAP_LIBRARY)
        self._write_bag_record()  # ros_distro and custom_data survive a killed recorder
        self._mcap.flush()

    def add_connection(self, topic: str, msgtype: str, *, msgdef: str, rihs01: str,
                       serialization_format: str = "cdr",
                       offered_qos_profiles: Sequence[Qos] = ()) -> BagConnection:
        if serialization_format != "cdr":
            raise RecorderError(f"{topic}: only cdr is supported, got {serialization_format}")
        schema_id = self._schemas.get(msgtype)
        if schema_id is None:
            schema_id = self._mcap.register_schema(msgtype, "ros2msg", msgdef.encode())
            self._schemas[msgtype] = schema_id
        metadata = {
            "offered_qos_profiles": yaml_text(dump_qos(offered_qos_profiles)).strip(),
            "topic_type_hash": rihs01,
        }
        channel = self._mcap.register_channel(topic, "cdr", schema_id, metadata)
        connection = BagConnection(channel, topic, msgtype, msgdef, rihs01,
                                   list(offered_qos_profiles))
        self.connections.append(connection)
        return connection

    def write(self, connection: BagConnection, timestamp: int, data: bytes) -> None:
        self._mcap.add_message(connection.id, timestamp, bytes(data), timestamp)
        connection.count += 1
        if self.start_ns is None or timestamp < self.start_ns:
            self.start_ns = timestamp
        if timestamp > self.end_ns:
            self.end_ns = timestamp

    def flush(self) -> None:
        """Write the chunk in progress to the file (a killed process loses only what came after)."""
        if self._mcap is not None:
            self._mcap.flush()

    def close(self) -> None:
        if self._mcap is None:
            return
        self._write_bag_record()
        self._mcap.finish()
        self._stream.close()
        self._mcap = None
        write_metadata_yaml(self.path, self._metadata())
