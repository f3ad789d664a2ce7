"""``flexarm analyze BAG``: summary, timing and Δt changes of a recorded run (bag_analysis)."""

from __future__ import annotations

import sys

from ..output import format_value, print_json, print_mapping

SUMMARY_KEYS = (
    "case", "sample_period_s", "converged", "diverged", "settling_time_s", "switch_time_s",
    "final_tip_error_m", "samples",
)
TIMING_KEYS = (
    "period_p50_s", "period_p99_s", "period_error_p99_s", "latency_p50_s", "latency_p99_s",
    "latency_max_s", "missed_samples", "missed_samples_from_periods", "late_samples",
)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "analyze", help="analyse a rosbag2 bag of a run (ours or from 'ros2 bag record')",
        description="Read a rosbag2 bag (MCAP or sqlite3) of the node graph and print the summary "
                    "of 'flexarm simulate' computed from the recorded series, the measured sample "
                    "periods and loop latency (p50/p99), missed and late samples, every runtime "
                    "change of the observer's sample_period and the message count per topic.")
    p.add_argument("bag", metavar="BAG", help="bag directory (or its .mcap/.db3 file)")
    p.add_argument("--case", help="case of the run (default: from the bag's metadata or /rosout)")
    p.add_argument("--plot", metavar="FILE",
                   help="paper-style plot with a timing panel (PNG/PDF/SVG)")
    p.add_argument("--csv", metavar="DIR", help="write the series as CSV files into DIR")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_analyze)


def cmd_analyze(args) -> int:
    from ..bag_analysis import BagError, analyze, plot, read_bag, write_csv

    try:
        series = read_bag(args.bag)
        result = analyze(args.bag, case=args.case, series=series)
        outputs = {}
        if args.csv:
            outputs["csv"] = {k: str(v) for k, v in
                              write_csv(series, args.csv, case=args.case).items()}
        if args.plot:
            if series.plant and series.plant["sequence"].size:
                plot(series, args.plot, case=args.case)
                outputs["plot"] = str(args.plot)
            else:
                result.setdefault("warnings", []).append("no plant states: no plot")
    except BagError as error:
        print(f"flexarm analyze: error: {error}", file=sys.stderr)
        return 2
    if outputs:
        result["outputs"] = outputs
    if args.json:
        print_json(result)
        return 0
    _print_human(result)
    return 0


def _print_human(result: dict) -> None:
    print_mapping({k: result.get(k) for k in SUMMARY_KEYS}, title=f"bag {result['bag']['path']}")
    print_mapping({k: result.get(k) for k in TIMING_KEYS}, title="timing")
    changes = result.get("sample_period_changes") or []
    if changes:
        print("sample_period changes")
        for change in changes:
            print(f"  t = {format_value(change['time_s'])} s: {format_value(change['value'])} s"
                  f" (effective {format_value(change.get('effective_time_s'))} s)")
    print_mapping(result.get("messages", {}), title="messages")
    for warning in result.get("warnings", []):
        print(f"warning: {warning}")
    for kind, where in result.get("outputs", {}).items():
        print(f"{kind}: {where}")
