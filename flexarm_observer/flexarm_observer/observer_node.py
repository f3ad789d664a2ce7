"""The ``observer`` node: the estimator and control law over DDS.

``ros2 run flexarm_observer observer --ros-args --params-file figN.yaml``. A thin shell: the
parameters are declared from the schemas (:data:`~.config.OBSERVER_SCHEMA`,
:data:`NODE_SCHEMA`), each sample is :meth:`~.controller.Controller.update` (the library
controller, unchanged), the sample timing is :mod:`~.sampling` (ROS-free).

Topics (relative names)
    subscribes ``tip_measurement`` (TipMeasurement) and ``plant_state`` (PlantState), and for a
    loop that takes the plant's application instants (``instant_corrected``,
    ``instant_predicted``) ``actuation`` (ActuationEvent: each of its commands' latency from
    its measurement stamp to the instant it took effect, or its drop); publishes
    ``joint_command`` (JointCommand), ``observer_state`` (ObserverState) and ``observer_ready``
    (ObserverReady, reliable + transient local, depth 1).
Service
    ``~/reset`` (flexarm_interfaces/srv/Reset): the estimator back to the case's initial state.
Start handshake
    On a WAITING ``plant_state`` with a new session ``S`` the observer initialises itself (plant
    time 0: the case's initial estimate, as the offline loop starts; later: from the measured
    tip position, in coarse control) and answers ``ObserverReady(S, ready=True)`` from that
    callback, again every 0.5 s while the plant still waits. Its commands carry ``S``. On
    shutdown it publishes ``ready=False``. A plant that publishes no state is still served
    (session 0, the case's initial estimate).
Timing modes (parameter ``timing_mode``, read-only)
    ``lockstep``: one sample per measurement (the command answers it; a measurement that is
    sent again gets the same command again). Run it with ``use_sim_time:=true``.
    ``realtime``: the samples are the measurements on the grid of measurement stamps, with a
    watchdog timer every ``sample_period`` (:class:`~.sampling.SampleGrid`). Use a
    ``sample_period`` that is a multiple of the plant's measurement period.
Faults
    Measurements that are not plausible (tip far outside the arm's reach, stamped ahead of the
    clock, out of order) are refused and counted. No measurement for ``measurement_timeout``
    (realtime): the observer stops commanding (the plant holds or brakes), publishes an
    ObserverState with mode HOLD, logs it, and resynchronises from the next measurement. No
    plant state or measurement for ``plant_timeout`` (realtime): the plant is lost; the same,
    logged as an error. In lockstep a slow plant is only slow (it waits for the observer, and
    a restarted one comes with a new session).
``sample_period`` (s) can change at runtime (:class:`~.sampling.SamplePeriodPolicy`): the next
sample uses it. Refused: outside ``(0, MAX_SAMPLE_PERIOD]``, below a few times the measured
update cost, or not discretisable; a period predicted unstable is accepted and the reply and the
log name its predicted growth rate.
"""

from __future__ import annotations

import math
import resource
import signal
import sys
import threading
import time
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from flexarm_interfaces.msg import (
    ActuationEvent,
    JointCommand,
    ObserverReady,
    ObserverState,
    PlantState,
    TipMeasurement,
)
from flexarm_interfaces.srv import Reset
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.ros_support import (
    STATE_QOS,
    TIMING_MODES,
    control_qos,
    declare_arm_parameters,
    declare_priority,
    declare_schema,
    doubles,
    run_node,
    time_msg,
    time_ns,
)
from flexarm_plant.schema import ParameterSpec, Schema

from .config import OBSERVER_SCHEMA, controller_parameters_from
from .controller import FINE, Controller, ControllerDesign, measure_update_cost
from .loops import loop_for
from .sampling import (
    LockstepAnswers,
    PlantLink,
    SampleGrid,
    SamplePeriodPolicy,
    check_parameter_changes,
    implausible_tip,
    reach_band,
)

#: The node's own parameters (the controller's are :data:`~.config.OBSERVER_SCHEMA`).
NODE_SCHEMA = Schema([
    ParameterSpec("timing_mode", "realtime",
                  "lockstep: one sample per measurement (use_sim_time); realtime: the "
                  "measurement grid with a watchdog every sample_period",
                  choices=TIMING_MODES, read_only=True),
    ParameterSpec("measurement_timeout", 0.5,
                  "realtime: no measurement for this long: stop commanding, report, and "
                  "resynchronise from the next", unit="s", bounds=(0.001, 60.0)),
    ParameterSpec("plant_timeout", 1.0,
                  "realtime: no plant state or measurement for this long: the plant is lost "
                  "(stop commanding, report)", unit="s", bounds=(0.01, 600.0)),
    ParameterSpec("future_stamp_tolerance", 0.02,
                  "realtime: measurements stamped later than the clock by more than this are "
                  "refused", unit="s", bounds=(0.0, 10.0), read_only=True),
])

#: ObserverReady: the plant must see the newest one even if it subscribes later.
READY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Plant statuses after which its silence is expected (it stopped on purpose).
_STOPPED = (PlantState.STATUS_HOLD, PlantState.STATUS_DIVERGED, PlantState.STATUS_FAULT)
#: How often the plant watchdog looks (s).
WATCHDOG_PERIOD = 0.1


class ObserverNode(Node):
    """The observer/controller; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("observer", **kwargs)
        params = declare_arm_parameters(self)
        params.update(declare_schema(self, OBSERVER_SCHEMA))
        node = declare_schema(self, NODE_SCHEMA)
        self._mode = node["timing_mode"]
        self.realtime_priority = declare_priority(self)

        self._case = arm_case_from_parameters(params)
        cparams = controller_parameters_from(params)
        self._spec = loop_for(cparams.variant)
        if not self._spec.online:
            raise ValueError(f"loop_variant {cparams.variant.value!r} is offline only (the "
                             "plant would have to evaluate the control law)")
        self._design = ControllerDesign.from_case(self._case, cparams)
        self._policy = SamplePeriodPolicy(
            self._design, measure_update_cost(self._design, cparams.sample_period))
        verdict = self._policy.check(cparams.sample_period)
        if verdict.refused:
            raise ValueError(verdict.refused)
        self._ctl = Controller(self._design, cparams.sample_period)
        self._slide = float(self._design.equilibrium.slide)
        self._reach = float(self._design.length + self._slide)
        self._reach_band = reach_band(float(self._design.length), self._slide)

        self._grid = SampleGrid(
            round(self._ctl.sample_period * 1e9),
            measurement_timeout_ns=round(node["measurement_timeout"] * 1e9),
            future_tolerance_ns=round(node["future_stamp_tolerance"] * 1e9))
        self._lockstep = LockstepAnswers()
        self._link = PlantLink(timeout_ns=round(node["plant_timeout"] * 1e9))
        self._resync = False  # lockstep: the next measurement resynchronises the estimator
        self._reported_loss = False

        qos = control_qos(self._mode)
        self._cmd_pub = self.create_publisher(JointCommand, "joint_command", qos)
        self._state_pub = self.create_publisher(ObserverState, "observer_state", STATE_QOS)
        self._ready_pub = self.create_publisher(ObserverReady, "observer_ready", READY_QOS)
        callback = (self._on_measurement_lockstep if self._mode == "lockstep"
                    else self._on_measurement_realtime)
        self._tip_sub = self.create_subscription(
            TipMeasurement, "tip_measurement", callback, control_qos(self._mode, subscription=True))
        self.create_subscription(PlantState, "plant_state", self._on_plant_state, STATE_QOS)
        self._seq_base = 0  # JointCommand.sequence of the loop's command 0 since its reset
        if self._spec.reported_instants:
            self.create_subscription(ActuationEvent, "actuation", self._on_actuation, STATE_QOS)
        self.create_service(Reset, "~/reset", self._on_reset)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._cmd = JointCommand()
        self._cmd.header.frame_id = "observer"
        self._cmd.slide = self._slide
        self._state = ObserverState()
        self._state.header.frame_id = "observer"
        self._ready = ObserverReady()
        self._ready.header.frame_id = "observer"
        self._seq = 0
        self._counts = {"samples": 0, "resent_commands": 0, "invalid_measurements": 0,
                        "sample_period_changes": 0, "refused_sample_periods": 0, "resets": 0,
                        "handshakes": 0, "resynchronisations": 0, "plant_losses": 0}
        self._first_sample_wall: float | None = None
        self._last_sample_wall = 0.0
        self._cpu_start: float | None = None
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = None
        if self._mode == "realtime":
            self._timer = self.create_timer(self._ctl.sample_period, self._on_tick, clock=steady)
            self.create_timer(WATCHDOG_PERIOD, self._on_watchdog, clock=steady)
        self._closed = False
        if threading.current_thread() is threading.main_thread():
            # rclpy's own handlers invalidate the context at once, before the node could say
            # that it is no longer ready: say it first, then stop the spin
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)
        self.get_logger().info(
            f"observer ready: case {self._case.name}, {self._mode}, "
            f"dt = {self._ctl.sample_period:g} s ({verdict.note}), "
            f"update cost {self._policy.update_cost * 1e6:.0f} us, "
            f"n-hat = {cparams.observer_elements}, slide d = {self._slide:.6g} m")

    # -- parameters
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        notes = []
        refused, period = check_parameter_changes(
            ((p.name, p.value) for p in parameters), self._policy, NODE_SCHEMA)
        if refused:
            return self._refuse(refused)
        if period is not None:
            try:
                self._ctl.set_sample_period(period.value)  # re-discretise
            except ValueError as error:
                return self._refuse(str(error))
            self._grid.set_period(round(period.value * 1e9))
            if self._timer is not None:
                self._timer.timer_period_ns = self._grid.period_ns
                self._timer.reset()  # the next tick one new period from now
            self._counts["sample_period_changes"] += 1
            message = f"sample_period set to {period.value:g} s (next sample): {period.note}"
            if period.unstable:
                self.get_logger().warning(message)
            else:
                self.get_logger().info(message)
            notes.append(period.note)
        for p in parameters:
            if p.name == "measurement_timeout":
                self._grid.measurement_timeout_ns = round(p.value * 1e9)
            elif p.name == "plant_timeout":
                self._link.timeout_ns = round(p.value * 1e9)
        return SetParametersResult(successful=True, reason="; ".join(notes))

    def _refuse(self, reason: str) -> SetParametersResult:
        self._counts["refused_sample_periods"] += 1
        self.get_logger().warning(f"refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    # -- the handshake and the plant watchdog
    def _on_plant_state(self, msg: PlantState) -> None:
        action = self._link.on_plant_state(msg.status == PlantState.STATUS_WAITING,
                                           msg.session, msg.time, msg.status in _STOPPED)
        if action is None:
            return
        if action != PlantLink.REPUBLISH:
            p = msg.tip_position
            if action == PlantLink.START:
                case = self._case
                self._ctl.reset(case.initial_theta, case.initial_phi, case.initial_deflection)
                how = "the case's initial estimate"
            else:
                try:
                    theta, phi = self._ctl.resynchronise((p.x, p.y, p.z))
                except ValueError as error:
                    self.get_logger().error(f"cannot initialise from plant state: {error}")
                    return
                how = (f"the measured tip (theta {math.degrees(theta):.3f} deg, "
                       f"phi {math.degrees(phi):.3f} deg), coarse control")
            self._restart_sampling()
            self._counts["handshakes"] += 1
            self._ready.session = int(msg.session)
            self._ready.plant_state_sequence = int(msg.sequence)
            self._ready.plant_time = float(msg.time)
            self._ready.loop_variant = self._spec.variant.value
            self.get_logger().info(f"session {msg.session}: initialised from {how} at plant "
                                   f"time {msg.time:g} s")
        self._publish_ready(True)

    def _publish_ready(self, ready: bool) -> None:
        msg = self._ready
        msg.ready = ready
        msg.sample_period = self._ctl.sample_period
        msg.header.stamp = self.get_clock().now().to_msg()
        self._ready_pub.publish(msg)

    def _restart_sampling(self) -> None:
        self._grid.restart()
        self._lockstep.restart()
        self._resync = False
        self._reported_loss = False
        self._link.recover()

    def _on_watchdog(self) -> None:
        if self._link.plant_lost() and not self._reported_loss:
            self._reported_loss = True
            self._counts["plant_losses"] += 1
            self._grid.lost = True  # realtime: the next measurement resynchronises
            self._resync = True  # lockstep: likewise
            self.get_logger().error(
                f"plant lost: no plant state or measurement for "
                f"{self._link.timeout_ns * 1e-9:g} s; no commands until it is back")
            self._publish_hold()

    # -- lockstep
    def _on_measurement_lockstep(self, msg: TipMeasurement) -> None:
        self._link.contact()
        self._reported_loss = False
        what = self._lockstep.classify(msg.sequence)
        if what == LockstepAnswers.RESEND:  # the plant asks again: same answer
            self._cmd_pub.publish(self._cmd)
            self._counts["resent_commands"] += 1
            return
        if what == LockstepAnswers.IGNORE:
            return
        p = msg.tip_position
        tip = (p.x, p.y, p.z)
        if not self._plausible(tip):
            return
        if self._resync:
            self._resynchronise(tip)
            self._resync = False
        self._sample(tip, msg.sequence, msg.header.stamp, 1, time_ns(msg.header.stamp))

    # -- realtime
    def _on_measurement_realtime(self, msg: TipMeasurement) -> None:
        """A measurement on the sample grid is sampled at once (the sample instant is its stamp)."""
        self._link.contact()
        self._reported_loss = False
        p = msg.tip_position
        tip = (p.x, p.y, p.z)
        if not self._plausible(tip):
            return
        sample = self._grid.measurement(time_ns(msg.header.stamp), msg.sequence, tip)
        if sample is not None:
            self._take(sample, msg.header.stamp)

    def _on_tick(self) -> None:
        """Every sample period: the watchdog for a sample whose measurement did not come."""
        was_lost = self._grid.lost
        sample = self._grid.tick()
        if self._grid.lost and not was_lost and not self._link.stopped:
            self.get_logger().warning(
                f"no measurement for {self._grid.measurement_timeout_ns * 1e-9:g} s: no "
                "commands; resynchronising from the next measurement")
            self._publish_hold()
        if sample is not None:
            self._take(sample, time_msg(sample.measurement.stamp_ns))

    def _take(self, sample, stamp_msg) -> None:
        m = sample.measurement
        if sample.resync:
            self._resynchronise(m.tip)
        self._sample(m.tip, m.sequence, stamp_msg, sample.periods, sample.now_ns)

    def _plausible(self, tip) -> bool:
        reason = implausible_tip(tip, self._reach, self._reach_band)
        if reason is None:
            return True
        self._counts["invalid_measurements"] += 1
        if self._counts["invalid_measurements"] == 1:
            self.get_logger().warning(f"ignored a measurement: {reason}")
        return False

    def _resynchronise(self, tip) -> None:
        theta, phi = self._ctl.resynchronise(tip)
        self._counts["resynchronisations"] += 1
        self.get_logger().warning(
            f"resynchronised from the measured tip: theta {math.degrees(theta):.3f} deg, "
            f"phi {math.degrees(phi):.3f} deg, coarse control")

    # -- the plant's application instants
    def _on_actuation(self, msg: ActuationEvent) -> None:
        """Command ``j`` took effect at ``header.stamp`` (or was dropped): its latency from its
        measurement stamp goes to the loop (commands of another session or from before the
        estimator's last reset are ignored)."""
        if msg.session != self._link.session:
            return
        index = int(msg.command_sequence) - self._seq_base
        if index < 0 or index >= self._ctl.samples:
            return
        if msg.outcome == ActuationEvent.OUTCOME_DROPPED:
            self._ctl.report_actuation(index, None)
            return
        latency = (time_ns(msg.header.stamp) - time_ns(msg.measurement_stamp)) * 1e-9
        self._ctl.report_actuation(index, latency,
                         (msg.theta_acceleration, msg.phi_acceleration))

    # -- the sample
    def _sample(self, tip, sequence: int, stamp, periods: int, stamp_ns: int) -> None:
        try:
            out = self._ctl.update(tip, periods)
        except ValueError as error:
            self._counts["invalid_measurements"] += 1
            if self._counts["invalid_measurements"] == 1:
                self.get_logger().warning(f"ignored a measurement: {error}")
            return
        if self._ctl.samples == 1:  # the first command since the estimator's reset
            self._seq_base = self._seq
        cmd = self._cmd
        time_msg(stamp_ns, cmd.header.stamp)
        cmd.sequence = self._seq
        cmd.session = self._link.session
        cmd.measurement_sequence = sequence
        cmd.measurement_stamp = stamp
        cmd.theta_acceleration = out.theta_acceleration
        cmd.phi_acceleration = out.phi_acceleration
        fine = out.mode == FINE
        cmd.mode = JointCommand.MODE_FINE if fine else JointCommand.MODE_COARSE
        cmd.sample_period = self._ctl.sample_period
        cmd.missed_samples = self._grid.missed
        self._cmd_pub.publish(cmd)
        self._lockstep.answer(sequence)
        self._counts["samples"] += 1
        now = time.perf_counter()
        if self._first_sample_wall is None:
            self._first_sample_wall = now
            self._cpu_start = time.process_time()
        self._last_sample_wall = now
        if out.switched:
            self.get_logger().info(f"switched to fine control at t = {self._ctl.switch_time:.4f} s")
        if self._state_pub.get_subscription_count():
            self._publish_state(cmd.mode, out.delta, cmd.header.stamp)
        self._seq += 1

    def _publish_state(self, mode: int, delta, stamp) -> None:
        state = self._state
        state.header.stamp = stamp
        state.sequence = self._seq
        alpha_1, alpha_2 = self._ctl.estimate
        state.estimate_theta = doubles(alpha_1)
        state.estimate_phi = doubles(alpha_2)
        state.mode = mode
        state.delta[0], state.delta[1], state.delta[2] = (float(delta[0]), float(delta[1]),
                                                           float(delta[2]))
        state.sample_period = self._ctl.sample_period
        state.missed_samples = self._grid.missed
        state.late_samples = self._grid.late
        self._state_pub.publish(state)

    def _publish_hold(self) -> None:
        """ObserverState with mode HOLD: the observer is not commanding."""
        self._publish_state(JointCommand.MODE_HOLD, self._state.delta,
                            self.get_clock().now().to_msg())

    # -- reset
    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        case = self._case
        self._ctl.reset(case.initial_theta, case.initial_phi, case.initial_deflection)
        self._grid.restart()  # the next measurement starts a new grid
        self._counts["resets"] += 1
        response.success = True
        response.message = "observer reset to the initial estimate (coarse control)"
        self.get_logger().info(response.message)
        return response

    # -- report and shutdown
    def report(self) -> dict:
        wall = (self._last_sample_wall - self._first_sample_wall
                if self._first_sample_wall is not None else 0.0)
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return {
            "node": "observer",
            "cpu_time_s": usage.ru_utime + usage.ru_stime,
            "loop_cpu_time_s": (time.process_time() - self._cpu_start
                                if self._cpu_start is not None else 0.0),
            "case": self._case.name,
            "timing_mode": self._mode,
            "mode": self._ctl.mode,
            "switch_time_s": self._ctl.switch_time,
            "sample_period_s": self._ctl.sample_period,
            "estimator_time_s": self._ctl.time,
            "missed_samples": self._grid.missed,
            "late_samples": self._grid.late,
            "wall_time_s": wall,
            "session": self._link.session,
            "update_cost_s": self._policy.update_cost,
            **self._counts,
            **self._grid.counts,
        }

    def _say_not_ready(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._link.session:
                self._publish_ready(False)
        except Exception:  # noqa: BLE001 - the context may already be gone
            pass

    def _on_signal(self, signum, frame) -> None:
        self._say_not_ready()
        raise KeyboardInterrupt

    def destroy_node(self) -> None:
        """Say ``ready = False`` (if the context is still valid), then tear down."""
        self._say_not_ready()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(ObserverNode, "observer", args)


if __name__ == "__main__":
    sys.exit(main())
