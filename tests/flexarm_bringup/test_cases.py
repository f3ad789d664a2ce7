"""Case files: lookup by name lives in bringup only."""

from __future__ import annotations

import ast

import pytest

from conftest import REPO_ROOT
from flexarm_bringup.cases import case_names, load_case, node_parameters


def test_load_case_builds_the_plant_case_and_the_controller_parameters():
    arm_case, params = load_case("fig12")
    observer = node_parameters("fig12", "observer")
    assert params.sample_period == pytest.approx(observer["sample_period"])
    assert arm_case.arm.length > 0
    assert "fig8" in case_names()
    with pytest.raises(ValueError, match="unknown case"):
        load_case("no_such_case")


def _imported_modules(package: str) -> set[str]:
    found = set()
    for path in (REPO_ROOT / package / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
    return found


@pytest.mark.parametrize("package", ["flexarm_observer", "flexarm_plant"])
def test_core_packages_do_not_import_bringup(package):
    assert not [m for m in _imported_modules(package) if m.startswith("flexarm_bringup")]


def test_the_offline_loop_takes_a_case_not_a_name():
    from flexarm_observer.simulation import simulate

    with pytest.raises(TypeError, match="load_case"):
        simulate("fig8", sample_period=0.004, duration=0.1)


def test_every_case_file_has_the_paper_steel_damping_as_the_plant_default():
    """beta = 0.002 is what `flexarm run`, the launch file, ros2 run --params-file and
    `flexarm simulate` read; the plant's own default (no case file) is the same."""
    from flexarm_plant.case import PLANT_PARAMETER_DEFAULTS, STEEL_DAMPING_RATIO
    from flexarm_plant.parameters import PLANT_SCHEMA

    assert STEEL_DAMPING_RATIO == 0.002
    for name in case_names():
        assert node_parameters(name, "plant")["damping_ratio"] == STEEL_DAMPING_RATIO, name
        assert load_case(name)[0].arm.damping_ratio == STEEL_DAMPING_RATIO, name
        assert "damping_ratio" not in node_parameters(name, "observer"), name
    assert PLANT_PARAMETER_DEFAULTS["damping_ratio"] == STEEL_DAMPING_RATIO
    assert PLANT_SCHEMA["damping_ratio"].default == STEEL_DAMPING_RATIO


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_fig8_at_the_defaults_stays_in_the_band_for_600_s():
    """At the case file's defaults (beta = 0.002) Fig 8 at 4 ms settles and then stays inside
    the 0.1 deg band to the end of a 600 s run (undamped, the paper's loop is only marginally
    stable: a 400 s lockstep run diverged at 344 s). 25 s offline on an idle core here (126 s
    under load)."""
    import math

    import numpy as np

    from flexarm_observer.simulation import simulate
    from flexarm_observer.trajectory import SETTLING_BAND_DEG

    result = simulate(*load_case("fig8"), sample_period=0.004, duration=600.0)
    assert result.t[-1] == pytest.approx(600.0) and not result.diverged
    assert result.converged and result.settling_time_s < 6.0
    target = result.target_angles
    error = np.maximum(np.abs(result.theta_tip - target[0]), np.abs(result.phi_tip - target[1]))
    after = result.t > result.settling_time_s
    assert error[after].max() <= math.radians(SETTLING_BAND_DEG)
    # still tightening at the end: the last 100 s are orders of magnitude inside the band
    assert error[result.t >= 500.0].max() < 1e-6 * math.radians(SETTLING_BAND_DEG)
    assert result.final_tip_error_m < 1e-9
