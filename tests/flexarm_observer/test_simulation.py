"""The offline closed loop (sampled and unified), its outputs, and the stability analysis."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexarm_bringup.cases import load_case
from flexarm_observer.config import LoopVariant
from flexarm_observer.controller import COARSE, FINE, ControllerDesign
from flexarm_observer.simulation import settling_time, simulate
from flexarm_observer.stability import (
    continuous_loop_matrix,
    find_critical_sample_period,
    growth_rate,
    loop_matrix,
    plant_linear_model,
    scan_linear,
    spectral_radius,
    stability_report,
)
from flexarm_observer.unified import UnifiedLoop

SUMMARY_KEYS = {
    "case",
    "sample_period_s",
    "converged",
    "diverged",
    "settling_time_s",
    "switch_time_s",
    "final_tip_error_m",
    "final_state",
    "samples",
    "wall_time_s",
}


@cache
def _design(name: str, variant: str = "standard") -> ControllerDesign:
    arm_case, params = load_case(name)
    return ControllerDesign.from_case(arm_case, replace(params, variant=LoopVariant(variant)))


def test_fig8_sampled_at_4ms_converges():
    result = simulate(load_case("fig8")[0], sample_period=0.004, duration=30.0,
                      design=_design("fig8"))
    print(
        f"\nfig8 dt=4 ms: settling {result.settling_time_s:.3f} s, "
        f"switch {result.switch_time_s:.3f} s, "
        f"final tip error {result.final_tip_error_m:.2e} m, wall {result.wall_time_s:.2f} s"
    )
    assert result.converged and not result.diverged
    assert result.sample_period == 0.004 and result.samples == 7500
    assert 2.0 < result.switch_time_s < 2.6
    assert result.final_tip_error_m < 0.01
    assert abs(result.theta_tip[-1] - math.radians(45)) < math.radians(0.1)
    assert abs(result.phi[-1] - result.joint_targets[1]) < math.radians(0.1)


def test_missed_samples_hold_the_last_command_and_the_loop_still_settles():
    """Lost measurements (the plant holds the last command; the controller is told how many
    periods passed) in coarse and in fine control: the estimate stays on the plant's time, so
    Fig 8 at 4 ms settles close to the undisturbed run."""
    dt = 0.004
    clean = simulate(*load_case("fig8"), sample_period=dt, duration=9.0)
    every_7th = simulate(*load_case("fig8"), sample_period=dt, duration=9.0,
                         missed_samples=range(7, 2250, 7))
    bursts = simulate(*load_case("fig8"), sample_period=dt, duration=9.0,
                      missed_samples=[*range(150, 186), *range(625, 635)])
    for run in (every_7th, bursts):
        assert run.converged and not run.diverged
        assert run.samples < clean.samples
        assert run.settling_time_s == pytest.approx(clean.settling_time_s, rel=0.10)
    # the commands held over a missed sample are the previous ones
    np.testing.assert_array_equal(every_7th.u[7], every_7th.u[6])


def test_delay_compensated_loop():
    """delay_compensated: with no delay it is the standard loop exactly; with the plant applying
    each command 4 ms after its sample it settles Fig 8 at 4 ms, and at 8 ms where the
    uncompensated one-sample delay (delay_u, critical 5.5 ms) diverges."""
    case, params = load_case("fig8")
    dt = 0.004
    standard = simulate(case, controller_params=params, sample_period=dt, duration=3.0)
    none = simulate(case, sample_period=dt, duration=3.0, controller_params=replace(
        params, variant=LoopVariant.DELAY_COMPENSATED, actuation_delay=0.0))
    np.testing.assert_array_equal(none.u, standard.u)
    np.testing.assert_array_equal(none.theta, standard.theta)
    compensated = replace(params, variant=LoopVariant.DELAY_COMPENSATED, actuation_delay=0.004)
    for period in (0.004, 0.008):
        run = simulate(case, controller_params=compensated, sample_period=period, duration=9.0)
        assert run.converged and not run.diverged, period
        assert run.final_tip_error_m < 0.01
    delayed = simulate(case, controller_params=replace(params, variant=LoopVariant.DELAY_U),
                       sample_period=0.008, duration=9.0)
    assert delayed.diverged


def test_runs_are_bit_identical():
    kwargs = dict(sample_period=0.01, duration=12.0, design=_design("fig10"))
    a = simulate(load_case("fig10")[0], **kwargs)
    b = simulate(load_case("fig10")[0], **kwargs)
    for field in (
        "t",
        "theta",
        "phi",
        "theta_dot",
        "phi_dot",
        "theta_tip",
        "phi_tip",
        "tip",
        "u",
        "mode",
    ):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    sa, sb = a.summary_dict(), b.summary_dict()
    sa.pop("wall_time_s"), sb.pop("wall_time_s")
    assert sa == sb
    u1 = simulate(load_case("fig10")[0], unified=True, duration=1.0, design=_design("fig10"))
    u2 = simulate(load_case("fig10")[0], unified=True, duration=1.0, design=_design("fig10"))
    assert np.array_equal(u1.tip, u2.tip) and np.array_equal(u1.u, u2.u)


def _reference(loop: UnifiedLoop, zp, ze, duration: float):
    """The same continuous loop by DOP853, the switch (70) as a terminal event."""
    design = loop.design
    eq, e = design.equilibrium, design.params.switch_threshold

    def excess(_t, w):
        th, ph, _, _ = loop.estimator_angles(w, COARSE)
        return max(abs(th - eq.theta) - e, abs(ph - eq.phi) - e)

    excess.terminal, excess.direction = True, -1
    w0 = loop.initial_state(zp, ze)
    first = solve_ivp(
        lambda t, w: loop.rhs(w, COARSE),
        (0.0, duration),
        w0,
        method="DOP853",
        rtol=1e-11,
        atol=1e-13,
        events=excess,
        dense_output=True,
    )
    t1 = float(first.t_events[0][0])
    second = solve_ivp(
        lambda t, w: loop.rhs(w, FINE),
        (t1, duration),
        loop.to_fine(first.y_events[0][0]),
        method="DOP853",
        rtol=1e-11,
        atol=1e-13,
        dense_output=True,
    )
    return t1, lambda t: loop.plant_state(first.sol(t) if t <= t1 else second.sol(t))


def test_unified_loop_agrees_with_solve_ivp():
    arm_case, _ = load_case("fig8")
    arm_case = replace(arm_case, initial_theta=math.radians(38.0), initial_phi=math.radians(42.0))
    design = _design("fig8")
    loop = UnifiedLoop(design)
    zp = arm_case.initial_state(loop.plant_dynamics)
    ze = arm_case.initial_state(design.observer_dynamics)
    run = loop.run(zp, ze, 1.0)
    t1, at = _reference(loop, zp, ze, 1.0)
    assert 0.2 < t1 < 0.6  # coarse, switch and fine control are all covered
    assert run["switch_time"] == pytest.approx(t1, abs=1e-7)
    dyn = loop.plant_dynamics
    err = max(
        np.linalg.norm(dyn.tip_position(at(t)) - dyn.tip_position(z))
        for t, z in zip(run["t"], run["z"])
    )
    print(
        f"\nunified (ETDRK4, h = {loop.step * 1e3:g} ms) vs DOP853: max tip error {err:.2e} m, "
        f"switch {run['switch_time']:.9f} vs {t1:.9f} s"
    )
    assert err < 2e-4  # measured 4.0e-5 m at h = 2.5 ms, 2.7e-6 at 1.25 ms (4th order)
    assert list(run["mode"][:3]) == [0, 0, 0] and run["mode"][-1] == 1


def test_summary_and_outputs(tmp_path):
    result = simulate(load_case("fig10")[0], sample_period=0.01, duration=3.0,
                      design=_design("fig10"))
    summary = result.summary_dict()
    assert set(summary) == SUMMARY_KEYS
    assert set(summary["final_state"]) == {"theta", "phi", "theta_dot", "phi_dot", "tip"}
    assert len(summary["final_state"]["tip"]) == 3
    assert summary["sample_period_s"] == 0.01 and summary["samples"] == 300
    json.dumps(summary)  # JSON-serialisable
    assert summary["converged"] is False and summary["settling_time_s"] is None  # 3 s is too short
    paths = result.save(tmp_path)
    for kind in ("csv", "npz", "png", "json"):
        assert paths[kind].is_file() and paths[kind].stat().st_size > 0
    header = paths["csv"].read_text().splitlines()[0]
    assert header.startswith("t_s,theta_deg,phi_deg,theta_tip_deg,phi_tip_deg,tip_x_m")
    data = np.load(paths["npz"])
    assert np.array_equal(data["tip"], result.tip)
    unified = simulate(load_case("fig10")[0], unified=True, duration=0.5,
                       design=_design("fig10"))
    assert unified.summary_dict()["sample_period_s"] is None


def test_divergence_is_detected_and_stops_the_run():
    result = simulate(
        load_case("fig8")[0], sample_period=0.01, duration=30.0,
        design=_design("fig8", "delay_u_delta"),
    )
    assert result.diverged and not result.converged
    assert result.settling_time_s is None and result.divergence_reason
    assert result.t[-1] < 30.0


def test_settling_time_definition():
    t = np.linspace(0.0, 10.0, 1001)
    target = (0.5, 0.7)
    band = math.radians(0.1)
    theta = target[0] + 2 * band * np.exp(-t)  # leaves the band for the last time at ln 2
    phi = np.full_like(t, target[1])
    assert settling_time(t, theta, phi, target) == pytest.approx(math.log(2.0), abs=1e-4)
    assert settling_time(t, np.full_like(t, target[0]), phi, target) == 0.0
    growing = target[0] + 2 * band * np.sin(t) * t
    assert settling_time(t, growing, phi, target) is None
    late = target[0] + 2 * band * (t < 9.5)  # inside only for the last 0.5 s (< 1 s dwell)
    assert settling_time(t, late, phi, target) is None


def test_linear_sampled_loop_tends_to_the_continuous_loop():
    design = _design("fig10")
    plant = plant_linear_model(design, damping=0.002)
    cont = max(
        np.linalg.eigvals(continuous_loop_matrix(plant, design, k)).real.max() for k in (0, 1)
    )
    assert cont == pytest.approx(-0.1001, abs=5e-4)  # docs/model.md §11, Fig 10, beta = 0.002
    rho = spectral_radius(plant, design, 1e-4)[0]
    assert growth_rate(rho, 1e-4) == pytest.approx(cont, abs=1e-3)
    from flexarm_observer.loops import loop_for

    sizes = {v: loop_matrix(plant, design, 0, 0.01, v).shape[0] for v in LoopVariant
             if loop_for(v).has_linear_loop}
    assert set(LoopVariant) - set(sizes) == {LoopVariant.DELAY_COMPENSATED,
                                             LoopVariant.INSTANT_CORRECTED,
                                             LoopVariant.INSTANT_PREDICTED}
    for variant in set(LoopVariant) - set(sizes):
        with pytest.raises(ValueError, match=f"no {variant.value} loop"):
            loop_matrix(plant, design, 0, 0.01, variant)
    base = plant.size + design.linear.size
    assert sizes[LoopVariant.STANDARD] == base and sizes[LoopVariant.DELAY_U] == base + 1
    assert sizes[LoopVariant.DELAY_U_DELTA] == base + 2
    # the paper's critical dt: beta = 0 (the case file's default is the steel 0.002)
    scan = scan_linear(design, np.arange(0.040, 0.0431, 0.0001), damping=0.0)  # ~0.3 ms wide
    assert scan.critical_sample_period == pytest.approx(0.04164, abs=2e-4)
    assert scan.crossings[0]["direction"] == "unstable"


def test_stability_report_format(tmp_path):
    report = stability_report("fig10", (0.0410, 0.0425, 0.0001), design=_design("fig10"),
                              damping=0.0)  # the paper's critical dt: beta = 0
    out = report.to_dict()
    assert {"case", "critical_sample_period_s", "scan"} <= set(out)
    assert out["case"] == "fig10" and len(out["scan"]) == 16
    assert all(len(row) == 2 for row in out["scan"])
    assert out["critical_sample_period_s"] == pytest.approx(0.04164, abs=1e-4)
    assert [c["direction"] for c in out["crossings"][:2]] == ["unstable", "stable"]
    json.dumps(out)
    report.plot(tmp_path / "scan.png")
    assert (tmp_path / "scan.png").stat().st_size > 0
    with pytest.raises(ValueError):
        stability_report("fig10", (0.02, 0.01, 0.001), design=_design("fig10"))


def test_nonlinear_bisection_brackets_the_failure():
    result = find_critical_sample_period(
        *load_case("fig8"), variant="delay_u_delta", grid=(2e-3, 8e-3), tolerance=1e-3,
        duration=12.0,
    )
    assert result.last_converged is not None and result.first_failed == 8e-3
    assert result.last_converged < result.critical_sample_period <= result.last_converged + 1e-3
    assert result.runs == len(result.scan) >= 3
    assert set(result.to_dict()) >= {"case", "variant", "critical_sample_period_s", "scan"}


@pytest.mark.parametrize("seed", (0, 1, 2))
def test_on_arrival_two_point_jitter_diverges_standard_and_converges_instant_corrected(seed):
    """Fig 8 at 4 ms, each command applied 0 or 1 ms after its sample (P = 1/2, on the 0.1 ms
    grid, the jitter map's seeds): the standard loop diverges after the switch, the loop told
    the application instants one sample later converges (docs/timing.md)."""
    from flexarm_observer.boundary import DelaySampler
    from flexarm_plant.actuation import RandomDelay

    case, params = load_case("fig8")
    sampler = DelaySampler("bernoulli", jitter=0.001, probability=0.5, quantum=1e-4)
    runs = {v: simulate(case, params, sample_period=0.004, duration=12.0, variant=v,
                        actuation=RandomDelay(sampler, seed))
            for v in ("standard", "instant_corrected")}
    assert runs["standard"].diverged and not runs["standard"].converged
    assert runs["instant_corrected"].converged and not runs["instant_corrected"].diverged
    assert runs["instant_corrected"].settling_time_s < 6.0
