"""The plant's parameter schema: case files validate, SI conversion, ranges, read-only limits."""

from __future__ import annotations

import math

import pytest

from flexarm_bringup.cases import node_parameters
from flexarm_plant.parameters import (
    ARM_SCHEMA,
    LIVE_PARAMETERS,
    PLANT_SCHEMA,
    PlantConfig,
    arm_parameters,
)
from flexarm_plant.schema import ParameterError

CASES = ("fig6", "fig7", "fig8", "fig9", "fig10", "fig11", "fig12")


@pytest.mark.parametrize("name", CASES)
def test_every_case_file_passes_the_schema(name):
    values = node_parameters(name, "plant")
    arm = arm_parameters(values)
    assert arm["length_in"] == values["length_in"]
    config = PlantConfig.from_parameters(values)
    assert config.joint_limit == pytest.approx(math.pi)


def test_defaults_and_si_conversion():
    config = PlantConfig.from_parameters({})
    assert config == PlantConfig()
    config = PlantConfig.from_parameters({"joint_limit_deg": 90, "joint_error_limit_deg": 45.0,
                                          "timing_mode": "lockstep", "actuation_delay": 0.012})
    assert config.joint_limit == pytest.approx(math.pi / 2)
    assert config.joint_error_limit == pytest.approx(math.pi / 4)
    assert config.timing_mode == "lockstep" and config.actuation_delay == 0.012
    assert set(PLANT_SCHEMA.names()) >= set(ARM_SCHEMA.names()) | {"damping_ratio"}


@pytest.mark.parametrize(("name", "value", "message"), [
    ("timing_mode", "fast", "not allowed"),
    ("divergence_fraction", 0.0, "out of range"),
    ("divergence_fraction", float("nan"), "finite"),
    ("joint_limit_deg", "180", "expected number"),
    ("min_state_subscribers", 1.5, "expected integer"),
    ("start_on_request", 1, "expected bool"),
    ("no_such_parameter", 1.0, "no such parameter"),
])
def test_bad_values_are_refused_with_the_parameter_named(name, value, message):
    with pytest.raises(ParameterError, match=message) as info:
        PlantConfig.from_parameters({name: value})
    assert str(info.value).startswith(name)


def test_bad_arm_values_are_refused():
    with pytest.raises(ParameterError, match="plant_elements"):
        arm_parameters({"plant_elements": 0})
    with pytest.raises(ParameterError, match="initial_deflection"):
        arm_parameters({"initial_deflection": "bent"})


def test_only_harmless_parameters_are_live():
    assert set(LIVE_PARAMETERS) == {"mirror_rate_hz", "stop_time", "command_timeout"}
    for name in ("divergence_fraction", "joint_limit_deg", "joint_error_limit_deg",
                 "slide_tolerance_m", "actuation_delay", "timing_mode", "damping_ratio"):
        assert PLANT_SCHEMA[name].read_only, name
