"""Static physics: FEM against beam theory, the target solution against the paper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from flexarm_bringup.cases import node_parameters
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.equilibrium import NoEquilibriumError, Target, solve_target
from flexarm_plant.model import ArmModel, ArmParameters, condensed_stiffness

PAPER_RATIO = {"fig6": 11.4, "fig7": 5.7, "fig8": 2.85, "fig9": 0.925, "fig10": 0.555}
PAPER_PHI_F = {"fig7": 42.3, "fig8": 34.8, "fig9": 41.2, "fig10": 34.2}


def case(name: str):
    return arm_case_from_parameters(node_parameters(name, "plant"))


@pytest.mark.parametrize("name", sorted(PAPER_RATIO))
def test_payload_ratio_matches_paper(name):
    ratio = case(name).model().payload_ratio
    assert ratio == pytest.approx(PAPER_RATIO[name], rel=5e-3)


@pytest.mark.parametrize("name", sorted(PAPER_PHI_F))
def test_final_joint_angle_matches_paper(name):
    eq = case(name).equilibrium()
    assert math.degrees(eq.phi) == pytest.approx(PAPER_PHI_F[name], abs=0.1)


def test_fig6_final_angle_is_the_models_not_the_printed_one():
    # The paper prints 43.07 deg for Fig 6; the model gives 44.32 deg (a tip sag of
    # 2.0 cm). 43.07 deg would need a sag about three times larger (docs/reproduction.md).
    eq = case("fig6").equilibrium()
    assert math.degrees(eq.phi) == pytest.approx(44.32, abs=0.01)
    model = case("fig6").model()
    needed_sag = 65 * 0.0254 * math.sin(math.radians(45 - 43.07)) / math.sin(math.radians(43.07))
    assert needed_sag / model.horizontal_tip_sag > 2.5


@pytest.mark.parametrize("name", ["fig6", "fig7", "fig8", "fig9", "fig10"])
def test_static_state_puts_the_tip_on_the_target(name):
    arm_case = case(name)
    eq = arm_case.equilibrium()
    dynamics = ArmDynamics(arm_case.model(), eq.slide)
    tip = dynamics.tip_position(dynamics.static_state(eq.theta, eq.phi))
    np.testing.assert_allclose(tip, arm_case.target.cartesian, rtol=0, atol=1e-12)
    # tip angles at the final state are the target's (eqs 94-95)
    theta_tip, phi_tip = dynamics.tip_angles(dynamics.static_state(eq.theta, eq.phi))
    assert theta_tip == pytest.approx(arm_case.target.theta, abs=1e-12)
    assert phi_tip == pytest.approx(arm_case.target.phi, abs=1e-12)
    assert eq.phi < arm_case.target.phi


def test_cartesian_target_gives_the_same_solution():
    arm_case = case("fig8")
    model = arm_case.model()
    spherical = solve_target(model, arm_case.target)
    cartesian = solve_target(model, Target.from_cartesian(*arm_case.target.cartesian))
    assert cartesian.phi == pytest.approx(spherical.phi, abs=1e-13)
    assert cartesian.theta == pytest.approx(spherical.theta, abs=1e-13)
    assert cartesian.slide == pytest.approx(spherical.slide, abs=1e-12)


def test_unreachable_target_is_a_clear_error():
    model = case("fig10").model()
    with pytest.raises(NoEquilibriumError, match="sag"):
        solve_target(model, Target(radius=0.5 * model.horizontal_tip_sag, theta=0.0, phi=0.7))
    with pytest.raises(NoEquilibriumError):
        solve_target(model, Target(radius=-1.0, theta=0.0, phi=0.7))


@pytest.mark.parametrize("n", [1, 2, 3, 12])
def test_condensed_stiffness_is_the_cantilever_flexibility(n):
    e_i, length = 2.0e4, 1.7
    lengths = np.full(n, length / n)
    x = np.cumsum(lengths)
    flex = np.linalg.inv(condensed_stiffness(1.0, e_i, lengths))
    lo, hi = np.minimum.outer(x, x), np.maximum.outer(x, x)
    expected = lo**2 * (3 * hi - lo) / (6 * e_i)
    np.testing.assert_allclose(flex, expected, rtol=1e-10)


def beam(n: int, payload: float = 18.14) -> ArmModel:
    return ArmModel(
        ArmParameters(
            length=6.096, outer_radius=0.0254, inner_radius=0.02286, elements=n, tip_payload=payload
        )
    )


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
