"""The case loader: any mapping of parameters gives a valid ArmCase or a one-line error."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexarm_plant.case import ArmCase, arm_case_from_parameters
from flexarm_plant.parameters import (
    ARM_SCHEMA,
    PLANT_ARM_SCHEMA,
    PLANT_NODE_SCHEMA,
    PlantConfig,
    arm_parameters,
)
from flexarm_plant.schema import ParameterError

ARM_NAMES = [*ARM_SCHEMA.names(), *PLANT_ARM_SCHEMA.names()]
NODE_NAMES = PLANT_NODE_SCHEMA.names()

values = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.integers(),
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e4, 1e4),
    st.text(max_size=12), st.sampled_from(["deflected", "undeformed", "fig8", ""]),
    st.lists(st.floats(), max_size=3))


def _near_defaults(names):
    """Mappings over ``names`` whose values are mostly plausible (around the defaults)."""
    defaults = {**ARM_SCHEMA.defaults(), **PLANT_ARM_SCHEMA.defaults(),
                **PLANT_NODE_SCHEMA.defaults()}

    def scaled(name):
        default = defaults[name]
        if isinstance(default, bool) or not isinstance(default, int | float):
            return st.just(default)
        if isinstance(default, int):
            return st.integers(0, 2 * default + 2)
        return st.floats(-2.0, 3.0).map(lambda f: default * f if default else f)

    return st.fixed_dictionaries({}, optional={name: st.one_of(scaled(name), values)
                                               for name in names})


mappings = st.one_of(
    st.dictionaries(st.sampled_from(ARM_NAMES), values, max_size=8),
    _near_defaults(ARM_NAMES),
    st.dictionaries(st.one_of(st.sampled_from(ARM_NAMES), st.text(max_size=8)), values,
                    max_size=4))


def _one_line(error: Exception) -> None:
    message = str(error)
    assert message and "\n" not in message, repr(message)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mappings)
def test_fuzz_the_schema_then_the_loader(params):
    """The node's path: the schema validates, the loader builds the case, the model and the
    equilibrium follow; every failure is a one-line ParameterError or ValueError."""
    try:
        case = arm_case_from_parameters(arm_parameters(params))
        assert isinstance(case, ArmCase)
        model = case.model()
        assert model.length > 0
        slide = case.equilibrium().slide
        assert math.isfinite(slide)
    except (ParameterError, ValueError) as error:
        _one_line(error)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.one_of(st.sampled_from(ARM_NAMES), st.text(max_size=8)), values,
                       max_size=8))
def test_fuzz_the_loader_alone(params):
    """Without the schema in front (a caller passing its own mapping): an ArmCase whose
    numbers are finite, or a one-line ValueError naming the parameter."""
    try:
        case = arm_case_from_parameters(params)
    except ValueError as error:
        _one_line(error)
        return
    assert isinstance(case, ArmCase)
    numbers = [case.arm.length, case.arm.outer_radius, case.arm.inner_radius,
               case.target.radius, case.target.theta, case.initial_theta, case.initial_phi]
    assert all(math.isfinite(v) for v in numbers)


@settings(max_examples=300, deadline=None)
@given(st.one_of(_near_defaults(NODE_NAMES),
                 st.dictionaries(st.sampled_from(NODE_NAMES), values, max_size=6)))
def test_fuzz_the_plant_configuration(params):
    try:
        config = PlantConfig.from_parameters(params)
    except ParameterError as error:
        _one_line(error)
        assert str(error).split(":")[0] in params
        return
    assert config.timing_mode in ("lockstep", "realtime")


@pytest.mark.parametrize(("params", "message"), [
    ({"length_in": "long"}, "length_in"),
    ({"plant_elements": 0}, "plant_elements"),
    ({"inner_radius_in": 2.0, "outer_radius_in": 1.0}, "inner_radius"),
    ({"target_radius_in": 0.1}, "target radius"),
])
def test_examples_of_refused_cases(params, message):
    with pytest.raises(ValueError, match=message):
        case = arm_case_from_parameters(arm_parameters(params))
        case.equilibrium()
