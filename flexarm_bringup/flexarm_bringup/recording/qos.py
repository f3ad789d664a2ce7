"""The recorder's QoS: subscriptions adapted to the publishers as rosbag2 adapts them, overrides,
and rclpy profiles in the bag's representation (``offered_qos_profiles``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from .metadata import RecorderError

#: KEEP_LAST depth of every subscription: 10 s of a 1 kHz topic may queue up in the reader
#: before anything is dropped (samples are small; Fast DDS allocates them on demand).
DEFAULT_DEPTH = 10000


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
    """``qos`` with the policies of ``override`` (:func:`parse_qos_override`) replaced."""
    return QoSProfile(
        history=override.get("history", qos.history),
        depth=int(override.get("depth", qos.depth)),
        reliability=override.get("reliability", qos.reliability),
        durability=override.get("durability", qos.durability),
    )
