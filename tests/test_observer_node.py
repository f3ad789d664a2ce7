"""The ``observer`` node in its own process, fed tip measurements by this test over DDS."""

from __future__ import annotations

import time

import numpy as np
import pytest
import yaml

from conftest import REPO_ROOT

CASE_FILE = REPO_ROOT / "flexarm_bringup" / "config" / "fig8.yaml"


def _start_observer(spawn, tmp_path, **observer):
    path = tmp_path / "observer-overrides.yaml"
    path.write_text(yaml.safe_dump({"/**/observer": {"ros__parameters": observer}}))
    args = ["-m", "flexarm_observer.observer_node", "--ros-args", "--params-file", str(CASE_FILE),
            "--params-file", str(path)]
    return spawn(args, name="observer")


def _offline(dt):
    from flexarm_bringup.cases import load_case
    from flexarm_observer.controller import Controller, ControllerDesign
    from flexarm_plant.dynamics import ArmDynamics
    from flexarm_plant.integrator import PlantIntegrator, accuracy_step

    case, params = load_case("fig8")
    design = ControllerDesign.from_case(case, params)
    dynamics = ArmDynamics(case.model(), design.equilibrium.slide)
    return (case, design, Controller(design, dt), dynamics,
            PlantIntegrator(dynamics, accuracy_step(case.model())))


class Harness:
    """This test's rclpy node: the plant's side of the observer's topics."""

    def __init__(self, context, mode: str):
        import rclpy
        from rclpy.experimental.events_executor import EventsExecutor
        from rclpy.task import Future

        from flexarm_interfaces.msg import JointCommand, ObserverState, TipMeasurement
        from flexarm_plant.ros_support import STATE_QOS, control_qos

        self.node = rclpy.create_node("observer_test_harness", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.never = Future()
        self.commands: list = []
        self.states: list = []
        self.node.create_subscription(JointCommand, "joint_command", self.commands.append,
                                      control_qos(mode, subscription=True))
        self.node.create_subscription(ObserverState, "observer_state", self.states.append,
                                      STATE_QOS)
        self.tips = self.node.create_publisher(TipMeasurement, "tip_measurement", control_qos(mode))
        self.TipMeasurement = TipMeasurement

    def spin(self, seconds: float) -> None:
        self.executor.spin_until_future_complete(self.never, timeout_sec=seconds)

    def spin_until(self, condition, timeout: float, child=None) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if child is not None:
                assert child.poll() is None, f"observer exited:\n{child.output()}"
            assert time.monotonic() < deadline, "timed out"
            self.spin(0.02)

    def measure(self, seq: int, stamp_ns: int, tip) -> None:
        msg = self.TipMeasurement(sequence=seq)
        msg.header.frame_id = "world"
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 10**9)
        msg.tip_position.x, msg.tip_position.y, msg.tip_position.z = (float(v) for v in tip)
        self.tips.publish(msg)

    def parameters(self):
        from rclpy.parameter_client import AsyncParameterClient

        client = AsyncParameterClient(self.node, "/observer")
        assert client.wait_for_services(timeout_sec=30.0)
        return client

    def set_parameter(self, client, name, value):
        from rclpy.parameter import Parameter

        future = client.set_parameters([Parameter(name, value=value)])
        self.executor.spin_until_future_complete(future, timeout_sec=10.0)
        return future.result().results[0]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_lockstep_commands_equal_the_controller_and_sample_period_changes(
        spawn, rclpy_context, tmp_path):
    dt = 0.004
    case, design, controller, dynamics, integrator = _offline(dt)
    child = _start_observer(spawn, tmp_path, timing_mode="lockstep", sample_period=dt,
                            use_sim_time=True)
    h = Harness(rclpy_context, "lockstep")
    try:
        client = h.parameters()
        h.spin_until(lambda: h.tips.get_subscription_count() > 0, 30.0, child)
        z = case.initial_state(dynamics)
        t_ns = 0
        for k in range(60):
            if k == 30:  # the period changes at runtime: the next sample uses it
                result = h.set_parameter(client, "sample_period", 0.002)
                assert result.successful, result.reason
                controller.set_sample_period(0.002)
            tip = dynamics.tip_position(z)
            h.measure(k, t_ns, tip)
            h.spin_until(lambda k=k: len(h.commands) > k, 20.0, child)
            cmd = h.commands[k]
            out = controller.update(tip)
            assert cmd.measurement_sequence == k
            assert (cmd.theta_acceleration, cmd.phi_acceleration) == (
                out.theta_acceleration, out.phi_acceleration), f"sample {k}"
            assert cmd.sample_period == controller.sample_period
            assert cmd.slide == design.equilibrium.slide
            assert cmd.mode == (cmd.MODE_FINE if out.mode == "fine" else cmd.MODE_COARSE)
            z = integrator.advance(z, (out.theta_acceleration, out.phi_acceleration),
                                   controller.sample_period)
            t_ns += round(controller.sample_period * 1e9)
        # the same measurement again (a lost command): the same answer, no new sample
        h.measure(59, t_ns, (0.0, 0.0, 0.0))
        h.spin_until(lambda: len(h.commands) > 60, 10.0, child)
        assert h.commands[60].sequence == h.commands[59].sequence
        assert h.commands[60].theta_acceleration == h.commands[59].theta_acceleration

        # invalid sample periods are refused with the node's reason; nothing changes
        for value, words in ((float("nan"), "out of range"), (0.0, "positive"),
                             (-0.001, "out of range"), (0.5, "out of range"),
                             ("fast", "Wrong parameter type")):
            result = h.set_parameter(client, "sample_period", value)
            assert not result.successful, value
            assert words in result.reason, (value, result.reason)
        result = h.set_parameter(client, "observer_elements", 6)
        assert not result.successful and "read-only" in result.reason
        tip = dynamics.tip_position(z)
        h.measure(60, t_ns, tip)
        h.spin_until(lambda: len(h.commands) > 61, 10.0, child)
        out = controller.update(tip)
        assert h.commands[61].theta_acceleration == out.theta_acceleration
        assert h.commands[61].sample_period == 0.002

        # reset service: the estimator back to the start
        from flexarm_interfaces.srv import Reset

        reset = h.node.create_client(Reset, "/observer/reset")
        assert reset.wait_for_service(timeout_sec=10.0)
        future = reset.call_async(Reset.Request())
        h.executor.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.result().success
        controller.reset(case.initial_theta, case.initial_phi, case.initial_deflection)
        z0 = case.initial_state(dynamics)
        h.measure(61, t_ns, dynamics.tip_position(z0))
        h.spin_until(lambda: len(h.commands) > 62, 10.0, child)
        out = controller.update(dynamics.tip_position(z0))
        assert h.commands[62].theta_acceleration == out.theta_acceleration
        assert h.states, "no observer_state while subscribed"
    finally:
        h.close()
    assert child.stop() == 0, child.output()


def _realtime_measurements(spawn, rclpy_context, tmp_path, dt, count, skip=range(0)):
    """A realtime observer fed the fig8 rest tip every 1 ms (``count`` of them, minus ``skip``).

    Returns the harness (its commands received; close it), the observer child, the library
    controller at ``dt`` and the tip position.
    """
    case, _, controller, dynamics, _ = _offline(dt)
    child = _start_observer(spawn, tmp_path, timing_mode="realtime", sample_period=dt)
    h = Harness(rclpy_context, "realtime")
    try:
        h.spin_until(lambda: h.tips.get_subscription_count() > 0
                     and h.node.count_publishers("/joint_command") > 0, 30.0, child)
        time.sleep(0.5)  # let the observer's side of the match settle
        tip = dynamics.tip_position(case.initial_state(dynamics))
        t0 = time.time_ns()
        for k in range(count):
            target = t0 + k * 1_000_000
            while time.time_ns() < target:
                h.spin(0.0002)
            if k not in skip:
                h.measure(k, target, tip)
        h.spin(0.3)
    except BaseException:
        h.close()
        raise
    return h, child, controller, tip


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_realtime_samples_the_measurement_grid(spawn, rclpy_context, tmp_path):
    """Measurements every 1 ms; dt = 4 ms: every 4th measurement is a sample, none missed."""
    dt = 0.004
    h, child, _, _ = _realtime_measurements(spawn, rclpy_context, tmp_path, dt, 400)
    try:
        assert len(h.commands) >= 90
        sequences = np.array([c.measurement_sequence for c in h.commands])
        assert sequences[0] == 0
        assert np.all(np.diff(sequences) % 4 == 0), sequences
        assert h.commands[-1].missed_samples == 0
        assert all(c.sample_period == dt for c in h.commands)
    finally:
        h.close()
    assert child.stop() == 0, child.output()


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_realtime_missed_measurements_hold_and_the_grid_goes_on(spawn, rclpy_context, tmp_path):
    """Measurements 40-47 never come (samples at 40 and 44 missed): the sample at 48 is taken
    with periods = 3, the grid goes on at 52, and every command equals the library controller
    fed the same samples (the estimator held the last command over the missed periods)."""
    dt = 0.004
    h, child, controller, tip = _realtime_measurements(spawn, rclpy_context, tmp_path, dt, 200,
                                                       skip=range(40, 48))
    try:
        sequences = [c.measurement_sequence for c in h.commands]
        assert 48 in sequences and 40 not in sequences and 44 not in sequences, sequences
        after = sequences[sequences.index(48) + 1]
        assert after == 52, sequences  # the grid goes on from the late sample
        assert h.commands[-1].missed_samples >= 2
        previous = None
        for command in h.commands:
            seq = command.measurement_sequence
            periods = 1 if previous is None else (seq - previous) // 4
            out = controller.update(tip, periods)
            assert command.theta_acceleration == pytest.approx(out.theta_acceleration, rel=1e-12)
            assert command.phi_acceleration == pytest.approx(out.phi_acceleration, rel=1e-12)
            previous = seq
    finally:
        h.close()
    assert child.stop() == 0, child.output()
