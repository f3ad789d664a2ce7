"""Regenerate the paper's figures and every number of ``docs/reproduction.md``. Pure Python, no ROS.

``flexarm reproduce [--out docs] [--quick]`` (:mod:`flexarm_bringup.commands.reproduce`) calls
:func:`reproduce`. It is built only on the library: :func:`flexarm_observer.simulation.simulate`
(the closed loop), :mod:`flexarm_observer.stability` (the linearised sampled loop and the
nonlinear bisection) and the plant's model; nothing here integrates or designs anything itself.

Sections of ``<out>/reproduction.json`` (and what writes the figures in ``<out>/figures``). A
partial run (``quick``, or restricted sections or cases) writes ``reproduction_partial.json``
instead, so it never replaces the full record; its figures are the same as the full run's.

``figures``
    Figs 6-10 in the unified loop (the paper's), deflected start, beta = 0: phi^f, R, switch and
    settling time beside the paper's; ``fig6.png`` .. ``fig10.png``.
``sampling``
    Fig 11 (= Fig 10 at 10 ms), Fig 12 (= Fig 8 at 4 ms), Fig 8 at 5 and 10 ms, each in the
    standard loop (eqs 84-87) and the ``estimator_closed`` loop; ``fig11.png``, ``fig12.png``,
    ``fig11_estimator_closed.png``, ``fig12_estimator_closed.png``, ``fig8_dt5ms*.png``,
    ``fig8_dt10ms*.png``.
``damping``, ``initial``
    Figs 6-10 unified with beta = 0.002; with the undeformed start. Every run record also has
    ``settling_time_by_band_s``: its settling time for other band widths (no new simulation).
``coarse_only``
    coarse control alone, beta = 0.002, unified, 1000 s: settling,
    the envelope of the tip-angle error and its decay; ``coarse_only.png``. Long: skipped by
    ``quick``.
``linear``
    spectral radius of the linearised sampled loop vs dt for every loop variant, beta = 0 and
    0.002: the critical dt and every unstable window; ``stability_figN.png`` (standard and
    estimator_closed). ``quick`` does only those two variants at beta = 0.
``nonlinear``
    the bisected critical dt of the nonlinear loop for every variant (30 s runs, 40 s for Fig 10).
    Long: skipped by ``quick``; a precomputed ``flexarm simulate --find-critical --json`` record
    can be supplied instead (``critical_files``).
``modes``
    plant and observer natural frequencies, the effective damping ratios with beta = 0.002.

:func:`markdown_tables` renders the tables of ``docs/reproduction.md`` from the record (the
products omega_obs * dt_critical included). The output is deterministic (fixed steps, no
randomness, no wall-clock times in the JSON).
"""

from __future__ import annotations

import inspect
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from .output import to_jsonable

#: The paper's reported numbers (``equations.md`` §16; the text of the paper).
PAPER_FIGURES: dict[str, dict[str, Any]] = {
    "fig6": {
        "phi_f_deg": 43.07,
        "payload_ratio": 11.4,
        "settling_time_s": 3.0,
        "settling_text": "about 3 s",
    },
    "fig7": {
        "phi_f_deg": 42.3,
        "payload_ratio": 5.7,
        "settling_time_s": 4.2,
        "settling_text": "4.2 s",
    },
    "fig8": {
        "phi_f_deg": 34.8,
        "payload_ratio": 2.85,
        "settling_time_s": 5.0,
        "settling_text": "5.0 s",
    },
    "fig9": {
        "phi_f_deg": 41.2,
        "payload_ratio": 0.925,
        "settling_time_s": 5.0,
        "settling_text": "5 s",
    },
    "fig10": {
        "phi_f_deg": 34.2,
        "payload_ratio": 0.555,
        "settling_time_s": 20.0,
        "settling_text": "20 s",
    },
}

UNIFIED_CASES = ("fig6", "fig7", "fig8", "fig9", "fig10")

#: The sampled runs: name (also the PNG's stem), case file, dt (s) or None (the case file's),
#: loop variant, the arm it belongs to, and what the paper says about it.
SAMPLED_RUNS: tuple[dict[str, Any], ...] = (
    {
        "name": "fig11",
        "case": "fig11",
        "dt": None,
        "variant": "standard",
        "arm": "fig10",
        "paper": "Fig 11: converges; differences to Fig 10, including the settling time, "
        "'noticeable' (no number)",
    },
    {
        "name": "fig11_estimator_closed",
        "case": "fig11",
        "dt": None,
        "variant": "estimator_closed",
        "arm": "fig10",
        "paper": "as fig11",
    },
    {
        "name": "fig12",
        "case": "fig12",
        "dt": None,
        "variant": "standard",
        "arm": "fig8",
        "paper": "Fig 12: converges, t_s rises from 5 s to 10 s",
        "paper_settling_time_s": 10.0,
    },
    {
        "name": "fig12_estimator_closed",
        "case": "fig12",
        "dt": None,
        "variant": "estimator_closed",
        "arm": "fig8",
        "paper": "as fig12",
        "paper_settling_time_s": 10.0,
    },
    {
        "name": "fig8_dt5ms",
        "case": "fig8",
        "dt": 0.005,
        "variant": "standard",
        "arm": "fig8",
        "paper": "fails to converge",
    },
    {
        "name": "fig8_dt5ms_estimator_closed",
        "case": "fig8",
        "dt": 0.005,
        "variant": "estimator_closed",
        "arm": "fig8",
        "paper": "fails to converge",
    },
    {
        "name": "fig8_dt10ms",
        "case": "fig8",
        "dt": 0.010,
        "variant": "standard",
        "arm": "fig8",
        "paper": "fails to converge",
    },
    {
        "name": "fig8_dt10ms_estimator_closed",
        "case": "fig8",
        "dt": 0.010,
        "variant": "estimator_closed",
        "arm": "fig8",
        "paper": "fails to converge",
    },
)

#: The paper's steel value of beta (eq 92).
DAMPING = 0.002
#: Band widths (deg) of the settling-time sensitivity; 0.1 is the definition used everywhere.
BANDS_DEG = (0.05, 0.1, 0.2, 0.5, 1.0)
#: Coarse control only (beta = 0.002): simulated time (s).
COARSE_ONLY_DURATION = {
    "fig6": 1000.0,
    "fig7": 1000.0,
    "fig8": 1000.0,
    "fig9": 1000.0,
    "fig10": 1000.0,
}
#: Window (s) of the tip-angle error envelope of the coarse-only runs.
ENVELOPE_WINDOW_S = 20.0

LINEAR_VARIANTS = ("standard", "delay_u", "delay_u_delta", "rk4_fine", "estimator_closed")
NONLINEAR_VARIANTS = (
    "standard",
    "delay_u",
    "delay_u_delta",
    "coarse_unheld",
    "rk4_fine",
    "rk4_all",
    "estimator_closed",
)
#: The coarse dt grid (s) of the linear scan: A, B, STEP (``flexarm stability``'s default).
LINEAR_COARSE_GRID = (2e-4, 0.05, 2e-4)
#: Fine grid below the first coarse crossing: step min(pi / (omega_max * LINEAR_FINE_DIVISIONS),
#: LINEAR_FINE_MAX_STEP_S). Undamped, lightly damped plant modes alias into narrow unstable
#: windows (Fig 6: 0.4-5 us wide, growth <= 0.33 1/s, far below the first broad window); a window
#: at least LINEAR_WIDE_WINDOW_S wide always holds two grid points, narrower ones may be missed.
LINEAR_FINE_DIVISIONS = 100
LINEAR_FINE_MAX_STEP_S = 4e-6
#: Unstable windows narrower than this are listed but do not set the critical dt (a sampler's
#: clock is not that exact; they vanish with beta = 0.002).
LINEAR_WIDE_WINDOW_S = 10e-6
#: Extra grid points (s) of the nonlinear bisection when the default grid fails from 1 ms on.
NONLINEAR_LOW_GRID = (2.5e-4, 5e-4, 7.5e-4)
SECTIONS = (
    "figures",
    "sampling",
    "damping",
    "initial",
    "coarse_only",
    "linear",
    "nonlinear",
    "modes",
)
LONG_SECTIONS = ("coarse_only", "nonlinear")


def run_duration(case: str) -> float:
    """Simulated time (s) of a figure run: 30 s, Figs 10/11 40 s (as ``flexarm simulate``)."""
    return 40.0 if case in ("fig10", "fig11") else 30.0


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# -- one run -----------------------------------------------------------------------------------
def run_record(result, bands: Sequence[float] = BANDS_DEG) -> dict[str, Any]:
    """The numbers of one closed-loop run (no wall-clock time: the record is deterministic)."""
    from flexarm_observer.simulation import settling_time

    summary = result.summary_dict()
    summary.pop("wall_time_s")
    record = {
        "variant": result.variant,
        **summary,
        "divergence_reason": result.divergence_reason,
        "duration_s": result.duration_s,
        "max_step_s": result.max_step_s,
        "phi_f_deg": result.extra["phi_f_deg"],
        "theta_f_deg": math.degrees(result.joint_targets[0]),
    }
    if not result.diverged:
        target = result.target_angles
        record["settling_time_by_band_s"] = {
            f"{band:g}": settling_time(result.t, result.theta_tip, result.phi_tip, target, band)
            for band in bands
        }
    return record


def _plot_window(result) -> Any:
    """The result cut to the interesting span for the figure (10 s at least, t_s + 5 s)."""
    end = float(result.t[-1])
    if result.settling_time_s is not None:
        end = min(end, max(10.0, 5.0 * math.ceil((result.settling_time_s + 5.0) / 5.0)))
    keep = result.t <= end + 1e-9
    fields = (
        "t",
        "theta",
        "phi",
        "theta_dot",
        "phi_dot",
        "theta_tip",
        "phi_tip",
        "tip",
        "mode",
        "u",
    )
    return replace(result, **{f: getattr(result, f)[keep] for f in fields})


def plot_run(result, path: Path, title: str | None = None) -> None:
    """The paper-style PNG of a run (the library's plot), cut by :func:`_plot_window`."""
    cut = _plot_window(result)
    if title is not None:
        cut = replace(cut, case=title)
    cut.plot(path)


def figure_row(
    case: str,
    damping: float | None = None,
    initial: str | None = None,
    duration: float | None = None,
) -> tuple[dict[str, Any], Any]:
    """One row of the Figs 6-10 table: the unified run of ``case`` beside the paper's numbers.

    Returns ``(row, result)``; ``row`` has ``case``, ``damping_ratio``, ``initial``,
    ``paper`` (the paper's phi^f, R, t_s), ``ours`` (:func:`run_record` plus ``payload_ratio``).
    """
    from flexarm_observer.simulation import load_case, simulate

    arm_case, _ = load_case(case)
    duration = run_duration(case) if duration is None else float(duration)
    result = simulate(case, duration=duration, damping=damping, initial=initial, unified=True)
    ours = run_record(result)
    ours["payload_ratio"] = float(arm_case.model().payload_ratio)
    row = {
        "case": case,
        "loop": "unified",
        "damping_ratio": float(arm_case.arm.damping_ratio if damping is None else damping),
        "initial": arm_case.initial_deflection if initial is None else initial,
        "paper": PAPER_FIGURES.get(case),
        "ours": ours,
    }
    return row, result


def sampled_row(spec: Mapping[str, Any]) -> tuple[dict[str, Any], Any]:
    """One sampled run of :data:`SAMPLED_RUNS`: ``(row, result)``."""
    from flexarm_observer.simulation import simulate

    result = simulate(
        spec["case"],
        sample_period=spec["dt"],
        duration=run_duration(spec["case"]),
        variant=spec["variant"],
        unified=False,
    )
    row = {
        "name": spec["name"],
        "case": spec["case"],
        "arm": spec["arm"],
        "paper": spec["paper"],
        "paper_settling_time_s": spec.get("paper_settling_time_s"),
        "ours": run_record(result),
    }
    return row, result


# -- coarse control only -----------------------------------------------------------------------
def error_envelope(
    t: np.ndarray,
    theta_tip: np.ndarray,
    phi_tip: np.ndarray,
    target: tuple[float, float],
    window: float = ENVELOPE_WINDOW_S,
) -> tuple[np.ndarray, np.ndarray]:
    """Window centres (s) and the max of max(|theta_tip - theta^t|, |phi_tip - phi^t|) (deg)."""
    err = np.degrees(np.maximum(np.abs(theta_tip - target[0]), np.abs(phi_tip - target[1])))
    edges = np.arange(float(t[0]), float(t[-1]) + 1e-9, window)
    centres, peaks = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (t >= lo) & (t < hi)
        if np.any(inside):
            centres.append(0.5 * (lo + hi))
            peaks.append(float(np.max(err[inside])))
    return np.array(centres), np.array(peaks)


def envelope_decay(centres: np.ndarray, peaks: np.ndarray, band_deg: float = 0.1) -> dict[str, Any]:
    """Least-squares exponential fit of the envelope's second half: rate, extrapolated t_s."""
    half = centres >= 0.5 * centres[-1]
    if np.count_nonzero(half) < 3 or np.any(peaks[half] <= 0):
        return {"decay_rate_1_s": None, "fit_from_s": None, "extrapolated_settling_s": None}
    slope, intercept = np.polyfit(centres[half], np.log(peaks[half]), 1)
    rate = -float(slope)
    extrapolated = None
    if rate > 0:
        extrapolated = float((intercept - math.log(band_deg)) / rate)
    return {
        "decay_rate_1_s": rate,
        "fit_from_s": float(centres[half][0]),
        "extrapolated_settling_s": extrapolated,
    }


def coarse_only_row(
    case: str, duration: float, damping: float = DAMPING
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Coarse control only (``fine_control = False``), unified, with damping."""
    from flexarm_observer.simulation import load_case, simulate

    _, params = load_case(case)
    result = simulate(
        case,
        controller_params=replace(params, fine_control=False),
        duration=duration,
        damping=damping,
        unified=True,
    )
    centres, peaks = error_envelope(
        result.t, result.theta_tip, result.phi_tip, result.target_angles
    )
    record = run_record(result)
    record.pop("settling_time_by_band_s", None)
    row = {
        "case": case,
        "loop": "unified, coarse control only (PD law 68-69, never switches)",
        "damping_ratio": damping,
        "ours": record,
        "envelope_window_s": ENVELOPE_WINDOW_S,
        "envelope_deg": [[float(c), float(p)] for c, p in zip(centres, peaks)],
        "final_envelope_deg": float(peaks[-1]) if len(peaks) else None,
        **envelope_decay(centres, peaks),
    }
    return row, {"t": centres, "peak": peaks}


# -- linearised sampled loop -------------------------------------------------------------------
def _windows(
    crossings: Sequence[Mapping[str, Any]], unstable_at_start: bool
) -> list[list[float | None]]:
    """Unstable intervals ``[start, end]`` (``end`` None: up to the end of the scan)."""
    windows: list[list[float | None]] = []
    start = 0.0 if unstable_at_start else None
    for c in crossings:
        if c["direction"] == "unstable":
            start = c["dt_s"]
        elif start is not None:
            windows.append([start, c["dt_s"]])
            start = None
    if start is not None:
        windows.append([start, None])
    return windows


def linear_critical(
    design,
    variant: str,
    damping: float | None,
    coarse: tuple[float, float, float] = LINEAR_COARSE_GRID,
    divisions: int = LINEAR_FINE_DIVISIONS,
    max_step: float = LINEAR_FINE_MAX_STEP_S,
    wide: float = LINEAR_WIDE_WINDOW_S,
) -> tuple[dict[str, Any], Any, Any]:
    """Critical dt of the linearised loop: the 0.2 ms scan, then a fine scan below its crossing.

    Returns ``(record, coarse_scan, fine_scan)`` (both
    :class:`~flexarm_observer.stability.LinearStability`). On the fine grid (step
    ``min(pi / (divisions * omega_max), max_step)``, ``omega_max`` the plant's top mode) every
    unstable window up to the first coarse crossing is listed (``windows_s``). ``critical_s`` is
    the start of the first window at least ``wide`` long (or open-ended): the boundary;
    ``first_crossing_s`` the first crossing of any window (narrow ones included);
    ``critical_coarse_s`` the first crossing on the 0.2 ms grid alone.
    """
    from flexarm_observer.stability import scan_linear

    a, b, step = coarse
    count = int(math.floor((b - a) / step + 1e-9)) + 1
    coarse_scan = scan_linear(design, a + step * np.arange(count), variant, damping)
    omega_max = float(np.max(design.arm_case.model().natural_frequencies))
    fine_step = min(math.pi / (divisions * omega_max), max_step)
    upper = coarse_scan.critical_sample_period
    upper = b if upper is None else min(b, upper + step)
    fine_count = int(math.floor((upper - a) / fine_step)) + 1
    fine_scan = scan_linear(design, a + fine_step * np.arange(fine_count), variant, damping)
    windows = _windows(fine_scan.crossings, bool(fine_scan.growth[0] > fine_scan.threshold))
    critical = None
    narrow = []
    for lo, hi in windows:
        if hi is None or hi - lo >= wide:
            critical = lo
            break
        narrow.append([lo, hi])
    if critical is None and coarse_scan.critical_sample_period is not None:
        # only narrow windows up to the end of the fine grid (not met in the paper's cases)
        critical = coarse_scan.critical_sample_period
    peak_narrow = None
    if narrow:
        mask = np.zeros(len(fine_scan.dts), dtype=bool)
        for lo, hi in narrow:
            mask |= (fine_scan.dts >= lo) & (fine_scan.dts <= hi)
        peak_narrow = float(np.max(fine_scan.growth[mask])) if np.any(mask) else None
    record = {
        "variant": variant,
        "damping_ratio": coarse_scan.damping,
        "critical_s": critical,
        "first_crossing_s": windows[0][0] if windows else None,
        "critical_coarse_s": coarse_scan.critical_sample_period,
        "narrow_windows_s": narrow,
        "narrow_windows_max_growth_1_s": peak_narrow,
        "windows_s": windows,
        "crossings_coarse": coarse_scan.crossings,
        "continuous_max_real_1_s": coarse_scan.continuous_max_real,
        "growth_at_smallest_dt_1_s": float(coarse_scan.growth[0]),
        "fine_step_s": fine_step,
        "fine_points": int(fine_count),
        "coarse_grid_s": list(coarse),
        "wide_window_s": wide,
        "criterion": f"ln(rho)/dt > {coarse_scan.threshold:g} 1/s",
    }
    return record, coarse_scan, fine_scan


def plot_stability(
    case: str, scans: Mapping[str, tuple[Any, Any]], path: Path, marks: Sequence[float] = ()
) -> None:
    """Spectral radius and growth rate vs dt of several variants (coarse and fine grids merged)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {
        "standard": ("k", "standard (84)-(87)"),
        "estimator_closed": ("r", "estimator_closed"),
    }
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7.5, 6.2), dpi=120, sharex=True)
    threshold = None
    for variant, (coarse, fine) in scans.items():
        color, label = styles.get(variant, ("b", variant))
        dts = np.concatenate([coarse.dts, fine.dts])
        rho = np.concatenate([coarse.radii, fine.radii])
        growth = np.concatenate([coarse.growth, fine.growth])
        order = np.argsort(dts, kind="stable")
        ax1.plot(dts[order] * 1e3, rho[order], "-", color=color, lw=0.7, label=label)
        ax2.plot(dts[order] * 1e3, growth[order], "-", color=color, lw=0.7, label=label)
        crit = fine.critical_sample_period
        if crit is not None:
            for ax in (ax1, ax2):
                ax.axvline(crit * 1e3, color=color, lw=0.7, ls="--")
        threshold = coarse.threshold
    for mark in marks:
        for ax in (ax1, ax2):
            ax.axvline(mark * 1e3, color="0.5", lw=0.6, ls=":")
    ax1.axhline(1.0, color="0.3", lw=0.5, ls=":")
    ax1.set_ylabel(r"spectral radius $\rho$")
    top = max(float(np.max(c.radii)) for c, _ in scans.values())
    ax1.set_ylim(0.95, min(max(1.2, 1.02 * top), 3.0))
    ax1.grid(True, lw=0.3)
    ax1.legend(fontsize=8, loc="upper left")
    if threshold is not None:
        ax2.axhline(threshold, color="g", lw=0.6, ls=":", label=f"threshold {threshold:g} 1/s")
    ax2.set_yscale("symlog", linthresh=0.01)
    ax2.set_ylabel(r"$\ln\rho/\Delta t$ (1/s)")
    ax2.set_xlabel(r"$\Delta t$ (ms)   (dashed: critical; dotted: the paper's $\Delta t$)")
    ax2.grid(True, lw=0.3)
    ax2.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{case}: linearised sampled loop, $\\beta$ = 0")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_coarse_only(envelopes: Mapping[str, Mapping[str, np.ndarray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.6), dpi=120)
    for case, env in envelopes.items():
        ax.semilogy(env["t"], env["peak"], "-", marker=".", ms=3, lw=0.8, label=case)
    ax.axhline(0.1, color="g", lw=0.7, ls="--", label=r"0.1$^\circ$ band")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"max tip-angle error per {ENVELOPE_WINDOW_S:g} s (deg)")
    ax.set_title(rf"Coarse control only, $\beta$ = {DAMPING:g} (unified loop)")
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# -- modes ---------------------------------------------------------------------------------------
def modes_row(case: str, damping: float = DAMPING) -> dict[str, Any]:
    """Natural frequencies of plant and observer; effective damping ratios with ``damping``.

    The damping matrix (eq 92) is built on the beam-only mass while the payload dominates the
    fundamental, so the fundamental's ratio is well below ``beta``: eigenvalues of
    ``[[0, I], [-m^-1 K, -m^-1 D]]`` (full mass), ratio ``-Re(lambda) / |lambda|``.
    """
    from flexarm_observer.simulation import load_case
    from flexarm_plant.model import ArmModel

    arm_case, _ = load_case(case)
    plant = arm_case.model()
    observer = arm_case.model(4)
    damped = ArmModel(replace(arm_case.arm, damping_ratio=float(damping)))
    n = damped.n
    system = np.zeros((2 * n, 2 * n))
    system[:n, n:] = np.eye(n)
    system[n:, :n] = -damped.stiffness_over_mass
    system[n:, n:] = -damped.damping_over_mass
    eig = np.linalg.eigvals(system)
    eig = eig[eig.imag > 0]
    eig = eig[np.argsort(np.abs(eig))]
    ratios = (-eig.real / np.abs(eig)).tolist()
    return {
        "case": case,
        "plant_omega_rad_s": [float(w) for w in plant.natural_frequencies],
        "observer_omega_rad_s": [float(w) for w in observer.natural_frequencies],
        "observer_elements": observer.n,
        "damping_ratio": float(damping),
        "effective_damping_fundamental": float(ratios[0]),
        "effective_damping_top": float(ratios[-1]),
    }


# -- the whole -----------------------------------------------------------------------------------
def _load_critical_file(path: str | os.PathLike) -> dict[str, Any]:
    with open(path, encoding="utf-8") as handle:
        record = json.load(handle)
    for key in ("case", "variant", "critical_sample_period_s", "scan"):
        if key not in record:
            raise ValueError(
                f"{path}: not a `flexarm simulate --find-critical --json` record (no {key!r})"
            )
    return record


def _summarise_critical(record: Mapping[str, Any]) -> dict[str, Any]:
    """Add the grid points that failed (the boundary need not be monotone)."""
    out = dict(record)
    scan = sorted(record["scan"], key=lambda s: s["dt_s"])
    out["failed_dt_s"] = [s["dt_s"] for s in scan if not s["converged"]]
    out["converged_dt_s"] = [s["dt_s"] for s in scan if s["converged"]]
    crit = record["critical_sample_period_s"]
    out["converged_above_critical_s"] = [
        s["dt_s"] for s in scan if crit is not None and s["converged"] and s["dt_s"] > crit
    ]
    return out


def record_name(quick: bool, sections: Iterable[str] | None, cases: Iterable[str] | None) -> str:
    """``reproduction.json`` for the full run, ``reproduction_partial.json`` otherwise."""
    full = not quick and sections is None and cases is None
    return "reproduction.json" if full else "reproduction_partial.json"


def reproduce(
    out: str | os.PathLike = "docs",
    quick: bool = False,
    sections: Iterable[str] | None = None,
    cases: Iterable[str] | None = None,
    critical_files: Iterable[str | os.PathLike] = (),
    log: Callable[[str], None] = _log,
) -> dict[str, Any]:
    """Run the selected sections, write ``<out>/figures/*.png`` and the JSON record.

    The record goes to ``<out>/`` :func:`record_name` (``reproduction.json`` only for the full
    run).

    ``quick`` skips :data:`LONG_SECTIONS` and restricts the linear section to the plotted
    variants at beta = 0. ``sections`` / ``cases`` restrict the work (default: all of
    :data:`SECTIONS` / :data:`UNIFIED_CASES`; the sampled runs belong to the arm they use).
    ``critical_files``: ``flexarm simulate --find-critical --json`` records used instead of
    rerunning those (case, variant) bisections. Returns the JSON record (also written).
    """
    from flexarm_observer.controller import ControllerDesign
    from flexarm_observer.simulation import (
        DIVERGENCE_ANGLE_DEG,
        DIVERGENCE_DEFLECTION,
        MIN_DWELL_S,
        SETTLING_BAND_DEG,
        load_case,
    )
    from flexarm_observer.stability import GROWTH_THRESHOLD, find_critical_sample_period

    out = Path(out)
    record_file = out / record_name(quick, sections, cases)
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    selected = list(SECTIONS if sections is None else sections)
    unknown = [s for s in selected if s not in SECTIONS]
    if unknown:
        raise ValueError(f"unknown section(s) {unknown}; known: {', '.join(SECTIONS)}")
    chosen = list(UNIFIED_CASES if cases is None else cases)
    bad = [c for c in chosen if c not in UNIFIED_CASES]
    if bad:
        raise ValueError(f"unknown case(s) {bad}; known: {', '.join(UNIFIED_CASES)}")
    provided: dict[tuple[str, str], dict[str, Any]] = {}
    for path in critical_files:
        record = _load_critical_file(path)
        record["source"] = f"precomputed file {Path(path).name}"
        provided[(record["case"], record["variant"])] = record

    data: dict[str, Any] = {
        "generator": "flexarm reproduce" + (" --quick" if quick else ""),
        "complete": record_file.name == "reproduction.json",
        "definitions": {
            "settling_time": (
                f"last instant either tip angle (eqs 94-95) is outside the "
                f"{SETTLING_BAND_DEG:g} deg band around its target, then inside to the end "
                f"for at least {MIN_DWELL_S:g} s (flexarm_observer.simulation)"
            ),
            "settling_band_deg": SETTLING_BAND_DEG,
            "min_dwell_s": MIN_DWELL_S,
            "divergence": (
                f"non-finite state, tip deflection above {DIVERGENCE_DEFLECTION:g} arm lengths, "
                f"or a joint-angle error above {DIVERGENCE_ANGLE_DEG:g} deg"
            ),
            "converged": "settled in the band within the run (30 s; 40 s for Figs 10/11)",
            "linear_growth_threshold_1_s": GROWTH_THRESHOLD,
            "linear_fine_grid": (
                f"step min(pi / ({LINEAR_FINE_DIVISIONS} omega_max), {LINEAR_FINE_MAX_STEP_S:g} s)"
                f" (omega_max: the plant's top mode), from {LINEAR_COARSE_GRID[0]:g} s to one "
                "coarse step past the first crossing on the 0.2 ms grid"
            ),
            "linear_critical": (
                f"start of the first unstable window at least {LINEAR_WIDE_WINDOW_S:g} s wide; "
                "narrower windows are listed (narrow_windows_s)"
            ),
        },
        "sections": {},
    }
    status = data["sections"]

    def save() -> dict[str, Any]:
        """Write the record as it stands (after every section: a long run keeps its parts)."""
        record = to_jsonable(data)
        with open(record_file, "w", encoding="utf-8") as handle:
            json.dump(record, handle, indent=1)
            handle.write("\n")
        return record

    def skipped(section: str) -> bool:
        save()
        if section not in selected:
            return True
        if quick and section in LONG_SECTIONS:
            status[section] = "skipped (--quick)"
            log(f"[{section}] skipped (--quick)")
            return True
        status[section] = "done"
        return False

    start_all = time.perf_counter()
    if not skipped("figures"):
        rows = []
        for case in chosen:
            t0 = time.perf_counter()
            row, result = figure_row(case)
            plot_run(result, figures / f"{case}.png")
            row["figure"] = f"figures/{case}.png"
            rows.append(row)
            log(
                f"[figures] {case}: t_s {row['ours']['settling_time_s']} "
                f"({time.perf_counter() - t0:.1f} s)"
            )
        data["figures"] = rows

    if not skipped("sampling"):
        rows = []
        for spec in SAMPLED_RUNS:
            if spec["arm"] not in chosen:
                continue
            t0 = time.perf_counter()
            row, result = sampled_row(spec)
            label = (
                spec["name"]
                if spec["variant"] == "standard"
                else (f"{spec['name'].replace('_estimator_closed', '')} (estimator_closed)")
            )
            plot_run(result, figures / f"{spec['name']}.png", title=label)
            row["figure"] = f"figures/{spec['name']}.png"
            rows.append(row)
            log(
                f"[sampling] {spec['name']}: converged {row['ours']['converged']}, t_s "
                f"{row['ours']['settling_time_s']} ({time.perf_counter() - t0:.1f} s)"
            )
        data["sampling"] = rows

    for section, kwargs in (
        ("damping", {"damping": DAMPING}),
        ("initial", {"initial": "undeformed"}),
    ):
        if skipped(section):
            continue
        rows = []
        for case in chosen:
            t0 = time.perf_counter()
            row, _ = figure_row(case, **kwargs)
            rows.append(row)
            log(
                f"[{section}] {case}: t_s {row['ours']['settling_time_s']} "
                f"({time.perf_counter() - t0:.1f} s)"
            )
        data[section] = rows

    if not skipped("coarse_only"):
        rows, envelopes = [], {}
        for case in chosen:
            t0 = time.perf_counter()
            row, env = coarse_only_row(case, COARSE_ONLY_DURATION[case])
            rows.append(row)
            envelopes[case] = env
            log(
                f"[coarse_only] {case}: converged {row['ours']['converged']}, t_s "
                f"{row['ours']['settling_time_s']}, final envelope {row['final_envelope_deg']:.3g}"
                f" deg ({time.perf_counter() - t0:.1f} s)"
            )
        plot_coarse_only(envelopes, figures / "coarse_only.png")
        data["coarse_only"] = {"figure": "figures/coarse_only.png", "rows": rows}

    if not skipped("modes"):
        data["modes"] = [modes_row(case) for case in chosen]

    if not skipped("linear"):
        variants = ("standard", "estimator_closed") if quick else LINEAR_VARIANTS
        dampings = (0.0,) if quick else (0.0, DAMPING)
        marks = {"fig8": (0.004, 0.005, 0.010), "fig10": (0.010,)}
        rows = []
        for case in chosen:
            arm_case, params = load_case(case)
            design = ControllerDesign.from_case(arm_case, params)
            plotted = {}
            for beta in dampings:
                for variant in variants:
                    t0 = time.perf_counter()
                    record, coarse_scan, fine_scan = linear_critical(design, variant, beta)
                    record["case"] = case
                    if beta == 0.0 and variant in ("standard", "estimator_closed"):
                        plotted[variant] = (coarse_scan, fine_scan)
                        record["scan_coarse"] = [
                            [float(d), float(r)] for d, r in zip(coarse_scan.dts, coarse_scan.radii)
                        ]
                    rows.append(record)
                    log(
                        f"[linear] {case} {variant} beta={beta:g}: critical "
                        f"{record['critical_s']} ({time.perf_counter() - t0:.1f} s)"
                    )
            plot_stability(case, plotted, figures / f"stability_{case}.png", marks.get(case, ()))
        data["linear"] = {"figures": [f"figures/stability_{c}.png" for c in chosen], "rows": rows}

    if not skipped("nonlinear"):
        default_grid = inspect.signature(find_critical_sample_period).parameters["grid"].default
        rows = []
        for case in chosen:
            for variant in NONLINEAR_VARIANTS:
                t0 = time.perf_counter()
                if (case, variant) in provided:
                    record = provided[(case, variant)]
                else:
                    # diverging runs overflow before the divergence test stops them: quiet
                    with np.errstate(over="ignore", invalid="ignore"):
                        record = find_critical_sample_period(
                            case, variant=variant, duration=run_duration(case)
                        ).to_dict()
                        record["source"] = "computed"
                        if record["last_converged_s"] is None:  # fails on the whole default grid
                            grid = NONLINEAR_LOW_GRID + tuple(default_grid)
                            record = find_critical_sample_period(
                                case, variant=variant, duration=run_duration(case), grid=grid
                            ).to_dict()
                            record["source"] = "computed (grid extended below 1 ms)"
                record["duration_s"] = run_duration(case)
                rows.append(_summarise_critical(record))
                log(
                    f"[nonlinear] {case} {variant}: critical "
                    f"{record['critical_sample_period_s']} ({record['source']}, "
                    f"{time.perf_counter() - t0:.1f} s)"
                )
        data["nonlinear"] = rows

    log(f"reproduce: {time.perf_counter() - start_all:.1f} s")
    return save()


# -- the tables of docs/reproduction.md, from the JSON -------------------------------------------
def _f(value: Any, digits: int = 2, unit: str = "") -> str:
    if value is None:
        return "—"
    return f"{value:.{digits}f}{unit}"


def _e(row: Mapping[str, Any] | None, key: str) -> str:
    return "—" if row is None or row.get(key) is None else f"{row[key]:+.2e}"


def _all_windows(row: Mapping[str, Any]) -> list[list[float | None]]:
    """Every unstable window of a linear record: the fine grid's, then the coarse grid's beyond."""
    fine = [list(w) for w in row["windows_s"]]
    if fine and fine[-1][1] is None:
        fine.pop()  # the fine grid ended inside it: the coarse list has its end
    end = max((w[1] for w in fine), default=-1.0)
    return fine + [w for w in _windows(row["crossings_coarse"], False) if w[0] > end]


def _span(window: Sequence[float | None]) -> str:
    lo, hi = window
    return f"{_ms(lo, 3)}–{_ms(hi, 3)}" if hi is not None else f"{_ms(lo, 3)}–50+"


def _ms(value: Any, digits: int = 2) -> str:
    return "—" if value is None else f"{value * 1e3:.{digits}f}"


def markdown_tables(data: Mapping[str, Any]) -> str:
    """The tables of ``docs/reproduction.md`` rendered from a ``reproduction.json`` record."""
    lines: list[str] = []
    add = lines.append
    if "figures" in data:
        add(
            "| Fig | φ^f paper | φ^f ours | R paper | R ours | switch ours (s) | t_s paper | "
            "t_s ours (s) |"
        )
        add("|---|---|---|---|---|---|---|---|")
        for row in data["figures"]:
            p, o = row["paper"], row["ours"]
            add(
                f"| {row['case'][3:]} | {p['phi_f_deg']:g}° | {o['phi_f_deg']:.2f}° | "
                f"{p['payload_ratio']:g} | {o['payload_ratio']:.3g} | "
                f"{_f(o['switch_time_s'], 3)} | "
                f"{p['settling_text']} | {_f(o['settling_time_s'])} |"
            )
        add("")
    if "sampling" in data:
        add("| run | case file | Δt (ms) | loop | paper | converged | switch (s) | t_s ours (s) |")
        add("|---|---|---|---|---|---|---|---|")
        for row in data["sampling"]:
            o = row["ours"]
            state = (
                "yes" if o["converged"] else ("diverged" if o["diverged"] else "no (not settled)")
            )
            add(
                f"| {row['name']} | {row['case']} | {o['sample_period_s'] * 1e3:g} | "
                f"{o['variant']} | {row['paper']} | {state} | {_f(o['switch_time_s'], 3)} | "
                f"{_f(o['settling_time_s'])} |"
            )
        add("")
    if "figures" in data and ("damping" in data or "initial" in data):
        add("| Fig | t_s paper | β = 0, deflected | β = 0.002, deflected | β = 0, undeformed |")
        add("|---|---|---|---|---|")
        damped = {r["case"]: r for r in data.get("damping", [])}
        undeformed = {r["case"]: r for r in data.get("initial", [])}
        for row in data["figures"]:
            c = row["case"]
            add(
                f"| {c[3:]} | {row['paper']['settling_text']} | "
                f"{_f(row['ours']['settling_time_s'])} | "
                f"{_f(damped.get(c, {}).get('ours', {}).get('settling_time_s'))} | "
                f"{_f(undeformed.get(c, {}).get('ours', {}).get('settling_time_s'))} |"
            )
        add("")
    if "figures" in data:
        add("| Fig | " + " | ".join(f"{b:g}°" for b in BANDS_DEG) + " |")
        add("|---|" + "---|" * len(BANDS_DEG))
        for row in data["figures"]:
            bands = row["ours"].get("settling_time_by_band_s", {})
            add(
                f"| {row['case'][3:]} | "
                + " | ".join(_f(bands.get(f"{b:g}")) for b in BANDS_DEG)
                + " |"
            )
        add("")
    coarse = data.get("coarse_only")
    if isinstance(coarse, Mapping):
        modes = {r["case"]: r for r in data.get("modes", [])}
        add(
            "| Fig | simulated (s) | settled | t_s (s) | envelope at end (°) | decay rate (1/s) "
            "| ζ_eff·ω_1 (1/s) | extrapolated t_s (s) |"
        )
        add("|---|---|---|---|---|---|---|---|")
        for row in coarse["rows"]:
            o = row["ours"]
            m = modes.get(row["case"])
            zw = (
                None
                if m is None
                else m["effective_damping_fundamental"] * m["plant_omega_rad_s"][0]
            )
            add(
                f"| {row['case'][3:]} | {o['duration_s']:g} | {'yes' if o['converged'] else 'no'} "
                f"| {_f(o['settling_time_s'], 0)} | {_f(row['final_envelope_deg'], 3)} | "
                f"{_f(row['decay_rate_1_s'], 5)} | {_f(zw, 5)} | "
                f"{_f(row['extrapolated_settling_s'], 0)} |"
            )
        add("")
    if "modes" in data:
        add(
            "| Fig | plant ω_1 (rad/s) | plant ω_max | observer ω (rad/s) | ζ_eff fundamental "
            "(β = 0.002) | ζ_eff top |"
        )
        add("|---|---|---|---|---|---|")
        for row in data["modes"]:
            obs = ", ".join(f"{w:.1f}" for w in row["observer_omega_rad_s"])
            add(
                f"| {row['case'][3:]} | {row['plant_omega_rad_s'][0]:.3f} | "
                f"{row['plant_omega_rad_s'][-1]:.0f} | {obs} | "
                f"{row['effective_damping_fundamental']:.2e} | {row['effective_damping_top']:.2e} |"
            )
        add("")
    linear = data.get("linear")
    nonlinear = data.get("nonlinear")
    if isinstance(linear, Mapping) or isinstance(nonlinear, list):
        lin = {}
        if isinstance(linear, Mapping):
            lin = {(r["case"], r["variant"], r["damping_ratio"]): r for r in linear["rows"]}
        nl = {}
        if isinstance(nonlinear, list):
            nl = {(r["case"], r["variant"]): r for r in nonlinear}
        cases = sorted({k[0] for k in lin} | {k[0] for k in nl}, key=lambda c: int(c[3:]))
        add("Linear (ms, β = 0 / β = 0.002; * narrower unstable windows below, see the text):")
        add("")
        add("| Fig | " + " | ".join(LINEAR_VARIANTS) + " |")
        add("|---|" + "---|" * len(LINEAR_VARIANTS))
        for c in cases:
            cells = []
            for v in LINEAR_VARIANTS:
                parts = []
                for beta in (0.0, DAMPING):
                    r = lin.get((c, v, beta))
                    if r is None:
                        parts.append("·")
                        continue
                    star = "*" if r["narrow_windows_s"] else ""
                    parts.append(
                        _ms(r["critical_s"]) + star if r["critical_s"] is not None else "none ≤ 50"
                    )
                cells.append(" / ".join(parts))
            add(f"| {c[3:]} | " + " | ".join(cells) + " |")
        add("")
        add("Nonlinear (ms, β = 0, bisection to 0.1 ms; † the failing set is not an interval):")
        add("")
        add("| Fig | " + " | ".join(NONLINEAR_VARIANTS) + " |")
        add("|---|" + "---|" * len(NONLINEAR_VARIANTS))
        for c in cases:
            cells = []
            for v in NONLINEAR_VARIANTS:
                r = nl.get((c, v))
                if r is None:
                    cells.append("·")
                elif r["critical_sample_period_s"] is None:
                    cells.append("none ≤ 50")
                else:
                    dagger = "†" if r["converged_above_critical_s"] else ""
                    cells.append(_ms(r["critical_sample_period_s"], 3) + dagger)
            add(f"| {c[3:]} | " + " | ".join(cells) + " |")
        add("")
        if lin:
            add(
                "| Fig | continuous loop max Re λ, β = 0 (1/s) | β = 0.002 | "
                "ln ρ/Δt at Δt = 0.2 ms, standard, β = 0 (1/s) |"
            )
            add("|---|---|---|---|")
            for c in cases:
                r0, r2 = lin.get((c, "standard", 0.0)), lin.get((c, "standard", DAMPING))
                add(
                    f"| {c[3:]} | {_e(r0, 'continuous_max_real_1_s')} | "
                    f"{_e(r2, 'continuous_max_real_1_s')} | {_e(r0, 'growth_at_smallest_dt_1_s')} |"
                )
            add("")
        if nl:
            add(
                "The paper's sampling findings beside each loop (nonlinear runs of the bisection "
                "scans; t_s in s, 'fails' = not settled, 'div' = diverged):"
            )
            add("")
            add(
                "| loop | Fig 8 @ 10 ms (paper: fails) | Fig 8 @ 5 ms (paper: fails) | "
                "Fig 8 @ 4 ms (paper: t_s 10 s) | Fig 10 @ 10 ms (paper: t_s 'noticeably' "
                "different) |"
            )
            add("|---|---|---|---|---|")
            unified = {r["case"]: r["ours"]["settling_time_s"] for r in data.get("figures", [])}

            def at(case: str, variant: str, dt: float) -> str:
                r = nl.get((case, variant))
                if r is None:
                    return "·"
                for point in r["scan"]:
                    if abs(point["dt_s"] - dt) < 1e-9:
                        if point["converged"]:
                            return _f(point["settling_time_s"])
                        return "div" if point["diverged"] else "fails"
                return "·"

            add(
                f"| unified (reference) | {_f(unified.get('fig8'))} | {_f(unified.get('fig8'))} "
                f"| {_f(unified.get('fig8'))} | {_f(unified.get('fig10'))} |"
            )
            for v in NONLINEAR_VARIANTS:
                add(
                    f"| {v} | {at('fig8', v, 0.010)} | {at('fig8', v, 0.005)} | "
                    f"{at('fig8', v, 0.004)} | {at('fig10', v, 0.010)} |"
                )
            add("")
        std_rows = [lin[(c, "standard", 0.0)] for c in cases if (c, "standard", 0.0) in lin]
        if std_rows:
            add("Unstable windows of the linearised standard loop, β = 0, up to 50 ms (ms):")
            add("")
            for r in std_rows:
                add(f"* Fig {r['case'][3:]}: " + ", ".join(_span(w) for w in _all_windows(r)))
            add("")
        notes = [r for r in lin.values() if r["narrow_windows_s"]]
        if notes:
            add("Narrow unstable windows below the critical Δt (fine grid; ms):")
            add("")
            for r in sorted(notes, key=lambda r: (int(r["case"][3:]), r["damping_ratio"])):
                spans = ", ".join(f"{_ms(a, 3)}–{_ms(b, 3)}" for a, b in r["narrow_windows_s"])
                add(
                    f"* Fig {r['case'][3:]} {r['variant']} β = {r['damping_ratio']:g}: {spans} "
                    f"(max growth {_f(r['narrow_windows_max_growth_1_s'], 2)} 1/s; fine step "
                    f"{r['fine_step_s'] * 1e6:.2f} µs)"
                )
            add("")
        odd = [r for r in nl.values() if r["converged_above_critical_s"]]
        if odd:
            add("Non-monotone nonlinear boundaries (ms):")
            add("")
            for r in odd:
                failed = ", ".join(_ms(d, 3) for d in r["failed_dt_s"])
                again = ", ".join(_ms(d, 3) for d in r["converged_above_critical_s"])
                add(
                    f"* Fig {r['case'][3:]} {r['variant']}: fails at {failed}; converges again "
                    f"at {again}"
                )
            add("")
        modes = {r["case"]: r for r in data.get("modes", [])}
        if modes:
            add(
                "| Fig | observer ω_max (rad/s) | Δt_c estimator_closed linear (ms) | ω·Δt_c | "
                "Δt_c estimator_closed nonlinear (ms) | ω·Δt_c | Δt_c standard nonlinear (ms) "
                "| ω·Δt_c | Δt_c rk4_fine linear (ms) | ω·Δt_c |"
            )
            add("|---|---|---|---|---|---|---|---|---|---|")
            for c in cases:
                if c not in modes:
                    continue
                w = modes[c]["observer_omega_rad_s"][-1]
                lin_c = lin.get((c, "estimator_closed", 0.0), {}).get("critical_s")
                nl_c = nl.get((c, "estimator_closed"), {}).get("critical_sample_period_s")
                std_c = nl.get((c, "standard"), {}).get("critical_sample_period_s")
                rk4_c = lin.get((c, "rk4_fine", 0.0), {}).get("critical_s")

                def product(dt, w=w):
                    return "—" if dt is None else f"{w * dt:.2f}"

                add(
                    f"| {c[3:]} | {w:.1f} | {_ms(lin_c)} | {product(lin_c)} | {_ms(nl_c, 3)} | "
                    f"{product(nl_c)} | {_ms(std_c, 3)} | {product(std_c)} | {_ms(rk4_c)} | "
                    f"{product(rk4_c)} |"
                )
            add("")
    return "\n".join(lines)


__all__ = [
    "BANDS_DEG",
    "COARSE_ONLY_DURATION",
    "DAMPING",
    "LINEAR_VARIANTS",
    "NONLINEAR_VARIANTS",
    "PAPER_FIGURES",
    "SAMPLED_RUNS",
    "SECTIONS",
    "UNIFIED_CASES",
    "coarse_only_row",
    "envelope_decay",
    "error_envelope",
    "figure_row",
    "linear_critical",
    "markdown_tables",
    "modes_row",
    "reproduce",
    "run_duration",
    "run_record",
    "sampled_row",
]
