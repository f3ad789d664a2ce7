"""Analysis of rosbag2 bags of the flexarm node graph (ours, and ``ros2 bag record``'s). No rclpy.

Reading
    :func:`read_bag` opens a bag directory (``metadata.yaml`` + ``.mcap``/``.db3``, any rosbag2
    version rosbags reads) or a bare ``.mcap``/``.db3`` file with the rosbags library, decodes our
    messages with the definitions stored in the bag (or, for bags without definitions, with the
    rosbags typestore of the distribution plus our ``.msg`` files) and builds the time series.
    Topics are found by message type (``flexarm_interfaces/msg/PlantState``, ...), so remapped or
    namespaced recordings work; where one type is on several topics the default name wins.
    Anything that goes wrong while opening or decoding becomes a :class:`BagError` with a
    one-line message (missing, malformed, truncated or unfinished bag).

Time axis
    ``t = stamp - t0`` with ``t0`` the stamp of the first ``PlantState`` whose status is RUNNING
    (the plant's time origin: 0 of sim time in lockstep, the start on the wall clock in
    realtime). Plant states are kept from that one on, in sequence order, dropping repeats of a
    stamp already seen (the plant republishes its state at a low rate while it holds or after a
    divergence), so the series is the sampled trajectory ``z(t_k)`` of the offline loop.

Summary (the fields of ``flexarm simulate``)
    computed by :func:`flexarm_observer.simulation.summarize_series` on those series (the same
    code as the offline run), see :func:`summarize`. ``switch_time_s`` is the measurement time of
    the first FINE command; ``diverged`` is a DIVERGED plant status; ``samples`` counts the
    commands; ``sample_period_s`` is the first command's ``sample_period``.

Timing (:func:`loop_timing`, pure arrays so the runner can reuse it)
    * period: the difference of the header stamps of commands with consecutive ``sequence``
      (the observer stamps a command when it computes it: the sample instant);
    * period error: ``|period - sample_period|`` (the Δt the later command carries);
    * loop latency: ``PlantState.command_received - JointCommand.measurement_stamp`` for each
      command the plant applied (matched by ``command_sequence``): from the instant the plant
      sampled the tip to the arrival of the command computed from that sample, both on the
      plant's clock (no clock offset between processes enters);
    * percentiles: ``numpy.percentile`` (linear interpolation);
    * missed samples: the observer's running count (``JointCommand.missed_samples``, last value);
      ``missed_samples_from_periods`` counts them from the bag: ``round(period/Δt) - 1`` summed;
    * late samples: the observer's ``ObserverState.late_samples`` (last value);
      ``late_samples_from_latency`` counts commands whose latency exceeds their Δt;
    * Δt changes: every ``sample_period`` in ``changed_parameters`` of a ``/parameter_events``
      message from a node named ``observer`` (any namespace), at the event's stamp, with the
      time the first command carrying the new value was computed (``effective_time_s``).
"""

from __future__ import annotations

import csv
import math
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

    def t(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Seconds since the plant's time origin."""
        return (np.asarray(stamps_ns, dtype=np.int64) - self.t0_ns) * 1e-9


def _resolve_path(path: str | os.PathLike[str]) -> Path:
    bag = Path(path)
    if not bag.exists():
        raise BagError(f"{bag}: no such bag (directory or .mcap/.db3 file)")
    if bag.is_dir():
        if not (bag / "metadata.yaml").is_file() and any(bag.glob("*.mcap")):
            from .recording import ReindexError, reindex  # a killed recorder: rebuild it

            try:
                reindex(bag)
            except ReindexError as error:
                raise BagError(f"{bag}: no metadata.yaml and cannot reindex: {error}") from None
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


def read_bag(path: str | os.PathLike[str]) -> BagSeries:
    """Open and decode a bag; see the module docstring. Raises :class:`BagError`."""
    from rosbags.highlevel import AnyReader

    bag = _resolve_path(path)
    try:
        typestore = make_typestore()
    except Exception as error:  # noqa: BLE001
        raise BagError(f"cannot load the message definitions: {_one_line(error)}") from None

    plant = _Columns("sequence", "stamp_ns", "recv_ns", "theta", "phi", "theta_dot", "phi_dot",
                     "theta_tip", "phi_tip", "tip", "status", "command_sequence",
                     "command_stamp_ns", "command_received_ns")
    commands = _Columns("sequence", "stamp_ns", "recv_ns", "measurement_sequence",
                        "measurement_stamp_ns", "theta_acceleration", "phi_acceleration", "mode",
                        "sample_period", "missed")
    observer = _Columns("sequence", "stamp_ns", "recv_ns", "mode", "sample_period", "missed",
                        "late")
    tips = _Columns("sequence", "stamp_ns", "recv_ns")
    parameter_changes: list[dict[str, Any]] = []
    case_hints: list[str] = []
    sequences: dict[str, list[int]] = {}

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
        chosen = _choose_topics(topic_types, counts)
        wanted = set(chosen.values())
        connections = [c for c in reader.connections if c.topic in wanted]
        storage = _storage_name(bag, reader)
        custom = _custom_data(reader)
        duration_ns = int(reader.duration) if reader.message_count else 0
        start_ns = int(reader.start_time) if reader.message_count else 0
        decoded = 0
        for connection, recv_ns, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, connection.msgtype)
            decoded += 1
            msgtype = connection.msgtype
            if msgtype in (TIP_TYPE, COMMAND_TYPE, PLANT_TYPE, OBSERVER_TYPE):
                sequences.setdefault(connection.topic, []).append(int(msg.sequence))
            if msgtype == PLANT_TYPE:
                p = msg.tip_position
                plant.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                          recv_ns=recv_ns, theta=msg.theta, phi=msg.phi,
                          theta_dot=msg.theta_dot, phi_dot=msg.phi_dot,
                          theta_tip=msg.theta_tip, phi_tip=msg.phi_tip, tip=(p.x, p.y, p.z),
                          status=int(msg.status), command_sequence=int(msg.command_sequence),
                          command_stamp_ns=_ns(msg.command_stamp),
                          command_received_ns=_ns(msg.command_received))
            elif msgtype == COMMAND_TYPE:
                commands.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                             recv_ns=recv_ns, measurement_sequence=int(msg.measurement_sequence),
                             measurement_stamp_ns=_ns(msg.measurement_stamp),
                             theta_acceleration=msg.theta_acceleration,
                             phi_acceleration=msg.phi_acceleration, mode=int(msg.mode),
                             sample_period=msg.sample_period, missed=int(msg.missed_samples))
            elif msgtype == OBSERVER_TYPE:
                observer.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                             recv_ns=recv_ns, mode=int(msg.mode),
                             sample_period=msg.sample_period, missed=int(msg.missed_samples),
                             late=int(msg.late_samples))
            elif msgtype == TIP_TYPE:
                tips.add(sequence=int(msg.sequence), stamp_ns=_ns(msg.header.stamp),
                         recv_ns=recv_ns)
            elif msgtype == PARAMETER_EVENT_TYPE:
                parameter_changes.extend(_parameter_changes(msg, recv_ns, case_hints))
            elif msgtype == LOG_TYPE:
                hint = _case_from_log(msg)
                if hint:
                    case_hints.append(hint)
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

    try:
        series = BagSeries(
            path=bag, storage=storage, duration_ns=duration_ns, start_ns=start_ns,
            messages=dict(sorted(counts.items())), topic_types=topic_types, custom_data=custom,
            plant=plant.arrays(), commands=commands.arrays(), observer=observer.arrays(),
            tips=tips.arrays(), parameter_changes=parameter_changes, case_hints=case_hints,
        )
        series.sequences = {topic: _sequence_stats(v) for topic, v in sequences.items()}
        _order_series(series)
    except Exception as error:  # noqa: BLE001 - values no run produces (corrupted data)
        raise BagError(f"{bag}: implausible values in the bag (corrupted?): "
                       f"{_one_line(error)}") from None
    return series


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
        order = np.argsort(plant["sequence"], kind="stable")
        status = plant["status"][order]
        running = np.nonzero(status == STATUS_RUNNING)[0]
        start = int(running[0]) if running.size else 0
        order = order[start:]
        stamps = plant["stamp_ns"][order]
        keep = np.ones(order.size, dtype=bool)
        last = None
        for i, stamp in enumerate(stamps):
            if last is not None and stamp <= last:
                keep[i] = False
            else:
                last = stamp
        series.plant = _take(plant, order[keep])
        series.t0_ns = int(series.plant["stamp_ns"][0])
    elif series.commands and series.commands["sequence"].size:
        series.t0_ns = int(series.commands["measurement_stamp_ns"][0])


# -- timing ---------------------------------------------------------------------------------


def _percentiles(values: np.ndarray) -> tuple[float | None, float | None, float | None]:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None, None, None
    p50, p99 = np.percentile(values, [50.0, 99.0])
    return float(p50), float(p99), float(values.max())


def loop_timing(
    command_sequence: np.ndarray,
    command_stamp_ns: np.ndarray,
    command_measurement_stamp_ns: np.ndarray,
    command_sample_period: np.ndarray,
    state_command_sequence: np.ndarray | None = None,
    state_command_received_ns: np.ndarray | None = None,
    t0_ns: int = 0,
) -> dict[str, Any]:
    """Sample periods and loop latency from command and plant-state columns (module docstring).

    Commands must be sorted by sequence without duplicates. Returns the scalar statistics and
    the per-sample series (``period_t_s``/``period_s``, ``latency_t_s``/``latency_s``) for plots.
    """
    seq = np.asarray(command_sequence, dtype=np.int64)
    stamp = np.asarray(command_stamp_ns, dtype=np.int64)
    meas = np.asarray(command_measurement_stamp_ns, dtype=np.int64)
    dt = np.asarray(command_sample_period, dtype=float)
    consecutive = (seq[1:] - seq[:-1]) == 1 if seq.size > 1 else np.zeros(0, dtype=bool)
    period = (stamp[1:] - stamp[:-1])[consecutive] * 1e-9
    period_dt = dt[1:][consecutive]
    period_t = (stamp[1:][consecutive] - t0_ns) * 1e-9
    error = np.abs(period - period_dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(period_dt > 0, period / period_dt, np.nan)
    missed_from_periods = int(np.sum(np.maximum(0, np.rint(ratio[np.isfinite(ratio)]) - 1)))

    latency = np.zeros(0)
    latency_t = np.zeros(0)
    late_from_latency = None
    if state_command_sequence is not None and state_command_received_ns is not None and seq.size:
        s_seq = np.asarray(state_command_sequence, dtype=np.int64)
        s_recv = np.asarray(state_command_received_ns, dtype=np.int64)
        # first plant state reporting each applied command (received stamp set)
        valid = s_recv > 0
        s_seq, s_recv = s_seq[valid], s_recv[valid]
        uniq, first = np.unique(s_seq, return_index=True)
        recv = s_recv[first]
        pos = np.searchsorted(seq, uniq)
        pos_ok = pos < seq.size
        match = np.zeros(uniq.size, dtype=bool)
        match[pos_ok] = seq[pos[pos_ok]] == uniq[pos_ok]
        idx = pos[match]
        latency = (recv[match] - meas[idx]) * 1e-9
        latency_t = (meas[idx] - t0_ns) * 1e-9
        late_from_latency = int(np.sum(latency > dt[idx]))

    p50, p99, pmax = _percentiles(period)
    e50, e99, emax = _percentiles(error)
    l50, l99, lmax = _percentiles(latency)
    return {
        "period_p50_s": p50,
        "period_p99_s": p99,
        "period_max_s": pmax,
        "period_error_p50_s": e50,
        "period_error_p99_s": e99,
        "period_error_max_s": emax,
        "latency_p50_s": l50,
        "latency_p99_s": l99,
        "latency_max_s": lmax,
        "periods": int(period.size),
        "latencies": int(latency.size),
        "missed_samples_from_periods": missed_from_periods,
        "late_samples_from_latency": late_from_latency,
        "series": {
            "period_t_s": period_t,
            "period_s": period,
            "latency_t_s": latency_t,
            "latency_s": latency,
        },
    }


def sample_period_changes(series: BagSeries) -> list[dict[str, Any]]:
    """Runtime changes of the observer's Δt, in time order, with the time they took effect."""
    changes = sorted(series.parameter_changes, key=lambda c: (c["stamp_ns"], c["recv_ns"]))
    cmd = series.commands
    out = []
    for change in changes:
        entry = {"time_s": (change["stamp_ns"] - series.t0_ns) * 1e-9, "value": change["value"],
                 "node": change["node"], "effective_time_s": None}
        if cmd and cmd["sequence"].size:
            after = (cmd["stamp_ns"] >= change["stamp_ns"]) & np.isclose(
                cmd["sample_period"], change["value"], rtol=1e-12, atol=0.0)
            hits = np.nonzero(after)[0]
            if hits.size:
                entry["effective_time_s"] = (int(cmd["stamp_ns"][hits[0]]) - series.t0_ns) * 1e-9
        out.append(entry)
    return out


# -- summary --------------------------------------------------------------------------------


def resolve_case(series: BagSeries, case: str | None = None) -> str | None:
    """The case of a run: given, else the bag's ``custom_data`` ``case``, else the nodes' word."""
    if case:
        return case
    for key in ("case", "flexarm.case"):
        if series.custom_data.get(key):
            return series.custom_data[key]
    return series.case_hints[0] if series.case_hints else None


def _final_state(plant: Mapping[str, np.ndarray]) -> dict[str, Any]:
    def finite(value):
        return float(value) if math.isfinite(value) else None

    return {
        "theta": finite(plant["theta"][-1]),
        "phi": finite(plant["phi"][-1]),
        "theta_dot": finite(plant["theta_dot"][-1]),
        "phi_dot": finite(plant["phi_dot"][-1]),
        "tip": [finite(x) for x in plant["tip"][-1]],
    }


def summarize(series: BagSeries, case: str | None = None) -> dict[str, Any]:
    """The ``flexarm simulate`` summary of the recorded run (module docstring)."""
    plant = series.plant
    cmd = series.commands
    has_cmd = bool(cmd) and cmd["sequence"].size > 0
    if not plant or plant["sequence"].size == 0:
        if not has_cmd:
            raise BagError(f"{series.path}: no flexarm messages ({PLANT_TYPE} or "
                           f"{COMMAND_TYPE}) in the bag (topics: "
                           f"{', '.join(series.messages) or 'none'})")
        return {
            "case": resolve_case(series, case), "sample_period_s": float(cmd["sample_period"][0]),
            "converged": None, "diverged": None, "settling_time_s": None, "switch_time_s": None,
            "final_tip_error_m": None, "final_state": None, "samples": int(cmd["sequence"].size),
            "wall_time_s": None,
            "warnings": [f"no {PLANT_TYPE} messages: no summary, timing from commands only"],
        }
    name = resolve_case(series, case)
    fine = np.nonzero(cmd["mode"] == MODE_FINE)[0] if has_cmd else np.zeros(0, dtype=int)
    switch = None
    if fine.size:
        switch = (int(cmd["measurement_stamp_ns"][fine[0]]) - series.t0_ns) * 1e-9
    diverged = bool(np.any(plant["status"] == STATUS_DIVERGED))
    sample_period = float(cmd["sample_period"][0]) if has_cmd else None
    samples = int(cmd["sequence"].size) if has_cmd else 0
    recv = plant["recv_ns"]
    wall = float((int(recv.max()) - int(recv.min())) * 1e-9) if recv.size else 0.0
    t = series.t(plant["stamp_ns"])
    args = (t, plant["theta"], plant["phi"], plant["theta_dot"], plant["phi_dot"],
            plant["theta_tip"], plant["phi_tip"], plant["tip"])
    kwargs = dict(sample_period=sample_period, switch_time_s=switch, diverged=diverged,
                  samples=samples, wall_time_s=wall)
    if name is None:
        return {
            "case": None, "sample_period_s": sample_period, "converged": None,
            "diverged": diverged, "settling_time_s": None, "switch_time_s": switch,
            "final_tip_error_m": None, "final_state": _final_state(plant), "samples": samples,
            "wall_time_s": wall,
            "warnings": ["the bag does not say which case ran (no custom_data 'case', no "
                         "'ready: case' line on /rosout): give --case for the summary"],
        }
    from flexarm_observer.simulation import summarize_series

    try:
        summary = dict(summarize_series(name, *args, **kwargs))
    except (FileNotFoundError, KeyError, ValueError) as error:
        raise BagError(f"unknown case {name!r}: {_one_line(error)}") from None
    if diverged:
        first = np.nonzero(plant["status"] == STATUS_DIVERGED)[0][0]
        summary["divergence_time_s"] = float(t[first])
    return summary


# -- the whole analysis ---------------------------------------------------------------------


def analyze(path: str | os.PathLike[str], case: str | None = None,
            series: BagSeries | None = None) -> dict[str, Any]:
    """Summary + timing + Δt changes + counts of a bag (the JSON of ``flexarm analyze``)."""
    series = series if series is not None else read_bag(path)
    summary = summarize(series, case)
    cmd, plant = series.commands, series.plant
    if cmd and cmd["sequence"].size:
        timing = loop_timing(cmd["sequence"], cmd["stamp_ns"], cmd["measurement_stamp_ns"],
                             cmd["sample_period"], plant.get("command_sequence"),
                             plant.get("command_received_ns"), series.t0_ns)
        missed = int(cmd["missed"].max())
    else:
        timing = loop_timing(*(np.zeros(0),) * 4)
        missed = None
    obs = series.observer
    late = int(obs["late"].max()) if obs and obs["sequence"].size else None
    timing.pop("series")
    result = dict(summary)
    result.update({
        "period_p50_s": timing.pop("period_p50_s"),
        "period_p99_s": timing.pop("period_p99_s"),
        "latency_p50_s": timing.pop("latency_p50_s"),
        "latency_p99_s": timing.pop("latency_p99_s"),
        "missed_samples": missed,
        "late_samples": late,
        "sample_period_changes": sample_period_changes(series),
        "messages": dict(series.messages),
    })
    result.update(timing)
    result["sequences"] = series.sequences
    result["bag"] = {
        "path": str(series.path),
        "storage": series.storage,
        "duration_s": series.duration_ns * 1e-9,
        "start_time_ns": series.start_ns,
        "custom_data": series.custom_data,
    }
    return result


# -- CSV and plot ---------------------------------------------------------------------------


def _aligned_commands(series: BagSeries) -> tuple[np.ndarray, np.ndarray]:
    """Mode and (u_theta, u_phi) in force at each plant state (latest command by sample time)."""
    plant, cmd = series.plant, series.commands
    k = plant["stamp_ns"].size
    if not cmd or cmd["sequence"].size == 0:
        return np.zeros(k, dtype=np.int64), np.zeros((k, 2))
    order = np.argsort(cmd["measurement_stamp_ns"], kind="stable")
    stamps = cmd["measurement_stamp_ns"][order]
    idx = np.searchsorted(stamps, plant["stamp_ns"], side="right") - 1
    valid = idx >= 0
    mode = np.zeros(k, dtype=np.int64)
    u = np.zeros((k, 2))
    src = order[idx[valid]]
    mode[valid] = cmd["mode"][src]
    u[valid, 0] = cmd["theta_acceleration"][src]
    u[valid, 1] = cmd["phi_acceleration"][src]
    return mode, u


def write_csv(series: BagSeries, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """``series.csv`` (the columns of ``flexarm simulate``'s CSV), ``commands.csv``,
    ``timing.csv`` and ``sample_period_changes.csv`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / f"{name}.csv"
             for name in ("series", "commands", "timing", "sample_period_changes")}
    deg = np.degrees
    plant = series.plant
    if plant and plant["sequence"].size:
        t = series.t(plant["stamp_ns"])
        mode, u = _aligned_commands(series)
        with open(paths["series"], "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(["t_s", "theta_deg", "phi_deg", "theta_tip_deg", "phi_tip_deg",
                             "tip_x_m", "tip_y_m", "tip_z_m", "mode", "u_theta_rad_s2",
                             "u_phi_rad_s2", "status"])
            for i in range(t.size):
                writer.writerow([
                    f"{t[i]:.9g}", f"{deg(plant['theta'][i]):.12g}",
                    f"{deg(plant['phi'][i]):.12g}", f"{deg(plant['theta_tip'][i]):.12g}",
                    f"{deg(plant['phi_tip'][i]):.12g}", f"{plant['tip'][i, 0]:.12g}",
                    f"{plant['tip'][i, 1]:.12g}", f"{plant['tip'][i, 2]:.12g}",
                    "fine" if mode[i] == MODE_FINE else "coarse",
                    f"{u[i, 0]:.12g}", f"{u[i, 1]:.12g}", int(plant["status"][i]),
                ])
    else:
        paths["series"].write_text("t_s\n")
    cmd = series.commands
    with open(paths["commands"], "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["sequence", "t_s", "measurement_sequence", "measurement_t_s", "mode",
                         "theta_acceleration", "phi_acceleration", "sample_period_s",
                         "missed_samples"])
        if cmd and cmd["sequence"].size:
            t = series.t(cmd["stamp_ns"])
            tm = series.t(cmd["measurement_stamp_ns"])
            for i in range(t.size):
                writer.writerow([int(cmd["sequence"][i]), f"{t[i]:.9f}",
                                 int(cmd["measurement_sequence"][i]), f"{tm[i]:.9f}",
                                 int(cmd["mode"][i]), f"{cmd['theta_acceleration'][i]:.12g}",
                                 f"{cmd['phi_acceleration'][i]:.12g}",
                                 f"{cmd['sample_period'][i]:.9g}", int(cmd["missed"][i])])
    timing = _timing_series(series)
    with open(paths["timing"], "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["kind", "t_s", "value_s"])
        for kind in ("period", "latency"):
            for t_i, v_i in zip(timing[f"{kind}_t_s"], timing[f"{kind}_s"]):
                writer.writerow([kind, f"{t_i:.9f}", f"{v_i:.9f}"])
    with open(paths["sample_period_changes"], "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["time_s", "value_s", "effective_time_s", "node"])
        for change in sample_period_changes(series):
            eff = change["effective_time_s"]
            writer.writerow([f"{change['time_s']:.9f}", f"{change['value']:.9g}",
                             "" if eff is None else f"{eff:.9f}", change["node"]])
    return paths


def _timing_series(series: BagSeries) -> dict[str, np.ndarray]:
    cmd, plant = series.commands, series.plant
    if not cmd or cmd["sequence"].size == 0:
        empty = np.zeros(0)
        return {"period_t_s": empty, "period_s": empty, "latency_t_s": empty,
                "latency_s": empty}
    return loop_timing(cmd["sequence"], cmd["stamp_ns"], cmd["measurement_stamp_ns"],
                       cmd["sample_period"], plant.get("command_sequence"),
                       plant.get("command_received_ns"), series.t0_ns)["series"]


def plot(series: BagSeries, result: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Paper-style joint and tip angles vs time (degrees) above a timing panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plant = series.plant
    t = series.t(plant["stamp_ns"])
    deg = np.degrees
    fig, (ax, ax2) = plt.subplots(
        2, 1, figsize=(7.0, 6.4), dpi=120, sharex=True, gridspec_kw={"height_ratios": [2.2, 1]})
    every = max(1, t.size // 40)
    ax.plot(t, deg(plant["theta"]), "k-", lw=1.2, label=r"$\theta$ (joint)")
    ax.plot(t, deg(plant["phi"]), "b-", lw=1.2, label=r"$\phi$ (joint)")
    ax.plot(t, deg(plant["theta_tip"]), "k-", lw=0.8, marker="o", ms=3.5, markevery=every,
            mfc="none", label=r"$\theta_{tip}$")
    ax.plot(t, deg(plant["phi_tip"]), "b-", lw=0.8, marker="^", ms=3.5, markevery=every,
            mfc="none", label=r"$\phi_{tip}$")
    switch = result.get("switch_time_s")
    settle = result.get("settling_time_s")
    if switch is not None:
        ax.axvline(switch, color="r", lw=0.6, ls="--", label="switch to fine")
    if settle is not None:
        ax.axvline(settle, color="g", lw=0.6, ls="--", label="settled (0.1$^\\circ$)")
    dt = result.get("sample_period_s")
    timing_label = f"$\\Delta t$ = {dt * 1e3:g} ms" if dt else "recorded"
    for change in result.get("sample_period_changes", []):
        timing_label += f" $\\to$ {change['value'] * 1e3:g} ms"
    ax.set_title(f"{result.get('case') or '?'} from bag {series.path.name}: joint and tip angles "
                 f"({timing_label})", fontsize=9)
    ax.set_ylabel("angle (deg)")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, loc="best")

    timing = _timing_series(series)
    if timing["period_s"].size:
        ax2.plot(timing["period_t_s"], timing["period_s"] * 1e3, ".", ms=1.5, color="0.3",
                 label="sample period")
    if timing["latency_s"].size:
        ax2.plot(timing["latency_t_s"], timing["latency_s"] * 1e3, ".", ms=1.5, color="tab:orange",
                 label="loop latency")
    for i, change in enumerate(result.get("sample_period_changes", [])):
        when = change.get("effective_time_s") or change["time_s"]
        ax2.axvline(when, color="m", lw=0.8, ls="--",
                    label="$\\Delta t$ change" if i == 0 else None)
        ax.axvline(when, color="m", lw=0.6, ls=":")
        ax2.annotate(f"{change['value'] * 1e3:g} ms", (when, 1.0),
                     xycoords=("data", "axes fraction"), fontsize=7, color="m", ha="left",
                     va="top")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("time (ms)")
    ax2.grid(True, lw=0.3)
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize=7, loc="upper right", markerscale=4)
    if t.size > 1:
        ax.set_xlim(t[0], t[-1])
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
