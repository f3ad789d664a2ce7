"""A rosbag2 bag with sqlite3 storage: the ``rosbags`` writer, ``ros_distro`` set afterwards.

At close, :func:`~.metadata.ros_distro` is written where rosbag2 keeps it: ``metadata.yaml``,
the database's ``schema`` table and the serialised metadata in its ``metadata`` table.
"""

from __future__ import annotations

import os
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer

from .metadata import BAG_VERSION, load_yaml_text, ros_distro, write_metadata_yaml, yaml_text


class Sqlite3BagWriter:
    """A rosbag2 bag with sqlite3 storage through ``rosbags``, ``ros_distro`` set as rosbag2's."""

    storage = "sqlite3"

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.SQLITE3)

    def set_custom_data(self, key: str, value: str) -> None:
        self._writer.set_custom_data(str(key), str(value))

    def open(self) -> None:
        self._writer.open()

    def add_connection(self, topic, msgtype, **kwargs):
        return self._writer.add_connection(topic, msgtype, **kwargs)

    def write(self, connection, timestamp: int, data: bytes) -> None:
        self._writer.write(connection, timestamp, data)

    def flush(self) -> None:
        """Nothing to do: every message is in the database when written."""

    def close(self) -> None:
        import sqlite3

        self._writer.close()
        distro = ros_distro()
        meta_path = self.path / "metadata.yaml"
        info = load_yaml_text(meta_path.read_text())["rosbag2_bagfile_information"]
        info["ros_distro"] = distro
        write_metadata_yaml(self.path, info)
        database = sqlite3.connect(self.path / info["relative_file_paths"][0])
        try:
            with database:
                database.execute("UPDATE schema SET ros_distro = ?", (distro,))
                database.execute("UPDATE metadata SET metadata = ?",
                                 (yaml_text(info).strip(),))
        finally:
            database.close()
