"""The link relay: the ROS-free model and delay line, and the relay node measured from a bag."""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import pytest

from flexarm_bringup.link import (
    DelayLine,
    LinkConfig,
    LinkError,
    LinkModel,
    cdr_sequence,
    link_parameters,
    link_process_args,
    observer_remap_args,
    parse_fraction,
    parse_seconds,
)


class FakeClock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


# -- model ---------------------------------------------------------------------------------------
def test_config_refuses_out_of_range_values():
    for bad in ({"delay": -1e-3}, {"jitter": float("nan")}, {"loss": 1.0}, {"loss": -0.1},
                {"distribution": "cauchy"}, {"delay": 11.0}):
        with pytest.raises(LinkError):
            LinkConfig(**bad)
    assert not LinkConfig().active
    assert LinkConfig(loss=0.01).active


@pytest.mark.parametrize("distribution", ["normal", "uniform", "exponential"])
def test_model_draws_have_the_asked_mean_deviation_and_loss(distribution):
    config = LinkConfig(delay=0.010, jitter=0.002, loss=0.05, distribution=distribution, seed=7)
    draws = LinkModel(config).draws("tip_measurement", range(40_000))
    kept = [d for d in draws.values() if d is not None]
    loss = 1 - len(kept) / len(draws)
    # 40 000 draws: the standard error of the loss is 0.11 %, of the mean 0.01 ms
    assert loss == pytest.approx(0.05, abs=0.005)
    assert statistics.fmean(kept) == pytest.approx(0.010, abs=1e-4)
    assert statistics.stdev(kept) == pytest.approx(0.002, rel=0.03)
    assert min(kept) >= 0.0


def test_model_is_keyed_by_seed_stream_and_sequence():
    model = LinkModel(LinkConfig(delay=0.01, jitter=0.003, loss=0.2, seed=1))
    forward = [model.draw("joint_command", s) for s in range(500)]
    backward = [model.draw("joint_command", s) for s in reversed(range(500))][::-1]
    assert forward == backward  # order of arrival does not matter
    assert LinkModel(LinkConfig(delay=0.01, jitter=0.003, loss=0.2, seed=1)).draw(
        "joint_command", 17) == forward[17]
    other_stream = [model.draw("tip_measurement", s) for s in range(500)]
    other_seed = [LinkModel(LinkConfig(delay=0.01, jitter=0.003, loss=0.2, seed=2)).draw(
        "joint_command", s) for s in range(500)]
    assert other_stream != forward
    assert other_seed != forward


def test_a_resent_message_gets_a_draw_of_its_own():
    """Lockstep re-sends an unanswered message with its sequence: a message the link dropped
    once must not be dropped on every re-send (the loop would wait forever); the first
    arrival's fate stays the one of (seed, stream, sequence)."""
    config = LinkConfig(delay=0.001, loss=0.5, seed=3)
    model = LinkModel(config)
    line = DelayLine(model, clock=FakeClock())
    dropped = [s for s in range(100) if model.draw("tip_measurement", s) is None]
    assert dropped
    for seq in dropped:
        assert line.push("tip_measurement", seq, seq) is None  # the first arrival: as drawn
    # re-sent until through: every one gets through within a few attempts (p = 0.5 each)
    attempts = {}
    for seq in dropped:
        for attempt in range(1, 40):
            if line.push("tip_measurement", seq, seq) is not None:
                attempts[seq] = attempt
                break
    assert set(attempts) == set(dropped)
    assert max(attempts.values()) > 1  # not simply "a repeat always passes"
    counters = line.counters["tip_measurement"]
    assert counters.repeated == sum(attempts.values())
    assert model.draw("tip_measurement", dropped[0], 0) is None


def test_zero_link_delivers_everything_at_once():
    model = LinkModel(LinkConfig())
    assert all(model.draw("tip_measurement", s) == 0.0 for s in range(1000))


def test_delay_line_releases_at_arrival_plus_draw_with_a_fake_clock():
    clock = FakeClock()
    config = LinkConfig(delay=0.005, jitter=0.002, loss=0.3, seed=11)
    line = DelayLine(LinkModel(config), clock=clock)
    expected = LinkModel(config).draws("tip_measurement", range(200))
    releases = {}
    for seq in range(200):
        clock.t = 100.0 + seq * 0.001
        releases[seq] = line.push("tip_measurement", seq, f"m{seq}")
    for seq, draw in expected.items():
        if draw is None:
            assert releases[seq] is None
        else:
            assert releases[seq] == pytest.approx(100.0 + seq * 0.001 + draw, abs=1e-12)
    assert line.due(now=100.0 - 1.0) == []
    released = []
    t = 100.0
    while line.in_flight():
        t += 0.0005
        for _stream, item, release in line.due(now=t):
            assert release <= t
            released.append((release, item))
    assert [r for r, _ in released] == sorted(r for r, _ in released)
    kept = sorted((r, f"m{s}") for s, r in releases.items() if r is not None)
    assert released == kept
    counters = line.counters["tip_measurement"]
    assert counters.received == 200
    assert counters.dropped == sum(d is None for d in expected.values())
    assert counters.forwarded == 200 - counters.dropped
    assert 0 <= counters.max_release_lateness <= 0.0005 + 1e-12


def test_delay_line_fifo_keeps_the_order():
    clock = FakeClock(0.0)
    line = DelayLine(LinkModel(LinkConfig(delay=0.004, jitter=0.003, seed=5, fifo=True)),
                     clock=clock)
    for seq in range(300):
        clock.t = seq * 0.001
        line.push("joint_command", seq, seq)
    order = [item for _, item, _ in line.due(now=10.0)]
    assert order == list(range(300))


def test_delay_line_passes_unreadable_messages_with_the_mean_delay():
    clock = FakeClock(1.0)
    line = DelayLine(LinkModel(LinkConfig(delay=0.002, loss=0.5)), clock=clock)
    assert line.push("tip_measurement", None, b"x") == pytest.approx(1.002)
    assert line.counters["tip_measurement"].unreadable == 1


def test_cdr_sequence_reads_what_rclpy_serializes():
    from rclpy.serialization import serialize_message

    from flexarm_interfaces.msg import JointCommand, TipMeasurement

    for frame_id in ("", "w", "world", "abcdefgh", "a-much-longer-frame-name"):
        for cls in (TipMeasurement, JointCommand):
            msg = cls()
            msg.header.frame_id = frame_id
            msg.header.stamp.sec = 12345
            msg.sequence = 2**40 + 3
            assert cdr_sequence(serialize_message(msg)) == 2**40 + 3
    with pytest.raises(LinkError):
        cdr_sequence(b"\x00\x01\x00\x00")


def test_parsers_and_runner_arguments():
    assert parse_seconds("2ms") == pytest.approx(0.002)
    assert parse_seconds("500us") == pytest.approx(0.0005)
    assert parse_seconds("0.5 ms") == pytest.approx(0.0005)
    assert parse_seconds("0.003") == pytest.approx(0.003)
    assert parse_fraction("1%") == pytest.approx(0.01)
    assert parse_fraction("0.2") == pytest.approx(0.2)
    for bad in ("abc", "-1ms", "inf"):
        with pytest.raises(LinkError):
            parse_seconds(bad)
    for bad in ("100%", "x%", "-0.1"):
        with pytest.raises(LinkError):
            parse_fraction(bad)
    assert observer_remap_args() == ["-r", "tip_measurement:=link/tip_measurement",
                                     "-r", "joint_command:=link/joint_command"]
    config = LinkConfig(delay=0.002, jitter=0.0005, loss=0.01, seed=4, fifo=True)
    argv = link_process_args(config, "lockstep")
    assert argv[:3] == [sys.executable, "-m", "flexarm_bringup.link"]
    params = dict(a.split(":=", 1) for a in argv[argv.index("--ros-args") + 1:] if ":=" in a)
    assert params == {"delay": "0.002", "jitter": "0.0005", "loss": "0.01", "seed": "4",
                      "fifo": "true", "jitter_distribution": "normal",
                      "timing_mode": "lockstep"}
    assert link_parameters(config)["jitter_distribution"] == "normal"


# -- the relay node, measured from a bag --------------------------------------------------------
RATE_HZ = 500.0
COUNT = 4000
#: the first messages may cross before the recorder has matched the relay's publishers (up to
#: 1.3 s seen under load); the measurement starts at the first message recorded behind the link
#: and must cover at least this many
MEASURED = 2500
PRIORITY = 20 if os.geteuid() == 0 else 0
ASKED = LinkConfig(delay=0.010, jitter=0.002, loss=0.10, seed=20261215)


def _read_bag(bag: Path) -> dict[str, dict[int, int]]:
    """{topic: {sequence: reception time ns}} of every message in the bag."""
    from rosbags.rosbag2 import Reader

    out: dict[str, dict[int, int]] = {}
    with Reader(bag) as reader:
        for connection, timestamp, raw in reader.messages():
            out.setdefault(connection.topic, {})[cdr_sequence(raw)] = timestamp
    return out


def _wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_relay_delay_jitter_and_loss_measured_from_a_bag(spawn, rclpy_context, tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from flexarm_interfaces.msg import JointCommand, TipMeasurement

    bag = tmp_path / "bag"
    ready = tmp_path / "ready.json"
    topics = ["/tip_measurement", "/link/tip_measurement", "/joint_command",
              "/link/joint_command"]
    # lockstep: reliable control topics, so that every message lost is one the link dropped;
    # SCHED_FIFO (where allowed) for the relay and the recorder, as `flexarm run --priority`
    # gives the nodes: on a shared 2-core machine the other processes' load is otherwise part
    # of the measured jitter
    relay = spawn(link_process_args(ASKED, "lockstep", priority=PRIORITY)[1:], name="link")
    recorder = spawn(["-m", "flexarm_bringup.recorder", "--output", str(bag), "--executor",
                      "single", "--priority", str(max(0, PRIORITY - 1)), "--ready-file", str(ready),
                      "--topics", *topics,
                      "--qos", *[f"{t}=reliable,depth=1000" for t in topics]],
                     name="recorder")

    node = rclpy.create_node("link_peer", context=rclpy_context)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    tip_pub = node.create_publisher(TipMeasurement, "/tip_measurement", qos)
    cmd_pub = node.create_publisher(JointCommand, "/link/joint_command", qos)

    def subscribed() -> bool:
        assert relay.poll() is None, relay.output()
        assert recorder.poll() is None, recorder.output()
        if not ready.exists():
            return False
        if len(json.loads(ready.read_text()).get("subscribed", [])) < 4:
            return False
        return tip_pub.get_subscription_count() >= 2 and cmd_pub.get_subscription_count() >= 2

    _wait_for(subscribed, 30.0, "the relay and the recorder to subscribe")
    time.sleep(0.5)  # the recorder's matching with the relay's publishers
    tip, cmd = TipMeasurement(), JointCommand()
    tip.header.frame_id = cmd.header.frame_id = "world"
    start = time.monotonic()
    for seq in range(COUNT):
        target = start + seq / RATE_HZ
        pause = target - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        wall = time.time_ns()
        tip.header.stamp.sec, tip.header.stamp.nanosec = divmod(wall, 1_000_000_000)
        cmd.header.stamp = cmd.measurement_stamp = tip.header.stamp
        tip.sequence = cmd.sequence = cmd.measurement_sequence = seq
        tip_pub.publish(tip)
        cmd_pub.publish(cmd)
    time.sleep(1.0)  # the last messages through the link
    node.destroy_node()
    assert recorder.stop() == 0, recorder.output()
    relay.stop()
    report = [line for line in relay.output().splitlines() if line.startswith("FLEXARM_REPORT ")]
    assert report, relay.output()
    streams = json.loads(report[-1].split(" ", 1)[1])["streams"]

    recorded = _read_bag(bag)
    model = LinkModel(ASKED)
    pairs = (("tip_measurement", "/tip_measurement", "/link/tip_measurement"),
             ("joint_command", "/link/joint_command", "/joint_command"))
    for stream, source, sink in pairs:
        sent, delivered = recorded[source], recorded.get(sink, {})
        assert len(sent) == COUNT, f"{source}: {len(sent)} of {COUNT} recorded"
        assert delivered and min(delivered) <= COUNT - MEASURED, f"{sink}: from {min(delivered)}"
        first = min(delivered)
        sent = {s: t for s, t in sent.items() if s >= first}
        drawn = model.draws(stream, sent)
        # exactly the messages the seeded model keeps cross the link
        assert set(delivered) == {s for s, d in drawn.items() if d is not None}
        assert streams[stream]["received"] == COUNT
        assert streams[stream]["dropped"] == sum(d is None for d in model.draws(
            stream, range(COUNT)).values())
        loss = 1 - len(delivered) / len(sent)
        delays = sorted((delivered[s] - sent[s]) * 1e-9 for s in delivered)
        residual = sorted((delivered[s] - sent[s]) * 1e-9 - drawn[s] for s in delivered)
        mean = statistics.fmean(delays)
        q1, _, q3 = statistics.quantiles(delays, n=4)
        jitter = (q3 - q1) / 1.3490  # the normal's deviation from its interquartile range
        print(f"\n{stream}: asked delay {ASKED.delay * 1e3:.2f} ms, jitter "
              f"{ASKED.jitter * 1e3:.2f} ms, loss {ASKED.loss:.1%}; measured delay "
              f"{mean * 1e3:.3f} ms (p50 {statistics.median(delays) * 1e3:.3f}), jitter "
              f"{jitter * 1e3:.3f} ms (stdev {statistics.stdev(delays) * 1e3:.3f}), loss "
              f"{loss:.2%}; relay's own delay p50 {residual[len(residual) // 2] * 1e6:.0f} us, "
              f"p99 {residual[int(0.99 * len(residual))] * 1e6:.0f} us")
        # the loss over every message the relay received: fixed by the seed, so this checks the
        # relay against what was asked without a sampling margin (the model's long-run rate is
        # checked above over 40 000 draws); the bag's loss equals the model's by the set check
        assert streams[stream]["dropped"] / COUNT == pytest.approx(ASKED.loss, rel=0.10)
        assert mean == pytest.approx(ASKED.delay, rel=0.10)
        assert jitter == pytest.approx(ASKED.jitter, rel=0.10)
