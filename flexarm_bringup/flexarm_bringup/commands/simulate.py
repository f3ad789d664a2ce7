"""``flexarm simulate`` and ``flexarm stability``: the offline closed loop, no ROS."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from ..output import print_json, print_mapping, print_table


def variant_help() -> str:
    """Every loop variant the library knows, for ``--variant``'s help."""
    from flexarm_observer.config import LoopVariant

    names = ", ".join(v.value for v in LoopVariant)
    return (f"loop structure, one of: {names} (default: the case's; standard = eqs 84-87; "
            "see docs/reproduction.md)")


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"expected a positive finite number, got {text!r}")
    return value


def _dt_range(text: str) -> tuple[float, float, float]:
    try:
        a, b, step = (float(x) for x in text.split(":"))
    except ValueError as error:
        raise ValueError(f"--dt-range must be A:B:STEP in seconds, got {text!r}") from error
    return a, b, step


def register(subparsers) -> None:
    variants = variant_help()
    p = subparsers.add_parser("simulate", help="offline closed loop: 12-element plant + observer")
    p.add_argument("--case", required=True, help="case name (fig6 .. fig12)")
    p.add_argument("--dt", type=float, default=None,
                   help="sample period (s); default: the case's (unified for Figs 6-10)")
    p.add_argument("--unified", action="store_true", help="force the unified (continuous) loop")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time (s); default 30 (Figs 10/11: 40)")
    p.add_argument("--damping", type=float, default=None,
                   help="plant damping ratio beta (default: the case file's, 0.002; the "
                        "paper's figures are at 0)")
    p.add_argument("--initial", choices=["deflected", "undeformed"], default=None)
    p.add_argument("--variant", default=None, help=variants)
    p.add_argument("--actuation-delay", type=float, default=None, metavar="S",
                   help="delay_compensated: the plant applies each command S after its sample "
                        "(default 0.004; flexarm run's realtime graph uses 0.012)")
    p.add_argument("--out", default=None, help="write CSV, NPZ and a PNG into this folder")
    p.add_argument("--find-critical", action="store_true",
                   help="bisect the critical sample period on the nonlinear loop")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)

    p = subparsers.add_parser("stability", help="linearised sampled loop: spectral radius vs dt")
    p.add_argument("--case", required=True)
    p.add_argument("--dt-range", default="0.0002:0.05:0.0002", help="A:B:STEP in seconds")
    p.add_argument("--variant", default="standard", help=variants)
    p.add_argument("--damping", type=float, default=None)
    p.add_argument("--plot", default=None, help="PNG of spectral radius vs dt")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_stability)


def default_duration(case: str) -> float:
    return 40.0 if case in ("fig10", "fig11") else 30.0


def cmd_simulate(args) -> int:
    from flexarm_observer.simulation import simulate
    from flexarm_observer.stability import find_critical_sample_period

    from ..cases import load_case

    if args.dt is not None:
        _positive(str(args.dt))
    duration = args.duration if args.duration is not None else default_duration(args.case)
    _positive(str(duration))
    arm_case, case_params = load_case(args.case)
    if args.find_critical:
        result = find_critical_sample_period(arm_case, case_params, duration=duration,
                                             damping=args.damping,
                                             initial=args.initial, variant=args.variant)
        record = result.to_dict()
        if args.json:
            print_json(record)
        else:
            print_mapping({k: v for k, v in record.items() if k != "scan"},
                          title=f"Critical sample period, {args.case} (nonlinear loop)")
            print_table([[s["dt_s"], s["converged"], s["diverged"], s["settling_time_s"]]
                         for s in record["scan"]], ["dt (s)", "converged", "diverged", "t_s (s)"])
        return 0
    controller_params = case_params
    if args.actuation_delay is not None:
        from dataclasses import replace

        if not 0.0 <= args.actuation_delay <= 1.0:
            raise ValueError(f"--actuation-delay must be in 0..1 s, got {args.actuation_delay}")
        controller_params = replace(case_params, actuation_delay=args.actuation_delay)
    result = simulate(arm_case, controller_params=controller_params, sample_period=args.dt,
                      duration=duration, damping=args.damping, initial=args.initial,
                      variant=args.variant, unified=True if args.unified else None)
    record = result.summary_dict()
    # the plant's beta of this run: the case file's (0.002, the paper's steel) unless --damping
    record["damping_ratio"] = float(
        arm_case.arm.damping_ratio if args.damping is None else args.damping)
    if args.out:
        files = result.save(Path(args.out))
        print(f"wrote {', '.join(str(f) for f in files.values())}", file=sys.stderr)
    if args.json:
        print_json(record)
    else:
        print_mapping(record, title=f"Closed loop, {args.case}")
    return 0


def cmd_stability(args) -> int:
    from flexarm_observer.lti import cross_check, design_for
    from flexarm_observer.stability import stability_report

    from ..cases import load_case

    arm_case, params = load_case(args.case)
    design = design_for(arm_case, params)
    report = stability_report(arm_case, _dt_range(args.dt_range), variant=args.variant,
                              damping=args.damping, design=design)
    if args.plot:
        report.plot(args.plot)
    record = report.to_dict()
    # the same spectral radius through python-control (control.c2d), against the exact one
    check = cross_check(design, report.dts, args.variant, args.damping)
    record["python_control_max_difference"] = check["max_difference"]
    record["python_control"] = check
    if args.json:
        print_json(record)
        return 0
    print_mapping({k: v for k, v in record.items() if k != "scan"},
                  title=f"Linearised sampled loop, {args.case}")
    return 0
