"""What a sweep shows: its table and its figure (:class:`~.sweep.SweepResult`)."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .sweep import SweepResult

#: Columns of :func:`sweep_table`.
TABLE_HEADERS = ["dt (ms)", "role", "converged", "faults", "t_s (s)", "latency p50 (ms)",
                 "period p50 (ms)", "linear ln(rho)/dt (1/s)"]


def _ms(value: float | None) -> float | None:
    return None if value is None else value * 1e3


def faults_text(point: dict[str, Any]) -> str:
    """``-``, or the point's faulted runs by fault, e.g. ``1 plant fault``."""
    faults = point.get("faults") or {}
    if not faults:
        return "-"
    return ", ".join(f"{count} {name}" for name, count in sorted(faults.items()))


def header_text(result: SweepResult) -> str:
    """The line above the table: case, mode, actuation, link, priority, runs and faults."""
    from .commands.run import link_text

    c = result.config
    runs, faulted = result.fault_counts()
    text = (f"flexarm sweep: {c.case}, {c.mode}, actuation {c.actuation or 'default'}, "
            f"link {link_text(result.link())}")
    if c.mode == "realtime":
        text += f", priority {c.priority or 'none'}"
    text += (f" ({result.wall_time_s:.1f} s, {result.executor}); {runs} runs, {faulted} "
             "faulted (counted as not converged, not as diverged)")
    return text


def sweep_table(result: SweepResult) -> tuple[list[list[Any]], list[str]]:
    """One row per point: dt, role, repeats converged, faulted runs, settling time, latency and
    period p50 (ms), the linear loop's growth rate; and the headers."""
    rows = []
    for p in result.points:
        rows.append([p["dt_s"] * 1e3, p.get("role"),
                     f"{p['converged_fraction'] * p['repeats']:.0f}/{p['repeats']}",
                     faults_text(p),
                     p.get("settling_time_s"), _ms(p.get("latency_p50_s")),
                     _ms(p.get("period_p50_s")), p.get("linear_growth_1_s")])
    return rows, list(TABLE_HEADERS)


def plot_sweep(result: SweepResult, path: str | os.PathLike) -> None:
    """Converged fraction, settling time, latency and period per dt; linear growth right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = result.points
    ms = np.array([p["dt_s"] * 1e3 for p in pts])
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7.5), dpi=120, sharex=True)
    ax = axes[0]
    ax.plot(ms, [p["converged_fraction"] for p in pts], "ko-", ms=3, lw=0.8,
            label="converged fraction")
    ax.set_ylabel("converged fraction")
    ax.set_ylim(-0.05, 1.05)
    right = ax.twinx()
    if result.linear_scan is not None:
        dts, growth = result.linear_scan
        right.plot(dts * 1e3, growth, "r-", lw=0.6, label=r"linear $\ln\rho/\Delta t$")
        right.set_yscale("symlog", linthresh=0.01)
    right.set_ylabel(r"linear $\ln\rho/\Delta t$ (1/s)", color="r")
    crit = result.critical_sample_period_s
    if crit is not None:
        for a in axes:
            a.axvline(crit * 1e3, color="g", lw=0.7, ls="--")
    ax.grid(True, lw=0.3)
    ts = [(p["dt_s"] * 1e3, p["settling_time_s"]) for p in pts
          if p.get("settling_time_s") is not None]
    if ts:
        axes[1].plot(*zip(*ts), "bs-", ms=3, lw=0.8)
    axes[1].set_ylabel("settling time (s)")
    axes[1].grid(True, lw=0.3)
    for key, style, label in (("latency_p50_s", "m^-", "latency p50"),
                              ("latency_p99_s", "mv:", "latency p99"),
                              ("period_p50_s", "co-", "period p50")):
        xy = [(p["dt_s"] * 1e3, p[key] * 1e3) for p in pts if p.get(key) is not None]
        if xy:
            axes[2].plot(*zip(*xy), style, ms=3, lw=0.8, label=label)
    axes[2].set_ylabel("ms")
    axes[2].set_xlabel(r"$\Delta t$ (ms)")
    axes[2].grid(True, lw=0.3)
    if axes[2].get_legend_handles_labels()[0]:
        axes[2].legend(fontsize=8)
    else:
        axes[2].text(0.5, 0.5, "no loop timing (offline points)", ha="center",
                     va="center", transform=axes[2].transAxes, color="0.5")
    c = result.config
    link = result.link()
    link_note = "" if link is None else (
        f", link {link['delay_s'] * 1e3:g}/{link['jitter_s'] * 1e3:g} ms "
        f"{link['loss'] * 100:g} %{' netns' if link['netns'] else ''}")
    fig.suptitle(f"{c.case} sweep ({c.mode}, actuation {c.actuation or 'default'}{link_note}): "
                 f"critical {'none' if crit is None else f'{crit * 1e3:.3f} ms'}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
