"""``flexarm jitter-map``: P(converged) over (dt, actuation jitter), offline."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..output import print_json, print_table, to_jsonable


def _add_map_options(p, standalone: bool) -> None:
    if standalone:
        p.add_argument("--case", required=True, help="case name (fig6 .. fig12)")
        p.add_argument("--dt-range", required=True, metavar="A:B:STEP", help="sample periods (s)")
        p.add_argument("--variant", default=None, help="observer loop variant")
        p.add_argument("--initial", choices=("deflected", "undeformed"), default=None)
        p.add_argument("--damping", type=float, default=None, metavar="BETA",
                       help="plant damping ratio beta (eq 92); default the case file's")
        p.add_argument("--duration", type=float, default=None, help="plant time per run (s)")
        p.add_argument("--jobs", type=int, default=1, help="local worker processes")
        p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="run the Monte-Carlo on this Dask distributed scheduler")
        p.add_argument("--out", default=None, metavar="DIR",
                       help="write jitter_map.json and jitter_map.png here")
        p.add_argument("--json", action="store_true")
    p.add_argument("--jitter-range", default="0:0.002:0.0005", metavar="A:B:STEP",
                   help="latency jitter values (s)")
    p.add_argument("--models", default="zoh,on-arrival",
                   help="comma list of zoh, on-arrival, delay:S, each optionally +VARIANT "
                        "(the observer's loop variant for that model, e.g. "
                        "on-arrival+instant_corrected, delay:0.002+delay_compensated)")
    p.add_argument("--distribution", choices=("uniform", "exponential", "bernoulli"),
                   default="uniform",
                   help="latency = base + jitter * X, X uniform on [0,1], exponential (mean 1) "
                        "or 1 with --probability else 0")
    p.add_argument("--latency-base", type=float, default=0.0, metavar="S",
                   help="the latency's fixed part (s)")
    p.add_argument("--probability", type=float, default=0.5, help="bernoulli: P(X = 1)")
    p.add_argument("--latency-bag", default=None, metavar="BAG",
                   help="draw the latency from this bag's command latencies instead")
    p.add_argument("--samples", type=int, default=8, help="Monte-Carlo runs per cell")
    p.add_argument("--delay-quantum", type=float, default=1e-4, metavar="S",
                   help="round each delay up to a multiple of S (the plant's grid; 0 = exact)")
    p.add_argument("--mean-square", action="store_true",
                   help="also the linear mean-square growth of every cell (slow: ~5 s a cell)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "jitter-map", help="offline Monte-Carlo map of P(converged) over (dt, actuation jitter)",
        description="For each actuation model, latency jitter and dt: --samples offline runs "
                    "with a random actuation delay per sample; the probability of converging, "
                    "the boundary (first dt with P < 0.5) and the linear constant-delay "
                    "critical dt (modified z-transform). Writes jitter_map.json/.png to --out.")
    _add_map_options(p, standalone=True)
    p.set_defaults(func=cmd_jitter_map)


def add_sweep_options(p) -> None:
    """The map's options on ``flexarm sweep --jitter-map``."""
    _add_map_options(p, standalone=False)


def jitter_map_from_sweep(args) -> int:
    if args.mode != "offline":
        raise ValueError("--jitter-map is an offline Monte-Carlo: use --mode offline")
    return cmd_jitter_map(args)


def cmd_jitter_map(args) -> int:
    from ..executors import make_executor
    from ..jitter_map import (
        JitterMapConfig,
        bag_latencies,
        parse_range,
        plot_jitter_map,
        run_jitter_map,
    )
    from ..sweep import ProgressBar

    latencies = tuple(float(x) for x in bag_latencies(args.latency_bag)) if args.latency_bag \
        else ()
    config = JitterMapConfig(
        case=args.case, dts=parse_range(args.dt_range, "--dt-range"),
        jitters=parse_range(args.jitter_range, "--jitter-range"),
        models=[m.strip() for m in args.models.split(",") if m.strip()],
        distribution=args.distribution, base=args.latency_base, probability=args.probability,
        latencies=latencies, samples=args.samples, quantum=args.delay_quantum,
        duration=args.duration,
        variant=args.variant, initial=args.initial, mean_square=args.mean_square,
        damping=getattr(args, "damping", None))
    if min(config.dts) <= 0:
        raise ValueError("--dt-range: sample periods must be positive")
    progress = ProgressBar(sys.stderr)
    with make_executor(args.jobs, args.scheduler) as executor:
        try:
            record = run_jitter_map(config, executor, progress)
        finally:
            progress.close()
    record["executor"] = type(executor).__name__
    if args.latency_bag:
        record["latency_bag"] = str(args.latency_bag)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "jitter_map.json").write_text(json.dumps(to_jsonable(record), indent=2) + "\n",
                                             encoding="utf-8")
        plot_jitter_map(record, out / "jitter_map.png")
        record["files"] = [str(out / "jitter_map.json"), str(out / "jitter_map.png")]
    if args.json:
        print_json(record)
        return 0
    print(f"flexarm jitter-map: {config.case}, {record['distribution']} latency, "
          f"{config.samples} runs per cell, {record['runs']} runs in "
          f"{record['wall_time_s']:.1f} s ({record['executor']})")
    rows = []
    for entry in record["maps"]:
        for row in entry["rows"]:
            probs = " ".join(f"{c['converged_probability']:.2f}" for c in row["cells"])
            crit = row["linear_constant_delay_critical_s"]
            rows.append([entry["model"], row["jitter_s"] * 1e3,
                         None if row["boundary_dt_s"] is None else row["boundary_dt_s"] * 1e3,
                         None if crit is None else crit * 1e3, probs])
    print(f"dt (ms): {' '.join(f'{d * 1e3:g}' for d in config.dts)}")
    print_table(rows, ["model", "jitter (ms)", "MC boundary (ms)", "linear const. (ms)",
                       "P(converged) per dt"])
    if args.out:
        print(f"  files {', '.join(record['files'])}")
    return 0

