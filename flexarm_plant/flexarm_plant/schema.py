"""Parameter schemas: one description of a node's parameters, read by the core and the node.

A :class:`ParameterSpec` names a parameter as the node declares it (edge units: degrees,
inches, as in the case files) and says how to check it and convert it to SI. A
:class:`Schema` is the ordered set of a node's specs; the validated dataclasses of the core
are built from :meth:`Schema.parse`, and the node's declarations with descriptors from the same
specs (:func:`flexarm_plant.ros_support.declare_schema`), so a range or a description is
written once. No ROS here.
"""

from __future__ import annotations

import array
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any


class ParameterError(ValueError):
    """A parameter value that its schema refuses; the message is one line naming it."""


_KINDS: dict[type, str] = {bool: "bool", int: "integer", float: "number", str: "string",
                           list: "list"}


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter.

    Parameters
    ----------
    name : str
        The parameter's name as declared by the node.
    default : bool, int, float, str or list
        Its default, in edge units; its Python type is the parameter's type.
    description : str
        One line for the descriptor (``ros2 param describe``).
    unit : str
        Edge unit shown in the description and errors (``"deg"``, ``"s"``); empty if none.
    bounds : tuple of float, optional
        Inclusive ``(low, high)`` in edge units, for numbers (a descriptor range).
    choices : tuple of str, optional
        Allowed values of a string parameter.
    read_only : bool
        Fixed after the node starts.
    to_si : callable, optional
        Converts the edge value to the core's SI value (e.g. ``math.radians``).
    check : callable, optional
        Extra check of the edge value: returns the reason for refusing it, or None.
    """

    name: str
    default: Any
    description: str
    unit: str = ""
    bounds: tuple[float, float] | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    to_si: Callable[[Any], Any] | None = None
    check: Callable[[Any], str | None] | None = None

    @property
    def kind(self) -> type:
        return type(self.default)

    @property
    def type_name(self) -> str:
        return _KINDS.get(self.kind, self.kind.__name__)

    @property
    def constraints(self) -> str:
        """The allowed values in words (the descriptor's ``additional_constraints``)."""
        unit = f" {self.unit}" if self.unit else ""
        if self.choices is not None:
            return "one of: " + ", ".join(self.choices)
        if self.bounds is not None:
            return f"{self.type_name} in [{self.bounds[0]:g}, {self.bounds[1]:g}]{unit}"
        return self.type_name + unit

    def coerce(self, value: Any) -> Any:
        """``value`` as this parameter's type (an int for a float parameter is taken)."""
        kind = self.kind
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if kind is list and isinstance(value, tuple | array.array):
            value = list(value)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ParameterError(
                f"{self.name}: expected {self.type_name}, got {value!r} "
                f"({_KINDS.get(type(value), type(value).__name__)}); allowed: {self.constraints}")
        return value

    def validate(self, value: Any) -> Any:
        """The checked edge value; raises :class:`ParameterError` naming the parameter."""
        value = self.coerce(value)
        if isinstance(value, float) and not math.isfinite(value):
            raise ParameterError(f"{self.name}: must be finite, got {value!r}; "
                                 f"allowed: {self.constraints}")
        if self.bounds is not None and isinstance(value, (int, float)):
            low, high = self.bounds
            if not low <= value <= high:
                raise ParameterError(f"{self.name}: {value!r} is out of range; "
                                     f"allowed: {self.constraints}")
        if self.choices is not None and value not in self.choices:
            raise ParameterError(f"{self.name}: {value!r} is not allowed; "
                                 f"allowed: {self.constraints}")
        if self.check is not None:
            reason = self.check(value)
            if reason:
                raise ParameterError(f"{self.name}: {reason}")
        return value

    def si(self, value: Any) -> Any:
        """The validated value converted to SI."""
        value = self.validate(value)
        return self.to_si(value) if self.to_si is not None else value


class Schema:
    """The ordered parameters of one node."""

    def __init__(self, specs: Iterable[ParameterSpec]):
        self._specs: dict[str, ParameterSpec] = {}
        for spec in specs:
            if spec.name in self._specs:
                raise ValueError(f"parameter {spec.name!r} is described twice")
            self._specs[spec.name] = spec

    def __iter__(self) -> Iterator[ParameterSpec]:
        return iter(self._specs.values())

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __getitem__(self, name: str) -> ParameterSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise ParameterError(
                f"{name}: no such parameter; known: {', '.join(self._specs)}") from None

    def __add__(self, other: Schema) -> Schema:
        return Schema([*self, *other])

    def names(self) -> list[str]:
        return list(self._specs)

    def defaults(self) -> dict[str, Any]:
        return {spec.name: spec.default for spec in self}

    def validate(self, values: Mapping[str, Any], *, partial: bool = False) -> dict[str, Any]:
        """Checked edge values for every parameter (defaults filled in unless ``partial``).

        Unknown names are refused, so a misspelt override cannot be ignored silently.
        """
        out = {} if partial else self.defaults()
        for name, value in values.items():
            out[name] = self[name].validate(value)
        return out

    def parse(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """SI values for every parameter, from edge values (defaults filled in)."""
        checked = self.validate(values)
        return {name: self[name].si(value) for name, value in checked.items()}
