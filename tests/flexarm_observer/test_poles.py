"""Desired poles (eqs 72-76) and Bass-Gura gains (eqs 77-81), verified in extended precision."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from flexarm_bringup.cases import node_parameters
from flexarm_observer.config import controller_parameters_from
from flexarm_observer.linear_model import linear_model
from flexarm_observer.poles import (
    POLE_TOLERANCE,
    PolePlacementError,
    design_gains,
    desired_poles,
    eigenvalues_extended,
    match_poles,
    observer_frequencies,
    place_control,
    place_observer,
    shifts,
)
from flexarm_plant.case import arm_case_from_parameters
from flexarm_plant.model import ArmModel

PAPER_CASES = ("fig6", "fig7", "fig8", "fig9", "fig10")


@cache
def _design(case: str):
    arm_case = arm_case_from_parameters(node_parameters(case, "plant"))
    params = controller_parameters_from(node_parameters(case, "observer"))
    model = ArmModel(replace(arm_case.arm, elements=params.observer_elements, damping_ratio=0.0))
    lm = linear_model(model, arm_case.equilibrium())
    return lm, params, design_gains(lm, params)


def test_literal_shift_rule():
    omega = np.array([400.0, 300.0, 100.0, 10.0])  # descending
    lam = shifts(25.0, 4.0, omega)
    # lambda_{2k-1} = lambda_{2k} = lambda_0 exp(-xi omega_k / omega_1)
    np.testing.assert_allclose(lam, 25.0 * np.exp(-4.0 * np.array([1.0, 1.0, 0.75, 0.75])))
    poles = desired_poles(25.0, 4.0, omega)
    assert len(poles) == 10
    assert poles[0] == poles[1] == -25.0
    np.testing.assert_allclose(poles[2::2].imag, omega)
    np.testing.assert_allclose(poles[3::2], np.conj(poles[2::2]))
    np.testing.assert_allclose(-poles[2::2].real, lam)
    odd = shifts(10.0, 2.0, np.array([5.0, 4.0, 3.0]))  # ceil(i/2) for odd n
    np.testing.assert_allclose(odd, 10.0 * np.exp(-2.0 * np.array([1.0, 1.0, 0.8])))


def test_small_system_matches_closed_form():
    # double integrator: x1' = x2, x2' = u; poles -a, -b -> C = [ab, a + b]
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([0.0, 1.0])
    des = place_control(a, b, np.array([-2.0, -3.0]))
    np.testing.assert_allclose(des.gain, [[6.0, 5.0]], rtol=1e-15)
    obs = place_observer(a, np.array([1.0, 0.0]), np.array([-2.0, -3.0]))
    np.testing.assert_allclose(obs.gain, [[5.0], [6.0]], rtol=1e-15)


@pytest.mark.parametrize("case", PAPER_CASES)
def test_poles_placed_where_requested(case):
    lm, params, gains = _design(case)
    omega = observer_frequencies(lm.model)
    assert np.all(np.diff(omega) < 0)
    np.testing.assert_allclose(
        gains.control_poles, desired_poles(params.control_shift, params.control_decay, omega)
    )
    np.testing.assert_allclose(
        gains.observer_poles, desired_poles(params.observer_shift, params.observer_decay, omega)
    )
    checks = {
        "control_1": (lm.A1 - np.outer(lm.B1, gains.C1), gains.control_poles),
        "control_2": (lm.A2 - np.outer(lm.B2, gains.C2), gains.control_poles),
        "observer_1": (lm.A1 - gains.L1 @ lm.H1[None, :], gains.observer_poles),
        "observer_2": (lm.A2 - gains.L2 @ lm.H2[None, :], gains.observer_poles),
    }
    for key, (matrix, requested) in checks.items():
        achieved, rel = match_poles(eigenvalues_extended(matrix), requested)
        assert rel.max() <= POLE_TOLERANCE, (key, rel.max())
        assert gains.residuals[key] == pytest.approx(rel.max(), rel=1e-3, abs=1e-15)
        # all but the defective double pole -lambda_0 are placed to ~1e-10 or better; the double
        # pole splits by ~sqrt(eps) once the gains are rounded to float64
        single = np.abs(requested.imag) > 0
        assert rel[single].max() < 1e-9, (key, rel[single].max())
        centroid = achieved[~single].mean()
        assert abs(centroid - requested[~single][0]) / abs(requested[0]) < 1e-10
    assert gains.C1.shape == (1, lm.size) and gains.L1.shape == (lm.size, 1)
    # the two channels are designed separately (different B, H): different gains
    assert not np.allclose(gains.C1, gains.C2)
    assert gains.conditions["control_1"] > 1e12


def test_cross_check_with_python_control():
    control = pytest.importorskip("control")
    lm, _, gains = _design("fig10")  # kappa ~ 1e14: control.acker can still answer
    pairs = (
        (lm.A1, lm.B1[:, None], gains.C1, gains.control_poles),
        (lm.A2, lm.B2[:, None], gains.C2, gains.control_poles),
        (lm.A1.T, lm.H1[:, None], gains.L1.T, gains.observer_poles),
        (lm.A2.T, lm.H2[:, None], gains.L2.T, gains.observer_poles),
    )
    for a, b, ours, poles in pairs:
        theirs = np.asarray(control.acker(a, b, poles)).reshape(1, -1)
        assert np.abs(theirs - ours).max() <= 1e-8 * np.abs(ours).max()


def test_failed_placement_raises():
    lm, _, gains = _design("fig10")
    with pytest.raises(PolePlacementError, match="relative error"):
        place_control(lm.A1, lm.B1, gains.control_poles, tolerance=1e-30)
    # an uncontrollable pair cannot be placed
    a = np.diag([-1.0, -2.0])
    with pytest.raises(PolePlacementError, match="not controllable"):
        place_control(a, np.array([1.0, 0.0]), np.array([-3.0, -4.0]))


def test_rigid_pair_is_a_double_pole():
    _, params, gains = _design("fig8")
    assert np.sum(np.isclose(gains.control_poles, -params.control_shift)) == 2
    assert np.sum(np.isclose(gains.observer_poles, -params.observer_shift)) == 2
    assert math.isclose(params.observer_shift, 26.25)
