"""The loop structures of the sampling-rate study (docs/reproduction.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexarm_bringup.cases import load_case
from flexarm_observer.config import LoopVariant
from flexarm_observer.controller import ControllerDesign
from flexarm_observer.simulation import simulate
from flexarm_observer.stability import continuous_loop_matrix, loop_matrix, plant_linear_model


@pytest.fixture(scope="module")
def fig8():
    arm_case, params = load_case("fig8")
    design = ControllerDesign.from_case(arm_case, params)
    return design, plant_linear_model(design)


@pytest.mark.parametrize("variant", [LoopVariant.STANDARD, LoopVariant.ESTIMATOR_CLOSED])
def test_sampled_loop_tends_to_the_unified_loop(fig8, variant):
    design, plant = fig8
    for channel in (0, 1):
        continuous = np.linalg.eigvals(continuous_loop_matrix(plant, design, channel))
        dt = 1e-5
        sampled = np.linalg.eigvals(loop_matrix(plant, design, channel, dt, variant))
        rates = np.sort(np.log(np.abs(sampled)) / dt)
        # the slowest modes of both agree (dt -> 0 limit of the same loop)
        assert rates[-1] == pytest.approx(np.max(continuous.real), abs=2e-3)


def test_estimator_closed_differs_from_standard_only_in_the_estimator(fig8):
    design, plant = fig8
    std = loop_matrix(plant, design, 1, 0.004, LoopVariant.STANDARD)
    closed = loop_matrix(plant, design, 1, 0.004, LoopVariant.ESTIMATOR_CLOSED)
    npl = len(plant.B2)
    np.testing.assert_array_equal(std[:npl], closed[:npl])  # the plant's rows are the same
    assert not np.allclose(std[npl:, npl:], closed[npl:, npl:])


def test_fig8_at_10ms_diverges_only_with_the_closed_estimator():
    standard = simulate(*load_case("fig8"), sample_period=0.01, duration=12.0)
    closed = simulate(*load_case("fig8"), sample_period=0.01, duration=12.0,
                      variant="estimator_closed")
    assert standard.converged and not standard.diverged
    assert closed.diverged and not closed.converged


def test_fig8_at_4ms_settles_later_with_the_closed_estimator():
    standard = simulate(*load_case("fig8"), sample_period=0.004, duration=14.0)
    closed = simulate(*load_case("fig8"), sample_period=0.004, duration=14.0,
                      variant="estimator_closed")
    assert standard.converged and closed.converged
    assert closed.settling_time_s > standard.settling_time_s + 2.0
    assert math.isfinite(closed.final_tip_error_m)
