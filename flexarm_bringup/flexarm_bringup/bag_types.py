"""Message types for rosbag2 bags: a rosbags typestore that knows every type we record.

Standard ROS 2 types come from the rosbags typestore of the distribution we run on
(``Stores.ROS2_KILTED``); any other type (our ``flexarm_interfaces`` messages, or a type a
user records with ``--all``) is registered from its ``.msg`` text, found the way ROS finds
interface files: ``<prefix>/share/<package>/msg/<Type>.msg`` for every prefix on
``AMENT_PREFIX_PATH``, then the install/source trees around this package. Dependencies are
registered recursively. Pure Python (no rclpy), so the analysis can use it too.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

#: The typestore matching the ROS 2 distribution of the wheels (and of the analysis default).
DEFAULT_STORE = Stores.ROS2_KILTED

#: Our interface package (its .msg files are searched in the source tree as well).
INTERFACES_PACKAGE = "flexarm_interfaces"


class MessageTypeError(LookupError):
    """A message type whose definition cannot be found or parsed."""


def split_type(msgtype: str) -> tuple[str, str, str]:
    """``pkg/msg/Name`` (or ``pkg/Name``) -> (pkg, 'msg', Name)."""
    parts = msgtype.split("/")
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    raise MessageTypeError(f"not a ROS 2 message type name: {msgtype!r}")


def normalize_type(msgtype: str) -> str:
    pkg, kind, name = split_type(msgtype)
    return f"{pkg}/{kind}/{name}"


def _search_roots() -> Iterator[Path]:
    """Candidate ``share``-like roots, most specific first."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            yield Path(prefix) / "share"
    here = Path(__file__).resolve().parent
    for parent in here.parents:
        # merged or plain prefix: <prefix>/share/<pkg>/msg
        yield parent / "share"
        # isolated colcon install: install/<pkg>/share/<pkg>/msg (handled in _candidates)
        yield parent


def _candidates(pkg: str, kind: str, name: str) -> Iterator[Path]:
    seen: set[Path] = set()
    for root in _search_roots():
        for path in (
            root / pkg / kind / f"{name}.{kind}",  # <prefix>/share/<pkg>/msg, or source tree
            root / pkg / "share" / pkg / kind / f"{name}.{kind}",  # isolated install/
            root / "install" / pkg / "share" / pkg / kind / f"{name}.{kind}",  # workspace root
        ):
            if path not in seen:
                seen.add(path)
                yield path


def find_interface_file(msgtype: str) -> Path | None:
    """The ``.msg`` file of a message type, or None."""
    pkg, kind, name = split_type(msgtype)
    for path in _candidates(pkg, kind, name):
        if path.is_file():
            return path
    return None


def _referenced_types(fielddefs) -> Iterator[str]:
    """Names of the message types that a parsed definition refers to."""
    _consts, fields = fielddefs
    for _name, desc in fields:
        node, detail = desc
        while node in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            (node, detail), _count = detail
        if node == Nodetype.NAME:
            yield detail


def register_types(typestore, msgtypes: Iterable[str]) -> list[str]:
    """Make sure every type in ``msgtypes`` (and its dependencies) is in ``typestore``.

    Types already known are left alone; others are parsed from their ``.msg`` files.
    Returns the list of types registered here. Raises :class:`MessageTypeError`.
    """
    registered: list[str] = []
    pending = [normalize_type(t) for t in msgtypes]
    while pending:
        msgtype = pending.pop()
        if msgtype in typestore.fielddefs:
            continue
        path = find_interface_file(msgtype)
        if path is None:
            raise MessageTypeError(
                f"no definition for message type {msgtype}: not in the rosbags typestore and "
                f"no {msgtype.split('/')[-1]}.msg under AMENT_PREFIX_PATH (source the workspace)"
            )
        try:
            types = get_types_from_msg(path.read_text(), msgtype)
        except Exception as error:  # noqa: BLE001 - parser errors of any kind
            raise MessageTypeError(f"cannot parse {path}: {error}") from None
        typestore.register(types)
        registered.append(msgtype)
        for fielddefs in types.values():
            pending.extend(t for t in _referenced_types(fielddefs) if t not in typestore.fielddefs)
    return registered


def make_typestore(extra_types: Iterable[str] = (), with_interfaces: bool = True):
    """A typestore with the standard types, our interfaces (if found) and ``extra_types``."""
    typestore = get_typestore(DEFAULT_STORE)
    wanted = list(extra_types)
    if with_interfaces:
        for name in ("TipMeasurement", "JointCommand", "PlantState", "ObserverState"):
            msgtype = f"{INTERFACES_PACKAGE}/msg/{name}"
            if find_interface_file(msgtype) is not None:
                wanted.append(msgtype)
    register_types(typestore, wanted)
    return typestore


def message_definition(typestore, msgtype: str) -> tuple[str, str]:
    """(ros2msg definition text with its dependencies, RIHS01 hash) of a registered type."""
    msgtype = normalize_type(msgtype)
    register_types(typestore, [msgtype])
    msgdef, _md5 = typestore.generate_msgdef(msgtype, ros_version=2)
    return msgdef, typestore.hash_rihs01(msgtype)
