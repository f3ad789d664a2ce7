"""``flexarm cases | equilibrium | modes | bench``: the physics core from the command line."""

from __future__ import annotations

import math
import sys

from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.equilibrium import solve_target

from ..cases import case_names, case_path, node_parameters
from ..output import print_json, print_mapping, print_table

PAPER_FIGURES = ("fig6", "fig7", "fig8", "fig9", "fig10")


def _add_json(parser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def register(subparsers) -> None:
    p = subparsers.add_parser("cases", help="list the paper's cases and their parameters")
    _add_json(p)
    p.set_defaults(func=cmd_cases)

    p = subparsers.add_parser("equilibrium", help="static target solution of a case (eqs 25-29)")
    p.add_argument("--case", required=True, help="case name (fig6 .. fig12) or a YAML path")
    _add_json(p)
    p.set_defaults(func=cmd_equilibrium)

    p = subparsers.add_parser("modes", help="natural frequencies and static tip sag of an arm")
    p.add_argument("--case", required=True)
    p.add_argument(
        "--elements", type=int, default=None, help="number of elements (default: plant's)"
    )
    _add_json(p)
    p.set_defaults(func=cmd_modes)

    p = subparsers.add_parser("bench", help="benchmarks (plant integrator vs solve_ivp DOP853; "
                                            "loop: a sampling loop's timing over DDS)")
    p.add_argument("what", choices=["plant", "loop"], help="what to benchmark")
    p.add_argument("--dt", type=float, default=0.001, help="loop: sample period (s)")
    p.add_argument("--priority", type=int, default=0, help="loop: SCHED_FIFO priority, 0 = none")
    p.add_argument("--case", action="append", help="case(s) to run (default: fig6..fig10)")
    p.add_argument("--tolerance", type=float, default=1e-6, help="target max error (rad, m)")
    p.add_argument("--duration", type=float, default=1.5, help="manoeuvre length (s)")
    p.add_argument("--sample-period", type=float, default=0.01, help="control hold period (s)")
    _add_json(p)
    p.set_defaults(func=cmd_bench)


def cmd_cases(args) -> int:
    records = []
    for name in case_names():
        plant = node_parameters(name, "plant")
        observer = node_parameters(name, "observer")
        records.append(
            {"case": name, "file": str(case_path(name)), "plant": plant, "observer": observer}
        )
    if args.json:
        print_json(records)
        return 0
    rows = []
    for r in records:
        p, o = r["plant"], r["observer"]
        rows.append(
            [
                r["case"],
                p["length_in"],
                p["outer_radius_in"],
                p["inner_radius_in"],
                p["target_radius_in"],
                o.get("coarse_gains"),
                o.get("control_shift"),
                o.get("observer_shift"),
                "unified" if o.get("unified") else "sampled",
                None if o.get("unified") else o.get("sample_period"),
            ]
        )
    print_table(
        rows,
        [
            "case",
            "l (in)",
            "r_o (in)",
            "r_i (in)",
            "r^t (in)",
            "c, d",
            "lambda_0",
            "gamma_0",
            "loop",
            "dt (s)",
        ],
    )
    return 0


def equilibrium_record(case: str) -> dict:
    arm_case = arm_case_from_parameters(node_parameters(case, "plant"))
    model = arm_case.model()
    eq = solve_target(model, arm_case.target)
    return {
        "case": case,
        "theta_f_deg": math.degrees(eq.theta),
        "phi_f_deg": math.degrees(eq.phi),
        "slide_m": eq.slide,
        "tip_deflection_m": eq.tip_deflection,
        "payload_ratio": model.payload_ratio,
    }


def cmd_equilibrium(args) -> int:
    record = equilibrium_record(args.case)
    if args.json:
        print_json(record)
    else:
        print_mapping(record, title=f"Static target solution, {args.case} (plant model)")
    return 0


def modes_record(case: str, elements: int | None = None) -> dict:
    arm_case = arm_case_from_parameters(node_parameters(case, "plant"))
    model = arm_case.model(elements)
    return {
        "case": case,
        "elements": model.n,
        "frequencies_rad_s": [float(w) for w in model.natural_frequencies],
        "static_tip_deflection_m": -model.horizontal_tip_sag,
    }


def cmd_modes(args) -> int:
    if args.elements is not None and args.elements < 1:
        raise ValueError(f"--elements must be at least 1, got {args.elements}")
    record = modes_record(args.case, args.elements)
    if args.json:
        print_json(record)
        return 0
    print(
        f"{record['case']}: {record['elements']} elements; static tip deflection "
        f"(horizontal, full g, payload) {record['static_tip_deflection_m']:.6g} m"
    )
    print_table(
        [[i + 1, w, w / (2 * math.pi)] for i, w in enumerate(record["frequencies_rad_s"])],
        ["mode", "omega (rad/s)", "f (Hz)"],
    )
    return 0


def cmd_bench(args) -> int:
    if args.what == "loop":
        from ..bench_loop import print_bench_loop

        return print_bench_loop(args)
    from ..benchmarks import benchmark_case, single_core_note

    cases = args.case or list(PAPER_FIGURES)
    records = []
    for case in cases:
        print(f"benchmarking {case} ...", file=sys.stderr, flush=True)
        records.append(benchmark_case(case, args.tolerance, args.sample_period, args.duration))
    if args.json:
        print_json(records)
        return 0
    print(single_core_note())
    print_table(
        [
            [
                r["case"],
                r["step_s"],
                r["max_abs_error"],
                r["real_time_factor"],
                r["reference_rtol"],
                r["reference_max_abs_error"],
                r["reference_real_time_factor"],
                r["speedup"],
                r["real_time_factor_1ms"],
            ]
            for r in records
        ],
        [
            "case",
            "step (s)",
            "error",
            "RTF",
            "DOP853 rtol",
            "DOP853 error",
            "DOP853 RTF",
            "speedup",
            "RTF at 1 ms",
        ],
    )
    return 0
