"""The runner's view of a run: an rclpy node that records what the graph publishes.

:class:`Monitor` (in the runner's process) subscribes ``plant_state`` and ``joint_command``
raw; :func:`start_plant` calls the plant's ``~/start`` once every endpoint of the run is
matched; :func:`run_trajectory` turns what was received into a
:class:`~flexarm_observer.trajectory.Trajectory` (one record per plant instant, the rule of
:func:`~flexarm_observer.trajectory.one_per_instant`), whose summary is the one of
``flexarm simulate``; realtime runs carry their loop timing.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

from .cases import load_case, node_parameters
from .runner import Graph, GraphConfig, GraphError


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
        self.foreign_commands = 0  # received commands of another session (finalize)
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
        running_sessions: set[int] = set()
        for data, received in zip(self.raw_states, self.state_times):
            msg = deserialize_message(data, self.PlantState)
            s, r, p = msg.header.stamp, msg.command_received, msg.tip_position
            states.append((msg.sequence, s.sec * 1_000_000_000 + s.nanosec, msg.status,
                           msg.theta, msg.phi, msg.theta_dot, msg.phi_dot, msg.theta_tip,
                           msg.phi_tip, p.x, p.y, p.z, msg.command_sequence,
                           r.sec * 1_000_000_000 + r.nanosec))
            if msg.status == running:
                running_sessions.add(msg.session)
                if self.first_running_wall is None:
                    self.first_running_wall = received
        if self.state_times:
            self.last_state_wall = self.state_times[-1]
        # the run's commander: the session of the plant's RUNNING states (another sender's
        # commands, which the plant dropped, are not the run's)
        sessions = running_sessions
        commands = []
        self.foreign_commands = 0
        for data in self.raw_commands:
            msg = deserialize_message(data, self.JointCommand)
            if sessions and msg.session not in sessions:
                self.foreign_commands += 1
                continue
            s, m = msg.header.stamp, msg.measurement_stamp
            commands.append((msg.sequence, s.sec * 1_000_000_000 + s.nanosec,
                             msg.measurement_sequence, m.sec * 1_000_000_000 + m.nanosec,
                             msg.mode, msg.sample_period, msg.missed_samples,
                             msg.theta_acceleration, msg.phi_acceleration))
        self.states, self.commands = states, commands

    def destroy(self) -> None:
        self.node.destroy_node()


STATUS_NAMES = {0: "running", 1: "DIVERGED", 2: "hold", 3: "waiting", 4: "FAULT"}


def run_trajectory(config: GraphConfig, monitor: Monitor, wall_time: float,
                   reports: Mapping[str, Any]):
    """The received series as a :class:`~flexarm_observer.trajectory.Trajectory`.

    Plant states from the first RUNNING one on, in sequence order, one per plant instant;
    the mode and command in force at each are the latest command computed at or before it;
    ``switch_time_s`` is the sample instant of the first FINE command; ``diverged`` a
    DIVERGED status among the states. Realtime runs get their :class:`LoopTiming`.
    """
    import numpy as np

    from flexarm_interfaces.msg import JointCommand, PlantState
    from flexarm_observer.trajectory import (
        LoopTiming,
        Trajectory,
        commands_in_force,
        one_per_instant,
    )

    arm_case, _ = load_case(config.case)
    by_seq = sorted({s[0]: s for s in monitor.states}.values())
    start = next((i for i, s in enumerate(by_seq) if s[2] == PlantState.STATUS_RUNNING), None)
    states = by_seq[start:] if start is not None else []
    diverged = any(s[2] == PlantState.STATUS_DIVERGED for s in states)
    commands = sorted({c[0]: c for c in monitor.commands}.values())
    arr = np.array([s[1:14] for s in states], dtype=float).reshape(-1, 13)
    stamps = np.array([s[1] for s in states], dtype=np.int64)
    keep = one_per_instant(stamps)
    arr, stamps = arr[keep], stamps[keep]
    t0 = int(stamps[0]) if stamps.size else 0
    cmd_seq = np.array([c[0] for c in commands], dtype=np.int64)
    cmd_stamp = np.array([c[1] for c in commands], dtype=np.int64)
    cmd_meas = np.array([c[3] for c in commands], dtype=np.int64)
    cmd_mode = np.array([c[4] for c in commands], dtype=np.int64)
    cmd_u = np.array([(c[7], c[8]) for c in commands], dtype=float).reshape(-1, 2)
    mode, u = commands_in_force(stamps, cmd_meas, cmd_mode, cmd_u)
    fine = np.nonzero(cmd_mode == JointCommand.MODE_FINE)[0]
    switch = (int(cmd_meas[fine[0]]) - t0) * 1e-9 if fine.size and stamps.size else None
    sample_period = (config.sample_period if config.sample_period is not None
                     else node_parameters(config.case, "observer").get("sample_period"))
    timing = None
    if config.mode == "realtime":
        observer = reports.get("observer") or {}
        missed = max((c[6] for c in commands), default=0)
        timing = LoopTiming.from_commands(
            cmd_seq, cmd_stamp, cmd_meas, np.array([c[5] for c in commands], dtype=float),
            applied_sequence=np.array([s[12] for s in states], dtype=np.int64)[keep],
            applied_received_ns=np.array([s[13] for s in states], dtype=np.int64)[keep],
            t0_ns=t0, missed_samples=int(max(missed, observer.get("missed_samples") or 0)),
            late_samples=observer.get("late_samples"))
    return Trajectory(
        case=config.case, sample_period=sample_period,
        variant=config.node_overrides()["observer"].get("loop_variant", "standard"),
        t=(stamps - t0) * 1e-9, theta=arr[:, 2], phi=arr[:, 3], theta_dot=arr[:, 4],
        phi_dot=arr[:, 5], theta_tip=arr[:, 6], phi_tip=arr[:, 7], tip=arr[:, 8:11],
        mode=mode, u=u, status=arr[:, 1].astype(np.int64),
        target=np.asarray(arm_case.target.cartesian, dtype=float),
        target_angles=(float(arm_case.target.theta), float(arm_case.target.phi)),
        switch_time_s=switch, diverged=diverged, samples=len(commands), wall_time_s=wall_time,
        timing=timing)


def run_summary(config: GraphConfig, trajectory, reports: Mapping[str, Any]) -> dict[str, Any]:
    """The summary of ``flexarm run``: the trajectory's, plus plant time and the loop rate."""
    summary = trajectory.summarize()
    if len(trajectory.t):
        summary["plant_time_s"] = float(trajectory.t[-1])
        if config.mode == "lockstep":
            # the loop's own rate (the plant's wall clock from its first to its last sample)
            plant = reports.get("plant") or {}
            loop_wall = plant.get("wall_time_s") or trajectory.wall_time_s
            summary["samples_per_s"] = trajectory.samples / loop_wall if loop_wall else None
    return summary


def progress_info(monitor: Monitor, elapsed: float, config: GraphConfig, target,
                  start_stamp: list) -> dict:
    """What the live progress line shows (plant time, control mode, tip error, samples)."""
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
        info["status"] = STATUS_NAMES.get(last.status, str(last.status))
    command = monitor.last_command()
    if command is not None:
        info["control"] = "fine" if command.mode == 1 else "coarse"
    return info
