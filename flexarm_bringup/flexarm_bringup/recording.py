"""``BagRecorder``: an rclpy node that records topics into a rosbag2 bag, as ``ros2 bag record``.

The bag is a rosbag2 bag (format version 9, MCAP by default, sqlite3 on request) with the
fields rosbag2's own writer puts in it, so ``ros2 bag info`` / ``ros2 bag play``, Foxglove and
``mcap-ros2-support`` read it as one of theirs:

- MCAP (:class:`McapBagWriter`, on the ``mcap`` library): header profile ``ros2`` and library
  :data:`MCAP_LIBRARY` (what rosbag2's MCAP plugin writes through libmcap), one ``ros2msg``
  schema per type, ``cdr`` channels with the metadata ``offered_qos_profiles`` and
  ``topic_type_hash`` (RIHS01), uncompressed chunks, a ``rosbag2`` metadata record holding
  the serialised bag metadata (written at open and again at close, as rosbag2 does);
  ``metadata.yaml`` says ``ros_distro`` :func:`ros_distro` (``$ROS_DISTRO``, else ``kilted``,
  the distribution of the wheels). The writer flushes its chunk every second, so a killed
  recorder leaves at most about a second unwritten; :func:`reindex` rebuilds such a bag;
- sqlite3: the ``rosbags`` writer, with ``ros_distro`` set the same way afterwards;

- subscriptions are created with ``raw=True`` and the CDR bytes are written as received (no
  deserialisation or serialisation on the hot path); the bag timestamp is the reception time
  on the system clock (ns), as rosbag2's default (the callback's clock reading, or the
  middleware's ``MessageInfo.received_timestamp`` with ``message_info=True``);
- each topic is subscribed once a publisher is on the graph: its type comes from the graph (or
  from ``types``), its QoS is adapted to the publishers' offered QoS the way rosbag2 adapts it
  (RELIABLE only if every publisher is RELIABLE, TRANSIENT_LOCAL only if every publisher is),
  with a KEEP_LAST depth large enough to buffer seconds of a 1 kHz stream; the publishers'
  offered profiles are stored in the bag (``offered_qos_profiles``, used by ``ros2 bag play``);
- message definitions (ros2msg text with dependencies) and RIHS01 type hashes are stored: the
  standard types from the rosbags typestore of the distribution, the others (our
  ``flexarm_interfaces`` messages) parsed from their installed ``.msg`` files (checked against
  the hash the publisher announces);
- :meth:`BagRecorder.close` finalises the storage and writes ``metadata.yaml``; ``recorder.main``
  calls it in a ``finally`` after rclpy's SIGINT/SIGTERM handling has stopped the executor, so a
  signalled recorder leaves a complete bag with every message received before the signal.
"""

from __future__ import annotations

import importlib
import json
import os
import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer

from .bag_types import MessageTypeError, make_typestore, message_definition, normalize_type

#: Control and state topics of the node graph plus what ``ros2 bag`` users expect.
CONTROL_TOPICS = ("/tip_measurement", "/joint_command")
STATE_TOPICS = ("/plant_state", "/observer_state")
#: The start handshake and the plant's account of every command it received.
HANDSHAKE_TOPICS = ("/observer_ready", "/actuation")
SYSTEM_TOPICS = ("/parameter_events", "/rosout", "/clock")
#: Standard-type mirrors of the plant (what Foxglove, PlotJuggler and RViz show).
MIRROR_TOPICS = ("/joint_states", "/tip_point", "/arm_markers")
#: ``--topics standard``, the default: everything the graph publishes.
STANDARD_TOPICS = CONTROL_TOPICS + STATE_TOPICS + HANDSHAKE_TOPICS + SYSTEM_TOPICS + MIRROR_TOPICS
#: ``--topics control``: the graph's own topics without the mirrors.
CONTROL_ONLY_TOPICS = CONTROL_TOPICS + STATE_TOPICS + HANDSHAKE_TOPICS + SYSTEM_TOPICS
DEFAULT_TOPICS = STANDARD_TOPICS
#: Names that ``topics`` may contain for a whole set.
TOPIC_SETS = {"standard": STANDARD_TOPICS, "control": CONTROL_ONLY_TOPICS,
              "mirrors": MIRROR_TOPICS}

#: Types of the node graph's topics (by last name component, so namespaced graphs too), for
#: subscribing before the publishers exist.
KNOWN_TYPES = {
    "tip_measurement": "flexarm_interfaces/msg/TipMeasurement",
    "joint_command": "flexarm_interfaces/msg/JointCommand",
    "plant_state": "flexarm_interfaces/msg/PlantState",
    "observer_state": "flexarm_interfaces/msg/ObserverState",
    "observer_ready": "flexarm_interfaces/msg/ObserverReady",
    "actuation": "flexarm_interfaces/msg/ActuationEvent",
    "parameter_events": "rcl_interfaces/msg/ParameterEvent",
    "rosout": "rcl_interfaces/msg/Log",
    "clock": "rosgraph_msgs/msg/Clock",
    "joint_states": "sensor_msgs/msg/JointState",
    "tip_point": "geometry_msgs/msg/PointStamped",
    "arm_markers": "visualization_msgs/msg/MarkerArray",
}

#: The storages the recorder writes (rosbag2 storage identifiers).
STORAGES = ("mcap", "sqlite3")

#: How often (s) the recorder writes its MCAP chunk in progress to the file.
FLUSH_PERIOD = 1.0

#: KEEP_LAST depth of every subscription: 10 s of a 1 kHz topic may queue up in the reader
#: before anything is dropped (samples are small; Fast DDS allocates them on demand).
DEFAULT_DEPTH = 10000

#: Bag format version (rosbag2 Jazzy/Kilted write 9).
BAG_VERSION = 9


class RecorderError(RuntimeError):
    """The recorder cannot start (bad output path, unknown storage, ...)."""


# -- the bag writers -----------------------------------------------------------------------------

#: The MCAP header's library field as rosbag2 writes it: its MCAP plugin writes through libmcap
#: (mcap_vendor of Kilted: MCAP C++ 1.4.2), whose writer fills in ``"libmcap <version>"``. The
#: bag names its real writer in ``custom_data["recorded_by"]``.
MCAP_LIBRARY = "libmcap 1.4.2"
#: MCAP profile of ROS 2 bags.
MCAP_PROFILE = "ros2"
#: Chunk size (bytes): libmcap's default, which rosbag2 keeps (768 KiB).
MCAP_CHUNK_SIZE = 768 * 1024
#: Distribution written into ``ros_distro`` when ``$ROS_DISTRO`` is not set: that of the wheels.
DEFAULT_ROS_DISTRO = "kilted"


def ros_distro() -> str:
    """``$ROS_DISTRO`` (what rosbag2's writer stores), else :data:`DEFAULT_ROS_DISTRO`."""
    return os.environ.get("ROS_DISTRO") or DEFAULT_ROS_DISTRO


def _dump_qos(profiles: Sequence[Qos]) -> list[dict[str, Any]]:
    from rosbags.rosbag2.metadata import dump_qos_v9

    return dump_qos_v9(list(profiles))


def _yaml_text(data: Any) -> str:
    from io import StringIO

    from ruamel.yaml import YAML

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    yaml.width = 4096  # one line per value, as yaml-cpp writes it
    out = StringIO()
    yaml.dump(data, out)
    return out.getvalue()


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
                    "offered_qos_profiles": _dump_qos(c.offered),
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
    tmp.write_text(_yaml_text({"rosbag2_bagfile_information": dict(info)}), "utf8")
    tmp.replace(path)
    return path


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
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": _yaml_text(self._metadata())})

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
            "offered_qos_profiles": _yaml_text(_dump_qos(offered_qos_profiles)).strip(),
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


class Sqlite3BagWriter:
    """A rosbag2 bag with sqlite3 storage through ``rosbags``, ``ros_distro`` set as rosbag2's."""

    storage = "sqlite3"

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin.SQLITE3)
        self._connections: dict[int, Any] = {}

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
        info = _load_yaml(meta_path)["rosbag2_bagfile_information"]
        info["ros_distro"] = distro
        write_metadata_yaml(self.path, info)
        database = sqlite3.connect(self.path / info["relative_file_paths"][0])
        try:
            with database:
                database.execute("UPDATE schema SET ros_distro = ?", (distro,))
                database.execute("UPDATE metadata SET metadata = ?",
                                 (_yaml_text(info).strip(),))
        finally:
            database.close()


def _load_yaml(path: Path) -> Any:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(path.read_text())


# -- reindex: a bag whose recorder was killed ---------------------------------------------------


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
                        from ruamel.yaml import YAML

                        bag_record = YAML(typ="safe").load(text)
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
        writer.add_metadata("rosbag2", {"serialized_metadata": _yaml_text(info)})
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
        return list(parse_qos(_load_yaml_text(text)))
    except Exception:  # noqa: BLE001 - a bad profile only loses the QoS, not the bag
        return []


def _load_yaml_text(text: str) -> Any:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(text)


def _qos_time(duration) -> QosTime:
    ns = int(duration.nanoseconds)
    return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)


def _enum_by_name(enum_cls, value, default):
    name = getattr(value, "name", str(value)).upper()
    try:
        return enum_cls[name]
    except KeyError:
        return default


def to_bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile (as announced by a publisher) in the bag's representation."""
    return Qos(
        history=_enum_by_name(QosHistory, profile.history, QosHistory.UNKNOWN),
        depth=int(profile.depth),
        reliability=_enum_by_name(QosReliability, profile.reliability, QosReliability.UNKNOWN),
        durability=_enum_by_name(QosDurability, profile.durability, QosDurability.UNKNOWN),
        deadline=_qos_time(profile.deadline),
        lifespan=_qos_time(profile.lifespan),
        liveliness=_enum_by_name(QosLiveliness, profile.liveliness, QosLiveliness.UNKNOWN),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def adapted_qos(offered: Sequence[QoSProfile], depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """A subscription QoS that matches every offered profile and keeps what they deliver."""
    reliable = bool(offered) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offered
    )
    transient = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def import_message_class(msgtype: str):
    """The Python class of a ROS 2 message type (``pkg/msg/Name``)."""
    pkg, kind, name = normalize_type(msgtype).split("/")
    module = importlib.import_module(f"{pkg}.{kind}")
    return getattr(module, name)


def _hash_string(type_hash: Any) -> str | None:
    """RIHS01 string of an rclpy TypeHash (or its dict form), None if unknown."""
    if type_hash is None:
        return None
    if isinstance(type_hash, Mapping):
        version, value = type_hash.get("version"), type_hash.get("value")
    else:
        version, value = getattr(type_hash, "version", None), getattr(type_hash, "value", None)
    if not version or not value:
        return None
    return f"RIHS{int(version):02d}_" + bytes(value).hex()


@dataclass
class TopicRecord:
    """One recorded topic: its bag connection, its subscription and what was received."""

    topic: str
    msgtype: str
    msgdef: str
    rihs01: str
    qos: QoSProfile
    connection: Any = None  # created with the first publishers' offered QoS (or at close)
    offered: list[Qos] = field(default_factory=list)
    subscription: Any = None
    early: bool = False  # subscribed before any publisher was seen (QoS override)
    count: int = 0
    first_raw: bytes | None = None
    last_raw: bytes | None = None
    first_time_ns: int | None = None
    last_time_ns: int | None = None


def parse_qos_override(spec: Mapping[str, Any] | str) -> dict[str, Any]:
    """A QoS override: ``{"reliability": "reliable", "durability": "volatile", "history":
    "keep_last", "depth": 100}`` (any subset; rosbag2's ``--qos-profile-overrides-path`` keys),
    or the short form ``"reliable,transient_local,depth=100"``."""
    if isinstance(spec, str):
        items: dict[str, Any] = {}
        for word in (w.strip() for w in spec.split(",") if w.strip()):
            key, sep, value = word.partition("=")
            if sep:
                items[key.strip().lower()] = value.strip()
            elif word.lower() in ("reliable", "best_effort"):
                items["reliability"] = word.lower()
            elif word.lower() in ("volatile", "transient_local"):
                items["durability"] = word.lower()
            elif word.lower() in ("keep_last", "keep_all"):
                items["history"] = word.lower()
            else:
                raise RecorderError(f"unknown QoS policy {word!r}")
        spec = items
    out: dict[str, Any] = {}
    policies = {
        "reliability": ReliabilityPolicy,
        "durability": DurabilityPolicy,
        "history": HistoryPolicy,
    }
    for key, value in spec.items():
        key = str(key).lower()
        if key in policies:
            try:
                out[key] = policies[key][str(value).upper()]
            except KeyError:
                raise RecorderError(f"unknown {key} {value!r}") from None
        elif key == "depth":
            out["depth"] = int(value)
        else:
            raise RecorderError(f"unsupported QoS override key {key!r}")
    return out


def apply_override(qos: QoSProfile, override: Mapping[str, Any]) -> QoSProfile:
    return QoSProfile(
        history=override.get("history", qos.history),
        depth=int(override.get("depth", qos.depth)),
        reliability=override.get("reliability", qos.reliability),
        durability=override.get("durability", qos.durability),
    )


def expand_topics(topics: Iterable[str]) -> list[str]:
    """Topic names with the set names of :data:`TOPIC_SETS` (``standard``, ...) expanded."""
    out: list[str] = []
    for topic in topics:
        for name in TOPIC_SETS.get(topic, (topic,)):
            if name not in out:
                out.append(name)
    return out


class BagRecorder(Node):
    """Record topics into a rosbag2 bag at ``output`` (a directory that must not exist yet).

    Parameters
    ----------
    output : path of the bag directory (created; ``metadata.yaml`` and ``<name>.mcap`` or
        ``<name>.db3`` inside).
    storage : ``"mcap"`` (default, rosbag2's default) or ``"sqlite3"``.
    topics : topic names to record, or set names of :data:`TOPIC_SETS` (default
        :data:`STANDARD_TOPICS`: the graph's topics, the handshake, the system topics and the
        mirrors; relative names are resolved against the node's namespace, remappings apply).
    all_topics : record every (non-hidden) topic that appears, like ``ros2 bag record -a``.
    mirrors : also record :data:`MIRROR_TOPICS` (part of the default set already).
    types : ``{topic: msgtype}`` to use instead of the type announced on the graph.
    qos_overrides : ``{topic: override}`` (see :func:`parse_qos_override`) applied on top of the
        adapted QoS. A topic with an override and a known type (``types`` or
        :data:`KNOWN_TYPES`) is subscribed at once, before any publisher exists, so not even the
        first message of a publisher that starts later is missed.
    depth : KEEP_LAST depth of the subscriptions.
    discovery_period : how often (s) the graph is scanned for the topics still missing.
    ready_file : rewritten (atomically, JSON ``{"subscribed": [...], "missing": [...]}``) each
        time a topic is subscribed, so a runner can wait until the recording is in place.
    custom_data : string key/values stored in the bag's metadata (``custom_data``).
    message_info : stamp each message with the middleware's reception time
        (``MessageInfo.received_timestamp``); otherwise with the system clock when the callback
        runs. The EventsExecutor of rclpy 9.1.2 cannot call callbacks that take a MessageInfo
        (``SystemError: null argument to internal routine``): keep False with it.
    """

    def __init__(
        self,
        output: str | os.PathLike[str],
        *,
        storage: str = "mcap",
        topics: Iterable[str] | None = None,
        all_topics: bool = False,
        mirrors: bool = False,
        types: Mapping[str, str] | None = None,
        qos_overrides: Mapping[str, Mapping[str, Any] | str] | None = None,
        depth: int = DEFAULT_DEPTH,
        discovery_period: float = 0.1,
        ready_file: str | os.PathLike[str] | None = None,
        custom_data: Mapping[str, str] | None = None,
        message_info: bool = False,
        node_name: str = "recorder",
        **node_kwargs: Any,
    ) -> None:
        super().__init__(node_name, **node_kwargs)
        if storage not in STORAGES:
            raise RecorderError(f"unknown storage {storage!r} (choose from {', '.join(STORAGES)})")
        self.output = Path(output)
        if self.output.exists():
            raise RecorderError(f"{self.output} exists already; give a new bag directory")
        self.storage = storage
        self.all_topics = bool(all_topics)
        wanted = expand_topics(DEFAULT_TOPICS if topics is None else topics)
        if mirrors:
            wanted += [t for t in MIRROR_TOPICS if t not in wanted]
        self.wanted: list[str] = []
        for topic in wanted:
            resolved = self.resolve_topic_name(topic)
            if resolved not in self.wanted:
                self.wanted.append(resolved)
        self.types = {
            self.resolve_topic_name(k): normalize_type(v) for k, v in (types or {}).items()
        }
        self.qos_overrides = {
            self.resolve_topic_name(k): parse_qos_override(v)
            for k, v in (qos_overrides or {}).items()
        }
        self.depth = int(depth)
        self.message_info = bool(message_info)
        self.ready_file = Path(ready_file) if ready_file else None
        self.records: dict[str, TopicRecord] = {}
        self.unrecordable: dict[str, str] = {}
        self.typestore = make_typestore()
        self._lock = threading.Lock()
        self._closed = False
        self.started_ns = time.time_ns()
        self.closed_ns: int | None = None

        if storage == "mcap":
            self.writer = McapBagWriter(self.output)
        else:
            self.writer = Sqlite3BagWriter(self.output)
        self.writer.set_custom_data("recorded_by", f"flexarm_bringup recorder ({node_name})")
        for key, value in (custom_data or {}).items():
            self.writer.set_custom_data(str(key), str(value))
        try:
            self.writer.open()
        except Exception as error:  # noqa: BLE001 - the writers raise several kinds
            raise RecorderError(f"cannot create bag {self.output}: {error}") from None

        self._subscribe_early()
        self._write_ready_file()
        self._discover()
        self._discovery_timer = self.create_timer(discovery_period, self._discover)
        self._flush_timer = self.create_timer(FLUSH_PERIOD, self._flush)

    def _flush(self) -> None:
        with self._lock:
            if not self._closed:
                self.writer.flush()

    # -- discovery ---------------------------------------------------------------------------

    def _known_type(self, topic: str) -> str | None:
        if topic in self.types:
            return self.types[topic]
        return KNOWN_TYPES.get(topic.rsplit("/", 1)[-1])

    def _subscribe_early(self) -> None:
        """Topics with a QoS override and a known type: subscribe now, publishers or not."""
        for topic in self.wanted:
            msgtype = self._known_type(topic)
            if topic in self.qos_overrides and msgtype:
                try:
                    self._subscribe(topic, msgtype, self.get_publishers_info_by_topic(topic))
                except (MessageTypeError, ImportError, AttributeError) as error:
                    self.unrecordable[topic] = str(error)
                    self.get_logger().error(f"cannot record {topic}: {error}")

    def _candidate_topics(self) -> list[tuple[str, list[str]]]:
        graph = dict(self.get_topic_names_and_types())
        if self.all_topics:
            names = [t for t in graph if not topic_or_service_is_hidden(t)]
            names += [t for t in self.wanted if t not in names]
        else:
            names = list(self.wanted)
        return [(t, graph.get(t, [])) for t in names if t not in self.records]

    def _discover(self) -> None:
        if self._closed:
            return
        for topic, graph_types in self._candidate_topics():
            if topic in self.unrecordable:
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            msgtype = self.types.get(topic) or (graph_types[0] if graph_types else None)
            if msgtype is None:
                msgtype = publishers[0].topic_type
            if len(set(graph_types)) > 1 and topic not in self.types:
                self.get_logger().warning(
                    f"{topic} has several types {graph_types}; recording {msgtype}"
                )
            try:
                self._subscribe(topic, normalize_type(msgtype), publishers)
            except (MessageTypeError, ImportError, AttributeError) as error:
                self.unrecordable[topic] = str(error)
                self.get_logger().error(f"cannot record {topic}: {error}")

    def _subscribe(self, topic: str, msgtype: str, publishers) -> None:
        msgtype = normalize_type(msgtype)
        msg_class = import_message_class(msgtype)
        msgdef, rihs01 = message_definition(self.typestore, msgtype)
        offered_profiles = [info.qos_profile for info in publishers]
        qos = adapted_qos(offered_profiles, self.depth)
        if not publishers:  # early subscription: what the override says, volatile best effort else
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                             reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
        if topic in self.qos_overrides:
            qos = apply_override(qos, self.qos_overrides[topic])
        record = TopicRecord(topic, msgtype, msgdef, rihs01, qos, early=not publishers)
        with self._lock:
            self.records[topic] = record
            if publishers:
                self._add_connection(record, publishers)
        record.subscription = self.create_subscription(
            msg_class, topic, self._make_callback(record), qos, raw=True
        )
        self.get_logger().info(
            f"recording {topic} [{msgtype}] {qos.reliability.name} {qos.durability.name} "
            f"depth {qos.depth}" + (" (before any publisher)" if not publishers else "")
        )
        self._write_ready_file()

    def _add_connection(self, record: TopicRecord, publishers) -> None:
        """The bag connection of a topic, with the offered QoS of the publishers known now."""
        for info in publishers:
            announced = _hash_string(info.topic_type_hash)
            if announced and announced != record.rihs01:
                self.get_logger().warning(
                    f"{record.topic}: publisher {info.node_namespace}/{info.node_name} announces "
                    f"type hash {announced}, the definition stored in the bag has {record.rihs01}"
                )
        record.offered = [to_bag_qos(info.qos_profile) for info in publishers]
        record.connection = self.writer.add_connection(
            record.topic,
            record.msgtype,
            msgdef=record.msgdef,
            rihs01=record.rihs01,
            serialization_format="cdr",
            offered_qos_profiles=record.offered,
        )

    def _connection_for(self, record: TopicRecord):
        """Called with the lock held, on the first message of an early subscription."""
        if record.connection is None:
            try:
                publishers = self.get_publishers_info_by_topic(record.topic)
            except Exception:  # noqa: BLE001 - the graph may be gone at shutdown
                publishers = []
            self._add_connection(record, publishers)
        return record.connection

    # -- the hot path ------------------------------------------------------------------------

    def _make_callback(self, record: TopicRecord):
        write = self.writer.write
        lock = self._lock
        clock = time.time_ns

        def store(raw: bytes, stamp: int) -> None:
            with lock:
                if self._closed:
                    return
                connection = record.connection or self._connection_for(record)
                write(connection, stamp, raw)
                record.count += 1
                if record.first_raw is None:
                    record.first_raw = raw
                    record.first_time_ns = stamp
                record.last_raw = raw
                record.last_time_ns = stamp

        if self.message_info:

            def on_message_with_info(raw: bytes, info) -> None:
                store(raw, info.get("received_timestamp") or clock())

            return on_message_with_info

        def on_message(raw: bytes) -> None:
            store(raw, clock())

        return on_message

    # -- status and closing ------------------------------------------------------------------

    def subscribed_topics(self) -> list[str]:
        return list(self.records)

    def missing_topics(self) -> list[str]:
        return [t for t in self.wanted if t not in self.records]

    def _write_ready_file(self) -> None:
        if self.ready_file is None:
            return
        data = {
            "bag": str(self.output),
            "subscribed": self.subscribed_topics(),
            "missing": self.missing_topics(),
        }
        tmp = self.ready_file.with_name(self.ready_file.name + ".tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(self.ready_file)

    def counts(self) -> dict[str, int]:
        return {topic: record.count for topic, record in self.records.items()}

    def close(self) -> None:
        """Stop recording and finalise the bag (idempotent). Messages arriving later are dropped."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.closed_ns = time.time_ns()
            for timer in (self._discovery_timer, self._flush_timer):
                try:
                    timer.cancel()
                except Exception:  # noqa: BLE001 - already destroyed with the context
                    pass
            for record in self.records.values():  # subscribed, nothing received: list it
                if record.connection is None:
                    self._connection_for(record)
            self.writer.close()
        if self.context.ok():  # after a signal the context (and /rosout) is gone
            self.get_logger().info(f"bag closed: {self.output}")

    def _sequence(self, record: TopicRecord, raw: bytes | None) -> int | None:
        """The ``sequence`` field of a recorded message (our message types), None otherwise."""
        if raw is None:
            return None
        try:
            message = self.typestore.deserialize_cdr(raw, record.msgtype)
        except Exception:  # noqa: BLE001 - only used for the report
            return None
        value = getattr(message, "sequence", None)
        return int(value) if isinstance(value, int) else None

    def report(self) -> dict[str, Any]:
        """Per-topic counts (``recorded``), first/last ``sequence`` where messages have one."""
        topics: dict[str, Any] = {}
        for topic, record in self.records.items():
            entry: dict[str, Any] = {
                "type": record.msgtype,
                "recorded": record.count,
                "reliability": record.qos.reliability.name,
                "durability": record.qos.durability.name,
                "depth": record.qos.depth,
                "subscribed_before_publishers": record.early,
            }
            first = self._sequence(record, record.first_raw)
            last = self._sequence(record, record.last_raw)
            if first is not None and last is not None:
                entry["first_sequence"] = first
                entry["last_sequence"] = last
                entry["missing_in_range"] = max(0, last - first + 1 - record.count)
            if record.first_time_ns is not None:
                entry["first_time_ns"] = record.first_time_ns
                entry["last_time_ns"] = record.last_time_ns
            topics[topic] = entry
        end = self.closed_ns or time.time_ns()
        return {
            "bag": str(self.output),
            "storage": self.storage,
            "closed": self._closed,
            "duration_s": (end - self.started_ns) * 1e-9,
            "total_recorded": sum(r.count for r in self.records.values()),
            "cpu_s": time.process_time(),
            "topics": topics,
            "not_seen": self.missing_topics(),
            "unrecordable": dict(self.unrecordable),
        }
