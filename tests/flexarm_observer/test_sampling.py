"""The observer's sample grid, watchdog, lockstep rule, plant link and period policy, on a fake
clock (no ROS)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexarm_bringup.cases import load_case
from flexarm_observer.controller import MAX_SAMPLE_PERIOD, ControllerDesign
from flexarm_observer.sampling import (
    LockstepAnswers,
    PlantLink,
    SampleGrid,
    SamplePeriodPolicy,
    check_parameter_changes,
    implausible_tip,
    reach_band,
)

MS = 1_000_000
TIP = (6.0, 0.5, -1.5)


class FakeClock:
    def __init__(self, now: int = 10_000 * MS):
        self.now = now

    def __call__(self) -> int:
        return self.now


def _grid(period_ms=4, **kw):
    clock = FakeClock()
    return SampleGrid(period_ms * MS, clock=clock, **kw), clock


def _feed(grid, clock, stamp, seq, arrive_after=0):
    """A measurement stamped ``stamp`` arrives ``arrive_after`` ns later."""
    clock.now = stamp + arrive_after
    return grid.measurement(stamp, seq, TIP)


def test_on_time_measurements_every_ms_sample_every_fourth():
    grid, clock = _grid(4)
    t0 = clock.now
    taken = []
    for k in range(40):
        s = _feed(grid, clock, t0 + k * MS, k, arrive_after=200_000)
        if k % 2 == 0:  # the watchdog ticks in between: nothing to do on time
            assert grid.tick() is None
        if s is not None:
            taken.append((s.measurement.sequence, s.periods, s.late, s.resync))
    assert taken == [(k, 1, False, False) for k in range(0, 40, 4)]
    assert grid.missed == 0 and grid.late == 0


def test_late_measurement_is_sampled_and_counted_late():
    grid, clock = _grid(4)
    t0 = clock.now
    assert _feed(grid, clock, t0, 0).late is False
    s = _feed(grid, clock, t0 + 4 * MS, 4, arrive_after=5 * MS)  # older than a period
    assert s is not None and s.late and s.periods == 1
    assert grid.late == 1 and grid.missed == 0


def test_missed_grid_measurements_the_next_on_grid_is_taken_with_periods():
    grid, clock = _grid(4)
    t0 = clock.now
    _feed(grid, clock, t0, 0)
    for k in (1, 2, 3, 5, 6, 7):  # 4 never comes; nothing off the grid is sampled
        assert _feed(grid, clock, t0 + k * MS, k) is None
    s = _feed(grid, clock, t0 + 8 * MS, 8)
    assert s.periods == 2 and grid.missed == 1
    assert _feed(grid, clock, t0 + 12 * MS, 12).periods == 1  # the grid goes on


def test_watchdog_samples_off_grid_when_the_plant_went_past_a_grid_instant():
    grid, clock = _grid(4)
    t0 = clock.now
    _feed(grid, clock, t0, 0)
    # measurements every 3 ms (not a multiple): the grid instant 4 ms never comes
    _feed(grid, clock, t0 + 3 * MS, 3)
    _feed(grid, clock, t0 + 6 * MS, 6)
    assert grid.tick() is None  # 6 ms is within one measurement gap of 4 ms: it may still come
    assert _feed(grid, clock, t0 + 9 * MS, 9) is None  # off the grid
    s = grid.tick()  # 9 ms is past 4 ms by more than a gap: 4 ms is lost
    assert s is not None and s.measurement.sequence == 9 and s.periods == 2
    assert grid.counts["off_grid_samples"] == 1 and grid.missed == 1
    assert grid.tick() is None  # the grid restarted at 6 ms


def test_out_of_order_and_repeated_stamps_are_refused():
    grid, clock = _grid(4)
    t0 = clock.now
    _feed(grid, clock, t0 + 8 * MS, 8)
    assert _feed(grid, clock, t0 + 4 * MS, 4) is None
    assert _feed(grid, clock, t0 + 8 * MS, 8) is None
    assert grid.counts["out_of_order"] == 2
    assert _feed(grid, clock, t0 + 12 * MS, 12).periods == 1


def test_stamps_ahead_of_the_clock_are_refused_and_do_not_move_the_grid():
    grid, clock = _grid(4, future_tolerance_ns=20 * MS)
    t0 = clock.now
    _feed(grid, clock, t0, 0)
    clock.now = t0 + 1 * MS
    assert grid.measurement(t0 + 10_000 * MS, 99, TIP) is None  # 10 s ahead: forged
    assert grid.counts["future_stamps"] == 1
    assert grid.tick() is None and grid.missed == 0  # no phantom missed samples
    s = _feed(grid, clock, t0 + 4 * MS, 4)
    assert s is not None and s.periods == 1 and grid.missed == 0


def test_lost_measurements_then_resynchronise_on_the_next():
    grid, clock = _grid(4, measurement_timeout_ns=50 * MS)
    t0 = clock.now
    _feed(grid, clock, t0, 0)
    clock.now = t0 + 30 * MS
    assert grid.tick() is None and not grid.lost
    clock.now = t0 + 60 * MS
    assert grid.tick() is None and grid.lost and grid.counts["losses"] == 1
    clock.now = t0 + 70 * MS
    assert grid.tick() is None and grid.counts["losses"] == 1  # one loss, ticks counted
    assert grid.counts["stale_ticks"] == 2
    s = _feed(grid, clock, t0 + 80 * MS, 80)
    assert s is not None and s.resync and s.periods == 1 and not grid.lost
    assert grid.missed == 0  # no hold over the gap: a new grid from the measured state
    assert _feed(grid, clock, t0 + 84 * MS, 84).periods == 1


def test_period_change_takes_effect_from_the_next_sample():
    grid, clock = _grid(4)
    t0 = clock.now
    _feed(grid, clock, t0, 0)
    grid.set_period(2 * MS)
    assert _feed(grid, clock, t0 + 2 * MS, 2) is None  # the current interval keeps 4 ms
    assert _feed(grid, clock, t0 + 4 * MS, 4).periods == 1
    assert _feed(grid, clock, t0 + 6 * MS, 6).periods == 1
    with pytest.raises(ValueError):
        grid.set_period(0)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(-5_000, 20_000), st.integers(0, 30)), max_size=60),
       st.integers(1, 10))
def test_fuzz_measurement_handler_keeps_its_invariants(events, period_ms):
    """Any sequence of stamps (ms offsets, some far ahead or behind) and arrival delays: the
    handler never raises, samples only stamps at or before the clock + tolerance, in increasing
    stamp order, with periods >= 1, and its counters add up."""
    grid, clock = _grid(period_ms, future_tolerance_ns=20 * MS, measurement_timeout_ns=500 * MS)
    t0 = clock.now
    last = None
    samples = 0
    for k, (offset_ms, tick_every) in enumerate(events):
        clock.now = t0 + k * MS
        s = grid.measurement(t0 + offset_ms * MS, k, TIP)
        if tick_every % 3 == 0:
            s = s or grid.tick()
        if s is not None:
            samples += 1
            assert s.periods >= 1
            assert s.measurement.stamp_ns - s.now_ns <= 20 * MS
            if last is not None:
                assert s.measurement.stamp_ns >= last
            last = s.measurement.stamp_ns
    assert grid.missed >= 0 and grid.late <= samples
    assert grid.counts["future_stamps"] + grid.counts["out_of_order"] <= len(events)


def test_lockstep_answers():
    answers = LockstepAnswers()
    assert answers.classify(0) == "sample"
    answers.answer(0)
    assert answers.classify(0) == "resend" and answers.classify(1) == "sample"
    answers.answer(1)
    assert answers.classify(0) == "ignore"
    answers.restart()
    assert answers.classify(0) == "sample"


def test_plant_link_handshake_and_watchdog():
    clock = FakeClock(0)
    link = PlantLink(clock=clock, timeout_ns=1000 * MS, republish_ns=500 * MS)
    assert not link.plant_lost()  # no contact yet: nothing to lose
    assert link.on_plant_state(False, 7, 0.0) is None  # running, unknown session: nothing
    assert link.on_plant_state(True, 0, 0.0) is None  # session 0 is no session
    assert link.on_plant_state(True, 7, 0.0) == PlantLink.START and link.session == 7
    clock.now = 100 * MS
    assert link.on_plant_state(True, 7, 0.0) is None
    clock.now = 600 * MS
    assert link.on_plant_state(True, 7, 0.0) == PlantLink.REPUBLISH
    assert link.on_plant_state(True, 9, 1.5) == PlantLink.MEASURED and link.session == 9
    clock.now = 1500 * MS
    assert not link.plant_lost()
    clock.now = 1700 * MS
    assert link.plant_lost() and link.plant_lost()  # latched
    link.contact()
    assert link.plant_lost()
    link.recover()
    assert not link.plant_lost()
    # a plant that says it stopped (holding at its stop time, diverged, faulted) is not lost
    assert link.on_plant_state(False, 9, 30.0, stopped=True) is None
    clock.now = 5000 * MS
    assert not link.plant_lost()
    link.on_plant_state(False, 9, 30.0)
    clock.now = 6100 * MS
    assert link.plant_lost()


def test_implausible_tips():
    reach = 6.5
    assert implausible_tip((6.0, 0.5, -1.5), reach) is None
    assert "reach" in implausible_tip((1e30, 0.0, 0.0), reach)
    assert "reach" in implausible_tip((0.0, 0.0, 0.0), reach)
    assert "finite" in implausible_tip((math.nan, 0.0, 0.0), reach)
    assert implausible_tip("abc", reach) is not None


@settings(max_examples=60, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), phi=st.floats(0.05, math.pi - 0.05),
       direction=st.floats(0.0, 2 * math.pi), size=st.floats(0.0, 0.999))
def test_every_tip_the_plant_still_integrates_is_plausible(theta, phi, direction, size):
    """The observer's reach band holds every tip short of the plant's divergence bound (else a
    lockstep observer would stop answering a plant that still runs)."""
    from flexarm_plant.dynamics import ArmDynamics
    from flexarm_plant.simulator import DivergenceRule

    arm_case, _ = load_case("fig8")
    model = arm_case.model()
    slide = float(arm_case.equilibrium().slide)
    dynamics = ArmDynamics(model, slide)
    n, length = dynamics.n, float(model.length)
    z = dynamics.static_state(theta, phi)
    # a deflection of `size` times the bound, in any direction, with the static shape
    shape = np.linspace(1.0 / n, 1.0, n) ** 2
    bound = DivergenceRule.deflection_fraction * length
    z[4:4 + n] = size * bound * math.cos(direction) * shape
    z[4 + n:4 + 2 * n] = size * bound * math.sin(direction) * shape
    tip = dynamics.tip_position(z)
    assert implausible_tip(tip, length + slide, reach_band(length, slide)) is None


@cache
def _policy():
    arm_case, params = load_case("fig8")
    return SamplePeriodPolicy(ControllerDesign.from_case(arm_case, params), update_cost=50e-6)


def test_period_policy_bounds_and_prediction():
    policy = _policy()
    assert policy.minimum == pytest.approx(200e-6)
    assert "below" in policy.check(1e-4).refused
    assert "positive" in policy.check(0.0).refused
    assert "out of range" in policy.check(MAX_SAMPLE_PERIOD * 2).refused
    assert policy.check("fast").refused and policy.check(True).refused
    good = policy.check(0.004)
    assert good.refused is None and not good.unstable and "stable" in good.note
    # 50 ms: far beyond the linearised Fig 8 loop's stable sample periods
    bad = policy.check(0.05)
    assert bad.refused is None and bad.unstable and "unstable" in bad.note
    assert f"{bad.growth_rate:.3g}" in bad.note


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10),
                 st.booleans(), st.text(max_size=5), st.none()))
def test_fuzz_period_policy_refuses_or_accepts_with_a_reason(value):
    verdict = _policy().check(value)
    if verdict.refused is None:
        assert isinstance(verdict.value, float) and 200e-6 <= verdict.value <= MAX_SAMPLE_PERIOD
        assert verdict.note
    else:
        assert verdict.refused.startswith("sample_period")


_NAMES = st.sampled_from(["sample_period", "measurement_timeout", "plant_timeout",
                          "future_stamp_tolerance", "timing_mode", "observer_elements"])
_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                    st.booleans(), st.text(max_size=8), st.none(),
                    st.lists(st.floats(), max_size=3))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_NAMES, _VALUES), max_size=5))
def test_fuzz_parameter_callback_validation(changes):
    """Any batch of changes: never raises; a refusal names the parameter; an accepted batch has
    only values each spec accepts, and an accepted sample period comes with its verdict."""
    from flexarm_observer.observer_node import NODE_SCHEMA

    refused, period = check_parameter_changes(changes, _policy(), NODE_SCHEMA)
    if refused is not None:
        assert period is None
        assert any(refused.startswith(name) for name, _ in changes), refused
        return
    for name, value in changes:
        if name == "sample_period":
            assert period is not None and period.refused is None
        elif name in NODE_SCHEMA:
            NODE_SCHEMA[name].validate(value)  # does not raise


@cache
def _controller():
    from flexarm_observer.controller import Controller

    return Controller(_policy().design, 0.004)


@settings(max_examples=300, deadline=None)
@given(st.tuples(*[st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                             st.floats(-8.0, 8.0)) for _ in range(3)]))
def test_fuzz_a_plausible_tip_always_gives_a_finite_command(tip):
    """The measurement path of the node: a tip the plausibility check passes never makes the
    controller raise or command a non-finite acceleration; others are refused with a reason."""
    design = _policy().design
    reach = design.length + design.equilibrium.slide
    reason = implausible_tip(tip, reach)
    if reason is not None:
        assert isinstance(reason, str) and reason
        return
    controller = _controller()
    out = controller.update(tip)
    assert math.isfinite(out.theta_acceleration) and math.isfinite(out.phi_acceleration)
