"""The colcon install tree is isolated (install/<pkg>/...) and has what ros2 run/launch expect."""

from __future__ import annotations

import os

import pytest

from conftest import INSTALL_DIR

EXECUTABLES = [
    ("flexarm_plant", "plant"),
    ("flexarm_observer", "observer"),
    ("flexarm_bringup", "flexarm"),
    ("flexarm_bringup", "recorder"),
]


@pytest.mark.parametrize(("package", "executable"), EXECUTABLES)
def test_executable_installed(package, executable):
    path = INSTALL_DIR / package / "lib" / package / executable
    assert path.is_file(), f"missing {path}"
    assert os.access(path, os.X_OK), f"not executable: {path}"


@pytest.mark.parametrize(
    "package", ["flexarm_interfaces", "flexarm_plant", "flexarm_observer", "flexarm_bringup"]
)
def test_package_registered(package):
    share = INSTALL_DIR / package / "share"
    assert (share / package / "package.xml").is_file()
    assert (share / "ament_index" / "resource_index" / "packages" / package).is_file()


def test_bringup_share():
    assert (INSTALL_DIR / "flexarm_bringup" / "share" / "flexarm_bringup" / "package.xml").is_file()


def test_interface_definitions_installed():
    share = INSTALL_DIR / "flexarm_interfaces" / "share" / "flexarm_interfaces"
    assert (share / "msg" / "JointCommand.msg").is_file()


def test_not_merged():
    # An isolated layout has no top-level lib/ or share/ in install/.
    assert not (INSTALL_DIR / "lib").exists()
    assert not (INSTALL_DIR / "share").exists()
