"""What ``flexarm reproduce`` runs: the paper's numbers, the runs, grids and section names."""

from __future__ import annotations

from typing import Any

#: The paper's reported numbers (its text on Figs 6-10).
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

#: The paper's steel value of beta (eq 92) (also the case files' default since the loop stays
#: put with it; the damping, coarse-only and modes sections use it).
DAMPING = 0.002
#: The beta of the paper's figures: every run of the record that reproduces a figure or a
#: critical dt passes it explicitly, whatever the case files' default (the paper's runs are
#: undamped: it calls damping "not so important" and adds it only in its closing remarks).
PAPER_DAMPING = 0.0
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
