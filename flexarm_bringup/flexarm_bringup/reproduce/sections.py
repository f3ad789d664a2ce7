"""The sections of the record, one function each, and :func:`reproduce` that runs them in turn."""

from __future__ import annotations

import inspect
import json
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..output import to_jsonable
from .linear import linear_critical, plot_stability
from .runs import coarse_only_row, figure_row, modes_row, plot_coarse_only, plot_run, sampled_row
from .spec import (
    COARSE_ONLY_DURATION,
    DAMPING,
    LINEAR_COARSE_GRID,
    LINEAR_FINE_DIVISIONS,
    LINEAR_FINE_MAX_STEP_S,
    LINEAR_VARIANTS,
    LINEAR_WIDE_WINDOW_S,
    LONG_SECTIONS,
    NONLINEAR_LOW_GRID,
    NONLINEAR_VARIANTS,
    PAPER_DAMPING,
    SAMPLED_RUNS,
    SECTIONS,
    UNIFIED_CASES,
    run_duration,
)


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def record_name(quick: bool, sections: Iterable[str] | None, cases: Iterable[str] | None) -> str:
    """``reproduction.json`` for the full run, ``reproduction_partial.json`` otherwise."""
    full = not quick and sections is None and cases is None
    return "reproduction.json" if full else "reproduction_partial.json"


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


def definitions() -> dict[str, Any]:
    """The record's ``definitions``: what its words and criteria mean."""
    from flexarm_observer.simulation import (
        DIVERGENCE_ANGLE_DEG,
        DIVERGENCE_DEFLECTION,
        MIN_DWELL_S,
        SETTLING_BAND_DEG,
    )
    from flexarm_observer.stability import GROWTH_THRESHOLD

    return {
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
        "damping": (
            f"every figure, sampled and critical-dt run has the paper's beta = {PAPER_DAMPING:g} "
            f"(passed explicitly; the case files' default is the steel beta = {DAMPING:g}); the "
            f"damping, coarse_only and modes sections use beta = {DAMPING:g}, the linear "
            "section both"
        ),
        "paper_damping_ratio": PAPER_DAMPING,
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
    }


@dataclass
class Reproduction:
    """One ``flexarm reproduce`` in progress: where it writes, what it does, the record so far."""

    out: Path
    quick: bool
    selected: list[str]
    chosen: list[str]
    provided: dict[tuple[str, str], dict[str, Any]]
    log: Callable[[str], None]
    record_file: Path
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def figures(self) -> Path:
        return self.out / "figures"

    def save(self) -> dict[str, Any]:
        """Write the record as it stands (after every section: a long run keeps its parts)."""
        record = to_jsonable(self.data)
        with open(self.record_file, "w", encoding="utf-8") as handle:
            json.dump(record, handle, indent=1)
            handle.write("\n")
        return record

    def skipped(self, section: str) -> bool:
        """Save, then say whether ``section`` is left out (and note why in the record)."""
        self.save()
        status = self.data["sections"]
        if section not in self.selected:
            return True
        if self.quick and section in LONG_SECTIONS:
            status[section] = "skipped (--quick)"
            self.log(f"[{section}] skipped (--quick)")
            return True
        status[section] = "done"
        return False


def _since(t0: float) -> str:
    return f"{time.perf_counter() - t0:.1f} s"


def figures_section(run: Reproduction) -> None:
    """Figs 6-10, unified loop, beside the paper; ``figures/figN.png``."""
    rows = []
    for case in run.chosen:
        t0 = time.perf_counter()
        row, result = figure_row(case)
        plot_run(result, run.figures / f"{case}.png")
        row["figure"] = f"figures/{case}.png"
        rows.append(row)
        run.log(f"[figures] {case}: t_s {row['ours']['settling_time_s']} ({_since(t0)})")
    run.data["figures"] = rows


def sampling_section(run: Reproduction) -> None:
    """The sampled runs of :data:`SAMPLED_RUNS` of the chosen arms, each with its figure."""
    rows = []
    for spec in SAMPLED_RUNS:
        if spec["arm"] not in run.chosen:
            continue
        t0 = time.perf_counter()
        row, result = sampled_row(spec)
        label = (spec["name"] if spec["variant"] == "standard"
                 else f"{spec['name'].replace('_estimator_closed', '')} (estimator_closed)")
        plot_run(result, run.figures / f"{spec['name']}.png", title=label)
        row["figure"] = f"figures/{spec['name']}.png"
        rows.append(row)
        run.log(f"[sampling] {spec['name']}: converged {row['ours']['converged']}, t_s "
                f"{row['ours']['settling_time_s']} ({_since(t0)})")
    run.data["sampling"] = rows


def _variation_section(section: str, **kwargs: Any) -> Callable[[Reproduction], None]:
    """Figs 6-10 unified again with one change (``damping`` or ``initial``)."""

    def section_runner(run: Reproduction) -> None:
        rows = []
        for case in run.chosen:
            t0 = time.perf_counter()
            row, _ = figure_row(case, **kwargs)
            rows.append(row)
            run.log(f"[{section}] {case}: t_s {row['ours']['settling_time_s']} ({_since(t0)})")
        run.data[section] = rows

    return section_runner


def coarse_only_section(run: Reproduction) -> None:
    """Coarse control only, damped, 1000 s: settling and the error envelope's decay."""
    rows, envelopes = [], {}
    for case in run.chosen:
        t0 = time.perf_counter()
        row, env = coarse_only_row(case, COARSE_ONLY_DURATION[case])
        rows.append(row)
        envelopes[case] = env
        run.log(f"[coarse_only] {case}: converged {row['ours']['converged']}, t_s "
                f"{row['ours']['settling_time_s']}, final envelope "
                f"{row['final_envelope_deg']:.3g} deg ({_since(t0)})")
    plot_coarse_only(envelopes, run.figures / "coarse_only.png")
    run.data["coarse_only"] = {"figure": "figures/coarse_only.png", "rows": rows}


def modes_section(run: Reproduction) -> None:
    """Plant and observer natural frequencies and effective damping."""
    run.data["modes"] = [modes_row(case) for case in run.chosen]


def linear_section(run: Reproduction) -> None:
    """The linearised loop's critical dt per variant and damping; ``stability_figN.png``."""
    from flexarm_observer.controller import ControllerDesign

    from ..cases import load_case

    variants = ("standard", "estimator_closed") if run.quick else LINEAR_VARIANTS
    dampings = (PAPER_DAMPING,) if run.quick else (PAPER_DAMPING, DAMPING)
    marks = {"fig8": (0.004, 0.005, 0.010), "fig10": (0.010,)}
    rows = []
    for case in run.chosen:
        design = ControllerDesign.from_case(*load_case(case))
        plotted = {}
        for beta in dampings:
            for variant in variants:
                t0 = time.perf_counter()
                record, coarse_scan, fine_scan = linear_critical(design, variant, beta)
                record["case"] = case
                if beta == PAPER_DAMPING and variant in ("standard", "estimator_closed"):
                    plotted[variant] = (coarse_scan, fine_scan)
                    record["scan_coarse"] = [
                        [float(d), float(r)] for d, r in zip(coarse_scan.dts, coarse_scan.radii)
                    ]
                rows.append(record)
                run.log(f"[linear] {case} {variant} beta={beta:g}: critical "
                        f"{record['critical_s']} ({_since(t0)})")
        plot_stability(case, plotted, run.figures / f"stability_{case}.png", marks.get(case, ()))
    run.data["linear"] = {"figures": [f"figures/stability_{c}.png" for c in run.chosen],
                          "rows": rows}


def _bisect(case: str, variant: str) -> dict[str, Any]:
    """The nonlinear critical dt of one (case, variant); the grid goes below 1 ms if needed."""
    from flexarm_observer.stability import find_critical_sample_period

    from ..cases import load_case

    default_grid = inspect.signature(find_critical_sample_period).parameters["grid"].default
    # diverging runs overflow before the divergence test stops them: quiet
    with np.errstate(over="ignore", invalid="ignore"):
        record = find_critical_sample_period(
            *load_case(case), variant=variant, duration=run_duration(case),
            damping=PAPER_DAMPING).to_dict()
        record["source"] = "computed"
        if record["last_converged_s"] is None:  # fails on the whole default grid
            grid = NONLINEAR_LOW_GRID + tuple(default_grid)
            record = find_critical_sample_period(
                *load_case(case), variant=variant, duration=run_duration(case), grid=grid,
                damping=PAPER_DAMPING,
            ).to_dict()
            record["source"] = "computed (grid extended below 1 ms)"
    return record


def nonlinear_section(run: Reproduction) -> None:
    """The bisected critical dt of the nonlinear loop for every variant (or a given record)."""
    rows = []
    for case in run.chosen:
        for variant in NONLINEAR_VARIANTS:
            t0 = time.perf_counter()
            record = run.provided.get((case, variant)) or _bisect(case, variant)
            record["duration_s"] = run_duration(case)
            rows.append(_summarise_critical(record))
            run.log(f"[nonlinear] {case} {variant}: critical "
                    f"{record['critical_sample_period_s']} ({record['source']}, {_since(t0)})")
    run.data["nonlinear"] = rows


#: The sections in the order they run (modes before linear; the record keeps this order).
SECTION_RUNNERS: tuple[tuple[str, Callable[[Reproduction], None]], ...] = (
    ("figures", figures_section),
    ("sampling", sampling_section),
    ("damping", _variation_section("damping", damping=DAMPING)),
    ("initial", _variation_section("initial", initial="undeformed")),
    ("coarse_only", coarse_only_section),
    ("modes", modes_section),
    ("linear", linear_section),
    ("nonlinear", nonlinear_section),
)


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
    out = Path(out)
    record_file = out / record_name(quick, sections, cases)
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
    (out / "figures").mkdir(parents=True, exist_ok=True)
    run = Reproduction(out=out, quick=quick, selected=selected, chosen=chosen, provided=provided,
                       log=log, record_file=record_file)
    run.data = {
        "generator": "flexarm reproduce" + (" --quick" if quick else ""),
        "complete": record_file.name == "reproduction.json",
        "definitions": definitions(),
        "sections": {},
    }
    start_all = time.perf_counter()
    for name, section_runner in SECTION_RUNNERS:
        if not run.skipped(name):
            section_runner(run)
    log(f"reproduce: {time.perf_counter() - start_all:.1f} s")
    return run.save()
