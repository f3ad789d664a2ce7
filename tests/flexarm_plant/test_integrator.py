"""The exponential Runge-Kutta integrator: phi-functions, exactness, order, and DOP853 agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexarm_bringup.benchmarks import Manoeuvre
from flexarm_plant.integrator import ExponentialRK4, phi_functions


def test_phi_functions_match_their_definition():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 5))
    e, p1, p2, p3 = phi_functions(a)
    eye = np.eye(5)
    inv = np.linalg.inv(a)
    np.testing.assert_allclose(p1, (e - eye) @ inv, atol=1e-12)
    np.testing.assert_allclose(p2, (p1 - eye) @ inv, atol=1e-12)
    np.testing.assert_allclose(p3, (p2 - eye / 2) @ inv, atol=1e-12)


def test_etdrk4_is_exact_for_linear_systems_with_constant_forcing():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(6, 6)) - 3 * np.eye(6)
    b = rng.normal(size=6)
    z0 = rng.normal(size=6)
    scheme = ExponentialRK4(a, 0.3)
    z = scheme.step(z0, lambda _z: b)
    e, p1 = phi_functions(0.3 * a, count=1)
    np.testing.assert_allclose(z, e @ z0 + 0.3 * p1 @ b, atol=1e-12)


def test_etdrk4_is_fourth_order_on_a_nonlinear_problem():
    # z' = L z + g(z) with a stiff L and a smooth nonlinearity
    op = np.array([[0.0, 1.0], [-400.0, -0.1]])

    def g(z):
        return np.array([0.0, -0.5 * z[0] ** 3 + math.sin(z[1] * 0.01)])

    z0 = np.array([0.3, 0.0])
    ref = solve_ivp(
        lambda _t, y: op @ y + g(y), (0, 1.0), z0, method="DOP853", rtol=1e-13, atol=1e-14
    ).y[:, -1]
    errors = []
    for steps in (20, 40, 80):
        scheme = ExponentialRK4(op, 1.0 / steps)
        z = z0
        for _ in range(steps):
            z = scheme.step(z, g)
        errors.append(np.max(np.abs(z - ref)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(orders > 3.5), orders


@pytest.mark.parametrize("name,max_step", [("fig6", 0.0025), ("fig8", 0.005), ("fig10", 0.01)])
def test_integrator_agrees_with_dop853(name, max_step):
    manoeuvre = Manoeuvre.for_case(name, sample_period=0.01, duration=0.3)
    reference, _ = manoeuvre.run_dop853(1e-11)
    ours, _ = manoeuvre.run_exponential(max_step)
    rows = manoeuvre.position_rows()
    assert np.max(np.abs(ours[:, rows] - reference[:, rows])) < 1e-6
    # and it converges: a finer step is more accurate
    finer, _ = manoeuvre.run_exponential(max_step / 2)
    assert np.max(np.abs(finer[:, rows] - reference[:, rows])) < np.max(
        np.abs(ours[:, rows] - reference[:, rows])
    )
