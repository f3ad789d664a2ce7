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
        # below what the observer can compute: refused; predicted unstable: accepted, named
        result = h.set_parameter(client, "sample_period", 1e-6)
        assert not result.successful and "update cost" in result.reason, result.reason
        # (rclpy drops the reason of a successful set: the log names the growth rate)
        assert h.set_parameter(client, "sample_period", 0.05).successful
        assert h.set_parameter(client, "sample_period", 0.002).successful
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
    output = child.output()
    assert "sample_period set to 0.05 s (next sample): linearised loop predicted unstable" in output
    from flexarm_observer.sampling import SamplePeriodPolicy

    rate = SamplePeriodPolicy(design, 0.0).predicted_growth_rate(0.05)
    assert rate > 1.0 and f"growth rate {rate:.3g} 1/s" in output
    assert "predicted stable at 0.002 s" in output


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


# -- the start handshake against a fake plant ---------------------------------------------------
def _fake_plant(context, mode):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).with_name("_fake_plant.py")
    spec = importlib.util.spec_from_file_location("_fake_plant", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.FakePlant(context, mode)


def _lockstep_run(plant, child, controller, dynamics, integrator, z, session, first_seq, count,
                  dt):
    """``count`` lockstep samples from plant state ``z``: each command equals the library
    controller's and carries ``session``. Returns the plant state after them."""
    for k in range(first_seq, first_seq + count):
        tip = dynamics.tip_position(z)
        plant.measure(k, k * round(dt * 1e9), tip)

        def answers(k=k):
            return [c for c in plant.commands
                    if c.measurement_sequence == k and c.session == session]

        plant.spin_until(answers, 20.0, child)
        cmd = answers()[0]
        out = controller.update(tip)
        assert (cmd.theta_acceleration, cmd.phi_acceleration) == (
            out.theta_acceleration, out.phi_acceleration), f"sample {k}"
        assert cmd.mode == (cmd.MODE_FINE if out.mode == "fine" else cmd.MODE_COARSE)
        z = integrator.advance(z, (out.theta_acceleration, out.phi_acceleration), dt)
    return z


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_handshake_initialises_from_the_waiting_plant_and_resynchronises_on_a_new_session(
        spawn, rclpy_context, tmp_path):
    """WAITING at plant time 0 with session S: ready(S), the case's initial estimate (commands
    equal the offline controller's bit for bit) and commands carry S; a new session at plant
    time > 0: ready again, the estimate from the measured tip in coarse control; the ready
    message is repeated while the plant waits; ready = False at shutdown."""
    dt = 0.004
    case, design, controller, dynamics, integrator = _offline(dt)
    child = _start_observer(spawn, tmp_path, timing_mode="lockstep", sample_period=dt,
                            use_sim_time=True)
    plant = _fake_plant(rclpy_context, "lockstep")
    try:
        plant.spin_until(plant.matched, 30.0, child)
        z = case.initial_state(dynamics)
        first = plant.handshake(1234, 0.0, dynamics.tip_position(z), child=child)
        assert first.plant_time == 0.0 and first.sample_period == dt
        assert first.loop_variant == "standard"
        z = _lockstep_run(plant, child, controller, dynamics, integrator, z, 1234, 0, 30, dt)

        # a restarted plant: new session, the arm somewhere else at rest
        z2 = dynamics.static_state(0.3, 1.2)
        tip2 = dynamics.tip_position(z2)
        before = len(plant.ready)
        second = plant.handshake(98765, 2.5, tip2, child=child)
        assert second.plant_time == 2.5 and second.plant_state_sequence > first.plant_state_sequence
        theta, phi = controller.resynchronise(tip2)
        assert theta == pytest.approx(0.3, abs=0.02) and phi == pytest.approx(1.2, abs=0.02)
        # still waiting 0.6 s later: the ready message again
        t_end = time.monotonic() + 0.7
        while time.monotonic() < t_end:
            plant.publish_state(98765, 2.5, tip2)
            plant.spin(0.1)
        assert sum(r.session == 98765 for r in plant.ready[before:]) >= 2
        _lockstep_run(plant, child, controller, dynamics, integrator, z2, 98765, 0, 20, dt)
        assert all(c.mode == c.MODE_COARSE for c in plant.commands[-20:])
    finally:
        plant.spin(0.1)
        assert child.stop() == 0, child.output()
        plant.spin(0.5)
        ready = list(plant.ready)
        plant.close()
    assert "session 98765: initialised from the measured tip" in child.output()
    assert ready[-1].ready is False and ready[-1].session == 98765, [
        (r.session, r.ready) for r in ready[-3:]]


def _feed_realtime(plant, first_seq, count, tip, forged=None, every_ns=1_000_000):
    """Measurements every ``every_ns`` of wall time, stamped with it; ``forged``: {seq: (stamp
    offset ns, tip)} replaces those."""
    forged = forged or {}
    t0 = time.time_ns()
    for k in range(count):
        target = t0 + k * every_ns
        while time.time_ns() < target:
            plant.spin(0.0002)
        seq = first_seq + k
        offset, this_tip = forged.get(seq, (0, tip))
        plant.measure(seq, target + offset, this_tip)
    plant.spin(0.2)


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_realtime_refuses_forged_input_stops_on_a_lost_plant_and_resynchronises(
        spawn, rclpy_context, tmp_path):
    """Realtime against a fake plant: a measurement stamped 10 s ahead and a 1e30 m tip are
    refused (the grid goes on); when the plant falls silent the observer stops commanding,
    reports HOLD and logs it; measurements back: the estimator restarts from the measured tip
    (the command equals the library controller's resynchronised from it); a new session:
    ready again, its commands carry it."""
    dt = 0.004
    case, design, controller, dynamics, _ = _offline(dt)
    child = _start_observer(spawn, tmp_path, timing_mode="realtime", sample_period=dt,
                            measurement_timeout=0.2, plant_timeout=0.5)
    plant = _fake_plant(rclpy_context, "realtime")
    try:
        plant.spin_until(plant.matched, 30.0, child)
        tip = dynamics.tip_position(case.initial_state(dynamics))
        plant.handshake(555, 0.0, tip, child=child)
        time.sleep(0.3)
        _feed_realtime(plant, 0, 200, tip, forged={40: (10 * 10**9, tip),
                                                  60: (0, (1e30, 0.0, 0.0))})
        first = [c for c in plant.commands if c.session == 555]
        sequences = [c.measurement_sequence for c in first]
        assert 40 not in sequences and 60 not in sequences
        assert max(sequences) >= 150, sequences  # the forged stamp did not stop the grid
        # (a refused grid measurement is a lost one: the watchdog samples the next off-grid)
        assert sequences == sorted(set(sequences)), sequences
        assert first[-1].missed_samples < 20  # not 2,500 phantom samples

        # the plant falls silent: no commands, HOLD reported
        count = len(plant.commands)
        plant.spin(1.0)
        assert len(plant.commands) == count
        holds = [s for s in plant.states if s.mode == 2]
        assert holds, "no HOLD observer_state"

        # measurements back (a stalled plant resumed): restart from the measured tip
        z2 = dynamics.static_state(0.2, 1.3)
        tip2 = dynamics.tip_position(z2)
        _feed_realtime(plant, 1000, 40, tip2)
        resumed = [c for c in plant.commands[count:] if c.session == 555]
        assert resumed and resumed[0].measurement_sequence == 1000
        controller.resynchronise(tip2)
        out = controller.update(tip2)
        assert resumed[0].theta_acceleration == pytest.approx(out.theta_acceleration, rel=1e-12)
        assert resumed[0].phi_acceleration == pytest.approx(out.phi_acceleration, rel=1e-12)
        assert resumed[0].mode == resumed[0].MODE_COARSE

        # a restarted plant: a new session
        ready = plant.handshake(777, 4.2, tip2, child=child)
        assert ready.plant_time == 4.2
        _feed_realtime(plant, 0, 40, tip2)
        assert any(c.session == 777 for c in plant.commands)
    finally:
        plant.close()
        code = child.stop()
    output = child.output()
    assert code == 0, output
    assert "plant lost" in output and "no measurement for 0.2 s" in output, output
    assert "ignored a measurement" in output and "resynchronised from the measured tip" in output
