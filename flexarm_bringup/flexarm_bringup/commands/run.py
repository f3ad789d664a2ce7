"""``flexarm run``: the plant and the observer over DDS as separate processes (:mod:`..graph`)."""

from __future__ import annotations

import sys

import yaml

from ..output import print_json, print_mapping

DEFAULT_DURATION = 10.0

#: Exit codes of ``flexarm run`` (also in its --help).
EXIT_OK, EXIT_USAGE, EXIT_DIVERGED, EXIT_FAULT, EXIT_NODE_DIED = 0, 2, 3, 4, 5
EXIT_INTERRUPTED = 130
EXIT_CODES_HELP = """exit codes:
  0    the run ended at --duration; the summary says whether it converged
  2    a bad option or --param (nothing was started)
  3    the arm diverged (the plant stopped it)
  4    faulted: the plant braked the arm and stopped (its watchdog, a withdrawn observer; the
       reason is printed), the start-up failed or timed out, the wall-clock --timeout was
       hit, no plant state was received, or the recorder died (the loop went on without it)
  5    a node died (plant or observer)
  130  interrupted (Ctrl-C or SIGTERM); the nodes were stopped
The summary is printed in every case; with --json its "fault" field names what went wrong
(null, "diverged", "plant fault", "plant died", "observer died", "recorder died",
"interrupted", "start-up failed", "wall-clock timeout", "no plant states received")."""


def exit_code(fault: str | None) -> int:
    """The exit code for a run's fault (:data:`EXIT_CODES_HELP`)."""
    if fault is None:
        return EXIT_OK
    if fault == "interrupted":
        return EXIT_INTERRUPTED
    if fault == "diverged":
        return EXIT_DIVERGED
    if fault in ("plant died", "observer died"):
        return EXIT_NODE_DIED
    return EXIT_FAULT


def link_text(link: dict | None) -> str:
    """One line for a link description (``GraphConfig.link_description``), e.g. in a header."""
    if link is None:
        return "none"
    text = (f"delay {link['delay_s'] * 1e3:g} ms, jitter {link['jitter_s'] * 1e3:g} ms, "
            f"loss {link['loss'] * 100:g} %")
    if link.get("loss_by"):
        text += f" ({link['loss_by']})"
    if link.get("netns"):
        text += ", netns"
    if link.get("measured_loss") is not None:
        text += f"; measured loss {link['measured_loss'] * 100:.2f} %"
    return text


def register(subparsers) -> None:
    import argparse

    p = subparsers.add_parser(
        "run", help="run the node graph (plant + observer processes over DDS) and summarise it",
        description="Start the plant and the observer as separate processes, wait until they have "
                    "discovered each other, run --duration seconds of plant time (simulated in "
                    "lockstep, wall-clock in realtime), stop them (SIGINT, then SIGTERM) and print "
                    "the summary of 'flexarm simulate' computed from what was received "
                    "('converged': the tip angles stay inside the 0.1 deg band from the settling "
                    "time to the end of the run). Every option and --param is checked against "
                    "the nodes' parameters before anything starts.",
        epilog=EXIT_CODES_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    add_link_options(p)
    p.add_argument("--plot", metavar="PNG",
                   help="plot the received joint and tip angles (paper style); an existing file "
                        "is refused unless --force")
    p.add_argument("--force", action="store_true", help="replace an existing --plot file")
    p.add_argument("--work-dir", metavar="DIR",
                   help="where the node logs go (kept; default: a temp dir, removed at the end "
                        "unless --keep-logs)")
    p.add_argument("--keep-logs", action="store_true",
                   help="keep the temp dir of the node logs (its path is printed)")
    p.add_argument("--timeout", type=float, default=None, help="wall-clock limit of the run (s)")
    p.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="serve the run live to the Foxglove app on ws://127.0.0.1:PORT "
                        "(default 8765; the foxglove_bridge node beside the graph)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_run)


def add_link_options(p) -> None:
    """``--link-delay``, ``--link-jitter``, ``--link-loss``, ``--netns``: the options of the link
    between plant and observer, the same for ``flexarm run`` and ``flexarm sweep`` (parsed by
    :func:`~..run_options.link_options`)."""
    p.add_argument("--link-delay", default=None, metavar="T",
                   help="put a relay between plant and observer (ros2 run flexarm_bringup link) "
                        "with this mean one-way delay, e.g. 2ms (docs/network.md)")
    p.add_argument("--link-jitter", default=None, metavar="T",
                   help="standard deviation of the relay's delay, e.g. 0.5ms (normal)")
    p.add_argument("--link-loss", default=None, metavar="P",
                   help="fraction of control messages the relay drops, e.g. 1%%; with --netns "
                        "the fraction of UDP packets nftables drops on the veth, each way")
    p.add_argument("--netns", action="store_true",
                   help="plant in one network namespace, observer (and relay, recorder, "
                        "monitor) in another, joined by a veth with addresses 10.231.0.1/.2 "
                        "(root, ip, nft; docs/network.md); removed at the end")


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


def build_config(args):
    """The run's :class:`~..graph.GraphConfig` from checked options (no process started)."""
    from ..graph import GraphConfig
    from ..run_options import check_options, check_overrides, link_options

    check_options(args)
    plant, observer = _parse_params(args.param)
    recorder_priority = 0
    if args.priority:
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
        config.actuation_delay = args.actuation_delay
    config.link = link_options(args.link_delay, args.link_jitter, args.link_loss)
    config.netns = bool(args.netns)
    checked = check_overrides(config.node_overrides(), args.case)
    config.plant_parameters = {k: checked["plant"][k] for k in plant}
    config.observer_parameters = {k: checked["observer"][k] for k in observer}
    return config


def cmd_run(args) -> int:
    from ..graph import GraphError, run_graph

    config = build_config(args)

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
                           keep_logs=bool(args.keep_logs or args.work_dir))
    except GraphError as error:  # before any process started (e.g. no free domain)
        print(f"flexarm run: error: {error}", file=sys.stderr)
        return EXIT_FAULT
    finally:
        if progress:
            progress.close()
        for proc in bridge:
            from ..foxglove_bridge import stop_bridge_process

            stop_bridge_process(proc)
    summary = dict(result.summary)
    if args.plot and result.trajectory is not None and len(result.trajectory.t):
        result.trajectory.plot(args.plot)
    work_dir = str(result.work_dir) if result.work_dir is not None else None
    extra = {"mode": args.mode, "domain_id": result.domain_id, "work_dir": work_dir,
             "interrupted": result.interrupted, "fault": result.fault,
             "fault_detail": result.fault_detail,
             "warnings": result.warnings, "bag": args.record, "plot": args.plot,
             "link": result.link,
             "nodes": {k: v for k, v in result.reports.items() if isinstance(v, dict)}}
    if args.json:
        print_json({**summary, **extra})
    else:
        print_mapping(summary, title=f"flexarm run: {args.case}, {args.mode}")
        print(f"  fault  {result.fault or '-'}")
        if result.link is not None:
            print(f"  link  {link_text(result.link)}")
        if work_dir:
            print(f"  logs  {work_dir}")
        if args.record:
            print(f"  bag   {args.record}")
        if args.plot:
            print(f"  plot  {args.plot}")
    for warning in result.warnings:
        print(f"flexarm run: warning: {warning}", file=sys.stderr)
    if result.fault_detail:
        print(f"flexarm run: {result.fault}: {result.fault_detail}", file=sys.stderr)
    elif result.fault == "interrupted":
        print("flexarm run: interrupted; the nodes were stopped", file=sys.stderr)
    return exit_code(result.fault)
