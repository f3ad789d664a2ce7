"""The linearised sampled loop's critical dt (fine scan below the first crossing) and its plot."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .spec import (
    LINEAR_COARSE_GRID,
    LINEAR_FINE_DIVISIONS,
    LINEAR_FINE_MAX_STEP_S,
    LINEAR_WIDE_WINDOW_S,
)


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
