"""The arm, its target and its initial state from ROS-style parameters.

Case files (``flexarm_bringup/config/figN.yaml``) and node parameters use the
paper's units at the edge (inches, degrees, pound-force); this module is the
one place that turns them into SI (:class:`ArmCase`). Pure Python, no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .dynamics import ArmDynamics
from .equilibrium import Equilibrium, Target, solve_target
from .model import STANDARD_GRAVITY, ArmModel, ArmParameters

INCH = 0.0254  # m
POUND_FORCE = 4.4482216152605  # N

INITIAL_DEFLECTIONS = ("deflected", "undeformed")

#: Parameters shared by every node (the ``/**`` section of a case file), with defaults.
ARM_PARAMETER_DEFAULTS: dict[str, Any] = {
    "case": "custom",
    "length_in": 240.0,
    "outer_radius_in": 1.0,
    "inner_radius_in": 0.9,
    "youngs_modulus_pa": 6.895e10,
    "density_kg_m3": 2713.0,
    "tip_payload_lbf": 40.0,
    "gravity_m_s2": STANDARD_GRAVITY,
    "plant_elements": 12,
    "target_radius_in": 250.0,
    "target_theta_deg": 45.0,
    "target_phi_deg": 45.0,
    "initial_theta_deg": 0.0,
    "initial_phi_deg": 90.0,
    "initial_deflection": "deflected",
}

#: The paper's steel damping ratio beta (eq 92), the live default: undamped (beta = 0) the
#: paper's loop is only marginally stable and a long run drifts off (docs/reproduction.md);
#: the paper's figures are reproduced at beta = 0, passed explicitly.
STEEL_DAMPING_RATIO = 0.002

#: Plant-only parameters (the ``/**/plant`` section), with defaults.
PLANT_PARAMETER_DEFAULTS: dict[str, Any] = {
    "damping_ratio": STEEL_DAMPING_RATIO,
    "hub_inertia_kg_m2": 0.0,
    "hub_mass_kg": 0.0,
    "hub_length_m": 0.0,
}


@dataclass(frozen=True)
class ArmCase:
    """One arm configuration in SI units, as the plant sees it.

    Attributes
    ----------
    name : str
    arm : ArmParameters
        The plant's arm (``plant_elements`` elements, damping included).
    target : Target
    initial_theta, initial_phi : float
        Initial joint angles (rad).
    initial_deflection : str
        ``"deflected"`` (at rest in static equilibrium) or ``"undeformed"``.
    """

    name: str
    arm: ArmParameters
    target: Target
    initial_theta: float
    initial_phi: float
    initial_deflection: str = "deflected"

    def model(self, elements: int | None = None) -> ArmModel:
        arm = self.arm if elements is None else self.arm.with_elements(elements)
        return ArmModel(arm)

    def equilibrium(self) -> Equilibrium:
        """The final state from the plant model (docs/model.md §6, eqs (23)-(29))."""
        return solve_target(self.model(), self.target)

    def initial_state(self, dynamics: ArmDynamics):
        """Initial state vector of ``dynamics`` (any number of elements)."""
        if self.initial_deflection == "deflected":
            return dynamics.static_state(self.initial_theta, self.initial_phi)
        n = dynamics.n
        return dynamics.layout.pack(self.initial_theta, self.initial_phi, [0.0] * n, [0.0] * n)


def _number(params: Mapping[str, Any], key: str) -> float:
    value = params[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"parameter {key!r} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"parameter {key!r} must be finite, got {value!r}")
    return value


def arm_case_from_parameters(params: Mapping[str, Any]) -> ArmCase:
    """Build an :class:`ArmCase` from case-file / node parameters (paper units).

    Missing keys take :data:`ARM_PARAMETER_DEFAULTS` and
    :data:`PLANT_PARAMETER_DEFAULTS`. Raises ``ValueError`` naming the bad
    parameter.
    """
    p = {**ARM_PARAMETER_DEFAULTS, **PLANT_PARAMETER_DEFAULTS, **dict(params)}
    gravity = _number(p, "gravity_m_s2")
    elements = p["plant_elements"]
    if isinstance(elements, bool) or not isinstance(elements, int) or elements < 1:
        raise ValueError(f"parameter 'plant_elements' must be a positive integer, got {elements!r}")
    deflection = p["initial_deflection"]
    if deflection not in INITIAL_DEFLECTIONS:
        raise ValueError(
            f"parameter 'initial_deflection' must be one of {INITIAL_DEFLECTIONS}, "
            f"got {deflection!r}"
        )
    payload_weight = _number(p, "tip_payload_lbf") * POUND_FORCE
    arm = ArmParameters(
        length=_number(p, "length_in") * INCH,
        outer_radius=_number(p, "outer_radius_in") * INCH,
        inner_radius=_number(p, "inner_radius_in") * INCH,
        elements=elements,
        youngs_modulus=_number(p, "youngs_modulus_pa"),
        density=_number(p, "density_kg_m3"),
        tip_payload=payload_weight / gravity if gravity > 0 else 0.0,
        damping_ratio=_number(p, "damping_ratio"),
        gravity=gravity,
        hub_inertia=_number(p, "hub_inertia_kg_m2"),
        hub_mass=_number(p, "hub_mass_kg"),
        hub_length=_number(p, "hub_length_m"),
    )
    target = Target(
        radius=_number(p, "target_radius_in") * INCH,
        theta=math.radians(_number(p, "target_theta_deg")),
        phi=math.radians(_number(p, "target_phi_deg")),
    )
    return ArmCase(
        name=str(p["case"]),
        arm=arm,
        target=target,
        initial_theta=math.radians(_number(p, "initial_theta_deg")),
        initial_phi=math.radians(_number(p, "initial_phi_deg")),
        initial_deflection=deflection,
    )
