"""Linear part, nonlinear remainder and measurement of the arm (eqs 37-62, corrected).

For any number of elements ``n`` (the 12-element plant and the 4-element observer alike),
built on :class:`flexarm_plant.model.ArmModel` and the final state
:class:`flexarm_plant.equilibrium.Equilibrium` (``theta^f``, ``phi^f`` and ``d`` from the
*plant* model, docs/model.md §6). Everything follows docs/model.md §8-§9, eqs (37)-(62):

* state vectors (37)-(39), 0-based here: channel 1
  ``alpha_1 = [U_y(1..n), theta', U_y_dot(1..n), theta_dot]``, channel 2
  ``alpha_2 = [U_z'(1..n), phi', U_z_dot(1..n), phi_dot]`` with ``theta' = theta - theta^f``,
  ``phi' = phi - phi^f``, ``U_z' = U_z - U_z^f``; ``U_z^f`` is *this* model's static sag at
  ``phi^f`` (``model.static_deflection(phi_f)``);
* ``alpha_k' = A_k alpha_k + B_k u_k + N_k(alpha, u)`` (40)-(52); with plant damping ``A_k``
  has ``-m^{-1} D`` in the rate block;
* ``delta = (Q^t)^T (x_tip - x^t)`` exactly (58) and its linearisation ``H_k alpha_k`` (59)-(60).

Pure numpy, no ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexarm_plant.dynamics import StateLayout, rotation
from flexarm_plant.equilibrium import Equilibrium
from flexarm_plant.model import ArmModel


def measurement_delta(tip_position, equilibrium: Equilibrium, length: float) -> np.ndarray:
    """Exact measurement ``delta = (Q^t)^T x_tip - [l + d, 0, U_z^f(n)]`` (eq 58), shape (3,).

    ``equilibrium`` is the plant's final state (``Q^t = Q(theta^f, phi^f)``, ``d``,
    ``Delta = U_z^f(n)``), ``length`` the beam length ``l`` (m). ``delta = 0`` at the target;
    ``delta[1]`` (``delta_y``) drives channel 1, ``delta[2]`` (``delta_z``) channel 2.
    """
    tip = np.asarray(tip_position, dtype=float).reshape(3)
    q_t = rotation(equilibrium.theta, equilibrium.phi)
    out = q_t.T @ tip
    out[0] -= length + equilibrium.slide
    out[2] -= equilibrium.tip_deflection
    return out


@dataclass(frozen=True, eq=False)
class LinearModel:
    """The linear model of one arm discretisation about the final state.

    Attributes
    ----------
    model : ArmModel
    theta_f, phi_f, slide : float
        ``theta^f``, ``phi^f`` (rad), ``d`` (m): the plant's final state.
    u_z_f : (n,) array
        This model's ``U_z^f`` at ``phi^f`` (m).
    A1, A2 : (N, N) arrays, ``N = 2n + 2``
    B1, B2 : (N,) arrays
    H1, H2 : (N,) arrays
    damped : bool
        Whether ``A_k`` carries ``-m^{-1} D``.
    """

    model: ArmModel
    theta_f: float
    phi_f: float
    slide: float
    u_z_f: np.ndarray
    A1: np.ndarray
    A2: np.ndarray
    B1: np.ndarray
    B2: np.ndarray
    H1: np.ndarray
    H2: np.ndarray
    damped: bool

    # -- sizes and views ---------------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.model.n

    @property
    def size(self) -> int:
        """``N = 2n + 2``, one channel's state size."""
        return 2 * self.model.n + 2

    @property
    def lever(self) -> np.ndarray:
        """``X_i + d`` (m), nodes 1..n."""
        return self.model.node_positions + self.slide

    @property
    def tip_lever(self) -> float:
        """``l + d`` (m)."""
        return self.model.length + self.slide

    @property
    def angle_index(self) -> int:
        """0-based index of ``theta'`` / ``phi'`` in ``alpha_k``."""
        return self.model.n

    @property
    def rate_index(self) -> int:
        """0-based index of ``theta_dot`` / ``phi_dot`` in ``alpha_k``."""
        return 2 * self.model.n + 1

    @property
    def layout(self) -> StateLayout:
        return StateLayout(self.model.n)

    # -- conversions ------------------------------------------------------------------------
    def state_to_alpha(self, z) -> tuple[np.ndarray, np.ndarray]:
        """Physical state (layout of :mod:`flexarm_plant.dynamics`) -> ``(alpha_1, alpha_2)``."""
        z = np.asarray(z, dtype=float)
        n = self.n
        uy, uz, uyd, uzd = z[4:].reshape(4, n)
        a1 = np.concatenate((uy, [z[0] - self.theta_f], uyd, [z[2]]))
        a2 = np.concatenate((uz - self.u_z_f, [z[1] - self.phi_f], uzd, [z[3]]))
        return a1, a2

    def alpha_to_state(self, alpha_1, alpha_2) -> np.ndarray:
        """``(alpha_1, alpha_2)`` -> physical state vector of :mod:`flexarm_plant.dynamics`."""
        n = self.n
        a1 = np.asarray(alpha_1, dtype=float)
        a2 = np.asarray(alpha_2, dtype=float)
        z = np.empty(4 * n + 4)
        z[0] = a1[n] + self.theta_f
        z[1] = a2[n] + self.phi_f
        z[2] = a1[2 * n + 1]
        z[3] = a2[2 * n + 1]
        z[4 : 4 + n] = a1[:n]
        z[4 + n : 4 + 2 * n] = a2[:n] + self.u_z_f
        z[4 + 2 * n : 4 + 3 * n] = a1[n + 1 : 2 * n + 1]
        z[4 + 3 * n :] = a2[n + 1 : 2 * n + 1]
        return z

    def state_derivative_to_alpha(self, dz) -> tuple[np.ndarray, np.ndarray]:
        """Map a time derivative of the physical state to ``(alpha_1', alpha_2')`` (no offsets)."""
        dz = np.asarray(dz, dtype=float)
        n = self.n
        uy, uz, uyd, uzd = dz[4:].reshape(4, n)
        return (
            np.concatenate((uy, [dz[0]], uyd, [dz[2]])),
            np.concatenate((uz, [dz[1]], uzd, [dz[3]])),
        )

    # -- the model ---------------------------------------------------------------------------
    def remainder(self, alpha_1, alpha_2, u) -> tuple[np.ndarray, np.ndarray]:
        """Exact remainders ``(N_1, N_2)`` of eqs (46)-(49) (corrected), each ``(N,)``.

        ``alpha_k' = A_k alpha_k + B_k u_k + N_k`` holds exactly for the model's nonlinear
        dynamics (20)-(22); ``N_k`` is nonzero only in the displacement-rate rows.
        """
        n = self.n
        a1 = np.asarray(alpha_1, dtype=float)
        a2 = np.asarray(alpha_2, dtype=float)
        u1 = float(u[0])
        phi = self.phi_f + a2[n]
        td, pd = a1[2 * n + 1], a2[2 * n + 1]
        sp, cp = math.sin(phi), math.cos(phi)
        spf, cpf = math.sin(self.phi_f), math.cos(self.phi_f)
        lever = self.lever
        uy = a1[:n]
        uz = a2[:n] + self.u_z_f
        uyd = a1[n + 1 : 2 * n + 1]
        uzd = a2[n + 1 : 2 * n + 1]
        g = self.model.gravity
        n1 = np.zeros(2 * n + 2)
        n2 = np.zeros(2 * n + 2)
        n1[n + 1 : 2 * n + 1] = (
            ((spf - sp) * lever + cp * uz - cpf * self.u_z_f) * u1
            + td * td * uy
            + 2 * cp * td * uzd
            - 2 * (cp * lever + sp * uz) * pd * td
        )  # eq (46)-(47)
        n2[n + 1 : 2 * n + 1] = (
            -cp * uy * u1
            + (cp * cp * uz - sp * cp * lever) * td * td
            + uz * pd * pd
            - 2 * cp * td * uyd
            - g * (sp - spf - cpf * a2[n])
        )  # eq (48)-(49)
        return n1, n2

    def remainder_rows(self, alpha_1, alpha_2, u) -> np.ndarray:
        """The nonzero rows of ``(N_1, N_2)``: shape ``(2, n)``, rows ``n+1..2n`` (0-based) of each.

        Same values as :meth:`remainder` (eqs 46-49), written as a ``(2, 7) @ (7, n)`` product
        on the basis ``[X + d, U_y, U_z, U_y_dot, U_z_dot, 1, U_z^f]`` for speed.
        """
        n = self.n
        u1 = float(u[0])
        phi_p = float(alpha_2[n])
        phi = self.phi_f + phi_p
        td, pd = float(alpha_1[2 * n + 1]), float(alpha_2[2 * n + 1])
        sp, cp = math.sin(phi), math.cos(phi)
        spf, cpf = self._trig_f
        tt = td * td
        basis = self._basis
        basis[1] = alpha_1[:n]
        np.add(alpha_2[:n], self.u_z_f, out=basis[2])
        basis[3] = alpha_1[n + 1 : 2 * n + 1]
        basis[4] = alpha_2[n + 1 : 2 * n + 1]
        coeff = np.array(
            [
                [
                    (spf - sp) * u1 - 2 * cp * pd * td,
                    tt,
                    cp * u1 - 2 * sp * pd * td,
                    0.0,
                    2 * cp * td,
                    0.0,
                    -cpf * u1,
                ],
                [
                    -sp * cp * tt,
                    -cp * u1,
                    cp * cp * tt + pd * pd,
                    -2 * cp * td,
                    0.0,
                    -self.model.gravity * (sp - spf - cpf * phi_p),
                    0.0,
                ],
            ]
        )
        return coeff @ basis

    @property
    def _trig_f(self) -> tuple[float, float]:
        return math.sin(self.phi_f), math.cos(self.phi_f)

    @property
    def _basis(self) -> np.ndarray:
        basis = self.__dict__.get("_basis_cache")
        if basis is None:
            n = self.n
            basis = np.zeros((7, n))
            basis[0] = self.lever
            basis[5] = 1.0
            basis[6] = self.u_z_f
            object.__setattr__(self, "_basis_cache", basis)
        return basis

    def derivative(self, alpha_1, alpha_2, u) -> tuple[np.ndarray, np.ndarray]:
        """``A_k alpha_k + B_k u_k + N_k`` for both channels."""
        n1, n2 = self.remainder(alpha_1, alpha_2, u)
        return (
            self.A1 @ alpha_1 + self.B1 * float(u[0]) + n1,
            self.A2 @ alpha_2 + self.B2 * float(u[1]) + n2,
        )

    def delta_linear(self, alpha_1, alpha_2) -> tuple[float, float]:
        """``(H_1 alpha_1, H_2 alpha_2)``, eqs (59)-(60)."""
        return float(self.H1 @ alpha_1), float(self.H2 @ alpha_2)

    def tip_position(self, alpha_1, alpha_2) -> np.ndarray:
        """Fixed-frame tip position (m) of the state ``(alpha_1, alpha_2)``, eq (55)."""
        n = self.n
        theta = self.theta_f + float(alpha_1[n])
        phi = self.phi_f + float(alpha_2[n])
        local = np.array(
            [self.tip_lever, float(alpha_1[n - 1]), float(alpha_2[n - 1]) + self.u_z_f[-1]]
        )
        return rotation(theta, phi) @ local

    def delta_exact(self, alpha_1, alpha_2, equilibrium: Equilibrium) -> np.ndarray:
        """Exact ``delta(alpha)`` (eq 58) against ``equilibrium`` (the plant's final state)."""
        return measurement_delta(
            self.tip_position(alpha_1, alpha_2), equilibrium, self.model.length
        )


def linear_model(
    model: ArmModel, equilibrium: Equilibrium, include_damping: bool = True
) -> LinearModel:
    """Build ``A_k, B_k, H_k`` (eqs 42-45, 52, 59-60, corrected) for ``model`` at ``equilibrium``.

    ``equilibrium`` supplies ``theta^f, phi^f, d`` (from the plant model); ``U_z^f`` in ``b_1``
    and ``h_1`` is this model's own static sag at ``phi^f``. The rate block of ``A_k`` gets
    ``-m^{-1} D`` when ``include_damping`` and the model has damping.
    """
    n = model.n
    size = 2 * n + 2
    phi_f = float(equilibrium.phi)
    slide = float(equilibrium.slide)
    u_z_f = model.static_deflection(phi_f)
    sp, cp = math.sin(phi_f), math.cos(phi_f)
    lever = model.node_positions + slide
    tip_lever = model.length + slide
    k_m = model.stiffness_over_mass
    d_m = model.damping_over_mass
    damped = bool(include_damping and np.any(model.damping != 0.0))

    base = np.zeros((size, size))
    base[: n + 1, n + 1 :] = np.eye(n + 1)  # (A)_{i, i+n+1} = 1
    base[n + 1 : 2 * n + 1, :n] = -k_m  # shifted -m^{-1} K block
    if damped:
        base[n + 1 : 2 * n + 1, n + 1 : 2 * n + 1] = -d_m
    a1 = base.copy()
    a2 = base.copy()
    a2[n + 1 : 2 * n + 1, n] = -model.gravity * cp  # phi' column, -g cos(phi^f)

    b1 = np.zeros(size)
    b1[n + 1 : 2 * n + 1] = -sp * lever + cp * u_z_f  # eq (43)
    b1[2 * n + 1] = 1.0
    b2 = np.zeros(size)
    b2[n + 1 : 2 * n + 1] = lever  # eq (45)
    b2[2 * n + 1] = 1.0

    h1 = np.zeros(size)
    h1[n - 1] = 1.0
    h1[n] = sp * tip_lever - cp * u_z_f[-1]  # eq (59): h_1 = -b_1(n)
    h2 = np.zeros(size)
    h2[n - 1] = 1.0
    h2[n] = -tip_lever  # eq (60)
    return LinearModel(
        model=model,
        theta_f=float(equilibrium.theta),
        phi_f=phi_f,
        slide=slide,
        u_z_f=u_z_f,
        A1=a1,
        A2=a2,
        B1=b1,
        B2=b2,
        H1=h1,
        H2=h2,
        damped=damped,
    )
