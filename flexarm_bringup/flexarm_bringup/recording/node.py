"""``BagRecorder``: the rclpy node that subscribes to the topics and writes what arrives."""

from __future__ import annotations

import importlib
import json
import os
import threading
import time
from collections.abc import Iterable, Mapping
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
from rosbags.interfaces import Qos

from ..bag_types import MessageTypeError, make_typestore, message_definition, normalize_type
from .mcap_writer import McapBagWriter
from .metadata import RecorderError
from .qos import DEFAULT_DEPTH, adapted_qos, apply_override, parse_qos_override, to_bag_qos
from .sqlite3_writer import Sqlite3BagWriter
from .topics import KNOWN_TYPES, MIRROR_TOPICS, STANDARD_TOPICS, expand_topics

#: The storages the recorder writes (rosbag2 storage identifiers).
STORAGES = ("mcap", "sqlite3")

#: How often (s) the recorder writes its MCAP chunk in progress to the file.
FLUSH_PERIOD = 1.0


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
        wanted = expand_topics(STANDARD_TOPICS if topics is None else topics)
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
