"""The plant simulator: commands on time, late, missed and out of order; the grid; divergence."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from flexarm_bringup.cases import node_parameters
from flexarm_plant.actuation import FixedDelay, OnArrival, Replayed, ZeroOrderHold
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.integrator import PlantIntegrator, accuracy_step
from flexarm_plant.simulator import APPLIED, DROPPED, LATE, DivergenceRule, PlantSimulator

DT = 0.004


@cache
def _arm():
    case = arm_case_from_parameters(node_parameters("fig8", "plant"))
    eq = case.equilibrium()
    dynamics = ArmDynamics(case.model(), eq.slide)
    step = accuracy_step(case.model())
    return case, dynamics, step, case.initial_state(dynamics)


def _simulator(**kw) -> PlantSimulator:
    _, dynamics, step, z0 = _arm()
    return PlantSimulator(dynamics, z0, kw.pop("max_step", min(DT, step)), **kw)


def _direct(pieces):
    """The reference: the integrator called piece by piece, ``[(u, duration), ...]``."""
    _, dynamics, step, z0 = _arm()
    integrator = PlantIntegrator(dynamics, min(DT, step))
    z = z0.copy()
    for u, duration in pieces:
        z = integrator.advance(z, u, duration)
    return z


COMMANDS = [(1.0, -2.0), (0.5, 0.25), (-3.0, 4.0), (2.0, 2.0)]


def test_zero_order_hold_is_the_integrator_sample_by_sample():
    sim = _simulator(keep_records=True)
    for k, u in enumerate(COMMANDS):
        due = sim.submit(u, sim.t, sequence=k)
        assert due == sim.t and sim.u == u  # on time: acts at once
        assert sim.advance(DT)
    want = _direct([(u, DT) for u in COMMANDS])
    assert np.array_equal(sim.z, want)  # bit for bit
    assert sim.t == pytest.approx(len(COMMANDS) * DT, abs=1e-15)
    records = sim.pop_records()
    assert [r.outcome for r in records] == [APPLIED] * 4
    assert [r.time for r in records] == pytest.approx([k * DT for k in range(4)])
    assert sim.counts["applied"] == 4 and sim.counts["late"] == 0
    assert sim.pop_records() == []


def test_fixed_delay_switches_exactly_at_the_due_instants():
    delay = 0.0015
    sim = _simulator(actuation=FixedDelay(delay))
    for k, u in enumerate(COMMANDS):
        assert sim.submit(u, sim.t, sequence=k) == pytest.approx(k * DT + delay)
        assert sim.pending == 1
        sim.advance(DT)
    previous = [(0.0, 0.0), *COMMANDS[:-1]]
    pieces = []
    for held, u in zip(previous, COMMANDS):
        pieces += [(held, delay), (u, DT - delay)]
    assert np.array_equal(sim.z, _direct(pieces))
    assert sim.u == COMMANDS[-1] and sim.pending == 0


def test_a_delay_of_whole_samples_acts_at_the_later_sample():
    sim = _simulator(actuation=FixedDelay(2 * DT))
    sim.submit((1.0, 1.0), sim.t, sequence=0)
    sim.advance(DT)
    assert sim.u == (0.0, 0.0)
    sim.advance(DT)
    assert sim.u == (1.0, 1.0)  # due at 2 dt: in force from that instant on


def test_missed_sample_holds_the_last_command():
    sim = _simulator()
    sim.submit((1.0, 2.0), sim.t, sequence=0)
    sim.advance(DT)
    sim.advance(DT)  # no command for this sample
    sim.submit((3.0, 4.0), sim.t, sequence=2)
    sim.advance(DT)
    want = _direct([((1.0, 2.0), DT), ((1.0, 2.0), DT), ((3.0, 4.0), DT)])
    assert np.array_equal(sim.z, want)
    assert sim.counts["submitted"] == 2


def test_late_command_acts_at_once_and_is_counted():
    sim = _simulator(actuation=FixedDelay(0.001), keep_records=True)
    sim.advance(DT)
    due = sim.submit((1.0, 1.0), 0.0, arrival_time=DT, sequence=0)  # due 1 ms, now 4 ms
    assert due == pytest.approx(0.001)
    assert sim.u == (1.0, 1.0) and sim.counts["late"] == 1
    record = sim.pop_records()[0]
    assert record.outcome == LATE and record.time == pytest.approx(DT)


def test_out_of_order_commands_apply_in_due_order_and_an_older_one_is_superseded():
    sim = _simulator(actuation=OnArrival(), keep_records=True)
    # sample 1's command arrives before sample 0's: both queued, applied by their arrival
    sim.submit((1.0, 0.0), DT, arrival_time=0.002, sequence=1)
    sim.submit((2.0, 0.0), 0.0, arrival_time=0.003, sequence=0)
    sim.advance(DT)
    records = sim.pop_records()
    assert [(r.sequence, r.outcome) for r in records] == [(1, APPLIED), (0, DROPPED)]
    assert records[1].reason == "superseded" and sim.counts["superseded"] == 1
    assert sim.u == (1.0, 0.0)  # the newer sample's command stays in force
    pieces = [((0.0, 0.0), 0.002), ((1.0, 0.0), 0.001), ((1.0, 0.0), 0.001)]
    assert np.array_equal(sim.z, _direct(pieces))


def test_queued_commands_interleave_with_the_span():
    sim = _simulator(actuation=Replayed({0: 0.001, 1: 0.0025, 2: 0.0031}))
    for k in range(3):
        sim.submit((float(k + 1), 0.0), 0.0, sequence=k)
    assert sim.pending == 3
    sim.advance_to(DT)
    pieces = [((0.0, 0.0), 0.001), ((1.0, 0.0), 0.0015), ((2.0, 0.0), 0.0006),
              ((3.0, 0.0), 0.0009)]
    np.testing.assert_allclose(sim.z, _direct(pieces), rtol=0, atol=1e-14)
    assert sim.counts["applied"] == 3 and sim.counts["late"] == 0


def test_grid_switches_at_the_first_grid_point_at_or_after_the_due_time():
    grid = 0.001
    sim = _simulator(actuation=FixedDelay(0.0025), grid_step=grid, max_step=grid,
                     keep_records=True)
    sim.submit((1.0, -1.0), 0.0, arrival_time=0.0004, sequence=0)  # due 2.5 ms -> 3 ms
    sim.advance_to(0.0029)  # whole grid steps only: stops at 2 ms
    assert sim.t_ns == 2_000_000 and sim.u == (0.0, 0.0)
    sim.advance_to(0.005)
    assert sim.counts["grid_steps"] == 5
    record = sim.pop_records()[0]
    assert record.outcome == APPLIED and record.time == pytest.approx(0.003)
    _, dynamics, _, z0 = _arm()
    integrator = PlantIntegrator(dynamics, grid)
    z = z0.copy()
    for k in range(5):
        z = integrator.advance(z, (0.0, 0.0) if k < 3 else (1.0, -1.0), grid)
    assert np.array_equal(sim.z, z)
    # due exactly on the current grid point: on time; due before it: late
    sim.submit((2.0, 2.0), 0.0045, arrival_time=0.005, sequence=1)  # due 7 ms
    sim.submit((3.0, 3.0), 0.0050, arrival_time=0.005, sequence=2)  # due 7.5 ms -> 8 ms
    sim.advance_to(0.007)
    assert sim.u == (2.0, 2.0) and sim.pending == 1
    sim.advance_to(0.009)
    assert sim.u == (3.0, 3.0)
    sim.submit((4.0, 4.0), 0.0052, arrival_time=0.009, sequence=3)  # due 7.7 ms -> 8: passed
    assert sim.u == (4.0, 4.0) and sim.counts["late"] == 1
    with pytest.raises(ValueError, match="grid"):
        sim.reset(z0, t=0.0005)


def test_on_arrival_on_the_grid():
    sim = _simulator(actuation=OnArrival(), grid_step=0.001, max_step=0.001)
    sim.advance_to(0.002)
    sim.submit((1.0, 1.0), 0.0, arrival_time=0.0023, sequence=0)
    assert sim.u == (0.0, 0.0)  # acts at 3 ms, the next grid point
    sim.advance_to(0.003)
    assert sim.u == (1.0, 1.0) and sim.counts["late"] == 0


def test_the_continuous_law_is_the_scheme_stepped_with_the_law_inside():
    _, dynamics, step, z0 = _arm()
    sim = _simulator()

    def law(s):
        return (-2.0 * s[0] - s[2], -2.0 * (s[1] - 1.0) - s[3])

    assert sim.advance_with_law(DT, law)
    integrator = PlantIntegrator(dynamics, min(DT, step))
    count, h = integrator.steps_for(DT)
    scheme = integrator.scheme(h)
    z = z0.copy()
    for _ in range(count):
        z = scheme.step(z, lambda s: dynamics.forcing(s, law(s)))
    assert np.array_equal(sim.z, z) and sim.t == DT


def test_divergence_rule():
    case, dynamics, _, z0 = _arm()
    n = dynamics.n
    length = float(case.model().length)
    rule = DivergenceRule(length, (0.5, 0.7))
    z = z0.copy()
    z[0], z[1] = 0.5, 0.7
    assert rule.reason(z, n) is None
    bad = z.copy()
    bad[3 + n] = 2.5 * length
    assert rule.reason(bad, n).startswith("tip deflection")
    bad = z.copy()
    bad[1] = 0.7 + math.radians(91.0)
    assert rule.reason(bad, n) == "joint angle error above 90 deg"
    bad = z.copy()
    bad[5] = math.nan
    assert rule.reason(bad, n) == "non-finite state"
    wide = DivergenceRule(length, joint_limit=math.radians(180.0))  # no targets: no error check
    bad = z.copy()
    bad[0] = math.radians(179.0)
    assert wide.reason(bad, n) is None
    bad[0] = math.radians(181.0)
    assert "beyond 180 deg" in wide.reason(bad, n)
    with pytest.raises(ValueError):
        DivergenceRule(length, deflection_fraction=0.0)


def test_divergence_stops_the_simulator_on_its_last_finite_state():
    case, dynamics, _, z0 = _arm()
    rule = DivergenceRule(float(case.model().length), deflection_fraction=0.01)
    sim = _simulator(divergence=rule)
    sim.submit((50.0, -50.0), 0.0)
    steps = 0
    while sim.advance(DT):
        steps += 1
        assert steps < 1000
    assert sim.diverged and sim.divergence["reason"].startswith("tip deflection")
    assert sim.divergence["time_s"] == pytest.approx((steps + 1) * DT)
    z, t = sim.z.copy(), sim.t
    assert not sim.advance(DT) and np.array_equal(sim.z, z) and sim.t == t
    assert np.all(np.isfinite(sim.z))


def test_reset_clears_commands_and_divergence():
    _, _, _, z0 = _arm()
    sim = _simulator(actuation=FixedDelay(0.01))
    sim.submit((1.0, 1.0), 0.0)
    sim.advance(DT)
    sim.reset(z0)
    assert sim.t == 0.0 and sim.pending == 0 and sim.u == (0.0, 0.0)
    assert np.array_equal(sim.z, z0) and sim.divergence is None
    assert isinstance(_simulator().actuation, ZeroOrderHold)
