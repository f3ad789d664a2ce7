"""The ``plant`` node: the simulated 12-element arm behind DDS (``ros2 run flexarm_plant plant``).

A thin shell: the parameters come from :data:`.parameters.PLANT_SCHEMA`; the run-state machine
(handshake, command screening, watchdog, fault and re-arm, lockstep and realtime stepping over a
:class:`~.simulator.PlantSimulator`) is a :class:`~.supervisor.PlantSupervisor`. The node
declares the parameters, creates the publishers, subscriptions, timers and services, and turns
messages into the supervisor's plain values and its records back into messages. It knows the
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
    status WAITING, publishing its state (with ``reason`` = what it waits for) and the mirrors
    every 0.1 s (also while holding or in FAULT).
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
    through ``~/rearm`` and then a ready observer of the new session. A second signal: the
    ``tip_measurement`` publication offers a DDS deadline of 3 measurement periods; each miss
    while running is counted (``missed_measurement_deadlines``), the first one logged.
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
import sys
import time
from typing import Any

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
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

from .case import arm_case_from_parameters
from .parameters import LIVE_PARAMETERS, PLANT_SCHEMA, PlantConfig, arm_parameters
from .plant_io import (
    CLAMPED,
    ActuationReport,
    Command,
    Links,
    Measurement,
    Ready,
    StateReport,
)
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
    with_deadline,
)
from .schema import ParameterError
from .simulator import APPLIED, LATE
from .supervisor import PlantSupervisor

STEADY = ClockType.STEADY_TIME
OUTCOMES = {APPLIED: ActuationEvent.OUTCOME_APPLIED, LATE: ActuationEvent.OUTCOME_LATE,
            CLAMPED: ActuationEvent.OUTCOME_CLAMPED}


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


def _stamp(msg: Time) -> tuple[int, int]:
    return (msg.sec, msg.nanosec)


class PlantNode(Node):
    """The simulated arm; see the module docstring."""

    def __init__(self, **kwargs: Any):
        super().__init__("plant", **kwargs)
        self._steady = Clock(clock_type=STEADY)
        values = declare_schema(self, PLANT_SCHEMA)
        config = PlantConfig.from_parameters(values)
        self.realtime_priority = config.realtime_priority
        self._mirror_rate = config.mirror_rate_hz
        self._next_mirror_t = 0.0
        self._state_seq = 0
        self.add_on_set_parameters_callback(self._on_set_parameters)
        mode = config.timing_mode
        # calls neither its port nor its links before the first input
        self.core = core = PlantSupervisor(
            arm_case_from_parameters(arm_parameters(values)), config, self, self._links)

        qos, events = control_qos(mode), None
        if core.measurement_deadline is not None:  # a second signal of a stalled loop
            qos = with_deadline(qos, core.measurement_deadline)
            events = PublisherEventCallbacks(deadline=self._on_deadline_missed)
        self._tip_pub = self.create_publisher(TipMeasurement, "tip_measurement", qos,
                                              event_callbacks=events)
        self._state_pub = self.create_publisher(PlantState, "plant_state", STATE_QOS)
        self._actuation_pub = self.create_publisher(ActuationEvent, "actuation", STATE_QOS)
        self._joint_pub = self.create_publisher(JointState, "joint_states", MIRROR_QOS)
        self._point_pub = self.create_publisher(PointStamped, "tip_point", MIRROR_QOS)
        self._marker_pub = self.create_publisher(MarkerArray, "arm_markers", MIRROR_QOS)
        self._clock_pub = (self.create_publisher(ClockMsg, "clock", CLOCK_QOS)
                           if mode == "lockstep" else None)
        self._command_sub = self.create_subscription(
            JointCommand, "joint_command", self._on_command,
            control_qos(mode, subscription=True))
        self._ready_sub = self.create_subscription(
            ObserverReady, "observer_ready", self._on_ready, READY_QOS)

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

        self._start_timer: Timer | None = None
        self._resend_timer: Timer | None = None
        self._step_timer: Timer | None = None
        self._case = core.case
        self._markers = self._make_markers()
        self.create_service(Reset, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/start", self._on_start)
        self.create_service(Trigger, "~/rearm", self._on_rearm)
        self._start_timer = self.create_timer(0.02, self._poll_start, clock=self._steady)
        self._status_timer = self.create_timer(0.1, self._publish_status, clock=self._steady)
        self.get_logger().info(
            f"plant ready: case {self._case.name}, {mode}, n = {core.n}, "
            f"slide d = {core.slide:.6g} m, step <= {core.max_step * 1e3:g} ms, "
            f"session {core.session}")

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
                self._next_mirror_t = self.core.sim.t
            elif name == "stop_time":
                self.core.stop_time = value
            elif name == "command_timeout":
                self.core.command_timeout = value
        return SetParametersResult(successful=True)

    # -- inputs: messages, timers and services -> the supervisor
    def _links(self) -> Links:
        return Links(self._tip_pub.get_subscription_count(),
                     self._command_sub.get_publisher_count(),
                     self._state_pub.get_subscription_count())

    @_quiet_at_shutdown
    def _on_ready(self, msg: ObserverReady) -> None:
        self.core.ready(Ready(msg.session, msg.ready, msg.plant_state_sequence, msg.plant_time,
                              msg.sample_period, msg.loop_variant))

    @_quiet_at_shutdown
    def _on_command(self, msg: JointCommand) -> None:
        received = time.time_ns()
        self.core.command(Command(msg.session, msg.sequence, msg.measurement_sequence,
                                  _stamp(msg.measurement_stamp), msg.theta_acceleration,
                                  msg.phi_acceleration, msg.slide, msg.sample_period,
                                  _stamp(msg.header.stamp)), received)

    @_quiet_at_shutdown
    def _on_deadline_missed(self, info) -> None:
        self.core.measurement_deadline_missed(info.total_count_change)

    @_quiet_at_shutdown
    def _poll_start(self) -> None:
        self.core.poll_start()

    @_quiet_at_shutdown
    def _publish_status(self) -> None:
        self.core.publish_status()

    @_quiet_at_shutdown
    def _on_step_timer(self) -> None:
        self.core.step(time.time_ns())

    @_quiet_at_shutdown
    def _check_resend(self) -> None:
        self.core.resend()

    def _on_start(self, request: Trigger.Request, response: Trigger.Response):
        response.success, response.message = self.core.request_start()
        return response

    def _on_rearm(self, request: Trigger.Request, response: Trigger.Response):
        response.success, response.message = self.core.rearm()
        return response

    def _on_reset(self, request: Reset.Request, response: Reset.Response) -> Reset.Response:
        """Back to the initial state at t = 0 of a new session, waiting for its observer."""
        self._next_mirror_t = 0.0
        response.message = self.core.reset()
        response.success = True
        return response

    # -- outputs: the supervisor's PlantPort -> messages and timers
    def schedule(self, timer: str, on: bool) -> None:
        if timer == "start":
            if self._start_timer is not None:
                (self._start_timer.reset if on else self._start_timer.cancel)()
        elif timer == "steps":
            if on and self._step_timer is None:
                self._step_timer = self.create_timer(
                    self.core.step_ns * 1e-9, self._on_step_timer, clock=self._steady)
            elif self._step_timer is not None:
                (self._step_timer.reset if on else self._step_timer.cancel)()
        elif timer == "resend" and on and self._resend_timer is None:
            self._resend_timer = self.create_timer(
                min(0.05, self.core.command_timeout / 2), self._check_resend, clock=self._steady)

    def log(self, level: str, text: str) -> None:
        logger = self.get_logger()  # one call site per severity, as rclpy requires
        if level == "error":
            logger.error(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.info(text)

    def measurement(self, m: Measurement) -> None:
        msg = self._tip_msg
        time_msg(m.stamp_ns, msg.header.stamp)
        msg.sequence = m.sequence
        p = msg.tip_position
        p.x, p.y, p.z = float(m.tip[0]), float(m.tip[1]), float(m.tip[2])
        self._tip_pub.publish(msg)

    def clock(self, stamp_ns: int) -> None:
        assert self._clock_pub is not None
        time_msg(stamp_ns, self._clock_msg.clock)
        self._clock_pub.publish(self._clock_msg)

    def event(self, e: ActuationReport) -> None:
        event = ActuationEvent()
        event.header.frame_id = FRAME_ID
        time_msg(e.stamp_ns, event.header.stamp)
        event.session = e.session
        if e.command is not None:
            event.command_sequence = e.command.sequence
            event.measurement_sequence = e.command.measurement_sequence
            event.measurement_stamp.sec, event.measurement_stamp.nanosec = \
                e.command.measurement_stamp
        time_msg(e.received_ns, event.received)
        event.theta_acceleration, event.phi_acceleration = float(e.u[0]), float(e.u[1])
        event.outcome = OUTCOMES.get(e.outcome, ActuationEvent.OUTCOME_DROPPED)
        event.reason = e.reason
        self._actuation_pub.publish(event)

    def state(self, s: StateReport) -> None:
        core = self.core
        z, n, msg = s.z, core.n, self._state_msg
        time_msg(s.stamp_ns, msg.header.stamp)
        msg.sequence = self._state_seq
        self._state_seq += 1
        msg.session = s.session
        msg.time = s.time
        msg.theta, msg.phi, msg.theta_dot, msg.phi_dot = (float(z[0]), float(z[1]),
                                                           float(z[2]), float(z[3]))
        msg.slide = core.slide
        msg.u_y = doubles(z[4:4 + n])
        msg.u_z = doubles(z[4 + n:4 + 2 * n])
        msg.u_y_dot = doubles(z[4 + 2 * n:4 + 3 * n])
        msg.u_z_dot = doubles(z[4 + 3 * n:4 + 4 * n])
        x, y, zz = float(s.tip[0]), float(s.tip[1]), float(s.tip[2])
        msg.theta_tip = math.atan2(y, x)
        msg.phi_tip = math.acos(max(-1.0, min(1.0, zz / math.sqrt(x * x + y * y + zz * zz))))
        torque = core.dynamics.joint_torques(z, s.u)
        msg.torque_theta, msg.torque_phi = float(torque[0]), float(torque[1])
        p = msg.tip_position
        p.x, p.y, p.z = x, y, zz
        if s.command is not None:
            msg.command_sequence = s.command.sequence
            msg.command_stamp.sec, msg.command_stamp.nanosec = s.command.stamp
            time_msg(s.command_received_ns, msg.command_received)
        else:
            msg.command_sequence = 0
            msg.command_stamp = Time()
            msg.command_received = Time()
        msg.status = int(s.status)
        msg.reason = s.reason
        self._state_pub.publish(msg)

    def mirrors(self, force: bool) -> None:
        """The standard-type mirrors, at ``mirror_rate_hz`` of plant time, to whoever listens."""
        core = self.core
        t = core.sim.t
        if self._mirror_rate <= 0.0 or (not force and t < self._next_mirror_t):
            return
        self._next_mirror_t = t + 1.0 / self._mirror_rate
        z = core.sim.z
        stamp = time_msg(core.stamp())
        if self._joint_pub.get_subscription_count():
            joint = self._joint_msg
            joint.header.stamp = stamp
            joint.position = [float(z[0]), float(z[1]), core.slide]
            joint.velocity = [float(z[2]), float(z[3]), 0.0]
            joint.effort = [self._state_msg.torque_theta, self._state_msg.torque_phi, 0.0]
            self._joint_pub.publish(joint)
        if self._point_pub.get_subscription_count():
            tip = core.tip
            point = self._point_msg
            point.header.stamp = stamp
            point.point.x, point.point.y, point.point.z = (float(tip[0]), float(tip[1]),
                                                           float(tip[2]))
            self._point_pub.publish(point)
        if self._marker_pub.get_subscription_count():
            arm = self._markers.markers[0]
            arm.header.stamp = stamp
            arm.points = [Point(x=float(a), y=float(b), z=float(c))
                          for a, b, c in core.dynamics.node_positions_fixed(z)]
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
            float(v) for v in self._case.target.cartesian)
        target.pose.orientation.w = 1.0
        target.scale.x = target.scale.y = target.scale.z = max(0.05, 0.02 * self.core.length)
        target.color.r, target.color.g, target.color.b, target.color.a = 0.1, 0.8, 0.2, 0.8
        return MarkerArray(markers=[arm, target])

    # -- report
    def report(self) -> dict:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        return {"node": "plant", "cpu_time_s": usage.ru_utime + usage.ru_stime,
                **self.core.report()}


def main(args: list[str] | None = None) -> int:
    return run_node(PlantNode, "plant", args)


if __name__ == "__main__":
    sys.exit(main())
