"""``flexarm replay``: the offline twin of a recorded DDS run.

The twin reruns the offline loop (:func:`flexarm_observer.simulation.simulate`) with what the
bag says the plant did:

* **when each command acted**: the ``actuation`` topic (``ActuationEvent``: the plant-clock
  instant each command took effect, or that it was dropped), replayed with
  :class:`flexarm_plant.actuation.Replayed`. A bag without that topic falls back to the
  measurement stamp plus the plant's ``actuation_delay`` (0 in lockstep), or the command's
  arrival (``PlantState.command_received``) when that was later (a late command acts on arrival);
* **which samples were lost**: a sample whose measurement neither a recorded command nor an
  applied command's actuation event answers is a missed sample of the twin's controller
  (``missed_samples``); a command the plant dropped is computed by the twin's controller but
  never applied.

Times are plant time from the plant's first running state (the bag's ``t0``); the sample ``k``
is the measurement stamped ``t0 + k dt``. The observer's parameters are the case file's with the
run's overrides (bag metadata ``overrides``, as ``flexarm run`` records them) and the caller's.

A lockstep bag replays exactly (the lockstep graph drives the same plant simulator). In a
realtime bag the measurements are taken on the plant's integration grid and stamped with the
plant clock, so the twin's sample instants are those stamps; what the twin cannot reproduce is
what the bag does not record: the state between the plant's grid points and the exact instant
within a grid step at which a late command acted.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

ACTUATION_TYPE = "flexarm_interfaces/msg/ActuationEvent"
#: ActuationEvent outcomes (flexarm_interfaces/msg/ActuationEvent.msg)
OUTCOME_DROPPED = 2
#: Due time (s) of a command that never acted: later than any run, so a newer one supersedes it.
NEVER_S = 1e9


@dataclass
class ReplayInputs:
    """What the twin replays (s; sample indices ``k``)."""

    case: str
    mode: str | None
    sample_period: float
    duration: float  # the twin's run time: the run's stop_time if recorded, else the bag's
    times: dict[int, float]
    missed: list[int]
    dropped: list[int]
    source: str  # 'actuation' or the fallback used
    observer_overrides: dict[str, Any]
    plant_overrides: dict[str, Any]
    recorded_until: float  # samples from here on have no recorded timing


def read_actuation(path) -> list[dict[str, Any]]:
    """The bag's ActuationEvents as dicts (stamps in ns); empty if it has none."""
    from rosbags.highlevel import AnyReader

    from .bag_reader import _resolve_path
    from .bag_types import make_typestore

    typestore = make_typestore([ACTUATION_TYPE])
    events: list[dict[str, Any]] = []
    with AnyReader([_resolve_path(path)], default_typestore=typestore) as reader:
        connections = [c for c in reader.connections if c.msgtype == ACTUATION_TYPE]
        if not connections:  # (an empty list would mean every connection)
            return events
        for connection, _recv, raw in reader.messages(connections=connections):
            msg: Any = reader.deserialize(raw, connection.msgtype)
            events.append({
                "stamp_ns": int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec),
                "command_sequence": int(msg.command_sequence),
                "measurement_sequence": int(msg.measurement_sequence),
                "measurement_stamp_ns": (int(msg.measurement_stamp.sec) * 10**9
                                         + int(msg.measurement_stamp.nanosec)),
                "outcome": int(msg.outcome),
            })
    return events


def bag_custom_data(path) -> dict[str, str]:
    """The ``custom_data`` of a bag's ``metadata.yaml`` (empty if it has none)."""
    import yaml

    from .bag_reader import _resolve_path

    bag = _resolve_path(path)
    meta = (bag if bag.is_dir() else bag.parent) / "metadata.yaml"
    if not meta.is_file():
        return {}
    info = (yaml.safe_load(meta.read_text(encoding="utf-8")) or {}).get(
        "rosbag2_bagfile_information") or {}
    return {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}


def _overrides(series) -> tuple[dict[str, Any], dict[str, Any]]:
    text = series.custom_data.get("overrides")
    if not text:
        return {}, {}
    data = json.loads(text)
    return dict(data.get("observer") or {}), dict(data.get("plant") or {})


def replay_inputs(series, events: list[dict[str, Any]], case: str | None = None,
                  actuation_delay: float | None = None) -> ReplayInputs:
    """The application instants and lost samples of a read bag (:func:`..bag_analysis.read_bag`)."""
    from .bag_analysis import BagError, resolve_case
    from .cases import node_parameters

    name = resolve_case(series, case)
    if name is None:
        raise BagError(f"{series.path}: the bag does not say which case ran: give --case")
    cmd = series.commands
    if not cmd or cmd["sequence"].size == 0:
        raise BagError(f"{series.path}: no joint commands to replay")
    observer, plant = _overrides(series)
    mode = series.custom_data.get("mode") or plant.get("timing_mode")
    dt = float(cmd["sample_period"][0])
    dt_ns = int(round(dt * 1e9))
    t0 = int(series.t0_ns)

    def index(stamp_ns: int) -> int:
        return int(round((int(stamp_ns) - t0) / dt_ns))

    k_of_command = {int(s): index(m) for s, m in zip(cmd["sequence"],
                                                     cmd["measurement_stamp_ns"], strict=True)}
    # a sample the plant applied a command for was computed by the observer, whether or not the
    # recorder has the command itself (a best-effort command lost on its way to the recorder);
    # the plant drops other sessions' commands, so an applied one is this run's
    applied = {index(e["measurement_stamp_ns"]) for e in events
               if e["outcome"] != OUTCOME_DROPPED}
    computed = sorted(set(k_of_command.values()) | {k for k in applied if k >= 0})
    last_k = computed[-1]
    plant_t = series.t(series.plant["stamp_ns"]) if series.plant else np.zeros(0)
    # the run's own horizon (its plant stop_time) when recorded: a run that diverged early
    # still gets a twin over the whole run, whose verdict is then comparable
    duration = max(float(plant_t[-1]) if plant_t.size else 0.0, (last_k + 1) * dt,
                   float(plant.get("stop_time") or 0.0))
    missed = sorted(set(range(1, last_k + 1)) - set(computed))
    times: dict[int, float] = {}
    dropped: list[int] = []
    explicitly_dropped: set[int] = set()
    if events:
        source = "actuation"
        for event in events:
            k = index(event["measurement_stamp_ns"])
            if event["outcome"] == OUTCOME_DROPPED:
                explicitly_dropped.add(k)
                continue
            times[k] = (event["stamp_ns"] - t0) * 1e-9
    # commands without an event (the recorder's actuation reader matched after they acted, or
    # no actuation topic at all): the measurement stamp plus the actuation delay, or their
    # arrival at the plant when that was later
    unreported = [k for k in k_of_command.values()
                  if k not in times and k not in explicitly_dropped]
    if unreported:
        if actuation_delay is None:
            if mode == "lockstep":
                actuation_delay = 0.0
            else:
                value = plant.get("actuation_delay",
                                  node_parameters(name, "plant").get("actuation_delay"))
                if value is None:
                    raise BagError(f"{series.path}: no actuation topic and no recorded "
                                   "actuation_delay: give --actuation-delay")
                actuation_delay = float(value)
        fallback = f"measurement stamp + {actuation_delay:g} s"
        source = (fallback if not events
                  else f"actuation ({len(unreported)} commands without an event: {fallback})")
        received: dict[int, int] = {}
        p = series.plant
        if p and p["sequence"].size:
            for s, r in zip(p["command_sequence"], p["command_received_ns"], strict=True):
                if int(r) > 0:
                    received.setdefault(int(s), int(r))
        for s, k in k_of_command.items():
            if k in times or k in explicitly_dropped:
                continue
            due = k * dt + actuation_delay
            if s in received:
                due = max(due, (received[s] - t0) * 1e-9)
            times[k] = due
    for k in computed:
        if k not in times:
            dropped.append(k)
            times[k] = NEVER_S
    # past the recorded commands (a run that diverged and stopped early): each command acts
    # the run's actuation delay after its sample (on arrival: at once; nothing was recorded)
    after = float(actuation_delay if actuation_delay is not None
                  else plant.get("actuation_delay", 0.0) if mode != "lockstep" else 0.0)
    for k in range(last_k + 1, int(math.ceil(duration / dt - 1e-9)) + 1):
        times[k] = k * dt + after
    return ReplayInputs(name, mode, dt, duration, times, missed, dropped, source, observer,
                        plant, (last_k + 1) * dt)


def _controller_parameters(inputs: ReplayInputs, overrides: dict[str, Any]):
    from flexarm_observer.config import controller_parameters_from

    from .cases import node_parameters

    values = dict(node_parameters(inputs.case, "observer"))
    values.update(inputs.observer_overrides)
    values.update(overrides)
    values["sample_period"] = inputs.sample_period
    return controller_parameters_from(values)


def tip_angle_difference_deg(series, twin) -> float | None:
    """Largest |difference| (degrees) of the run's and the twin's tip angles at the twin's
    sample instants (the run's series interpolated linearly), over the time both cover."""
    p = series.plant
    if not p or p["sequence"].size < 2:
        return None
    t = series.t(p["stamp_ns"])
    keep = (twin.t >= t[0]) & (twin.t <= t[-1])
    if not np.any(keep):
        return None
    worst = 0.0
    for run_values, twin_values in ((p["theta_tip"], twin.theta_tip),
                                    (p["phi_tip"], twin.phi_tip)):
        a = np.interp(twin.t[keep], t, run_values)
        diff = np.abs(a - twin_values[keep])
        if not np.all(np.isfinite(diff)):
            return math.inf
        worst = max(worst, float(diff.max()))
    return math.degrees(worst)


def replay(path, case: str | None = None, actuation_delay: float | None = None,
           observer_overrides: dict[str, Any] | None = None, initial: str | None = None,
           use_actuation: bool = True) -> dict[str, Any]:
    """``flexarm replay BAG --json``: ``run``, ``twin`` (summaries) and their tip difference."""
    from flexarm_observer.simulation import simulate
    from flexarm_plant.actuation import Replayed

    from .bag_analysis import read_bag, summarize

    series = read_bag(path)
    series.custom_data = {**bag_custom_data(path), **series.custom_data}
    events = read_actuation(path) if use_actuation else []
    inputs = replay_inputs(series, events, case, actuation_delay)
    params = _controller_parameters(inputs, observer_overrides or {})
    run = summarize(series, inputs.case)
    from .cases import load_case

    # the plant the run had: the case with the run's own plant parameters (damping, start)
    damping = inputs.plant_overrides.get("damping_ratio")
    if initial is None:
        initial = inputs.plant_overrides.get("initial_deflection")
    arm_case = load_case(inputs.case, damping=None if damping is None else float(damping))[0]
    twin = simulate(arm_case, params, sample_period=inputs.sample_period,
                    duration=inputs.duration, initial=initial, unified=False,
                    actuation=Replayed(inputs.times), missed_samples=inputs.missed)
    difference = tip_angle_difference_deg(series, twin)
    return {
        "bag": str(path),
        "run": run,
        "twin": twin.summary_dict(),
        "max_tip_angle_difference_deg": difference,
        "same_verdict": bool(run.get("converged") == twin.converged
                             and bool(run.get("diverged")) == twin.diverged),
        "replayed": {"case": inputs.case, "mode": inputs.mode,
                     "sample_period_s": inputs.sample_period, "duration_s": inputs.duration,
                     "application_times": inputs.source, "commands": len(inputs.times),
                     "recorded_until_s": inputs.recorded_until,
                     "missed_samples": inputs.missed, "dropped_commands": inputs.dropped,
                     "variant": params.variant.value},
    }


__all__ = ["ReplayInputs", "read_actuation", "replay", "replay_inputs",
           "tip_angle_difference_deg"]
