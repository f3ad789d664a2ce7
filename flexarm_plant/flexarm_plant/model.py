"""Arm description and its finite-element beam model.

Pure numpy; no ROS. One model serves the 12-element plant and the
4-element observer: build it with ``ArmParameters(..., elements=n)``.

Conventions (see docs/model.md §1, §3 and §5):

* nodes ``i = 0..n`` at ``X_i = i l / n``; node 0 is clamped at the hub;
* element stiffness eq (14), assembly, clamp, static condensation eq (19);
* lumped masses: half of each element's mass at each end node, payloads added
  at their nodes (the tip payload at node ``n``);
* both bending planes share the same condensed stiffness ``K``;
* optional modal damping ``D`` of eq (92), built on the beam-only mass.

All quantities are SI (m, kg, Pa, s).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

STANDARD_GRAVITY = 9.81  # m/s^2, the paper's value


@dataclass(frozen=True)
class ArmParameters:
    """Physical description of the flexible arm (SI units).

    Attributes
    ----------
    length : float
        Flexible beam length ``l`` (m).
    outer_radius, inner_radius : float
        Tube radii ``r_o``, ``r_i`` (m).
    elements : int
        Number of beam elements ``n``.
    youngs_modulus : float
        ``E`` (Pa).
    density : float
        ``rho`` (kg/m^3).
    tip_payload : float
        Payload mass ``m^a`` at the tip node ``n`` (kg).
    node_payloads : tuple of (float, float)
        Extra payloads as ``(X, mass)``: each is added to the node nearest to
        the material coordinate ``X`` (m) along the beam (node 0 excluded).
    damping_ratio : float
        Structural damping ratio ``beta`` of eq (92); 0 disables damping.
    gravity : float
        ``g`` (m/s^2).
    hub_inertia, hub_mass, hub_length : float
        Hub transverse inertia ``I_h`` (kg m^2), mass ``m_h`` (kg), length
        ``L_h`` (m); used only by the joint torques (eqs 30-31).
    """

    length: float
    outer_radius: float
    inner_radius: float
    elements: int = 12
    youngs_modulus: float = 6.895e10
    density: float = 2713.0
    tip_payload: float = 0.0
    node_payloads: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    damping_ratio: float = 0.0
    gravity: float = STANDARD_GRAVITY
    hub_inertia: float = 0.0
    hub_mass: float = 0.0
    hub_length: float = 0.0

    def __post_init__(self) -> None:
        checks = {
            "length": self.length > 0,
            "outer_radius": self.outer_radius > 0,
            "inner_radius": 0 <= self.inner_radius < self.outer_radius,
            "elements": int(self.elements) == self.elements and self.elements >= 1,
            "youngs_modulus": self.youngs_modulus > 0,
            "density": self.density > 0,
            "tip_payload": self.tip_payload >= 0,
            "damping_ratio": 0 <= self.damping_ratio < 1,
            "gravity": self.gravity >= 0,
        }
        for name, ok in checks.items():
            if not ok or not np.isfinite(float(getattr(self, name))):
                raise ValueError(f"invalid arm parameter {name}={getattr(self, name)!r}")
        for x, mass in self.node_payloads:
            if not (0 < x <= self.length) or mass < 0:
                raise ValueError(f"invalid node payload (X={x}, mass={mass})")

    def with_elements(self, elements: int) -> ArmParameters:
        """The same arm discretised with another number of elements."""
        return replace(self, elements=int(elements))


def element_stiffness(youngs_modulus: float, second_moment: float, length: float) -> np.ndarray:
    """Element stiffness matrix, eq (14), DOF order ``(U_{i-1}, U_i, S_{i-1}, S_i)``."""
    li = length
    k = youngs_modulus * second_moment / li**3
    return k * np.array(
        [
            [12.0, -12.0, 6 * li, 6 * li],
            [-12.0, 12.0, -6 * li, -6 * li],
            [6 * li, -6 * li, 4 * li**2, 2 * li**2],
            [6 * li, -6 * li, 2 * li**2, 4 * li**2],
        ]
    )


def condensed_stiffness(
    youngs_modulus: float, second_moment: float, element_lengths: np.ndarray
) -> np.ndarray:
    """Assemble, clamp node 0 and condense out the slopes (eqs 15-19).

    Returns the ``n x n`` matrix ``K = K_a - K_b K_d^{-1} K_c`` acting on the
    nodal displacements ``U_1..U_n``.
    """
    n = len(element_lengths)
    size = 2 * (n + 1)  # global DOFs (U_0..U_n, S_0..S_n)
    glob = np.zeros((size, size))
    for i, li in enumerate(element_lengths, start=1):
        dofs = [i - 1, i, n + 1 + i - 1, n + 1 + i]
        glob[np.ix_(dofs, dofs)] += element_stiffness(youngs_modulus, second_moment, li)
    free_u = np.arange(1, n + 1)
    free_s = np.arange(n + 2, 2 * n + 2)
    k_a = glob[np.ix_(free_u, free_u)]
    k_b = glob[np.ix_(free_u, free_s)]
    k_c = glob[np.ix_(free_s, free_u)]
    k_d = glob[np.ix_(free_s, free_s)]
    stiffness = k_a - k_b @ np.linalg.solve(k_d, k_c)  # eq (19)
    return 0.5 * (stiffness + stiffness.T)


class ArmModel:
    """Finite-element model of one arm (any number of elements).

    Attributes (computed once, SI units; arrays index nodes ``1..n``):

    ``n``, ``node_positions`` ``X_i`` (n,), ``element_lengths`` (n,),
    ``area``, ``second_moment``, ``stiffness`` ``K`` (n, n), ``beam_mass``
    (n,), ``mass`` ``m_i`` (n,, payload included), ``root_mass`` ``m_0``,
    ``damping`` ``D`` (n, n).
    """

    def __init__(self, params: ArmParameters):
        self.params = params
        self.n = n = int(params.elements)
        self.element_lengths = np.full(n, params.length / n)
        self.node_positions = np.cumsum(self.element_lengths)
        self.area = np.pi * (params.outer_radius**2 - params.inner_radius**2)
        self.second_moment = np.pi / 4 * (params.outer_radius**4 - params.inner_radius**4)
        self.stiffness = condensed_stiffness(
            params.youngs_modulus, self.second_moment, self.element_lengths
        )
        rho_a = params.density * self.area
        lumps = rho_a * self.element_lengths / 2
        self.beam_mass = lumps.copy()
        self.beam_mass[:-1] += lumps[1:]
        self.root_mass = lumps[0]
        self.mass = self.beam_mass.copy()
        self.mass[-1] += params.tip_payload
        for x, payload in params.node_payloads:
            node = int(np.argmin(np.abs(self.node_positions - x)))
            self.mass[node] += payload
        self.damping = modal_damping(self.stiffness, self.beam_mass, params.damping_ratio)

    @property
    def length(self) -> float:
        return self.params.length

    @property
    def gravity(self) -> float:
        return self.params.gravity

    @cached_property
    def flexibility(self) -> np.ndarray:
        """``K^{-1}`` (m/N): the cantilever flexibility matrix."""
        return np.linalg.inv(self.stiffness)

    @cached_property
    def gravity_shape(self) -> np.ndarray:
        """``w = K^{-1} m 1`` (m s^2): the static sag per unit of ``g sin(phi)`` (eq 25)."""
        return np.linalg.solve(self.stiffness, self.mass)

    @property
    def horizontal_tip_sag(self) -> float:
        """``delta_0 = g w_n`` (m): tip sag of the horizontal arm under full gravity."""
        return self.gravity * float(self.gravity_shape[-1])

    def static_deflection(self, phi: float) -> np.ndarray:
        """``U_z^f = -g sin(phi) K^{-1} m 1`` (m), eq (25), at joint angle ``phi``."""
        return -self.gravity * np.sin(phi) * self.gravity_shape

    @cached_property
    def stiffness_over_mass(self) -> np.ndarray:
        """``m^{-1} K`` (1/s^2)."""
        return self.stiffness / self.mass[:, None]

    @cached_property
    def damping_over_mass(self) -> np.ndarray:
        """``m^{-1} D`` (1/s)."""
        return self.damping / self.mass[:, None]

    @cached_property
    def modes(self) -> tuple[np.ndarray, np.ndarray]:
        """Natural frequencies (rad/s, ascending) and mass-normalised mode shapes.

        Solves ``det(K - omega^2 m) = 0`` with the full mass (payload
        included); columns ``Z[:, i]`` satisfy ``Z^T m Z = I``.
        """
        return generalized_modes(self.stiffness, self.mass)

    @property
    def natural_frequencies(self) -> np.ndarray:
        return self.modes[0]

    @property
    def total_beam_mass(self) -> float:
        return float(self.params.density * self.area * self.params.length)

    @property
    def payload_ratio(self) -> float:
        """``R``: payload mass over the beam's mass."""
        total_payload = self.params.tip_payload + sum(m for _, m in self.params.node_payloads)
        return total_payload / self.total_beam_mass


def generalized_modes(stiffness: np.ndarray, mass: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``K Z = omega^2 m Z`` for diagonal ``m``; eqs (90)-(91).

    Returns ``(omega, Z)`` with ``omega`` ascending (rad/s) and ``Z^T m Z = I``.
    """
    root = np.sqrt(mass)
    symmetric = stiffness / root[:, None] / root[None, :]
    eigval, vec = np.linalg.eigh(0.5 * (symmetric + symmetric.T))
    shapes = vec / root[:, None]
    return np.sqrt(np.clip(eigval, 0.0, None)), shapes


def modal_damping(stiffness: np.ndarray, mass: np.ndarray, ratio: float) -> np.ndarray:
    """Damping matrix of eq (92): ``D = 2 beta m [sum_i omega_i Z_i Z_i^T] m``.

    ``mass`` is the structure's own (beam-only) lumped mass; every mode of
    ``(K, m)`` then gets the damping ratio ``beta`` (eq 93).
    """
    n = len(mass)
    if ratio == 0.0:
        return np.zeros((n, n))
    omega, shapes = generalized_modes(stiffness, mass)
    weighted = (shapes * omega) @ shapes.T
    damping = 2.0 * ratio * (mass[:, None] * weighted * mass[None, :])
    return 0.5 * (damping + damping.T)
