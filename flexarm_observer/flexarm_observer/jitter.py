"""The sampled loop with an actuation delay: linear analysis (modified z-transform). No ROS.

The estimator of the standard loop (eqs 84-87) assumes that ``u_k`` acts on the plant from the
sample instant ``t_k`` on. A plant that applies it ``tau`` later instead holds the previous
command over part of the interval. With ``tau = m dt + f``, ``0 <= f < dt``, the plant moves
over ``[t_k, t_k + f]`` under ``u_{k-m-1}`` and over ``[t_k + f, t_{k+1}]`` under ``u_{k-m}``;
the two zero-order-hold pieces of the interval are (the modified z-transform of the plant)::

    Gamma_0 = int_0^{dt-f} e^{A s} ds B              (the new command's share)
    Gamma_1 = e^{A (dt-f)} int_0^{f} e^{A s} ds B     (the previous command's share)
    alpha_{k+1} = Phi_p alpha_k + Gamma_0 u_{k-m} + Gamma_1 u_{k-m-1}

and the loop state is augmented with the ``m + 1`` previous commands ``u_{k-1} .. u_{k-m-1}``
(``u_k = -C alpha-hat_k``). ``tau = 0`` gives the standard loop matrix of
:func:`.stability.loop_matrix`, ``tau = dt`` its ``delay_u`` matrix. The estimator rows are
those of that function (any variant with a linear loop), so only the plant's input changes.

With a random delay drawn independently at every sample (``f`` in ``[0, dt)``, ``m = 0``) the
loop is a Markov jump linear system ``x_{k+1} = M(tau_k) x_k``; it is *mean-square* stable when
the spectral radius of ``E[M (x) M]`` is below 1 (the second moment ``P_{k+1} = E[M P M^T]``),
computed densely (a few seconds per channel). Its growth rate ``ln(rho_ms) / (2 dt)`` (1/s) is
compared with the same threshold as the deterministic loop.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .config import LoopVariant
from .stability import (
    GROWTH_THRESHOLD,
    growth_rate,
    loop_matrix,
    plant_linear_model,
    zero_order_hold,
)


def delayed_loop_matrix(plant, design, channel: int, dt: float, delay: float,
                        variant: LoopVariant | str = LoopVariant.STANDARD) -> np.ndarray:
    """One-sample transition matrix of the loop whose commands act ``delay`` (s) late.

    State ``[alpha, alpha-hat, u_{k-1}, ..., u_{k-h}]``, ``h`` the commands still pending
    (``m = floor(delay / dt)``, plus one for a fractional part).
    """
    if not (dt > 0 and delay >= 0 and math.isfinite(delay)):
        raise ValueError(f"need dt > 0 and a finite delay >= 0, got {dt}, {delay}")
    variant = LoopVariant(variant)
    if variant in (LoopVariant.DELAY_U, LoopVariant.DELAY_U_DELTA,
                   LoopVariant.DELAY_COMPENSATED):
        raise ValueError(f"give the delay explicitly; variant {variant.value} models its own")
    base = loop_matrix(plant, design, channel, dt, variant)
    a = (plant.A1, plant.A2)[channel]
    b = (plant.B1, plant.B2)[channel]
    c = np.asarray(design.control_gain[channel], dtype=float)
    npl, ne = len(b), len(c)
    m = int(math.floor(delay / dt + 1e-12))
    f = max(delay - m * dt, 0.0)
    phi_rest, gamma0 = zero_order_hold(a, b, dt - f)
    _, gamma_f = zero_order_hold(a, b, f)
    gamma1 = phi_rest @ gamma_f
    phi_p = base[:npl, :npl]
    hist = max(1, m + 1 if f > 0 else m)  # u_{k-1} .. u_{k-hist}
    size = npl + ne + hist
    out = np.zeros((size, size))
    out[:npl, :npl] = phi_p
    out[npl : npl + ne, : npl + ne] = base[npl:, :]
    col = {j: npl + ne + j - 1 for j in range(1, hist + 1)}  # column of u_{k-j}

    def add_command(rows: slice, j: int, vector: np.ndarray) -> None:
        if j == 0:  # u_k = -C alpha-hat_k
            out[rows, npl : npl + ne] -= np.outer(vector, c)
        else:
            out[rows, col[j]] += vector

    add_command(slice(0, npl), m, gamma0)
    if f > 0:
        add_command(slice(0, npl), m + 1, gamma1)
    out[npl + ne, npl : npl + ne] = -c  # u_{k-1} <- u_k
    for j in range(2, hist + 1):
        out[col[j], col[j - 1]] = 1.0  # u_{k-j} <- u_{k-j+1}
    return out


def delay_growth(design, dt: float, delay: float, variant=LoopVariant.STANDARD,
                 plant=None) -> float:
    """Growth rate ``ln(rho) / dt`` (1/s) of the loop with a constant actuation delay (s)."""
    plant = plant or plant_linear_model(design)
    rho = max(float(np.max(np.abs(np.linalg.eigvals(
        delayed_loop_matrix(plant, design, k, dt, delay, variant))))) for k in (0, 1))
    return growth_rate(rho, dt)


def mean_square_growth(design, dt: float, delays: Sequence[float] | np.ndarray,
                       weights: Sequence[float] | np.ndarray | None = None,
                       variant=LoopVariant.STANDARD, plant=None) -> float:
    """Mean-square growth rate (1/s) of the loop with an i.i.d. delay per sample.

    ``delays`` (s, each in ``[0, dt)``) with probabilities ``weights`` (default equal): a
    quadrature of the delay distribution or a histogram's bins.
    """
    values = np.asarray(delays, dtype=float)
    if np.any(values < 0) or np.any(values >= dt):
        raise ValueError("the mean-square analysis takes delays in [0, dt) (no reordering)")
    w = np.full(len(values), 1.0 / len(values)) if weights is None else np.asarray(weights, float)
    if len(w) != len(values) or np.any(w < 0) or not math.isclose(w.sum(), 1.0, rel_tol=1e-9):
        raise ValueError("weights must be non-negative, one per delay, summing to 1")
    plant = plant or plant_linear_model(design)
    worst = -math.inf
    for channel in (0, 1):
        mats = [delayed_loop_matrix(plant, design, channel, dt, float(d), variant)
                for d in values]
        # E[M (x) M] acting on vec(P): the second-moment recursion (dense; n^2 ~ 1400)
        second_moment = sum(wi * np.kron(mi, mi) for wi, mi in zip(w, mats, strict=True))
        value = np.linalg.eigvals(second_moment)
        rho = float(np.max(np.abs(value)))
        worst = max(worst, math.log(rho) / (2 * dt) if rho > 0 else -math.inf)
    return worst


def constant_delay_critical(design, delay: float, dt_min: float, dt_max: float,
                            step: float = 5e-5, variant=LoopVariant.STANDARD,
                            threshold: float = GROWTH_THRESHOLD) -> float | None:
    """Smallest ``dt`` (s) in the range where the loop with this constant delay (s) grows faster
    than ``threshold`` (bisected between scan points), or ``None``."""
    from scipy.optimize import brentq

    plant = plant_linear_model(design)

    def excess(dt: float) -> float:
        return delay_growth(design, dt, delay, variant, plant) - threshold

    count = int(math.floor((dt_max - dt_min) / step + 1e-9)) + 1
    previous = None
    for i in range(count):
        dt = dt_min + i * step
        value = excess(dt)
        if value > 0:
            if previous is None:
                return dt
            return float(brentq(excess, previous, dt, xtol=1e-7))
        previous = dt
    return None


def quadrature(sampler, dt: float, points: int = 32,
               rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Delays and weights that stand for ``sampler``'s distribution on ``[0, dt)``.

    Empirical samplers give their (binned) samples; parametric ones ``points`` quantiles of a
    large draw. Delays at or above ``dt`` are clipped just below it (the analysis has no
    reordering), which the caller should report.
    """
    rng = rng or np.random.default_rng(0)
    if getattr(sampler, "distribution", None) == "empirical":
        draws = np.maximum(np.asarray(sampler.samples, float), sampler.floor)
    else:
        draws = np.array([sampler(rng) for _ in range(20000)])
    draws = np.minimum(draws, np.nextafter(dt, 0.0))
    values, counts = np.unique(np.round(draws, 9), return_counts=True)
    if len(values) <= points:
        return values, counts / counts.sum()
    qs = (np.arange(points) + 0.5) / points
    return np.quantile(draws, qs), np.full(points, 1.0 / points)


__all__ = ["constant_delay_critical", "delay_growth", "delayed_loop_matrix",
           "mean_square_growth", "quadrature"]
