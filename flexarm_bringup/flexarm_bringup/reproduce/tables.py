"""The tables of ``docs/reproduction.md``, printed from a ``reproduction.json`` record.

Each table is one small function that appends its lines; :func:`markdown_tables` calls them in
the document's order. Nothing here computes a number that is not in the record (the products
``omega_obs * dt_critical`` aside).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from .linear import _windows
from .spec import BANDS_DEG, DAMPING, LINEAR_VARIANTS, NONLINEAR_VARIANTS

Add = Callable[[str], None]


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


def _figures_table(data: Mapping[str, Any], add: Add) -> None:
    """Figs 6-10 beside the paper."""
    if "figures" not in data:
        return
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


def _sampling_table(data: Mapping[str, Any], add: Add) -> None:
    """The sampled runs."""
    if "sampling" not in data:
        return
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


def _variations_table(data: Mapping[str, Any], add: Add) -> None:
    """Settling time with damping and with the undeformed start."""
    if not ("figures" in data and ("damping" in data or "initial" in data)):
        return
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


def _bands_table(data: Mapping[str, Any], add: Add) -> None:
    """Settling time by band width."""
    if "figures" not in data:
        return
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


def _coarse_only_table(data: Mapping[str, Any], add: Add) -> None:
    """Coarse control only."""
    coarse = data.get("coarse_only")
    if not isinstance(coarse, Mapping):
        return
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


def _modes_table(data: Mapping[str, Any], add: Add) -> None:
    """Natural frequencies and effective damping."""
    if "modes" not in data:
        return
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


def _critical_tables(lin, nl, cases, add: Add) -> None:
    """The linear and the nonlinear critical Δt per variant."""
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


def _growth_table(data: Mapping[str, Any], lin, nl, cases, add: Add) -> None:
    """Continuous-loop growth and the growth at the smallest Δt."""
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


def _paper_findings_table(data: Mapping[str, Any], lin, nl, cases, add: Add) -> None:
    """The paper's sampling findings beside each loop."""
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


def _windows_list(data: Mapping[str, Any], lin, nl, cases, add: Add) -> None:
    """Unstable windows of the standard loop."""
    std_rows = [lin[(c, "standard", 0.0)] for c in cases if (c, "standard", 0.0) in lin]
    if std_rows:
        add("Unstable windows of the linearised standard loop, β = 0, up to 50 ms (ms):")
        add("")
        for r in std_rows:
            add(f"* Fig {r['case'][3:]}: " + ", ".join(_span(w) for w in _all_windows(r)))
        add("")


def _narrow_windows_list(data: Mapping[str, Any], lin, nl, cases, add: Add) -> None:
    """Narrow unstable windows below the critical Δt."""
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


def _non_monotone_list(data: Mapping[str, Any], lin, nl, cases, add: Add) -> None:
    """Non-monotone nonlinear boundaries."""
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


def _products_table(data: Mapping[str, Any], lin, nl, cases, add: Add) -> None:
    """Observer frequency times the critical Δt."""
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


def _stability_tables(data: Mapping[str, Any], add: Add) -> None:
    """Every table of the linear and nonlinear sections."""
    linear = data.get("linear")
    nonlinear = data.get("nonlinear")
    if not (isinstance(linear, Mapping) or isinstance(nonlinear, list)):
        return
    lin = {}
    if isinstance(linear, Mapping):
        lin = {(r["case"], r["variant"], r["damping_ratio"]): r for r in linear["rows"]}
    nl = {}
    if isinstance(nonlinear, list):
        nl = {(r["case"], r["variant"]): r for r in nonlinear}
    cases = sorted({k[0] for k in lin} | {k[0] for k in nl}, key=lambda c: int(c[3:]))
    _critical_tables(lin, nl, cases, add)
    _growth_table(data, lin, nl, cases, add)
    _paper_findings_table(data, lin, nl, cases, add)
    _windows_list(data, lin, nl, cases, add)
    _narrow_windows_list(data, lin, nl, cases, add)
    _non_monotone_list(data, lin, nl, cases, add)
    _products_table(data, lin, nl, cases, add)


#: The tables in the order of docs/reproduction.md.
TABLES: tuple[Callable[[Mapping[str, Any], Add], None], ...] = (
    _figures_table,
    _sampling_table,
    _variations_table,
    _bands_table,
    _coarse_only_table,
    _modes_table,
    _stability_tables,
)


def markdown_tables(data: Mapping[str, Any]) -> str:
    """The tables of ``docs/reproduction.md`` rendered from a ``reproduction.json`` record."""
    lines: list[str] = []
    for table in TABLES:
        table(data, lines.append)
    return "\n".join(lines)
