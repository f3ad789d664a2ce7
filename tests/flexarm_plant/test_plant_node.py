"""The ``plant`` node in its own process, driven by this test acting as the observer over DDS.

The harness is a small observer peer: it answers the plant's WAITING state with an
ObserverReady for the plant's session (the start handshake) and sends commands of that session.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import yaml

from conftest import REPO_ROOT

CASE_FILE = REPO_ROOT / "flexarm_bringup" / "config" / "fig8.yaml"
DT = 0.01


def _overrides(tmp_path, **plant):
    path = tmp_path / "plant-overrides.yaml"
    path.write_text(yaml.safe_dump({"/**/plant": {"ros__parameters": plant}}))
    return path


def _start_plant(spawn, tmp_path, **plant):
    args = ["-m", "flexarm_plant.plant_node", "--ros-args", "--params-file", str(CASE_FILE),
            "--params-file", str(_overrides(tmp_path, **plant))]
    return spawn(args, name="plant")


def _offline():
    from flexarm_bringup.cases import node_parameters
    from flexarm_plant.case import arm_case_from_parameters
    from flexarm_plant.dynamics import ArmDynamics
    from flexarm_plant.integrator import PlantIntegrator, accuracy_step

    case = arm_case_from_parameters(node_parameters("fig8", "plant"))
    dynamics = ArmDynamics(case.model(), case.equilibrium().slide)
    return case, dynamics, PlantIntegrator(dynamics, accuracy_step(case.model()))


class Harness:
    """This test's rclpy node: the observer's side of the plant's topics.

    ``ready``: answer the plant's WAITING state with an ObserverReady for its session.
    """

    def __init__(self, context, mode: str, ready: bool = True):
        import rclpy
        from geometry_msgs.msg import PointStamped
        from rclpy.experimental.events_executor import EventsExecutor
        from rclpy.task import Future
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from visualization_msgs.msg import MarkerArray

        from flexarm_interfaces.msg import (
            ActuationEvent,
            JointCommand,
            ObserverReady,
            PlantState,
            TipMeasurement,
        )
        from flexarm_plant.ros_support import READY_QOS, STATE_QOS, control_qos

        self.node = rclpy.create_node("plant_test_harness", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.never = Future()
        self.received: dict[str, list] = {
            k: [] for k in ("tip", "state", "clock", "joint", "point", "markers", "actuation")}
        self.session = 0  # the plant's session as last seen WAITING
        self.answer_ready = ready
        self.ready_sent: set[int] = set()
        qos = control_qos(mode, subscription=True)
        sub = self.node.create_subscription
        sub(TipMeasurement, "tip_measurement", self.received["tip"].append, qos)
        sub(PlantState, "plant_state", self._on_state, STATE_QOS)
        sub(ActuationEvent, "actuation", self.received["actuation"].append, STATE_QOS)
        sub(Clock, "clock", self.received["clock"].append, 10)
        sub(JointState, "joint_states", self.received["joint"].append, 10)
        sub(PointStamped, "tip_point", self.received["point"].append, 10)
        sub(MarkerArray, "arm_markers", self.received["markers"].append, 10)
        self.commands = self.node.create_publisher(JointCommand, "joint_command", control_qos(mode))
        self.ready_pub = self.node.create_publisher(ObserverReady, "observer_ready", READY_QOS)
        self.JointCommand = JointCommand
        self.ObserverReady = ObserverReady
        self.WAITING = PlantState.STATUS_WAITING

    def _on_state(self, msg) -> None:
        self.received["state"].append(msg)
        self.session = msg.session
        if msg.status == self.WAITING:
            if self.answer_ready and msg.session not in self.ready_sent:
                self.send_ready(msg.session, msg.sequence)

    def send_ready(self, session: int, state_sequence: int = 0, ready: bool = True) -> None:
        self.ready_sent.add(session)
        self.ready_pub.publish(self.ObserverReady(
            session=session, ready=ready, plant_state_sequence=state_sequence, plant_time=0.0,
            sample_period=DT, loop_variant="standard"))

    def spin_until(self, condition, timeout: float, child=None) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if child is not None:
                assert child.poll() is None, f"plant exited:\n{child.output()}"
            assert time.monotonic() < deadline, "timed out"
            self.executor.spin_until_future_complete(self.never, timeout_sec=0.02)

    def command(self, seq, measurement, u, dt=DT, slide=None, session=None):
        msg = self.JointCommand(sequence=seq, measurement_sequence=measurement.sequence,
                                session=self.session if session is None else session,
                                measurement_stamp=measurement.header.stamp,
                                theta_acceleration=float(u[0]), phi_acceleration=float(u[1]),
                                slide=slide, sample_period=dt)
        msg.header.stamp = measurement.header.stamp
        self.commands.publish(msg)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _report(child) -> dict:
    import json

    from flexarm_plant.ros_support import REPORT_PREFIX

    lines = [line for line in child.output().splitlines() if line.startswith(REPORT_PREFIX)]
    assert lines, f"no report:\n{child.output()}"
    return json.loads(lines[-1][len(REPORT_PREFIX):])


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_lockstep_protocol_mirrors_reset(spawn, rclpy_context, tmp_path):
    """Measurement k -> command k -> exactly dt advanced (= the offline integrator, bit for bit)."""
    case, dynamics, integrator = _offline()
    slide = case.equilibrium().slide
    child = _start_plant(spawn, tmp_path, timing_mode="lockstep", stop_time=8 * DT,
                         mirror_rate_hz=1000.0)
    h = Harness(rclpy_context, "lockstep")
    try:
        tips, states = h.received["tip"], h.received["state"]
        h.spin_until(lambda: tips, 60.0, child)  # it starts once this harness said it is ready
        waiting = [s for s in states if s.status == s.STATUS_WAITING]
        assert waiting and waiting[0].session == h.session != 0 and waiting[0].time == 0.0
        assert "observer ready" in waiting[0].reason
        session = h.session
        h.command(99, tips[0], (9.0, 9.0), slide=slide, session=session ^ 1)  # not its session
        z = case.initial_state(dynamics)
        controls = [(1.0, -2.0), (0.5, 0.25), (float("nan"), 1.0), (-3.0, 4.0), (0.0, 0.0),
                    (2.0, 2.0), (1e-3, -1e-3), (7.0, -7.0)]
        applied = (0.0, 0.0)
        for k, u in enumerate(controls):
            h.spin_until(lambda k=k: len(tips) > k, 20.0, child)
            m = tips[k]
            assert m.sequence == k
            assert m.header.frame_id == "world"
            assert (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec) == round(k * DT * 1e9)
            tip = dynamics.tip_position(z)
            assert (m.tip_position.x, m.tip_position.y, m.tip_position.z) == tuple(tip)
            h.command(k, m, u, slide=slide)
            if all(math.isfinite(v) for v in u):
                applied = u  # the NaN command is dropped: the previous one holds
            z = integrator.advance(z, applied, DT)
        h.spin_until(lambda: states and states[-1].status == states[-1].STATUS_HOLD
                     and len(states) > 8, 20.0, child)
        final = states[-1]
        assert (final.theta, final.phi, final.theta_dot, final.phi_dot) == tuple(z[:4])
        assert list(final.u_z) == list(z[4 + dynamics.n:4 + 2 * dynamics.n])
        assert final.slide == slide
        assert final.command_sequence == len(controls) - 1
        for s in states:
            values = [s.theta, s.phi, s.theta_dot, s.phi_dot, *s.u_y, *s.u_z, s.torque_theta]
            assert all(math.isfinite(v) for v in values)
        clock = [c.clock.sec + c.clock.nanosec * 1e-9 for c in h.received["clock"]]
        assert clock[0] == 0.0 and clock[-1] == pytest.approx(len(controls) * DT)
        assert all(b > a for a, b in zip(clock, clock[1:]))

        # the standard mirrors
        h.spin_until(lambda: h.received["joint"] and h.received["point"]
                     and h.received["markers"], 20.0, child)
        joint = h.received["joint"][-1]
        assert list(joint.name) == ["theta", "phi", "slide"]
        assert joint.header.frame_id == "world"
        markers = h.received["markers"][-1].markers
        arm = next(m for m in markers if m.type == m.LINE_STRIP)
        sphere = next(m for m in markers if m.type == m.SPHERE)
        assert len(arm.points) == dynamics.n + 1
        assert arm.header.frame_id == "world"
        target = case.target.cartesian
        assert (sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z) == \
            pytest.approx(tuple(target))

        # reset: back to the initial state (time runs on), and a new measurement to answer
        from flexarm_interfaces.srv import Reset

        client = h.node.create_client(Reset, "/plant/reset")
        assert client.wait_for_service(timeout_sec=20.0)
        future = client.call_async(Reset.Request())
        h.executor.spin_until_future_complete(future, timeout_sec=20.0)
        assert future.result().success, future.result().message
        h.spin_until(lambda: states[-1].theta == case.initial_theta, 10.0, child)
        assert h.session != session  # a new session, announced WAITING at t = 0
        assert any(s.status == s.STATUS_WAITING and s.session == h.session and s.time == 0.0
                   for s in states)
        h.spin_until(lambda: len(tips) > len(controls), 10.0, child)  # ready again: runs
        new = tips[len(controls)]
        assert new.sequence == len(controls)  # the plant clock runs on over the reset
        assert new.header.stamp.sec * 10**9 + new.header.stamp.nanosec == \
            round(len(controls) * DT * 1e9)

        # one ActuationEvent per received command, stamped with the instant it took effect
        events = h.received["actuation"]
        h.spin_until(lambda: len(events) >= len(controls) + 1, 10.0, child)
        foreign = [e for e in events if e.reason == "foreign session"]
        assert len(foreign) == 1 and foreign[0].outcome == foreign[0].OUTCOME_DROPPED
        assert foreign[0].command_sequence == 99
        mine = sorted((e for e in events if e.reason != "foreign session"),
                      key=lambda e: e.command_sequence)
        assert [e.command_sequence for e in mine] == list(range(len(controls)))
        for k, (e, u) in enumerate(zip(mine, controls)):
            assert e.session == session
            if math.isfinite(u[0]):
                assert e.outcome == e.OUTCOME_APPLIED and e.reason == ""
                assert (e.theta_acceleration, e.phi_acceleration) == u
                assert e.header.stamp.sec * 10**9 + e.header.stamp.nanosec == round(k * DT * 1e9)
            else:
                assert e.outcome == e.OUTCOME_DROPPED and e.reason == "non-finite acceleration"
    finally:
        h.close()
    assert child.stop() is not None
    report = _report(child)
    assert report["dropped_commands"] == 2 and report["foreign_commands"] == 1
    assert report["drop_reasons"] == {"non-finite acceleration": 1, "foreign session": 1}
    assert report["samples"] == len(controls)
    assert report["resets"] == 1


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_divergence_stops_cleanly_and_wrong_slide_is_dropped(spawn, rclpy_context, tmp_path):
    case, dynamics, _ = _offline()
    slide = case.equilibrium().slide
    child = _start_plant(spawn, tmp_path, timing_mode="lockstep")
    h = Harness(rclpy_context, "lockstep")
    try:
        tips, states = h.received["tip"], h.received["state"]
        h.spin_until(lambda: tips, 60.0, child)
        h.command(0, tips[0], (1.0, 1.0), slide=slide + 0.5)  # wrong slide: dropped
        time.sleep(0.3)
        k = 0
        while not (states and states[-1].status == states[-1].STATUS_DIVERGED):
            h.spin_until(lambda k=k: states and (len(tips) > k + 1 or
                                                 states[-1].status == states[-1].STATUS_DIVERGED),
                         20.0, child)
            if states[-1].status == states[-1].STATUS_DIVERGED:
                break
            k = len(tips) - 1
            h.command(k, tips[k], (5e4, -5e4), slide=slide)  # far beyond anything sane
            assert k < 500, "no divergence detected"
        count = len(tips)
        h.spin_until(lambda: len(states) > 2 and states[-1].status == states[-1].STATUS_DIVERGED,
                     5.0, child)
        time.sleep(0.5)
        h.executor.spin_until_future_complete(h.never, timeout_sec=0.2)
        assert len(tips) == count, "measurements after the divergence"
        for s in states:
            values = [s.theta, s.phi, s.theta_dot, s.phi_dot, s.theta_tip, s.phi_tip,
                      *s.u_y, *s.u_z, *s.u_y_dot, *s.u_z_dot, s.torque_theta, s.torque_phi,
                      s.tip_position.x, s.tip_position.y, s.tip_position.z]
            assert all(math.isfinite(v) for v in values), "non-finite value published"
        for m in tips:
            assert all(math.isfinite(v) for v in (m.tip_position.x, m.tip_position.y,
                                                   m.tip_position.z))
    finally:
        h.close()
    assert child.stop() == 0, child.output()
    report = _report(child)
    assert report["status"] == "diverged"
    assert report["divergence"]["reason"]
    assert report["drop_reasons"].get("wrong slide") == 1
    assert "DIVERGED" in child.output()


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_realtime_grid_actuation_and_parameters(spawn, rclpy_context, tmp_path):
    """Realtime: 1 kHz measurements on an exact grid; a command acts at stamp + actuation_delay."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    case, dynamics, _ = _offline()
    slide = case.equilibrium().slide
    child = _start_plant(spawn, tmp_path, timing_mode="realtime", state_rate_hz=1000.0,
                         actuation_delay=0.005, command_watchdog_timeout=60.0)
    h = Harness(rclpy_context, "realtime")
    try:
        tips, states = h.received["tip"], h.received["state"]
        h.spin_until(lambda: len(tips) > 100, 60.0, child)
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in tips])
        assert np.all(np.diff(stamps) % 1_000_000 == 0), "measurement stamps off the 1 ms grid"
        span = (stamps[-1] - stamps[0]) * 1e-9
        assert len(tips) >= 0.8 * span * 1000  # best effort: allow a few losses
        m = tips[-1]
        h.command(41, m, (0.5, -0.5), dt=0.004, slide=slide)
        h.spin_until(lambda: states[-1].command_sequence == 41, 10.0, child)
        applied = next(s for s in states if s.command_sequence == 41)
        stamp = applied.header.stamp.sec * 10**9 + applied.header.stamp.nanosec
        m_stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        received = applied.command_received.sec * 10**9 + applied.command_received.nanosec
        assert received > m_stamp
        if received < m_stamp + 5_000_000:  # in time: acts exactly at stamp + 5 ms
            assert stamp - m_stamp >= 5_000_000

        # live and read-only parameters, through the parameter services
        client = AsyncParameterClient(h.node, "/plant")
        assert client.wait_for_services(timeout_sec=20.0)

        def set_(name, value):
            future = client.set_parameters([Parameter(name, value=value)])
            h.executor.spin_until_future_complete(future, timeout_sec=10.0)
            return future.result().results[0]

        assert set_("mirror_rate_hz", 10.0).successful
        refused = set_("mirror_rate_hz", -1.0)
        assert not refused.successful and "out of range" in refused.reason
        for name, value in (("timing_mode", "lockstep"), ("divergence_fraction", 100.0),
                            ("joint_limit_deg", 3600.0), ("joint_error_limit_deg", 3600.0)):
            refused = set_(name, value)  # the safety limits cannot be widened at runtime
            assert not refused.successful and "read-only" in refused.reason, name

        # a command answering no measurement of this plant is dropped and reported
        forged = type(m)(sequence=m.sequence)
        forged.header.stamp.sec = m.header.stamp.sec + 2  # stamped 2 s ahead
        h.command(42, forged, (9.0, 9.0), dt=0.004, slide=slide)
        events = h.received["actuation"]
        h.spin_until(lambda: any(e.command_sequence == 42 for e in events), 10.0, child)
        event = next(e for e in events if e.command_sequence == 42)
        assert event.outcome == event.OUTCOME_DROPPED
        assert event.reason == "not a measurement of this plant"
        applied = next(e for e in events if e.command_sequence == 41)
        assert applied.outcome in (applied.OUTCOME_APPLIED, applied.OUTCOME_LATE)
        count = len(tips)
        h.spin_until(lambda: len(tips) > count + 50, 10.0, child)  # still running
    finally:
        h.close()
    assert child.stop() == 0, child.output()
    report = _report(child)
    assert report["timing_mode"] == "realtime" and report["status"] == "running"
    assert report["commands"] == 1
    assert report["drop_reasons"] == {"not a measurement of this plant": 1}


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_start_on_request_holds_until_the_start_service(spawn, rclpy_context, tmp_path):
    """start_on_request: matched or not, no measurement before ~/start; refusals say why."""
    from std_srvs.srv import Trigger

    from flexarm_interfaces.msg import PlantState
    from flexarm_plant.ros_support import STATE_QOS

    child = _start_plant(spawn, tmp_path, timing_mode="realtime", start_on_request=True,
                         min_state_subscribers=2, command_watchdog_timeout=60.0)
    h = Harness(rclpy_context, "realtime", ready=False)  # one plant_state subscriber of 2
    client = h.node.create_client(Trigger, "/plant/start")

    def call():
        future = client.call_async(Trigger.Request())
        h.executor.spin_until_future_complete(future, timeout_sec=10.0)
        return future.result()

    try:
        h.spin_until(client.service_is_ready, 60.0, child)
        h.spin_until(lambda: h.commands.get_subscription_count() > 0 and h.session, 30.0, child)
        refused = call()
        assert not refused.success and "observer ready for session" in refused.message
        h.send_ready(h.session ^ 1)  # another session's observer does not count
        h.executor.spin_until_future_complete(h.never, timeout_sec=0.3)
        assert "observer ready for session" in call().message
        h.send_ready(h.session)
        h.spin_until(lambda: "plant_state has" in call().message, 10.0, child)
        refused = call()
        assert not refused.success and "plant_state has 1 of 2 subscribers" in refused.message
        h.executor.spin_until_future_complete(h.never, timeout_sec=0.5)
        assert not h.received["tip"], "the plant ran before ~/start"
        h.node.create_subscription(PlantState, "plant_state", lambda _: None, STATE_QOS)
        deadline = time.monotonic() + 30.0
        while not (result := call()).success:
            assert "subscribers" in result.message, result.message
            assert time.monotonic() < deadline, result.message
            h.executor.spin_until_future_complete(h.never, timeout_sec=0.1)
        assert result.message == "started"
        h.spin_until(lambda: len(h.received["tip"]) > 50, 30.0, child)
        assert call().message == "already started"
    finally:
        h.node.destroy_client(client)
        h.close()
    assert child.stop() == 0, child.output()


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_lockstep_with_the_controller_equals_the_offline_loop(spawn, rclpy_context, tmp_path):
    """The paper's controller answering each measurement over DDS: the plant ends where the
    offline simulate ends (same simulator, same operations)."""
    from dataclasses import replace

    from flexarm_bringup.cases import load_case
    from flexarm_observer.controller import Controller, ControllerDesign
    from flexarm_observer.simulation import simulate

    dt, duration = 0.004, 3.0
    arm_case, params = load_case("fig8")
    params = replace(params, sample_period=dt, unified=False)
    design = ControllerDesign.from_case(arm_case, params)
    offline = simulate(arm_case, controller_params=params, sample_period=dt, duration=duration,
                       design=design)
    controller = Controller(design, dt)
    controller.reset(arm_case.initial_theta, arm_case.initial_phi, arm_case.initial_deflection)
    slide = design.equilibrium.slide
    child = _start_plant(spawn, tmp_path, timing_mode="lockstep", stop_time=duration)
    h = Harness(rclpy_context, "lockstep")
    try:
        tips, states = h.received["tip"], h.received["state"]
        answered = 0
        deadline = time.monotonic() + 150.0
        while not (states and states[-1].status == states[-1].STATUS_HOLD and answered):
            assert time.monotonic() < deadline, "timed out"
            assert child.poll() is None, child.output()
            while answered < len(tips):
                m = tips[answered]
                p = m.tip_position
                out = controller.update((p.x, p.y, p.z))
                h.command(answered, m, (out.theta_acceleration, out.phi_acceleration), dt=dt,
                          slide=slide)
                answered += 1
            h.executor.spin_until_future_complete(h.never, timeout_sec=0.01)
        final = states[-1]
    finally:
        h.close()
    assert child.stop() == 0, child.output()
    assert answered == len(offline.t) - 1 == round(duration / dt)
    assert offline.switch_time_s is not None  # coarse, the switch and fine control covered
    got = np.array([final.theta, final.phi, final.theta_dot, final.phi_dot])
    want = np.array([offline.theta[-1], offline.phi[-1], offline.theta_dot[-1],
                     offline.phi_dot[-1]])
    print(f"\nlockstep vs offline after {duration} s: max |diff| {np.abs(got - want).max():.3g}")
    assert np.abs(got - want).max() <= 1e-9
    tip = np.array([final.tip_position.x, final.tip_position.y, final.tip_position.z])
    assert np.abs(tip - offline.tip[-1]).max() <= 1e-9
    report = _report(child)
    assert report["samples"] == answered and report["dropped_commands"] == 0


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_realtime_watchdog_brakes_faults_and_rearms(spawn, rclpy_context, tmp_path):
    """The observer stops commanding: FAULT after the watchdog timeout, both joints braked to
    rest at the bounded deceleration, ~/rearm and a ready observer of the new session resume."""
    from std_srvs.srv import Trigger

    case, dynamics, _ = _offline()
    slide = case.equilibrium().slide
    decel, delay = 20.0, 0.004
    child = _start_plant(spawn, tmp_path, timing_mode="realtime", state_rate_hz=1000.0,
                         actuation_delay=delay, brake_deceleration=decel,
                         joint_acceleration_limit=2.0, command_watchdog_timeout=0.25)
    h = Harness(rclpy_context, "realtime")
    rearm = h.node.create_client(Trigger, "/plant/rearm")
    try:
        tips, states, events = h.received["tip"], h.received["state"], h.received["actuation"]
        h.spin_until(lambda: tips, 60.0, child)
        session = h.session
        sent, answered = 0, 0

        def faulted():
            return any(s.status == s.STATUS_FAULT for s in states)

        # command the joints up to speed (one answer per 10 measurements), then fall silent;
        # a stall of this process longer than the timeout faults the plant earlier: also fine
        while sent < 30 and not faulted():
            h.spin_until(lambda a=answered: len(tips) > a + 10 or faulted(), 10.0, child)
            answered = len(tips) - 1
            u = (1e30, -1e30) if sent == 0 else (1.5, -1.0)
            h.command(sent, tips[answered], u, dt=DT, slide=slide)
            sent += 1
        h.spin_until(faulted, 10.0, child)
        fault = next(s for s in states if s.status == s.STATUS_FAULT)
        assert fault.reason.startswith("watchdog: no valid command")
        assert "timeout 0.25 s" in fault.reason
        assert fault.session == session
        assert fault.theta_dot > 0.1  # u held >= 1.5 rad/s^2 for >= 0.25 s before the fault
        # braking: every state on the 1 ms grid, the rates fall by at most decel * 1 ms
        h.spin_until(lambda: abs(states[-1].theta_dot) + abs(states[-1].phi_dot) < 1e-9
                     and states[-1].status == states[-1].STATUS_FAULT, 20.0, child)
        braking = [s for s in states if s.status == s.STATUS_FAULT]
        t = np.array([s.time for s in braking])
        rates = np.array([(s.theta_dot, s.phi_dot) for s in braking])
        change = np.abs(np.diff(rates, axis=0)).max(axis=1) / np.maximum(np.diff(t), 1e-12)
        assert change.max() <= decel * (1 + 1e-6), change.max()
        assert np.all(np.diff(np.abs(rates[:, 0])) <= 1e-12)  # towards rest, no overshoot
        count = len(tips)
        h.executor.spin_until_future_complete(h.never, timeout_sec=0.3)
        assert len(tips) == count, "measurements while in FAULT"
        h.command(77, tips[-1], (1.0, 1.0), dt=DT, slide=slide)  # ignored while faulted

        assert rearm.wait_for_service(timeout_sec=10.0)
        future = rearm.call_async(Trigger.Request())
        h.executor.spin_until_future_complete(future, timeout_sec=10.0)
        result = future.result()
        assert result.success, result.message
        h.spin_until(lambda: h.session != session and len(tips) > count + 50, 20.0, child)
        assert tips[count].header.stamp.sec * 10**9 + tips[count].header.stamp.nanosec > \
            tips[count - 1].header.stamp.sec * 10**9 + tips[count - 1].header.stamp.nanosec
        resumed = next(s for s in states
                       if s.session == h.session and s.status == s.STATUS_RUNNING)
        assert resumed.time > fault.time  # plant time ran on over the fault
        h.spin_until(lambda: any(e.command_sequence == 77 for e in events), 10.0, child)
    finally:
        h.node.destroy_client(rearm)
        h.close()
    assert child.stop() == 0, child.output()
    report = _report(child)
    assert report["faults"] >= 1 and report["rearms"] == 1
    assert report["fault"]["reason"].startswith("watchdog")
    assert report["clamped_commands"] == 1
    clamped = [e for e in events if e.outcome == e.OUTCOME_CLAMPED]
    assert len(clamped) == 1 and (clamped[0].theta_acceleration,
                                  clamped[0].phi_acceleration) == (2.0, -2.0)
    ignored = next(e for e in events if e.command_sequence == 77)
    assert ignored.outcome == ignored.OUTCOME_DROPPED
    assert "FAULT" in child.output()


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_realtime_divergence_brakes_and_a_withdrawn_observer_faults(spawn, rclpy_context,
                                                                     tmp_path):
    """Absurd commands: the plant reports DIVERGED, then brakes the arm to rest (bounded, finite)
    instead of integrating on; ~/rearm is refused, ~/reset starts a new session; an observer
    that withdraws (ready = False) faults the running plant."""
    from std_srvs.srv import Trigger

    from flexarm_interfaces.srv import Reset

    case, dynamics, _ = _offline()
    slide = case.equilibrium().slide
    length = float(case.model().length)
    child = _start_plant(spawn, tmp_path, timing_mode="realtime", state_rate_hz=1000.0,
                         actuation_delay=0.0, command_watchdog_timeout=5.0)
    h = Harness(rclpy_context, "realtime")
    rearm = h.node.create_client(Trigger, "/plant/rearm")
    reset = h.node.create_client(Reset, "/plant/reset")

    def call(client, request):
        future = client.call_async(request)
        h.executor.spin_until_future_complete(future, timeout_sec=10.0)
        return future.result()

    try:
        tips, states = h.received["tip"], h.received["state"]
        h.spin_until(lambda: tips, 60.0, child)
        session = h.session
        h.command(0, tips[-1], (4000.0, -4000.0), slide=slide)
        h.spin_until(lambda: any(s.status == s.STATUS_DIVERGED for s in states), 20.0, child)
        h.spin_until(lambda: states[-1].status == states[-1].STATUS_FAULT and (
            abs(states[-1].theta_dot) + abs(states[-1].phi_dot) < 1e-9
            or "integration stopped" in states[-1].reason), 30.0, child)
        diverged = next(s for s in states if s.status == s.STATUS_DIVERGED)
        faulted = [s for s in states if s.status == s.STATUS_FAULT]
        assert faulted[0].reason.startswith("diverged: tip deflection")
        for s in [diverged, *faulted]:  # braked: finite and bounded (10 x the 2 l bound)
            values = [s.theta, s.phi, s.theta_dot, s.phi_dot, *s.u_y, *s.u_z]
            assert all(math.isfinite(v) for v in values)
            assert math.hypot(s.u_y[-1], s.u_z[-1]) <= 20.0 * length
        refused = call(rearm, Trigger.Request())
        assert not refused.success and "diverged" in refused.message
        assert call(reset, Reset.Request()).success
        h.spin_until(lambda: h.session != session
                     and states[-1].status == states[-1].STATUS_RUNNING, 20.0, child)
        refused = call(rearm, Trigger.Request())
        assert not refused.success and "not in FAULT" in refused.message
        h.send_ready(h.session, ready=False)  # the observer withdraws
        h.spin_until(lambda: states[-1].status == states[-1].STATUS_FAULT, 10.0, child)
        assert "withdrew" in states[-1].reason
    finally:
        h.node.destroy_client(rearm)
        h.node.destroy_client(reset)
        h.close()
    assert child.stop() == 0, child.output()
    report = _report(child)
    assert report["faults"] == 2 and report["resets"] == 1
    assert report["divergence"] is None  # the reset started a clean session
    assert report["status"] == "fault" and "withdrew" in report["fault"]["reason"]



@pytest.mark.integration
@pytest.mark.timeout(120)
def test_a_stalled_plant_loop_counts_missed_measurement_deadlines(rclpy_context):
    """The plant node in this process, its executor held for 0.1 s while the DDS threads run
    on (a long callback, a GC pause): the tip_measurement publication misses its DDS deadline
    (3 measurement periods) and the plant counts it. The watchdog does not take the plant's
    own stall for a silent observer."""
    from rclpy.parameter import Parameter

    from flexarm_plant.plant_node import PlantNode

    overrides = [Parameter("timing_mode", value="realtime"),
                 Parameter("command_watchdog_timeout", value=5.0)]
    plant = PlantNode(context=rclpy_context, parameter_overrides=overrides)
    h = Harness(rclpy_context, "realtime")
    h.executor.add_node(plant)
    try:
        tips = h.received["tip"]
        h.spin_until(lambda: len(tips) > 50, 60.0)
        before = plant.core.counts["missed_measurement_deadlines"]
        time.sleep(0.1)  # nothing of this process spins: no measurement goes out
        count = len(tips)
        h.spin_until(lambda: len(tips) > count + 50, 20.0)
        report = plant.report()
    finally:
        h.close()
        plant.destroy_node()
    assert report["status"] == "running"
    assert report["missed_measurement_deadlines"] > before
