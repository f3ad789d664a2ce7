"""What a rosbag2 bag directory holds besides its storage file, as rosbag2 writes it.

``metadata.yaml`` (``rosbag2_bagfile_information``, format version :data:`BAG_VERSION`) built
from the bag's connections, the YAML text as rosbag2's yaml-cpp writes it (block style, one
line per value), and ``ros_distro`` (:func:`ros_distro`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos

#: Bag format version (rosbag2 Jazzy/Kilted write 9).
BAG_VERSION = 9


class RecorderError(RuntimeError):
    """The recorder cannot start (bad output path, unknown storage, ...)."""


#: Distribution written into ``ros_distro`` when ``$ROS_DISTRO`` is not set: that of the wheels.
DEFAULT_ROS_DISTRO = "kilted"


def ros_distro() -> str:
    """``$ROS_DISTRO`` (what rosbag2's writer stores), else :data:`DEFAULT_ROS_DISTRO`."""
    return os.environ.get("ROS_DISTRO") or DEFAULT_ROS_DISTRO


def dump_qos(profiles: Sequence[Qos]) -> list[dict[str, Any]]:
    """QoS profiles as ``offered_qos_profiles`` of a version 9 bag (a list of mappings)."""
    from rosbags.rosbag2.metadata import dump_qos_v9

    return dump_qos_v9(list(profiles))


def yaml_text(data: Any) -> str:
    """``data`` as YAML text, laid out as rosbag2's yaml-cpp writes it."""
    from io import StringIO

    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    yaml.width = 4096  # one line per value, as yaml-cpp writes it
    out = StringIO()
    yaml.dump(data, out)
    return out.getvalue()


def load_yaml_text(text: str) -> Any:
    """YAML text (``metadata.yaml``, a ``rosbag2`` metadata record) as Python data."""
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(text)


@dataclass
class BagConnection:
    """One topic of a bag being written (a channel of the MCAP file)."""

    id: int
    topic: str
    msgtype: str
    msgdef: str
    digest: str  # RIHS01 type hash
    offered: list[Qos]
    count: int = 0


def bag_metadata(
    *,
    storage: str,
    file_name: str,
    connections: Iterable[BagConnection],
    start_ns: int,
    end_ns: int,
    custom_data: Mapping[str, str],
    distro: str | None = None,
) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of a version 9 bag (the layout of rosbag2's YAML)."""
    connections = list(connections)
    count = sum(c.count for c in connections)
    if count == 0:
        start_ns = end_ns = 0
    duration = max(0, end_ns - start_ns)
    return {
        "version": BAG_VERSION,
        "storage_identifier": storage,
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start_ns},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": c.topic,
                    "type": c.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": dump_qos(c.offered),
                    "type_description_hash": c.digest,
                },
                "message_count": c.count,
            }
            for c in connections
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start_ns},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        # rosbag2 decodes custom_data as a map: never null
        "custom_data": dict(custom_data),
        "ros_distro": distro or ros_distro(),
    }


def write_metadata_yaml(bag: Path, info: Mapping[str, Any]) -> Path:
    """``metadata.yaml`` of a bag directory (written atomically)."""
    path = bag / "metadata.yaml"
    tmp = path.with_suffix(".yaml.tmp")
    tmp.write_text(yaml_text({"rosbag2_bagfile_information": dict(info)}), "utf8")
    tmp.replace(path)
    return path
