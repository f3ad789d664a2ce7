"""Analysis of a recorded run: a bag (:mod:`.bag_reader`) as a Trajectory and its summary. No rclpy.

:func:`bag_trajectory` builds the :class:`~flexarm_observer.trajectory.Trajectory` of a bag's
series: the plant states (one per plant instant, from the first RUNNING one), the mode and
command in force at each (the latest command computed at or before it), ``switch_time_s`` the
measurement time of the first FINE command, ``diverged`` a DIVERGED plant status,
``samples`` the commands, ``sample_period_s`` the first command's ``sample_period``, and the
loop timing (:class:`~flexarm_observer.trajectory.LoopTiming`: periods, latency, the
observer's missed samples (``JointCommand.missed_samples``, last value) and late samples
(``ObserverState.late_samples``, last value)). Its
:meth:`~flexarm_observer.trajectory.Trajectory.summarize` is the summary of
``flexarm simulate`` (the same code as the offline run) plus that timing.

Δt changes (:func:`sample_period_changes`): every ``sample_period`` in ``changed_parameters``
of a ``/parameter_events`` message from a node named ``observer`` (any namespace), at the
event's stamp, with the time the first command carrying the new value was computed
(``effective_time_s``).
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

import numpy as np

from .bag_reader import (  # noqa: F401 - the reader's names, importable from here
    COMMAND_TYPE,
    MODE_FINE,
    PLANT_TYPE,
    BagError,
    BagSeries,
    _one_line,
    read_bag,
)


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


def resolve_case(series: BagSeries, case: str | None = None) -> str | None:
    """The case of a run: given, else the bag's ``custom_data`` ``case``, else the nodes' word."""
    if case:
        return case
    for key in ("case", "flexarm.case"):
        if series.custom_data.get(key):
            return series.custom_data[key]
    return series.case_hints[0] if series.case_hints else None


def _timing(series: BagSeries):
    from flexarm_observer.trajectory import LoopTiming

    cmd, plant, obs = series.commands, series.plant, series.observer
    late = int(obs["late"].max()) if obs and obs["sequence"].size else None
    changes = sample_period_changes(series)
    if not cmd or cmd["sequence"].size == 0:
        empty = np.zeros(0)
        return LoopTiming(np.zeros(0, dtype=np.int64), empty, empty, late_samples=late,
                          sample_period_changes=changes)
    return LoopTiming.from_commands(
        cmd["sequence"], cmd["stamp_ns"], cmd["measurement_stamp_ns"], cmd["sample_period"],
        plant.get("command_sequence"), plant.get("command_received_ns"), series.t0_ns,
        missed_samples=int(cmd["missed"].max()), late_samples=late,
        sample_period_changes=changes)


def bag_trajectory(series: BagSeries, case: str | None = None):
    """The :class:`~flexarm_observer.trajectory.Trajectory` of a bag (module docstring).

    ``case`` (else the bag's word, :func:`resolve_case`) gives the target; an unknown case
    raises :class:`BagError`; no case at all leaves the target unknown.
    """
    from flexarm_observer.trajectory import Trajectory, commands_in_force

    from .cases import load_case

    plant, cmd = series.plant, series.commands
    has_cmd = bool(cmd) and cmd["sequence"].size > 0
    name = resolve_case(series, case)
    target = angles = None
    if name is not None:
        try:
            arm_case, _ = load_case(name)
        except (FileNotFoundError, KeyError, ValueError) as error:
            raise BagError(f"unknown case {name!r}: {_one_line(error)}") from None
        target = np.asarray(arm_case.target.cartesian, dtype=float)
        angles = (float(arm_case.target.theta), float(arm_case.target.phi))
    stamps = plant["stamp_ns"] if plant else np.zeros(0, dtype=np.int64)
    if has_cmd:
        u = np.stack([cmd["theta_acceleration"], cmd["phi_acceleration"]], axis=1)
        mode, held = commands_in_force(stamps, cmd["measurement_stamp_ns"], cmd["mode"], u)
    else:
        mode, held = commands_in_force(stamps, np.zeros(0), np.zeros(0), np.zeros((0, 2)))
    fine = np.nonzero(cmd["mode"] == MODE_FINE)[0] if has_cmd else np.zeros(0, dtype=int)
    switch = (int(cmd["measurement_stamp_ns"][fine[0]]) - series.t0_ns) * 1e-9 if fine.size \
        else None
    recv = plant["recv_ns"] if plant else np.zeros(0)
    empty = np.zeros(0)
    column = (lambda key: plant[key]) if plant else (lambda key: empty)
    return Trajectory(
        case=name, sample_period=float(cmd["sample_period"][0]) if has_cmd else None,
        t=series.t(stamps), theta=column("theta"), phi=column("phi"),
        theta_dot=column("theta_dot"), phi_dot=column("phi_dot"),
        theta_tip=column("theta_tip"), phi_tip=column("phi_tip"),
        tip=plant["tip"] if plant else np.zeros((0, 3)), mode=mode, u=held,
        status=plant["status"] if plant else np.zeros(0, dtype=np.int64),
        target=target, target_angles=angles, switch_time_s=switch,
        diverged=series.divergence_ns is not None,
        divergence_time_s=(None if series.divergence_ns is None
                           else (series.divergence_ns - series.t0_ns) * 1e-9),
        samples=int(cmd["sequence"].size) if has_cmd else 0,
        wall_time_s=float((int(recv.max()) - int(recv.min())) * 1e-9) if recv.size else 0.0,
        timing=_timing(series), source=f"bag {series.path.name}")


def summarize(series: BagSeries, case: str | None = None) -> dict[str, Any]:
    """The summary of the recorded run, with its timing (module docstring)."""
    plant, cmd = series.plant, series.commands
    has_cmd = bool(cmd) and cmd["sequence"].size > 0
    has_plant = bool(plant) and plant["sequence"].size > 0
    if not has_plant and not has_cmd:
        raise BagError(f"{series.path}: no flexarm messages ({PLANT_TYPE} or "
                       f"{COMMAND_TYPE}) in the bag (topics: "
                       f"{', '.join(series.messages) or 'none'})")
    summary = bag_trajectory(series, case).summarize()
    if not has_plant:
        summary.update({"converged": None, "diverged": None, "wall_time_s": None,
                        "warnings": [f"no {PLANT_TYPE} messages: no summary, timing from "
                                     "commands only"]})
    elif summary["case"] is None:
        summary["warnings"] = ["the bag does not say which case ran (no custom_data 'case', "
                               "no 'ready: case' line on /rosout): give --case for the summary"]
    return summary


def analyze(path: str | os.PathLike[str], case: str | None = None,
            series: BagSeries | None = None) -> dict[str, Any]:
    """Summary + timing + Δt changes + counts of a bag (the JSON of ``flexarm analyze``)."""
    series = series if series is not None else read_bag(path)
    result = summarize(series, case)
    if series.recovered:
        result.setdefault("warnings", []).append(f"recovered an unfinished recording: "
                                                 f"{series.recovered}")
    result["messages"] = dict(series.messages)
    result["sequences"] = series.sequences
    result["bag"] = {
        "path": str(series.path),
        "storage": series.storage,
        "duration_s": series.duration_ns * 1e-9,
        "start_time_ns": series.start_ns,
        "custom_data": series.custom_data,
    }
    return result


def write_csv(series: BagSeries, out_dir: str | os.PathLike[str],
              case: str | None = None) -> dict[str, Path]:
    """``series.csv`` (the trajectory's CSV, with the plant status), ``commands.csv``,
    ``timing.csv`` and ``sample_period_changes.csv`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / f"{name}.csv"
             for name in ("series", "commands", "timing", "sample_period_changes")}
    trajectory = bag_trajectory(series, case)
    if len(trajectory.t):
        trajectory.write_csv(paths["series"])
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
    timing = trajectory.timing
    assert timing is not None
    period_t, period, _ = timing.periods()
    with open(paths["timing"], "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["kind", "t_s", "value_s"])
        for kind, times, values in (("period", period_t, period),
                                    ("latency", timing.latency_t_s, timing.latency_s)):
            for t_i, v_i in zip(times, values):
                writer.writerow([kind, f"{t_i:.9f}", f"{v_i:.9f}"])
    with open(paths["sample_period_changes"], "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(["time_s", "value_s", "effective_time_s", "node"])
        for change in timing.sample_period_changes:
            eff = change["effective_time_s"]
            writer.writerow([f"{change['time_s']:.9f}", f"{change['value']:.9g}",
                             "" if eff is None else f"{eff:.9f}", change["node"]])
    return paths


def plot(series: BagSeries, path: str | os.PathLike[str], case: str | None = None) -> None:
    """The trajectory's paper-style plot with its timing panel."""
    bag_trajectory(series, case).plot(path)
