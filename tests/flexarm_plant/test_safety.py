"""The plant's safety rules: watchdog, plausible input, and the brake (in the simulator too)."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest

from flexarm_bringup.cases import node_parameters
from flexarm_plant.actuation import FixedDelay
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.safety import (
    CommandWatchdog,
    InputLimits,
    PublishedMeasurements,
    brake_command,
    default_watchdog_timeout,
)
from flexarm_plant.simulator import DROPPED, DivergenceRule, PlantSimulator

GRID = 0.001


def test_watchdog_expires_once_after_the_timeout_without_a_valid_command():
    assert default_watchdog_timeout(0.012, 0.004) == 0.05  # the floor above the VM's stalls
    assert default_watchdog_timeout(0.012, 0.02) == pytest.approx(0.072)
    dog = CommandWatchdog(default_watchdog_timeout(0.012, 0.004, floor=0.0))
    assert dog.timeout == pytest.approx(0.024)
    assert not dog.expired(100.0)  # not armed: never
    dog.arm(1.0)
    assert not dog.expired(1.0239)  # the first command may take the whole timeout
    for k in range(1, 100):  # a command every 4 ms keeps it quiet
        dog.feed(1.0 + 0.004 * k)
        assert not dog.expired(1.0 + 0.004 * k + 0.003)
    last = 1.0 + 0.004 * 99
    dog.feed(last - 0.1)  # an older feed does not move it back
    assert dog.silence(last + 0.01) == pytest.approx(0.01)
    assert not dog.expired(last + 0.0239)
    assert dog.expired(last + 0.0241)
    assert not dog.expired(last + 1.0)  # reported once, then disarmed
    assert dog.expiries == 1 and not dog.armed
    dog.arm(5.0, timeout=0.5)
    assert dog.timeout == 0.5 and not dog.expired(5.4) and dog.expired(5.6)
    dog.arm(10.0, timeout=0.05, first_timeout=0.5)  # the first command gets longer
    assert not dog.expired(10.45)
    dog.feed(10.45)
    assert not dog.expired(10.49) and dog.expired(10.51)
    with pytest.raises(ValueError):
        CommandWatchdog(0.0)


def test_input_limits_clamp_and_refuse():
    limits = InputLimits(acceleration_limit=100.0, actuation_delay=0.012, due_margin=0.002,
                         max_lateness=0.03)
    ok = limits.screen((10.0, -20.0), due=1.012, now=1.0)
    assert ok.u == (10.0, -20.0) and not ok.clamped and ok.refused is None
    clamped = limits.screen((1e30, -150.0), due=1.0, now=1.0)
    assert clamped.u == (100.0, -100.0) and clamped.clamped and clamped.refused is None
    assert "ahead" in limits.screen((1.0, 1.0), due=3.0, now=1.0).refused  # stamped 2 s ahead
    assert limits.screen((1.0, 1.0), due=1.0139, now=1.0).refused is None  # within the margin
    assert "stale" in limits.screen((1.0, 1.0), due=0.9, now=1.0).refused
    assert limits.screen((1.0, 1.0), due=0.975, now=1.0).refused is None  # late, not stale
    assert limits.screen((math.nan, 1.0), due=1.0, now=1.0).refused == "non-finite acceleration"
    assert limits.screen((1.0, math.inf), due=1.0, now=1.0).refused == "non-finite acceleration"


def test_brake_command_is_bounded_and_does_not_overshoot():
    assert brake_command(2.0, -0.5, 10.0, 0.001) == (-10.0, 10.0)  # bounded
    assert brake_command(0.004, -0.002, 10.0, 0.001) == (-4.0, 2.0)  # stops within this step
    assert brake_command(0.0, 0.0, 10.0, 0.001) == (0.0, 0.0)


@cache
def _arm():
    case = arm_case_from_parameters(node_parameters("fig8", "plant"))
    eq = case.equilibrium()
    dynamics = ArmDynamics(case.model(), eq.slide)
    return case, eq, dynamics, case.initial_state(dynamics)


def _moving_simulator(**kw):
    _, _, dynamics, z0 = _arm()
    sim = PlantSimulator(dynamics, z0, GRID, FixedDelay(0.0), grid_step=GRID, keep_records=True,
                         **kw)
    sim.submit((4.0, -3.0), 0.0)
    sim.advance_to(0.25)  # joints at 1 and -0.75 rad/s
    return sim


def test_the_brake_brings_both_joints_to_rest_with_bounded_deceleration():
    sim = _moving_simulator()
    assert sim.z[2] == pytest.approx(1.0) and sim.z[3] == pytest.approx(-0.75)
    sim.submit((1.0, 1.0), 0.3)  # queued, due later
    sim.brake(5.0, "watchdog")
    dropped = sim.pop_records()[-1]
    assert dropped.outcome == DROPPED and dropped.reason == "watchdog" and sim.pending == 0
    rates = []
    for _ in range(300):
        rates.append((sim.z[2], sim.z[3]))
        assert sim.advance(GRID)
        assert abs(sim.u[0]) <= 5.0 and abs(sim.u[1]) <= 5.0
    rates = np.array(rates)
    steps = np.abs(np.diff(rates, axis=0))
    assert steps.max() <= 5.0 * GRID + 1e-12  # the deceleration bound
    assert sim.at_rest
    assert np.all(np.abs(rates[:, 0]) <= 1.0 + 1e-12)  # monotone towards rest, no overshoot
    assert np.all(np.diff(np.abs(rates[:, 0])) <= 1e-12)
    # stops at 1 / 5 = 0.2 s (theta) and 0.15 s (phi)
    assert np.argmax(np.abs(rates[:, 0]) < 1e-9) == pytest.approx(200, abs=1)
    sim.submit((9.0, 9.0), sim.t)  # refused while braking
    assert sim.pop_records()[-1].outcome == DROPPED and sim.u != (9.0, 9.0)
    sim.release_brake()
    sim.submit((2.0, 0.0), sim.t)
    assert sim.u == (2.0, 0.0)


def test_braking_without_a_grid_is_stepwise_too():
    _, _, dynamics, z0 = _arm()
    sim = PlantSimulator(dynamics, z0, 0.005)
    sim.submit((4.0, 0.0), 0.0)
    sim.advance(0.25)
    sim.brake(2.0)
    sim.advance(0.6)  # 1 rad/s at 2 rad/s^2: at rest after 0.5 s
    assert sim.at_rest and sim.t == pytest.approx(0.85)


def test_a_diverged_arm_is_braked_instead_of_integrated_on():
    case, eq, dynamics, z0 = _arm()
    rule = DivergenceRule(float(case.model().length), (eq.theta, eq.phi),
                          joint_error_limit=math.radians(10.0))
    sim = _moving_simulator(divergence=rule)
    assert sim.diverged and sim.stopped  # phi left the 10 deg band around phi^f
    t = sim.t
    assert not sim.advance(GRID) and sim.t == t  # stopped: nothing integrates
    sim.brake(5.0, "diverged")
    assert not sim.stopped
    assert sim.advance(0.5) and sim.at_rest
    assert sim.divergence["time_s"] == pytest.approx(t)  # the first divergence is kept
    assert np.all(np.isfinite(sim.z))


def test_a_braked_arm_far_out_of_bounds_stops_at_its_last_state_within():
    case, eq, dynamics, z0 = _arm()
    length = float(case.model().length)
    # the static sag (about 2 m) is beyond 0.001 l: divergent at once, and beyond 3 x that
    rule = DivergenceRule(length, deflection_fraction=0.001, hard_factor=3.0)
    sim = _moving_simulator(divergence=rule)
    assert sim.diverged
    z, t = sim.z.copy(), sim.t
    sim.brake(0.5)
    assert not sim.advance(GRID)
    assert "while braking" in sim.stop_reason and sim.stopped
    assert np.array_equal(sim.z, z) and sim.t == pytest.approx(t + GRID)
    wide = DivergenceRule(length, deflection_fraction=0.001, hard_factor=1e4)
    sim = _moving_simulator(divergence=wide)
    sim.brake(5.0)
    assert sim.advance(0.3) and sim.at_rest  # within the hard bound: braked to rest


def test_only_published_measurements_place_a_command():
    memory = PublishedMeasurements(capacity=3)
    for k in range(5):
        memory.add(k, 1_000_000_000 + k * 1_000_000, k * 1_000_000)
    assert len(memory) == 3
    assert memory.plant_ns(4, 1_004_000_000) == 4_000_000
    assert memory.plant_ns(4, 1_004_000_001) is None  # the right sequence, a forged stamp
    assert memory.plant_ns(4, 3_004_000_000) is None  # stamped 2 s ahead
    assert memory.plant_ns(1, 1_001_000_000) is None  # too old: forgotten
    assert memory.plant_ns(9, 0) is None  # never published
    memory.clear()
    assert memory.plant_ns(4, 1_004_000_000) is None
    with pytest.raises(ValueError):
        PublishedMeasurements(0)
