"""The ``observer`` node: the estimator and control law over DDS.

``ros2 run flexarm_observer observer --ros-args --params-file figN.yaml``. A thin shell
over :class:`flexarm_observer.controller.Controller` (used unchanged): each sample it feeds the
measured tip position to ``Controller.update`` and publishes the joint accelerations it returns.

Topics (relative names)
    subscribes ``tip_measurement`` (TipMeasurement); publishes ``joint_command``
    (JointCommand) and ``observer_state`` (ObserverState).
Service
    ``~/reset`` (flexarm_interfaces/srv/Reset): the estimator back to the case's initial state.
Timing modes (parameter ``timing_mode``, read-only)
    ``lockstep``: one sample per measurement (the command answers it; a measurement that is
    sent again gets the same command again). Run it with ``use_sim_time:=true``.
    ``realtime``: the samples are the measurements on the grid ``t_0 + k dt`` of measurement
    stamps (plant time, the plant's integration grid): each is sampled the moment it arrives,
    so consecutive samples are exactly ``dt`` apart in plant time however the wall clock and
    DDS jitter. A timer fires every ``sample_period`` as the watchdog: when the plant has gone
    past a grid instant whose measurement never came, the newest measurement is sampled with
    ``periods=k`` (``k - 1`` missed samples) and the grid restarts there. A sample whose
    measurement is older than one period when its command goes out counts as late. Use a
    ``sample_period`` that is a multiple of the plant's measurement period.
``sample_period`` (s) can change at runtime: the next sample uses it (the estimator is
re-discretised by ``Controller.set_sample_period`` and, in realtime, the timer is re-armed).
Values <= 0, NaN, above :data:`~flexarm_observer.controller.MAX_SAMPLE_PERIOD` or ones the
estimator cannot discretise are refused with the reason.
"""

from __future__ import annotations

import math
import resource
import sys
import time
from collections import deque
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from flexarm_interfaces.msg import JointCommand, ObserverState, TipMeasurement
from flexarm_interfaces.srv import Reset
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.ros_support import (
    STATE_QOS,
    TIMING_MODES,
    control_qos,
    declare,
    declare_arm_parameters,
    declare_priority,
    doubles,
    run_node,
    time_msg,
    time_ns,
)

from .config import ControllerParameters, LoopVariant, controller_parameters_from
from .controller import FINE, MAX_SAMPLE_PERIOD, Controller, ControllerDesign


def _observer_parameter_table() -> list[tuple[str, Any, str, dict]]:
    d = ControllerParameters()
    return [
        ("observer_elements", d.observer_elements, "beam elements n-hat of the observer model",
         {"int_range": (1, 64)}),
        ("coarse_gains", list(d.coarse_gains),
         "coarse PD gains [c (1/s^2), d (1/s)], eqs (68)-(69)", {}),
        ("control_shift", d.control_shift, "lambda_0 (1/s), eq (73)", {"fp_range": (0.0, 1e4)}),
        ("observer_shift", d.observer_shift, "gamma_0 (1/s), eq (74)", {"fp_range": (0.0, 1e4)}),
        ("control_decay", d.control_decay, "xi, eq (75)", {"fp_range": (0.0, 1e3)}),
        ("observer_decay", d.observer_decay, "zeta, eq (76)", {"fp_range": (0.0, 1e3)}),
        ("switch_threshold_deg", math.degrees(d.switch_threshold),
         "theta^e = phi^e (deg): switch to fine control, eq (70)", {"fp_range": (0.0, 180.0)}),
        ("estimator_nonlinear_coarse", d.estimator_nonlinear_coarse,
         "keep N-hat in eq (67) during coarse control (nonlinear n-hat model)", {}),
        ("unified", d.unified,
         "offline only (plant and observer as one continuous system); the node always samples", {}),
        ("actuation_delay", d.actuation_delay,
         "delay_compensated: the plant applies a command this long after its measurement (s); "
         "the plant's actuation_delay", {"fp_range": (0.0, 1.0)}),
        ("loop_variant", d.variant.value,
         "structure of the sampled loop (flexarm_observer.config.LoopVariant); "
         "'coarse_unheld' is offline only", {}),
    ]


class ObserverNode(Node):
    """The observer/controller; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("observer", **kwargs)
        params = declare_arm_parameters(self)
        for name, default, description, ranges in _observer_parameter_table():
            params[name] = declare(self, name, default, description, read_only=True, **ranges)
        self._mode = declare(
            self, "timing_mode", "realtime",
            "lockstep: one sample per measurement (use_sim_time); realtime: a timer every "
            "sample_period", read_only=True, constraints="one of: lockstep, realtime")
        if self._mode not in TIMING_MODES:
            raise ValueError(f"timing_mode must be one of {TIMING_MODES}, got {self._mode!r}")
        params["sample_period"] = declare(
            self, "sample_period", ControllerParameters().sample_period,
            "controller sample period dt (s); changes take effect at the next sample",
            fp_range=(0.0, MAX_SAMPLE_PERIOD),
            constraints=f"0 < dt <= {MAX_SAMPLE_PERIOD} s and the estimator must discretise it")
        self._measurement_timeout = declare(
            self, "measurement_timeout", 0.5,
            "realtime: stop commanding when the newest measurement is older than this (s)",
            fp_range=(0.001, 60.0))
        self.realtime_priority = declare_priority(self)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._case = arm_case_from_parameters(params)
        cparams = controller_parameters_from(params)
        if cparams.variant == LoopVariant.COARSE_UNHELD:
            raise ValueError("loop_variant 'coarse_unheld' is offline only (the plant would "
                             "have to evaluate the control law)")
        self._design = ControllerDesign.from_case(self._case, cparams)
        self._ctl = Controller(self._design, cparams.sample_period)
        self._slide = float(self._design.equilibrium.slide)
        self._period_ns = int(round(self._ctl.sample_period * 1e9))

        qos = control_qos(self._mode)
        self._cmd_pub = self.create_publisher(JointCommand, "joint_command", qos)
        self._state_pub = self.create_publisher(ObserverState, "observer_state", STATE_QOS)
        callback = (self._on_measurement_lockstep if self._mode == "lockstep"
                    else self._on_measurement_realtime)
        self._tip_sub = self.create_subscription(
            TipMeasurement, "tip_measurement", callback, control_qos(self._mode, subscription=True))
        self.create_service(Reset, "~/reset", self._on_reset)

        self._cmd = JointCommand()
        self._cmd.header.frame_id = "observer"
        self._cmd.slide = self._slide
        self._state = ObserverState()
        self._state.header.frame_id = "observer"
        self._seq = 0
        self._answered: int | None = None
        self._missed = 0
        self._late = 0
        self._counts = {"samples": 0, "resent_commands": 0, "invalid_measurements": 0,
                        "sample_period_changes": 0, "refused_sample_periods": 0, "resets": 0,
                        "stale_ticks": 0, "off_grid_samples": 0}
        self._first_sample_wall: float | None = None
        self._last_sample_wall = 0.0
        # realtime: recent measurements and the end of the current sample interval
        self._recent: deque = deque(maxlen=64)
        self._next_ns: int | None = None  # realtime: where the current sample interval ends
        self._timer = None
        if self._mode == "realtime":
            self._timer = self.create_timer(self._ctl.sample_period, self._on_tick,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._cpu_start: float | None = None
        self.get_logger().info(
            f"observer ready: case {self._case.name}, {self._mode}, "
            f"dt = {self._ctl.sample_period:g} s, "
            f"n-hat = {cparams.observer_elements}, slide d = {self._slide:.6g} m")

    # -- parameters
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        timeout = None
        period = None
        for p in parameters:
            if p.name == "sample_period":
                value = p.value
                if not isinstance(value, float) or math.isnan(value):
                    return self._refuse(f"sample_period must be a number, got {value!r}")
                if not value > 0.0:
                    return self._refuse(f"sample_period must be positive, got {value!r}")
                if value > MAX_SAMPLE_PERIOD:
                    return self._refuse(
                        f"sample_period {value} s is above the bound {MAX_SAMPLE_PERIOD} s")
                period = value
            elif p.name == "measurement_timeout":
                timeout = p.value
        if period is not None:
            try:
                self._ctl.set_sample_period(period)  # re-discretise; refuses what it cannot use
            except ValueError as error:
                return self._refuse(str(error))
            self._period_ns = int(round(period * 1e9))
            if self._timer is not None:
                self._timer.timer_period_ns = self._period_ns
                self._timer.reset()  # the next tick one new period from now
            self._counts["sample_period_changes"] += 1
            self.get_logger().info(f"sample_period set to {period:g} s (next sample)")
        if timeout is not None:
            self._measurement_timeout = timeout
        return SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        self._counts["refused_sample_periods"] += 1
        self.get_logger().warning(f"refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    # -- lockstep
    def _on_measurement_lockstep(self, msg: TipMeasurement) -> None:
        if self._answered is not None and msg.sequence <= self._answered:
            if msg.sequence == self._answered:  # the plant asks again: same answer
                self._cmd_pub.publish(self._cmd)
                self._counts["resent_commands"] += 1
            return
        p = msg.tip_position
        self._sample((p.x, p.y, p.z), msg.sequence, msg.header.stamp, 1, time_ns(msg.header.stamp))

    # -- realtime
    def _on_measurement_realtime(self, msg: TipMeasurement) -> None:
        """A measurement on the sample grid is sampled at once (the sample instant is its stamp)."""
        p = msg.tip_position
        stamp = time_ns(msg.header.stamp)
        self._recent.append((stamp, msg.sequence, msg.header.stamp, (p.x, p.y, p.z)))
        if self._next_ns is None:  # the first sample starts the grid
            self._take(stamp, msg.sequence, msg.header.stamp, (p.x, p.y, p.z), 1)
            return
        j = self._grid_index(stamp)
        if j:
            self._take(stamp, msg.sequence, msg.header.stamp, (p.x, p.y, p.z), j)

    def _grid_index(self, stamp: int) -> int:
        """``j >= 1`` when ``stamp`` is the grid instant ``next + (j - 1) dt`` (to 1 us), else 0.

        ``next`` is the instant the last sample's interval ends (its ``dt``: a new
        ``sample_period`` takes effect from the next sample on, as in the offline loop).
        """
        offset = stamp - self._next_ns
        if offset < -1000:
            return 0
        m, rest = divmod(max(offset, 0), self._period_ns)
        if rest <= 1000:
            return m + 1
        if self._period_ns - rest <= 1000:
            return m + 2
        return 0

    def _on_tick(self) -> None:
        """Every sample period: the watchdog for a sample whose measurement did not come."""
        if self._next_ns is None or not self._recent:
            return
        newest = self._recent[-1]
        if time.time_ns() - newest[0] > self._measurement_timeout * 1e9:
            self._counts["stale_ticks"] += 1
            return
        if newest[0] - self._next_ns > self._measurement_gap():
            # the plant went past the next grid instant and that measurement never arrived
            # (lost, or sample_period not a multiple of the measurement period): the newest
            # measurement is sampled and the grid restarts at its stamp
            stamp, seq, stamp_msg, tip = newest
            j = 1 + max(0, int(round((stamp - self._next_ns) / self._period_ns)))
            self._counts["off_grid_samples"] += 1
            self._take(stamp, seq, stamp_msg, tip, j)

    def _measurement_gap(self) -> int:
        if len(self._recent) < 2:
            return self._period_ns
        return max(1, self._recent[-1][0] - self._recent[-2][0])

    def _take(self, stamp: int, seq: int, stamp_msg, tip, periods: int) -> None:
        if periods > 1:
            self._missed += periods - 1
        now = time.time_ns()
        if now - stamp > self._period_ns:
            self._late += 1
        # the grid goes on from this sample; Controller.update(periods) first runs the estimator
        # over the missed periods with the command the plant held
        self._next_ns = stamp + self._period_ns
        self._sample(tip, seq, stamp_msg, periods, now)

    # -- the sample
    def _sample(self, tip, sequence: int, stamp, periods: int, stamp_ns: int) -> None:
        try:
            out = self._ctl.update(tip, periods)
        except ValueError as error:
            self._counts["invalid_measurements"] += 1
            if self._counts["invalid_measurements"] == 1:
                self.get_logger().warning(f"ignored a measurement: {error}")
            return
        cmd = self._cmd
        time_msg(stamp_ns, cmd.header.stamp)
        cmd.sequence = self._seq
        cmd.measurement_sequence = sequence
        cmd.measurement_stamp = stamp
        cmd.theta_acceleration = out.theta_acceleration
        cmd.phi_acceleration = out.phi_acceleration
        fine = out.mode == FINE
        cmd.mode = JointCommand.MODE_FINE if fine else JointCommand.MODE_COARSE
        cmd.sample_period = self._ctl.sample_period
        cmd.missed_samples = self._missed
        self._cmd_pub.publish(cmd)
        self._answered = sequence
        self._counts["samples"] += 1
        now = time.perf_counter()
        if self._first_sample_wall is None:
            self._first_sample_wall = now
            self._cpu_start = time.process_time()
        self._last_sample_wall = now
        if out.switched:
            self.get_logger().info(f"switched to fine control at t = {self._ctl.switch_time:.4f} s")
        if self._state_pub.get_subscription_count():
            self._publish_state(out, cmd)
        self._seq += 1

    def _publish_state(self, out, cmd: JointCommand) -> None:
        state = self._state
        state.header.stamp = cmd.header.stamp
        state.sequence = self._seq
        alpha_1, alpha_2 = self._ctl.estimate
        state.estimate_theta = doubles(alpha_1)
        state.estimate_phi = doubles(alpha_2)
        state.mode = cmd.mode
        delta = out.delta
        state.delta[0], state.delta[1], state.delta[2] = (float(delta[0]), float(delta[1]),
                                                           float(delta[2]))
        state.sample_period = cmd.sample_period
        state.missed_samples = self._missed
        state.late_samples = self._late
        self._state_pub.publish(state)

    # -- reset
    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        case = self._case
        self._ctl.reset(case.initial_theta, case.initial_phi, case.initial_deflection)
        self._next_ns = None  # the next measurement starts a new grid
        self._recent.clear()
        self._counts["resets"] += 1
        response.success = True
        response.message = "observer reset to the initial estimate (coarse control)"
        self.get_logger().info(response.message)
        return response

    # -- report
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
            "missed_samples": self._missed,
            "late_samples": self._late,
            "wall_time_s": wall,
            **self._counts,
        }


def main(args: list[str] | None = None) -> int:
    return run_node(ObserverNode, "observer", args)


if __name__ == "__main__":
    sys.exit(main())
