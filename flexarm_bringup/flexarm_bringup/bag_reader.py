"""Reading rosbag2 bags of the flexarm node graph (ours, and ``ros2 bag record``'s). No rclpy.

:func:`read_bag` opens a bag directory (``metadata.yaml`` + ``.mcap``/``.db3``, any rosbag2
version rosbags reads) or a bare ``.mcap``/``.db3`` file with the rosbags library, decodes our
messages with the definitions stored in the bag (or, for bags without definitions, with the
rosbags typestore of the distribution plus our ``.msg`` files) and returns the columns as a
:class:`BagSeries`. Topics are found by message type (``flexarm_interfaces/msg/PlantState``,
...), so remapped or namespaced recordings work; where one type is on several topics the
default name wins. Anything that goes wrong while opening or decoding becomes a
:class:`BagError` with a one-line message (missing, malformed, truncated or unfinished bag).

Time axis: ``t = stamp - t0`` with ``t0`` the stamp of the first ``PlantState`` whose status is
RUNNING (the plant's time origin: 0 of sim time in lockstep, the start on the wall clock in
realtime). Plant states are kept from that one on, in sequence order, one per plant instant
(:func:`flexarm_observer.trajectory.one_per_instant`: the first of each stamp; a DIVERGED
status among the dropped repeats is kept in :attr:`BagSeries.divergence_ns`), so the series is
the sampled trajectory ``z(t_k)`` of the offline loop. :mod:`.bag_analysis` summarises it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .bag_types import make_typestore

TIP_TYPE = "flexarm_interfaces/msg/TipMeasurement"
COMMAND_TYPE = "flexarm_interfaces/msg/JointCommand"
PLANT_TYPE = "flexarm_interfaces/msg/PlantState"
OBSERVER_TYPE = "flexarm_interfaces/msg/ObserverState"
PARAMETER_EVENT_TYPE = "rcl_interfaces/msg/ParameterEvent"
LOG_TYPE = "rcl_interfaces/msg/Log"

#: Preferred topic of each type (where a bag has the type on several topics).
DEFAULT_TOPIC = {
    TIP_TYPE: "/tip_measurement",
    COMMAND_TYPE: "/joint_command",
    PLANT_TYPE: "/plant_state",
    OBSERVER_TYPE: "/observer_state",
    PARAMETER_EVENT_TYPE: "/parameter_events",
    LOG_TYPE: "/rosout",
}

# PlantState.status and JointCommand.mode constants (flexarm_interfaces).
STATUS_RUNNING, STATUS_DIVERGED, STATUS_HOLD = 0, 1, 2
MODE_COARSE, MODE_FINE, MODE_HOLD = 0, 1, 2
PARAMETER_DOUBLE = 3  # rcl_interfaces/msg/ParameterType.PARAMETER_DOUBLE

SAMPLE_PERIOD_PARAMETER = "sample_period"
OBSERVER_NODE = "observer"


class BagError(ValueError):
    """A bag that cannot be analysed (missing, malformed, truncated, without our topics)."""


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text or type(error).__name__


# -- reading --------------------------------------------------------------------------------


@dataclass
class BagSeries:
    """What a bag holds, as arrays (stamps in ns, angles in rad)."""

    path: Path
    storage: str
    duration_ns: int
    start_ns: int
    messages: dict[str, int]  # topic -> count (from the bag's index)
    topic_types: dict[str, str]
    custom_data: dict[str, str]
    plant: dict[str, np.ndarray] = field(default_factory=dict)
    commands: dict[str, np.ndarray] = field(default_factory=dict)
    observer: dict[str, np.ndarray] = field(default_factory=dict)
    tips: dict[str, np.ndarray] = field(default_factory=dict)
    parameter_changes: list[dict[str, Any]] = field(default_factory=list)
    sequences: dict[str, dict[str, int]] = field(default_factory=dict)
    case_hints: list[str] = field(default_factory=list)
    t0_ns: int = 0
    divergence_ns: int | None = None  # stamp of the first DIVERGED plant state
    recovered: str | None = None  # how a bag without metadata.yaml was read, if it was

    def t(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Seconds since the plant's time origin."""
        return (np.asarray(stamps_ns, dtype=np.int64) - self.t0_ns) * 1e-9


def _resolve_path(path: str | os.PathLike[str]) -> Path:
    bag = Path(path)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag (directory or .mcap/.db3 file)")
    if bag.is_dir():
        if not (bag / "metadata.yaml").is_file():
            storage = sorted(p.name for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
            hint = (
                f" (it has {', '.join(storage)}: the recording was not closed; "
                "open the storage file itself to try it)"
                if storage
                else ""
            )
            raise BagError(f"{bag}: not a rosbag2 bag: no metadata.yaml{hint}")
        return bag
    if bag.suffix not in (".mcap", ".db3"):
        raise BagError(f"{bag}: not a rosbag2 bag (expected a directory, .mcap or .db3)")
    if (bag.parent / "metadata.yaml").is_file():
        return bag.parent
    return bag


def _choose_topics(topic_types: Mapping[str, str], counts: Mapping[str, int]) -> dict[str, str]:
    """msgtype -> the topic to read for it."""
    chosen: dict[str, str] = {}
    for msgtype, default in DEFAULT_TOPIC.items():
        candidates = [t for t, ty in topic_types.items() if ty == msgtype]
        if not candidates:
            continue
        if default in candidates:
            chosen[msgtype] = default
        else:
            chosen[msgtype] = max(candidates, key=lambda t: counts.get(t, 0))
    return chosen


class _Columns:
    """Append-only columns (lists), turned into arrays at the end."""

    def __init__(self, *names: str):
        self.data: dict[str, list] = {name: [] for name in names}

    def add(self, **values) -> None:
        for name, value in values.items():
            self.data[name].append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name, values in self.data.items():
            if name == "tip":
                out[name] = np.asarray(values, dtype=float).reshape(-1, 3)
            elif name.endswith("_ns") or name in ("sequence", "measurement_sequence",
                                                   "command_sequence", "missed", "late"):
                out[name] = np.asarray(values, dtype=np.int64)
            elif name in ("mode", "status"):
                out[name] = np.asarray(values, dtype=np.int64)
            else:
                out[name] = np.asarray(values, dtype=float)
        return out


class _Collector:
    """The columns a bag's messages fill, one message at a time."""

    def __init__(self):
        self.plant = _Columns("sequence", "stamp_ns", "recv_ns", "theta", "phi", "theta_dot",
                              "phi_dot", "theta_tip", "phi_tip", "tip", "status",
                              "command_sequence", "command_stamp_ns", "command_received_ns")
        self.commands = _Columns("sequence", "stamp_ns", "recv_ns", "measurement_sequence",
                                 "measurement_stamp_ns", "theta_acceleration",
                                 "phi_acceleration", "mode", "sample_period", "missed")
        self.observer = _Columns("sequence", "stamp_ns", "recv_ns", "mode", "sample_period",
                                 "missed", "late")
        self.tips = _Columns("sequence", "stamp_ns", "recv_ns")
        self.parameter_changes: list[dict[str, Any]] = []
        self.case_hints: list[str] = []
        self.sequences: dict[str, list[int]] = {}

    def add(self, msgtype: str, topic: str, recv_ns: int, msg) -> None:
        if msgtype in (TIP_TYPE, COMMAND_TYPE, PLANT_TYPE, OBSERVER_TYPE):
            self.sequences.setdefault(topic, []).append(int(msg.sequence))
        if msgtype == PLANT_TYPE:
            p = msg.tip_position
            self.plant.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                           recv_ns=recv_ns, theta=msg.theta, phi=msg.phi,
                           theta_dot=msg.theta_dot, phi_dot=msg.phi_dot,
                           theta_tip=msg.theta_tip, phi_tip=msg.phi_tip, tip=(p.x, p.y, p.z),
                           status=int(msg.status), command_sequence=int(msg.command_sequence),
                           command_stamp_ns=_ns(msg.command_stamp),
                           command_received_ns=_ns(msg.command_received))
        elif msgtype == COMMAND_TYPE:
            self.commands.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                              recv_ns=recv_ns, measurement_sequence=int(msg.measurement_sequence),
                              measurement_stamp_ns=_ns(msg.measurement_stamp),
                              theta_acceleration=msg.theta_acceleration,
                              phi_acceleration=msg.phi_acceleration, mode=int(msg.mode),
                              sample_period=msg.sample_period, missed=int(msg.missed_samples))
        elif msgtype == OBSERVER_TYPE:
            self.observer.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                              recv_ns=recv_ns, mode=int(msg.mode),
                              sample_period=msg.sample_period, missed=int(msg.missed_samples),
                              late=int(msg.late_samples))
        elif msgtype == TIP_TYPE:
            self.tips.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                          recv_ns=recv_ns)
        elif msgtype == PARAMETER_EVENT_TYPE:
            self.parameter_changes.extend(_parameter_changes(msg, recv_ns, self.case_hints))
        elif msgtype == LOG_TYPE:
            hint = _case_from_log(msg)
            if hint:
                self.case_hints.append(hint)

    def series(self, bag: Path, **info: Any) -> BagSeries:
        try:
            series = BagSeries(
                path=bag, plant=self.plant.arrays(), commands=self.commands.arrays(),
                observer=self.observer.arrays(), tips=self.tips.arrays(),
                parameter_changes=self.parameter_changes, case_hints=self.case_hints, **info)
            series.sequences = {t: _sequence_stats(v) for t, v in self.sequences.items()}
            _order_series(series)
        except Exception as error:  # noqa: BLE001 - values no run produces (corrupted data)
            raise BagError(f"{bag}: implausible values in the bag (corrupted?): "
                           f"{_one_line(error)}") from None
        return series


def read_bag(path: str | os.PathLike[str]) -> BagSeries:
    """Open and decode a bag; see the module docstring. Raises :class:`BagError`.

    A bag directory without ``metadata.yaml`` whose storage is one MCAP file (what a killed
    recorder leaves) is reindexed first (:func:`~.recording.reindex`, the equivalent of
    ``ros2 bag reindex``: its messages up to the last complete record), and
    :attr:`BagSeries.recovered` says so.
    """
    from rosbags.highlevel import AnyReader

    recovered = _reindex_unfinished(Path(path))
    bag = _resolve_path(path)
    try:
        typestore = make_typestore()
    except Exception as error:  # noqa: BLE001
        raise BagError(f"cannot load the message definitions: {_one_line(error)}") from None
    collector = _Collector()
    try:
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
    except Exception as error:  # noqa: BLE001 - rosbags raises many kinds on bad input
        raise BagError(f"{bag}: cannot open the bag (truncated or malformed?): "
                       f"{_one_line(error)}") from None
    try:
        topic_types = {c.topic: c.msgtype for c in reader.connections}
        counts: dict[str, int] = {}
        for connection in reader.connections:
            counts[connection.topic] = counts.get(connection.topic, 0) + int(connection.msgcount)
        wanted = set(_choose_topics(topic_types, counts).values())
        connections = [c for c in reader.connections if c.topic in wanted]
        storage = _storage_name(bag, reader)
        custom = _custom_data(reader)
        duration_ns = int(reader.duration) if reader.message_count else 0
        start_ns = int(reader.start_time) if reader.message_count else 0
        for connection, recv_ns, raw in reader.messages(connections=connections):
            collector.add(connection.msgtype, connection.topic, recv_ns,
                          reader.deserialize(raw, connection.msgtype))
    except BagError:
        raise
    except Exception as error:  # noqa: BLE001 - truncated chunks, bad CDR, ...
        raise BagError(f"{bag}: cannot read the bag (truncated or malformed?): "
                       f"{_one_line(error)}") from None
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001
            pass
    series = collector.series(bag, storage=storage, duration_ns=duration_ns, start_ns=start_ns,
                              messages=dict(sorted(counts.items())), topic_types=topic_types,
                              custom_data=custom)
    series.recovered = recovered
    return series


def _reindex_unfinished(path: Path) -> str | None:
    """Reindex a bag directory that has MCAP storage but no ``metadata.yaml``; say what was done."""
    if not path.is_dir() or (path / "metadata.yaml").is_file() or not any(path.glob("*.mcap")):
        return None
    from .recording import ReindexError, reindex

    try:
        done = reindex(path)
    except ReindexError as error:
        raise BagError(f"{path}: no metadata.yaml and cannot reindex: {_one_line(error)}") from None
    cut = done.get("truncated_bytes", 0)
    return (f"no metadata.yaml: reindexed {done['messages']} messages"
            + (f" (an unfinished record of {cut} bytes at the end was dropped)" if cut else ""))


def _storage_name(bag: Path, reader) -> str:
    if bag.is_dir():
        files = [p.suffix for p in bag.iterdir()]
        if ".mcap" in files:
            return "mcap"
        if ".db3" in files:
            return "sqlite3"
        return "unknown"
    return {".mcap": "mcap", ".db3": "sqlite3"}.get(bag.suffix, "unknown")


def _custom_data(reader) -> dict[str, str]:
    try:
        for sub in reader.readers:
            data = getattr(getattr(sub, "storage", None), "metadata", None)
            custom = getattr(data, "custom_data", None)
            if custom:
                return {str(k): str(v) for k, v in custom.items()}
    except Exception:  # noqa: BLE001 - optional information
        pass
    return {}


def _parameter_changes(msg, recv_ns: int, case_hints: list[str]) -> Iterable[dict[str, Any]]:
    node = str(msg.node)
    for kind, params in (("new", msg.new_parameters), ("changed", msg.changed_parameters)):
        for param in params:
            if param.name == "case" and param.value.string_value:
                case_hints.append(str(param.value.string_value))
            if kind != "changed" or param.name != SAMPLE_PERIOD_PARAMETER:
                continue
            if node.rstrip("/").split("/")[-1] != OBSERVER_NODE:
                continue
            value = param.value
            number = (float(value.double_value) if value.type == PARAMETER_DOUBLE
                      else float(value.integer_value))
            yield {"node": node, "stamp_ns": _ns(msg.stamp), "recv_ns": int(recv_ns),
                   "value": number}


def _case_from_log(msg) -> str | None:
    """The case named in the nodes' start-up line (``plant ready: case fig8, ...``)."""
    name = str(getattr(msg, "name", ""))
    if name.split(".")[-1] not in ("plant", OBSERVER_NODE):
        return None
    text = str(getattr(msg, "msg", ""))
    marker = "ready: case "
    index = text.find(marker)
    if index < 0:
        return None
    rest = text[index + len(marker):]
    word = rest.split(",")[0].split()[0] if rest.split() else ""
    return word or None


def _sequence_stats(values: Sequence[int]) -> dict[str, int]:
    arr = np.unique(np.asarray(values, dtype=np.int64))
    if arr.size == 0:
        return {"count": 0}
    first, last = int(arr[0]), int(arr[-1])
    return {
        "count": len(values),
        "first": first,
        "last": last,
        "missing": int(last - first + 1 - arr.size),
        "duplicates": int(len(values) - arr.size),
    }


def _take(columns: dict[str, np.ndarray], index: np.ndarray) -> dict[str, np.ndarray]:
    return {name: values[index] for name, values in columns.items()}


def _order_series(series: BagSeries) -> None:
    """Sort by sequence, drop duplicates and the plant's pre-start and repeated states."""
    for name in ("commands", "observer", "tips"):
        columns = getattr(series, name)
        if not columns or columns["sequence"].size == 0:
            continue
        order = np.argsort(columns["sequence"], kind="stable")
        seq = columns["sequence"][order]
        keep = np.concatenate(([True], seq[1:] != seq[:-1]))
        setattr(series, name, _take(columns, order[keep]))
    plant = series.plant
    if plant and plant["sequence"].size:
        from flexarm_observer.trajectory import one_per_instant

        order = np.argsort(plant["sequence"], kind="stable")
        status = plant["status"][order]
        running = np.nonzero(status == STATUS_RUNNING)[0]
        start = int(running[0]) if running.size else 0
        order = order[start:]
        diverged = np.nonzero(plant["status"][order] == STATUS_DIVERGED)[0]
        if diverged.size:
            series.divergence_ns = int(plant["stamp_ns"][order][diverged[0]])
        series.plant = _take(plant, order[one_per_instant(plant["stamp_ns"][order])])
        series.t0_ns = int(series.plant["stamp_ns"][0])
    elif series.commands and series.commands["sequence"].size:
        series.t0_ns = int(series.commands["measurement_stamp_ns"][0])
