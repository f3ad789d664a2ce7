"""The controller object: parameters, exact discretisation, the sample, the switch, variants."""

from __future__ import annotations

import math
from dataclasses import FrozenInstanceError, replace
from functools import cache

import numpy as np
import pytest
from scipy.linalg import expm

from flexarm_bringup.cases import node_parameters
from flexarm_observer.config import (
    ControllerParameters,
    LoopVariant,
    controller_parameters_from,
)
from flexarm_observer.controller import (
    MAX_SAMPLE_PERIOD,
    Controller,
    ControllerDesign,
    ControlOutput,
)
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.integrator import PlantIntegrator


@cache
def _case(name: str):
    return (
        arm_case_from_parameters(node_parameters(name, "plant")),
        controller_parameters_from(node_parameters(name, "observer")),
    )


@cache
def _design(name: str, variant: str = "standard", nonlinear: bool = True) -> ControllerDesign:
    arm_case, params = _case(name)
    params = replace(params, variant=LoopVariant(variant), estimator_nonlinear_coarse=nonlinear)
    return ControllerDesign.from_case(arm_case, params)


# -- parameters --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ("fig6", "fig7", "fig8", "fig9", "fig10", "fig11", "fig12"))
def test_parameters_from_every_case_file(name):
    params = controller_parameters_from(node_parameters(name, "observer"))
    raw = node_parameters(name, "observer")
    assert params.observer_elements == raw["observer_elements"] == 4
    assert params.coarse_gains == tuple(float(x) for x in raw["coarse_gains"])
    assert params.switch_threshold == pytest.approx(math.radians(raw["switch_threshold_deg"]))
    assert params.sample_period == raw["sample_period"]
    assert params.unified is raw["unified"]
    assert params.variant is LoopVariant.STANDARD
    with pytest.raises(FrozenInstanceError):
        params.control_shift = 1.0  # type: ignore[misc]


def test_fig6_and_fig10_overrides():
    p6 = _case("fig6")[1]
    p10 = _case("fig10")[1]
    assert p6.coarse_gains == (60.0, 20.0) and p6.control_shift == 25.0
    assert (
        p10.coarse_gains == (10.0, 40.0)
        and p10.control_shift == 10.0
        and p10.observer_shift == 10.5
    )


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("observer_elements", 0),
        ("observer_elements", 2.5),
        ("coarse_gains", [1.0]),
        ("coarse_gains", [1.0, -2.0]),
        ("coarse_gains", "fast"),
        ("control_shift", -1.0),
        ("observer_shift", float("nan")),
        ("control_decay", -0.1),
        ("switch_threshold_deg", 0.0),
        ("estimator_nonlinear_coarse", "yes"),
        ("sample_period", 0),
        ("unified", 1),
        ("loop_variant", "sometimes"),
        ("fine_control", "no"),
    ],
)
def test_bad_parameter_names_its_key(key, value):
    raw = dict(node_parameters("fig8", "observer"))
    raw[key] = value
    with pytest.raises(ValueError, match=key):
        controller_parameters_from(raw)


def test_missing_keys_take_defaults_and_other_keys_are_ignored():
    assert controller_parameters_from({"length_in": 3.0}) == ControllerParameters()
    p = controller_parameters_from({"loop_variant": "delay_u", "switch_threshold_deg": 2.0})
    assert p.variant is LoopVariant.DELAY_U and p.switch_threshold == pytest.approx(
        math.radians(2.0)
    )


# -- exact discretisation ----------------------------------------------------------------------
@pytest.mark.parametrize("name", ("fig6", "fig8", "fig10"))
@pytest.mark.parametrize("dt", (1e-3, 4e-3, 1e-2))
def test_exact_discretisation_matches_expm_of_augmented(name, dt):
    design = _design(name)
    step = design.fine_step(dt)
    rng = np.random.default_rng(7)
    for k in (0, 1):
        m = design.fine_matrix[k]
        size = m.shape[0]
        b = (design.linear.B1, design.linear.B2)[k]
        l_ = design.observer_gain[k]
        for _ in range(3):
            alpha = rng.normal(size=size) * 1e-2
            u, delta = rng.normal(), rng.normal() * 1e-3
            aug = np.zeros((size + 1, size + 1))
            aug[:size, :size] = m
            aug[:size, size] = b * u + l_ * delta
            expected = (expm(aug * dt) @ np.append(alpha, 1.0))[:size]
            ours = step.phi[k] @ alpha + step.gamma_u[k] * u + step.gamma_delta[k] * delta
            assert np.abs(ours - expected).max() <= 1e-12 * max(1.0, np.abs(expected).max())


def test_exact_discretisation_matches_control_c2d():
    control = pytest.importorskip("control")
    design = _design("fig8")
    dt = 4e-3
    step = design.fine_step(dt)
    for k in (0, 1):
        m, g = design.fine_matrix[k], design.fine_inputs[k]
        sys_d = control.c2d(
            control.ss(m, g, np.eye(m.shape[0]), np.zeros(g.shape)), dt, method="zoh"
        )
        np.testing.assert_allclose(
            step.phi[k], sys_d.A, rtol=1e-10, atol=1e-12 * np.abs(sys_d.A).max()
        )
        np.testing.assert_allclose(
            step.gamma_u[k], sys_d.B[:, 0], rtol=1e-9, atol=1e-11 * np.abs(sys_d.B[:, 0]).max()
        )
        np.testing.assert_allclose(
            step.gamma_delta[k], sys_d.B[:, 1], rtol=1e-9, atol=1e-11 * np.abs(sys_d.B[:, 1]).max()
        )


def test_multi_period_step_is_the_longer_interval():
    design = _design("fig10")
    one = design.fine_step(0.01)
    two = design.fine_step(0.01, repeats=2)
    direct = design.fine_step(0.02)
    for k in (0, 1):
        np.testing.assert_allclose(two.phi[k], direct.phi[k], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(two.phi[k], one.phi[k] @ one.phi[k], rtol=1e-9, atol=1e-11)
    rk = design.fine_step(0.01, "rk4", repeats=2)
    rk1 = design.fine_step(0.01, "rk4")
    np.testing.assert_allclose(rk.phi[0], rk1.phi[0] @ rk1.phi[0], rtol=1e-12, atol=1e-13)


# -- the controller API ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad", (0.0, -1e-3, float("nan"), float("inf"), MAX_SAMPLE_PERIOD * 1.01, True, "1")
)
def test_set_sample_period_rejects(bad):
    controller = Controller(_design("fig10"), 0.01)
    with pytest.raises(ValueError):
        controller.set_sample_period(bad)
    assert controller.sample_period == 0.01  # unchanged
    with pytest.raises(ValueError):
        Controller(_design("fig10"), bad)


def test_set_sample_period_rediscretises():
    controller = Controller(_design("fig10"), 0.01)
    controller.set_sample_period(0.004)
    assert controller.sample_period == 0.004
    expected = _design("fig10").fine_step(0.004)
    np.testing.assert_array_equal(controller._loop.fine.step(1).phi[0], expected.phi[0])


def _closed_loop(controller: Controller, name: str, samples: int):
    arm_case, _ = _case(name)
    design = controller.design
    dyn = ArmDynamics(arm_case.model(), design.equilibrium.slide)
    integ = PlantIntegrator(dyn, min(controller.sample_period, design.estimator_max_step))
    z = arm_case.initial_state(dyn)
    outs, states = [], []
    for _ in range(samples):
        states.append(z.copy())
        out = controller.update(dyn.tip_position(z))
        outs.append(out)
        z = integ.advance(
            z, (out.theta_acceleration, out.phi_acceleration), controller.sample_period
        )
    return outs, states, dyn


def test_update_coarse_then_fine_and_the_estimator_tracks_the_joints():
    design = _design("fig8")
    dt = 0.01
    controller = Controller(design, dt)
    assert controller.mode == "coarse" and controller.time == 0.0 and controller.samples == 0
    outs, states, dyn = _closed_loop(controller, "fig8", 300)
    assert all(isinstance(o, ControlOutput) for o in outs)
    switched = [k for k, o in enumerate(outs) if o.switched]
    assert len(switched) == 1  # once, no switching back
    k1 = switched[0]
    assert all(o.mode == "coarse" for o in outs[:k1]) and all(o.mode == "fine" for o in outs[k1:])
    assert controller.switch_time == pytest.approx(k1 * dt)
    assert 2.0 < controller.switch_time < 2.6  # PD poles -1.03, -38.97 1/s (docs/model.md §10)
    # the switch condition (eq 70) holds on the joints at t_1 and not one sample earlier
    eq, e = design.equilibrium, design.params.switch_threshold
    z1, z0 = states[k1], states[k1 - 1]
    assert abs(z1[0] - eq.theta) <= e and abs(z1[1] - eq.phi) <= e
    assert abs(z0[0] - eq.theta) > e or abs(z0[1] - eq.phi) > e
    # coarse law (68)-(69) on theta-hat = theta (kinematic rows are exact for held u)
    c, d = design.params.coarse_gains
    for k in (0, 50, k1 - 1):
        z = states[k]
        assert outs[k].theta_acceleration == pytest.approx(
            c * (eq.theta - z[0]) - d * z[2], abs=1e-9
        )
        assert outs[k].phi_acceleration == pytest.approx(c * (eq.phi - z[1]) - d * z[3], abs=1e-9)
        np.testing.assert_allclose(outs[k].delta, design_delta(design, dyn, z), atol=1e-12)
    assert controller.samples == 300 and controller.time == pytest.approx(3.0)
    a1, a2 = controller.estimate
    assert a1.shape == (design.linear.size,) and a2.shape == (design.linear.size,)


def design_delta(design, dyn, z):
    from flexarm_observer.linear_model import measurement_delta

    return measurement_delta(dyn.tip_position(z), design.equilibrium, design.length)


def test_fine_sample_is_the_exact_step_and_u_is_minus_c_alpha():
    design = _design("fig10")
    dt = 0.01
    controller = Controller(design, dt)
    # start inside the threshold: the first sample switches
    eq = design.equilibrium
    controller.reset(eq.theta - 0.02, eq.phi + 0.03)
    arm_case, _ = _case("fig10")
    dyn = ArmDynamics(arm_case.model(), eq.slide)
    z = dyn.static_state(eq.theta - 0.02, eq.phi + 0.03)
    step = design.fine_step(dt)
    before = controller.estimate
    out = controller.update(dyn.tip_position(z))
    assert out.switched and out.mode == "fine" and controller.switch_time == 0.0
    # alpha-hat at the switch = the n-hat state in linear coordinates
    u = (-float(design.control_gain[0] @ before[0]), -float(design.control_gain[1] @ before[1]))
    assert out.theta_acceleration == pytest.approx(u[0], rel=1e-12, abs=1e-12)
    assert out.phi_acceleration == pytest.approx(u[1], rel=1e-12, abs=1e-12)
    after = controller.estimate
    for k in (0, 1):
        expected = (
            step.phi[k] @ before[k]
            + step.gamma_u[k] * u[k]
            + step.gamma_delta[k] * out.delta[k + 1]
        )
        np.testing.assert_allclose(after[k], expected, rtol=1e-13, atol=1e-15)
    # missed samples: periods = 3 (two missed): the estimator first runs on over 2 dt with the
    # last u and delta held (what the plant did), i.e. two more exact steps, then samples
    held = after
    for _ in range(2):
        held = tuple(step.phi[k] @ held[k] + step.gamma_u[k] * u[k]
                     + step.gamma_delta[k] * out.delta[k + 1] for k in (0, 1))
    z2 = dyn.static_state(eq.theta + 0.01, eq.phi - 0.02)
    out2 = controller.update(dyn.tip_position(z2), periods=3)
    u2 = (-float(design.control_gain[0] @ held[0]), -float(design.control_gain[1] @ held[1]))
    assert (out2.theta_acceleration, out2.phi_acceleration) == pytest.approx(u2, rel=1e-11)
    for k in (0, 1):
        expected = (step.phi[k] @ held[k] + step.gamma_u[k] * u2[k]
                    + step.gamma_delta[k] * out2.delta[k + 1])
        np.testing.assert_allclose(controller.estimate[k], expected, rtol=1e-11, atol=1e-13)
    assert controller.time == pytest.approx(4 * dt) and controller.samples == 2


def test_missed_samples_in_coarse_control_hold_the_last_input():
    """The open-loop coarse estimator runs on with the held command over the missed periods."""
    design = _design("fig8")
    dt = 0.004
    controller = Controller(design, dt)
    tip = (1.0, 2.0, 3.0)  # the coarse stage does not read the measurement
    out = controller.update(tip)
    integrator = PlantIntegrator(design.observer_dynamics, design.estimator_max_step)
    zhat = _case("fig8")[0].initial_state(design.observer_dynamics)
    u0 = (out.theta_acceleration, out.phi_acceleration)
    zhat = integrator.advance(zhat, u0, dt)
    zhat = integrator.advance(zhat, u0, 4 * dt)  # four missed samples: u0 held
    out = controller.update(tip, periods=5)
    u1 = design.coarse_law(*zhat[:4])
    assert (out.theta_acceleration, out.phi_acceleration) == pytest.approx(u1, rel=1e-9)
    np.testing.assert_allclose(controller.estimated_angles,
                               integrator.advance(zhat, u1, dt)[:4], rtol=1e-9, atol=1e-12)
    assert controller.time == pytest.approx(6 * dt)


@pytest.mark.parametrize("bad", ([0.0, 1.0], [0.0, 1.0, float("nan")], "tip", [[1.0, 2.0, 3.0]]))
def test_update_rejects_bad_tip(bad):
    controller = Controller(_design("fig10"), 0.01)
    with pytest.raises(ValueError):
        controller.update(bad)
    with pytest.raises(ValueError):
        controller.update([1.0, 2.0, 3.0], periods=0)


def test_reset_and_determinism():
    design = _design("fig8")
    c1, c2 = Controller(design, 0.005), Controller(design, 0.005)
    o1, _, _ = _closed_loop(c1, "fig8", 520)
    o2, _, _ = _closed_loop(c2, "fig8", 520)
    assert [(o.theta_acceleration, o.phi_acceleration, o.mode) for o in o1] == [
        (o.theta_acceleration, o.phi_acceleration, o.mode) for o in o2
    ]
    c1.reset(0.0, math.pi / 2)
    assert c1.mode == "coarse" and c1.samples == 0 and c1.time == 0.0 and c1.switch_time is None
    o3, _, _ = _closed_loop(c1, "fig8", 520)
    assert [o.theta_acceleration for o in o3] == [o.theta_acceleration for o in o1]
    with pytest.raises(ValueError):
        c1.reset(0.0, 1.0, deflection="bent")


def test_linear_coarse_estimator_option():
    design = _design("fig10", nonlinear=False)
    controller = Controller(design, 0.01)
    outs, states, _ = _closed_loop(controller, "fig10", 200)
    # the rigid rows are still exact: coarse u is the PD law on the true joints
    eq = design.equilibrium
    c, d = design.params.coarse_gains
    z = states[150]
    assert outs[150].theta_acceleration == pytest.approx(c * (eq.theta - z[0]) - d * z[2], abs=1e-9)


def test_delay_variants_shift_u_by_one_sample():
    standard = Controller(_design("fig8"), 0.005)
    delayed = Controller(_design("fig8", "delay_u"), 0.005)
    tip = [6.0, 0.5, -1.5]
    a = [standard.update(tip) for _ in range(4)]
    b = [delayed.update(tip) for _ in range(4)]
    assert (b[0].theta_acceleration, b[0].phi_acceleration) == (0.0, 0.0)
    for k in range(1, 4):  # same estimator (it uses its own u_k), output delayed by one sample
        assert b[k].theta_acceleration == a[k - 1].theta_acceleration
        assert b[k].phi_acceleration == a[k - 1].phi_acceleration


def test_coarse_only_never_switches():
    arm_case, params = _case("fig10")
    assert controller_parameters_from({"fine_control": False}).fine_control is False
    design = ControllerDesign.from_case(arm_case, replace(params, fine_control=False))
    controller = Controller(design, 0.01)
    eq = design.equilibrium
    controller.reset(eq.theta, eq.phi)  # exactly at the target: (70) holds, but no fine control
    for _ in range(5):
        out = controller.update(arm_case.target.cartesian)
        assert out.mode == "coarse" and not out.switched
    assert controller.switch_time is None


def test_delay_compensated_sample_times_follow_the_sample_period_changes():
    """A new dt counts from the next sample on: the sample after a change is one old dt after
    the previous one (the estimate is already there), not one new dt."""
    design = _design("fig8", "delay_compensated")
    controller = Controller(design, 0.004)
    tip = (1.0, 2.0, 3.0)
    controller.update(tip)
    assert controller.time == pytest.approx(0.004)
    controller.set_sample_period(0.03)
    controller.update(tip)
    assert controller.time == pytest.approx(0.034)
    controller.update(tip, periods=2)  # one missed sample at the new dt
    assert controller.time == pytest.approx(0.034 + 0.03 + 0.03)


@pytest.mark.parametrize(("theta", "phi"), [(0.0, math.pi / 2), (0.3, 1.2), (-1.0, 0.6)])
def test_resynchronise_finds_the_joint_angles_of_a_deflected_tip(theta, phi):
    """A tip measured on the observer's own static arm gives back its joint angles; the
    controller restarts there, coarse, at time 0, at rest."""
    design = _design("fig8")
    controller = Controller(design, 0.004)
    for _ in range(3):
        controller.update([6.0, 0.5, -1.5])
    dyn = design.observer_dynamics
    tip = dyn.tip_position(dyn.static_state(theta, phi))
    found = controller.resynchronise(tip)
    assert found == pytest.approx((theta, phi), abs=1e-9)
    assert controller.mode == "coarse" and controller.time == 0.0 and controller.samples == 0
    est = controller.estimated_angles
    assert est[:2] == pytest.approx((theta, phi), abs=1e-9) and est[2:] == (0.0, 0.0)
    reference = Controller(design, 0.004)
    reference.reset(*found)
    for _ in range(5):  # from there on it is the controller reset to those angles
        a, b = controller.update(tip), reference.update(tip)
        assert (a.theta_acceleration, a.phi_acceleration) == (
            b.theta_acceleration, b.phi_acceleration)
    with pytest.raises(ValueError):
        controller.resynchronise([0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        controller.resynchronise([math.nan, 1.0, 1.0])


# -- the loop that takes the plant's reported application instants ---------------------------
def _instant_run(variant: str, samples: int, latency_of):
    """Closed loop (fig8, 4 ms, the plant applying command k at t_k + latency_of(k)) with the
    plant's reports handed to the loop one sample later; returns outputs and estimates."""

    design = _design("fig8", variant)
    controller = Controller(design, 0.004)
    arm_case, _ = _case("fig8")
    dyn = ArmDynamics(arm_case.model(), design.equilibrium.slide)
    integ = PlantIntegrator(dyn, 0.004)
    z = arm_case.initial_state(dyn)
    outs, estimates, u_prev = [], [], (0.0, 0.0)
    for k in range(samples):
        if k and variant != "standard":
            controller.report_actuation(k - 1, latency_of(k - 1))
        out = controller.update(dyn.tip_position(z))
        outs.append(out)
        estimates.append(controller.estimate)
        u = (out.theta_acceleration, out.phi_acceleration)
        lat = latency_of(k)
        z = integ.advance(integ.advance(z, u_prev, lat) if lat else z, u, 0.004 - lat)
        u_prev = u
    return outs, estimates


@pytest.mark.parametrize("variant", ("instant_corrected", "instant_predicted"))
def test_instant_loop_with_zero_latency_is_the_standard_loop(variant):
    """Every command reported at its own sample instant: the standard loop, through the
    switch (2.364 s at 4 ms), to 1e-12."""
    ref, ref_est = _instant_run("standard", 640, lambda k: 0.0)
    got, got_est = _instant_run(variant, 640, lambda k: 0.0)
    assert [o.mode for o in got] == [o.mode for o in ref] and any(o.switched for o in ref)
    for a, b in zip(got, ref, strict=True):
        assert abs(a.theta_acceleration - b.theta_acceleration) <= 1e-12
        assert abs(a.phi_acceleration - b.phi_acceleration) <= 1e-12
    for a, b in zip(got_est, ref_est, strict=True):
        np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-12)


def _fine_start(variant: str):
    design = _design("fig10", variant)
    controller = Controller(design, 0.01)
    eq = design.equilibrium
    controller.reset(eq.theta - 0.02, eq.phi + 0.03)
    arm_case, _ = _case("fig10")
    dyn = ArmDynamics(arm_case.model(), eq.slide)
    return design, controller, dyn, eq


def _pieces(design, state, pieces, delta):
    """Hand-computed exact steps: ``pieces`` = [(u, h s)], ``delta`` held."""
    for u, h in pieces:
        step = design.fine_step(h)
        state = tuple(step.phi[k] @ state[k] + step.gamma_u[k] * u[k]
                      + step.gamma_delta[k] * delta[k + 1] for k in (0, 1))
    return state


def test_instant_corrected_fine_steps_are_the_piecewise_exact_steps():
    """Fine stage (fig10, 10 ms): command 0 reported 3 ms late: the estimate at t_1 is u = 0
    over 3 ms then u_0 over 7 ms (delta_0 held), u_1 = -C alpha-hat_1, and the estimate on to
    t_2 assumes the last reported latency (u_0 over 3 ms, u_1 over 7 ms, delta_1)."""

    design, controller, dyn, eq = _fine_start("instant_corrected")
    z0 = dyn.static_state(eq.theta - 0.02, eq.phi + 0.03)
    start = controller.estimate
    out0 = controller.update(dyn.tip_position(z0))
    assert out0.switched
    u0 = (out0.theta_acceleration, out0.phi_acceleration)
    controller.report_actuation(0, 0.003)
    z1 = dyn.static_state(eq.theta + 0.01, eq.phi - 0.02)
    out1 = controller.update(dyn.tip_position(z1))
    alpha1 = _pieces(design, start, [((0.0, 0.0), 0.003), (u0, 0.007)], out0.delta)
    u1 = tuple(-float(design.control_gain[k] @ alpha1[k]) for k in (0, 1))
    assert abs(out1.theta_acceleration - u1[0]) <= 1e-12 * max(1.0, abs(u1[0]))
    assert abs(out1.phi_acceleration - u1[1]) <= 1e-12 * max(1.0, abs(u1[1]))
    tentative = _pieces(design, alpha1, [(u0, 0.003), (u1, 0.007)], out1.delta)
    for k in (0, 1):
        np.testing.assert_allclose(controller.estimate[k], tentative[k], rtol=1e-12,
                                   atol=1e-14)
    # the standard loop would have held u_0 over the whole interval: a different u_1
    assert abs(out1.theta_acceleration - float(-design.control_gain[0] @ _pieces(
        design, start, [(u0, 0.01)], out0.delta)[0])) > 1e-9


def test_instant_corrected_a_late_report_corrects_the_estimate_at_the_next_sample():
    """Command 0's report missing at t_1 (the last reported latency, none yet: 0, assumed) and
    arriving by t_2: the estimate at t_2 is re-propagated from t_0 with both reported instants
    (hand-computed pieces); a dropped command never acts."""

    design, late, dyn, eq = _fine_start("instant_corrected")
    tips = [dyn.tip_position(dyn.static_state(eq.theta - 0.02 + 0.01 * j,
                                              eq.phi + 0.03 - 0.02 * j)) for j in range(3)]
    start = late.estimate
    out0 = late.update(tips[0])
    u0 = (out0.theta_acceleration, out0.phi_acceleration)
    out1 = late.update(tips[1])  # no report yet: u_0 assumed from t_0
    assumed = _pieces(design, start, [(u0, 0.01)], out0.delta)
    assert out1.theta_acceleration == pytest.approx(
        -float(design.control_gain[0] @ assumed[0]), rel=1e-12, abs=1e-12)
    u1 = (out1.theta_acceleration, out1.phi_acceleration)
    late.report_actuation(0, 0.004)
    late.report_actuation(1, 0.004)
    out2 = late.update(tips[2])
    alpha2 = _pieces(design, start, [((0.0, 0.0), 0.004), (u0, 0.006)], out0.delta)
    alpha2 = _pieces(design, alpha2, [(u0, 0.004), (u1, 0.006)], out1.delta)
    for k, value in enumerate((out2.theta_acceleration, out2.phi_acceleration)):
        assert value == pytest.approx(-float(design.control_gain[k] @ alpha2[k]), rel=1e-12,
                                      abs=1e-12)
    # dropped: the plant kept u = 0 over [t_0, t_1]
    design, dropped, _, _ = _fine_start("instant_corrected")
    start = dropped.estimate
    out0 = dropped.update(tips[0])
    dropped.report_actuation(0, None)
    out1 = dropped.update(tips[1])
    alpha1 = _pieces(design, start, [((0.0, 0.0), 0.01)], out0.delta)
    assert out1.theta_acceleration == pytest.approx(
        -float(design.control_gain[0] @ alpha1[0]), rel=1e-12, abs=1e-12)


def test_instant_corrected_coarse_steps_follow_the_reported_instant():
    """Coarse stage (the nonlinear n-hat model): the estimate at t_1 is the integrator's u = 0
    over the reported 1 ms, then u_0 over the remaining 3 ms."""

    design = _design("fig8", "instant_corrected")
    controller = Controller(design, 0.004)
    tip = (1.0, 2.0, 3.0)  # the coarse stage does not read the measurement
    out = controller.update(tip)
    controller.report_actuation(0, 0.001)
    out1 = controller.update(tip)
    integrator = PlantIntegrator(design.observer_dynamics, design.estimator_max_step)
    zhat = _case("fig8")[0].initial_state(design.observer_dynamics)
    zhat = integrator.advance(zhat, (0.0, 0.0), 0.001)
    zhat = integrator.advance(zhat, (out.theta_acceleration, out.phi_acceleration), 0.003)
    assert (out1.theta_acceleration, out1.phi_acceleration) == pytest.approx(
        design.coarse_law(*zhat[:4]), rel=1e-12)
