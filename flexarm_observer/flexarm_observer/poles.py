"""Pole placement: the paper's desired poles (eqs 72-76) and Bass-Gura gains (eqs 77-81).

Each channel ``(A-hat_k, B-hat_k, H-hat_k)`` of size ``N = 2 n-hat + 2`` is a separate SISO
design (``A`` is block diagonal, docs/model.md §8, "No linear coupling between the channels").

Desired poles, literal shift rule (75)-(76)
    ``omega_1 > omega_2 > ... > omega_n`` are the observer model's natural frequencies
    (``det(K - omega^2 m) = 0``, payload included; ``omega_1`` the largest). Mode ``i`` keeps
    its frequency and gets the real part ``-lambda_i`` with
    ``lambda_i = lambda_0 exp(-xi omega_ceil(i/2) / omega_1)``; the rigid pair becomes a double
    real pole at ``-lambda_0``. The observer uses ``gamma_0`` and ``zeta`` the same way.

Bass-Gura, in the dimensionally consistent form of docs/model.md §11, eqs (77)-(81)
    ``C = (a_c - a)^T (Ctrb T)^{-1}`` and ``L = (T^T Obsv)^{-1} (a_o - a)`` with ``a`` the
    open-loop coefficients of ``det(sI - A)``, ``T`` the upper-triangular Toeplitz matrix of
    (79) (the paper's ``W^{-1}``), ``Ctrb = [B, AB, ...]``, ``Obsv = [H; HA; ...]``.

Numerics
    ``Ctrb`` and ``Obsv`` are extremely ill-conditioned (``kappa`` ~1e36 for Fig 6, 1e18 for
    Fig 8, 1e14 for Fig 10), so the whole design runs in ``mpmath`` at :data:`DESIGN_DIGITS`
    significant digits on the *exact* binary values of the float64 model matrices: the open-loop
    coefficients by Faddeev-LeVerrier, the target coefficients by multiplying out the poles, the
    two linear solves by LU. The gains are rounded to float64 only at the end.

What is verified
    The closed-loop matrices the controller really realises are ``A - B C`` and ``A - L H``
    with the float64 ``A, B, H`` and the *float64-rounded* gains. Their eigenvalues are
    computed from these exact binary values in ``mpmath`` (QR at :data:`DESIGN_DIGITS` digits),
    not with float64 ``eig``: these are highly non-normal matrices (an eigenvector matrix with a
    huge condition number, and a defective double pole at ``-lambda_0``), so float64 ``eig``
    has a backward error of ~1e-16 ||M|| that can move the computed (not the true)
    eigenvalues by far more than 1e-6. Each achieved pole is matched to its requested pole
    (optimal assignment) and the relative error ``|p - p_req| / |p_req|`` must be at most the
    tolerance (1e-6), else :class:`PolePlacementError`. The float64 ``eig`` errors are reported
    too (``float64_residuals``) for information only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mpmath
import numpy as np
from scipy.optimize import linear_sum_assignment

from .config import ControllerParameters
from .linear_model import LinearModel

#: Significant decimal digits of the extended-precision design (kappa reaches ~1e36).
DESIGN_DIGITS = 80
#: Largest accepted relative pole error.
POLE_TOLERANCE = 1e-6


class PolePlacementError(RuntimeError):
    """The placed poles are not where they were requested."""


# -- desired poles ----------------------------------------------------------------------------
def shifts(base: float, decay: float, frequencies_descending) -> np.ndarray:
    """``lambda_i = base * exp(-decay * omega_ceil(i/2) / omega_1)`` for ``i = 1..n`` (eq 75/76).

    ``frequencies_descending`` is ``omega_1 > omega_2 > ...`` (rad/s).
    """
    omega = np.asarray(frequencies_descending, dtype=float)
    n = len(omega)
    top = omega[0]
    index = np.array([math.ceil(i / 2) for i in range(1, n + 1)]) - 1  # 0-based ceil(i/2)
    return base * np.exp(-decay * omega[index] / top)


def desired_poles(base: float, decay: float, frequencies_descending) -> np.ndarray:
    """Requested poles of (73)/(74): ``[-base, -base, -lambda_i +- j omega_i, ...]`` (2n+2)."""
    omega = np.asarray(frequencies_descending, dtype=float)
    lam = shifts(base, decay, omega)
    poles = [complex(-base, 0.0), complex(-base, 0.0)]
    for li, wi in zip(lam, omega):
        poles += [complex(-li, wi), complex(-li, -wi)]
    return np.array(poles)


def observer_frequencies(model) -> np.ndarray:
    """The model's natural frequencies, largest first (``omega_1 > omega_2 > ...``), rad/s."""
    return np.sort(np.asarray(model.natural_frequencies, dtype=float))[::-1]


# -- extended-precision helpers ---------------------------------------------------------------
def _mp(a) -> mpmath.matrix:
    """Exact conversion of a float64 array (1-D as a column) to an mpmath matrix."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 1:
        arr = arr[:, None]
    out = mpmath.matrix(arr.shape[0], arr.shape[1])
    for i in range(arr.shape[0]):
        for j in range(arr.shape[1]):
            out[i, j] = mpmath.mpf(float(arr[i, j]))
    return out


def characteristic_coefficients(matrix: mpmath.matrix) -> list:
    """``[1, a_1, ..., a_N]`` of ``det(sI - M)`` (Faddeev-LeVerrier, exact arithmetic in mpmath)."""
    size = matrix.rows
    coeff = [mpmath.mpf(1)]
    m_k = mpmath.zeros(size, size)
    ident = mpmath.eye(size)
    for k in range(1, size + 1):
        m_k = matrix * m_k + coeff[-1] * ident
        am = matrix * m_k
        trace = mpmath.fsum(am[i, i] for i in range(size))
        coeff.append(-trace / k)
    return coeff


def polynomial_from_poles(poles) -> list:
    """Real coefficients ``[1, c_1, ..., c_N]`` of ``prod (s - p)`` (conjugate-closed poles)."""
    coeff = [mpmath.mpc(1)]
    for p in poles:
        pm = mpmath.mpc(complex(p).real, complex(p).imag)
        new = coeff + [mpmath.mpc(0)]
        for i in range(1, len(new)):
            new[i] -= pm * coeff[i - 1]
        coeff = new
    return [mpmath.re(c) for c in coeff]


def _toeplitz(a: list) -> mpmath.matrix:
    """Upper-triangular Toeplitz ``T`` of (79): ``T_ij = a_{j-i}`` for ``j >= i``, ``a_0 = 1``."""
    size = len(a) - 1
    t = mpmath.zeros(size, size)
    for i in range(size):
        for j in range(i, size):
            t[i, j] = a[j - i]
    return t


def _krylov(a: mpmath.matrix, b: mpmath.matrix) -> mpmath.matrix:
    """``[b, A b, ..., A^{N-1} b]``."""
    size = a.rows
    out = mpmath.zeros(size, size)
    col = b
    for j in range(size):
        for i in range(size):
            out[i, j] = col[i]
        col = a * col
    return out


def _condition(m: mpmath.matrix) -> float:
    """2-norm condition number (via mpmath SVD)."""
    s = mpmath.svd_r(m, compute_uv=False)
    values = [abs(s[i]) for i in range(len(s))]
    return float(max(values) / min(values))


def eigenvalues_extended(matrix, digits: int = DESIGN_DIGITS) -> np.ndarray:
    """Eigenvalues of the float64 matrix ``matrix`` (its exact binary value) computed in mpmath."""
    with mpmath.workdps(digits):
        values = mpmath.eig(_mp(matrix), left=False, right=False)
        return np.array([complex(v) for v in values])


def match_poles(achieved, requested) -> tuple[np.ndarray, np.ndarray]:
    """Reorder ``achieved`` to pair with ``requested``; return it and the relative errors."""
    achieved = np.asarray(achieved, dtype=complex)
    requested = np.asarray(requested, dtype=complex)
    cost = np.abs(achieved[None, :] - requested[:, None]) / np.abs(requested)[:, None]
    rows, cols = linear_sum_assignment(cost)
    ordered = np.empty_like(requested)
    ordered[rows] = achieved[cols]
    return ordered, np.abs(ordered - requested) / np.abs(requested)


# -- Bass-Gura --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChannelDesign:
    """One channel's design in extended precision."""

    gain: np.ndarray  # C (1, N) or L (N, 1), float64
    requested: np.ndarray
    achieved: np.ndarray  # matched to ``requested``
    residual: float  # max relative pole error (extended-precision eigenvalues)
    float64_residual: float  # the same with numpy's float64 eig (information only)
    condition: float  # kappa_2 of the controllability / observability matrix


def _solve(lhs: mpmath.matrix, rhs: mpmath.matrix, message: str) -> mpmath.matrix:
    try:
        return mpmath.lu_solve(lhs, rhs)
    except ZeroDivisionError:
        raise PolePlacementError(message) from None


def bass_gura_control(a, b, poles, digits: int = DESIGN_DIGITS) -> tuple[np.ndarray, float]:
    """Control gain ``C`` (1, N) with ``eig(A - B C) = poles``, eq (77); also ``kappa(Ctrb)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float).reshape(-1)
    with mpmath.workdps(digits):
        am, bm = _mp(a), _mp(b)
        open_loop = characteristic_coefficients(am)
        target = polynomial_from_poles(poles)
        ctrb = _krylov(am, bm)
        lhs = (ctrb * _toeplitz(open_loop)).T
        rhs = mpmath.matrix([target[i] - open_loop[i] for i in range(1, len(target))])
        gain = _solve(lhs, rhs, "not controllable: the controllability matrix is singular")
        kappa = _condition(ctrb)
        out = np.array([[float(gain[i]) for i in range(gain.rows)]])
    return out, kappa


def bass_gura_observer(a, h, poles, digits: int = DESIGN_DIGITS) -> tuple[np.ndarray, float]:
    """Observer gain ``L`` (N, 1) with ``eig(A - L H) = poles``, eq (78); also ``kappa(Obsv)``."""
    a = np.asarray(a, dtype=float)
    h = np.asarray(h, dtype=float).reshape(-1)
    with mpmath.workdps(digits):
        am = _mp(a)
        open_loop = characteristic_coefficients(am)
        target = polynomial_from_poles(poles)
        obsv = _krylov(am.T, _mp(h)).T  # rows H, H A, H A^2, ...
        lhs = _toeplitz(open_loop).T * obsv
        rhs = mpmath.matrix([target[i] - open_loop[i] for i in range(1, len(target))])
        gain = _solve(lhs, rhs, "not observable: the observability matrix is singular")
        kappa = _condition(obsv)
        out = np.array([[float(gain[i])] for i in range(gain.rows)])
    return out, kappa


def _verify(
    closed_loop: np.ndarray, requested, tolerance: float, what: str, digits: int
) -> tuple[np.ndarray, float, float]:
    achieved, rel = match_poles(eigenvalues_extended(closed_loop, digits), requested)
    residual = float(rel.max())
    _, rel64 = match_poles(np.linalg.eigvals(closed_loop), requested)
    if not residual <= tolerance:
        worst = int(np.argmax(rel))
        raise PolePlacementError(
            f"{what}: pole {requested[worst]:.6g} placed at {achieved[worst]:.6g} "
            f"(relative error {residual:.3g} > {tolerance:g})"
        )
    return achieved, residual, float(rel64.max())


def place_control(
    a,
    b,
    poles,
    tolerance: float = POLE_TOLERANCE,
    digits: int = DESIGN_DIGITS,
    what: str = "control",
) -> ChannelDesign:
    """Bass-Gura control gain, verified: ``eig(A - B C)`` against ``poles``."""
    gain, kappa = bass_gura_control(a, b, poles, digits)
    b = np.asarray(b, dtype=float).reshape(-1, 1)
    achieved, residual, res64 = _verify(np.asarray(a) - b @ gain, poles, tolerance, what, digits)
    return ChannelDesign(gain, np.asarray(poles), achieved, residual, res64, kappa)


def place_observer(
    a,
    h,
    poles,
    tolerance: float = POLE_TOLERANCE,
    digits: int = DESIGN_DIGITS,
    what: str = "observer",
) -> ChannelDesign:
    """Bass-Gura observer gain, verified: ``eig(A - L H)`` against ``poles``."""
    gain, kappa = bass_gura_observer(a, h, poles, digits)
    h = np.asarray(h, dtype=float).reshape(1, -1)
    achieved, residual, res64 = _verify(np.asarray(a) - gain @ h, poles, tolerance, what, digits)
    return ChannelDesign(gain, np.asarray(poles), achieved, residual, res64, kappa)


@dataclass(frozen=True)
class Gains:
    """Gains of both channels and their verification.

    ``C1, C2`` are (1, N), ``L1, L2`` (N, 1); ``control_poles`` / ``observer_poles`` the requested
    poles (the same for both channels), ``achieved`` the extended-precision eigenvalues of
    ``A_k - B_k C_k`` and ``A_k - L_k H_k`` matched to them, ``residuals`` the max relative
    errors, ``float64_residuals`` those of float64 ``eig`` (information), ``conditions`` the
    condition numbers of the controllability / observability matrices.
    """

    C1: np.ndarray
    C2: np.ndarray
    L1: np.ndarray
    L2: np.ndarray
    control_poles: np.ndarray
    observer_poles: np.ndarray
    achieved: dict[str, np.ndarray] = field(default_factory=dict)
    residuals: dict[str, float] = field(default_factory=dict)
    float64_residuals: dict[str, float] = field(default_factory=dict)
    conditions: dict[str, float] = field(default_factory=dict)
    frequencies: np.ndarray | None = None

    @property
    def max_residual(self) -> float:
        return max(self.residuals.values())


def design_gains(
    linear: LinearModel,
    params: ControllerParameters,
    tolerance: float = POLE_TOLERANCE,
    digits: int = DESIGN_DIGITS,
) -> Gains:
    """Desired poles (73)-(76) and verified Bass-Gura gains for both channels of ``linear``."""
    omega = observer_frequencies(linear.model)
    control = desired_poles(params.control_shift, params.control_decay, omega)
    observer = desired_poles(params.observer_shift, params.observer_decay, omega)
    designs = {
        "control_1": place_control(
            linear.A1, linear.B1, control, tolerance, digits, "control, channel 1"
        ),
        "control_2": place_control(
            linear.A2, linear.B2, control, tolerance, digits, "control, channel 2"
        ),
        "observer_1": place_observer(
            linear.A1, linear.H1, observer, tolerance, digits, "observer, channel 1"
        ),
        "observer_2": place_observer(
            linear.A2, linear.H2, observer, tolerance, digits, "observer, channel 2"
        ),
    }
    return Gains(
        C1=designs["control_1"].gain,
        C2=designs["control_2"].gain,
        L1=designs["observer_1"].gain,
        L2=designs["observer_2"].gain,
        control_poles=control,
        observer_poles=observer,
        achieved={k: d.achieved for k, d in designs.items()},
        residuals={k: d.residual for k, d in designs.items()},
        float64_residuals={k: d.float64_residual for k, d in designs.items()},
        conditions={k: d.condition for k, d in designs.items()},
        frequencies=omega,
    )
