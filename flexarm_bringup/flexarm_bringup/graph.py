"""Run the node graph: ``plant`` and ``observer`` (and a ``recorder``) as separate OS processes.

This is what ``flexarm run`` does, as a library (the launch file
``launch/flexarm.launch.py`` mirrors it for ROS 2 users):

* the environment is passed on whole (the ROS 2 wheels need the inherited
  ``LD_LIBRARY_PATH``); ``ROS_DOMAIN_ID`` is kept when set, else a free domain is picked
  (:func:`pick_domain_id`) and reported; ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is kept when set,
  else ``LOCALHOST`` (nothing leaves this machine);
* each node gets the case file and then a second parameter file with the run's overrides
  (a later file wins for the same ``/**/<node>`` key; ``-p name:=value`` would lose to the
  case file's node section);
* the order is recorder, observer, then the plant; the plant holds at ``t = 0`` until the
  observer and ``min_state_subscribers`` listeners (this runner's :class:`Monitor`, the
  recorder) have matched and the runner has called its ``~/start`` (:func:`start_plant`:
  once the Monitor and the recorder have matched every topic), so every series starts at the
  first sample and no endpoint of the run is matched while it runs;
* :meth:`Graph.stop` sends SIGINT to each process group, then SIGTERM, then SIGKILL, and
  :meth:`Graph.reports` collects each node's final report (a ``FLEXARM_REPORT {json}`` line).

:func:`run_graph` adds the :class:`Monitor` (an rclpy node in this process that listens to
``plant_state``, ``joint_command`` and ``observer_state``) and turns what it received into the
summary of ``flexarm simulate`` (settling time by
:func:`flexarm_observer.simulation.settling_time` on the received series), plus, in realtime,
loop latency, sample period and missed samples.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .cases import case_path, node_parameters

REPORT_PREFIX = "FLEXARM_REPORT "
DOMAIN_RANGE = (1, 101)  # 0 is left to interactive use; above 101 the ports collide or overflow
NODE_EXECUTABLES = {
    "plant": ("flexarm_plant", "plant", "flexarm_plant.plant_node"),
    "observer": ("flexarm_observer", "observer", "flexarm_observer.observer_node"),
}


class GraphError(RuntimeError):
    """The graph could not be started or did not behave (the message says which node and why)."""


# -- environment
def _domain_ports(domain: int, participants: int = 8) -> list[int]:
    """Fast DDS unicast discovery ports of the first participants of ``domain`` (RTPS port rule)."""
    base = 7400 + 250 * domain
    return [base + 10 + 2 * i for i in range(participants)]


def domain_in_use(domain: int) -> bool:
    """True when a DDS participant on this machine holds one of the domain's discovery ports."""
    for port in _domain_ports(domain):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("0.0.0.0", port))
            except OSError:
                return True
    return False


def pick_domain_id(rng: random.Random | None = None) -> int:
    """A ``ROS_DOMAIN_ID`` in 1..101 that no local participant uses right now."""
    rng = rng or random.Random()
    candidates = list(range(DOMAIN_RANGE[0], DOMAIN_RANGE[1] + 1))
    rng.shuffle(candidates)
    for domain in candidates:
        if not domain_in_use(domain):
            return domain
    raise GraphError("no free ROS_DOMAIN_ID in 1..101 on this machine")


def graph_environment(domain_id: int | None = None, base: Mapping[str, str] | None = None
                      ) -> tuple[dict[str, str], int, bool]:
    """``(env, domain_id, picked)``: the whole environment, with the domain and discovery range set.

    ``domain_id`` (e.g. ``--domain-id``) wins, then ``ROS_DOMAIN_ID`` from the environment, else a
    free one is picked (``picked`` is then True). ``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to
    ``LOCALHOST``.
    """
    env = dict(os.environ if base is None else base)
    picked = False
    if domain_id is None:
        value = env.get("ROS_DOMAIN_ID", "").strip()
        if value:
            try:
                domain_id = int(value)
            except ValueError:
                raise GraphError(f"ROS_DOMAIN_ID must be an integer, got {value!r}") from None
        else:
            domain_id = pick_domain_id()
            picked = True
    if not 0 <= int(domain_id) <= 232:
        raise GraphError(f"ROS_DOMAIN_ID must be in 0..232 (0..101 recommended), got {domain_id}")
    env["ROS_DOMAIN_ID"] = str(int(domain_id))
    if not env.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env, int(domain_id), picked


def node_command(node: str) -> list[str]:
    """How to start ``node`` (plant, observer): its installed executable, else ``python -m``."""
    package, executable, module = NODE_EXECUTABLES[node]
    path = shutil.which(executable)
    if path:
        return [path]
    return [sys.executable, "-m", module]


def recorder_command() -> list[str]:
    path = shutil.which("recorder")
    if path:
        return [path]
    return [sys.executable, "-m", "flexarm_bringup.recorder"]


# -- processes
@dataclass
class NodeProcess:
    """One child process; stdout and stderr go to ``log_path``."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    log_path: Path

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def report(self) -> dict | None:
        """The node's final report (the last ``FLEXARM_REPORT`` line), if it printed one."""
        found = None
        for line in self.output().splitlines():
            if line.startswith(REPORT_PREFIX):
                try:
                    found = json.loads(line[len(REPORT_PREFIX):])
                except json.JSONDecodeError:
                    pass
        return found

    def tail(self, lines: int = 30) -> str:
        return "\n".join(self.output().splitlines()[-lines:])

    def stop(self, grace: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL to the process group, ``grace`` seconds apart."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            try:
                os.killpg(self.popen.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.popen.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                continue
        return self.popen.poll()


def _spawn(name: str, argv: list[str], env: Mapping[str, str], log_dir: Path) -> NodeProcess:
    log_path = log_dir / f"{name}.log"
    with open(log_path, "wb") as log:
        popen = subprocess.Popen(
            argv, env=dict(env), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)  # own process group: signals reach the node, not us
    return NodeProcess(name, argv, popen, log_path)


#: The realtime graph's actuation delay (s). The observer models it (``delay_compensated``), so it
#: can exceed the VM's stalls (10-25 ms seen) at little cost: offline, Fig 8 settles in 5.68 s at
#: dt = 4 ms and 5.73 s at 1 ms with it (5.18 s and 5.49 s without any delay).
REALTIME_ACTUATION_DELAY = 0.012


@dataclass
class GraphConfig:
    """What to run. ``sample_period`` None keeps the case's; the dicts override node parameters."""

    case: str
    mode: str = "realtime"
    sample_period: float | None = None
    duration: float | None = None  # plant stop_time (plant time); None: until stopped
    plant_parameters: dict[str, Any] = field(default_factory=dict)
    observer_parameters: dict[str, Any] = field(default_factory=dict)
    record: str | None = None
    record_storage: str = "mcap"
    recorder_priority: int = 0  # SCHED_FIFO of the recorder (realtime --priority N: N - 1)
    min_state_subscribers: int = 0  # listeners besides a recorder (the runner's Monitor: 1)
    start_on_request: bool = False  # the plant waits for ~/start (the runner calls it)
    #: realtime: the plant applies a command this long after its measurement, and the observer
    #: runs the delay_compensated loop for it (None: the nodes' own parameters)
    actuation_delay: float | None = REALTIME_ACTUATION_DELAY

    def node_overrides(self) -> dict[str, dict[str, Any]]:
        """``{'plant': {...}, 'observer': {...}}``: the run's parameters on top of the case file.

        The launch file passes exactly these too (``launch/flexarm.launch.py``).
        """
        if self.mode not in ("lockstep", "realtime"):
            raise GraphError(f"mode must be lockstep or realtime, got {self.mode!r}")
        plant: dict[str, Any] = {"timing_mode": self.mode}
        observer: dict[str, Any] = {"timing_mode": self.mode,
                                    "use_sim_time": self.mode == "lockstep"}
        if self.sample_period is not None:
            observer["sample_period"] = float(self.sample_period)
        if self.duration is not None:
            plant["stop_time"] = float(self.duration)
        subscribers = int(self.min_state_subscribers) + (1 if self.record else 0)
        if subscribers:
            plant["min_state_subscribers"] = subscribers
        if self.start_on_request:
            plant["start_on_request"] = True
        if self.mode == "realtime" and self.actuation_delay is not None:
            plant["actuation_delay"] = float(self.actuation_delay)
            observer["actuation_delay"] = float(self.actuation_delay)
            observer["loop_variant"] = "delay_compensated"
        plant.update(self.plant_parameters)
        observer.update(self.observer_parameters)
        return {"plant": plant, "observer": observer}

    def overrides(self) -> dict[str, dict[str, Any]]:
        """The second parameter file (``/**/<node>`` sections, which win over the case file's)."""
        return {f"/**/{node}": {"ros__parameters": values}
                for node, values in self.node_overrides().items()}


class Graph:
    """The processes of one run; use as a context manager (stops everything on exit)."""

    def __init__(self, config: GraphConfig, env: Mapping[str, str], work_dir: str | os.PathLike):
        self.config = config
        self.env = dict(env)
        self.work_dir = Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.processes: dict[str, NodeProcess] = {}
        self.case_file = case_path(config.case)
        self.overrides_file = self.work_dir / "overrides.yaml"
        self.ready_file = self.work_dir / "recorder-ready.json"
        self.recorder_report_file = self.work_dir / "recorder-report.json"

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _ros_args(self) -> list[str]:
        return ["--ros-args", "--params-file", str(self.case_file),
                "--params-file", str(self.overrides_file)]

    def start_recorder(self) -> None:
        if not self.config.record:
            return
        argv = [*recorder_command(), "--output", str(self.config.record),
                "--storage", self.config.record_storage, "--ready-file", str(self.ready_file),
                "--report", str(self.recorder_report_file), "--quiet",
                "--meta", f"case={self.config.case}", f"mode={self.config.mode}",
                f"sample_period={self.config.sample_period}",
                f"overrides={json.dumps(self.config.node_overrides())}"]
        if self.config.recorder_priority > 0:
            argv += ["--priority", str(self.config.recorder_priority)]
        self.processes["recorder"] = _spawn("recorder", argv, self.env, self.work_dir)

    def start_node(self, name: str) -> None:
        if not self.overrides_file.exists():
            with open(self.overrides_file, "w", encoding="utf-8") as handle:
                yaml.safe_dump(self.config.overrides(), handle, sort_keys=False)
        argv = [*node_command(name), *self._ros_args()]
        self.processes[name] = _spawn(name, argv, self.env, self.work_dir)

    def check_alive(self) -> None:
        for name, proc in self.processes.items():
            if not proc.alive():
                raise GraphError(f"{name} exited with {proc.popen.returncode}:\n{proc.tail()}")

    def recorder_ready(self, topics: tuple[str, ...]) -> bool:
        if "recorder" not in self.processes:
            return True
        try:
            ready = json.loads(self.ready_file.read_text())
        except (OSError, ValueError):
            return False
        return all(t in ready.get("subscribed", []) for t in topics)

    def stop(self, grace: float = 5.0) -> None:
        """Plant first (no more samples), then the observer, the recorder last."""
        for name in ("plant", "observer", "recorder"):
            proc = self.processes.get(name)
            if proc is not None:
                proc.stop(grace)

    def reports(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, proc in self.processes.items():
            if name == "recorder":
                try:
                    out[name] = json.loads(self.recorder_report_file.read_text())
                except (OSError, ValueError):
                    out[name] = None
            else:
                out[name] = proc.report()
        return out


# -- the runner's listener ------------------------------------------------------------------------
def _percentile(values, q: float) -> float | None:
    import numpy as np

    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else None


def start_plant(monitor: Monitor, graph: Graph, executor, never, deadline: float,
                startup_timeout: float) -> None:
    """Call the plant's ``~/start`` once every endpoint of this run is matched.

    That is: the Monitor hears the plant's state and the observer's commands, and the
    recorder (if any) has subscribed to every topic it records. A listener that joined the
    domain early cannot start the plant before them, and no endpoint of the run gets matched
    while it runs (a match during the run held the plant's commands back by ~330 ms here).
    """
    from std_srvs.srv import Trigger

    client = monitor.node.create_client(Trigger, "/plant/start")
    topics = ("/joint_command", "/observer_state", "/tip_measurement", "/plant_state")
    reason = "the plant's ~/start service did not appear"
    try:
        while True:
            graph.check_alive()
            if time.monotonic() > deadline:
                raise GraphError(f"the plant did not start within {startup_timeout:g} s "
                                 f"({reason}):\n{graph.processes['plant'].tail()}")
            ready = (client.service_is_ready()
                     and monitor.state_sub.get_publisher_count() >= 1
                     and monitor.command_sub.get_publisher_count() >= 1
                     and graph.recorder_ready(topics))
            if not ready:
                reason = "waiting for the plant, the observer and the recorder to match"
                executor.spin_until_future_complete(never, timeout_sec=0.05)
                continue
            future = client.call_async(Trigger.Request())
            executor.spin_until_future_complete(future, timeout_sec=5.0)
            result = future.result()
            if result is not None and (result.success or result.message == "already started"):
                return
            reason = result.message if result is not None else "no answer from ~/start"
            executor.spin_until_future_complete(never, timeout_sec=0.1)
    finally:
        monitor.node.destroy_client(client)


class Monitor:
    """An rclpy node in this process that records what the graph publishes (its real output).

    The subscriptions are raw (the CDR bytes are kept as they come, a few microseconds per
    message, so this process keeps up with a 1 kHz loop); :meth:`finalize` decodes them into
    :attr:`states` and :attr:`commands` after the run.
    """

    def __init__(self, context, mode: str):
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from flexarm_interfaces.msg import JointCommand, PlantState
        from flexarm_plant.ros_support import STATE_QOS

        self.node = rclpy.create_node("flexarm_run_monitor", context=context)
        self.PlantState = PlantState
        self.JointCommand = JointCommand
        self.raw_states: list[bytes] = []
        self.state_times: list[float] = []
        self.raw_commands: list[bytes] = []
        self.states: list[tuple] = []
        self.commands: list[tuple] = []
        self._last: tuple[int, Any] = (-1, None)
        self.first_running_wall: float | None = None
        self.last_state_wall = 0.0
        command_qos = QoSProfile(depth=1000, reliability=(
            ReliabilityPolicy.RELIABLE if mode == "lockstep" else ReliabilityPolicy.BEST_EFFORT))
        self.state_sub = self.node.create_subscription(
            PlantState, "plant_state", self._on_state, STATE_QOS, raw=True)
        self.command_sub = self.node.create_subscription(
            JointCommand, "joint_command", self.raw_commands.append, command_qos, raw=True)

    def _on_state(self, data: bytes) -> None:
        self.raw_states.append(data)
        self.state_times.append(time.monotonic())

    @property
    def last_state(self):
        """The newest PlantState (decoded on demand)."""
        count = len(self.raw_states)
        if count == 0:
            return None
        if self._last[0] != count:
            from rclpy.serialization import deserialize_message

            self._last = (count, deserialize_message(self.raw_states[-1], self.PlantState))
        return self._last[1]

    def first_running_state(self):
        """The first PlantState with status RUNNING (decoded on demand), or None."""
        from rclpy.serialization import deserialize_message

        for data in self.raw_states[:50]:
            msg = deserialize_message(data, self.PlantState)
            if msg.status == self.PlantState.STATUS_RUNNING:
                return msg
        return None

    def last_command(self):
        if not self.raw_commands:
            return None
        from rclpy.serialization import deserialize_message

        return deserialize_message(self.raw_commands[-1], self.JointCommand)

    def finalize(self) -> None:
        """Decode everything received into :attr:`states` and :attr:`commands` (tuples)."""
        from rclpy.serialization import deserialize_message

        running = self.PlantState.STATUS_RUNNING
        states = []
        for data, received in zip(self.raw_states, self.state_times):
            msg = deserialize_message(data, self.PlantState)
            s, r, p = msg.header.stamp, msg.command_received, msg.tip_position
            states.append((msg.sequence, s.sec * 1_000_000_000 + s.nanosec, msg.status,
                           msg.theta, msg.phi, msg.theta_dot, msg.phi_dot, msg.theta_tip,
                           msg.phi_tip, p.x, p.y, p.z, msg.command_sequence,
                           r.sec * 1_000_000_000 + r.nanosec))
            if self.first_running_wall is None and msg.status == running:
                self.first_running_wall = received
        if self.state_times:
            self.last_state_wall = self.state_times[-1]
        commands = []
        for data in self.raw_commands:
            msg = deserialize_message(data, self.JointCommand)
            s, m = msg.header.stamp, msg.measurement_stamp
            commands.append((msg.sequence, s.sec * 1_000_000_000 + s.nanosec,
                             msg.measurement_sequence, m.sec * 1_000_000_000 + m.nanosec,
                             msg.mode, msg.sample_period, msg.missed_samples,
                             msg.theta_acceleration, msg.phi_acceleration))
        self.states, self.commands = states, commands

    def destroy(self) -> None:
        self.node.destroy_node()


def running_series(monitor: Monitor) -> list[tuple]:
    """Plant states from the first running one on, one per plant instant, in order."""
    from flexarm_interfaces.msg import PlantState

    by_seq = sorted({s[0]: s for s in monitor.states}.values())
    start = next((i for i, s in enumerate(by_seq) if s[2] == PlantState.STATUS_RUNNING), None)
    series: list[tuple] = []
    if start is not None:
        for s in by_seq[start:]:
            if series and s[1] == series[-1][1]:
                series[-1] = s  # the same instant again (hold/diverged status): keep the newest
            else:
                series.append(s)
    return series


def summarize(config: GraphConfig, monitor: Monitor, wall_time: float,
              reports: Mapping[str, Any]) -> dict[str, Any]:
    """The ``flexarm simulate`` summary from the received series (plus realtime timing)."""
    import numpy as np

    from flexarm_interfaces.msg import JointCommand, PlantState
    from flexarm_observer.simulation import divergence, settling_time
    from flexarm_plant.case import arm_case_from_parameters

    arm_case = arm_case_from_parameters(node_parameters(config.case, "plant"))
    target = np.asarray(arm_case.target.cartesian, dtype=float)
    target_angles = (float(arm_case.target.theta), float(arm_case.target.phi))
    equilibrium = arm_case.equilibrium()
    series = running_series(monitor)
    diverged = any(s[2] == PlantState.STATUS_DIVERGED for s in series)
    commands = sorted({c[0]: c for c in monitor.commands}.values())
    summary: dict[str, Any] = {
        "case": config.case,
        "sample_period_s": (config.sample_period if config.sample_period is not None
                            else node_parameters(config.case, "observer").get("sample_period")),
        "converged": False,
        "diverged": diverged,
        "settling_time_s": None,
        "switch_time_s": None,
        "final_tip_error_m": None,
        "final_state": None,
        "samples": len(commands),
        "wall_time_s": wall_time,
    }
    if not series:
        return summary
    stamp0 = series[0][1]
    arr = np.array([s[1:12] for s in series], dtype=float)
    t = (arr[:, 0] - stamp0) * 1e-9
    last = series[-1]
    msg = monitor.last_state
    if msg is not None and msg.sequence == last[0]:
        z = np.concatenate(([msg.theta, msg.phi, msg.theta_dot, msg.phi_dot], msg.u_y, msg.u_z,
                            msg.u_y_dot, msg.u_z_dot))
        reason = divergence(z, len(msg.u_y), float(arm_case.arm.length),
                            (equilibrium.theta, equilibrium.phi))
        diverged = diverged or reason is not None
    tip_end = np.array(last[9:12])
    settling = None if diverged else settling_time(t, arr[:, 6], arr[:, 7], target_angles)
    fine = next((c for c in commands if c[4] == JointCommand.MODE_FINE), None)
    summary.update({
        "converged": settling is not None,
        "diverged": diverged,
        "settling_time_s": settling,
        "switch_time_s": (fine[3] - stamp0) * 1e-9 if fine is not None else None,
        "final_tip_error_m": float(np.linalg.norm(tip_end - target)),
        "final_state": {"theta": last[3], "phi": last[4], "theta_dot": last[5],
                        "phi_dot": last[6], "tip": [last[9], last[10], last[11]]},
        "plant_time_s": float(t[-1]),
    })
    if config.mode == "lockstep":
        # the loop's own rate (the plant's wall clock from its first to its last sample)
        plant = reports.get("plant") or {}
        loop_wall = plant.get("wall_time_s") or wall_time
        summary["samples_per_s"] = len(commands) / loop_wall if loop_wall else None
    else:
        measurement_stamp = {c[0]: c[3] for c in commands}
        received = {}
        for s in series:
            received.setdefault(s[12], s[13])
        latency = [(received[q] - measurement_stamp[q]) * 1e-9
                   for q in received if q in measurement_stamp and received[q] > 0]
        stamps = {c[0]: (c[1], c[5]) for c in commands}
        pairs = [((stamps[q + 1][0] - stamps[q][0]) * 1e-9, stamps[q + 1][1])
                 for q in sorted(stamps) if q + 1 in stamps]
        periods = [p for p, _ in pairs]
        errors = [abs(p - nominal) for p, nominal in pairs]
        observer = reports.get("observer") or {}
        missed = max((c[6] for c in commands), default=0)
        summary.update({
            "latency_p50_s": _percentile(latency, 50),
            "latency_p99_s": _percentile(latency, 99),
            "period_p50_s": _percentile(periods, 50),
            "period_p99_s": _percentile(periods, 99),
            "missed_samples": int(max(missed, observer.get("missed_samples") or 0)),
            "period_error_p99_s": _percentile(errors, 99),
            "late_samples": observer.get("late_samples"),
            "latency_samples": len(latency),
        })
    return summary


@dataclass
class RunResult:
    summary: dict[str, Any]
    reports: dict[str, Any]
    domain_id: int
    work_dir: Path
    monitor: Monitor | None = None
    interrupted: bool = False


def run_graph(config: GraphConfig, *, domain_id: int | None = None, work_dir: str | None = None,
              wall_timeout: float | None = None, startup_timeout: float = 60.0,
              progress: Callable[[dict], None] | None = None,
              on_domain: Callable[[int, bool], None] | None = None,
              keep_monitor: bool = False) -> RunResult:
    """Start the graph, run ``config.duration`` of plant time, stop it, summarise what was received.

    The plant's ``stop_time`` is the duration (plant time: simulated in lockstep, wall in
    realtime), so the plant itself ends the loop exactly there; the runner waits for that (or for
    DIVERGED, or ``wall_timeout``) and then stops every process cleanly.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental.events_executor import EventsExecutor
    from rclpy.task import Future

    from flexarm_interfaces.msg import PlantState
    from flexarm_plant.case import arm_case_from_parameters

    if config.duration is None or not (config.duration > 0 and math.isfinite(config.duration)):
        raise GraphError(f"duration must be positive, got {config.duration!r}")

    target = tuple(float(v) for v in
                   arm_case_from_parameters(node_parameters(config.case, "plant")).target.cartesian)
    env, domain, picked = graph_environment(domain_id)
    if on_domain is not None:
        on_domain(domain, picked)
    work = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="flexarm-run-"))
    env.setdefault("ROS_LOG_DIR", str(work / "ros_log"))
    config.min_state_subscribers = max(config.min_state_subscribers, 1)  # the Monitor
    config.start_on_request = True  # started below, once everything this run started is matched
    if wall_timeout is None:
        wall_timeout = (120.0 + 20.0 * config.duration if config.mode == "lockstep"
                        else 60.0 + 2.0 * config.duration)

    # this process joins the same domain (its own context; nothing global is touched)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", env["ROS_AUTOMATIC_DISCOVERY_RANGE"])
    context = Context()
    rclpy.init(context=context, domain_id=domain)  # no signal handlers: Ctrl-C stops us
    monitor = Monitor(context, config.mode)
    executor = EventsExecutor(context=context)
    executor.add_node(monitor.node)
    never = Future()  # spin_until_future_complete(never, t): every event for t seconds
    graph = Graph(config, env, work)
    t_begin = time.monotonic()
    interrupted = False
    handlers = _terminate_as_interrupt()
    try:
        graph.start_recorder()
        graph.start_node("observer")
        deadline = time.monotonic() + startup_timeout
        # the observer (and the recorder's control-topic subscriptions) before the plant
        while monitor.command_sub.get_publisher_count() < 1 or not graph.recorder_ready(
                ("/joint_command", "/observer_state")):
            graph.check_alive()
            if time.monotonic() > deadline:
                raise GraphError("the observer did not appear on the graph within "
                                 f"{startup_timeout:g} s:\n{graph.processes['observer'].tail()}")
            executor.spin_until_future_complete(never, timeout_sec=0.05)
        graph.start_node("plant")
        start_plant(monitor, graph, executor, never, deadline, startup_timeout)
        while monitor.last_state is None or monitor.last_state.status != PlantState.STATUS_RUNNING:
            graph.check_alive()
            if time.monotonic() > deadline:
                raise GraphError("the plant did not start running within "
                                 f"{startup_timeout:g} s:\n{graph.processes['plant'].tail()}")
            executor.spin_until_future_complete(never, timeout_sec=0.05)
        t_run = time.monotonic()
        wall_deadline = t_run + wall_timeout
        next_progress = 0.0
        start_stamp: list = []
        done = False
        try:
            while not done:
                executor.spin_until_future_complete(never, timeout_sec=0.05)
                now = time.monotonic()
                last = monitor.last_state
                if last is not None and last.status != PlantState.STATUS_RUNNING:
                    done = True  # finished (stop_time reached) or diverged
                if now > wall_deadline:
                    done = True
                if progress is not None and (now >= next_progress or done):
                    next_progress = now + 0.25
                    progress(_progress_info(monitor, now - t_run, config, target, start_stamp))
                if not done:
                    graph.check_alive()
            # drain what is still in flight
            drain_until = time.monotonic() + 0.3
            while time.monotonic() < drain_until:
                executor.spin_until_future_complete(never, timeout_sec=0.05)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM while running: stop, then summarise
            interrupted = True
    finally:
        _ignore_signals()  # the nodes get their signals from graph.stop(), not from the terminal
        try:
            graph.stop()
        finally:
            _restore_signals(handlers)
            executor.shutdown()
            if not keep_monitor:
                monitor.destroy()
            context.try_shutdown()
    reports = graph.reports()
    monitor.finalize()
    wall = (monitor.last_state_wall - monitor.first_running_wall
            if monitor.first_running_wall is not None else 0.0)
    summary = summarize(config, monitor, wall, reports)
    if reports.get("recorder"):
        summary["messages"] = loss_accounting(reports)
    reports["domain_id"] = domain
    reports["total_wall_time_s"] = time.monotonic() - t_begin
    return RunResult(summary, reports, domain, work, monitor if keep_monitor else None,
                     interrupted)


#: Which node report counts the messages each recorded topic carried (published = sent once
#: per sequence number; re-sent duplicates in lockstep are not counted).
PUBLISHED_COUNTS = {
    "/tip_measurement": ("plant", "measurements"),
    "/joint_command": ("observer", "samples"),
}


def loss_accounting(reports: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Per recorded topic: messages published (from the publishing node's report, where it
    counts them) against messages recorded (the recorder's report), and the difference."""
    recorder = reports.get("recorder") or {}
    out: dict[str, dict[str, Any]] = {}
    for topic, record in sorted((recorder.get("topics") or {}).items()):
        recorded = int(record.get("recorded", 0))
        published = None
        source = PUBLISHED_COUNTS.get(topic)
        if source is not None:
            node_report = reports.get(source[0]) or {}
            if source[1] in node_report:
                published = int(node_report[source[1]])
        out[topic] = {
            "published": published,
            "recorded": recorded,
            "lost": None if published is None else max(0, published - recorded),
            "missing_in_range": record.get("missing_in_range"),
        }
    return out


def _terminate_as_interrupt() -> dict | None:
    """SIGTERM raises KeyboardInterrupt too (so a terminated run still stops its nodes)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    return {signal.SIGTERM: signal.signal(signal.SIGTERM, interrupt),
            signal.SIGINT: signal.getsignal(signal.SIGINT)}


def _ignore_signals() -> None:
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _restore_signals(handlers: dict | None) -> None:
    if handlers:
        for signum, handler in handlers.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def _progress_info(monitor: Monitor, elapsed: float, config: GraphConfig, target,
                   start_stamp: list) -> dict:
    last = monitor.last_state
    info = {"elapsed_s": elapsed, "samples": len(monitor.raw_commands), "mode": config.mode,
            "plant_time_s": None, "status": None, "control": None, "tip_error_m": None}
    if last is not None:
        p = last.tip_position
        info["tip_error_m"] = math.dist((p.x, p.y, p.z), target)
        stamp = last.header.stamp.sec * 1_000_000_000 + last.header.stamp.nanosec
        if not start_stamp:
            first = monitor.first_running_state()
            if first is not None:
                start_stamp.append(first.header.stamp.sec * 1_000_000_000
                                   + first.header.stamp.nanosec)
        if start_stamp:
            info["plant_time_s"] = (stamp - start_stamp[0]) * 1e-9
        info["status"] = {0: "running", 1: "DIVERGED", 2: "hold"}.get(last.status, str(last.status))
    command = monitor.last_command()
    if command is not None:
        info["control"] = "fine" if command.mode == 1 else "coarse"
    return info


def plot_run(config: GraphConfig, monitor: Monitor, path: str | os.PathLike,
             summary: Mapping[str, Any]) -> None:
    """Plot the received series with the offline plot (:meth:`SimulationResult.plot`)."""
    import numpy as np

    from flexarm_interfaces.msg import JointCommand
    from flexarm_observer.simulation import SimulationResult
    from flexarm_plant.case import arm_case_from_parameters

    series = running_series(monitor)
    if not series:
        return
    arm_case = arm_case_from_parameters(node_parameters(config.case, "plant"))
    equilibrium = arm_case.equilibrium()
    commands = {c[0]: c for c in monitor.commands}
    arr = np.array([s[1:12] for s in series], dtype=float)
    t = (arr[:, 0] - arr[0, 0]) * 1e-9
    applied = [commands.get(s[12]) for s in series]
    mode = np.array([1 if c is not None and c[4] == JointCommand.MODE_FINE else 0 for c in applied],
                    dtype=np.int8)
    u = np.array([(c[7], c[8]) if c is not None else (0.0, 0.0) for c in applied])
    result = SimulationResult(
        case=config.case, sample_period=summary.get("sample_period_s"), variant="standard",
        t=t, theta=arr[:, 2], phi=arr[:, 3], theta_dot=arr[:, 4], phi_dot=arr[:, 5],
        theta_tip=arr[:, 6], phi_tip=arr[:, 7], tip=arr[:, 8:11], mode=mode, u=u,
        target=np.asarray(arm_case.target.cartesian),
        target_angles=(float(arm_case.target.theta), float(arm_case.target.phi)),
        joint_targets=(equilibrium.theta, equilibrium.phi),
        converged=bool(summary.get("converged")), diverged=bool(summary.get("diverged")),
        divergence_reason=None, settling_time_s=summary.get("settling_time_s"),
        switch_time_s=summary.get("switch_time_s"),
        final_tip_error_m=summary.get("final_tip_error_m") or math.nan,
        final_state=summary.get("final_state") or {}, samples=int(summary.get("samples") or 0),
        wall_time_s=float(summary.get("wall_time_s") or 0.0), startup_time_s=0.0,
        duration_s=float(t[-1]), max_step_s=0.0)
    result.plot(path)
