"""The plant's run-state machine: handshake, command screening, watchdog, fault and re-arm. No ROS.

:class:`PlantSupervisor` is everything the ``plant`` node does between a message arriving and a
message going out. It holds the :class:`~.simulator.PlantSimulator`, the realtime
:class:`~.realtime.RealtimeStepper` (or the lockstep stepping), the session and start
handshake, the command screening (:mod:`.safety`) and the fault/brake/re-arm logic. Its inputs
are plain values: :meth:`~PlantSupervisor.ready` (an observer's :class:`Ready`),
:meth:`~PlantSupervisor.command` (a :class:`Command` and its arrival instant),
:meth:`~PlantSupervisor.step` (a realtime wake-up at wall time ``now_ns``),
:meth:`~PlantSupervisor.poll_start`, :meth:`~PlantSupervisor.request_start`,
:meth:`~PlantSupervisor.resend`, :meth:`~PlantSupervisor.reset`,
:meth:`~PlantSupervisor.rearm`. Its outputs go, as they happen, to a :class:`PlantPort`
(the node, or a test's recorder): :class:`Measurement`, :class:`StateReport` and
:class:`ActuationReport` records (:mod:`.plant_io`), ``/clock`` stamps, log lines and the
timers to run.

Run states (:class:`Status`, the values of ``PlantState.STATUS_*``)
    WAITING (t = 0, or at rest after a re-arm) until an observer is ready for this session, the
    links are matched (:class:`Links`), and ``~/start`` was requested if ``start_on_request``;
    then RUNNING. Realtime: no valid command within the watchdog timeout, an observer that
    withdraws, or a divergence -> FAULT (braked to rest); :meth:`~PlantSupervisor.rearm` at
    rest -> WAITING with a new session. Lockstep: a divergence -> DIVERGED (stopped).
    ``stop_time`` reached -> HOLD. :meth:`~PlantSupervisor.reset`: back to t = 0, WAITING, a
    new session.
Commands
    Every command yields exactly one :class:`ActuationReport` (applied, late, clamped or
    dropped with the reason): another session's ("foreign session"), one arriving while not
    running, one answering no measurement this plant published, a malformed one (non-finite
    accelerations, wrong slide, in lockstep a sample period outside
    ``[MIN_SAMPLE_PERIOD, MAX_SAMPLE_PERIOD]``), one due outside
    ``[now - watchdog timeout, now + actuation_delay + command_due_margin]`` (realtime).
    Accelerations beyond ``joint_acceleration_limit`` are clamped.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Callable

import numpy as np

from .actuation import FixedDelay, OnArrival, ZeroOrderHold
from .case import ArmCase
from .dynamics import ArmDynamics
from .integrator import accuracy_step
from .parameters import PlantConfig
from .plant_io import (
    CLAMPED,
    DROPPED,
    STATUS_NAMES,
    ActuationReport,
    Command,
    Links,
    Measurement,
    PlantPort,
    Ready,
    StateReport,
    Status,
)
from .realtime import RealtimeStepper
from .safety import (
    CommandWatchdog,
    InputLimits,
    PublishedMeasurements,
    Screened,
    default_watchdog_timeout,
)
from .simulator import APPLIED, LATE, ActuationRecord, DivergenceRule, PlantSimulator

#: The sample period assumed by the default watchdog timeout when the observer gives none (s).
FALLBACK_SAMPLE_PERIOD = 0.01
#: The first command after a start may take this long (s; at least the watchdog timeout):
#: the observer's first sample includes its first-call costs.
FIRST_COMMAND_GRACE = 0.5
#: The plausible sample periods (s; the observer's own bounds lie inside). A lockstep command
#: asking for an advance outside is dropped ("sample period") and the last valid one held, so
#: that no command makes the plant integrate for hours or below its clock's resolution; in
#: realtime a period outside does not change the watchdog timeout.
MIN_SAMPLE_PERIOD, MAX_SAMPLE_PERIOD = 1e-6, 1.0


def plausible_period(period: float) -> bool:
    """A sample period (s) in ``[MIN_SAMPLE_PERIOD, MAX_SAMPLE_PERIOD]``."""
    return math.isfinite(period) and MIN_SAMPLE_PERIOD <= period <= MAX_SAMPLE_PERIOD


#: The realtime measurement publication's DDS deadline, in measurement periods: a second
#: signal (counted) of a stalled plant loop beside the command watchdog.
DEADLINE_PERIODS = 3
#: Published measurements remembered (sequence -> stamp, plant time) to place commands.
MEASUREMENT_MEMORY = 4096


def new_session() -> int:
    """A random non-zero uint64 session token."""
    return secrets.randbits(64) or 1


class PlantSupervisor:
    """The plant's run-state machine; see the module docstring.

    Parameters
    ----------
    case : ArmCase
        The arm, its target and initial state.
    config : PlantConfig
        Timing and safety configuration (SI).
    port : PlantPort
        Receives the outputs.
    links : callable
        Returns the current :class:`Links` (the node asks its publishers and subscriptions).
    wall_ns, monotonic, perf, cpu : callable
        Clocks: wall time (int ns; realtime stepping and arrivals), monotonic (s; lockstep
        re-sends), run wall time (s) and process CPU time (s) for the report. Tests inject fakes.
    sessions : callable
        Draws a new session token.
    """

    def __init__(self, case: ArmCase, config: PlantConfig, port: PlantPort,
                 links: Callable[[], Links], *, wall_ns: Callable[[], int] = time.time_ns,
                 monotonic: Callable[[], float] = time.monotonic,
                 perf: Callable[[], float] = time.perf_counter,
                 cpu: Callable[[], float] = time.process_time,
                 sessions: Callable[[], int] = new_session):
        self.case, self.config, self.port, self.links = case, config, port, links
        self._wall_ns, self._monotonic, self._perf, self._cpu = wall_ns, monotonic, perf, cpu
        self._sessions = sessions
        self.mode = config.timing_mode
        self.stop_time = config.stop_time
        self.command_timeout = config.command_timeout

        self.model = case.model()
        equilibrium = case.equilibrium()
        self.slide = float(equilibrium.slide)
        self.dynamics = ArmDynamics(self.model, self.slide)
        self.n = self.dynamics.n
        self.length = float(self.model.length)
        rule = DivergenceRule(self.length, (float(equilibrium.theta), float(equilibrium.phi)),
                              config.divergence_fraction, config.joint_error_limit,
                              config.joint_limit)
        auto_step = accuracy_step(self.model)
        self.z0 = case.initial_state(self.dynamics)
        self.stepper: RealtimeStepper | None
        if self.mode == "lockstep":
            max_step = config.integration_step or auto_step
            self.sim = PlantSimulator(self.dynamics, self.z0, max_step, ZeroOrderHold(), rule,
                                      keep_records=True)
            self.stepper = None
            self.step_ns = 0
        else:
            period = 1.0 / config.measurement_rate_hz
            step = config.integration_step or min(auto_step, period)
            self.step_ns = max(1, int(round(step * 1e9)))
            max_step = self.step_ns * 1e-9
            actuation = (FixedDelay(config.actuation_delay) if config.actuation_delay > 0.0
                         else OnArrival())
            self.sim = PlantSimulator(self.dynamics, self.z0, max_step, actuation, rule,
                                      grid_step=max_step, keep_records=True)
            self.sim.integrator.scheme(max_step)  # built now, not in the first sample (10-20 ms)
            self.stepper = RealtimeStepper(self.step_ns, wall_ns,
                                           config.max_catch_up_steps or None)
            self._measurement_every = max(1, int(round(period * 1e9 / self.step_ns)))
            self._state_every = max(1, int(round(1e9 / config.state_rate_hz / self.step_ns)))
        self.max_step = max_step
        self.limits = InputLimits(config.joint_acceleration_limit,
                                  config.actuation_delay if self.stepper is not None else 0.0,
                                  config.command_due_margin)
        self.watchdog = CommandWatchdog(config.command_watchdog_timeout or 1.0)
        self.fault: dict | None = None
        self._read_until = 0.0  # realtime: plant time up to which every command was read

        self.session = sessions()
        self.observer: Ready | None = None
        self.tip = self.dynamics.tip_position(self.z0)
        self.samples = 0  # advances (lockstep) / integration steps (realtime), all sessions
        self.status = Status.WAITING
        self.reason = ""
        self._start_requested = False
        self.started = False  # this session runs (or ran)
        self.ever_started = False
        self.finished = False
        self.divergence: dict | None = None
        self._measurement_seq = 0
        self._measurements = PublishedMeasurements(MEASUREMENT_MEMORY)
        self._last_measurement: Measurement | None = None
        self.awaiting: int | None = None  # lockstep: measurement sequence awaiting its command
        self._last_dt = 0.0  # lockstep: sample period of the last valid command
        self._sent_at = 0.0
        self._base_ns = 0  # plant-clock stamp of this session's t = 0
        self._resending = False
        self._lateness = np.zeros(1 << 17)  # realtime: publication lateness (ns), a ring
        self._command_latency = np.zeros(1 << 16)  # realtime: arrival - measurement stamp (ns)
        self._command_count = 0
        self.counts = {"commands": 0, "dropped_commands": 0, "stale_commands": 0,
                       "late_commands": 0, "superseded_commands": 0,
                       "foreign_commands": 0, "resent_measurements": 0, "measurements": 0,
                       "clamped_commands": 0, "faults": 0, "rearms": 0,
                       "resets": 0, "late_steps": 0, "max_catch_up_steps": 0, "overruns": 0,
                       "skipped_steps": 0, "missed_measurement_deadlines": 0}
        self.drop_reasons: dict[str, int] = {}
        self._wall_start = 0.0
        self._wall_end = 0.0
        self._cpu_start = 0.0
        self.reason = self.waiting_for() or ""

    # -- start
    def waiting_for(self) -> str | None:
        """What the start still waits for (besides ``~/start``), or None."""
        if self.observer is None:
            return f"waiting for an observer ready for session {self.session}"
        links = self.links()
        if links.tip_subscribers < 1:
            return "no subscriber of tip_measurement (the observer) yet"
        if links.tip_subscribers < self.config.min_tip_subscribers:
            return (f"tip_measurement has {links.tip_subscribers} of "
                    f"{self.config.min_tip_subscribers} subscribers")
        if links.command_publishers < 1:
            return "no publisher of joint_command (the observer) yet"
        needed = self.config.min_state_subscribers
        if links.state_subscribers < needed:
            return f"plant_state has {links.state_subscribers} of {needed} subscribers"
        return None

    def ready(self, info: Ready) -> None:
        """An ObserverReady arrived (another session's is ignored)."""
        if info.session != self.session:
            return  # an observer of another (older) session
        if info.ready:
            if self.observer is None:
                self.port.log("info",
                              f"observer ready for session {self.session} (plant state "
                              f"{info.plant_state_sequence}, t = {info.plant_time:g} s, dt = "
                              f"{info.sample_period:g} s, {info.loop_variant or 'standard'})")
            self.observer = info
            self.poll_start()
        elif self.observer is not None:
            self.observer = None
            self.port.log("warning", f"the observer withdrew from session {self.session}")
            if self.status == Status.RUNNING and self.stepper is not None:
                self._enter_fault("the observer withdrew (ObserverReady.ready = False)")

    def request_start(self) -> tuple[bool, str]:
        """``~/start``: (success, message)."""
        if self.started:
            return False, "already started"
        waiting = self.waiting_for()
        if waiting is not None:
            return False, f"not started: {waiting}"
        self._start_requested = True
        self.poll_start()
        return True, "started"

    def poll_start(self) -> None:
        """Start if WAITING and every start condition holds (else say what it waits for)."""
        if self.started or self.status != Status.WAITING:
            return
        waiting = self.waiting_for()
        if waiting is None and self.config.start_on_request and not self._start_requested:
            waiting = "waiting for ~/start"
        if waiting is not None:
            self.reason = waiting
            return
        self.started = True
        self.port.schedule("start", False)
        self.status = Status.RUNNING
        self.reason = ""
        if not self.ever_started:
            self._wall_start = self._perf()
            self._cpu_start = self._cpu()
            self.ever_started = True
        self.port.log("info", f"observer ready for session {self.session}: running")
        if self.stepper is None:
            self._publish_measurement()
            self.port.clock(self.stamp())
            self._publish_state()
            self.port.mirrors(True)
            if not self._resending:
                self._resending = True
                self.port.schedule("resend", True)
            return
        stepper = self.stepper
        if stepper.started:  # re-armed: the braked arm runs on from where it is
            self.sim.release_brake()
        else:
            self.port.schedule("steps", True)  # first, so its ticks fall after the grid instants
            self._base_ns = stepper.start(self._wall_ns())
        self.watchdog.arm(self.sim.t, self.watchdog_timeout(), FIRST_COMMAND_GRACE)
        self._read_until = self.sim.t
        self._publish_measurement()
        self._publish_state()
        self.port.mirrors(True)

    def watchdog_timeout(self) -> float:
        """The configured timeout, or the default for the ready observer's sample period."""
        if self.config.command_watchdog_timeout > 0.0:
            return self.config.command_watchdog_timeout
        period = self.observer.sample_period if self.observer is not None else 0.0
        if not plausible_period(period):
            period = FALLBACK_SAMPLE_PERIOD
        return default_watchdog_timeout(self.config.actuation_delay, period)

    # -- commands
    def command(self, cmd: Command, arrival_ns: int) -> None:
        """A command arrived at wall time ``arrival_ns``: screen it, then apply or drop it."""
        if cmd.session != self.session:
            self.counts["foreign_commands"] += 1
            self._drop(cmd, "foreign session", arrival_ns)
            return
        if self.status != Status.RUNNING:
            self.counts["stale_commands"] += 1
            self._drop(cmd, "plant not running", arrival_ns, count=False)
            return
        if self.stepper is None:
            self._command_lockstep(cmd, arrival_ns)
        else:
            self._command_realtime(cmd, arrival_ns)

    def _command_lockstep(self, cmd: Command, received: int) -> None:
        if cmd.measurement_sequence != self.awaiting:
            self.counts["stale_commands"] += 1
            self._drop(cmd, "not the awaited measurement", received, count=False)
            return
        if self._measurements.plant_ns(cmd.measurement_sequence,
                                       cmd.measurement_stamp_ns) is None:
            self._drop(cmd, "not a measurement of this plant", received)
            return
        self.awaiting = None
        sim = self.sim
        reason = self._malformed(cmd)
        dt = cmd.sample_period
        if reason is None and not plausible_period(dt):
            reason = "sample period"
        if reason is None:
            screened = self.limits.screen((cmd.theta_acceleration, cmd.phi_acceleration),
                                          sim.t, sim.t)
            sim.submit(screened.u, sim.t, arrival_time=sim.t, sequence=cmd.sequence,
                       tag=(cmd, self._arrival_stamp(received), screened.clamped))
            self._last_dt = dt
        elif self._last_dt <= 0.0:  # nothing valid to hold yet: ask again
            self._drop(cmd, reason, received)
            self.awaiting = self._measurement_seq - 1
            return
        else:
            self._drop(cmd, reason, received)  # zero-order hold of the last valid command
            dt = self._last_dt
        self._publish_records()
        running = sim.advance(dt)
        self.samples += 1
        if not running:
            self._diverged()
            return
        self.tip = sim.tip_position()
        # the measurement first: the observer works on it while the node publishes the rest
        if self.stop_time > 0.0 and sim.t >= self.stop_time - 0.5 * dt:
            self.port.clock(self.stamp())
            self._finish()
            return
        self._publish_measurement()
        self.port.clock(self.stamp())
        self._publish_state()
        self.port.mirrors(False)

    def resend(self) -> None:
        """Lockstep: re-send the pending measurement after ``command_timeout`` unanswered."""
        if self.awaiting is None or self.status != Status.RUNNING:
            return
        if self._monotonic() - self._sent_at > self.command_timeout:
            if self._last_measurement is not None:
                self.port.measurement(self._last_measurement)
            self._sent_at = self._monotonic()
            self.counts["resent_measurements"] += 1

    def _command_realtime(self, cmd: Command, received: int) -> None:
        reason = self._malformed(cmd)
        if reason is not None:
            self._drop(cmd, reason, received)
            return
        measured_ns = cmd.measurement_stamp_ns
        sample_ns = self._measurements.plant_ns(cmd.measurement_sequence, measured_ns)
        if sample_ns is None:
            self._drop(cmd, "not a measurement of this plant", received)
            return
        self._catch_up(received)  # the held command acts up to the arrival
        if self.status != Status.RUNNING:  # it stopped or faulted meanwhile
            self.counts["stale_commands"] += 1
            self._drop(cmd, "plant not running", received, count=False)
            return
        stepper = self.stepper
        assert stepper is not None
        latency = self._command_latency
        latency[self._command_count % len(latency)] = received - measured_ns
        self._command_count += 1
        sim = self.sim
        sample_time = sample_ns * 1e-9
        arrival = stepper.plant_ns(received) * 1e-9
        due = sim.actuation.due(sample_time, arrival, cmd.sequence)
        screened = self.limits.screen((cmd.theta_acceleration, cmd.phi_acceleration), due,
                                      arrival)
        if screened.refused is None and due < arrival - self.watchdog.timeout:
            screened = Screened(screened.u, refused=f"stale: due {arrival - due:.4g} s ago")
        if screened.refused is not None:
            self._drop(cmd, screened.refused, received)
            return
        self.watchdog.feed(arrival)
        if self.config.command_watchdog_timeout <= 0.0:  # follows the sample period in force
            period = cmd.sample_period
            if plausible_period(period):
                self.watchdog.timeout = default_watchdog_timeout(self.config.actuation_delay,
                                                                 period)
        sim.submit(screened.u, sample_time, arrival_time=arrival, sequence=cmd.sequence,
                   tag=(cmd, received, screened.clamped))
        self._publish_records()

    def _malformed(self, cmd: Command) -> str | None:
        if not (math.isfinite(cmd.theta_acceleration) and math.isfinite(cmd.phi_acceleration)):
            return "non-finite acceleration"
        if not (math.isfinite(cmd.slide)
                and abs(cmd.slide - self.slide) <= self.config.slide_tolerance_m):
            return "wrong slide"
        return None

    def _drop(self, cmd: Command, reason: str, received: int, count: bool = True) -> None:
        """Report a command that is not applied (``count``: as a dropped, malformed one)."""
        if count:
            self.counts["dropped_commands"] += 1
            first = reason not in self.drop_reasons
            self.drop_reasons[reason] = self.drop_reasons.get(reason, 0) + 1
            if first:
                self.port.log("warning", f"dropped a command ({reason}); counting further ones")
        self.port.event(ActuationReport(cmd, self.session, self.stamp(),
                                        self._arrival_stamp(received), self.sim.u, DROPPED,
                                        reason))

    # -- realtime stepping
    def step(self, now_ns: int) -> None:
        """Realtime wake-up at wall time ``now_ns``: integrate the grid steps due."""
        if self.stepper is not None and self.stepper.started and not self.finished:
            self._catch_up(now_ns)

    def _catch_up(self, now_ns: int) -> None:
        """Integrate the grid steps due at ``now_ns``, publishing what falls due."""
        stepper = self.stepper
        assert stepper is not None
        if self.status == Status.RUNNING and self.watchdog.expired(self._read_until):
            self._enter_fault(f"watchdog: no valid command for "
                              f"{self.watchdog.silence(self._read_until):.4g} s (timeout "
                              f"{self.watchdog.timeout:g} s)")
        self._read_until = max(self._read_until, stepper.plant_ns(now_ns) * 1e-9)
        steps = stepper.take(now_ns)
        if steps <= 0:
            return
        sim = self.sim
        grid = self.step_ns
        for _ in range(steps):
            running = sim.advance_to_ns(sim.t_ns + grid)
            self.samples += 1
            self._publish_records()
            if not running:
                if sim.braking is None:
                    self._diverged()
                else:  # braked, yet far out of bounds: nothing more to integrate
                    self.tip = sim.tip_position()
                    self.finished = True
                    self.reason += f"; integration stopped: {sim.stop_reason}"
                    self._cancel_loop()
                    self.port.log("error", f"t = {sim.t:.4f} s: {sim.stop_reason}; "
                                           f"integration stopped")
                    self._publish_state()
                return
            active = self.status == Status.RUNNING
            k = sim.t_ns // grid
            if k % self._measurement_every == 0 or k % self._state_every == 0:
                self.tip = sim.tip_position()
            if active and k % self._measurement_every == 0:
                self._publish_measurement()
            if k % self._state_every == 0:
                self._publish_state()
                self.port.mirrors(False)
            if self.stop_time > 0.0 and sim.t >= self.stop_time - 0.5e-9 * grid:
                self._finish()
                return

    @property
    def measurement_deadline(self) -> float | None:
        """Realtime: the deadline (s) the measurement publication offers; lockstep: None."""
        if self.stepper is None:
            return None
        return DEADLINE_PERIODS * self._measurement_every * self.step_ns * 1e-9

    def measurement_deadline_missed(self, count: int) -> None:
        """The measurement publication missed its DDS deadline ``count`` more times (counted
        while running: waiting, a fault or a hold publish none by design)."""
        if self.status != Status.RUNNING or count <= 0:
            return
        if self.counts["missed_measurement_deadlines"] == 0:
            self.port.log("warning",
                          f"tip_measurement missed its {self.measurement_deadline:g} s deadline "
                          f"at t = {self.sim.t:.4f} s (the plant's loop stalled); counting")
        self.counts["missed_measurement_deadlines"] += int(count)

    # -- outcomes
    def _diverged(self) -> None:
        sim = self.sim
        self.tip = sim.tip_position()
        self.status = Status.DIVERGED
        self._wall_end = self._perf()
        self.divergence = {**(sim.divergence or {}), "sample": self.samples}
        self.reason = f"diverged: {self.divergence.get('reason')}"
        if self.stepper is None:  # lockstep: stop there, as the offline loop does
            self._cancel_loop()
            self.port.log("error", f"DIVERGED at t = {sim.t:.4f} s: "
                                   f"{self.divergence.get('reason')}; integration stopped")
            self._publish_state()  # the last finite state
            return
        self.port.log("error", f"DIVERGED at t = {sim.t:.4f} s: "
                               f"{self.divergence.get('reason')}; braking")
        self._publish_state()  # the last state before the brake
        self._enter_fault(self.reason)

    def _enter_fault(self, reason: str) -> None:
        """The safe action (realtime): brake to rest, status FAULT with ``reason``, wait for
        :meth:`rearm`."""
        sim = self.sim
        sim.brake(self.config.brake_deceleration, reason)
        self._publish_records()
        self.watchdog.disarm()
        self.status = Status.FAULT
        self.reason = reason
        self.awaiting = None
        self.fault = {"time_s": sim.t, "reason": reason}
        self.counts["faults"] += 1
        if self._wall_end == 0.0:
            self._wall_end = self._perf()
        self.port.log("error",
                      f"FAULT at t = {sim.t:.4f} s: {reason}; braking both joints to rest (at "
                      f"most {self.config.brake_deceleration:g} rad/s^2); ~/rearm to resume")
        self._publish_state()

    def rearm(self) -> tuple[bool, str]:
        """``~/rearm``: after a FAULT with the joints at rest, a new session, WAITING at the
        current plant time. Returns (success, message)."""
        sim = self.sim
        if self.status != Status.FAULT:
            return False, (f"not re-armed: the plant is "
                           f"{STATUS_NAMES.get(self.status, self.status)}, not in FAULT")
        if self.divergence is not None:
            return False, "not re-armed: the arm diverged; ~/reset starts again"
        if self.finished:
            return False, "not re-armed: the stop time has passed"
        if not sim.at_rest:
            return False, (f"not re-armed: still braking (joint rates "
                           f"{sim.z[2]:.3g}, {sim.z[3]:.3g} rad/s)")
        return True, self._await_new_session("rearms", f"re-armed at t = {sim.t:.6g} s")

    def _await_new_session(self, counter: str, what: str) -> str:
        """A new session, WAITING for its observer (the end of a re-arm and of a reset);
        returns the logged message."""
        previous = self.session
        self.session = self._sessions()
        self.observer = None
        self.started = False
        self.status = Status.WAITING
        self.reason = f"waiting for an observer ready for session {self.session}"
        self.counts[counter] += 1
        self.port.schedule("start", True)
        self._publish_state()
        message = f"{what}: session {previous} -> {self.session}, waiting for its observer"
        self.port.log("info", message)
        return message

    def _finish(self) -> None:
        self.finished = True
        if self.status != Status.FAULT:  # a fault stays reported to the end
            self.status = Status.HOLD
            self.reason = f"stop time {self.stop_time:g} s reached"
        if self._wall_end == 0.0:
            self._wall_end = self._perf()
        self._cancel_loop()
        self._publish_state()
        self.port.mirrors(True)
        self.port.log("info", f"stop time reached at t = {self.sim.t:.6g} s: holding")

    def _cancel_loop(self) -> None:
        self.awaiting = None
        if self.stepper is not None:
            self.port.schedule("steps", False)
        self._sync_stepper_counts()

    def _sync_stepper_counts(self) -> None:
        if self.stepper is not None:
            self.counts.update(self.stepper.counts)

    # -- reset
    def reset(self) -> str:
        """``~/reset``: back to the initial state at t = 0 of a new session, WAITING for its
        observer (lockstep: the plant clock runs on). Returns the message."""
        if self.stepper is not None:
            self.stepper.stop()
            self.port.schedule("steps", False)
        else:  # lockstep: the plant clock runs on from here (/clock never goes back)
            self._base_ns = self.stamp()
        self.fault = None
        self.watchdog.disarm()
        self.sim.reset(self.z0)
        self.tip = self.dynamics.tip_position(self.z0)
        self.divergence = None
        self.awaiting = None
        self._last_dt = 0.0
        self.finished = False
        self._measurements.clear()
        return self._await_new_session("resets", "plant reset to the initial state")

    # -- outputs
    def stamp(self) -> int:
        """Plant-clock stamp (ns) of the current plant instant."""
        if self.stepper is not None:  # realtime: exact integers on the integration grid
            if not self.started:
                return self._base_ns
            return self.stepper.stamp_ns(self.sim.t_ns // self.step_ns)
        return self._base_ns + int(round(self.sim.t * 1e9))

    def _arrival_stamp(self, received: int) -> int:
        """Plant-clock stamp (ns) of an arrival at wall time ``received`` (lockstep: now)."""
        return received if self.stepper is not None else self.stamp()

    def _publish_measurement(self) -> None:
        stamp = self.stamp()
        seq = self._measurement_seq
        if self.step_ns:  # realtime: how late after its instant the measurement goes out
            self._lateness[seq % len(self._lateness)] = self._wall_ns() - stamp
        measurement = Measurement(seq, stamp, self.tip)
        self._last_measurement = measurement
        self._measurements.add(seq, stamp, self.sim.t_ns)
        self.awaiting = seq if self.stepper is None else None
        self._measurement_seq += 1
        self._sent_at = self._monotonic()
        self.counts["measurements"] += 1
        self.port.measurement(measurement)

    def _publish_records(self) -> None:
        """One report per command the simulator applied or dropped since the last call."""
        for record in self.sim.pop_records():
            self._count_record(record)
            cmd, received, clamped = (record.tag if isinstance(record.tag, tuple)
                                      else (None, 0, False))
            outcome = record.outcome if record.outcome in (APPLIED, LATE) else DROPPED
            reason = record.reason
            if clamped and outcome != DROPPED:
                self.counts["clamped_commands"] += 1
                late = " (late)" if outcome == LATE else ""
                outcome = CLAMPED
                reason = (f"clamped to +-{self.config.joint_acceleration_limit:g} "
                          f"rad/s^2{late}")
            self.port.event(ActuationReport(cmd, self.session, self._record_stamp(record),
                                            received, record.u, outcome, reason))

    def _count_record(self, record: ActuationRecord) -> None:
        if record.outcome in (APPLIED, LATE):
            self.counts["commands"] += 1
            if record.outcome == LATE:
                self.counts["late_commands"] += 1
        else:
            self.counts["superseded_commands"] += 1

    def _record_stamp(self, record: ActuationRecord) -> int:
        t_ns = int(round((record.time or 0.0) * 1e9))
        if self.stepper is not None:
            return self.stepper.epoch_ns + t_ns
        return self._base_ns + t_ns

    def state_report(self) -> StateReport:
        """The current state as a :class:`StateReport`."""
        sim = self.sim
        record = sim.command
        command, received = None, 0
        if record is not None and isinstance(record.tag, tuple):
            command, received = record.tag[0], record.tag[1]
        return StateReport(self.stamp(), self.session, float(sim.t), sim.z.copy(), sim.u,
                           self.tip, self.status, self.reason, command, received)

    def _publish_state(self) -> None:
        self.port.state(self.state_report())

    def publish_status(self) -> None:
        """While not running (waiting, holding, diverged, fault): the state and the standard
        mirrors, at a low rate (a viewer that joins a waiting or held plant sees the arm)."""
        if self.status != Status.RUNNING:
            self._publish_state()
            self.port.mirrors(True)

    # -- report
    def _lateness_report(self) -> dict:
        count = min(self._measurement_seq, len(self._lateness))
        if not self.step_ns or count == 0:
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
        """The run's report (the node adds its process figures)."""
        self._sync_stepper_counts()
        end = self._wall_end or self._perf()
        wall = end - self._wall_start if self.ever_started else 0.0
        z = self.sim.z
        status = STATUS_NAMES.get(self.status, str(self.status))
        if self.divergence is not None:
            status = "diverged"  # braked afterwards (realtime), but the run diverged
        return {
            "loop_cpu_time_s": self._cpu() - self._cpu_start if self.ever_started else 0.0,
            "case": self.case.name,
            "timing_mode": self.mode,
            "status": status,
            "fault": self.fault,
            "started": self.ever_started,
            "finished": self.finished,
            "session": self.session,
            "plant_time_s": self.sim.t,
            "samples": self.samples,
            "wall_time_s": wall,
            "samples_per_s": self.samples / wall if wall > 0 else None,
            "divergence": self.divergence,
            "drop_reasons": dict(self.drop_reasons),
            **self._lateness_report(),
            **self.counts,
            "final_state": {"theta": float(z[0]), "phi": float(z[1]), "theta_dot": float(z[2]),
                            "phi_dot": float(z[3]),
                            "tip": [float(v) for v in self.dynamics.tip_position(z)]},
        }
