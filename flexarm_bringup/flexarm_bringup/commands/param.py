"""``flexarm param get|set|list|describe``: a node's parameters through its parameter services.

What ``ros2 param`` does on a ROS 2 machine: an rclpy client in this process calls the node's
``~/get_parameters``, ``~/set_parameters``, ... services over DDS. ``ROS_DOMAIN_ID`` and
``ROS_AUTOMATIC_DISCOVERY_RANGE`` come from the environment (``LOCALHOST`` when unset), so a
shell with the runner's environment reaches its nodes. Values are parsed as ``ros2 param``
parses them (a YAML scalar or list); for a double parameter an integer, ``nan`` and ``inf`` are
taken as doubles. A refused value prints the node's reason and exits 1.
"""

from __future__ import annotations

import math
import os
import sys
from typing import Any

import yaml

from ..output import print_json

EXIT_REFUSED = 1
EXIT_UNREACHABLE = 3


def register(subparsers) -> None:
    p = subparsers.add_parser("param",
                              help="get or set a running node's parameters (like ros2 param)")
    sub = p.add_subparsers(dest="param_command", metavar="ACTION")
    sub.required = True

    def common(q):
        q.add_argument("node", help="node name, e.g. observer or /observer")
        q.add_argument("--timeout", type=float, default=10.0,
                       help="seconds to wait for the node's services (default 10)")
        q.add_argument("--domain-id", type=int, default=None,
                       help="ROS_DOMAIN_ID (default: from the environment)")
        q.add_argument("--json", action="store_true", help="print JSON")

    q = sub.add_parser("get", help="print a parameter's value")
    common(q)
    q.add_argument("name")
    q.set_defaults(func=cmd_get)
    q = sub.add_parser("set", help="set a parameter; a refusal prints the node's reason (exit 1)")
    common(q)
    q.add_argument("name")
    q.add_argument("value", help="YAML value, as for ros2 param set")
    q.set_defaults(func=cmd_set)
    q = sub.add_parser("list", help="list the node's parameter names")
    common(q)
    q.set_defaults(func=cmd_list)
    q = sub.add_parser("describe", help="print a parameter's descriptor")
    common(q)
    q.add_argument("name")
    q.set_defaults(func=cmd_describe)


def parse_value(text: str) -> Any:
    """A value from text as ``ros2 param set`` reads it (rclpy.parameter.get_parameter_value)."""
    from rclpy.parameter import get_parameter_value, parameter_value_to_python

    value = parameter_value_to_python(get_parameter_value(text))
    return list(value) if isinstance(value, list | tuple) else value


def _coerce(value: Any, ptype: int) -> Any:
    """Friendlier than ros2 param for doubles: 1 -> 1.0, 'nan' -> nan."""
    from rcl_interfaces.msg import ParameterType

    if ptype == ParameterType.PARAMETER_DOUBLE:
        if isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                return value
    if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY and isinstance(value, list):
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return [float(v) for v in value]
    return value


class _Session:
    """An rclpy context, a client node and an AsyncParameterClient for one remote node."""

    def __init__(self, remote: str, domain_id: int | None, timeout: float):
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter_client import AsyncParameterClient

        self.remote = remote if remote.startswith("/") else "/" + remote
        self.timeout = timeout
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(f"flexarm_param_{os.getpid()}", context=self.context,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.client = AsyncParameterClient(self.node, self.remote)

    def __enter__(self) -> _Session:
        if not self.client.wait_for_services(timeout_sec=self.timeout):
            self.close()
            domain = os.environ.get("ROS_DOMAIN_ID", "0 (unset)")
            raise _Unreachable(
                f"node {self.remote} not reachable within {self.timeout:g} s "
                f"(ROS_DOMAIN_ID={domain}, "
                f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')})")
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def call(self, future):
        self.executor.spin_until_future_complete(future, timeout_sec=self.timeout)
        if not future.done():
            raise _Unreachable(f"no answer from {self.remote} within {self.timeout:g} s")
        return future.result()

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def describe(self, name: str):
        response = self.call(self.client.describe_parameters([name]))
        descriptor = response.descriptors[0] if response.descriptors else None
        return descriptor


class _Unreachable(RuntimeError):
    pass


def _value_of(msg) -> Any:
    from rclpy.parameter import parameter_value_to_python

    return parameter_value_to_python(msg)


def _format(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _run(args, body) -> int:
    try:
        with _Session(args.node, args.domain_id, args.timeout) as session:
            return body(session)
    except _Unreachable as error:
        print(f"flexarm param: {error}", file=sys.stderr)
        return EXIT_UNREACHABLE


def cmd_get(args) -> int:
    def body(session: _Session) -> int:
        from rcl_interfaces.msg import ParameterType

        response = session.call(session.client.get_parameters([args.name]))
        if not response.values or response.values[0].type == ParameterType.PARAMETER_NOT_SET:
            print(f"flexarm param: {session.remote} has no parameter {args.name!r}",
                  file=sys.stderr)
            return EXIT_REFUSED
        value = _value_of(response.values[0])
        if hasattr(value, "tolist"):
            value = value.tolist()
        value = list(value) if not isinstance(value, bool | int | float | str) else value
        if args.json:
            print_json({"node": session.remote, "name": args.name, "value": value})
        else:
            print(_format(value))
        return 0

    return _run(args, body)


TYPE_NAMES = {1: "bool", 2: "integer", 3: "double", 4: "string", 5: "byte_array",
              6: "bool_array", 7: "integer_array", 8: "double_array", 9: "string_array"}


def expectation(descriptor) -> str:
    """What a parameter takes, in words: its type, range and constraints (from its descriptor)."""
    text = TYPE_NAMES.get(descriptor.type, str(descriptor.type))
    ranges = list(descriptor.floating_point_range) or list(descriptor.integer_range)
    if ranges:
        text += f" in [{ranges[0].from_value:g}, {ranges[0].to_value:g}]"
    if descriptor.additional_constraints:
        text += f" ({descriptor.additional_constraints})"
    if descriptor.read_only:
        text += ", read-only"
    return text


def _value_type(value: Any) -> str:
    return {bool: "bool", int: "integer", float: "double", str: "string"}.get(
        type(value), "list" if isinstance(value, list) else type(value).__name__)


def check_value(name: str, value: Any, descriptor) -> str | None:
    """Why ``value`` does not fit parameter ``name`` (named, with what it expects), or None."""
    from rcl_interfaces.msg import ParameterType

    expected = expectation(descriptor)
    if descriptor.read_only:
        return f"{name}: read-only ({expected})"
    scalar = {ParameterType.PARAMETER_BOOL: bool, ParameterType.PARAMETER_INTEGER: int,
              ParameterType.PARAMETER_DOUBLE: float, ParameterType.PARAMETER_STRING: str}
    kind = scalar.get(descriptor.type)
    if kind is not None and (type(value) is not kind):
        return f"{name}: expected {expected}, got {value!r} ({_value_type(value)})"
    ranges = list(descriptor.floating_point_range) or list(descriptor.integer_range)
    if ranges and isinstance(value, int | float) and not isinstance(value, bool):
        low, high = ranges[0].from_value, ranges[0].to_value
        if not (low <= value <= high):
            return f"{name}: {value!r} is out of range; expected {expected}"
    return None


def cmd_set(args) -> int:
    def body(session: _Session) -> int:
        from rcl_interfaces.msg import ParameterType
        from rclpy.parameter import Parameter

        value = parse_value(args.value)
        descriptor = session.describe(args.name)
        if descriptor is None or descriptor.type == ParameterType.PARAMETER_NOT_SET:
            names = sorted(session.call(session.client.list_parameters()).result.names)
            print(f"flexarm param: {session.remote} has no parameter {args.name!r}; known: "
                  f"{', '.join(names)}", file=sys.stderr)
            return EXIT_REFUSED
        value = _coerce(value, descriptor.type)
        reason = check_value(args.name, value, descriptor)
        if reason is None:
            try:
                parameter = Parameter(args.name, value=value)
            except TypeError as error:
                reason = f"{args.name}: cannot send {args.value!r}: {error}"
        if reason is not None:
            if args.json:
                print_json({"node": session.remote, "name": args.name, "value": args.value,
                            "successful": False, "reason": reason})
            print(f"flexarm param: {reason}", file=sys.stderr)
            return EXIT_REFUSED
        response = session.call(session.client.set_parameters([parameter]))
        result = response.results[0]
        reason = result.reason
        if not result.successful and not reason.startswith(args.name):
            reason = f"{args.name} ({expectation(descriptor)}): {reason}"
        if args.json:
            finite = not (isinstance(value, float) and not math.isfinite(value))
            print_json({"node": session.remote, "name": args.name,
                        "value": value if finite else str(value),
                        "successful": bool(result.successful), "reason": reason})
        elif result.successful:
            print(f"Set parameter successful: {session.remote} {args.name} = {_format(value)}")
        else:
            print(f"Setting parameter failed: {reason}", file=sys.stderr)
        return 0 if result.successful else EXIT_REFUSED

    return _run(args, body)


def cmd_list(args) -> int:
    def body(session: _Session) -> int:
        response = session.call(session.client.list_parameters())
        names = sorted(response.result.names)
        if args.json:
            print_json({"node": session.remote, "names": names})
        else:
            for name in names:
                print(f"  {name}")
        return 0

    return _run(args, body)


def cmd_describe(args) -> int:
    def body(session: _Session) -> int:
        from rcl_interfaces.msg import ParameterType

        d = session.describe(args.name)
        if d is None or d.type == ParameterType.PARAMETER_NOT_SET:
            print(f"flexarm param: {session.remote} has no parameter {args.name!r}",
                  file=sys.stderr)
            return EXIT_REFUSED
        info = {"node": session.remote, "name": d.name, "type": TYPE_NAMES.get(d.type, d.type),
                "description": d.description, "read_only": bool(d.read_only),
                "additional_constraints": d.additional_constraints}
        if d.floating_point_range:
            r = d.floating_point_range[0]
            info["range"] = [r.from_value, r.to_value, r.step]
        if d.integer_range:
            r = d.integer_range[0]
            info["range"] = [r.from_value, r.to_value, r.step]
        if args.json:
            print_json(info)
        else:
            for key, value in info.items():
                print(f"  {key}: {value}")
        return 0

    return _run(args, body)
