"""``flexarm run``: the plant and the observer over DDS as separate processes (:mod:`..graph`)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import yaml

from ..output import print_json, print_mapping

DEFAULT_DURATION = 10.0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the node graph (plant + observer processes over DDS) and summarise it",
        description="Start the plant and the observer as separate processes, wait until they have "
                    "discovered each other, run --duration seconds of plant time (simulated in "
                    "lockstep, wall-clock in realtime), stop them (SIGINT, then SIGTERM) and print "
                    "the summary of 'flexarm simulate' computed from what was received.")
    p.add_argument("--case", required=True, help="case name (fig6 .. fig12) or a YAML path")
    p.add_argument("--dt", type=float, default=None,
                   help="observer sample period (s); default: the case's sample_period")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="realtime")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                   help=f"plant time to run (s, default {DEFAULT_DURATION:g})")
    p.add_argument("--record", metavar="DIR",
                   help="also record a rosbag2 bag into DIR (a new directory)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else a free one is picked "
                        "and printed)")
    p.add_argument("--param", "-p", action="append", default=[], metavar="NODE.NAME=VALUE",
                   help="extra node parameter (YAML value), e.g. plant.divergence_fraction=1.5")
    p.add_argument("--priority", type=int, default=0, metavar="N",
                   help="realtime mode: SCHED_FIFO priority 1-99 for the plant and observer, N-1 "
                        "for the recorder (for a busy machine; needs the privilege); 0 = normal "
                        "scheduling")
    p.add_argument("--actuation-delay", type=float, default=None, metavar="S",
                   help="realtime: the plant applies each command S after its measurement and "
                        "the observer models it (loop_variant delay_compensated); default "
                        "0.012")
    p.add_argument("--plot", metavar="PNG",
                   help="plot the received joint and tip angles (paper style)")
    p.add_argument("--work-dir", metavar="DIR",
                   help="where the node logs go (default: a new temp dir)")
    p.add_argument("--timeout", type=float, default=None, help="wall-clock limit of the run (s)")
    p.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="serve the run live to the Foxglove app on ws://127.0.0.1:PORT "
                        "(default 8765; the foxglove_bridge node beside the graph)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_run)


def _parse_params(items: list[str]) -> tuple[dict, dict]:
    plant: dict = {}
    observer: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        node, dot, name = key.partition(".")
        if not sep or not dot or node not in ("plant", "observer") or not name:
            raise ValueError(
                f"--param must be plant.NAME=VALUE or observer.NAME=VALUE, got {item!r}")
        (plant if node == "plant" else observer)[name] = yaml.safe_load(value)
    return plant, observer


class Progress:
    """A one-line live display on stderr."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.width = 0

    def __call__(self, info: dict) -> None:
        parts = [f"[{info['mode']}]"]
        if info.get("plant_time_s") is not None:
            parts.append(f"t = {info['plant_time_s']:7.3f} s")
        parts.append(f"wall {info['elapsed_s']:6.1f} s")
        if info.get("control"):
            parts.append(info["control"])
        if info.get("tip_error_m") is not None:
            parts.append(f"tip error {info['tip_error_m']:.4f} m")
        parts.append(f"{info['samples']} samples")
        if info.get("status"):
            parts.append(info["status"])
        line = "  ".join(parts)
        self.stream.write("\r" + line.ljust(self.width))
        self.width = len(line)
        self.stream.flush()

    def close(self) -> None:
        if self.width:
            self.stream.write("\n")
            self.stream.flush()


def cmd_run(args) -> int:
    from ..graph import GraphConfig, GraphError, run_graph

    if args.dt is not None and not (args.dt > 0 and math.isfinite(args.dt)):
        raise ValueError(f"--dt must be positive, got {args.dt}")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise ValueError(f"--duration must be positive, got {args.duration}")
    if args.record and Path(args.record).exists():
        raise ValueError(f"--record {args.record}: exists already; give a new directory")
    plant, observer = _parse_params(args.param)
    recorder_priority = 0
    if args.priority:
        if not 0 < args.priority < 100:
            raise ValueError(f"--priority must be in 1..99, got {args.priority}")
        if args.mode == "lockstep":
            # lockstep does not depend on timing, and two FIFO processes that ping-pong
            # without sleeping would starve everything else on a 2-core machine
            print("flexarm run: --priority ignored in lockstep mode", file=sys.stderr)
        else:
            plant.setdefault("realtime_priority", args.priority)
            observer.setdefault("realtime_priority", args.priority)
            # the recorder must keep up under load but never preempt the control loop
            recorder_priority = max(1, args.priority - 1)
    config = GraphConfig(case=args.case, mode=args.mode, sample_period=args.dt,
                         duration=args.duration, plant_parameters=plant,
                         observer_parameters=observer, record=args.record,
                         record_storage=args.storage, recorder_priority=recorder_priority)
    if args.actuation_delay is not None:
        if not (0.0 <= args.actuation_delay <= 1.0):
            raise ValueError(f"--actuation-delay must be in 0..1 s, got {args.actuation_delay}")
        config.actuation_delay = args.actuation_delay

    bridge = []

    def on_domain(domain: int, picked: bool) -> None:
        if args.foxglove is not None:
            from ..foxglove_bridge import start_beside_run

            bridge.append(start_beside_run(args.foxglove, domain, args.work_dir))
        if picked:
            print(f"flexarm run: ROS_DOMAIN_ID={domain} (picked; run "
                  f"'export ROS_DOMAIN_ID={domain}' in another shell to reach the nodes, "
                  "e.g. with flexarm param)",
                  file=sys.stderr, flush=True)

    show = (not args.json) or sys.stderr.isatty()
    progress = Progress() if show else None
    try:
        result = run_graph(config, domain_id=args.domain_id, work_dir=args.work_dir,
                           wall_timeout=args.timeout, progress=progress, on_domain=on_domain,
                           keep_monitor=bool(args.plot))
    except GraphError as error:
        if progress:
            progress.close()
        print(f"flexarm run: error: {error}", file=sys.stderr)
        return 1
    finally:
        if progress:
            progress.close()
        for proc in bridge:
            from ..foxglove_bridge import stop_bridge_process

            stop_bridge_process(proc)
    summary = dict(result.summary)
    if args.plot:
        from ..graph import plot_run

        plot_run(config, result.monitor, args.plot, summary)
        result.monitor.destroy()
    extra = {"mode": args.mode, "domain_id": result.domain_id, "work_dir": str(result.work_dir),
             "interrupted": result.interrupted,
             "bag": args.record, "plot": args.plot,
             "nodes": {k: v for k, v in result.reports.items() if isinstance(v, dict)}}
    if args.json:
        print_json({**summary, **extra})
    else:
        print_mapping(summary, title=f"flexarm run: {args.case}, {args.mode}")
        print(f"  logs  {result.work_dir}")
        if args.record:
            print(f"  bag   {args.record}")
        if args.plot:
            print(f"  plot  {args.plot}")
    if result.interrupted:
        print("flexarm run: interrupted; the nodes were stopped", file=sys.stderr)
        return 130
    ok = result.reports.get("plant") is not None and summary.get("final_state") is not None
    return 0 if ok else 1
