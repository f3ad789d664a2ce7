"""Linear model, remainders and measurement (eqs 37-62): checks against the plant's dynamics."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from flexarm_bringup.cases import node_parameters
from flexarm_observer.linear_model import linear_model, measurement_delta
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.model import ArmModel

CASES = ("fig6", "fig8", "fig10")


def _setup(case: str, elements: int, beta: float):
    arm_case = arm_case_from_parameters(node_parameters(case, "plant"))
    eq = arm_case.equilibrium()
    model = ArmModel(replace(arm_case.arm, elements=elements, damping_ratio=beta))
    return arm_case, eq, model, linear_model(model, eq), ArmDynamics(model, eq.slide)


def _random_state(dyn, eq, rng):
    z = dyn.static_state(eq.theta + rng.normal() * 0.5, eq.phi + rng.normal() * 0.5)
    z[2:4] += rng.normal(size=2)
    z[4:] += rng.normal(size=z.size - 4) * 0.05
    return z


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("elements", (12, 4))
@pytest.mark.parametrize("beta", (0.0, 0.002))
def test_linear_plus_remainder_is_the_dynamics(case, elements, beta):
    _, eq, model, lm, dyn = _setup(case, elements, beta)
    assert lm.damped == (beta > 0)
    rng = np.random.default_rng(elements + int(beta * 1e4))
    for _ in range(6):
        z = _random_state(dyn, eq, rng)
        u = rng.normal(size=2) * 3
        a1, a2 = lm.state_to_alpha(z)
        np.testing.assert_allclose(lm.alpha_to_state(a1, a2), z, rtol=0, atol=1e-14)
        d1, d2 = lm.derivative(a1, a2, u)
        e1, e2 = lm.state_derivative_to_alpha(dyn.derivative(z, u))
        scale = np.abs(np.concatenate((e1, e2))).max()
        assert np.abs(np.concatenate((d1 - e1, d2 - e2))).max() <= 1e-13 * scale
        n1, n2 = lm.remainder(a1, a2, u)
        rows = lm.remainder_rows(a1, a2, u)
        n = model.n
        np.testing.assert_allclose(rows[0], n1[n + 1 : 2 * n + 1], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rows[1], n2[n + 1 : 2 * n + 1], rtol=1e-12, atol=1e-12)
        # N lives only in the displacement-rate rows (eq 46-49)
        assert not np.any(n1[: n + 1]) and n1[-1] == 0 and not np.any(n2[: n + 1]) and n2[-1] == 0
        np.testing.assert_allclose(lm.tip_position(a1, a2), dyn.tip_position(z), atol=1e-13)


@pytest.mark.parametrize("case", CASES)
def test_structure_of_a_b_h(case):
    _, eq, model, lm, _ = _setup(case, 4, 0.0)
    n = model.n
    u_f = model.static_deflection(eq.phi)
    # open-loop spectrum s^2 prod(s^2 + omega^2) for both channels (eq 72)
    omega = np.sort(model.natural_frequencies)
    for a in (lm.A1, lm.A2):
        ev = np.sort(np.abs(np.linalg.eigvals(a).imag))
        np.testing.assert_allclose(ev[2::2], omega, rtol=1e-9)
    assert lm.A2[n + 1, n] == pytest.approx(-model.gravity * math.cos(eq.phi))
    np.testing.assert_allclose(
        lm.B1[n + 1 : 2 * n + 1],
        -math.sin(eq.phi) * (model.node_positions + eq.slide) + math.cos(eq.phi) * u_f,
    )
    assert lm.H1[n] == pytest.approx(-lm.B1[2 * n])  # h_1 = -b_1(n)
    assert lm.H2[n] == pytest.approx(-(model.length + eq.slide))
    # N and its Jacobian vanish at the final state with zero rates (eq 53)
    zero = np.zeros(lm.size)
    for u in ((0.0, 0.0), (1.0, -2.0)):
        n1, n2 = lm.remainder(zero, zero, u)
        assert np.abs(n1).max() < 1e-12 and np.abs(n2).max() < 1e-12


@pytest.mark.parametrize("case", CASES)
def test_delta_exact_and_its_linearisation(case):
    arm_case, eq, model, lm, dyn = _setup(case, 12, 0.0)
    zero = np.zeros(lm.size)
    # delta = 0 at the target; the measured-tip form equals the state form
    np.testing.assert_allclose(lm.delta_exact(zero, zero, eq), 0.0, atol=1e-12)
    tip = dyn.tip_position(lm.alpha_to_state(zero, zero))
    np.testing.assert_allclose(tip, arm_case.target.cartesian, atol=1e-12)
    np.testing.assert_allclose(measurement_delta(tip, eq, model.length), 0.0, atol=1e-12)
    # Jacobian of the exact delta at alpha = 0 (central differences) equals H (eqs 59-60)
    for channel, h_row, comp in ((0, lm.H1, 1), (1, lm.H2, 2)):
        jac = np.zeros(lm.size)
        for j in range(lm.size):
            step = 1e-6
            a = [zero.copy(), zero.copy()]
            a[channel][j] = step
            plus = lm.delta_exact(a[0], a[1], eq)[comp]
            a[channel][j] = -step
            minus = lm.delta_exact(a[0], a[1], eq)[comp]
            jac[j] = (plus - minus) / (2 * step)
        np.testing.assert_allclose(jac, h_row, rtol=1e-7, atol=1e-8)
        # and the other channel does not enter linearly
        other = 1 - channel
        for j in range(lm.size):
            a = [zero.copy(), zero.copy()]
            a[other][j] = 1e-6
            plus = lm.delta_exact(a[0], a[1], eq)[comp]
            a[other][j] = -1e-6
            minus = lm.delta_exact(a[0], a[1], eq)[comp]
            assert abs(plus - minus) / 2e-6 < 1e-7
    # measured from a random tip: (Q^t)^T (x - x^t)
    rng = np.random.default_rng(3)
    for _ in range(3):
        z = _random_state(dyn, eq, rng)
        x = dyn.tip_position(z)
        from flexarm_plant.dynamics import rotation

        expected = rotation(eq.theta, eq.phi).T @ (x - arm_case.target.cartesian)
        np.testing.assert_allclose(measurement_delta(x, eq, model.length), expected, atol=1e-12)


def test_observer_uses_its_own_static_sag():
    _, eq, model4, lm4, _ = _setup("fig10", 4, 0.0)
    np.testing.assert_allclose(lm4.u_z_f, model4.static_deflection(eq.phi))
    _, _, model12, lm12, _ = _setup("fig10", 12, 0.0)
    assert lm4.u_z_f[-1] != pytest.approx(lm12.u_z_f[-1], rel=1e-6)  # 4 vs 12 elements differ
    assert lm12.u_z_f[-1] == pytest.approx(eq.tip_deflection, rel=1e-12)
