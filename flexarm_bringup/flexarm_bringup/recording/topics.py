"""The topics the recorder records: the node graph's topic sets and their message types."""

from __future__ import annotations

from collections.abc import Iterable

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


def expand_topics(topics: Iterable[str]) -> list[str]:
    """Topic names with the set names of :data:`TOPIC_SETS` (``standard``, ...) expanded."""
    out: list[str] = []
    for topic in topics:
        for name in TOPIC_SETS.get(topic, (topic,)):
            if name not in out:
                out.append(name)
    return out
