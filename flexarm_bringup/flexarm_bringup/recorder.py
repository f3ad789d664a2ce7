"""``recorder``: records topics to a rosbag2 bag (``ros2 run flexarm_bringup recorder``).

    recorder --output DIR [--storage mcap|sqlite3] [--topics standard|control|T ...] [--all]
             [--mirrors]
             [--qos TOPIC=POLICIES ...] [--qos-profile-overrides-path FILE]
             [--report FILE] [--ready-file FILE] [--duration S] [--meta KEY=VALUE ...]
             [--ros-args ...]

Stops on SIGINT or SIGTERM (or after ``--duration``), closes the bag, prints the per-topic
counts and, with ``--report FILE``, writes them as JSON (see :meth:`BagRecorder.report`).
Exit status: 0 after a clean stop, 2 when the recorder cannot start.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from flexarm_plant.dds_profile import default_dds_environment

from .recording import (
    DEFAULT_DEPTH,
    MIRROR_TOPICS,
    STORAGES,
    TOPIC_SETS,
    RecorderError,
    parse_qos_override,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="recorder",
        description="Record topics into a rosbag2 bag (raw CDR, MCAP or sqlite3) until "
                    "SIGINT/SIGTERM.",
    )
    parser.add_argument("-o", "--output", required=True, help="bag directory to create")
    parser.add_argument("-s", "--storage", choices=sorted(STORAGES), default="mcap")
    parser.add_argument(
        "--topics", nargs="+", metavar="T",
        help="topics to record, or a set: " + "; ".join(
            f"{name} = {' '.join(topics)}" for name, topics in TOPIC_SETS.items())
             + " (default: standard)",
    )
    parser.add_argument("-a", "--all", action="store_true", help="record every visible topic")
    parser.add_argument(
        "--mirrors", action="store_true",
        help=f"also record the standard-type mirrors ({' '.join(MIRROR_TOPICS)}; in the "
             "standard set already)",
    )
    parser.add_argument(
        "--types", nargs="+", metavar="TOPIC=TYPE", default=[],
        help="message type of a topic instead of the type announced on the graph",
    )
    parser.add_argument(
        "--qos", nargs="+", metavar="TOPIC=POLICIES", default=[],
        help="QoS override of a topic, e.g. /joint_command=best_effort or "
             "/plant_state=reliable,depth=1000; with a known type the topic is subscribed at once, "
             "before its publisher exists",
    )
    parser.add_argument(
        "--qos-profile-overrides-path", metavar="FILE",
        help="YAML {topic: {reliability, durability, history, depth}} as for 'ros2 bag record'",
    )
    parser.add_argument("--depth", type=int, default=DEFAULT_DEPTH, help="KEEP_LAST depth")
    parser.add_argument("--report", metavar="FILE", help="write the per-topic counts as JSON")
    parser.add_argument(
        "--ready-file", metavar="FILE",
        help="JSON file rewritten each time a topic is subscribed ({'subscribed': [...]})",
    )
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument(
        "--meta", nargs="+", metavar="KEY=VALUE", default=[],
        help="custom_data stored in the bag's metadata (e.g. case=fig8)",
    )
    parser.add_argument(
        "--executor", choices=("events", "single"), default="events",
        help="rclpy executor (default: the EventsExecutor)",
    )
    parser.add_argument(
        "--priority", type=int, default=0, metavar="N",
        help="SCHED_FIFO priority 1-99 for the recorder's threads (keep it below the control "
             "loop's); 0 = the normal scheduler",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no count table at the end")
    return parser


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise RecorderError(f"{what} must be KEY=VALUE, got {item!r}")
        out[key] = value
    return out


def _load_qos_file(path: str) -> dict:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as error:
        raise RecorderError(f"cannot read QoS overrides {path}: {error}") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise RecorderError(f"{path}: expected {{topic: {{policy: value}}}}")
    return data


def print_report(report: dict) -> None:
    rows = sorted(report["topics"].items())
    width = max([len(t) for t, _ in rows] + [5])
    print(f"recorder: bag {report['bag']} ({report['storage']}), "
          f"{report['total_recorded']} messages in {report['duration_s']:.1f} s")
    print(f"  {'topic'.ljust(width)}  {'recorded':>9}  {'first_seq':>9}  {'last_seq':>9}")
    for topic, entry in rows:
        first = entry.get("first_sequence", "-")
        last = entry.get("last_sequence", "-")
        print(f"  {topic.ljust(width)}  {entry['recorded']:>9}  {first!s:>9}  {last!s:>9}")
    for topic in report.get("not_seen", []):
        print(f"  {topic.ljust(width)}  {'(no publisher)':>9}")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    from .recording import BagRecorder

    full_argv = list(sys.argv if argv is None else ["recorder", *argv])
    args = build_parser().parse_args(remove_ros_args(full_argv)[1:])
    try:
        types = _pairs(args.types, "--types")
        meta = _pairs(args.meta, "--meta")
        qos: dict = {}
        if args.qos_profile_overrides_path:
            qos.update(_load_qos_file(args.qos_profile_overrides_path))
        qos.update(_pairs(args.qos, "--qos"))
        for spec in qos.values():
            parse_qos_override(spec)  # refuse a bad value now, with a clear message
        if not 0 <= args.priority <= 99:
            raise RecorderError(f"--priority must be in 0..99, got {args.priority}")
    except RecorderError as error:
        print(f"recorder: error: {error}", file=sys.stderr)
        return 2
    if Path(args.output).exists():
        print(f"recorder: error: {args.output} exists already; give a new bag directory",
              file=sys.stderr)
        return 2

    # SIGINT and SIGTERM only ask to stop: the context stays valid, so what the readers hold
    # (received and acknowledged, not yet taken) is still written before the bag closes.
    from flexarm_plant.ros_support import StopRequest

    default_dds_environment()  # LOCALHOST when unset, then the loopback profile
    stop = StopRequest().install()
    rclpy.init(args=full_argv, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = None
    status = 0
    try:
        try:
            node = BagRecorder(
                args.output,
                storage=args.storage,
                topics=args.topics,
                all_topics=args.all,
                mirrors=args.mirrors,
                types=types,
                qos_overrides=qos,
                depth=args.depth,
                ready_file=args.ready_file,
                custom_data=meta,
                message_info=args.executor == "single",
            )
        except RecorderError as error:
            print(f"recorder: error: {error}", file=sys.stderr)
            return 2
        if args.executor == "events":
            from rclpy.experimental import EventsExecutor

            executor = EventsExecutor()
        else:
            executor = SingleThreadedExecutor()
        executor.add_node(node)
        if args.priority:
            from flexarm_plant.ros_support import sched_fifo

            refused = sched_fifo(args.priority)  # after the DDS threads exist: they get it too
            if refused:
                print(f"recorder: warning: {refused}", file=sys.stderr)
        if args.duration is not None:
            deadline = time.monotonic() + args.duration

            def _stop_when_due() -> None:
                if time.monotonic() >= deadline:
                    stop.requested = True

            node.create_timer(0.05, _stop_when_due)
        try:
            # spin_once in a loop, not spin(): the EventsExecutor's spin() of rclpy 9.1.2 does
            # not return when the context is shut down (it busy-loops); spin_once does.
            while rclpy.ok() and not stop.requested:
                executor.spin_once(timeout_sec=0.1)
            drain(executor, node)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
    finally:
        # No second signal may interrupt the closing of the bag.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        if node is not None:
            node.close()
            report = node.report()
            if args.report:
                tmp = Path(args.report + ".tmp")
                tmp.write_text(json.dumps(report, indent=2))
                tmp.replace(args.report)
            if not args.quiet:
                print_report(report)
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


#: After the stop request, the recorder takes what its readers still hold until nothing new
#: has come for ``DRAIN_QUIET_S``, at most ``DRAIN_MAX_S`` (inside the runner's 5 s grace).
DRAIN_QUIET_S, DRAIN_MAX_S = 0.3, 3.0


def drain(executor, node) -> None:
    """Spin until the recorder's count has not grown for ``DRAIN_QUIET_S`` (or ``DRAIN_MAX_S``)."""
    end = time.monotonic() + DRAIN_MAX_S
    count, quiet_since = -1, time.monotonic()
    import rclpy

    while rclpy.ok() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
        now_count = sum(r.count for r in node.records.values())
        if now_count != count:
            count, quiet_since = now_count, time.monotonic()
        elif time.monotonic() - quiet_since >= DRAIN_QUIET_S:
            return


if __name__ == "__main__":
    sys.exit(main())
