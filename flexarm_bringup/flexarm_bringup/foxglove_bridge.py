"""``foxglove_bridge``: the running graph live in the Foxglove app (``ros2 run flexarm_bringup
foxglove_bridge``, ``flexarm run ... --foxglove [PORT]``).

An rclpy node that listens to the graph (best effort, so it never holds a publisher back) and
serves what it hears over the Foxglove WebSocket protocol (``foxglove.websocket.v1``) with the
``foxglove-sdk`` server, on ``127.0.0.1:8765`` by default:

``/flexarm/scene`` (``foxglove.SceneUpdate``, protobuf)
    The deflected arm as a line through its nodes (from ``arm_markers``), the target and the tip
    (from ``plant_state``) as spheres, in the fixed frame ``world``.
``/flexarm/joints`` (JSON)
    Plant time and the joint and tip angles from ``plant_state`` (degrees, deg/s), the slide (m).
``/flexarm/tip`` (JSON)
    Tip position (m) from ``plant_state`` and the observer's tip error ``delta`` (m).
``/flexarm/command`` (JSON)
    Joint accelerations (rad/s^2) and control mode from ``joint_command``.
``/flexarm/timing`` (JSON)
    Sample period in force, command computation time (command stamp - its measurement's stamp),
    command latency at the plant (arrival - stamp), measurement rate seen here, missed and late
    samples (ms, Hz, counts).

Every JSON channel has a JSON schema, so the Plot panel offers its fields. Channels are
rate-limited on wall time (``scene_rate_hz``, ``plot_rate_hz``): a lockstep run that goes
faster than real time shows a thinned stream. The core (:class:`BridgeCore`) is ROS-free; the
node only converts messages to plain values.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

#: Where the server listens by default (loopback only: open it on this machine).
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Fixed frame of the scene (the plant's frame id).
FRAME_ID = "world"

#: Channels and the JSON schemas of the plottable ones.
SCENE_TOPIC = "/flexarm/scene"


def _number_schema(title: str, fields: Mapping[str, str]) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {name: {"type": "number", "description": text}
                       for name, text in fields.items()},
    }


JSON_CHANNELS: dict[str, dict[str, Any]] = {
    "/flexarm/joints": _number_schema("flexarm.Joints", {
        "time_s": "plant time (s)",
        "theta_deg": "joint angle theta (deg)",
        "phi_deg": "joint angle phi (deg)",
        "theta_dot_deg_s": "joint rate theta (deg/s)",
        "phi_dot_deg_s": "joint rate phi (deg/s)",
        "theta_tip_deg": "tip angle theta_tip (deg)",
        "phi_tip_deg": "tip angle phi_tip (deg)",
        "slide_m": "slide d (m)",
        "status": "PlantState status",
    }),
    "/flexarm/tip": _number_schema("flexarm.Tip", {
        "time_s": "plant time (s)",
        "x_m": "tip x* (m)", "y_m": "tip y* (m)", "z_m": "tip z* (m)",
        "error_m": "observer's tip error |delta| (m)",
        "delta_y_m": "delta_y (m)", "delta_z_m": "delta_z (m)",
    }),
    "/flexarm/command": _number_schema("flexarm.Command", {
        "theta_acceleration": "commanded theta acceleration (rad/s^2)",
        "phi_acceleration": "commanded phi acceleration (rad/s^2)",
        "mode": "0 coarse, 1 fine, 2 hold",
        "sequence": "command sequence",
    }),
    "/flexarm/timing": _number_schema("flexarm.Timing", {
        "sample_period_ms": "observer sample period in force (ms)",
        "compute_ms": "command stamp - its measurement's stamp (ms)",
        "command_latency_ms": "arrival at the plant - command stamp (ms)",
        "measurement_rate_hz": "tip measurements per second of wall time seen by the bridge",
        "missed_samples": "observer's missed samples",
        "late_samples": "observer's late samples",
    }),
}
TOPICS = (SCENE_TOPIC, *JSON_CHANNELS)


def _deg(value: float) -> float:
    return math.degrees(float(value))


@dataclass
class RateLimit:
    """At most ``rate_hz`` events per second of wall time (0 = no limit)."""

    rate_hz: float
    last: float = -math.inf

    def ready(self, now: float) -> bool:
        if self.rate_hz <= 0 or now - self.last >= 1.0 / self.rate_hz:
            self.last = now
            return True
        return False


@dataclass
class BridgeCore:
    """Builds the channel payloads from plain values and logs them to the foxglove channels.

    ``sink(topic, payload, log_time_ns)`` receives every payload (JSON channels: a dict; the
    scene: a ``foxglove.messages.SceneUpdate``); :meth:`foxglove_sink` makes one that logs to
    the SDK's channels. ``counts`` holds the payloads logged per topic.
    """

    sink: Any
    scene_rate_hz: float = 30.0
    plot_rate_hz: float = 100.0
    counts: dict[str, int] = field(default_factory=lambda: {t: 0 for t in TOPICS})
    _limits: dict[str, RateLimit] = field(default_factory=dict)
    _tip: tuple[float, float, float] | None = None
    _delta: tuple[float, float, float] | None = None
    _plant_time: float = 0.0
    _measurements: list[float] = field(default_factory=list)
    _timing: dict[str, float] = field(default_factory=dict)

    def _emit(self, topic: str, payload: Any, now: float) -> None:
        limit = self._limits.get(topic)
        if limit is None:
            rate = self.scene_rate_hz if topic == SCENE_TOPIC else self.plot_rate_hz
            limit = self._limits[topic] = RateLimit(rate)
        if not limit.ready(now):
            return
        self.sink(topic, payload, time.time_ns())
        self.counts[topic] += 1

    # -- inputs (SI units, plant time in s) -------------------------------------------------
    def on_plant_state(self, *, time_s: float, theta: float, phi: float, theta_dot: float,
                       phi_dot: float, theta_tip: float, phi_tip: float, slide: float,
                       tip: Sequence[float], status: int, command_stamp_ns: int,
                       command_received_ns: int, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._tip = (float(tip[0]), float(tip[1]), float(tip[2]))
        self._plant_time = float(time_s)
        self._emit("/flexarm/joints", {
            "time_s": float(time_s), "theta_deg": _deg(theta), "phi_deg": _deg(phi),
            "theta_dot_deg_s": _deg(theta_dot), "phi_dot_deg_s": _deg(phi_dot),
            "theta_tip_deg": _deg(theta_tip), "phi_tip_deg": _deg(phi_tip),
            "slide_m": float(slide), "status": int(status)}, now)
        tip_payload = {"time_s": float(time_s), "x_m": self._tip[0], "y_m": self._tip[1],
                       "z_m": self._tip[2]}
        if self._delta is not None:
            tip_payload.update(error_m=math.sqrt(sum(d * d for d in self._delta)),
                               delta_y_m=self._delta[1], delta_z_m=self._delta[2])
        self._emit("/flexarm/tip", tip_payload, now)
        if command_stamp_ns and command_received_ns:
            self._timing["command_latency_ms"] = (command_received_ns - command_stamp_ns) * 1e-6

    def on_measurement(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._measurements.append(now)
        while self._measurements and now - self._measurements[0] > 1.0:
            self._measurements.pop(0)

    def on_command(self, *, theta_acceleration: float, phi_acceleration: float, mode: int,
                   sequence: int, sample_period: float, stamp_ns: int,
                   measurement_stamp_ns: int, missed_samples: int,
                   now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._emit("/flexarm/command", {
            "theta_acceleration": float(theta_acceleration),
            "phi_acceleration": float(phi_acceleration), "mode": int(mode),
            "sequence": int(sequence)}, now)
        timing = dict(self._timing)
        timing.update(sample_period_ms=float(sample_period) * 1e3,
                      missed_samples=int(missed_samples),
                      measurement_rate_hz=float(len(self._measurements)))
        if stamp_ns and measurement_stamp_ns:
            timing["compute_ms"] = (stamp_ns - measurement_stamp_ns) * 1e-6
        self._timing = timing
        self._emit("/flexarm/timing", timing, now)

    def on_observer_state(self, *, delta: Sequence[float], late_samples: int) -> None:
        self._delta = (float(delta[0]), float(delta[1]), float(delta[2]))
        self._timing["late_samples"] = int(late_samples)

    def on_arm(self, *, points: Sequence[Sequence[float]], thickness: float,
               target: Sequence[float] | None, target_size: float,
               now: float | None = None) -> None:
        """The arm's node positions (m, fixed frame): one scene update."""
        now = time.monotonic() if now is None else now
        limit = self._limits.setdefault(SCENE_TOPIC, RateLimit(self.scene_rate_hz))
        if limit.rate_hz > 0 and now - limit.last < 1.0 / limit.rate_hz:
            return
        self._emit(SCENE_TOPIC, scene_update(points, thickness, target, target_size,
                                             self._tip, self._plant_time), now)


def scene_update(points, thickness: float, target, target_size: float, tip,
                 plant_time: float):
    """A ``foxglove.messages.SceneUpdate``: arm line, target and tip spheres (m, frame world)."""
    from foxglove.messages import (
        Color,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        Timestamp,
        Vector3,
    )

    sec = int(plant_time)
    stamp = Timestamp(sec=sec, nsec=int(round((plant_time - sec) * 1e9)) % 1_000_000_000)
    identity = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    line = LinePrimitive(
        type=LinePrimitiveLineType.LineStrip,
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=identity),
        thickness=float(thickness), scale_invariant=False,
        points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points],
        color=Color(r=0.8, g=0.8, b=0.85, a=1.0))

    def sphere(center, size, color):
        return SpherePrimitive(
            pose=Pose(position=Vector3(x=float(center[0]), y=float(center[1]),
                                       z=float(center[2])), orientation=identity),
            size=Vector3(x=size, y=size, z=size), color=color)

    spheres = []
    if target is not None:
        spheres.append(sphere(target, target_size, Color(r=0.1, g=0.8, b=0.2, a=0.8)))
    if tip is not None:
        spheres.append(sphere(tip, 0.6 * target_size, Color(r=0.9, g=0.3, b=0.1, a=1.0)))
    entity = SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id="arm", lines=[line],
                         spheres=spheres)
    return SceneUpdate(entities=[entity])


def foxglove_sink(context=None):
    """The channels on the SDK (default context) and a sink that logs to them."""
    import foxglove
    from foxglove.channels import SceneUpdateChannel

    channels: dict[str, Any] = {SCENE_TOPIC: SceneUpdateChannel(SCENE_TOPIC, context=context)}
    for topic, schema in JSON_CHANNELS.items():
        channels[topic] = foxglove.Channel(topic, schema=schema, context=context)

    def sink(topic: str, payload: Any, log_time_ns: int) -> None:
        channels[topic].log(payload, log_time=log_time_ns)

    return channels, sink


# -- the rclpy node ----------------------------------------------------------------------------


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_node():
    """The ``foxglove_bridge`` node (rclpy imported here: the core above needs no ROS)."""
    import foxglove
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from visualization_msgs.msg import MarkerArray

    from flexarm_interfaces.msg import JointCommand, ObserverState, PlantState, TipMeasurement
    from flexarm_plant.ros_support import declare

    listen = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)

    class FoxgloveBridge(Node):
        def __init__(self) -> None:
            super().__init__("foxglove_bridge")
            host = declare(self, "host", DEFAULT_HOST,
                           "address the WebSocket server listens on (loopback by default)",
                           read_only=True)
            port = declare(self, "port", DEFAULT_PORT,
                           "TCP port of the WebSocket server (0: a free one, printed)",
                           read_only=True, int_range=(0, 65535))
            scene_rate = declare(self, "scene_rate_hz", 30.0,
                                 "scene updates per second of wall time (0 = every arm_markers)",
                                 fp_range=(0.0, 1000.0))
            plot_rate = declare(self, "plot_rate_hz", 100.0,
                                "plottable messages per second of wall time and channel "
                                "(0 = every message)", fp_range=(0.0, 100000.0))
            self.channels, sink = foxglove_sink()
            self.core = BridgeCore(sink, scene_rate_hz=scene_rate, plot_rate_hz=plot_rate)
            self.server = foxglove.start_server(name="flexarm", host=host, port=port)
            self.url = f"ws://{host}:{self.server.port}"
            print(f"foxglove_bridge: serving {self.url} (Foxglove app: Open connection -> "
                  f"Foxglove WebSocket -> {self.url})", flush=True)
            self.create_subscription(PlantState, "plant_state", self._on_state, listen)
            self.create_subscription(TipMeasurement, "tip_measurement", self._on_tip, listen)
            self.create_subscription(JointCommand, "joint_command", self._on_command, listen)
            self.create_subscription(ObserverState, "observer_state", self._on_observer, listen)
            self.create_subscription(MarkerArray, "arm_markers", self._on_markers, listen)
            self.received = {"plant_state": 0, "tip_measurement": 0, "joint_command": 0,
                             "observer_state": 0, "arm_markers": 0}

        def _on_state(self, msg) -> None:
            self.received["plant_state"] += 1
            p = msg.tip_position
            # plant time: the session clock, else the state's stamp (the plant clock)
            time_s = float(msg.time) or _stamp_ns(msg.header.stamp) * 1e-9
            self.core.on_plant_state(
                time_s=time_s, theta=msg.theta, phi=msg.phi, theta_dot=msg.theta_dot,
                phi_dot=msg.phi_dot, theta_tip=msg.theta_tip, phi_tip=msg.phi_tip,
                slide=msg.slide, tip=(p.x, p.y, p.z), status=msg.status,
                command_stamp_ns=_stamp_ns(msg.command_stamp),
                command_received_ns=_stamp_ns(msg.command_received))

        def _on_tip(self, _msg) -> None:
            self.received["tip_measurement"] += 1
            self.core.on_measurement()

        def _on_command(self, msg) -> None:
            self.received["joint_command"] += 1
            self.core.on_command(
                theta_acceleration=msg.theta_acceleration, phi_acceleration=msg.phi_acceleration,
                mode=msg.mode, sequence=msg.sequence, sample_period=msg.sample_period,
                stamp_ns=_stamp_ns(msg.header.stamp),
                measurement_stamp_ns=_stamp_ns(msg.measurement_stamp),
                missed_samples=msg.missed_samples)

        def _on_observer(self, msg) -> None:
            self.received["observer_state"] += 1
            self.core.on_observer_state(delta=list(msg.delta), late_samples=msg.late_samples)

        def _on_markers(self, msg) -> None:
            self.received["arm_markers"] += 1
            arm = next((m for m in msg.markers if m.ns == "arm"), None)
            if arm is None:
                return
            target = next((m for m in msg.markers if m.ns == "target"), None)
            self.core.on_arm(
                points=[(q.x, q.y, q.z) for q in arm.points], thickness=arm.scale.x,
                target=None if target is None else (target.pose.position.x,
                                                    target.pose.position.y,
                                                    target.pose.position.z),
                target_size=0.05 if target is None else target.scale.x)

        def report(self) -> dict:
            return {"node": "foxglove_bridge", "url": self.url, "received": dict(self.received),
                    "logged": dict(self.core.counts)}

        def destroy_node(self) -> None:
            try:
                self.server.stop()
            finally:
                super().destroy_node()

    return FoxgloveBridge()


def main(args: list[str] | None = None) -> int:
    from flexarm_plant.ros_support import run_node

    return run_node(make_node, "foxglove_bridge", args)


# -- started beside a run (flexarm run --foxglove) ---------------------------------------------


def bridge_command() -> list[str]:
    """argv of the bridge executable (installed, else ``python -m``)."""
    import shutil

    path = shutil.which("foxglove_bridge")
    return [path] if path else [sys.executable, "-m", "flexarm_bringup.foxglove_bridge"]


def start_bridge_process(port: int, env: Mapping[str, str], log_path) -> Any:
    """Start the bridge as a child process on ``env``'s domain; its output goes to ``log_path``."""
    import subprocess

    argv = [*bridge_command(), "--ros-args", "-p", f"port:={int(port)}"]
    with open(log_path, "wb") as log:
        return subprocess.Popen(argv, env=dict(env), stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)


def start_beside_run(port: int, domain: int, work_dir=None):
    """``flexarm run --foxglove PORT``: the bridge on the run's domain (log in the work dir or a
    temp dir, printed with the URL on stderr)."""
    import os
    import tempfile
    from pathlib import Path

    if not 0 <= int(port) <= 65535:
        raise ValueError(f"--foxglove PORT must be in 0..65535, got {port}")
    log_dir = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="flexarm-foxglove-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    log = log_dir / "foxglove_bridge.log"
    print(f"flexarm run: Foxglove live view on ws://{DEFAULT_HOST}:{port} (log {log})",
          file=sys.stderr, flush=True)
    return start_bridge_process(port, {**os.environ, "ROS_DOMAIN_ID": str(domain)}, log)


def stop_bridge_process(proc, grace: float = 5.0) -> int | None:
    """SIGINT, then SIGKILL after ``grace`` s."""
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=grace)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
