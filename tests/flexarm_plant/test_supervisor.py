"""The plant's run-state machine against a fake clock and a recording port (no ROS, no DDS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.integrator import PlantIntegrator, accuracy_step
from flexarm_plant.parameters import PlantConfig
from flexarm_plant.plant_io import CLAMPED, DROPPED, Command, Links, Ready, Status
from flexarm_plant.supervisor import PlantSupervisor

CASE = arm_case_from_parameters({})
MATCHED = Links(tip_subscribers=1, command_publishers=1, state_subscribers=1)
EPOCH = 1_700_000_000 * 10**9  # the fake wall clock's start (ns)
MS = 1_000_000


class FakeClock:
    """Wall clock in integer ns (the monotonic clock follows it)."""

    def __init__(self, now_ns: int = EPOCH):
        self.now_ns = now_ns

    def wall_ns(self) -> int:
        return self.now_ns

    def monotonic(self) -> float:
        return self.now_ns * 1e-9

    def advance(self, ns: int) -> int:
        self.now_ns += int(ns)
        return self.now_ns


class Recorder:
    """A :class:`~flexarm_plant.supervisor.PlantPort` that keeps everything."""

    def __init__(self):
        self.measurements, self.states, self.events, self.clocks = [], [], [], []
        self.logs, self.schedules, self.mirrored = [], [], []

    def measurement(self, m):
        self.measurements.append(m)

    def clock(self, stamp_ns):
        self.clocks.append(stamp_ns)

    def state(self, s):
        self.states.append(s)

    def event(self, e):
        self.events.append(e)

    def mirrors(self, force):
        self.mirrored.append(force)

    def log(self, level, text):
        self.logs.append((level, text))

    def schedule(self, timer, on):
        self.schedules.append((timer, on))


class Rig:
    """A supervisor with its fake clock, recorder and links."""

    def __init__(self, sessions=None, **config):
        self.clock = FakeClock()
        self.port = Recorder()
        self.links = MATCHED
        draws = iter(sessions if sessions is not None else range(101, 200))
        self.core = PlantSupervisor(CASE, PlantConfig(**config), self.port, lambda: self.links,
                                    wall_ns=self.clock.wall_ns, monotonic=self.clock.monotonic,
                                    perf=self.clock.monotonic, cpu=lambda: 0.0,
                                    sessions=lambda: next(draws))

    def start(self, sample_period: float = 0.01) -> None:
        self.core.ready(Ready(self.core.session, True, sample_period=sample_period))
        assert self.core.status == Status.RUNNING

    def answer(self, u, measurement=None, dt: float = 0.01, session=None, slide=None,
               sequence=None, stamp=None) -> Command:
        """A command answering ``measurement`` (default: the newest one published)."""
        m = measurement if measurement is not None else self.port.measurements[-1]
        stamp_ns = m.stamp_ns if stamp is None else stamp
        return Command(self.core.session if session is None else session,
                       m.sequence if sequence is None else sequence, m.sequence,
                       divmod(stamp_ns, 10**9), float(u[0]), float(u[1]),
                       self.core.slide if slide is None else slide, dt)

    def send(self, cmd: Command) -> None:
        self.core.command(cmd, self.clock.now_ns)

    def events_of(self, cmd: Command) -> list:
        return [e for e in self.port.events if e.command is cmd]


# -- handshake
def test_waits_for_a_ready_observer_of_its_own_session_and_matched_links():
    rig = Rig(timing_mode="lockstep")
    core, port = rig.core, rig.port
    assert core.status == Status.WAITING and core.session == 101
    assert core.reason == "waiting for an observer ready for session 101"
    core.ready(Ready(core.session ^ 1, True, sample_period=0.01))  # another session's
    core.poll_start()
    assert core.status == Status.WAITING and core.observer is None and not port.measurements
    rig.links = Links(0, 1, 0)
    core.ready(Ready(core.session, True, sample_period=0.01))
    assert core.status == Status.WAITING
    assert core.reason == "no subscriber of tip_measurement (the observer) yet"
    rig.links = Links(1, 0, 0)
    core.poll_start()
    assert core.reason == "no publisher of joint_command (the observer) yet"
    rig.links = MATCHED
    core.poll_start()
    assert core.status == Status.RUNNING and core.reason == ""
    assert [m.sequence for m in port.measurements] == [0] and port.clocks == [0]
    assert ("info", "observer ready for session 101: running") in port.logs
    assert ("start", False) in port.schedules and ("resend", True) in port.schedules


def test_start_on_request_and_min_state_subscribers():
    rig = Rig(timing_mode="lockstep", start_on_request=True, min_state_subscribers=2)
    core = rig.core
    ok, message = core.request_start()
    assert not ok and message == "not started: waiting for an observer ready for session 101"
    core.ready(Ready(core.session, True))
    assert core.status == Status.WAITING
    assert core.request_start() == (False, "not started: plant_state has 1 of 2 subscribers")
    rig.links = Links(1, 1, 2)
    core.poll_start()
    assert core.status == Status.WAITING and core.reason == "waiting for ~/start"
    assert core.request_start() == (True, "started")
    assert core.status == Status.RUNNING and len(rig.port.measurements) == 1
    assert core.request_start() == (False, "already started")


def test_min_tip_subscribers_holds_the_start_for_every_recorder():
    rig = Rig(timing_mode="lockstep", min_tip_subscribers=3)
    core = rig.core
    core.ready(Ready(core.session, True, sample_period=0.01))
    rig.links = Links(2, 1, 1)
    core.poll_start()
    assert core.status == Status.WAITING
    assert core.reason == "tip_measurement has 2 of 3 subscribers"
    assert not rig.port.measurements
    rig.links = Links(3, 1, 1)
    core.poll_start()
    assert core.status == Status.RUNNING and len(rig.port.measurements) == 1


def test_a_withdrawn_observer_faults_a_running_realtime_plant():
    rig = Rig(timing_mode="realtime")
    rig.start()
    rig.core.ready(Ready(rig.core.session ^ 1, False))  # another session's: ignored
    assert rig.core.status == Status.RUNNING
    rig.core.ready(Ready(rig.core.session, False))
    assert rig.core.status == Status.FAULT and "withdrew" in rig.core.reason


# -- lockstep
def test_lockstep_answers_only_its_published_measurements_with_their_sample_period():
    rig = Rig(timing_mode="lockstep")
    core, port = rig.core, rig.port
    rig.start()
    integrator = PlantIntegrator(core.dynamics, accuracy_step(core.model))
    z = core.z0.copy()
    dt = 0.004
    for k, u in enumerate([(1.0, -2.0), (0.5, 0.25), (-3.0, 4.0)]):
        m = port.measurements[-1]
        assert m.sequence == k and m.stamp_ns == round(k * dt * 1e9)
        assert tuple(m.tip) == tuple(core.dynamics.tip_position(z))
        rig.send(rig.answer(u, dt=dt))
        z = integrator.advance(z, u, dt)
        assert np.array_equal(core.sim.z, z)  # the offline integrator's step, bit for bit
    assert core.samples == 3 and len(port.measurements) == 4
    old = port.measurements[0]
    stale = rig.answer((9.0, 9.0), measurement=old)
    rig.send(stale)  # not the awaited measurement
    forged = rig.answer((9.0, 9.0), stamp=port.measurements[-1].stamp_ns + 2 * 10**9)
    rig.send(forged)
    assert [e.reason for e in port.events[-2:]] == ["not the awaited measurement",
                                                    "not a measurement of this plant"]
    assert all(e.outcome == DROPPED for e in port.events[-2:])
    assert core.samples == 3 and np.array_equal(core.sim.z, z)
    assert core.counts["stale_commands"] == 1 and core.drop_reasons == {
        "not a measurement of this plant": 1}


def test_lockstep_bad_sample_period_asks_again_then_holds_the_last():
    rig = Rig(timing_mode="lockstep")
    core, port = rig.core, rig.port
    rig.start()
    rig.send(rig.answer((1.0, 1.0), dt=float("nan")))  # nothing valid yet: the same one again
    assert core.samples == 0 and core.awaiting == 0 and port.events[-1].reason == "sample period"
    rig.send(rig.answer((1.0, 1.0), dt=0.005))
    assert core.sim.t == 0.005
    rig.send(rig.answer((2.0, 2.0), dt=-1.0))  # held: the last command for the last period
    assert core.sim.t == pytest.approx(0.010) and core.sim.u == (1.0, 1.0)
    assert core.drop_reasons == {"sample period": 2}


def test_lockstep_resends_an_unanswered_measurement():
    rig = Rig(timing_mode="lockstep", command_timeout=0.5)
    rig.start()
    rig.clock.advance(400 * MS)
    rig.core.resend()
    assert len(rig.port.measurements) == 1
    rig.clock.advance(200 * MS)
    rig.core.resend()
    assert len(rig.port.measurements) == 2
    assert rig.port.measurements[1] == rig.port.measurements[0]
    assert rig.core.counts["resent_measurements"] == 1


def test_clamping_and_foreign_session():
    rig = Rig(timing_mode="lockstep", joint_acceleration_limit=2.0)
    core = rig.core
    rig.start()
    foreign = rig.answer((1.0, 1.0), session=core.session ^ 1)
    rig.send(foreign)
    (event,) = rig.events_of(foreign)
    assert event.outcome == DROPPED and event.reason == "foreign session"
    assert core.counts["foreign_commands"] == 1 and core.samples == 0
    clamped = rig.answer((1e30, -3.0))
    rig.send(clamped)
    (event,) = rig.events_of(clamped)
    assert event.outcome == CLAMPED and event.u == (2.0, -2.0)
    assert event.reason == "clamped to +-2 rad/s^2"
    assert core.sim.u == (2.0, -2.0) and core.counts["clamped_commands"] == 1


def test_lockstep_divergence_stops_and_reset_starts_a_new_session_on_the_same_clock():
    rig = Rig(timing_mode="lockstep", stop_time=0.0)
    core, port = rig.core, rig.port
    rig.start()
    while core.status == Status.RUNNING:
        assert core.samples < 500, "no divergence"
        rig.send(rig.answer((4000.0, -4000.0)))
    assert core.status == Status.DIVERGED and core.divergence is not None
    count = len(port.measurements)
    rig.send(rig.answer((0.0, 0.0)))
    assert len(port.measurements) == count and port.events[-1].reason == "plant not running"
    for s in port.states:
        assert np.all(np.isfinite(s.z))
    stamp = core.stamp()
    message = core.reset()
    assert core.session == 102 and "101 -> 102" in message
    assert core.status == Status.WAITING and core.divergence is None
    rig.start()
    assert port.measurements[-1].stamp_ns == stamp  # the plant clock runs on over a reset
    assert np.array_equal(core.sim.z, core.z0)


def test_lockstep_stop_time_holds():
    rig = Rig(timing_mode="lockstep", stop_time=0.03)
    rig.start()
    while rig.core.status == Status.RUNNING:
        rig.send(rig.answer((0.0, 0.0)))
    assert rig.core.status == Status.HOLD and rig.core.samples == 3 and rig.core.finished
    assert rig.core.reason == "stop time 0.03 s reached"


# -- realtime
def _run(rig: Rig, ms: int, answer_every: int | None = None, u=(1.5, -1.0)) -> None:
    """Advance the fake clock ``ms`` milliseconds, one wake-up per ms, answering the newest
    measurement every ``answer_every`` ms."""
    for k in range(ms):
        rig.core.step(rig.clock.advance(MS))
        if answer_every and k % answer_every == 0 and rig.core.status == Status.RUNNING:
            rig.send(rig.answer(u))


def test_realtime_commands_act_at_stamp_plus_delay_on_the_grid():
    rig = Rig(timing_mode="realtime", actuation_delay=0.004)
    core, port = rig.core, rig.port
    rig.start()
    assert ("steps", True) in port.schedules and port.measurements[0].stamp_ns == EPOCH
    _run(rig, 2)
    cmd = rig.answer((1.0, 2.0), measurement=port.measurements[0])
    rig.send(cmd)
    assert not rig.events_of(cmd) and core.sim.pending == 1  # due at 4 ms
    _run(rig, 5)
    (event,) = rig.events_of(cmd)
    assert event.outcome == "applied" and event.stamp_ns == EPOCH + 4 * MS
    assert event.received_ns == EPOCH + 2 * MS and core.sim.u == (1.0, 2.0)
    assert [m.stamp_ns - EPOCH for m in port.measurements] == [k * MS for k in range(8)]


def test_realtime_refuses_commands_due_in_the_future_or_long_ago():
    rig = Rig(timing_mode="realtime", actuation_delay=0.004, command_due_margin=0.002,
              command_watchdog_timeout=0.05)
    core, port = rig.core, rig.port
    rig.start()
    _run(rig, 10, answer_every=1)
    # a real measurement's sequence with its stamp moved: not a measurement of this plant
    ahead = rig.answer((1.0, 1.0), stamp=port.measurements[-1].stamp_ns + 10**9)
    rig.send(ahead)
    assert rig.events_of(ahead)[0].reason == "not a measurement of this plant"
    old = port.measurements[1]
    _run(rig, 60, answer_every=1)
    stale = rig.answer((1.0, 1.0), measurement=old)
    rig.send(stale)
    (event,) = rig.events_of(stale)
    assert event.outcome == DROPPED and event.reason.startswith("stale: due")
    assert core.status == Status.RUNNING


def test_realtime_watchdog_brakes_faults_and_rearms_into_a_new_session():
    decel = 20.0
    # a 24 ms delay puts the default timeout (delay + 3 dt) above its 50 ms floor
    rig = Rig(timing_mode="realtime", actuation_delay=0.024, brake_deceleration=decel)
    core, port = rig.core, rig.port
    rig.start(sample_period=0.01)
    assert core.watchdog.timeout == pytest.approx(0.024 + 3 * 0.01)
    _run(rig, 301, answer_every=10)  # the joints up to speed; the last answer at 301 ms
    assert core.status == Status.RUNNING and abs(core.sim.z[2]) > 0.1
    _run(rig, 54)  # silent for the timeout: still running
    assert core.status == Status.RUNNING
    _run(rig, 2)
    assert core.status == Status.FAULT
    assert core.reason.startswith("watchdog: no valid command for 0.05")
    assert "timeout 0.054 s" in core.reason and core.fault is not None
    fault_state = next(s for s in port.states if s.status == Status.FAULT)
    assert fault_state.session == 101
    assert any(level == "error" and "FAULT" in text for level, text in port.logs)
    count = len(port.measurements)
    ok, message = core.rearm()
    assert not ok and message.startswith("not re-armed: still braking")
    late = rig.answer((1.0, 1.0))
    rig.send(late)
    assert rig.events_of(late)[0].reason == "plant not running"
    rates = [abs(core.sim.z[2])]
    while not core.sim.at_rest:
        _run(rig, 1)
        rates.append(abs(core.sim.z[2]))
        assert len(rates) < 10_000
    steps = np.diff(rates)
    assert np.all(steps <= 1e-12) and -steps.max(initial=0) <= decel * 1e-3 * (1 + 1e-9)
    assert len(port.measurements) == count, "measurements while in FAULT"
    ok, message = core.rearm()
    assert ok and "session 101 -> 102" in message
    assert core.status == Status.WAITING and core.session == 102
    assert ("start", True) in port.schedules and core.counts["rearms"] == 1
    t_fault = core.sim.t
    rig.send(rig.answer((1.0, 1.0), session=101))  # the old commander
    assert port.events[-1].reason == "foreign session"
    rig.start()
    assert core.status == Status.RUNNING and len(port.measurements) == count + 1
    _run(rig, 20, answer_every=5)
    assert core.sim.t > t_fault and core.status == Status.RUNNING
    report = core.report()
    assert report["faults"] == 1 and report["rearms"] == 1 and report["session"] == 102


def test_realtime_divergence_reports_then_brakes_and_refuses_rearm():
    rig = Rig(timing_mode="realtime", actuation_delay=0.0, command_watchdog_timeout=5.0)
    core, port = rig.core, rig.port
    rig.start()
    rig.send(rig.answer((4000.0, -4000.0)))
    for _ in range(5000):
        _run(rig, 1)
        if core.status == Status.FAULT:
            break
    statuses = [s.status for s in port.states]
    assert Status.DIVERGED in statuses
    assert statuses.index(Status.DIVERGED) < statuses.index(Status.FAULT)
    assert core.reason.startswith("diverged: ")
    assert core.rearm() == (False, "not re-armed: the arm diverged; ~/reset starts again")
    assert core.report()["status"] == "diverged"


def test_realtime_stall_catches_up_and_counts_late_steps():
    rig = Rig(timing_mode="realtime", command_watchdog_timeout=1.0)
    rig.start()
    rig.core.step(rig.clock.advance(25 * MS))
    assert rig.core.sim.t_ns == 25 * MS
    assert rig.core.report()["late_steps"] == 24


def test_status_codes_match_the_message():
    messages = pytest.importorskip("flexarm_interfaces.msg")
    for status in Status:
        assert getattr(messages.PlantState, f"STATUS_{status.name}") == status



def test_lockstep_refuses_an_implausible_sample_period_and_realtime_keeps_its_watchdog():
    rig = Rig(timing_mode="lockstep")
    rig.start()
    rig.send(rig.answer((1.0, 1.0), dt=0.01))
    rig.send(rig.answer((1.0, 1.0), dt=1e300))  # would integrate for ages: held instead
    assert rig.core.sim.t == pytest.approx(0.02)
    assert rig.core.drop_reasons == {"sample period": 1}
    rig = Rig(timing_mode="realtime", actuation_delay=0.024)
    rig.start()
    _run(rig, 2)
    rig.send(rig.answer((0.0, 0.0), dt=1e300))
    assert rig.core.watchdog.timeout == pytest.approx(0.054)  # not stretched to 3e300 s


# -- fuzz: any command stream
SESSION = 101
uint64 = st.integers(0, 2**64 - 1)
anything = st.floats(allow_nan=True, allow_infinity=True)
acceleration = st.one_of(st.floats(-10.0, 10.0), anything)


@st.composite
def command_streams(draw):
    """Actions: (wall-clock advance ns, command factory taking the published measurements)."""
    actions = []
    for _ in range(draw(st.integers(1, 25))):
        advance = draw(st.one_of(st.integers(0, 2 * MS), st.integers(0, 60 * MS)))
        session = draw(st.one_of(st.just(SESSION), uint64))
        sequence = draw(uint64)
        pick = draw(st.one_of(st.integers(0, 5), st.none()))  # None: a forged measurement
        forged = (draw(uint64), (draw(st.integers(-2**31, 2**31 - 1)),
                                 draw(st.integers(0, 2**32 - 1))))
        u = (draw(acceleration), draw(acceleration))
        slide = draw(st.one_of(st.none(), anything))  # None: the arm's slide
        dt = draw(st.one_of(st.sampled_from([0.004, 0.01]), anything))
        actions.append((advance, session, sequence, pick, forged, u, slide, dt))
    return actions


def _fuzz(mode: str, actions) -> None:
    rig = Rig(sessions=[SESSION, SESSION + 1], timing_mode=mode, actuation_delay=0.004,
              joint_acceleration_limit=50.0)
    core, port = rig.core, rig.port
    rig.start()
    sent = []
    for advance, session, sequence, pick, forged, u, slide, dt in actions:
        core.step(rig.clock.advance(advance))
        published = port.measurements
        if pick is not None:
            m = published[-1 - pick % len(published)]
            measurement = (m.sequence, divmod(m.stamp_ns, 10**9))
        else:
            measurement = forged
        cmd = Command(session, sequence, measurement[0], measurement[1], u[0], u[1],
                      core.slide if slide is None else slide, dt)
        sent.append(cmd)
        core.command(cmd, rig.clock.now_ns)
        assert np.all(np.isfinite(core.sim.z)) and all(math.isfinite(v) for v in core.sim.u)
        assert all(abs(v) <= 50.0 for v in core.sim.u) or core.sim.braking is not None
    for _ in range(20):  # every queued command falls due (or is dropped by a fault)
        core.step(rig.clock.advance(MS))
    published = {(m.sequence, m.stamp_ns) for m in port.measurements}
    for cmd in sent:
        events = [e for e in port.events if e.command is cmd]
        assert len(events) == 1, (cmd, events)
        event = events[0]
        assert all(math.isfinite(v) for v in event.u)
        if event.outcome != DROPPED:  # applied: only a plausible command of this session
            assert cmd.session == SESSION
            assert (cmd.measurement_sequence, cmd.measurement_stamp_ns) in published
            assert math.isfinite(cmd.theta_acceleration) and math.isfinite(cmd.phi_acceleration)
            assert abs(cmd.slide - core.slide) <= core.config.slide_tolerance_m
            assert all(abs(v) <= 50.0 for v in event.u)
            assert (event.outcome == CLAMPED) == (
                max(abs(cmd.theta_acceleration), abs(cmd.phi_acceleration)) > 50.0)
            if mode == "lockstep":
                assert 1e-6 <= cmd.sample_period <= 1.0
    assert len(port.events) == len(sent)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(command_streams())
def test_fuzz_lockstep_command_screening(actions):
    _fuzz("lockstep", actions)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(command_streams())
def test_fuzz_realtime_command_screening(actions):
    _fuzz("realtime", actions)


def test_missed_measurement_deadlines_are_counted_while_running():
    rig = Rig(timing_mode="realtime", measurement_rate_hz=500.0)
    assert rig.core.measurement_deadline == pytest.approx(3 * 0.002)
    assert Rig(timing_mode="lockstep").core.measurement_deadline is None
    rig.core.measurement_deadline_missed(2)  # waiting: no measurement is due
    assert rig.core.counts["missed_measurement_deadlines"] == 0
    rig.start()
    rig.core.measurement_deadline_missed(3)
    rig.core.measurement_deadline_missed(1)
    assert rig.core.report()["missed_measurement_deadlines"] == 4
    assert sum("missed its 0.006 s deadline" in text for _, text in rig.port.logs) == 1
