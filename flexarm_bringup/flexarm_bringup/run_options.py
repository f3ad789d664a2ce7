"""Checks of a ``flexarm run`` before any process starts: options and ``--param`` overrides.

Every ``--param node.name=value`` is checked against the node's parameter schema
(:class:`flexarm_plant.schema.Schema`: the plant's ``flexarm_plant.parameters.PLANT_SCHEMA``;
the observer's arm, controller and node schemas), imported lazily. A build whose nodes do not
publish a schema yet is checked against :data:`DECLARED`, the names and types the nodes declare
(their defaults give the type). Either way an unknown name, a wrong type or a value out of
range is a :class:`RunOptionError` with a one-line message naming the parameter, what it
expects and what it got; ``flexarm run`` prints it and exits 2 (``cli.main``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

#: Parameters the node declares outside the case file: name -> default (its type). Used when
#: the node's schema cannot be imported.
DECLARED: dict[str, dict[str, Any]] = {
    "plant": {
        "timing_mode": "realtime", "integration_step": 0.0, "measurement_rate_hz": 1000.0,
        "state_rate_hz": 250.0, "divergence_fraction": 2.0, "joint_limit_deg": 180.0,
        "slide_tolerance_m": 1e-6, "mirror_rate_hz": 30.0, "stop_time": 0.0,
        "actuation_delay": 0.004, "min_state_subscribers": 0, "start_on_request": False,
        "command_timeout": 0.5, "realtime_priority": 0,
    },
    "observer": {
        "timing_mode": "realtime", "sample_period": 0.004, "measurement_timeout": 0.5,
        "realtime_priority": 0, "loop_variant": "standard", "actuation_delay": 0.004,
    },
}
#: Declared ranges (inclusive) of the numbers in :data:`DECLARED`.
DECLARED_BOUNDS: dict[str, dict[str, tuple[float, float]]] = {
    "plant": {
        "integration_step": (0.0, 0.05), "measurement_rate_hz": (1.0, 10000.0),
        "state_rate_hz": (1.0, 10000.0), "divergence_fraction": (0.01, 100.0),
        "joint_limit_deg": (1.0, 3600.0), "slide_tolerance_m": (0.0, 100.0),
        "mirror_rate_hz": (0.0, 1000.0), "stop_time": (0.0, 1.0e6), "actuation_delay": (0.0, 1.0),
        "min_state_subscribers": (0, 64), "command_timeout": (0.01, 60.0),
        "realtime_priority": (0, 99),
    },
    "observer": {
        "sample_period": (0.0, 0.1), "measurement_timeout": (0.001, 60.0),
        "realtime_priority": (0, 99), "actuation_delay": (0.0, 1.0),
    },
}
#: Parameters every rclpy node has.
RCLPY_PARAMETERS = {"use_sim_time": False}
NODES = ("plant", "observer")


class RunOptionError(ValueError):
    """An option or override that the run would not accept (one line)."""


def _schema(node: str):
    """The node's :class:`~flexarm_plant.schema.Schema`, or ``None`` if this build has none."""
    try:
        if node == "plant":
            from flexarm_plant.parameters import PLANT_SCHEMA

            return PLANT_SCHEMA
        from flexarm_observer.config import OBSERVER_SCHEMA
        from flexarm_observer.observer_node import NODE_SCHEMA
        from flexarm_plant.parameters import ARM_SCHEMA

        return ARM_SCHEMA + OBSERVER_SCHEMA + NODE_SCHEMA
    except (ImportError, AttributeError):
        return None


def _kind_name(value: Any) -> str:
    return {bool: "bool", int: "integer", float: "number", str: "string",
            list: "list"}.get(type(value), type(value).__name__)


def _check_declared(node: str, name: str, value: Any, case_section: Mapping[str, Any]) -> Any:
    """Type check against the declared default (or the case file's value) of ``name``."""
    table = {**DECLARED[node], **case_section}
    if name not in table:
        known = ", ".join(sorted(set(table) | set(RCLPY_PARAMETERS)))
        raise RunOptionError(f"--param {node}.{name}: no such parameter of the {node}; "
                             f"known: {known}")
    default = table[name]
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not type(default) and not (
            isinstance(default, list) and isinstance(value, list)):
        raise RunOptionError(f"--param {node}.{name}: expected {_kind_name(default)}, got "
                             f"{value!r} ({_kind_name(value)})")
    if isinstance(value, float) and not math.isfinite(value):
        raise RunOptionError(f"--param {node}.{name}: must be finite, got {value!r}")
    if name == "sample_period" and not value > 0:
        raise RunOptionError(f"--param {node}.{name}: must be positive, got {value!r}")
    bounds = DECLARED_BOUNDS[node].get(name)
    if bounds is not None and not bounds[0] <= value <= bounds[1]:
        raise RunOptionError(f"--param {node}.{name}: {value!r} is out of range; allowed: "
                             f"{_kind_name(default)} in [{bounds[0]:g}, {bounds[1]:g}]")
    return value


def check_parameter(node: str, name: str, value: Any,
                    case_section: Mapping[str, Any] | None = None) -> Any:
    """The checked value of override ``node.name``; raises :class:`RunOptionError`."""
    if node not in NODES:
        raise RunOptionError(f"--param: node must be one of {', '.join(NODES)}, got {node!r}")
    if name in RCLPY_PARAMETERS:
        if not isinstance(value, bool):
            raise RunOptionError(f"--param {node}.{name}: expected bool, got {value!r}")
        return value
    schema = _schema(node)
    if schema is None:
        return _check_declared(node, name, value, case_section or {})
    from flexarm_plant.schema import ParameterError

    if name not in schema and name == "realtime_priority":  # declared beside the schema
        return _check_declared(node, name, value, {})
    try:
        return schema[name].validate(value)
    except ParameterError as error:
        raise RunOptionError(f"--param {node}.{error}") from None


def check_overrides(overrides: Mapping[str, Mapping[str, Any]],
                    case: str) -> dict[str, dict[str, Any]]:
    """Every node override of a run (``GraphConfig.node_overrides()``), checked."""
    from .cases import node_parameters

    out: dict[str, dict[str, Any]] = {}
    for node, values in overrides.items():
        section = node_parameters(case, node)
        out[node] = {name: check_parameter(node, name, value, section)
                     for name, value in values.items()}
    return out


def _positive(option: str, value: float | None, upper: float | None = None) -> None:
    if value is None:
        return
    if not (value > 0 and math.isfinite(value)):
        raise RunOptionError(f"{option} must be a positive number of seconds, got {value}")
    if upper is not None and value > upper:
        raise RunOptionError(f"{option} must be at most {upper:g} s, got {value}")


def link_options(delay: str | None, jitter: str | None, loss: str | None):
    """``--link-delay``, ``--link-jitter``, ``--link-loss`` -> a ``LinkConfig``, or None.

    None when none of the three is given (no relay); a missing one is 0. The one parser of
    ``flexarm run`` and ``flexarm sweep`` (``2ms``, ``500us``, ``0.002``; ``1%``, ``0.01``);
    raises :class:`RunOptionError` naming the option.
    """
    if delay is None and jitter is None and loss is None:
        return None
    from .link import LinkConfig, LinkError, parse_fraction, parse_seconds

    values = {}
    for name, text, parse in (("delay", delay, parse_seconds), ("jitter", jitter, parse_seconds),
                              ("loss", loss, parse_fraction)):
        try:
            values[name] = parse(text or "0")
        except LinkError as error:
            raise RunOptionError(f"--link-{name}: {error}") from None
    try:
        return LinkConfig(**values)
    except LinkError as error:
        raise RunOptionError(str(error)) from None


def check_netns(netns: bool) -> None:
    """``--netns`` needs root, ``ip`` and ``nft`` (:func:`~.netns.unavailable`); one line."""
    if not netns:
        return
    from . import netns as namespaces

    reason = namespaces.unavailable()
    if reason is not None:
        raise RunOptionError(f"--netns: {reason}")


def check_options(args) -> None:
    """The plain options of ``flexarm run`` (``args`` from its parser)."""
    from .cases import case_path

    case_path(args.case)  # unknown case: ValueError with the known ones
    _positive("--dt", args.dt)
    _positive("--duration", args.duration, 1.0e6)
    _positive("--timeout", args.timeout)
    if args.actuation_delay is not None and not (0.0 <= args.actuation_delay <= 1.0):
        raise RunOptionError(f"--actuation-delay must be in 0..1 s, got {args.actuation_delay}")
    if not 0 <= args.priority <= 99:
        raise RunOptionError(f"--priority must be in 0..99, got {args.priority}")
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise RunOptionError(f"--domain-id must be in 0..101, got {args.domain_id}")
    if args.record and Path(args.record).exists():
        raise RunOptionError(f"--record {args.record}: exists already; give a new directory")
    if args.plot and Path(args.plot).exists() and not args.force:
        raise RunOptionError(f"--plot {args.plot}: exists already; give --force to replace it")
    link_options(args.link_delay, args.link_jitter, args.link_loss)
    if getattr(args, "netns", False):
        if getattr(args, "foxglove", None) is not None:
            raise RunOptionError("--foxglove serves this machine's namespace; the --netns graph "
                                 "is in namespaces of its own: give one or the other")
        check_netns(True)
