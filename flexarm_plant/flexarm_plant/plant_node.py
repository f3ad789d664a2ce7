"""The ``plant`` node: the simulated 12-element arm behind DDS (``ros2 run flexarm_plant plant``).

The node is a thin shell over the physics core (:mod:`.case`, :mod:`.dynamics`,
:mod:`.integrator`): it knows the arm and its case, never the controller's model or gains.
It applies the commanded joint accelerations ``(theta_ddot, phi_ddot)`` as a zero-order hold.

Topics (relative names; ``/`` + name in the root namespace)
    publishes ``tip_measurement`` (flexarm_interfaces/TipMeasurement), ``plant_state``
    (PlantState), ``clock`` (rosgraph_msgs/Clock, lockstep only) and the standard mirrors
    ``joint_states`` (sensor_msgs/JointState: theta, phi, slide), ``tip_point``
    (geometry_msgs/PointStamped) and ``arm_markers`` (visualization_msgs/MarkerArray: the
    deflected arm as a LINE_STRIP, the target as a SPHERE), all in frame ``world``;
    subscribes ``joint_command`` (JointCommand).
Services
    ``~/reset`` (flexarm_interfaces/srv/Reset): back to the initial state (time runs on).
    ``~/start`` (std_srvs/srv/Trigger): with ``start_on_request``, the run starts when this is
    called and the observer (and ``min_state_subscribers``) are matched; refused with the
    reason otherwise.
Timing modes (parameter ``timing_mode``, read-only)
    ``lockstep``: publish the measurement of ``t_k``, wait for the command answering it
    (``measurement_sequence``), advance exactly ``command.sample_period`` with
    :meth:`PlantIntegrator.advance`, publish ``/clock`` and the next measurement. The same
    operations in the same order as the offline sampled loop, so the run is deterministic.
    ``realtime``: integrate against the wall clock in fixed steps, hold the latest command
    (zero-order hold), publish measurements at ``measurement_rate_hz``; the arrival time of
    each command is stamped into ``PlantState.command_received``. A command takes effect at
    its ``measurement_stamp + actuation_delay`` (on the integration grid) or on arrival if that
    instant has passed (counted as a late command); ``actuation_delay = 0``: on arrival.
    The controller tolerates a constant delay but not jitter (see the report of issue 4), so
    the fixed actuation instant keeps wall-clock jitter out of the loop.
Divergence
    a non-finite state, a tip deflection above ``divergence_fraction`` x the arm length or a
    joint angle beyond ``joint_limit_deg``: the plant stops integrating, reports status
    DIVERGED with the last finite state, and never publishes NaN or inf.

The ROS helpers it shares with the observer node and the runner are in :mod:`.ros_support`.
"""

from __future__ import annotations

import math
import resource
import sys
import time
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PointStamped
from rcl_interfaces.msg import (
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from flexarm_interfaces.msg import JointCommand, PlantState, TipMeasurement
from flexarm_interfaces.srv import Reset

from .case import arm_case_from_parameters
from .dynamics import ArmDynamics
from .integrator import PlantIntegrator, accuracy_step
from .ros_support import (
    CLOCK_QOS,
    FRAME_ID,
    MIRROR_QOS,
    PLANT_PARAMETER_DESCRIPTIONS,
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

STEADY = ClockType.STEADY_TIME


class PlantNode(Node):
    """The simulated arm; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("plant", **kwargs)
        self._steady = Clock(clock_type=STEADY)
        params = declare_arm_parameters(self, PLANT_PARAMETER_DESCRIPTIONS)
        self._mode = declare(
            self, "timing_mode", "realtime",
            "lockstep: advance exactly the commanded sample period per command (sim time, "
            "publishes /clock); realtime: integrate against the wall clock",
            read_only=True, constraints="one of: lockstep, realtime")
        if self._mode not in TIMING_MODES:
            raise ValueError(f"timing_mode must be one of {TIMING_MODES}, got {self._mode!r}")
        self._integration_step = declare(
            self, "integration_step", 0.0,
            "integration step bound (s); 0 = automatic: the arm's accuracy step (as the offline "
            "simulate) in lockstep, 1/measurement_rate_hz (at most that) in realtime",
            read_only=True, fp_range=(0.0, 0.05))
        self._measurement_rate = declare(
            self, "measurement_rate_hz", 1000.0,
            "realtime: tip measurements per second (the integration runs on this grid)",
            read_only=True, fp_range=(1.0, 10000.0))
        self._state_rate = declare(
            self, "state_rate_hz", 250.0,
            "realtime: plant_state messages per second of plant time (each carries the "
            "command in force); lockstep publishes one per sample", read_only=True,
            fp_range=(1.0, 10000.0))
        self._divergence_fraction = declare(
            self, "divergence_fraction", 2.0,
            "divergence when the tip deflection |(U_y(n), U_z(n))| exceeds this times the arm "
            "length (converging runs reach 0.74 for Fig 8 during the coarse swing)",
            fp_range=(0.01, 100.0))
        self._joint_limit = math.radians(declare(
            self, "joint_limit_deg", 180.0,
            "divergence when |theta| or |phi| exceeds this (deg)", fp_range=(1.0, 3600.0)))
        self._slide_tolerance = declare(
            self, "slide_tolerance_m", 1e-6,
            "a command whose slide differs from the arm's slide d (the case's static solution) "
            "by more than this (m) is malformed and dropped", fp_range=(0.0, 100.0))
        self._mirror_rate = declare(
            self, "mirror_rate_hz", 30.0,
            "rate of joint_states, tip_point and arm_markers (per second of plant time; 0 = off)",
            fp_range=(0.0, 1000.0))
        self._stop_time = declare(
            self, "stop_time", 0.0,
            "plant time (s) after which the plant holds (status HOLD); 0 = run until stopped. "
            "lockstep stops after round(stop_time / dt) samples, like the offline simulate",
            fp_range=(0.0, 1.0e6))
        self._actuation_delay_ns = int(round(1e9 * declare(
            self, "actuation_delay", 0.004,
            "realtime: a command takes effect at its measurement's stamp plus this (s), on the "
            "integration grid, so wall-clock jitter below it does not reach the loop; a command "
            "arriving later acts on arrival (counted late). 0 = every command acts on arrival",
            read_only=True, fp_range=(0.0, 1.0))))
        self._min_state_subscribers = declare(
            self, "min_state_subscribers", 0,
            "hold at t = 0 until plant_state has this many subscribers (the runner, a recorder)",
            read_only=True, int_range=(0, 64))
        self._start_on_request = declare(
            self, "start_on_request", False,
            "also hold at t = 0 until ~/start (std_srvs/Trigger) is called: for a runner that "
            "knows when everything it started is matched (a listener that joins early cannot "
            "start the run, and no endpoint of the run is matched while it runs)",
            read_only=True)
        self._start_requested = False
        self._command_timeout = declare(
            self, "command_timeout", 0.5,
            "lockstep: re-send the pending measurement after this long without an answer "
            "(s, wall clock)", fp_range=(0.01, 60.0))
        self.realtime_priority = declare_priority(self)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._case = arm_case_from_parameters(params)
        self._model = self._case.model()
        equilibrium = self._case.equilibrium()
        self._slide = float(equilibrium.slide)
        self._dynamics = ArmDynamics(self._model, self._slide)
        self._n = self._dynamics.n
        auto_step = accuracy_step(self._model)
        if self._mode == "lockstep":
            max_step = self._integration_step or auto_step
            self._step_ns = 0
        else:
            period = 1.0 / self._measurement_rate
            step = self._integration_step or min(auto_step, period)
            self._step_ns = max(1, int(round(step * 1e9)))
            max_step = self._step_ns * 1e-9
            self._measurement_every = max(1, int(round(period * 1e9 / self._step_ns)))
            self._state_every = max(1, int(round(1e9 / self._state_rate / self._step_ns)))
        self._integrator = PlantIntegrator(self._dynamics, max_step)
        self._max_step = max_step
        if self._mode == "realtime":
            self._integrator.scheme(max_step)  # built now, not in the first sample (10-20 ms)
        self._z0 = self._case.initial_state(self._dynamics)
        self._target = np.asarray(self._case.target.cartesian, dtype=float)
        self._length = float(self._model.length)

        # run state
        self._z = self._z0.copy()
        self._tip = self._dynamics.tip_position(self._z)
        self._u = (0.0, 0.0)
        self._t = 0.0  # plant time (s) since the start
        self._samples = 0  # advances (lockstep) / integration steps (realtime)
        self._status = PlantState.STATUS_HOLD
        self._started = False
        self._finished = False
        self._divergence: dict | None = None
        self._measurement_seq = 0
        self._state_seq = 0
        self._awaiting: int | None = None  # lockstep: measurement sequence awaiting its command
        self._sent_at = 0.0
        self._stamp0_ns = 0
        self._next_mirror_t = 0.0
        self._cmd_seq = 0
        self._cmd_stamp = Time()
        self._cmd_received_ns = 0
        self._cmd_dt = 0.0
        self._pending: list[tuple] = []  # realtime: commands waiting for their grid point
        self._lateness = np.zeros(1 << 17)  # realtime: publication lateness (ns), a ring
        self._command_latency = np.zeros(1 << 16)  # realtime: arrival - measurement stamp (ns)
        self._command_count = 0
        self._counts = {"commands": 0, "dropped_commands": 0, "stale_commands": 0,
                        "late_commands": 0,
                        "resent_measurements": 0, "measurements": 0, "resets": 0,
                        "late_steps": 0, "max_catch_up_steps": 0}
        self._drop_reasons: dict[str, int] = {}
        self._wall_start = 0.0
        self._wall_end = 0.0

        qos = control_qos(self._mode)
        self._tip_pub = self.create_publisher(TipMeasurement, "tip_measurement", qos)
        self._state_pub = self.create_publisher(PlantState, "plant_state", STATE_QOS)
        self._joint_pub = self.create_publisher(JointState, "joint_states", MIRROR_QOS)
        self._point_pub = self.create_publisher(PointStamped, "tip_point", MIRROR_QOS)
        self._marker_pub = self.create_publisher(MarkerArray, "arm_markers", MIRROR_QOS)
        self._clock_pub = (self.create_publisher(ClockMsg, "clock", CLOCK_QOS)
                           if self._mode == "lockstep" else None)
        callback = (self._on_command_lockstep if self._mode == "lockstep"
                    else self._on_command_realtime)
        self._command_sub = self.create_subscription(
            JointCommand, "joint_command", callback, control_qos(self._mode, subscription=True))
        self.create_service(Reset, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/start", self._on_start)

        # preallocated messages (filled in place each sample)
        self._tip_msg = TipMeasurement()
        self._tip_msg.header.frame_id = FRAME_ID
        self._state_msg = PlantState()
        self._state_msg.header.frame_id = FRAME_ID
        self._clock_msg = ClockMsg()
        self._joint_msg = JointState(name=["theta", "phi", "slide"])
        self._joint_msg.header.frame_id = FRAME_ID
        self._point_msg = PointStamped()
        self._point_msg.header.frame_id = FRAME_ID
        self._markers = self._make_markers()

        self._start_timer = self.create_timer(0.02, self._check_start, clock=self._steady)
        self._status_timer = self.create_timer(0.2, self._publish_status, clock=self._steady)
        self._resend_timer = None
        self._step_timer = None
        self._cpu_start = 0.0
        self.get_logger().info(
            f"plant ready: case {self._case.name}, {self._mode}, n = {self._n}, "
            f"slide d = {self._slide:.6g} m, step <= {max_step * 1e3:g} ms")

    # -- parameters
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        updates = {}
        for p in parameters:
            value = p.value
            if p.name in ("divergence_fraction", "joint_limit_deg", "slide_tolerance_m",
                          "mirror_rate_hz", "stop_time", "command_timeout"):
                if not (isinstance(value, float) and math.isfinite(value)):
                    return SetParametersResult(
                        successful=False, reason=f"{p.name} must be a finite number, got {value!r}")
                updates[p.name] = value
        for name, value in updates.items():
            if name == "divergence_fraction":
                self._divergence_fraction = value
            elif name == "joint_limit_deg":
                self._joint_limit = math.radians(value)
            elif name == "slide_tolerance_m":
                self._slide_tolerance = value
            elif name == "mirror_rate_hz":
                self._mirror_rate = value
                self._next_mirror_t = self._t
            elif name == "stop_time":
                self._stop_time = value
            elif name == "command_timeout":
                self._command_timeout = value
        return SetParametersResult(successful=True)

    # -- start
    def _waiting_for(self) -> str | None:
        """What the start still waits for (besides ~/start), or None."""
        if self._tip_pub.get_subscription_count() < 1:
            return "no subscriber of tip_measurement (the observer) yet"
        if self._command_sub.get_publisher_count() < 1:
            return "no publisher of joint_command (the observer) yet"
        if self._state_pub.get_subscription_count() < self._min_state_subscribers:
            return (f"plant_state has {self._state_pub.get_subscription_count()} of "
                    f"{self._min_state_subscribers} subscribers")
        return None

    def _on_start(self, request: Trigger.Request, response: Trigger.Response):
        if self._started:
            response.success = False
            response.message = "already started"
            return response
        waiting = self._waiting_for()
        if waiting is not None:
            response.success = False
            response.message = f"not started: {waiting}"
            return response
        self._start_requested = True
        self._check_start()
        response.success = True
        response.message = "started"
        return response

    def _check_start(self) -> None:
        if self._started:
            return
        if self._start_on_request and not self._start_requested:
            return
        if self._waiting_for() is not None:
            return
        self._started = True
        self._start_timer.cancel()
        self._status = PlantState.STATUS_RUNNING
        self._wall_start = time.perf_counter()
        self._cpu_start = time.process_time()
        self.get_logger().info("observer matched: running")
        if self._mode == "lockstep":
            self._stamp0_ns = 0
            self._publish_measurement()
            self._publish_clock()
            self._publish_state()
            self._publish_mirrors(force=True)
            self._resend_timer = self.create_timer(
                min(0.05, self._command_timeout / 2), self._check_resend, clock=self._steady)
        else:
            # the timer first, so that its ticks fall just after the grid instants
            self._step_timer = self.create_timer(
                self._step_ns * 1e-9, self._on_step_timer, clock=self._steady)
            self._stamp0_ns = time.time_ns()
            self._publish_measurement()
            self._publish_state()
            self._publish_mirrors(force=True)

    # -- lockstep
    def _on_command_lockstep(self, msg: JointCommand) -> None:
        if self._status != PlantState.STATUS_RUNNING or msg.measurement_sequence != self._awaiting:
            self._counts["stale_commands"] += 1
            return
        self._awaiting = None
        reason = self._malformed(msg)
        dt = msg.sample_period
        if reason is None and not (math.isfinite(dt) and dt > 0.0):
            reason = "sample period"
        if reason is None:
            self._accept(msg, time_ns(self._tip_msg.header.stamp))
            self._cmd_dt = dt
        elif self._cmd_dt <= 0.0:  # nothing valid to hold yet: ask again
            self._drop(reason)
            self._awaiting = self._measurement_seq - 1
            return
        else:
            self._drop(reason)  # zero-order hold of the last valid command
            dt = self._cmd_dt
        z = self._integrator.advance(self._z, self._u, dt)
        self._samples += 1
        self._t += dt
        if not self._commit(z):
            return
        # the measurement first: the observer works on it while this node publishes the rest
        if self._stop_time > 0.0 and self._t >= self._stop_time - 0.5 * dt:
            self._publish_clock()
            self._finish()
            return
        self._publish_measurement()
        self._publish_clock()
        self._publish_state()
        self._publish_mirrors()

    def _check_resend(self) -> None:
        if self._awaiting is None or self._status != PlantState.STATUS_RUNNING:
            return
        if time.monotonic() - self._sent_at > self._command_timeout:
            self._tip_pub.publish(self._tip_msg)
            self._sent_at = time.monotonic()
            self._counts["resent_measurements"] += 1

    # -- realtime
    def _on_command_realtime(self, msg: JointCommand) -> None:
        received = time.time_ns()
        if self._status != PlantState.STATUS_RUNNING:
            self._counts["stale_commands"] += 1
            return
        reason = self._malformed(msg)
        if reason is not None:
            self._drop(reason)
            return
        self._catch_up(received)  # the held command acts up to the arrival
        if self._status != PlantState.STATUS_RUNNING:
            return
        step = self._step_ns
        latency = self._command_latency
        measured_ns = time_ns(msg.measurement_stamp)
        latency[self._command_count % len(latency)] = received - measured_ns
        self._command_count += 1
        if self._actuation_delay_ns > 0:
            # takes effect at measurement stamp + actuation_delay, on the integration grid
            due_ns = measured_ns + self._actuation_delay_ns - self._stamp0_ns
            effective = -(-due_ns // step)
            if due_ns <= received - self._stamp0_ns:  # its instant has passed: acts now
                self._counts["late_commands"] += 1
        else:
            effective = self._samples  # as soon as it arrives (from the current grid point)
        entry = (max(effective, self._samples), msg.theta_acceleration, msg.phi_acceleration,
                 msg.sequence, msg.header.stamp, received, msg.sample_period)
        pending = self._pending
        if pending and pending[-1][0] > entry[0]:  # out of order (rare): keep the queue sorted
            pending.append(entry)
            pending.sort(key=lambda e: e[0])
        else:
            pending.append(entry)
        if entry[0] <= self._samples:
            self._apply_pending()

    def _apply_pending(self) -> None:
        """Apply the queued commands whose grid point has come (the newest of them holds)."""
        pending = self._pending
        while pending and pending[0][0] <= self._samples:
            _, ua, ub, seq, stamp, received, dt = pending.pop(0)
            self._u = (ua, ub)
            self._cmd_seq = seq
            self._cmd_stamp = stamp
            self._cmd_received_ns = received
            self._cmd_dt = dt
            self._counts["commands"] += 1

    def _on_step_timer(self) -> None:
        if self._status == PlantState.STATUS_RUNNING:
            self._catch_up(time.time_ns())

    def _catch_up(self, now_ns: int) -> None:
        """Integrate step by step up to ``now_ns`` (whole steps), publishing what is due."""
        due = (now_ns - self._stamp0_ns) // self._step_ns
        steps = due - self._samples
        if steps <= 0:
            return
        if steps > 1:
            self._counts["late_steps"] += steps - 1
            self._counts["max_catch_up_steps"] = max(self._counts["max_catch_up_steps"], steps)
        h = self._max_step
        while self._samples < due:
            if self._pending:
                self._apply_pending()
            z = self._integrator.advance(self._z, self._u, h)
            self._samples += 1
            self._t = self._samples * self._step_ns * 1e-9
            if not self._commit(z):
                return
            if self._samples % self._measurement_every == 0:
                self._publish_measurement()
            if self._samples % self._state_every == 0:
                self._publish_state()
                self._publish_mirrors()
            if self._stop_time > 0.0 and self._t >= self._stop_time - 0.5e-9 * self._step_ns:
                self._finish()
                return

    # -- shared steps
    def _malformed(self, msg: JointCommand) -> str | None:
        if not (math.isfinite(msg.theta_acceleration) and math.isfinite(msg.phi_acceleration)):
            return "non-finite acceleration"
        if not (math.isfinite(msg.slide) and abs(msg.slide - self._slide) <= self._slide_tolerance):
            return "wrong slide"
        return None

    def _drop(self, reason: str) -> None:
        self._counts["dropped_commands"] += 1
        first = reason not in self._drop_reasons
        self._drop_reasons[reason] = self._drop_reasons.get(reason, 0) + 1
        if first:
            self.get_logger().warning(
                f"dropped a malformed command ({reason}); counting further ones")

    def _accept(self, msg: JointCommand, received_ns: int) -> None:
        """Lockstep: the command holds from now on."""
        self._u = (msg.theta_acceleration, msg.phi_acceleration)
        self._cmd_seq = msg.sequence
        self._cmd_stamp = msg.header.stamp
        self._cmd_received_ns = received_ns
        self._counts["commands"] += 1

    def _commit(self, z: np.ndarray) -> bool:
        """Take ``z`` as the new state unless it counts as divergence (then stop)."""
        reason = None
        if not np.all(np.isfinite(z)):
            reason = "non-finite state"
        else:
            n = self._n
            deflection = math.hypot(z[3 + n], z[3 + 2 * n])
            if deflection > self._divergence_fraction * self._length:
                reason = (f"tip deflection {deflection:.3g} m above {self._divergence_fraction:g} "
                          f"x the arm length")
            elif abs(z[0]) > self._joint_limit or abs(z[1]) > self._joint_limit:
                reason = (f"joint angle beyond {math.degrees(self._joint_limit):g} deg "
                          f"(theta {math.degrees(z[0]):.4g}, phi {math.degrees(z[1]):.4g})")
            self._z = z
            self._tip = self._dynamics.tip_position(z)
        if reason is None:
            return True
        self._status = PlantState.STATUS_DIVERGED
        self._wall_end = time.perf_counter()
        self._divergence = {"time_s": self._t, "reason": reason, "sample": self._samples}
        self._cancel_loop()
        self.get_logger().error(f"DIVERGED at t = {self._t:.4f} s: {reason}; integration stopped")
        self._publish_state()  # the last finite state
        return False

    def _finish(self) -> None:
        self._status = PlantState.STATUS_HOLD
        self._finished = True
        self._wall_end = time.perf_counter()
        self._cancel_loop()
        self._publish_state()
        self._publish_mirrors(force=True)
        self.get_logger().info(f"stop time reached at t = {self._t:.6g} s: holding")

    def _cancel_loop(self) -> None:
        self._awaiting = None
        if self._step_timer is not None:
            self._step_timer.cancel()

    # -- publishing
    def _stamp(self) -> int:
        if self._step_ns:  # realtime: exact integers on the integration grid
            return self._stamp0_ns + self._samples * self._step_ns
        return int(round(self._t * 1e9))

    def _publish_measurement(self) -> None:
        msg = self._tip_msg
        tip = self._tip
        stamp = self._stamp()
        time_msg(stamp, msg.header.stamp)
        if self._step_ns:  # realtime: how late after its instant the measurement goes out
            lateness = self._lateness
            lateness[self._measurement_seq % len(lateness)] = time.time_ns() - stamp
        msg.sequence = self._measurement_seq
        p = msg.tip_position
        p.x, p.y, p.z = float(tip[0]), float(tip[1]), float(tip[2])
        self._awaiting = self._measurement_seq if self._mode == "lockstep" else None
        self._measurement_seq += 1
        self._sent_at = time.monotonic()
        self._counts["measurements"] += 1
        self._tip_pub.publish(msg)

    def _publish_clock(self) -> None:
        time_msg(self._stamp(), self._clock_msg.clock)
        self._clock_pub.publish(self._clock_msg)

    def _publish_state(self) -> None:
        z, n, msg = self._z, self._n, self._state_msg
        time_msg(self._stamp(), msg.header.stamp)
        msg.sequence = self._state_seq
        self._state_seq += 1
        msg.theta, msg.phi, msg.theta_dot, msg.phi_dot = (float(z[0]), float(z[1]),
                                                           float(z[2]), float(z[3]))
        msg.slide = self._slide
        msg.u_y = doubles(z[4:4 + n])
        msg.u_z = doubles(z[4 + n:4 + 2 * n])
        msg.u_y_dot = doubles(z[4 + 2 * n:4 + 3 * n])
        msg.u_z_dot = doubles(z[4 + 3 * n:4 + 4 * n])
        tip = self._tip
        x, y, zz = float(tip[0]), float(tip[1]), float(tip[2])
        msg.theta_tip = math.atan2(y, x)
        msg.phi_tip = math.acos(max(-1.0, min(1.0, zz / math.sqrt(x * x + y * y + zz * zz))))
        torque = self._dynamics.joint_torques(z, self._u)
        msg.torque_theta, msg.torque_phi = float(torque[0]), float(torque[1])
        p = msg.tip_position
        p.x, p.y, p.z = x, y, zz
        msg.command_sequence = self._cmd_seq
        msg.command_stamp = self._cmd_stamp
        time_msg(self._cmd_received_ns, msg.command_received)
        msg.status = self._status
        self._state_pub.publish(msg)

    def _publish_status(self) -> None:
        """While not running (waiting, holding, diverged): the state at a low rate."""
        if self._status != PlantState.STATUS_RUNNING:
            self._publish_state()

    def _publish_mirrors(self, force: bool = False) -> None:
        """The standard-type mirrors, at ``mirror_rate_hz`` of plant time, to whoever listens."""
        if self._mirror_rate <= 0.0 or (not force and self._t < self._next_mirror_t):
            return
        self._next_mirror_t = self._t + 1.0 / self._mirror_rate
        z = self._z
        stamp = time_msg(self._stamp())
        if self._joint_pub.get_subscription_count():
            joint = self._joint_msg
            joint.header.stamp = stamp
            joint.position = [float(z[0]), float(z[1]), self._slide]
            joint.velocity = [float(z[2]), float(z[3]), 0.0]
            joint.effort = [self._state_msg.torque_theta, self._state_msg.torque_phi, 0.0]
            self._joint_pub.publish(joint)
        if self._point_pub.get_subscription_count():
            tip = self._tip
            point = self._point_msg
            point.header.stamp = stamp
            point.point.x, point.point.y, point.point.z = (float(tip[0]), float(tip[1]),
                                                           float(tip[2]))
            self._point_pub.publish(point)
        if self._marker_pub.get_subscription_count():
            arm = self._markers.markers[0]
            arm.header.stamp = stamp
            arm.points = [Point(x=float(a), y=float(b), z=float(c))
                          for a, b, c in self._dynamics.node_positions_fixed(z)]
            self._markers.markers[1].header.stamp = stamp
            self._marker_pub.publish(self._markers)

    def _make_markers(self) -> MarkerArray:
        radius = float(self._case.arm.outer_radius)
        arm = Marker(ns="arm", id=0, type=Marker.LINE_STRIP, action=Marker.ADD)
        arm.header.frame_id = FRAME_ID
        arm.pose.orientation.w = 1.0
        arm.scale.x = max(0.02, 2.0 * radius)
        arm.color.r, arm.color.g, arm.color.b, arm.color.a = 0.8, 0.8, 0.85, 1.0
        target = Marker(ns="target", id=1, type=Marker.SPHERE, action=Marker.ADD)
        target.header.frame_id = FRAME_ID
        target.pose.position.x, target.pose.position.y, target.pose.position.z = (
            float(v) for v in self._target)
        target.pose.orientation.w = 1.0
        target.scale.x = target.scale.y = target.scale.z = max(0.05, 0.02 * self._length)
        target.color.r, target.color.g, target.color.b, target.color.a = 0.1, 0.8, 0.2, 0.8
        return MarkerArray(markers=[arm, target])

    # -- reset
    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        self._z = self._z0.copy()
        self._tip = self._dynamics.tip_position(self._z)
        self._u = (0.0, 0.0)
        self._divergence = None
        self._counts["resets"] += 1
        response.success = True
        if not self._started:
            self._status = PlantState.STATUS_HOLD
            response.message = "plant reset (not started yet)"
            return response
        self._status = PlantState.STATUS_RUNNING if not self._finished else PlantState.STATUS_HOLD
        self._pending.clear()
        if self._mode == "realtime" and self._status == PlantState.STATUS_RUNNING:
            self._samples = (time.time_ns() - self._stamp0_ns) // self._step_ns
            self._t = self._samples * self._step_ns * 1e-9
            if self._step_timer is not None and self._step_timer.is_canceled():
                self._step_timer.reset()
        self._publish_state()
        if self._status == PlantState.STATUS_RUNNING:
            self._publish_measurement()
        response.message = f"plant reset to the initial state at t = {self._t:.6g} s"
        self.get_logger().info(response.message)
        return response

    # -- report
    def _lateness_report(self) -> dict:
        count = min(self._measurement_seq, len(self._lateness))
        if not self._step_ns or count == 0:
            return {}
        values = self._lateness[:count] * 1e-9
        out = {"publish_lateness_p50_s": float(np.percentile(values, 50)),
               "publish_lateness_p99_s": float(np.percentile(values, 99)),
               "publish_lateness_max_s": float(values.max())}
        count = min(self._command_count, len(self._command_latency))
        if count:  # every command, not only those still in force when a state goes out
            values = self._command_latency[:count] * 1e-9
            out.update({"command_latency_p50_s": float(np.percentile(values, 50)),
                        "command_latency_p99_s": float(np.percentile(values, 99)),
                        "command_latency_max_s": float(values.max())})
        return out

    def report(self) -> dict:
        end = self._wall_end or time.perf_counter()
        wall = end - self._wall_start if self._started else 0.0
        names = {PlantState.STATUS_RUNNING: "running", PlantState.STATUS_DIVERGED: "diverged",
                 PlantState.STATUS_HOLD: "hold"}
        z = self._z
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return {
            "node": "plant",
            "cpu_time_s": usage.ru_utime + usage.ru_stime,
            "loop_cpu_time_s": time.process_time() - self._cpu_start if self._started else 0.0,
            "case": self._case.name,
            "timing_mode": self._mode,
            "status": names.get(self._status, str(self._status)),
            "started": self._started,
            "finished": self._finished,
            "plant_time_s": self._t,
            "samples": self._samples,
            "wall_time_s": wall,
            "samples_per_s": self._samples / wall if wall > 0 else None,
            "divergence": self._divergence,
            "drop_reasons": dict(self._drop_reasons),
            **self._lateness_report(),
            **self._counts,
            "final_state": {"theta": float(z[0]), "phi": float(z[1]), "theta_dot": float(z[2]),
                            "phi_dot": float(z[3]),
                            "tip": [float(v) for v in self._dynamics.tip_position(z)]},
        }


def main(args: list[str] | None = None) -> int:
    return run_node(PlantNode, "plant", args)


if __name__ == "__main__":
    sys.exit(main())
