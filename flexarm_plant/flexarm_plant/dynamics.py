"""Nonlinear arm dynamics in physical variables (eqs 1-12, 20-22, 30-34, 55, 94-95).

State vector ``z`` (length ``4n + 4``), joints first, then the nodes::

    z = [theta, phi, theta_dot, phi_dot, U_y(1..n), U_z(1..n), U_y_dot(1..n), U_z_dot(1..n)]

Controls ``u = (theta_ddot, phi_ddot)`` (rad/s^2), eqs (50)-(51). The slide
``d`` is a constant of the motion. The equations of motion are eq (20) with
damping (89) in each bending plane,

    U'' = -m^{-1} K U - m^{-1} D U' + F(theta, phi, rates, U, U', u),

with the full, unlinearised forcing (21)-(22). They split as
``z' = L z + g(z, u)`` with the constant linear operator ``L`` (structure and
the kinematic chain) and the forcing ``g`` (nonzero only in the acceleration rows),
the split the exponential integrator uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import ArmModel


@dataclass(frozen=True)
class StateLayout:
    """Index slices into the state vector for ``n`` elements.

    ``z = [theta, phi, theta_dot, phi_dot, U_y(1..n), U_z(1..n), U_y_dot(1..n), U_z_dot(1..n)]``
    so that ``z[4:].reshape(4, n)`` is ``[U_y; U_z; U_y_dot; U_z_dot]``.
    """

    n: int

    @property
    def size(self) -> int:
        return 4 * self.n + 4

    theta = 0
    phi = 1
    theta_dot = 2
    phi_dot = 3

    @property
    def u_y(self) -> slice:
        return slice(4, 4 + self.n)

    @property
    def u_z(self) -> slice:
        return slice(4 + self.n, 4 + 2 * self.n)

    @property
    def u_y_dot(self) -> slice:
        return slice(4 + 2 * self.n, 4 + 3 * self.n)

    @property
    def u_z_dot(self) -> slice:
        return slice(4 + 3 * self.n, 4 + 4 * self.n)

    @property
    def forcing_rows(self) -> np.ndarray:
        """Rows where ``g`` can be nonzero: ``theta_ddot, phi_ddot, U_y'', U_z''``."""
        return np.concatenate(([2, 3], np.arange(4 + 2 * self.n, 4 + 4 * self.n)))

    def pack(self, theta, phi, u_y, u_z, theta_dot=0.0, phi_dot=0.0, u_y_dot=None, u_z_dot=None):
        """Build a state vector from its parts (arrays of length ``n``)."""
        z = np.zeros(self.size)
        z[0], z[1], z[2], z[3] = theta, phi, theta_dot, phi_dot
        z[self.u_y] = u_y
        z[self.u_z] = u_z
        if u_y_dot is not None:
            z[self.u_y_dot] = u_y_dot
        if u_z_dot is not None:
            z[self.u_z_dot] = u_z_dot
        return z


def rotation(theta: float, phi: float) -> np.ndarray:
    """``Q(theta, phi)`` of eq (2): arm ("home") frame to the fixed frame."""
    st, ct = math.sin(theta), math.cos(theta)
    sp, cp = math.sin(phi), math.cos(phi)
    return np.array([[sp * ct, -st, -cp * ct], [sp * st, ct, -cp * st], [cp, 0.0, sp]])


def rotation_rates(
    phi: float, theta_dot: float, phi_dot: float, theta_ddot: float, phi_ddot: float
) -> tuple[np.ndarray, np.ndarray]:
    """``P = Q^T Q''`` (eq 10, corrected) and ``R = 2 Q^T Q'`` (eq 11)."""
    sp, cp = math.sin(phi), math.cos(phi)
    td, pd, tdd, pdd = theta_dot, phi_dot, theta_ddot, phi_ddot
    p = np.array(
        [
            [-sp * sp * td * td - pd * pd, -sp * tdd, pdd + sp * cp * td * td],
            [sp * tdd + 2 * cp * td * pd, -td * td, -cp * tdd + 2 * sp * td * pd],
            [-pdd + sp * cp * td * td, cp * tdd, -cp * cp * td * td - pd * pd],
        ]
    )
    r = np.array(
        [[0.0, -2 * sp * td, 2 * pd], [2 * sp * td, 0.0, -2 * cp * td], [-2 * pd, 2 * cp * td, 0.0]]
    )
    return p, r


class ArmDynamics:
    """Equations of motion of one arm at a fixed slide ``d``.

    Parameters
    ----------
    model : ArmModel
        The finite-element model (any ``n``).
    slide : float
        The constant slide ``d`` (m).
    """

    def __init__(self, model: ArmModel, slide: float):
        self.model = model
        self.slide = float(slide)
        self.layout = StateLayout(model.n)
        self.n = model.n
        self.lever = model.node_positions + self.slide  # X_i + d (m)
        self._gravity = model.gravity
        self._basis = np.ones((6, self.n))  # rows: X_i + d, U_y, U_z, U_y', U_z', 1
        self._basis[0] = self.lever

    # -- linear / forcing split ---------------------------------------------------------
    def linear_operator(self) -> np.ndarray:
        """Constant ``L`` of ``z' = L z + g``: kinematics, ``-m^{-1}K`` and ``-m^{-1}D`` (89)."""
        n = self.n
        op = np.zeros((4 * n + 4, 4 * n + 4))
        op[0, 2] = op[1, 3] = 1.0
        op[4 : 4 + 2 * n, 4 + 2 * n :] = np.eye(2 * n)
        k_m, d_m = self.model.stiffness_over_mass, self.model.damping_over_mass
        for plane in (0, 1):
            rows = slice(4 + (2 + plane) * n, 4 + (3 + plane) * n)
            op[rows, 4 + plane * n : 4 + (plane + 1) * n] = -k_m
            op[rows, 4 + (2 + plane) * n : 4 + (3 + plane) * n] = -d_m
        return op

    def forcing(self, z: np.ndarray, u) -> np.ndarray:
        """Forcing ``[u_1, u_2, F_y(1..n), F_z(1..n)]`` on ``layout.forcing_rows``, (21)-(22)."""
        n = self.n
        u1, u2 = float(u[0]), float(u[1])
        phi, td, pd = float(z[1]), float(z[2]), float(z[3])
        sp, cp = math.sin(phi), math.cos(phi)
        tt = td * td
        # rows: coefficients of [X_i + d, U_y, U_z, U_y', U_z', 1] in F_y (21) and F_z (22)
        coeff = np.array(
            [
                [
                    -(sp * u1 + 2 * cp * pd * td),
                    tt,
                    cp * u1 - 2 * sp * pd * td,
                    0.0,
                    2 * cp * td,
                    0.0,
                ],
                [
                    u2 - sp * cp * tt,
                    -cp * u1,
                    cp * cp * tt + pd * pd,
                    -2 * cp * td,
                    0.0,
                    -self._gravity * sp,
                ],
            ]
        )
        self._basis[1:5] = z[4:].reshape(4, n)
        out = np.empty(2 * n + 2)
        out[0], out[1] = u1, u2
        out[2:] = (coeff @ self._basis).ravel()
        return out

    def derivative(self, z: np.ndarray, u) -> np.ndarray:
        """Full time derivative ``z'`` (for reference integrators and checks)."""
        n = self.n
        dz = np.empty_like(z)
        dz[0], dz[1] = z[2], z[3]
        dz[4 : 4 + 2 * n] = z[4 + 2 * n :]
        g = self.forcing(z, u)
        dz[2], dz[3] = g[0], g[1]
        k_m, d_m = self.model.stiffness_over_mass, self.model.damping_over_mass
        flex = z[4:].reshape(4, n)
        acc = g[2:].reshape(2, n) - flex[:2] @ k_m.T - flex[2:] @ d_m.T
        dz[4 + 2 * n :] = acc.ravel()
        return dz

    # -- outputs ---------------------------------------------------------------------------
    def tip_position(self, z: np.ndarray) -> np.ndarray:
        """Tip position ``x_n^*`` in the fixed frame (m), eq (55)."""
        n = self.n
        local = np.array([self.model.length + self.slide, z[3 + n], z[3 + 2 * n]])
        return rotation(z[0], z[1]) @ local

    def node_positions_fixed(self, z: np.ndarray) -> np.ndarray:
        """Fixed-frame positions of nodes ``0..n`` (m), shape ``(n + 1, 3)``, eq (2)."""
        n = self.n
        local = np.zeros((n + 1, 3))
        local[:, 0] = np.concatenate(([0.0], self.model.node_positions)) + self.slide
        local[1:, 1] = z[4 : 4 + n]
        local[1:, 2] = z[4 + n : 4 + 2 * n]
        return local @ rotation(z[0], z[1]).T

    def tip_angles(self, z: np.ndarray) -> tuple[float, float]:
        """``(theta_tip, phi_tip)`` (rad), eqs (94)-(95)."""
        x, y, zz = self.tip_position(z)
        return math.atan2(y, x), math.acos(
            max(-1.0, min(1.0, zz / math.sqrt(x * x + y * y + zz * zz)))
        )

    def accelerations(self, z: np.ndarray, u) -> np.ndarray:
        """Nodal accelerations ``(U_y'', U_z'')`` (m/s^2), shape ``(2, n)``."""
        dz = self.derivative(z, u)
        return dz[4 + 2 * self.n :].reshape(2, self.n)

    def joint_torques(self, z: np.ndarray, u) -> tuple[float, float]:
        """Joint torques ``(T_theta, T_phi)`` (N m), eqs (30)-(31).

        Sums over nodes ``0..n`` (node 0 carries ``m_0``) plus the hub terms.
        """
        m = self.model
        n = self.n
        lay = self.layout
        theta, phi = z[0], z[1]
        td, pd = z[lay.theta_dot], z[lay.phi_dot]
        p, r = rotation_rates(phi, td, pd, float(u[0]), float(u[1]))
        q = rotation(theta, phi)
        x = np.zeros((n + 1, 3))
        x[:, 0] = np.concatenate(([0.0], m.node_positions)) + self.slide
        x[1:, 1], x[1:, 2] = z[lay.u_y], z[lay.u_z]
        v = np.zeros((n + 1, 3))
        v[1:, 1], v[1:, 2] = z[lay.u_y_dot], z[lay.u_z_dot]
        a = np.zeros((n + 1, 3))
        a[1:, 1:] = self.accelerations(z, u).T
        masses = np.concatenate(([m.root_mass], m.mass))
        a_fixed = (x @ p.T + v @ r.T + a) @ q.T  # a* = Q(P x + R v + a), eqs (5), (9)
        f = -masses[:, None] * a_fixed
        f[:, 2] -= masses * m.gravity  # eq (8)
        xs = x @ q.T
        ct, st = math.cos(theta), math.sin(theta)
        sp, cp = math.sin(phi), math.cos(phi)
        p_ = m.params
        hub_lever = p_.hub_length / 2 - self.slide
        hub_inertia = p_.hub_inertia + p_.hub_mass * hub_lever**2
        t_theta = float(np.sum(f[:, 0] * xs[:, 1] - f[:, 1] * xs[:, 0]))
        t_theta += hub_inertia * (sp * sp * u[0] + 2 * sp * cp * pd * td)  # eq (30)
        t_phi = float(
            np.sum(
                f[:, 2] * (xs[:, 0] * ct + xs[:, 1] * st) - xs[:, 2] * (f[:, 0] * ct + f[:, 1] * st)
            )
        )
        t_phi += hub_inertia * (u[1] - sp * cp * td * td) + p_.hub_mass * m.gravity * hub_lever * sp
        return t_theta, t_phi

    def mechanical_energy(self, z: np.ndarray) -> float:
        """Strain + kinetic (in the arm frame) + gravity energy of the flexible part (J).

        Conserved when the joints are held still and ``beta = 0``.
        """
        m = self.model
        lay = self.layout
        uy, uz = z[lay.u_y], z[lay.u_z]
        uyd, uzd = z[lay.u_y_dot], z[lay.u_z_dot]
        kinetic = 0.5 * float(m.mass @ (uyd**2 + uzd**2))
        strain = 0.5 * float(uy @ m.stiffness @ uy + uz @ m.stiffness @ uz)
        # height of node i: cos(phi)(X_i + d) + sin(phi) U_z(i); only U_z varies
        potential = m.gravity * math.sin(z[1]) * float(m.mass @ uz)
        return kinetic + strain + potential

    def static_state(self, theta: float, phi: float) -> np.ndarray:
        """The arm at rest in static equilibrium at joint angles ``(theta, phi)``."""
        return self.layout.pack(theta, phi, np.zeros(self.n), self.model.static_deflection(phi))
