"""Discretisations of the linear estimator equations over one interval (eqs 84-87).

``x' = M x + G w`` with ``w`` held over ``h``: the exact zero-order hold (:func:`exact_step`),
one classical RK4 step (:func:`rk4_step`), and ``times`` steps chained (:func:`repeat_step`).
:class:`FineStep` is the fine-stage estimator discretised for one interval. Pure numpy/scipy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class FineStep:
    """Discretised fine-stage estimator for one interval ``h`` (s), per channel ``k = 0, 1``.

    ``alpha_k <- phi[k] @ alpha_k + gamma_u[k] * u_k + gamma_delta[k] * delta_k`` (eq 85 with
    ``u`` and ``delta`` held, eq 87).
    """

    h: float
    phi: tuple[np.ndarray, np.ndarray]
    gamma_u: tuple[np.ndarray, np.ndarray]
    gamma_delta: tuple[np.ndarray, np.ndarray]

    def finite(self) -> bool:
        """All matrices finite (a discretisation the estimator can use)."""
        return all(np.all(np.isfinite(x)) for x in (*self.phi, *self.gamma_u, *self.gamma_delta))


def exact_step(matrix: np.ndarray, inputs: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of ``x' = M x + G w`` with ``w`` held over ``h`` (s).

    The top block row of ``expm([[M, G], [0, 0]] h)``.
    """
    size = matrix.shape[0]
    width = inputs.shape[1]
    aug = np.zeros((size + width, size + width))
    aug[:size, :size] = matrix
    aug[:size, size:] = inputs
    e = expm(aug * h)
    return e[:size, :size], e[:size, size:]


def rk4_step(matrix: np.ndarray, inputs: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of one classical RK4 step ``h`` (s) of ``x' = M x + G w`` (``w`` held)."""
    x = matrix * h
    ident = np.eye(matrix.shape[0])
    x2 = x @ x
    x3 = x2 @ x
    phi = ident + x + x2 / 2 + x3 / 6 + x3 @ x / 24
    series = ident + x / 2 + x2 / 6 + x3 / 24
    return phi, h * series @ inputs


def repeat_step(phi: np.ndarray, gamma: np.ndarray, times: int) -> tuple[np.ndarray, np.ndarray]:
    """``times`` consecutive steps of ``x <- phi x + gamma w`` with ``w`` held."""
    out_phi, out_gamma = phi.copy(), gamma.copy()
    for _ in range(times - 1):
        out_phi, out_gamma = phi @ out_phi, phi @ out_gamma + gamma
    return out_phi, out_gamma


def rk4_classic(derivative, z: np.ndarray, u, h: float) -> np.ndarray:
    """One classical RK4 step ``h`` (s) of ``z' = derivative(z, u)`` with ``u`` held."""
    k1 = derivative(z, u)
    k2 = derivative(z + 0.5 * h * k1, u)
    k3 = derivative(z + 0.5 * h * k2, u)
    k4 = derivative(z + h * k3, u)
    return z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
