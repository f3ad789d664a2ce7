"""One closed-loop run of the record: figure rows, sampled rows, coarse-only rows, modes."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from .spec import (
    BANDS_DEG,
    DAMPING,
    ENVELOPE_WINDOW_S,
    PAPER_DAMPING,
    PAPER_FIGURES,
    run_duration,
)


def run_record(result, bands: Sequence[float] = BANDS_DEG) -> dict[str, Any]:
    """The numbers of one closed-loop run (no wall-clock time: the record is deterministic)."""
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
        record["settling_time_by_band_s"] = {f"{band:g}": result.settling(band) for band in bands}
    return record


def _plot_window(result) -> Any:
    """The result cut to the interesting span for the figure (10 s at least, t_s + 5 s)."""
    end = float(result.t[-1])
    if result.settling_time_s is not None:
        end = min(end, max(10.0, 5.0 * math.ceil((result.settling_time_s + 5.0) / 5.0)))
    return result.window(end)


def plot_run(result, path: Path, title: str | None = None) -> None:
    """The paper-style PNG of a run (the trajectory's plot), cut by :func:`_plot_window`."""
    _plot_window(result).plot(path, title=title)


def figure_row(
    case: str,
    damping: float = PAPER_DAMPING,
    initial: str | None = None,
    duration: float | None = None,
) -> tuple[dict[str, Any], Any]:
    """One row of the Figs 6-10 table: the unified run of ``case`` beside the paper's numbers.

    ``damping`` is the plant's beta, the paper's 0 unless given (never the case file's).
    Returns ``(row, result)``; ``row`` has ``case``, ``damping_ratio``, ``initial``,
    ``paper`` (the paper's phi^f, R, t_s), ``ours`` (:func:`run_record` plus ``payload_ratio``).
    """
    from flexarm_observer.simulation import simulate

    from ..cases import load_case

    arm_case, params = load_case(case)
    duration = run_duration(case) if duration is None else float(duration)
    result = simulate(arm_case, params, duration=duration, damping=damping, initial=initial,
                      unified=True)
    ours = run_record(result)
    ours["payload_ratio"] = float(arm_case.model().payload_ratio)
    row = {
        "case": case,
        "loop": "unified",
        "damping_ratio": float(damping),
        "initial": arm_case.initial_deflection if initial is None else initial,
        "paper": PAPER_FIGURES.get(case),
        "ours": ours,
    }
    return row, result


def sampled_row(spec: Mapping[str, Any]) -> tuple[dict[str, Any], Any]:
    """One sampled run of :data:`SAMPLED_RUNS` at the paper's beta = 0: ``(row, result)``."""
    from flexarm_observer.simulation import simulate

    from ..cases import load_case

    result = simulate(
        *load_case(spec["case"]),
        sample_period=spec["dt"],
        duration=run_duration(spec["case"]),
        damping=PAPER_DAMPING,
        variant=spec["variant"],
        unified=False,
    )
    row = {
        "name": spec["name"],
        "case": spec["case"],
        "arm": spec["arm"],
        "paper": spec["paper"],
        "paper_settling_time_s": spec.get("paper_settling_time_s"),
        "damping_ratio": PAPER_DAMPING,
        "ours": run_record(result),
    }
    return row, result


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
    from flexarm_observer.simulation import simulate

    from ..cases import load_case

    arm_case, params = load_case(case)
    result = simulate(
        arm_case,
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
    from flexarm_plant.model import ArmModel

    from ..cases import load_case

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
