"""The beam FEM against beam theory: stiffness, static deflection, frequencies, damping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.model import ArmModel, ArmParameters, condensed_stiffness


def beam(n: int, payload: float = 18.14) -> ArmModel:
    return ArmModel(
        ArmParameters(
            length=6.096, outer_radius=0.0254, inner_radius=0.02286, elements=n, tip_payload=payload
        )
    )


def cantilever_frequencies(model: ArmModel, count: int) -> np.ndarray:
    """Euler-Bernoulli cantilever with a tip mass: roots of the frequency equation."""
    p = model.params
    beam_mass = p.density * model.area * p.length
    ratio = p.tip_payload / beam_mass

    def equation(bl: float) -> float:
        return (
            1
            + math.cos(bl) * math.cosh(bl)
            + ratio * bl * (math.cos(bl) * math.sinh(bl) - math.sin(bl) * math.cosh(bl))
        )

    grid = np.linspace(0.05, 20, 20000)
    values = [equation(b) for b in grid]
    roots = [
        brentq(equation, grid[i], grid[i + 1])
        for i in range(len(grid) - 1)
        if values[i] * values[i + 1] < 0
    ][:count]
    e_i = p.youngs_modulus * model.second_moment
    return (np.array(roots) / p.length) ** 2 * math.sqrt(e_i / (p.density * model.area))


@pytest.mark.parametrize("n", [1, 2, 3, 12])
def test_condensed_stiffness_is_the_cantilever_flexibility(n):
    e_i, length = 2.0e4, 1.7
    lengths = np.full(n, length / n)
    x = np.cumsum(lengths)
    flex = np.linalg.inv(condensed_stiffness(1.0, e_i, lengths))
    lo, hi = np.minimum.outer(x, x), np.maximum.outer(x, x)
    expected = lo**2 * (3 * hi - lo) / (6 * e_i)
    np.testing.assert_allclose(flex, expected, rtol=1e-10)


@pytest.mark.parametrize("n", [2, 4, 12, 48])
def test_static_tip_deflection_against_euler_bernoulli(n):
    model = beam(n)
    p = model.params
    e_i = p.youngs_modulus * model.second_moment
    q = p.density * model.area * p.gravity  # N/m
    tip_load = p.tip_payload * p.gravity
    point = tip_load * p.length**3 / (3 * e_i)
    distributed = q * p.length**4 / (8 * e_i)
    # lumped masses overestimate the distributed part by exactly 1 + 1/(3 n^2)
    expected = point + distributed * (1 + 1 / (3 * n * n))
    assert model.horizontal_tip_sag == pytest.approx(expected, rel=1e-10)


@pytest.mark.parametrize("payload", [0.0, 18.14])
def test_natural_frequencies_converge_to_euler_bernoulli(payload):
    exact = cantilever_frequencies(beam(12, payload), 3)
    errors = []
    for n in (6, 12, 24, 48):
        omega = beam(n, payload).natural_frequencies[:3]
        errors.append(np.abs(omega / exact - 1))
    errors = np.array(errors)
    # converges as n grows, mode by mode, at second order (lumped mass)
    assert np.all(np.diff(errors, axis=0) < 0)
    order = np.log2(errors[:-1] / errors[1:])
    assert np.all(order > 1.8)
    assert np.all(errors[-1] < 2e-3)
    # the 12-element plant's fundamental
    assert errors[1][0] < (5e-4 if payload else 4e-3)


def test_modal_damping_gives_each_beam_mode_the_ratio():
    params = ArmParameters(
        length=3.0,
        outer_radius=0.0254,
        inner_radius=0.02286,
        elements=8,
        tip_payload=5.0,
        damping_ratio=0.002,
    )
    model = ArmModel(params)
    from flexarm_plant.model import generalized_modes

    omega, shapes = generalized_modes(model.stiffness, model.beam_mass)
    modal = shapes.T @ model.damping @ shapes  # eq (93)
    np.testing.assert_allclose(modal, np.diag(2 * 0.002 * omega), atol=1e-9 * omega.max())
    np.testing.assert_allclose(model.damping, model.damping.T)


def test_invalid_parameters_are_rejected():
    with pytest.raises(ValueError, match="inner_radius"):
        ArmParameters(length=1.0, outer_radius=0.01, inner_radius=0.02)
    with pytest.raises(ValueError, match="length"):
        ArmParameters(length=float("nan"), outer_radius=0.02, inner_radius=0.01)
    with pytest.raises(ValueError, match="initial_deflection"):
        arm_case_from_parameters({"initial_deflection": "bent"})
    with pytest.raises(ValueError, match="length_in"):
        arm_case_from_parameters({"length_in": "long"})
