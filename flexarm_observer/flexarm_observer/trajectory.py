"""One closed-loop run as a time series, with its one summary, CSV and plot. No ROS.

The offline loop (:func:`flexarm_observer.simulation.simulate`), the DDS runner's monitor and
the bag reader each build a :class:`Trajectory`; :meth:`Trajectory.summarize` is the one place
where converged, settling time, switch, final error and the loop timing are computed, so the
three mean the same thing.

Definitions
    * **settling time** (:func:`settling_time`): the last instant either tip angle (eqs 94-95)
      is outside the :data:`SETTLING_BAND_DEG` band around its target, interpolated linearly
      between records; ``None`` unless both tip angles then stay inside the band to the end of
      the run, for at least :data:`MIN_DWELL_S` (or half the run, if shorter). ``converged``
      means a settling time exists: the band holds from there to the last record.
    * **one record per plant instant**: a series given to :func:`one_per_instant` keeps the
      first record of each plant time stamp (a plant that holds or has stopped republishes its
      last state at the same stamp); the status of a dropped repeat still counts (a DIVERGED
      repeat marks the run diverged).
    * **period**: the difference of the stamps of commands with consecutive sequence numbers
      (the observer stamps a command at its sample instant); **period error**
      ``|period - dt|`` with the ``dt`` the later command carries; **missed from periods**
      ``round(period / dt) - 1`` summed.
    * **latency**: plant arrival time of an applied command minus the measurement stamp it was
      computed from (both on the plant's clock); **late from latency**: latencies above the
      command's ``dt``.
    * percentiles: ``numpy.percentile`` (linear interpolation) over the finite values.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

SETTLING_BAND_DEG = 0.1
MIN_DWELL_S = 1.0
MODE_COARSE, MODE_FINE = 0, 1

#: Columns of the series CSV (``flexarm simulate --out``, ``flexarm analyze --csv``).
CSV_COLUMNS = ("t_s", "theta_deg", "phi_deg", "theta_tip_deg", "phi_tip_deg", "tip_x_m",
               "tip_y_m", "tip_z_m", "mode", "u_theta_rad_s2", "u_phi_rad_s2")

#: The per-sample arrays of a trajectory (cut together by :meth:`Trajectory.window`).
SERIES = ("t", "theta", "phi", "theta_dot", "phi_dot", "theta_tip", "phi_tip", "tip", "mode",
          "u", "status")


def finite_or_none(value: float | None) -> float | None:
    """``float(value)``, or ``None`` for ``None``, NaN and infinities."""
    return float(value) if value is not None and math.isfinite(value) else None


def settling_time(
    t: np.ndarray,
    theta_tip: np.ndarray,
    phi_tip: np.ndarray,
    target: tuple[float, float],
    band_deg: float = SETTLING_BAND_DEG,
    min_dwell: float = MIN_DWELL_S,
) -> float | None:
    """Settling time (s) per the module definition, or ``None`` if the run did not settle.

    ``t`` (s), ``theta_tip``/``phi_tip`` (rad, eqs 94-95) and ``target`` (rad) are the tip
    angles and their targets; ``band_deg`` the band's half width (deg).
    """
    band = math.radians(band_deg)
    err = np.maximum(np.abs(theta_tip - target[0]), np.abs(phi_tip - target[1])) - band
    if not np.all(np.isfinite(err)):
        return None
    outside = np.nonzero(err > 0)[0]
    if len(outside) == 0:
        ts = float(t[0])
    else:
        last = int(outside[-1])
        if last == len(t) - 1:
            return None
        e0, e1 = err[last], err[last + 1]  # e0 > 0 >= e1
        frac = e0 / (e0 - e1) if e0 != e1 else 1.0
        ts = float(t[last] + frac * (t[last + 1] - t[last]))
    if t[-1] - ts < min(min_dwell, 0.5 * (t[-1] - t[0])):
        return None
    return ts


def one_per_instant(stamps: np.ndarray) -> np.ndarray:
    """Indices of the first record of each plant instant (stamps in receive/sequence order).

    A stamp not above the last kept one is a repeat (or a record from the past) and dropped.
    """
    stamps = np.asarray(stamps)
    keep = np.zeros(stamps.size, dtype=bool)
    last = None
    for i, stamp in enumerate(stamps):
        if last is None or stamp > last:
            keep[i] = True
            last = stamp
    return np.nonzero(keep)[0]


def _percentiles(values: np.ndarray) -> tuple[float | None, float | None, float | None]:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None, None, None
    p50, p99 = np.percentile(values, [50.0, 99.0])
    return float(p50), float(p99), float(values.max())


@dataclass
class LoopTiming:
    """Per-command timing of a run over DDS (times in s since the run's time origin).

    ``sequence`` (sorted, unique), ``stamp_s`` (the sample instant each command was computed
    for) and ``sample_period_s`` (the ``dt`` it carries) are one entry per command;
    ``latency_t_s``/``latency_s``/``latency_dt_s`` one per applied command (its measurement
    instant, its latency, the ``dt`` it carried). ``missed_samples``/``late_samples``: the
    observer's own counts.
    """

    sequence: np.ndarray
    stamp_s: np.ndarray
    sample_period_s: np.ndarray
    latency_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    latency_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    latency_dt_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    missed_samples: int | None = None
    late_samples: int | None = None
    sample_period_changes: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def from_commands(cls, sequence, stamp_ns, measurement_stamp_ns, sample_period,
                      applied_sequence=None, applied_received_ns=None, t0_ns: int = 0,
                      **counts: Any) -> LoopTiming:
        """Build from command columns (sorted by sequence) and the plant's applied commands.

        ``applied_sequence``/``applied_received_ns``: per plant record, the command in force
        and its arrival (ns; 0 = none yet); the first record of each command gives its latency.
        """
        seq = np.asarray(sequence, dtype=np.int64)
        stamp = np.asarray(stamp_ns, dtype=np.int64)
        meas = np.asarray(measurement_stamp_ns, dtype=np.int64)
        dt = np.asarray(sample_period, dtype=float)
        latency_t: np.ndarray = np.zeros(0)
        latency: np.ndarray = np.zeros(0)
        latency_dt: np.ndarray = np.zeros(0)
        if applied_sequence is not None and applied_received_ns is not None and seq.size:
            s_seq = np.asarray(applied_sequence, dtype=np.int64)
            s_recv = np.asarray(applied_received_ns, dtype=np.int64)
            valid = s_recv > 0
            s_seq, s_recv = s_seq[valid], s_recv[valid]
            uniq, first = np.unique(s_seq, return_index=True)
            pos = np.searchsorted(seq, uniq)
            match = np.zeros(uniq.size, dtype=bool)
            inside = pos < seq.size
            match[inside] = seq[pos[inside]] == uniq[inside]
            idx = pos[match]
            latency = (s_recv[first][match] - meas[idx]) * 1e-9
            latency_t = (meas[idx] - t0_ns) * 1e-9
            latency_dt = dt[idx]
        return cls(sequence=seq, stamp_s=(stamp - t0_ns) * 1e-9, sample_period_s=dt,
                   latency_t_s=latency_t, latency_s=latency, latency_dt_s=latency_dt, **counts)

    def periods(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(t_s, period_s, dt_s)`` of each pair of consecutive commands."""
        seq = self.sequence
        if seq.size < 2:
            empty = np.zeros(0)
            return empty, empty, empty
        consecutive = (seq[1:] - seq[:-1]) == 1
        period = (self.stamp_s[1:] - self.stamp_s[:-1])[consecutive]
        return self.stamp_s[1:][consecutive], period, self.sample_period_s[1:][consecutive]

    def summary(self) -> dict[str, Any]:
        """The timing fields of ``flexarm run`` (realtime) and ``flexarm analyze``."""
        _, period, dt = self.periods()
        error = np.abs(period - dt)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(dt > 0, period / dt, np.nan)
        from_periods = int(np.sum(np.maximum(0, np.rint(ratio[np.isfinite(ratio)]) - 1)))
        p50, p99, pmax = _percentiles(period)
        e50, e99, emax = _percentiles(error)
        l50, l99, lmax = _percentiles(self.latency_s)
        late_from_latency = (int(np.sum(self.latency_s > self.latency_dt_s))
                             if self.latency_s.size else None)
        return {
            "period_p50_s": p50, "period_p99_s": p99, "period_max_s": pmax,
            "period_error_p50_s": e50, "period_error_p99_s": e99, "period_error_max_s": emax,
            "latency_p50_s": l50, "latency_p99_s": l99, "latency_max_s": lmax,
            "periods": int(period.size), "latencies": int(self.latency_s.size),
            "latency_samples": int(self.latency_s.size),
            "missed_samples": self.missed_samples,
            "missed_samples_from_periods": from_periods,
            "late_samples": self.late_samples,
            "late_samples_from_latency": late_from_latency,
            "sample_period_changes": list(self.sample_period_changes),
        }


@dataclass(kw_only=True)
class Trajectory:
    """The time series of one closed-loop run (SI units, angles in rad).

    ``t`` (K,) s; joint angles and rates; tip angles (eqs 94-95); ``tip`` (K, 3) m; ``mode``
    (K,) 0 coarse / 1 fine; ``u`` (K, 2) rad/s^2, the command in force from ``t_k``; ``status``
    (K,) the plant's status per record (DDS runs) or ``None``. ``target`` (3,) m and
    ``target_angles`` (rad) are the case's; ``None`` when the case is unknown (then nothing
    that needs the target is computed). ``timing``: per-command timing of a DDS run.
    """

    case: str | None
    sample_period: float | None
    t: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    theta_dot: np.ndarray
    phi_dot: np.ndarray
    theta_tip: np.ndarray
    phi_tip: np.ndarray
    tip: np.ndarray
    mode: np.ndarray
    u: np.ndarray
    target: np.ndarray | None = None
    target_angles: tuple[float, float] | None = None
    variant: str = "standard"
    status: np.ndarray | None = None
    switch_time_s: float | None = None
    diverged: bool = False
    divergence_time_s: float | None = None
    samples: int = 0
    wall_time_s: float | None = 0.0
    timing: LoopTiming | None = None
    source: str | None = None  # what the series was read from (a bag's name), for the plot

    # -- the summary -----------------------------------------------------------------------
    def settling(self, band_deg: float = SETTLING_BAND_DEG) -> float | None:
        """Settling time (s) for a band of ``band_deg``; ``None`` if diverged or unknown."""
        if self.diverged or self.target_angles is None or len(self.t) < 2:
            return None
        return settling_time(self.t, np.asarray(self.theta_tip, float),
                             np.asarray(self.phi_tip, float), self.target_angles, band_deg)

    def last_state(self) -> dict[str, Any] | None:
        """Joint angles and rates (rad, rad/s) and tip (m) of the last record."""
        if not len(self.t):
            return None
        tip = np.asarray(self.tip, dtype=float).reshape(-1, 3)[-1]
        return {
            "theta": finite_or_none(float(self.theta[-1])),
            "phi": finite_or_none(float(self.phi[-1])),
            "theta_dot": finite_or_none(float(self.theta_dot[-1])),
            "phi_dot": finite_or_none(float(self.phi_dot[-1])),
            "tip": [finite_or_none(float(x)) for x in tip],
        }

    def final_tip_error(self) -> float | None:
        """Distance (m) of the last tip position from the target."""
        if self.target is None or not len(self.t):
            return None
        tip = np.asarray(self.tip, dtype=float).reshape(-1, 3)[-1]
        return finite_or_none(float(np.linalg.norm(tip - np.asarray(self.target, float))))

    def summarize(self) -> dict[str, Any]:
        """The summary of ``flexarm simulate`` (these fields), plus timing for a DDS run.

        ``converged`` and ``final_tip_error_m`` are ``None`` when the target is unknown;
        ``divergence_time_s`` is present when known; the :class:`LoopTiming` fields follow
        when the run has timing.
        """
        known = self.target_angles is not None
        settling = self.settling()
        summary: dict[str, Any] = {
            "case": self.case,
            "sample_period_s": None if self.sample_period is None else float(self.sample_period),
            "converged": (settling is not None) if known else None,
            "diverged": bool(self.diverged),
            "settling_time_s": settling,
            "switch_time_s": None if self.switch_time_s is None else float(self.switch_time_s),
            "final_tip_error_m": self.final_tip_error(),
            "final_state": self.last_state(),
            "samples": int(self.samples),
            "wall_time_s": None if self.wall_time_s is None else float(self.wall_time_s),
        }
        if self.divergence_time_s is not None:
            summary["divergence_time_s"] = float(self.divergence_time_s)
        if self.timing is not None:
            summary.update(self.timing.summary())
        return summary

    # -- views -----------------------------------------------------------------------------
    def window(self, end: float):
        """A copy with the records up to ``end`` (s) only."""
        keep = np.asarray(self.t) <= end + 1e-9
        cut = {name: getattr(self, name)[keep] for name in SERIES
               if getattr(self, name) is not None}
        return replace(self, **cut)

    def as_trajectory(self) -> Trajectory:
        """This run as a plain :class:`Trajectory` (drops a subclass's extra fields)."""
        names = {f.name for f in fields(Trajectory)}
        return Trajectory(**{name: getattr(self, name) for name in names})

    # -- output ----------------------------------------------------------------------------
    def write_csv(self, path: str | os.PathLike) -> Path:
        """The series as CSV (degrees at this edge; :data:`CSV_COLUMNS`, plus ``status``)."""
        path = Path(path)
        deg = np.degrees
        tip = np.asarray(self.tip, dtype=float).reshape(-1, 3)
        header = list(CSV_COLUMNS) + (["status"] if self.status is not None else [])
        with open(path, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(header)
            for i in range(len(self.t)):
                row = [f"{self.t[i]:.9g}", f"{deg(self.theta[i]):.12g}",
                       f"{deg(self.phi[i]):.12g}", f"{deg(self.theta_tip[i]):.12g}",
                       f"{deg(self.phi_tip[i]):.12g}", f"{tip[i, 0]:.12g}", f"{tip[i, 1]:.12g}",
                       f"{tip[i, 2]:.12g}", "fine" if self.mode[i] == MODE_FINE else "coarse",
                       f"{self.u[i, 0]:.12g}", f"{self.u[i, 1]:.12g}"]
                if self.status is not None:
                    row.append(str(int(self.status[i])))
                writer.writerow(row)
        return path

    def timing_label(self) -> str:
        if self.sample_period is None:
            label = "unified" if self.timing is None else "recorded"
        else:
            label = f"$\\Delta t$ = {self.sample_period * 1e3:g} ms"
        changes = self.timing.sample_period_changes if self.timing is not None else []
        for change in changes:
            label += f" $\\to$ {change['value'] * 1e3:g} ms"
        return label

    def title(self, name: str | None = None) -> str:
        """The plot's title: the case (or ``name``), the timing, and the source once."""
        heading = f"{name if name is not None else (self.case or '?')}: joint and tip angles " \
            f"({self.timing_label()})"
        return f"{heading}\n{self.source}" if self.source else heading

    def plot(self, path: str | os.PathLike, title: str | None = None) -> None:
        """Paper style: joint angles (solid) and tip angles (marked) vs time, in degrees.

        A run with timing gets a second panel (sample periods and loop latency, ms, and the
        ``dt`` changes). ``title`` replaces the case name in the title.
        """
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        timed = self.timing is not None
        if timed:
            fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7.0, 6.4), dpi=120, sharex=True,
                                          gridspec_kw={"height_ratios": [2.2, 1]})
        else:
            fig, ax = plt.subplots(figsize=(7.0, 4.6), dpi=120)
        deg = np.degrees
        t = np.asarray(self.t)
        every = max(1, t.size // 40)
        ax.plot(t, deg(self.theta), "k-", lw=1.2, label=r"$\theta$ (joint)")
        ax.plot(t, deg(self.phi), "b-", lw=1.2, label=r"$\phi$ (joint)")
        ax.plot(t, deg(self.theta_tip), "k-", lw=0.8, marker="o", ms=3.5, markevery=every,
                mfc="none", label=r"$\theta_{tip}$")
        ax.plot(t, deg(self.phi_tip), "b-", lw=0.8, marker="^", ms=3.5, markevery=every,
                mfc="none", label=r"$\phi_{tip}$")
        for value in self.target_angles or ():
            ax.axhline(deg(value), color="0.6", lw=0.6, ls=":")
        if self.switch_time_s is not None:
            ax.axvline(self.switch_time_s, color="r", lw=0.6, ls="--", label="switch to fine")
        settled = self.settling()
        if settled is not None:
            ax.axvline(settled, color="g", lw=0.6, ls="--",
                       label=f"settled ({SETTLING_BAND_DEG:g}$^\\circ$)")
        ax.set_title(self.title(title), fontsize=9 if (timed or self.source) else None)
        ax.set_ylabel("angle (deg)")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8, loc="best")
        if t.size > 1:
            ax.set_xlim(t[0], t[-1])
        bottom = ax
        if timed:
            self._plot_timing(ax, ax2)
            bottom = ax2
        bottom.set_xlabel("time (s)")
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)

    def _plot_timing(self, ax, ax2) -> None:
        timing = self.timing
        assert timing is not None
        period_t, period, _ = timing.periods()
        if period.size:
            ax2.plot(period_t, period * 1e3, ".", ms=1.5, color="0.3", label="sample period")
        if timing.latency_s.size:
            ax2.plot(timing.latency_t_s, timing.latency_s * 1e3, ".", ms=1.5,
                     color="tab:orange", label="loop latency")
        for i, change in enumerate(timing.sample_period_changes):
            when = change.get("effective_time_s") or change["time_s"]
            ax2.axvline(when, color="m", lw=0.8, ls="--",
                        label="$\\Delta t$ change" if i == 0 else None)
            ax.axvline(when, color="m", lw=0.6, ls=":")
            ax2.annotate(f"{change['value'] * 1e3:g} ms", (when, 1.0),
                         xycoords=("data", "axes fraction"), fontsize=7, color="m", ha="left",
                         va="top")
        ax2.set_ylabel("time (ms)")
        ax2.grid(True, lw=0.3)
        if ax2.get_legend_handles_labels()[0]:
            ax2.legend(fontsize=7, loc="upper right", markerscale=4)


def commands_in_force(sample_stamps: np.ndarray, command_stamps: np.ndarray,
                      modes: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mode and ``u`` (K, 2) in force at each sample stamp: the latest command at or before it.

    ``command_stamps``: each command's measurement stamp; before the first command: coarse, 0.
    """
    k = np.asarray(sample_stamps).size
    mode = np.zeros(k, dtype=np.int8)
    held = np.zeros((k, 2))
    if not np.asarray(command_stamps).size:
        return mode, held
    order = np.argsort(command_stamps, kind="stable")
    idx = np.searchsorted(np.asarray(command_stamps)[order], sample_stamps, side="right") - 1
    valid = idx >= 0
    src = order[idx[valid]]
    mode[valid] = np.asarray(modes)[src]
    held[valid] = np.asarray(u, dtype=float).reshape(-1, 2)[src]
    return mode, held


__all__: Sequence[str] = (
    "CSV_COLUMNS", "LoopTiming", "MIN_DWELL_S", "SETTLING_BAND_DEG", "Trajectory",
    "commands_in_force", "finite_or_none", "one_per_instant", "settling_time",
)
