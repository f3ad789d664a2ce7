"""``flexarm sweep``: the closed loop over a range of sample periods (:mod:`..sweep`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..output import print_json, print_table, to_jsonable


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="run the loop over a range of dt (offline or over DDS), find the critical dt",
        description="Run the closed loop at every dt of --dt-range (and at the worst point of "
                    "every unstable window of the linear loop inside it), each point in its own "
                    "process, and refine the first failure by bisection. Prints a table (or "
                    "JSON) and writes sweep.json and sweep.png into --out.")
    p.add_argument("--case", required=True, help="case name (fig6 .. fig12)")
    p.add_argument("--dt-range", required=True, metavar="A:B:STEP", help="sample periods (s)")
    p.add_argument("--mode", choices=("offline", "lockstep", "realtime"), default="offline")
    p.add_argument("--actuation", default=None, metavar="zoh|on-arrival|delay:S",
                   help="when a command takes effect: at its sample (zoh), when it arrives, or "
                        "S after its sample; default: the loop's own (offline and lockstep "
                        "zoh, realtime flexarm run's default)")
    p.add_argument("--variant", default=None, help="observer loop variant (default: the case's)")
    p.add_argument("--initial", choices=("deflected", "undeformed"), default=None)
    p.add_argument("--damping", type=float, default=None, metavar="BETA",
                   help="plant damping ratio beta (eq 92); default the case file's (0.002); "
                        "the paper's figures are at 0")
    p.add_argument("--duration", type=float, default=None,
                   help="plant time per run (s); default 30 (Figs 10/11: 40)")
    p.add_argument("--repeats", type=int, default=1, help="runs per point")
    p.add_argument("--jobs", type=int, default=1,
                   help="offline: local worker processes; DDS: points at once (at most the "
                        "number of --domain-ids)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the offline points on this Dask distributed scheduler")
    p.add_argument("--tolerance", type=float, default=2e-5,
                   help="bisection stops at a bracket this narrow (s)")
    p.add_argument("--no-bisect", action="store_true", help="only the grid (and window points)")
    p.add_argument("--no-windows", action="store_true",
                   help="do not add the worst points of the linear unstable windows")
    p.add_argument("--domain-ids", default=None, metavar="A:B",
                   help="DDS points: the ROS_DOMAIN_IDs to use (default: one free id)")
    p.add_argument("--param", "-p", action="append", default=[], metavar="NODE.NAME=VALUE",
                   help="DDS points: extra node parameter passed to flexarm run")
    p.add_argument("--record", action="store_true", help="DDS points: record a bag per run")
    p.add_argument("--priority", type=int, default=0, metavar="N",
                   help="realtime points: SCHED_FIFO priority of each run's nodes (flexarm run "
                        "--priority; lockstep ignores it); 0 = normal scheduling")
    from .run import add_link_options

    add_link_options(p.add_argument_group(
        "link (DDS points; passed to every flexarm run, see flexarm run --help)"))
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write sweep.json, sweep.png (and the bags) here")
    p.add_argument("--jitter-map", action="store_true",
                   help="instead: the offline jitter map (see flexarm jitter-map --help)")
    from .jitter import add_sweep_options

    add_sweep_options(p.add_argument_group("jitter map (with --jitter-map)"))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    from ..sweep import ProgressBar, SweepConfig, parse_domain_ids, parse_dt_range, run_sweep

    if args.jitter_map:
        from .jitter import jitter_map_from_sweep

        return jitter_map_from_sweep(args)
    from ..run_options import check_netns, link_options

    dts = parse_dt_range(args.dt_range)
    link = link_options(args.link_delay, args.link_jitter, args.link_loss)
    config = SweepConfig(
        case=args.case, dts=dts, mode=args.mode, actuation=args.actuation, variant=args.variant,
        initial=args.initial, duration=args.duration, repeats=args.repeats,
        tolerance=args.tolerance, bisect=not args.no_bisect, windows=not args.no_windows,
        record=args.record, out=args.out, extra_params=list(args.param),
        domain_ids=parse_domain_ids(args.domain_ids) if args.domain_ids else [],
        link=link, netns=bool(args.netns), priority=args.priority, damping=args.damping)
    check_netns(config.netns)  # before any point runs
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    if config.mode != "offline" and args.scheduler:
        raise ValueError("--scheduler runs offline points; DDS points run on this machine")
    if config.mode != "offline" and len(config.domain_ids) < args.jobs:
        if config.domain_ids:
            raise ValueError(f"--jobs {args.jobs} needs as many --domain-ids")
        if args.jobs > 1:
            raise ValueError("--jobs > 1 over DDS needs --domain-ids (one per point at once)")
    executor = None
    if config.mode == "offline":
        from ..executors import make_executor

        executor = make_executor(args.jobs, args.scheduler)
    progress = ProgressBar(sys.stderr)
    try:
        result = run_sweep(config, executor, progress)
    finally:
        progress.close()
        if executor is not None:
            executor.close()
    record = result.to_dict()
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(to_jsonable(record), indent=2) + "\n",
                                        encoding="utf-8")
        result.plot(out / "sweep.png")
        record["files"] = [str(out / "sweep.json"), str(out / "sweep.png")]
    if args.json:
        print_json(record)
        return 0
    rows, headers = result.table()
    from ..sweep_report import header_text

    print(header_text(result))
    print_table(rows, headers)
    crit = result.critical_sample_period_s
    lo, hi = result.bracket_s
    print(f"critical dt: {'none in range' if crit is None else f'{crit * 1e3:.4f} ms'}"
          f"  bracket: {None if lo is None else round(lo * 1e3, 4)} .. "
          f"{None if hi is None else round(hi * 1e3, 4)} ms"
          f"  linear: {result.linear_critical_s}")
    if args.out:
        print(f"  files {', '.join(record['files'])}")
    return 0
