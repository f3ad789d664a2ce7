"""Exponential Runge-Kutta integration of ``z' = L z + g(z)`` with constant ``L``.

The stiff linear structural part ``L`` is propagated exactly (matrix
exponential); the forcing ``g`` is treated by the fourth-order exponential
Runge-Kutta scheme of Cox and Matthews (ETDRK4). The 12-element arm's top
mode (about 36,000 rad/s for the paper's Fig 6 arm) then limits nothing: the
step is chosen for the accuracy of the slow, weakly nonlinear forcing.

The phi-functions ``phi_k(hL)`` are taken from the exponential of one
augmented block matrix, so they are exact to rounding for any ``L``
(damped, defective, or with the nilpotent rigid-body chain).

Keep BLAS single-threaded (``OPENBLAS_NUM_THREADS=1``): for these small
matrices threaded BLAS was measured about 20 times slower.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.linalg import expm

from .dynamics import ArmDynamics
from .model import ArmModel


def phi_functions(matrix: np.ndarray, count: int = 3) -> list[np.ndarray]:
    """``[exp(M), phi_1(M), ..., phi_count(M)]`` for a square matrix ``M``.

    ``phi_0(z) = e^z`` and ``phi_{k+1}(z) = (phi_k(z) - 1/k!) / z``. Uses
    ``exp([[M, I, 0..], [0, 0, I, ..], ..., [0, .., 0]])``, whose first block
    row is ``[e^M, phi_1(M), ..., phi_count(M)]``.
    """
    size = matrix.shape[0]
    big = np.zeros(((count + 1) * size, (count + 1) * size))
    big[:size, :size] = matrix
    for k in range(count):
        big[k * size : (k + 1) * size, (k + 1) * size : (k + 2) * size] = np.eye(size)
    top = expm(big)[:size]
    return [top[:, k * size : (k + 1) * size] for k in range(count + 1)]


class ExponentialRK4:
    """Fixed-step ETDRK4 for ``z' = L z + g(z)``.

    Parameters
    ----------
    operator : (N, N) array
        The constant linear part ``L``.
    step : float
        Step length ``h`` (s).
    forcing_rows : slice or int array, optional
        Rows where ``g`` can be nonzero; ``g`` then returns only those rows.
        Defaults to all rows.
    """

    def __init__(self, operator: np.ndarray, step: float, forcing_rows=None):
        if not (step > 0 and math.isfinite(step)):
            raise ValueError(f"integration step must be positive and finite, got {step}")
        self.step_length = float(step)
        rows = forcing_rows if forcing_rows is not None else slice(0, operator.shape[0])
        h = self.step_length
        e_full, p1, p2, p3 = phi_functions(h * operator)
        e_half, q1 = phi_functions(0.5 * h * operator, count=1)
        self.exp_full = e_full
        self.exp_half = e_half
        self.half_weight = np.ascontiguousarray(0.5 * h * q1[:, rows])
        self.final_weights = np.ascontiguousarray(
            np.hstack(
                [
                    h * (p1 - 3 * p2 + 4 * p3)[:, rows],
                    2 * h * (p2 - 2 * p3)[:, rows],
                    h * (4 * p3 - p2)[:, rows],
                ]
            )
        )

    def step(self, z: np.ndarray, forcing: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """One step of length ``h`` from ``z``; ``forcing(z)`` returns ``g`` on its rows."""
        g_z = forcing(z)
        ez = self.exp_half @ z
        a = ez + self.half_weight @ g_z
        g_a = forcing(a)
        b = ez + self.half_weight @ g_a
        g_b = forcing(b)
        c = self.exp_half @ a + self.half_weight @ (2.0 * g_b - g_z)
        g_c = forcing(c)
        return self.exp_full @ z + self.final_weights @ np.concatenate((g_z, g_a + g_b, g_c))


def accuracy_step(model: ArmModel) -> float:
    """Per-arm accuracy step (s) of the ETDRK4 integration of the plant and the coarse estimator.

    The stiff linear part is exact in ETDRK4; the step is set by the forcing. Measured against
    DOP853 (rtol 1e-11) with the closed loop: position errors <= 1e-6 m with 2.5 ms for the
    stiffest arm (Fig 6, top mode 36,000 rad/s), 5 ms for Figs 7-9 and 10 ms for Fig 10
    (top mode 740 rad/s). The rule uses the top natural frequency of the model.
    """
    top = float(np.max(model.natural_frequencies))
    if top > 1.0e4:
        return 2.5e-3
    if top > 1.0e3:
        return 5.0e-3
    return 10.0e-3


class PlantIntegrator:
    """Advances the nonlinear arm with the joint accelerations held constant.

    Parameters
    ----------
    dynamics : ArmDynamics
        The arm's equations of motion.
    max_step : float
        Largest integration step (s). An interval of length ``T`` is split into
        ``ceil(T / max_step)`` equal steps, so sample instants are hit exactly.
    """

    def __init__(self, dynamics: ArmDynamics, max_step: float = 2.5e-3):
        if not (max_step > 0 and math.isfinite(max_step)):
            raise ValueError(f"max_step must be positive and finite, got {max_step}")
        self.dynamics = dynamics
        self.max_step = float(max_step)
        self._operator = dynamics.linear_operator()
        self._rows = dynamics.layout.forcing_rows
        self._schemes: dict[float, ExponentialRK4] = {}

    def scheme(self, step: float) -> ExponentialRK4:
        """The (cached) ETDRK4 scheme for one step length."""
        key = round(float(step), 15)
        scheme = self._schemes.get(key)
        if scheme is None:
            if len(self._schemes) > 64:
                self._schemes.clear()
            scheme = ExponentialRK4(self._operator, key, self._rows)
            self._schemes[key] = scheme
        return scheme

    def steps_for(self, duration: float) -> tuple[int, float]:
        count = max(1, math.ceil(duration / self.max_step - 1e-9))
        return count, duration / count

    def advance(self, z: np.ndarray, u, duration: float) -> np.ndarray:
        """State after ``duration`` seconds with ``u = (theta_ddot, phi_ddot)`` held."""
        if duration <= 0:
            return np.array(z, dtype=float)
        count, h = self.steps_for(duration)
        scheme = self.scheme(h)
        u = (float(u[0]), float(u[1]))
        forcing = self.dynamics.forcing

        def g(state: np.ndarray) -> np.ndarray:
            return forcing(state, u)

        out = np.array(z, dtype=float)
        for _ in range(count):
            out = scheme.step(out, g)
        return out
