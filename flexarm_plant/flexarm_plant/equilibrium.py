"""Static target solution: joint angles, slide and static sag (eqs 23-29).

Given a target tip position, find ``theta^f``, ``phi^f``, the slide ``d`` and
``U_z^f`` so that the statically deflected arm puts its tip on the target
(docs/model.md §6). Angles in radians, lengths in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from .model import ArmModel


class NoEquilibriumError(ValueError):
    """The target cannot be reached by the statically deflected arm."""


@dataclass(frozen=True)
class Target:
    """Target tip position in spherical form (m, rad).

    ``phi`` is the polar angle from +z, ``theta`` the azimuth from +x.
    """

    radius: float
    theta: float
    phi: float

    @classmethod
    def from_cartesian(cls, x: float, y: float, z: float) -> Target:
        radius = math.sqrt(x * x + y * y + z * z)
        if radius == 0.0:
            raise NoEquilibriumError("the target is at the joint centre")
        return cls(radius, math.atan2(y, x), math.acos(max(-1.0, min(1.0, z / radius))))

    @property
    def cartesian(self) -> np.ndarray:
        s = math.sin(self.phi)
        return self.radius * np.array(
            [s * math.cos(self.theta), s * math.sin(self.theta), math.cos(self.phi)]
        )


@dataclass(frozen=True)
class Equilibrium:
    """Final (target) state of the arm."""

    theta: float  # theta^f (rad)
    phi: float  # phi^f (rad)
    slide: float  # d (m)
    u_z: np.ndarray  # U_z^f at nodes 1..n (m)
    target: Target

    @property
    def tip_deflection(self) -> float:
        """``Delta = U_z^f(n)`` (m); negative: the arm droops."""
        return float(self.u_z[-1])


def solve_target(
    model: ArmModel, target: Target, require_positive_slide: bool = False
) -> Equilibrium:
    """Solve eqs (25)-(29) for the final state that reaches ``target``.

    With ``k = delta_0 / r^t < 1`` the scalar equation
    ``h(phi) = phi + asin(delta_0 sin(phi) / r^t) - phi^t = 0`` has a unique
    root in ``[0, phi^t]`` (docs/model.md §6). Raises
    :class:`NoEquilibriumError` where no solution exists.
    """
    radius, phi_t = float(target.radius), float(target.phi)
    if not (radius > 0 and math.isfinite(radius)):
        raise NoEquilibriumError(f"target radius must be positive and finite, got {radius}")
    if not (0.0 <= phi_t <= math.pi):
        raise NoEquilibriumError(f"target polar angle must lie in [0, pi], got {phi_t}")
    sag = model.horizontal_tip_sag
    k = sag / radius
    if k >= 1.0:
        raise NoEquilibriumError(
            f"the horizontal tip sag {sag:.4g} m is not smaller than the target radius "
            f"{radius:.4g} m: no static configuration reaches the target"
        )

    def residual(phi: float) -> float:  # h(phi), from (28)-(29)
        return phi + math.asin(k * math.sin(phi)) - phi_t

    if phi_t == 0.0:
        phi_f = 0.0
    else:
        phi_f = brentq(residual, 0.0, phi_t, xtol=1e-15, rtol=4 * np.finfo(float).eps)
    delta = -sag * math.sin(phi_f)
    slide = math.sqrt(radius**2 - delta**2) - model.length  # eq (28)
    if require_positive_slide and slide < 0:
        raise NoEquilibriumError(f"the target needs a negative slide d = {slide:.4g} m")
    return Equilibrium(
        theta=float(target.theta),  # eq (27)
        phi=float(phi_f),
        slide=float(slide),
        u_z=model.static_deflection(phi_f),  # eq (25)
        target=target,
    )
