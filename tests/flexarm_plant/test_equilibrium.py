"""The target solution (final joint angles, payload ratio) against the paper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexarm_bringup.cases import node_parameters
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.equilibrium import NoEquilibriumError, Target, solve_target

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
