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
