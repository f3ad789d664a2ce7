"""The window-aware search of the critical sample period (flexarm_observer.boundary)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from flexarm_bringup.cases import load_case
from flexarm_observer.boundary import (
    DelaySampler,
    LinearWindow,
    find_boundary,
    linear_windows,
    search_boundary,
)
from flexarm_observer.controller import ControllerDesign
from flexarm_observer.simulation import simulate
from flexarm_observer.stability import (
    GROWTH_THRESHOLD,
    find_critical_sample_period,
    growth_rate,
    plant_linear_model,
    spectral_radius,
)


def _paper_case(case: str):
    """The case file's arm at the paper's beta = 0 (the case files default to the steel 0.002):
    the critical dt and windows here are the paper's (docs/timing.md)."""
    arm_case, params = load_case(case)
    return replace(arm_case, arm=replace(arm_case.arm, damping_ratio=0.0)), params


FIG10 = _paper_case("fig10")


def _design(case: str) -> ControllerDesign:
    return ControllerDesign.from_case(*_paper_case(case))


def test_linear_windows_of_fig10_are_bracketed_and_their_worst_points_are_inside():
    design = _design("fig10")
    windows, dts, growth = linear_windows(design, 0.038, 0.046, step=5e-5)
    assert len(dts) == len(growth) == 161
    assert len(windows) == 2
    plant = plant_linear_model(design)

    def sigma(dt):
        return growth_rate(spectral_radius(plant, design, dt)[0], dt)

    for w in windows:
        assert w.start_s < w.worst_s < w.end_s
        # the edges are threshold crossings, the worst point is above every scanned point inside
        assert sigma(w.start_s) == pytest.approx(GROWTH_THRESHOLD, abs=2e-3)
        assert sigma(w.end_s) == pytest.approx(GROWTH_THRESHOLD, abs=2e-3)
        inside = growth[(dts > w.start_s) & (dts < w.end_s)]
        assert w.worst_growth_1_s >= inside.max() > GROWTH_THRESHOLD
        assert sigma(w.worst_s) == pytest.approx(w.worst_growth_1_s, rel=1e-9)
    assert windows[0].start_s == pytest.approx(0.04164, abs=1e-4)


def test_an_open_window_at_the_end_of_the_scan_has_no_end():
    windows, _, _ = linear_windows(_design("fig8"), 0.019, 0.0215, step=5e-5)
    assert windows[-1].end_s is None and windows[-1].start_s < 0.0215


def _toy_runner(failing):
    calls = []

    def run(dt):
        calls.append(dt)
        return {"ok": not failing(dt)}

    return run, calls


def test_search_finds_a_narrow_window_that_the_grid_skips():
    # fails in [13.30, 13.40] ms and from 20 ms on: the grid alone would report 20 ms
    def failing(dt):
        return 0.01330 <= dt <= 0.01340 or dt >= 0.020

    run, _ = _toy_runner(failing)
    grid = (0.010, 0.015, 0.020, 0.030)
    coarse, *_ = search_boundary(lambda d: d, run, grid=grid, tolerance=1e-5)
    assert 0.015 < coarse <= 0.020 and coarse == pytest.approx(0.020, abs=1e-5)
    window = LinearWindow(0.0132, 0.0135, 0.01335, 1.0)
    critical, (lo, hi), first, points, runs = search_boundary(
        lambda d: d, run, grid=grid, windows=[window], tolerance=1e-5)
    assert first == pytest.approx(0.01335)
    assert hi == critical and lo < hi <= lo + 1e-5
    assert not failing(lo) and failing(hi)
    assert critical == pytest.approx(0.01330, abs=1e-5)
    assert runs == len(points)
    assert [p["dt_s"] for p in points] == sorted(p["dt_s"] for p in points)
    assert {p["role"] for p in points} == {"grid", "window_worst", "refine"}


@pytest.mark.parametrize("batch", [1, 3])
def test_k_section_brackets_the_first_failure(batch):
    edge = 0.0123456

    def failing(dt):
        return dt >= edge

    run, calls = _toy_runner(failing)
    critical, (lo, hi), *_ = search_boundary(lambda d: d, run, grid=(0.01, 0.02), batch=batch,
                                             tolerance=1e-6)
    assert lo < edge <= hi and hi - lo <= 1e-6 and critical == hi
    # a k-section narrows by (batch + 1) per round
    rounds = math.ceil(math.log(0.01 / 1e-6) / math.log(batch + 1))
    assert len(calls) <= 2 + batch * rounds


def test_exhaustive_runs_every_grid_point_and_stops_otherwise():
    run, calls = _toy_runner(lambda dt: dt >= 0.015)
    search_boundary(lambda d: d, run, grid=(0.01, 0.02, 0.03, 0.04), tolerance=1.0)
    assert sorted(calls) == [0.01, 0.02]
    run, calls = _toy_runner(lambda dt: dt >= 0.015)
    search_boundary(lambda d: d, run, grid=(0.01, 0.02, 0.03, 0.04), tolerance=1.0,
                    exhaustive=True)
    assert sorted(calls) == [0.01, 0.02, 0.03, 0.04]


def test_nothing_fails_gives_no_critical():
    run, _ = _toy_runner(lambda dt: False)
    critical, bracket, first, points, _ = search_boundary(lambda d: d, run, grid=(0.01, 0.02))
    assert critical is None and first is None and bracket == (0.02, None)


@pytest.mark.slow
def test_fig10_fails_below_42_ms():
    """The coarse grid (30, 50 ms) converges at both ends; the linear window at 41.6-41.9 ms
    is where the nonlinear loop fails."""
    result = find_critical_sample_period(*FIG10, grid=(0.03, 0.05), tolerance=1e-4,
                                         duration=40.0)
    assert result.critical_sample_period is not None
    assert 0.0416 < result.critical_sample_period < 0.042
    assert result.last_converged < result.critical_sample_period
    assert result.critical_sample_period - result.last_converged <= 1e-4
    by_dt = {p["dt_s"]: p for p in result.scan}
    assert by_dt[0.03]["converged"] and not by_dt[result.critical_sample_period]["converged"]
    assert any(p["role"] == "window_worst" and not p["converged"] for p in result.scan)
    assert result.runs == len(result.scan)
    # the grid's other end converges: a search on the grid alone finds no failure
    assert simulate(*FIG10, sample_period=0.05, duration=40.0).converged


@pytest.mark.slow
def test_find_boundary_records_linear_growth_and_windows():
    result = find_boundary(FIG10[0], controller_params=FIG10[1], grid=(0.041, 0.0425),
                           tolerance=2e-4, duration=40.0, linear_step=5e-5)
    data = result.to_dict()
    assert data["linear_windows"] and data["linear_critical_s"] == pytest.approx(0.04164,
                                                                                 abs=1e-4)
    assert all("linear_growth_1_s" in p for p in data["points"])
    lo, hi = data["bracket_s"]
    assert lo < hi == data["critical_sample_period_s"] < 0.042


@pytest.mark.parametrize("kind", ["uniform", "exponential", "bernoulli", "empirical"])
def test_delay_sampler_draws_within_its_support(kind):
    sampler = DelaySampler(kind, base=0.001, jitter=0.002, probability=0.25,
                           samples=(0.0005, 0.0015, 0.003), floor=0.0008)
    rng = np.random.default_rng(3)
    draws = np.array([sampler(rng) for _ in range(4000)])
    assert draws.min() >= 0.0008
    if kind == "uniform":
        assert draws.max() <= 0.003 and draws.mean() == pytest.approx(0.002, abs=1e-4)
    elif kind == "bernoulli":
        assert set(np.round(draws, 9)) == {0.001, 0.003}
        assert np.mean(draws > 0.002) == pytest.approx(0.25, abs=0.03)
    elif kind == "empirical":
        assert set(np.round(draws, 9)) == {0.0008, 0.0015, 0.003}
    else:
        assert draws.mean() == pytest.approx(sampler.mean(), rel=0.05)


def test_delay_sampler_rejects_bad_input():
    with pytest.raises(ValueError):
        DelaySampler("normal")
    with pytest.raises(ValueError):
        DelaySampler("empirical")
    with pytest.raises(ValueError):
        DelaySampler("uniform", jitter=-1.0)


def test_a_fixed_delay_point_tells_the_observer_the_delay():
    """``delay:S`` offline: the plant applies each command S late and the observer's loop
    models S (the delay_compensated loop), exactly as ``simulate(actuation_delay=S)``."""
    from dataclasses import replace

    from flexarm_observer.boundary import PointSpec, run_point
    from flexarm_observer.config import LoopVariant
    from flexarm_plant.actuation import FixedDelay

    arm_case, params = load_case("fig8")
    point = run_point(PointSpec(arm_case, 0.004, 8.0, variant="delay_compensated",
                                actuation="delay:0.012"))
    params = replace(params, variant=LoopVariant.DELAY_COMPENSATED, actuation_delay=0.012)
    reference = simulate(arm_case, params, sample_period=0.004, duration=8.0,
                         actuation=FixedDelay(0.012))
    assert point["converged"] and reference.converged
    assert point["settling_time_s"] == reference.settling_time_s
