"""The observer's estimator in its two representations, with cached discretisations.

The fine stage is always linear (``alpha-hat`` per channel, eq 85): :class:`FineEstimator`.
The coarse stage (open loop, eq 67) is either the nonlinear ``n-hat`` model in physical
variables (:class:`NonlinearCoarseEstimator`, integrated with
:class:`flexarm_plant.integrator.PlantIntegrator`) or its linearisation in ``alpha``
coordinates (:class:`LinearCoarseEstimator`, exact steps). Both coarse estimators offer the
same interface (:class:`CoarseEstimator`). A state is an ``n-hat`` state vector (nonlinear) or
an ``(alpha_1, alpha_2)`` pair (linear, and the fine stage).

Every discretisation depends only on the interval, so each is computed once per interval and
cached: per whole number of sample periods (the held steps) and per interval in ns (the
piecewise steps of a delayed actuation). Pure Python, no ROS.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from flexarm_plant.integrator import PlantIntegrator

from .discretise import FineStep, exact_step, repeat_step, rk4_classic, rk4_step

Angles = tuple[float, float, float, float]
#: cached entries kept per table before it is emptied (a table refills in a few samples)
_CACHE_LIMIT = 64


def alpha_angles(linear, state) -> Angles:
    """``(theta-hat, phi-hat, theta-hat-dot, phi-hat-dot)`` of an ``alpha`` pair."""
    a1, a2 = state
    return (
        linear.theta_f + float(a1[linear.angle_index]),
        linear.phi_f + float(a2[linear.angle_index]),
        float(a1[linear.rate_index]),
        float(a2[linear.rate_index]),
    )


class _Cache(dict):
    """A bounded memo table: emptied when full."""

    def get_or(self, key, make):
        value = self.get(key)
        if value is None:
            if len(self) >= _CACHE_LIMIT:
                self.clear()
            value = make()
            self[key] = value
        return value


class FineEstimator:
    """The fine-stage estimator ``alpha-hat <- Phi alpha-hat + Gamma_u u + Gamma_delta delta``.

    Parameters
    ----------
    design : ControllerDesign
    method : str
        ``'exact'`` (eqs 84-87), ``'rk4'`` (one RK4 step per period) or ``'closed'``
        (eq 83 inside the interval, only ``delta`` held); see ``ControllerDesign.fine_step``.
    """

    def __init__(self, design, method: str):
        self._design = design
        self.method = method
        self._dt = float("nan")
        self._held = _Cache()  # periods -> FineStep at the sample period
        self._exact = _Cache()  # ns -> exact FineStep (piecewise steps)

    def discretise(self, dt: float, periods: int = 1) -> FineStep:
        """The step over ``periods * dt`` (s) by this estimator's method."""
        return self._design.fine_step(dt, self.method, periods)

    def set_sample_period(self, dt: float, step: FineStep) -> None:
        """Use ``dt`` (s), whose one-period ``step`` has been computed (and checked) already."""
        self._dt = dt
        self._held = _Cache({1: step})

    def step(self, periods: int) -> FineStep:
        return self._held.get_or(periods, lambda: self.discretise(self._dt, periods))

    @staticmethod
    def apply(step: FineStep, state, u, delta):
        """One step of both channels: channel ``k`` is driven by ``u[k]`` and ``delta[k + 1]``."""
        a1, a2 = state
        return (
            step.phi[0] @ a1 + step.gamma_u[0] * u[0] + step.gamma_delta[0] * delta[1],
            step.phi[1] @ a2 + step.gamma_u[1] * u[1] + step.gamma_delta[1] * delta[2],
        )

    def advance(self, state, u, delta, periods: int):
        """``periods`` sample periods with ``u`` and ``delta`` held."""
        return self.apply(self.step(periods), state, u, delta)

    def advance_by(self, state, u, delta, h_ns: int):
        """An exact step of ``h_ns`` ns with ``u`` and ``delta`` held."""
        step = self._exact.get_or(h_ns, lambda: self._design.fine_step(h_ns * 1e-9))
        return self.apply(step, state, u, delta)


class CoarseEstimator(Protocol):
    """The coarse-stage (open-loop, eq 67) estimator: one state representation and its steps."""

    def initial(self, zhat: np.ndarray) -> Any:
        """The state of an ``n-hat`` physical state vector."""

    def angles(self, state) -> Angles:
        """``(theta-hat, phi-hat, theta-hat-dot, phi-hat-dot)``."""

    def to_alpha(self, state) -> tuple[np.ndarray, np.ndarray]:
        """The state in the fine stage's ``alpha`` coordinates."""

    def discretise(self, dt: float) -> list | None:
        """The one-period discretisation at ``dt`` (s), or None if there is none to check."""

    def set_sample_period(self, dt: float, step: list | None) -> None:
        """Use ``dt`` (s), with the result of :meth:`discretise`."""

    def advance(self, state, u, periods: int) -> Any:
        """``periods`` sample periods with ``u`` held (by this estimator's method)."""

    def advance_by(self, state, u, h_ns: int) -> Any:
        """An accurate step of ``h_ns`` ns with ``u`` held."""


class NonlinearCoarseEstimator:
    """The nonlinear ``n-hat`` model (eq 67 with ``N-hat``) in physical variables.

    ``method``: ``'exact'`` (ETDRK4 at the accuracy step, ``u`` held), ``'rk4'`` (one classical
    RK4 step per period) or ``'unheld'`` (the PD law (68)-(69) evaluated continuously).
    """

    def __init__(self, design, method: str):
        self._design = design
        self.method = method
        self._dynamics = design.observer_dynamics
        self._integrator = PlantIntegrator(design.observer_dynamics, design.estimator_max_step)
        self._dt = float("nan")

    def initial(self, zhat: np.ndarray) -> np.ndarray:
        return zhat

    def angles(self, state) -> Angles:
        z = state
        return float(z[0]), float(z[1]), float(z[2]), float(z[3])

    def to_alpha(self, state) -> tuple[np.ndarray, np.ndarray]:
        return self._design.linear.state_to_alpha(state)

    def discretise(self, dt: float) -> None:
        return None

    def set_sample_period(self, dt: float, step: list | None = None) -> None:
        self._dt = dt
        _, h = self._integrator.steps_for(dt)
        self._integrator.scheme(h)  # warm the integrator's scheme for this interval

    def advance(self, state, u, periods: int) -> np.ndarray:
        h = periods * self._dt
        if self.method == "unheld":
            law = self._design.coarse_law
            dyn = self._dynamics
            count, sub = self._integrator.steps_for(h)
            scheme = self._integrator.scheme(sub)

            def forcing(s: np.ndarray) -> np.ndarray:
                return dyn.forcing(s, law(s[0], s[1], s[2], s[3]))

            z = state
            for _ in range(count):
                z = scheme.step(z, forcing)
            return z
        if self.method == "rk4":
            z = state
            for _ in range(periods):
                z = rk4_classic(self._dynamics.derivative, z, u, self._dt)
            return z
        return self._integrator.advance(state, u, h)

    def advance_by(self, state, u, h_ns: int) -> np.ndarray:
        return self._integrator.advance(state, u, h_ns * 1e-9)


class LinearCoarseEstimator:
    """The linear ``n-hat`` model (eq 67 without ``N-hat``) in ``alpha`` coordinates.

    ``method``: ``'exact'`` (zero-order hold), ``'rk4'`` (one RK4 step per period) or
    ``'unheld'`` (the PD law inside the interval: ``alpha <- expm((A - B K) h) alpha``).
    """

    def __init__(self, design, method: str):
        self._design = design
        self.method = method
        lin = design.linear
        self._linear = lin
        self._matrices = (lin.A1, lin.A2)
        self._inputs = tuple(b.reshape(-1, 1) for b in (lin.B1, lin.B2))
        self._dt = float("nan")
        self._held = _Cache()  # periods -> [(phi, gamma) per channel]
        self._exact = _Cache()  # ns -> [(phi, gamma) per channel]

    def initial(self, zhat: np.ndarray):
        return self._linear.state_to_alpha(zhat)

    def angles(self, state) -> Angles:
        return alpha_angles(self._linear, state)

    def to_alpha(self, state):
        return state

    def discretise(self, dt: float, periods: int = 1) -> list:
        out = []
        for k in (0, 1):
            a, b = self._matrices[k], self._inputs[k]
            if self.method == "unheld":
                m = a - np.outer(b[:, 0], self._design.coarse_pd_matrix())
                phi, _ = exact_step(m, b, dt * periods)
                gamma = np.zeros_like(b)
            elif self.method == "rk4":
                phi, gamma = repeat_step(*rk4_step(a, b, dt), periods)
            else:
                phi, gamma = exact_step(a, b, dt * periods)
            out.append((phi, gamma[:, 0].copy()))
        return out

    def set_sample_period(self, dt: float, step: list | None) -> None:
        self._dt = dt
        self._held = _Cache({1: step})

    def advance(self, state, u, periods: int):
        step = self._held.get_or(periods, lambda: self.discretise(self._dt, periods))
        a1, a2 = state
        return (step[0][0] @ a1 + step[0][1] * u[0], step[1][0] @ a2 + step[1][1] * u[1])

    def advance_by(self, state, u, h_ns: int):
        def make():
            h = h_ns * 1e-9
            return [exact_step(self._matrices[k], self._inputs[k], h) for k in (0, 1)]

        steps = self._exact.get_or(h_ns, make)
        return tuple(steps[k][0] @ state[k] + steps[k][1][:, 0] * u[k] for k in (0, 1))


def coarse_estimator(design, method: str) -> CoarseEstimator:
    """The coarse estimator the design's parameters ask for (``estimator_nonlinear_coarse``)."""
    if design.params.estimator_nonlinear_coarse:
        return NonlinearCoarseEstimator(design, method)
    return LinearCoarseEstimator(design, method)
