"""The ``plant`` node: the simulated 12-element arm behind DDS (``ros2 run flexarm_plant plant``).

A thin shell: the parameters come from :data:`.parameters.PLANT_SCHEMA`, the arm is a
:class:`~.simulator.PlantSimulator` (state, integrator, actuation model, divergence rule) and
the realtime wall-clock stepping is a :class:`~.realtime.RealtimeStepper`. The node knows the
arm and its case, never the controller's model or gains.

Topics (relative names; ``/`` + name in the root namespace)
    publishes ``tip_measurement`` (flexarm_interfaces/TipMeasurement), ``plant_state``
    (PlantState), ``actuation`` (ActuationEvent: one per received command), ``clock``
    (rosgraph_msgs/Clock, lockstep only) and the standard mirrors ``joint_states``
    (sensor_msgs/JointState: theta, phi, slide), ``tip_point`` (geometry_msgs/PointStamped) and
    ``arm_markers`` (visualization_msgs/MarkerArray: the deflected arm as a LINE_STRIP, the
    target as a SPHERE), all in frame ``world``; subscribes ``joint_command`` (JointCommand)
    and ``observer_ready`` (ObserverReady; reliable, transient local).
Start handshake
    After construction the plant draws a random non-zero ``session`` and waits at t = 0 in
    status WAITING, publishing its state (with ``reason`` = what it waits for) every 0.1 s.
    It starts (realtime: integrating; lockstep: publishing the first measurement) once an
    ObserverReady with its session and ``ready`` has arrived, the observer's tip subscription
    and command publisher are matched, ``min_state_subscribers`` holds and, with
    ``start_on_request``, ``~/start`` was called. Commands of another session are dropped,
    counted and reported on ``actuation`` (reason "foreign session").
Safety (realtime; :mod:`.safety`)
    A command watchdog: no valid command for ``command_watchdog_timeout`` (default: the
    actuation delay plus 3 sample periods of the last command, or of the ready observer
    before the first; the first after a start within 0.5 s) -> FAULT:
    both joints braked to rest with at most ``brake_deceleration``, an error logged, the
    state published with the reason. It is checked once per wake-up at the previous
    wake-up's instant, up to which the node has read every command that arrived, so a stall
    of the plant's own process is not taken for a silent observer. A divergence
    brakes the arm the same way (after one DIVERGED state). Accelerations beyond
    ``joint_acceleration_limit`` are clamped (outcome CLAMPED); a command must answer a
    measurement this plant published, and its due time must lie within
    [now - watchdog timeout, now + actuation_delay + command_due_margin]. The run resumes only
    through ``~/rearm`` and then a ready observer of the new session.
Services
    ``~/reset`` (flexarm_interfaces/srv/Reset): back to the initial state at t = 0 with a new
    session, status WAITING (the observer re-synchronises).
    ``~/rearm`` (std_srvs/srv/Trigger): after a FAULT with the joints at rest: a new session,
    status WAITING at the current plant time (the arm held at rest) until its observer is
    ready; refused with the reason otherwise (still braking, diverged, not in FAULT).
    ``~/start`` (std_srvs/srv/Trigger): with ``start_on_request``, the run starts when this is
    called and the start conditions hold; refused with the reason otherwise.
Timing modes (parameter ``timing_mode``, read-only)
    ``lockstep``: publish the measurement of ``t_k``, wait for the command answering it
    (``measurement_sequence``), apply it at ``t_k`` (zero-order hold), advance exactly
    ``command.sample_period``, publish ``/clock`` and the next measurement: the offline
    sampled loop's operations in its order, on the same simulator, so the run is deterministic.
    ``realtime``: integrate on a fixed grid against the wall clock (absolute deadlines; late
    wake-ups catch up, counted), publish measurements at ``measurement_rate_hz``; a command
    takes effect at its measurement's stamp + ``actuation_delay`` on the grid (a fixed delay
    keeps link jitter out of the loop), or on arrival if that instant has passed (late) or the
    delay is 0.
Divergence
    the :class:`~.simulator.DivergenceRule` of the offline loop with this node's bounds
    (``divergence_fraction``, ``joint_error_limit_deg``, ``joint_limit_deg``): the plant stops
    integrating, reports status DIVERGED with the last finite state, never publishes NaN or inf.
"""

from __future__ import annotations

import functools
import math
import resource
import secrets
import sys
import time
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.timer import Timer
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from flexarm_interfaces.msg import (
    ActuationEvent,
    JointCommand,
    ObserverReady,
    PlantState,
    TipMeasurement,
)
from flexarm_interfaces.srv import Reset

from .actuation import FixedDelay, OnArrival, ZeroOrderHold
from .case import arm_case_from_parameters
from .dynamics import ArmDynamics
from .integrator import accuracy_step
from .parameters import LIVE_PARAMETERS, PLANT_SCHEMA, PlantConfig, arm_parameters
from .realtime import RealtimeStepper
from .ros_support import (
    CLOCK_QOS,
    FRAME_ID,
    MIRROR_QOS,
    READY_QOS,
    STATE_QOS,
    control_qos,
    declare_schema,
    doubles,
    run_node,
    time_msg,
    time_ns,
)
from .safety import (
    CommandWatchdog,
    InputLimits,
    PublishedMeasurements,
    default_watchdog_timeout,
)
from .schema import ParameterError
from .simulator import APPLIED, LATE, ActuationRecord, DivergenceRule, PlantSimulator

STEADY = ClockType.STEADY_TIME
STATUS_NAMES = {PlantState.STATUS_RUNNING: "running", PlantState.STATUS_DIVERGED: "diverged",
                PlantState.STATUS_HOLD: "hold", PlantState.STATUS_WAITING: "waiting",
                PlantState.STATUS_FAULT: "fault"}
OUTCOMES = {APPLIED: ActuationEvent.OUTCOME_APPLIED, LATE: ActuationEvent.OUTCOME_LATE}
#: The sample period assumed by the default watchdog timeout when the observer gives none (s).
FALLBACK_SAMPLE_PERIOD = 0.01
#: The first command after a start may take this long (s; at least the watchdog timeout):
#: the observer's first sample includes its first-call costs.
FIRST_COMMAND_GRACE = 0.5
#: Published measurements remembered (sequence -> stamp, plant time) to place commands.
MEASUREMENT_MEMORY = 4096


def _quiet_at_shutdown(callback):
    """A callback that stays silent when SIGINT/SIGTERM invalidated the context under it
    (its publishers fail then: part of the shutdown, not an error)."""

    @functools.wraps(callback)  # the signature too: rclpy passes a timer callback what it takes
    def wrapped(self, *args):
        try:
            return callback(self, *args)
        except BaseException:  # KeyboardInterrupt too: raised after rclpy shut the context
            if self.context.ok():
                raise
            return None

    return wrapped


def new_session() -> int:
    """A random non-zero uint64 session token."""
    return secrets.randbits(64) or 1


class PlantNode(Node):
    """The simulated arm; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("plant", **kwargs)
        self._steady = Clock(clock_type=STEADY)
        values = declare_schema(self, PLANT_SCHEMA)
        self._config = config = PlantConfig.from_parameters(values)
        self._mode = config.timing_mode
        self.realtime_priority = config.realtime_priority
        self._mirror_rate = config.mirror_rate_hz
        self._stop_time = config.stop_time
        self._command_timeout = config.command_timeout
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._case = arm_case_from_parameters(arm_parameters(values))
        self._model = self._case.model()
        equilibrium = self._case.equilibrium()
        self._slide = float(equilibrium.slide)
        self._dynamics = ArmDynamics(self._model, self._slide)
        self._n = self._dynamics.n
        self._length = float(self._model.length)
        rule = DivergenceRule(self._length, (float(equilibrium.theta), float(equilibrium.phi)),
                              config.divergence_fraction, config.joint_error_limit,
                              config.joint_limit)
        auto_step = accuracy_step(self._model)
        self._z0 = self._case.initial_state(self._dynamics)
        if self._mode == "lockstep":
            max_step = config.integration_step or auto_step
            self._sim = PlantSimulator(self._dynamics, self._z0, max_step, ZeroOrderHold(), rule,
                                       keep_records=True)
            self._stepper: RealtimeStepper | None = None
            self._step_ns = 0
        else:
            period = 1.0 / config.measurement_rate_hz
            step = config.integration_step or min(auto_step, period)
            self._step_ns = max(1, int(round(step * 1e9)))
            max_step = self._step_ns * 1e-9
            actuation = (FixedDelay(config.actuation_delay) if config.actuation_delay > 0.0
                         else OnArrival())
            self._sim = PlantSimulator(self._dynamics, self._z0, max_step, actuation, rule,
                                       grid_step=max_step, keep_records=True)
            self._sim.integrator.scheme(max_step)  # built now, not in the first sample (10-20 ms)
            self._stepper = RealtimeStepper(self._step_ns, time.time_ns,
                                            config.max_catch_up_steps or None)
            self._measurement_every = max(1, int(round(period * 1e9 / self._step_ns)))
            self._state_every = max(1, int(round(1e9 / config.state_rate_hz / self._step_ns)))
        self._max_step = max_step
        self._limits = InputLimits(config.joint_acceleration_limit,
                                   config.actuation_delay if self._stepper is not None else 0.0,
                                   config.command_due_margin)
        self._watchdog = CommandWatchdog(config.command_watchdog_timeout or 1.0)
        self._fault: dict | None = None
        self._read_until = 0.0  # realtime: plant time up to which every command was read
        self._target = np.asarray(self._case.target.cartesian, dtype=float)

        # run state
        self._session = new_session()
        self._ready: ObserverReady | None = None
        self._tip = self._dynamics.tip_position(self._z0)
        self._samples = 0  # advances (lockstep) / integration steps (realtime), all sessions
        self._status = PlantState.STATUS_WAITING
        self._reason = ""
        self._start_requested = False
        self._started = False  # this session runs (or ran)
        self._ever_started = False
        self._finished = False
        self._divergence: dict | None = None
        self._measurement_seq = 0
        self._state_seq = 0
        self._measurements = PublishedMeasurements(MEASUREMENT_MEMORY)
        self._awaiting: int | None = None  # lockstep: measurement sequence awaiting its command
        self._last_dt = 0.0  # lockstep: sample period of the last valid command
        self._sent_at = 0.0
        self._base_ns = 0  # plant-clock stamp of this session's t = 0
        self._next_mirror_t = 0.0
        self._lateness = np.zeros(1 << 17)  # realtime: publication lateness (ns), a ring
        self._command_latency = np.zeros(1 << 16)  # realtime: arrival - measurement stamp (ns)
        self._command_count = 0
        self._counts = {"commands": 0, "dropped_commands": 0, "stale_commands": 0,
                        "late_commands": 0, "superseded_commands": 0,
                        "foreign_commands": 0, "resent_measurements": 0, "measurements": 0,
                        "clamped_commands": 0, "faults": 0, "rearms": 0,
                        "resets": 0, "late_steps": 0, "max_catch_up_steps": 0, "overruns": 0,
                        "skipped_steps": 0}
        self._drop_reasons: dict[str, int] = {}
        self._wall_start = 0.0
        self._wall_end = 0.0
        self._cpu_start = 0.0

        qos = control_qos(self._mode)
        self._tip_pub = self.create_publisher(TipMeasurement, "tip_measurement", qos)
        self._state_pub = self.create_publisher(PlantState, "plant_state", STATE_QOS)
        self._actuation_pub = self.create_publisher(ActuationEvent, "actuation", STATE_QOS)
        self._joint_pub = self.create_publisher(JointState, "joint_states", MIRROR_QOS)
        self._point_pub = self.create_publisher(PointStamped, "tip_point", MIRROR_QOS)
        self._marker_pub = self.create_publisher(MarkerArray, "arm_markers", MIRROR_QOS)
        self._clock_pub = (self.create_publisher(ClockMsg, "clock", CLOCK_QOS)
                           if self._mode == "lockstep" else None)
        self._command_sub = self.create_subscription(
            JointCommand, "joint_command", self._on_command,
            control_qos(self._mode, subscription=True))
        self._ready_sub = self.create_subscription(
            ObserverReady, "observer_ready", self._on_ready, READY_QOS)
        self.create_service(Reset, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/rearm", self._on_rearm)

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
        self._status_timer = self.create_timer(0.1, self._publish_status, clock=self._steady)
        self._resend_timer: Timer | None = None
        self._step_timer: Timer | None = None
        self._reason = self._waiting_for() or ""
        self.get_logger().info(
            f"plant ready: case {self._case.name}, {self._mode}, n = {self._n}, "
            f"slide d = {self._slide:.6g} m, step <= {max_step * 1e3:g} ms, "
            f"session {self._session}")

    # -- parameters
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        updates = {}
        for p in parameters:
            if p.name not in LIVE_PARAMETERS:
                continue  # read-only ones are refused by their descriptors
            try:
                updates[p.name] = PLANT_SCHEMA[p.name].si(p.value)
            except ParameterError as error:
                return SetParametersResult(successful=False, reason=str(error))
        for name, value in updates.items():
            if name == "mirror_rate_hz":
                self._mirror_rate = value
                self._next_mirror_t = self._sim.t
            elif name == "stop_time":
                self._stop_time = value
            elif name == "command_timeout":
                self._command_timeout = value
        return SetParametersResult(successful=True)

    # -- start
    def _waiting_for(self) -> str | None:
        """What the start still waits for (besides ~/start), or None."""
        ready = self._ready
        if ready is None:
            return f"waiting for an observer ready for session {self._session}"
        if self._tip_pub.get_subscription_count() < 1:
            return "no subscriber of tip_measurement (the observer) yet"
        if self._command_sub.get_publisher_count() < 1:
            return "no publisher of joint_command (the observer) yet"
        if self._state_pub.get_subscription_count() < self._config.min_state_subscribers:
            return (f"plant_state has {self._state_pub.get_subscription_count()} of "
                    f"{self._config.min_state_subscribers} subscribers")
        return None

    @_quiet_at_shutdown
    def _on_ready(self, msg: ObserverReady) -> None:
        if msg.session != self._session:
            return  # an observer of another (older) session
        if msg.ready:
            if self._ready is None:
                self.get_logger().info(
                    f"observer ready for session {self._session} (plant state "
                    f"{msg.plant_state_sequence}, t = {msg.plant_time:g} s, dt = "
                    f"{msg.sample_period:g} s, {msg.loop_variant or 'standard'})")
            self._ready = msg
            self._check_start()
        elif self._ready is not None:
            self._ready = None
            self.get_logger().warning(f"the observer withdrew from session {self._session}")
            if self._status == PlantState.STATUS_RUNNING and self._stepper is not None:
                self._enter_fault("the observer withdrew (ObserverReady.ready = False)")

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

    @_quiet_at_shutdown
    def _check_start(self) -> None:
        if self._started or self._status != PlantState.STATUS_WAITING:
            return
        waiting = self._waiting_for()
        if waiting is None and self._config.start_on_request and not self._start_requested:
            waiting = "waiting for ~/start"
        if waiting is not None:
            self._reason = waiting
            return
        self._started = True
        self._start_timer.cancel()
        self._status = PlantState.STATUS_RUNNING
        self._reason = ""
        if not self._ever_started:
            self._wall_start = time.perf_counter()
            self._cpu_start = time.process_time()
            self._ever_started = True
        self.get_logger().info(f"observer ready for session {self._session}: running")
        if self._mode == "lockstep":
            self._publish_measurement()
            self._publish_clock()
            self._publish_state()
            self._publish_mirrors(force=True)
            if self._resend_timer is None:
                self._resend_timer = self.create_timer(
                    min(0.05, self._command_timeout / 2), self._check_resend,
                    clock=self._steady)
        else:
            stepper = self._stepper
            assert stepper is not None
            if stepper.started:  # re-armed: the braked arm runs on from where it is
                self._sim.release_brake()
            else:
                # the timer first, so that its ticks fall just after the grid instants
                if self._step_timer is None:
                    self._step_timer = self.create_timer(
                        self._step_ns * 1e-9, self._on_step_timer, clock=self._steady)
                else:
                    self._step_timer.reset()
                self._base_ns = stepper.start(time.time_ns())
            self._watchdog.arm(self._sim.t, self._watchdog_timeout(), FIRST_COMMAND_GRACE)
            self._read_until = self._sim.t
            self._publish_measurement()
            self._publish_state()
            self._publish_mirrors(force=True)

    def _watchdog_timeout(self) -> float:
        if self._config.command_watchdog_timeout > 0.0:
            return self._config.command_watchdog_timeout
        ready = self._ready
        period = ready.sample_period if ready is not None else 0.0
        if not (math.isfinite(period) and period > 0.0):
            period = FALLBACK_SAMPLE_PERIOD
        return default_watchdog_timeout(self._config.actuation_delay, period)

    # -- commands
    @_quiet_at_shutdown
    def _on_command(self, msg: JointCommand) -> None:
        received = time.time_ns()
        if msg.session != self._session:
            self._counts["foreign_commands"] += 1
            self._drop(msg, "foreign session", received)
            return
        if self._status != PlantState.STATUS_RUNNING:
            self._counts["stale_commands"] += 1
            self._drop(msg, "plant not running", received, count=False)
            return
        if self._mode == "lockstep":
            self._command_lockstep(msg, received)
        else:
            self._command_realtime(msg, received)

    def _command_lockstep(self, msg: JointCommand, received: int) -> None:
        if msg.measurement_sequence != self._awaiting:
            self._counts["stale_commands"] += 1
            self._drop(msg, "not the awaited measurement", received, count=False)
            return
        if self._measurements.plant_ns(msg.measurement_sequence,
                                       time_ns(msg.measurement_stamp)) is None:
            self._drop(msg, "not a measurement of this plant", received)
            return
        self._awaiting = None
        sim = self._sim
        reason = self._malformed(msg)
        dt = msg.sample_period
        if reason is None and not (math.isfinite(dt) and dt > 0.0):
            reason = "sample period"
        if reason is None:
            screened = self._limits.screen((msg.theta_acceleration, msg.phi_acceleration),
                                           sim.t, sim.t)
            sim.submit(screened.u, sim.t, arrival_time=sim.t, sequence=msg.sequence,
                       tag=(msg, self._arrival_stamp(received), screened.clamped))
            self._last_dt = dt
        elif self._last_dt <= 0.0:  # nothing valid to hold yet: ask again
            self._drop(msg, reason, received)
            self._awaiting = self._measurement_seq - 1
            return
        else:
            self._drop(msg, reason, received)  # zero-order hold of the last valid command
            dt = self._last_dt
        self._publish_records()
        running = sim.advance(dt)
        self._samples += 1
        if not running:
            self._diverged()
            return
        self._tip = sim.tip_position()
        # the measurement first: the observer works on it while this node publishes the rest
        if self._stop_time > 0.0 and sim.t >= self._stop_time - 0.5 * dt:
            self._publish_clock()
            self._finish()
            return
        self._publish_measurement()
        self._publish_clock()
        self._publish_state()
        self._publish_mirrors()

    @_quiet_at_shutdown
    def _check_resend(self) -> None:
        if self._awaiting is None or self._status != PlantState.STATUS_RUNNING:
            return
        if time.monotonic() - self._sent_at > self._command_timeout:
            self._tip_pub.publish(self._tip_msg)
            self._sent_at = time.monotonic()
            self._counts["resent_measurements"] += 1

    def _command_realtime(self, msg: JointCommand, received: int) -> None:
        reason = self._malformed(msg)
        if reason is not None:
            self._drop(msg, reason, received)
            return
        measured_ns = time_ns(msg.measurement_stamp)
        sample_ns = self._measurements.plant_ns(msg.measurement_sequence, measured_ns)
        if sample_ns is None:
            self._drop(msg, "not a measurement of this plant", received)
            return
        self._catch_up(received)  # the held command acts up to the arrival
        if self._status != PlantState.STATUS_RUNNING:  # it stopped or faulted meanwhile
            self._counts["stale_commands"] += 1
            self._drop(msg, "plant not running", received, count=False)
            return
        stepper = self._stepper
        assert stepper is not None
        latency = self._command_latency
        latency[self._command_count % len(latency)] = received - measured_ns
        self._command_count += 1
        sim = self._sim
        sample_time = sample_ns * 1e-9
        arrival = stepper.plant_ns(received) * 1e-9
        due = sim.actuation.due(sample_time, arrival, msg.sequence)
        screened = self._limits.screen((msg.theta_acceleration, msg.phi_acceleration), due,
                                       arrival)
        if screened.refused is None and due < arrival - self._watchdog.timeout:
            screened = type(screened)(screened.u, refused=f"stale: due {arrival - due:.4g} s ago")
        if screened.refused is not None:
            self._drop(msg, screened.refused, received)
            return
        self._watchdog.feed(arrival)
        if self._config.command_watchdog_timeout <= 0.0:  # follows the sample period in force
            period = msg.sample_period
            if math.isfinite(period) and period > 0.0:
                self._watchdog.timeout = default_watchdog_timeout(self._config.actuation_delay,
                                                                  period)
        sim.submit(screened.u, sample_time, arrival_time=arrival, sequence=msg.sequence,
                   tag=(msg, received, screened.clamped))
        self._publish_records()

    def _malformed(self, msg: JointCommand) -> str | None:
        if not (math.isfinite(msg.theta_acceleration) and math.isfinite(msg.phi_acceleration)):
            return "non-finite acceleration"
        if not (math.isfinite(msg.slide)
                and abs(msg.slide - self._slide) <= self._config.slide_tolerance_m):
            return "wrong slide"
        return None

    def _drop(self, msg: JointCommand, reason: str, received: int, count: bool = True) -> None:
        """Report a command that is not applied (``count``: as a dropped, malformed one)."""
        if count:
            self._counts["dropped_commands"] += 1
            first = reason not in self._drop_reasons
            self._drop_reasons[reason] = self._drop_reasons.get(reason, 0) + 1
            if first:
                self.get_logger().warning(
                    f"dropped a command ({reason}); counting further ones")
        self._publish_event(msg, self._stamp(), self._arrival_stamp(received), self._sim.u,
                            ActuationEvent.OUTCOME_DROPPED, reason)

    # -- realtime stepping
    @_quiet_at_shutdown
    def _on_step_timer(self) -> None:
        if self._stepper is not None and self._stepper.started and not self._finished:
            self._catch_up(time.time_ns())

    def _catch_up(self, now_ns: int) -> None:
        """Integrate the grid steps due at ``now_ns``, publishing what falls due."""
        stepper = self._stepper
        assert stepper is not None
        if self._status == PlantState.STATUS_RUNNING and self._watchdog.expired(self._read_until):
            self._enter_fault(f"watchdog: no valid command for "
                              f"{self._watchdog.silence(self._read_until):.4g} s (timeout "
                              f"{self._watchdog.timeout:g} s)")
        self._read_until = max(self._read_until, stepper.plant_ns(now_ns) * 1e-9)
        steps = stepper.take(now_ns)
        if steps <= 0:
            return
        sim = self._sim
        grid = self._step_ns
        for _ in range(steps):
            running = sim.advance_to_ns(sim.t_ns + grid)
            self._samples += 1
            self._publish_records()
            if not running:
                if sim.braking is None:
                    self._diverged()
                else:  # braked, yet far out of bounds: nothing more to integrate
                    self._tip = sim.tip_position()
                    self._finished = True
                    self._reason += f"; integration stopped: {sim.stop_reason}"
                    self._cancel_loop()
                    self.get_logger().error(f"t = {sim.t:.4f} s: {sim.stop_reason}; "
                                            f"integration stopped")
                    self._publish_state()
                return
            active = self._status == PlantState.STATUS_RUNNING
            k = sim.t_ns // grid
            if k % self._measurement_every == 0 or k % self._state_every == 0:
                self._tip = sim.tip_position()
            if active and k % self._measurement_every == 0:
                self._publish_measurement()
            if k % self._state_every == 0:
                self._publish_state()
                self._publish_mirrors()
            if self._stop_time > 0.0 and sim.t >= self._stop_time - 0.5e-9 * grid:
                self._finish()
                return

    # -- outcomes
    def _diverged(self) -> None:
        sim = self._sim
        self._tip = sim.tip_position()
        self._status = PlantState.STATUS_DIVERGED
        self._wall_end = time.perf_counter()
        self._divergence = {**(sim.divergence or {}), "sample": self._samples}
        self._reason = f"diverged: {self._divergence.get('reason')}"
        if self._stepper is None:  # lockstep: stop there, as the offline loop does
            self._cancel_loop()
            self.get_logger().error(f"DIVERGED at t = {sim.t:.4f} s: "
                                    f"{self._divergence.get('reason')}; integration stopped")
            self._publish_state()  # the last finite state
            return
        self.get_logger().error(f"DIVERGED at t = {sim.t:.4f} s: "
                                f"{self._divergence.get('reason')}; braking")
        self._publish_state()  # the last state before the brake
        self._enter_fault(self._reason)

    def _enter_fault(self, reason: str) -> None:
        """The safe action (realtime): brake to rest, status FAULT with ``reason``, wait for
        ``~/rearm``."""
        sim = self._sim
        sim.brake(self._config.brake_deceleration, reason)
        self._publish_records()
        self._watchdog.disarm()
        self._status = PlantState.STATUS_FAULT
        self._reason = reason
        self._awaiting = None
        self._fault = {"time_s": sim.t, "reason": reason}
        self._counts["faults"] += 1
        if self._wall_end == 0.0:
            self._wall_end = time.perf_counter()
        self.get_logger().error(
            f"FAULT at t = {sim.t:.4f} s: {reason}; braking both joints to rest (at most "
            f"{self._config.brake_deceleration:g} rad/s^2); ~/rearm to resume")
        self._publish_state()

    def _on_rearm(self, request: Trigger.Request, response: Trigger.Response):
        sim = self._sim
        response.success = False
        if self._status != PlantState.STATUS_FAULT:
            response.message = (f"not re-armed: the plant is "
                                f"{STATUS_NAMES.get(self._status, self._status)}, not in FAULT")
        elif self._divergence is not None:
            response.message = "not re-armed: the arm diverged; ~/reset starts again"
        elif self._finished:
            response.message = "not re-armed: the stop time has passed"
        elif not sim.at_rest:
            response.message = (f"not re-armed: still braking (joint rates "
                                f"{sim.z[2]:.3g}, {sim.z[3]:.3g} rad/s)")
        else:
            previous = self._session
            self._session = new_session()
            self._ready = None
            self._started = False
            self._status = PlantState.STATUS_WAITING
            self._reason = f"waiting for an observer ready for session {self._session}"
            self._counts["rearms"] += 1
            self._start_timer.reset()
            self._publish_state()
            response.success = True
            response.message = (f"re-armed at t = {sim.t:.6g} s: session {previous} -> "
                                f"{self._session}, waiting for its observer")
            self.get_logger().info(response.message)
        return response

    def _finish(self) -> None:
        self._finished = True
        if self._status != PlantState.STATUS_FAULT:  # a fault stays reported to the end
            self._status = PlantState.STATUS_HOLD
            self._reason = f"stop time {self._stop_time:g} s reached"
        if self._wall_end == 0.0:
            self._wall_end = time.perf_counter()
        self._cancel_loop()
        self._publish_state()
        self._publish_mirrors(force=True)
        self.get_logger().info(f"stop time reached at t = {self._sim.t:.6g} s: holding")

    def _cancel_loop(self) -> None:
        self._awaiting = None
        if self._step_timer is not None:
            self._step_timer.cancel()
        self._sync_stepper_counts()

    def _sync_stepper_counts(self) -> None:
        if self._stepper is not None:
            self._counts.update(self._stepper.counts)

    # -- publishing
    def _stamp(self) -> int:
        """Plant-clock stamp (ns) of the current plant instant."""
        if self._stepper is not None:  # realtime: exact integers on the integration grid
            if not self._started:
                return self._base_ns
            return self._stepper.stamp_ns(self._sim.t_ns // self._step_ns)
        return self._base_ns + int(round(self._sim.t * 1e9))

    def _arrival_stamp(self, received: int) -> int:
        """Plant-clock stamp (ns) of an arrival at wall time ``received`` (lockstep: now)."""
        return received if self._stepper is not None else self._stamp()

    def _publish_measurement(self) -> None:
        msg = self._tip_msg
        tip = self._tip
        stamp = self._stamp()
        time_msg(stamp, msg.header.stamp)
        if self._step_ns:  # realtime: how late after its instant the measurement goes out
            lateness = self._lateness
            lateness[self._measurement_seq % len(lateness)] = time.time_ns() - stamp
        seq = self._measurement_seq
        msg.sequence = seq
        p = msg.tip_position
        p.x, p.y, p.z = float(tip[0]), float(tip[1]), float(tip[2])
        self._measurements.add(seq, stamp, self._sim.t_ns)
        self._awaiting = seq if self._mode == "lockstep" else None
        self._measurement_seq += 1
        self._sent_at = time.monotonic()
        self._counts["measurements"] += 1
        self._tip_pub.publish(msg)

    def _publish_clock(self) -> None:
        assert self._clock_pub is not None
        time_msg(self._stamp(), self._clock_msg.clock)
        self._clock_pub.publish(self._clock_msg)

    def _publish_records(self) -> None:
        """One ActuationEvent per command the simulator applied or dropped since the last call."""
        sim = self._sim
        for record in sim.pop_records():
            self._count_record(record)
            msg, received, clamped = (record.tag if isinstance(record.tag, tuple)
                                      else (None, 0, False))
            stamp = self._record_stamp(record)
            outcome = OUTCOMES.get(record.outcome or "", ActuationEvent.OUTCOME_DROPPED)
            reason = record.reason
            if clamped and outcome != ActuationEvent.OUTCOME_DROPPED:
                self._counts["clamped_commands"] += 1
                late = " (late)" if outcome == ActuationEvent.OUTCOME_LATE else ""
                outcome = ActuationEvent.OUTCOME_CLAMPED
                reason = (f"clamped to +-{self._config.joint_acceleration_limit:g} "
                          f"rad/s^2{late}")
            self._publish_event(msg, stamp, received, record.u, outcome, reason)

    def _count_record(self, record: ActuationRecord) -> None:
        if record.outcome in (APPLIED, LATE):
            self._counts["commands"] += 1
            if record.outcome == LATE:
                self._counts["late_commands"] += 1
        else:
            self._counts["superseded_commands"] += 1

    def _record_stamp(self, record: ActuationRecord) -> int:
        t_ns = int(round((record.time or 0.0) * 1e9))
        if self._stepper is not None:
            return self._stepper.epoch_ns + t_ns
        return self._base_ns + t_ns

    def _publish_event(self, msg: JointCommand | None, stamp: int, received: int, u,
                       outcome: int, reason: str) -> None:
        event = ActuationEvent()
        event.header.frame_id = FRAME_ID
        time_msg(stamp, event.header.stamp)
        event.session = self._session
        if msg is not None:
            event.command_sequence = msg.sequence
            event.measurement_sequence = msg.measurement_sequence
            event.measurement_stamp = msg.measurement_stamp
        time_msg(received, event.received)
        event.theta_acceleration, event.phi_acceleration = float(u[0]), float(u[1])
        event.outcome = outcome
        event.reason = reason
        self._actuation_pub.publish(event)

    def _publish_state(self) -> None:
        sim = self._sim
        z, n, msg = sim.z, self._n, self._state_msg
        time_msg(self._stamp(), msg.header.stamp)
        msg.sequence = self._state_seq
        self._state_seq += 1
        msg.session = self._session
        msg.time = float(sim.t)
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
        torque = self._dynamics.joint_torques(z, sim.u)
        msg.torque_theta, msg.torque_phi = float(torque[0]), float(torque[1])
        p = msg.tip_position
        p.x, p.y, p.z = x, y, zz
        record = sim.command
        if record is not None and isinstance(record.tag, tuple):
            command, received, _ = record.tag
            msg.command_sequence = command.sequence
            msg.command_stamp = command.header.stamp
            time_msg(received, msg.command_received)
        else:
            msg.command_sequence = 0
            msg.command_stamp = Time()
            msg.command_received = Time()
        msg.status = self._status
        msg.reason = self._reason
        self._state_pub.publish(msg)

    @_quiet_at_shutdown
    def _publish_status(self) -> None:
        """While not running (waiting, holding, diverged): the state at a low rate."""
        if self._status != PlantState.STATUS_RUNNING:
            self._publish_state()

    def _publish_mirrors(self, force: bool = False) -> None:
        """The standard-type mirrors, at ``mirror_rate_hz`` of plant time, to whoever listens."""
        t = self._sim.t
        if self._mirror_rate <= 0.0 or (not force and t < self._next_mirror_t):
            return
        self._next_mirror_t = t + 1.0 / self._mirror_rate
        z = self._sim.z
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
        """Back to the initial state at t = 0 of a new session, waiting for its observer."""
        if self._stepper is not None:
            self._stepper.stop()
            if self._step_timer is not None:
                self._step_timer.cancel()
        else:  # lockstep: the plant clock runs on from here (/clock never goes back)
            self._base_ns = self._stamp()
        previous = self._session
        self._session = new_session()
        self._fault = None
        self._watchdog.disarm()
        self._sim.reset(self._z0)
        self._tip = self._dynamics.tip_position(self._z0)
        self._divergence = None
        self._ready = None
        self._awaiting = None
        self._last_dt = 0.0
        self._started = False
        self._finished = False
        self._next_mirror_t = 0.0
        self._measurements.clear()
        self._status = PlantState.STATUS_WAITING
        self._reason = f"waiting for an observer ready for session {self._session}"
        self._counts["resets"] += 1
        self._start_timer.reset()
        self._publish_state()
        response.success = True
        response.message = (f"plant reset to the initial state: session {previous} -> "
                            f"{self._session}, waiting for its observer")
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
        self._sync_stepper_counts()
        end = self._wall_end or time.perf_counter()
        wall = end - self._wall_start if self._ever_started else 0.0
        z = self._sim.z
        usage = resource.getrusage(resource.RUSAGE_SELF)
        status = STATUS_NAMES.get(self._status, str(self._status))
        if self._divergence is not None:
            status = "diverged"  # braked afterwards (realtime), but the run diverged
        return {
            "node": "plant",
            "cpu_time_s": usage.ru_utime + usage.ru_stime,
            "loop_cpu_time_s": (time.process_time() - self._cpu_start
                                if self._ever_started else 0.0),
            "case": self._case.name,
            "timing_mode": self._mode,
            "status": status,
            "fault": self._fault,
            "started": self._ever_started,
            "finished": self._finished,
            "session": self._session,
            "plant_time_s": self._sim.t,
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
