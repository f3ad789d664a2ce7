"""The Foxglove live view (:mod:`flexarm_bringup.foxglove_bridge`).

Integration: a bridge process on a test domain, a Foxglove WebSocket protocol client
(tests/_foxglove_client.py, written from the protocol's spec) subscribed to every channel it
advertises, and a lockstep run of the graph on the same domain: every channel delivers, every
message decodes (JSON, and the SceneUpdate protobuf through the advertised descriptor), and the
client received exactly what the bridge logged. Also ``flexarm run --foxglove PORT``.
"""

from __future__ import annotations

import json
import math
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from _foxglove_client import SUBPROTOCOLS, collect

REPORT_PREFIX = "FLEXARM_REPORT "
EXPECTED = {
    "/flexarm/scene": ("protobuf", "foxglove.SceneUpdate"),
    "/flexarm/joints": ("json", "flexarm.Joints"),
    "/flexarm/tip": ("json", "flexarm.Tip"),
    "/flexarm/command": ("json", "flexarm.Command"),
    "/flexarm/timing": ("json", "flexarm.Timing"),
}


def flexarm_argv() -> list[str]:
    path = shutil.which("flexarm")
    return [path] if path else [sys.executable, "-m", "flexarm_bringup.cli"]


def bridge_argv() -> tuple[list[str], bool]:
    path = shutil.which("foxglove_bridge")
    return ([path], False) if path else (["-m", "flexarm_bringup.foxglove_bridge"], True)


def wait_for(predicate, timeout: float, what: str, child=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if child is not None and child.poll() is not None:
            pytest.fail(f"{what}: exited with {child.poll()}:\n{child.output()}")
        time.sleep(0.05)
    pytest.fail(f"timed out waiting for {what}" + (f":\n{child.output()}" if child else ""))


def served_port(child) -> int | None:
    for line in child.output().splitlines():
        if line.startswith("foxglove_bridge: serving ws://127.0.0.1:"):
            return int(line.split("ws://127.0.0.1:")[1].split()[0])
    return None


def bridge_report(output: str) -> dict:
    lines = [line for line in output.splitlines() if line.startswith(REPORT_PREFIX)]
    assert lines, output[-2000:]
    return json.loads(lines[-1][len(REPORT_PREFIX):])


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Collector(threading.Thread):
    """The protocol client in a thread: subscribes, then collects until told to stop."""

    def __init__(self, port: int, duration: float = 240.0):
        super().__init__(daemon=True)
        self.port, self.duration = port, duration
        self.subscribed = threading.Event()
        self.stop_at: float | None = None
        self.session = None
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.session = collect(
                "127.0.0.1", self.port, self.duration,
                until=lambda: self.stop_at is not None and time.monotonic() > self.stop_at,
                on_subscribed=lambda _s: self.subscribed.set())
        except BaseException as error:  # noqa: BLE001 - reported by the test
            self.error = error

    def finish(self, after: float = 2.0) -> None:
        self.stop_at = time.monotonic() + after
        self.join(timeout=after + 30)


def check_session(session, counts: dict[str, int] | None = None) -> None:
    assert session.subprotocol in SUBPROTOCOLS
    assert session.server_info and session.server_info["op"] == "serverInfo"
    advertised = {c["topic"]: (c["encoding"], c["schemaName"]) for c in session.channels.values()}
    assert advertised == EXPECTED
    for topic in EXPECTED:
        assert session.messages.get(topic), f"nothing received on {topic}"
        if counts is not None:
            assert len(session.messages[topic]) == counts[topic], topic
    scene = session.messages["/flexarm/scene"][-1]
    (entity,) = scene["entities"]
    assert entity["frame_id"] == "world" and entity["id"] == "arm"
    points = entity["lines"][0]["points"]
    assert len(points) >= 5  # joint and nodes of the 12-element plant
    length = sum(math.dist([a.get(k, 0.0) for k in "xyz"], [b.get(k, 0.0) for k in "xyz"])
                 for a, b in zip(points, points[1:]))
    assert 2.0 < length < 10.0  # a beam of metres, not garbage (fig8: l + d about 4.6 m)
    assert len(entity["spheres"]) == 2  # target and tip
    for topic in ("/flexarm/joints", "/flexarm/tip", "/flexarm/command", "/flexarm/timing"):
        for message in session.messages[topic]:
            assert all(isinstance(v, (int, float)) and math.isfinite(v)
                       for v in message.values()), (topic, message)


@pytest.mark.integration
def test_protocol_client_sees_every_channel_of_a_lockstep_run(spawn, ros_env, tmp_path):
    argv, python = bridge_argv()
    bridge = spawn([*argv, "--ros-args", "-p", "port:=0"], python=python, name="bridge")
    port = wait_for(lambda: served_port(bridge), 30, "the bridge's server", bridge)
    client = Collector(port)
    client.start()
    assert client.subscribed.wait(30), client.error
    work = tmp_path / "work"
    run = subprocess.run(
        [*flexarm_argv(), "run", "--case", "fig8", "--dt", "0.004", "--mode", "lockstep",
         "--duration", "3", "--work-dir", str(work), "--json"],
        env=ros_env, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout)
    client.finish()
    assert client.error is None, repr(client.error)
    assert bridge.stop() is not None
    report = bridge_report(bridge.output())
    check_session(client.session, report["logged"])
    assert report["received"]["arm_markers"] > 0 and report["received"]["plant_state"] > 0
    # the last joint state the client saw is the plant's final state (held after the run)
    last = client.session.messages["/flexarm/joints"][-1]
    final = result["final_state"]
    assert last["theta_deg"] == pytest.approx(math.degrees(final["theta"]), abs=1e-9)
    assert last["phi_deg"] == pytest.approx(math.degrees(final["phi"]), abs=1e-9)
    print("\nchannels as the client saw them: "
          + json.dumps({t: [c["encoding"], c["schemaName"], len(client.session.messages[t])]
                        for t, c in ((c["topic"], c) for c in
                                     client.session.channels.values())}))


@pytest.mark.integration
def test_flexarm_run_foxglove_serves_the_run(ros_env, tmp_path):
    port = free_port()
    work = tmp_path / "work"
    proc = subprocess.Popen(
        [*flexarm_argv(), "run", "--case", "fig8", "--dt", "0.004", "--mode", "lockstep",
         "--duration", "20", "--work-dir", str(work), "--json", "--foxglove", str(port)],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = None
    try:
        def connect():
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return True
            except OSError:
                return proc.poll() is not None

        wait_for(connect, 60, "the bridge's port")
        client = Collector(port)
        client.start()
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    assert f"ws://127.0.0.1:{port}" in err
    client.finish(after=0.5)
    assert client.error is None, repr(client.error)
    session = client.session
    assert session.subprotocol in SUBPROTOCOLS
    assert {c["topic"] for c in session.channels.values()} == set(EXPECTED)
    assert session.messages.get("/flexarm/joints"), "no joint angles while the run went on"
    log = Path(work) / "foxglove_bridge.log"
    assert REPORT_PREFIX in log.read_text()  # the bridge was stopped with the run
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()


def test_core_converts_and_rate_limits():
    from flexarm_bringup.foxglove_bridge import BridgeCore

    logged = []
    core = BridgeCore(lambda topic, payload, t: logged.append((topic, payload)),
                      plot_rate_hz=10.0)
    for i in range(5):  # 5 states 10 ms apart at 10 Hz: only the first passes
        core.on_plant_state(time_s=0.01 * i, theta=math.pi / 2, phi=math.pi / 4, theta_dot=0.0,
                            phi_dot=1.0, theta_tip=0.0, phi_tip=0.0, slide=0.1,
                            tip=(1.0, 2.0, 3.0), status=0, command_stamp_ns=10**9,
                            command_received_ns=10**9 + 2 * 10**6, now=0.01 * i)
    joints = [p for t, p in logged if t == "/flexarm/joints"]
    assert len(joints) == 1
    assert joints[0]["theta_deg"] == pytest.approx(90.0)
    assert joints[0]["phi_dot_deg_s"] == pytest.approx(math.degrees(1.0))
    core.on_plant_state(time_s=0.2, theta=0.0, phi=0.0, theta_dot=0.0, phi_dot=0.0,
                        theta_tip=0.0, phi_tip=0.0, slide=0.1, tip=(1.0, 2.0, 3.0), status=0,
                        command_stamp_ns=0, command_received_ns=0, now=0.2)
    assert core.counts["/flexarm/joints"] == 2
    core.on_command(theta_acceleration=1.0, phi_acceleration=2.0, mode=1, sequence=7,
                    sample_period=0.004, stamp_ns=5 * 10**6, measurement_stamp_ns=4 * 10**6,
                    missed_samples=0, now=1.0)
    timing = [p for t, p in logged if t == "/flexarm/timing"][-1]
    assert timing["sample_period_ms"] == pytest.approx(4.0)
    assert timing["compute_ms"] == pytest.approx(1.0)
    assert timing["command_latency_ms"] == pytest.approx(2.0)


def test_scene_update_has_the_arm_target_and_tip():
    pytest.importorskip("foxglove")
    from _foxglove_client import ProtobufDecoder
    from flexarm_bringup.foxglove_bridge import scene_update

    points = [(0.5, 0.25, 0.125), (1.0, 0.5, 0.25), (2.0, 0.1, 0.75)]
    update = scene_update(points, 0.05, (2.0, 0.0, 0.0), 0.1, (2.0, 0.1, 0.0), 1.25)
    schema = update.get_schema()
    decoded = ProtobufDecoder(schema.data).decode(schema.name, update.encode())
    (entity,) = decoded["entities"]
    assert entity["frame_id"] == "world"
    assert [(p["x"], p["y"], p["z"]) for p in entity["lines"][0]["points"]] == points
    assert len(entity["spheres"]) == 2
    assert entity["timestamp"] == {"seconds": 1, "nanos": 250_000_000}  # google.protobuf
