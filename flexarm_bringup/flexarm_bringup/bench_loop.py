"""``flexarm bench loop``: how well a sampling loop keeps its period over DDS, two ways.

    flexarm bench loop --dt 0.001 --duration 20 [--priority N] [--json]

Two processes, as plant and observer: the *pinger* publishes a ``TipMeasurement`` every ``dt``
and the *echo* answers each one at once with a ``JointCommand`` carrying its sequence and stamp
(best effort, the realtime control QoS). The pinger's schedule is either

``timer``
    a plain rclpy timer of period ``dt`` on the EventsExecutor (what the nodes do today), or
``absolute``
    a dedicated thread that sleeps to absolute deadlines ``t0 + k dt`` on CLOCK_MONOTONIC
    (``time.sleep`` is ``clock_nanosleep`` on Linux); a wake-up a whole period or more late is an
    overrun: the missed deadlines are skipped, not bunched.

Figures per variant (all seconds): ``period_error_p99_s`` (p99 of |interval between consecutive
samples − dt|), ``latency_p99_s`` (p99 of the round trip: reply received − sample published),
``missed_samples`` (schedule ticks without a sample), ``overruns`` (late wake-ups that skipped
ticks), ``lost_replies``, plus p50s and maxima. Both variants run with the same echo process,
one after the other.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

VARIANTS = ("timer", "absolute")


# -- ROS-free core ------------------------------------------------------------------------------
@dataclass
class Tick:
    """One pass of an :class:`AbsoluteSchedule`."""

    index: int  # schedule tick k (deadline t0 + k dt)
    deadline: float  # s, on the schedule's clock
    woke: float  # s, when the sleep returned
    skipped: int  # ticks skipped before this one (overrun)


class AbsoluteSchedule:
    """Deadlines ``t0 + k dt``; :meth:`next` sleeps to the next one, skipping missed ones.

    Parameters
    ----------
    dt : period, s.
    clock : monotonic clock, s (default ``time.monotonic``).
    sleep : sleep for a duration, s (default ``time.sleep``: clock_nanosleep on Linux).
    start : t0, s (default: the clock now).
    """

    def __init__(self, dt: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, start: float | None = None):
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be positive, got {dt!r}")
        self.dt = float(dt)
        self.clock = clock
        self.sleep = sleep
        self.t0 = clock() if start is None else float(start)
        self.index = -1
        self.overruns = 0
        self.missed = 0

    def next(self) -> Tick:
        """Sleep until the next deadline and return it.

        A wake-up one period or more after a deadline is an overrun: the deadlines already
        passed are counted as missed and skipped, so the loop never runs a burst to catch up.
        """
        index = self.index + 1
        deadline = self.t0 + index * self.dt
        now = self.clock()
        skipped = 0
        if now - deadline >= self.dt:  # late by whole periods: skip them
            skipped = int((now - deadline) // self.dt)
            index += skipped
            deadline = self.t0 + index * self.dt
            self.overruns += 1
            self.missed += skipped
        pause = deadline - now
        if pause > 0:
            self.sleep(pause)
        self.index = index
        return Tick(index, deadline, self.clock(), skipped)


def _p(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def loop_statistics(dt: float, publish_times: Sequence[float], reply_times: dict[int, float],
                    ticks: int | None = None, overruns: int | None = None) -> dict[str, Any]:
    """The figures of one run.

    Parameters
    ----------
    dt : the period asked, s.
    publish_times : instant of each sample published, s (sample ``i`` has sequence ``i``).
    reply_times : ``{sequence: instant its reply arrived}``, s (same clock).
    ticks : how many ticks the schedule had (absolute schedule: each is sampled or missed);
        None: the missed ticks are inferred from the intervals (a timer: an interval of n
        periods, rounded, means n - 1 missed ticks).
    overruns : the schedule's overrun count; None: intervals of 1.5 dt or more.
    """
    times = np.asarray(publish_times, dtype=float)
    intervals = np.diff(times)
    errors = np.abs(intervals - dt)
    if ticks is not None:
        missed = int(ticks) - int(times.size)
    else:
        periods = np.maximum(np.rint(intervals / dt), 1)
        missed = int(np.sum(periods - 1))
    if overruns is None:
        overruns = int(np.sum(intervals >= 1.5 * dt))
    latencies = np.asarray([reply_times[i] - times[i] for i in range(times.size)
                            if i in reply_times], dtype=float)
    return {
        "dt_s": dt,
        "samples": int(times.size),
        "period_error_p50_s": _p(errors, 50),
        "period_error_p99_s": _p(errors, 99),
        "period_error_max_s": float(errors.max()) if errors.size else None,
        "latency_p50_s": _p(latencies, 50),
        "latency_p99_s": _p(latencies, 99),
        "latency_max_s": float(latencies.max()) if latencies.size else None,
        "missed_samples": missed,
        "overruns": int(overruns),
        "lost_replies": int(times.size - latencies.size),
    }


# -- the two processes ---------------------------------------------------------------------------
def _qos():
    from flexarm_plant.ros_support import control_qos

    return control_qos("realtime"), control_qos("realtime", subscription=True)


def _set_priority(priority: int) -> None:
    if priority:
        from flexarm_plant.ros_support import sched_fifo

        refused = sched_fifo(priority)
        if refused:
            print(f"bench loop: warning: {refused}", file=sys.stderr, flush=True)


def run_echo(lifetime: float, priority: int) -> int:
    """Answer every TipMeasurement on ``bench/ping`` with a JointCommand on ``bench/pong``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental.events_executor import EventsExecutor

    from flexarm_interfaces.msg import JointCommand, TipMeasurement

    rclpy.init()
    node = rclpy.create_node("bench_echo")
    pub_qos, sub_qos = _qos()
    pub = node.create_publisher(JointCommand, "bench/pong", pub_qos)
    reply = JointCommand()

    def on_ping(msg: TipMeasurement) -> None:
        reply.measurement_sequence = msg.sequence
        reply.measurement_stamp = msg.header.stamp
        pub.publish(reply)

    node.create_subscription(TipMeasurement, "bench/ping", on_ping, sub_qos)
    executor = EventsExecutor()
    executor.add_node(node)
    _set_priority(priority)
    end = time.monotonic() + lifetime
    try:
        while rclpy.ok() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def run_ping(variant: str, dt: float, duration: float, priority: int, out: Path) -> int:
    """Sample every ``dt`` for ``duration`` s with ``variant``; write the figures to ``out``."""
    import rclpy
    from rclpy.experimental.events_executor import EventsExecutor

    from flexarm_interfaces.msg import JointCommand, TipMeasurement

    rclpy.init()
    node = rclpy.create_node("bench_ping")
    pub_qos, sub_qos = _qos()
    pub = node.create_publisher(TipMeasurement, "bench/ping", pub_qos)
    publish_times: list[float] = []
    replies: dict[int, float] = {}
    clock = time.monotonic

    def on_pong(msg: JointCommand) -> None:
        replies[int(msg.measurement_sequence)] = clock()

    node.create_subscription(JointCommand, "bench/pong", on_pong, sub_qos)
    executor = EventsExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + 30
    while pub.get_subscription_count() < 1 or node.count_publishers("bench/pong") < 1:
        if time.monotonic() > deadline:
            print("bench loop: the echo did not appear", file=sys.stderr)
            return 3
        executor.spin_once(timeout_sec=0.05)
    for _ in range(20):  # let the echo's side match too
        executor.spin_once(timeout_sec=0.05)
    msg = TipMeasurement()

    def sample() -> None:
        now = clock()
        msg.sequence = len(publish_times)
        ns = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        publish_times.append(now)
        pub.publish(msg)

    stop = threading.Event()
    schedule = AbsoluteSchedule(dt)
    count = int(round(duration / dt))
    if variant == "timer":
        state = {"left": count}

        def on_timer() -> None:
            if state["left"] <= 0:
                stop.set()
                return
            state["left"] -= 1
            sample()

        node.create_timer(dt, on_timer)
        _set_priority(priority)
    else:
        def loop() -> None:
            while not stop.is_set():
                tick = schedule.next()
                if tick.index >= count:
                    break
                sample()
            stop.set()

        worker = threading.Thread(target=loop, name="bench-schedule", daemon=True)
        schedule.t0 = clock() + dt
        worker.start()
        _set_priority(priority)  # after the thread exists: it gets the priority too
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)
    drain = time.monotonic() + 0.3
    while time.monotonic() < drain:
        executor.spin_once(timeout_sec=0.02)
    from flexarm_plant.ros_support import sched_other

    sched_other()
    stats = loop_statistics(dt, publish_times, replies,
                            count if variant == "absolute" else None,
                            schedule.overruns if variant == "absolute" else None)
    stats["variant"] = variant
    out.write_text(json.dumps(stats))
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


# -- the command ----------------------------------------------------------------------------------
def bench_loop(dt: float, duration: float, priority: int = 0,
               variants: Sequence[str] = VARIANTS, domain_id: int | None = None,
               env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run the echo and one pinger per variant; ``{variant: figures}`` plus the settings."""
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"--dt must be positive, got {dt}")
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"--duration must be positive, got {duration}")
    if not 0 <= priority <= 99:
        raise ValueError(f"--priority must be in 0..99, got {priority}")
    from .graph import graph_environment

    env, domain, _ = graph_environment(domain_id, env)
    result: dict[str, Any] = {"dt_s": dt, "duration_s": duration, "priority": priority,
                              "domain_id": domain}
    module = [sys.executable, "-m", "flexarm_bringup.bench_loop"]
    lifetime = 60.0 + len(variants) * (duration + 30.0)
    with tempfile.TemporaryDirectory(prefix="flexarm-bench-loop-") as work:
        echo = subprocess.Popen([*module, "echo", "--lifetime", str(lifetime),
                                 "--priority", str(priority)], env=env,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            for variant in variants:
                out = Path(work) / f"{variant}.json"
                done = subprocess.run(
                    [*module, "ping", "--variant", variant, "--dt", repr(dt), "--duration",
                     repr(duration), "--priority", str(priority), "--out", str(out)],
                    env=env, stdin=subprocess.DEVNULL, timeout=duration + 90.0, check=False)
                if done.returncode != 0 or not out.exists():
                    raise RuntimeError(f"bench loop: the {variant} pinger failed "
                                       f"(exit {done.returncode})")
                result[variant] = json.loads(out.read_text())
        finally:
            echo.terminate()
            try:
                echo.wait(timeout=10)
            except subprocess.TimeoutExpired:
                echo.kill()
                echo.wait()
    return result


FIELDS = ("period_error_p50_s", "period_error_p99_s", "period_error_max_s", "latency_p50_s",
          "latency_p99_s", "latency_max_s", "missed_samples", "overruns", "lost_replies",
          "samples")


def print_bench_loop(args) -> int:
    """``flexarm bench loop``: run :func:`bench_loop` and print its figures (``--json``: JSON)."""
    from .output import print_json

    print(f"bench loop: dt {args.dt:g} s, {args.duration:g} s per variant "
          f"({', '.join(VARIANTS)}) ...", file=sys.stderr, flush=True)
    result = bench_loop(args.dt, args.duration, args.priority)
    if getattr(args, "json", False):
        print_json(result)
        return 0
    print(f"dt {args.dt:g} s, {args.duration:g} s each, priority {args.priority}")
    print(f"{'':22}" + "".join(f"{v:>14}" for v in VARIANTS))
    for name in FIELDS:
        cells = []
        for variant in VARIANTS:
            value = result[variant][name]
            if value is None:
                cells.append(f"{'-':>14}")
            elif name.endswith("_s"):
                cells.append(f"{value * 1e3:>11.3f} ms")
            else:
                cells.append(f"{value:>14d}")
        print(f"{name:22}" + "".join(cells))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_loop")
    sub = parser.add_subparsers(dest="role", required=True)
    echo = sub.add_parser("echo")
    echo.add_argument("--lifetime", type=float, default=120.0)
    echo.add_argument("--priority", type=int, default=0)
    ping = sub.add_parser("ping")
    ping.add_argument("--variant", choices=VARIANTS, required=True)
    ping.add_argument("--dt", type=float, required=True)
    ping.add_argument("--duration", type=float, required=True)
    ping.add_argument("--priority", type=int, default=0)
    ping.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.role == "echo":
        return run_echo(args.lifetime, args.priority)
    return run_ping(args.variant, args.dt, args.duration, args.priority, args.out)


if __name__ == "__main__":
    sys.exit(main())
