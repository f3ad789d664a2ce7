"""Regenerate the paper's figures and every number of ``docs/reproduction.md``. Pure Python, no ROS.

``flexarm reproduce [--out docs] [--quick]`` (:mod:`flexarm_bringup.commands.reproduce`) calls
:func:`reproduce`. Modules: :mod:`.spec` (the paper's numbers, the runs and grids),
:mod:`.runs` (one run's record and figure), :mod:`.linear` (the linearised loop's critical dt),
:mod:`.sections` (one function per section, and :func:`reproduce`), :mod:`.tables` (the
markdown tables, printed from the record). It is built only on the library:
:func:`flexarm_observer.simulation.simulate` (the closed loop),
:mod:`flexarm_observer.stability` (the linearised sampled loop and the nonlinear bisection) and
the plant's model; nothing here integrates or designs anything itself.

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

from .linear import _windows, linear_critical, plot_stability
from .runs import (
    coarse_only_row,
    envelope_decay,
    error_envelope,
    figure_row,
    modes_row,
    plot_coarse_only,
    plot_run,
    run_record,
    sampled_row,
)
from .sections import SECTION_RUNNERS, Reproduction, record_name, reproduce
from .spec import (
    BANDS_DEG,
    COARSE_ONLY_DURATION,
    DAMPING,
    ENVELOPE_WINDOW_S,
    LINEAR_COARSE_GRID,
    LINEAR_FINE_DIVISIONS,
    LINEAR_FINE_MAX_STEP_S,
    LINEAR_VARIANTS,
    LINEAR_WIDE_WINDOW_S,
    LONG_SECTIONS,
    NONLINEAR_LOW_GRID,
    NONLINEAR_VARIANTS,
    PAPER_FIGURES,
    SAMPLED_RUNS,
    SECTIONS,
    UNIFIED_CASES,
    run_duration,
)
from .tables import markdown_tables

__all__ = [
    "BANDS_DEG", "COARSE_ONLY_DURATION", "DAMPING", "ENVELOPE_WINDOW_S", "LINEAR_COARSE_GRID",
    "LINEAR_FINE_DIVISIONS", "LINEAR_FINE_MAX_STEP_S", "LINEAR_VARIANTS", "LINEAR_WIDE_WINDOW_S",
    "LONG_SECTIONS", "NONLINEAR_LOW_GRID", "NONLINEAR_VARIANTS", "PAPER_FIGURES", "SAMPLED_RUNS",
    "SECTIONS", "SECTION_RUNNERS", "UNIFIED_CASES", "Reproduction", "_windows",
    "coarse_only_row", "envelope_decay", "error_envelope", "figure_row", "linear_critical",
    "markdown_tables", "modes_row", "plot_coarse_only", "plot_run", "plot_stability",
    "record_name", "reproduce", "run_duration", "run_record", "sampled_row",
]
