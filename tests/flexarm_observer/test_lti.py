"""python-control models of the linearised loop (:mod:`flexarm_observer.lti`)."""

from __future__ import annotations

import numpy as np
import pytest

control = pytest.importorskip("control")

from flexarm_bringup.cases import load_case  # noqa: E402
from flexarm_observer import lti  # noqa: E402
from flexarm_observer.stability import scan_linear, spectral_radius  # noqa: E402

CASES = ("fig6", "fig7", "fig8", "fig9", "fig10", "fig11", "fig12")
#: The Δt grid of ``flexarm stability`` (its default --dt-range 0.0002:0.05:0.0002).
GRID = 2e-4 + 2e-4 * np.arange(250)

_designs: dict[str, object] = {}


def design(case: str):
    if case not in _designs:
        _designs[case] = lti.design_for(*load_case(case))
    return _designs[case]


@pytest.mark.parametrize("case", CASES)
def test_spectral_radius_through_c2d_equals_the_exact_discretisation(case):
    """Over the whole Δt grid of ``flexarm stability``, both channels."""
    check = lti.cross_check(design(case), GRID)
    assert check["points"] == len(GRID)
    print(f"\n{case}: python_control_max_difference {check['max_difference']:.3g} "
          f"(at dt = {check['at_dt_s']:.4g} s)")
    assert check["max_difference"] <= 1e-9


@pytest.mark.parametrize("variant", ["delay_u", "delay_u_delta"])
def test_delayed_variants_through_python_control(variant):
    check = lti.cross_check(design("fig8"), GRID, variant)
    print(f"\nfig8 {variant}: max difference {check['max_difference']:.3g}")
    assert check["max_difference"] <= 1e-9


def test_the_cross_check_sees_a_wrong_sample_period():
    """Not vacuous: the loop sampled at a Δt 1 % off has another spectral radius."""
    d = design("fig8")
    model = lti.plant_model(d)
    dt = 0.004
    exact = spectral_radius(model, d, dt)[0]
    assert lti.loop_spectral_radius(d, dt, model=model)[0] == pytest.approx(exact, abs=1e-12)
    assert abs(lti.loop_spectral_radius(d, dt * 1.01, model=model)[0] - exact) > 1e-6


def test_systems_have_the_paper_sizes_and_the_continuous_loop_matches():
    d = design("fig8")
    plant = lti.plant_system(d, 0)
    assert plant.nstates == 26 and plant.ninputs == 1 and plant.noutputs == 1  # 12 elements
    assert lti.observer_system(d, 1).nstates == 10  # 4 elements
    sampled = lti.closed_loop(d, 0, 0.004)
    assert sampled.nstates == 36 and sampled.dt == pytest.approx(0.004)
    assert lti.plant_system(d, 0, 0.004).dt == pytest.approx(0.004)
    continuous_max_real = max(float(np.max(lti.poles(lti.closed_loop(d, k)).real))
                              for k in (0, 1))
    reference = scan_linear(d, [0.004]).continuous_max_real
    assert continuous_max_real == pytest.approx(reference, abs=1e-6)
    with pytest.raises(ValueError):
        lti.closed_loop(d, 0, 0.004, "rk4_fine")


def test_damping_table_of_the_sampled_loop():
    table = lti.damping_table(lti.closed_loop(design("fig8"), 0, 0.004))
    assert len(table) == 36
    assert all(np.isfinite(row["natural_frequency_rad_s"]) for row in table)


def test_acker_and_place_cannot_reach_the_bass_gura_gains():
    """The findings of docs/python_control.md: acker refuses (float64 rank of a controllability
    matrix with kappa ~1e16 .. 1e36), place refuses the double pole at -lambda_0; Bass-Gura in
    extended precision meets the 1e-6 pole tolerance."""
    result = lti.placement_comparison(design("fig8"))
    for name, entry in result.items():
        assert entry["ctrb_condition_float64"] > 1e15, name
        assert "not reachable" in entry["acker"]["error"], name
        assert "repeated" in entry["place"]["error"], name
        assert entry["bass_gura_residual"] <= 1e-6, name
        # with the double pole split, place works (on poles that are not the design's)
        assert entry["place_split_double_pole"]["max_relative_pole_error"] < 1e-6, name


def test_acker_misses_the_tolerance_where_it_runs():
    """Fig 10 (kappa ~1e13 .. 1e14): acker runs, but its poles are off by more than 1e-6."""
    result = lti.placement_comparison(design("fig10"))
    errors = [entry["acker"]["max_relative_pole_error"] for entry in result.values()]
    print(f"\nfig10 acker relative pole errors: {errors}")
    assert max(errors) > 1e-6
    assert max(entry["bass_gura_residual"] for entry in result.values()) <= 1e-6
