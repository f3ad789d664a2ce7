"""``BagRecorder``: an rclpy node that records topics into a rosbag2 bag, as ``ros2 bag record``.

The bag is a rosbag2 bag (format version 9, MCAP by default, sqlite3 on request) with the
fields rosbag2's own writer puts in it, so ``ros2 bag info`` / ``ros2 bag play``, Foxglove and
``mcap-ros2-support`` read it as one of theirs:

- MCAP (:class:`McapBagWriter`, on the ``mcap`` library): header profile ``ros2`` and library
  :data:`MCAP_LIBRARY` (the library that wrote the file, as rosbag2 fills it in), one ``ros2msg``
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

Modules: :mod:`.topics` (the topic sets and the graph's message types), :mod:`.qos` (the
adapted subscription QoS, overrides, profiles as the bag stores them), :mod:`.metadata`
(``metadata.yaml`` and the YAML as rosbag2 writes it), :mod:`.mcap_writer` and
:mod:`.sqlite3_writer` (the two storages), :mod:`.reindex` (a bag whose recorder was killed),
:mod:`.node` (the :class:`BagRecorder` node). The ``recorder`` executable is
:mod:`flexarm_bringup.recorder`.
"""

from __future__ import annotations

from .mcap_writer import MCAP_CHUNK_SIZE, MCAP_LIBRARY, MCAP_PROFILE, McapBagWriter
from .metadata import BAG_VERSION, RecorderError, ros_distro
from .node import STORAGES, BagRecorder
from .qos import DEFAULT_DEPTH, adapted_qos, apply_override, parse_qos_override, to_bag_qos
from .reindex import ReindexError, reindex
from .sqlite3_writer import Sqlite3BagWriter
from .topics import CONTROL_ONLY_TOPICS, MIRROR_TOPICS, STANDARD_TOPICS, TOPIC_SETS

__all__ = [
    "BAG_VERSION",
    "CONTROL_ONLY_TOPICS",
    "DEFAULT_DEPTH",
    "MCAP_CHUNK_SIZE",
    "MCAP_LIBRARY",
    "MCAP_PROFILE",
    "MIRROR_TOPICS",
    "STANDARD_TOPICS",
    "STORAGES",
    "TOPIC_SETS",
    "BagRecorder",
    "McapBagWriter",
    "RecorderError",
    "ReindexError",
    "Sqlite3BagWriter",
    "adapted_qos",
    "apply_override",
    "parse_qos_override",
    "reindex",
    "ros_distro",
    "to_bag_qos",
]
