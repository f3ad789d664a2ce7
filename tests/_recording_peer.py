"""Publisher process for tests/test_recording.py (and for measuring the recorder by hand).

Publishes the four flexarm_interfaces messages (on the node graph's topic names, or under
``--prefix``) at ``--rate`` Hz with consecutive ``sequence`` numbers from 0, after waiting
until ``--wait-subscribers`` subscriptions are matched on every topic. Stops after
``--count`` rounds, ``--duration`` seconds, or on SIGINT/SIGTERM, and writes
``{topic: published}`` as JSON to ``--out``, rewritten every ``--progress-every`` rounds so a
test can tell how far it got.

    python tests/_recording_peer.py --rate 1000 --duration 5 --qos best_effort --out pub.json
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

NAMES = ("tip_measurement", "joint_command", "plant_state", "observer_state")
N_NODES = 12
N_HAT = 4


def _write(path: Path | None, data: dict) -> None:
    if path is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--duration", type=float, default=None)
    parser.add_argument("--count", type=int, default=None)
    parser.add_argument("--qos", choices=("best_effort", "reliable"), default="best_effort")
    parser.add_argument("--depth", type=int, default=1)
    parser.add_argument("--prefix", default="")
    parser.add_argument("--wait-subscribers", type=int, default=1)
    parser.add_argument("--wait-timeout", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--progress-every", type=int, default=100)
    parser.add_argument("--lifetime", type=float, default=120.0)
    parser.add_argument("--burst", type=int, default=1,
                        help="publish this many rounds back to back at each tick")
    args = parser.parse_args()

    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header

    from flexarm_interfaces.msg import JointCommand, ObserverState, PlantState, TipMeasurement

    stop = {"flag": False}

    def _on_signal(signum, frame):  # noqa: ARG001
        stop["flag"] = True

    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    node = rclpy.create_node("recording_peer")
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=args.depth,
        reliability=(ReliabilityPolicy.BEST_EFFORT if args.qos == "best_effort"
                     else ReliabilityPolicy.RELIABLE),
        durability=DurabilityPolicy.VOLATILE,
    )
    classes = (TipMeasurement, JointCommand, PlantState, ObserverState)
    topics = [f"{args.prefix}/{name}" for name in NAMES]
    pubs = [node.create_publisher(cls, topic, qos) for cls, topic in zip(classes, topics)]

    start = time.monotonic()
    while any(p.get_subscription_count() < args.wait_subscribers for p in pubs):
        if stop["flag"] or time.monotonic() - start > args.wait_timeout:
            print("peer: subscribers did not appear", file=sys.stderr)
            node.destroy_node()
            rclpy.try_shutdown()
            return 3
        time.sleep(0.02)
    time.sleep(0.2)  # let the other side finish matching

    tip = TipMeasurement()
    cmd = JointCommand()
    state = PlantState()
    obs = ObserverState()
    state.u_y = [0.001 * i for i in range(N_NODES)]
    state.u_y_dot = [0.002 * i for i in range(N_NODES)]
    state.u_z = [0.003 * i for i in range(N_NODES)]
    state.u_z_dot = [0.004 * i for i in range(N_NODES)]
    obs.estimate_theta = [0.1 * i for i in range(2 * N_HAT + 2)]
    obs.estimate_phi = [0.2 * i for i in range(2 * N_HAT + 2)]
    period = 1.0 / args.rate
    published = {t: 0 for t in topics}
    seq = 0
    t0 = time.monotonic()
    hard_stop = t0 + args.lifetime
    next_tick = t0
    while not stop["flag"]:
        now = time.monotonic()
        if args.count is not None and seq >= args.count:
            break
        if args.duration is not None and now - t0 >= args.duration:
            break
        if now > hard_stop:
            break
        wall = time.time_ns()
        stamp = Time(sec=wall // 1_000_000_000, nanosec=wall % 1_000_000_000)
        header = Header(stamp=stamp, frame_id="world")
        tip.header = header
        tip.sequence = seq
        tip.tip_position = Point(x=1.0, y=float(seq), z=0.5)
        cmd.header = header
        cmd.sequence = seq
        cmd.measurement_sequence = seq
        cmd.measurement_stamp = stamp
        cmd.theta_acceleration = 0.5 * seq
        cmd.sample_period = period
        state.header = header
        state.sequence = seq
        state.theta = 1e-3 * seq
        state.command_sequence = seq
        state.command_stamp = stamp
        state.command_received = stamp
        obs.header = header
        obs.sequence = seq
        obs.sample_period = period
        for pub, msg, topic in zip(pubs, (tip, cmd, state, obs), topics):
            pub.publish(msg)
            published[topic] += 1
        seq += 1
        if seq % args.burst:
            continue  # the next round of the burst at once
        if seq % args.progress_every == 0:
            _write(args.out, {"published": published, "done": False})
        next_tick += period
        delay = next_tick - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -0.1:  # far behind: do not try to catch up in a burst
            next_tick = time.monotonic()
    _write(args.out, {"published": published, "done": True,
                      "elapsed_s": time.monotonic() - t0, "rounds": seq})
    time.sleep(0.5)  # let the last samples (and any retransmissions) reach the subscribers
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
