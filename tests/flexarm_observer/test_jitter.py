"""The loop with a fractional actuation delay (flexarm_observer.jitter)."""

from __future__ import annotations

import numpy as np
import pytest

from flexarm_bringup.cases import load_case
from flexarm_observer.boundary import DelaySampler
from flexarm_observer.controller import ControllerDesign
from flexarm_observer.jitter import (
    constant_delay_critical,
    delay_growth,
    delayed_loop_matrix,
    mean_square_growth,
    quadrature,
)
from flexarm_observer.stability import loop_matrix, plant_linear_model, scan_linear

DT = 0.004


@pytest.fixture(scope="module")
def fig8():
    arm_case, params = load_case("fig8", damping=0.0)  # the paper's beta
    design = ControllerDesign.from_case(arm_case, params)
    return design, plant_linear_model(design)


@pytest.mark.parametrize("channel", [0, 1])
def test_no_delay_is_the_standard_loop_and_one_period_is_delay_u(fig8, channel):
    design, plant = fig8
    standard = loop_matrix(plant, design, channel, DT)
    m0 = delayed_loop_matrix(plant, design, channel, DT, 0.0)
    n = standard.shape[0]
    assert np.array_equal(m0[:n, :n], standard)
    assert not np.any(m0[:n, n:])  # the held command does not act
    m1 = delayed_loop_matrix(plant, design, channel, DT, DT)
    delay_u = loop_matrix(plant, design, channel, DT, "delay_u")
    assert m1.shape == delay_u.shape
    np.testing.assert_allclose(m1, delay_u, rtol=1e-12, atol=1e-12)


def test_two_pieces_of_the_interval_add_up_to_the_held_input(fig8):
    """Gamma_0 + Gamma_1 = Gamma(dt): a command held over the whole interval, either way."""
    design, plant = fig8
    c = np.asarray(design.control_gain[0])
    npl, ne = len(plant.B1), len(c)
    std = loop_matrix(plant, design, 0, DT)
    gamma_c = -std[:npl, npl:]  # Gamma_p C
    for delay in (0.0007, 0.0025):  # the new command (u_k = -C alpha-hat) acts in this interval
        m = delayed_loop_matrix(plant, design, 0, DT, delay)
        assert m.shape[0] == npl + ne + 1
        split = -m[:npl, npl:npl + ne] + np.outer(m[:npl, npl + ne], c)
        np.testing.assert_allclose(split, gamma_c, rtol=1e-9, atol=1e-12)
    m = delayed_loop_matrix(plant, design, 0, DT, DT + 0.0013)  # u_{k-1} and u_{k-2} act
    assert m.shape[0] == npl + ne + 2
    assert not np.any(m[:npl, npl:npl + ne])
    split = np.outer(m[:npl, npl + ne] + m[:npl, npl + ne + 1], c)
    np.testing.assert_allclose(split, gamma_c, rtol=1e-9, atol=1e-12)
    assert np.abs(m[:npl, npl + ne + 1]).max() > 0


def test_growth_with_no_delay_matches_the_linear_scan(fig8):
    design, _ = fig8
    scan = scan_linear(design, [DT], bisect=False)
    assert delay_growth(design, DT, 0.0) == pytest.approx(float(scan.growth[0]), rel=1e-12)


def test_mean_square_of_a_constant_delay_is_the_deterministic_growth(fig8):
    design, plant = fig8
    for delay in (0.0, 0.001):
        ms = mean_square_growth(design, DT, [delay], plant=plant)
        assert ms == pytest.approx(delay_growth(design, DT, delay, plant=plant), rel=1e-6)
    with pytest.raises(ValueError):
        mean_square_growth(design, DT, [DT], plant=plant)
    with pytest.raises(ValueError):
        mean_square_growth(design, DT, [0.0, 0.001], [0.7, 0.7], plant=plant)


def test_a_long_constant_delay_lowers_the_critical_dt():
    arm_case, params = load_case("fig10", damping=0.0)  # 41.64 ms is the paper's beta = 0
    design = ControllerDesign.from_case(arm_case, params)
    none = constant_delay_critical(design, 0.0, 0.035, 0.045, step=1e-4)
    assert none == pytest.approx(0.04164, abs=1e-4)
    late = constant_delay_critical(design, 0.02, 0.01, 0.045, step=2e-4)
    assert late is not None and late < none


def test_quadrature_of_a_two_point_delay_is_exact():
    delays, weights = quadrature(DelaySampler("bernoulli", 0.0, 0.001, probability=0.25), DT)
    assert list(np.round(delays, 9)) == [0.0, 0.001]
    assert weights == pytest.approx([0.75, 0.25], abs=0.02)
    delays, weights = quadrature(DelaySampler("uniform", 0.0, 0.002), DT, points=16)
    assert len(delays) == 16 and weights.sum() == pytest.approx(1.0)
    assert 0 <= delays.min() and delays.max() <= 0.002
