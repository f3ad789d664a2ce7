"""The sampled loop's structures: one registry entry per :class:`~.config.LoopVariant`.

A :class:`LoopSpec` says everything the other modules need of a variant: how its estimator is
discretised (fine and coarse stage), whether the command or the measurement reaches the loop a
sample late, whether it predicts over a delayed actuation, whether it can run online, what
the plant does with its commands (:meth:`LoopSpec.actuation_delay`,
:attr:`LoopSpec.plant_applies_coarse_law`) and its linearised one-sample loop matrix for
:mod:`~.stability` (:meth:`LoopSpec.loop_matrix`). :func:`loop_for` looks a variant up;
nothing else in the package branches on the variant.

The loop strategies that :class:`~.controller.Controller` runs are :class:`HeldLoop` (the
paper's loop, eqs 84-87, and its variants) and :class:`PredictiveLoop` (a plant that applies
each command a fixed delay after its measurement). Each keeps the state its variant needs and
nothing more. Pure Python, no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import LoopVariant
from .discretise import exact_step, rk4_step
from .estimator import CoarseEstimator, FineEstimator, alpha_angles, coarse_estimator
from .linear_model import measurement_delta

COARSE = "coarse"
FINE = "fine"


@dataclass(frozen=True)
class ControlOutput:
    """One sample's output.

    ``theta_acceleration``, ``phi_acceleration``: ``u = (theta_ddot, phi_ddot)`` (rad/s^2) to hold
    over the interval; ``mode``: the law that produced it (``'coarse'`` or ``'fine'``);
    ``delta``: the exact measurement (58) of this sample (m, (3,)); ``switched``: this sample
    is the switch to fine control.
    """

    theta_acceleration: float
    phi_acceleration: float
    mode: str
    delta: np.ndarray
    switched: bool


# =============================================================================================
class _Loop:
    """State and steps common to every loop strategy: mode, time, the estimate, the switch."""

    def __init__(self, design, spec: LoopSpec):
        self.design = design
        self.spec = spec
        self.fine: FineEstimator = FineEstimator(design, spec.fine_method)
        self.coarse: CoarseEstimator = coarse_estimator(design, spec.coarse_method)
        self.dt = float("nan")

    def reset(self, zhat: np.ndarray) -> None:
        """Coarse control at time 0 from the ``n-hat`` physical state ``zhat``."""
        self.mode = COARSE
        self.time = 0.0
        self.samples = 0
        self.switch_time: float | None = None
        self.state = self.coarse.initial(zhat)
        self.delta_last: np.ndarray | None = None  # the delta of the last estimator step

    def angles_of(self, state) -> tuple[float, float, float, float]:
        if self.mode == COARSE:
            return self.coarse.angles(state)
        return alpha_angles(self.design.linear, state)

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        a1, a2 = self.coarse.to_alpha(self.state) if self.mode == COARSE else self.state
        return a1.copy(), a2.copy()

    def check_switch(self) -> bool:
        """Eq (70) on the estimate at ``t_k``: enter fine control (once); True if it did now."""
        if self.mode != COARSE:
            return False
        theta, phi, _, _ = self.angles_of(self.state)
        if not self.design.within_switch_threshold(theta, phi):
            return False
        self.state = self.coarse.to_alpha(self.state)
        self.mode = FINE
        self.switch_time = self.time
        return True

    def law(self, state) -> tuple[float, float]:
        """``u`` at an estimator state: the PD law (68)-(69) or ``-C alpha-hat`` (66)."""
        if self.mode == COARSE:
            return self.design.coarse_law(*self.angles_of(state))
        return self.design.fine_law(*state)

    def delta(self, tip: np.ndarray) -> np.ndarray:
        d = self.design
        return measurement_delta(tip, d.equilibrium, d.length)

    def update(self, tip: np.ndarray, periods: int) -> ControlOutput:
        """One sample at ``t_k`` from the measured tip position (m)."""
        raise NotImplementedError


class HeldLoop(_Loop):
    """The paper's sampled loop (eqs 84-87) and the variants that change its discretisation
    or delay its command (``u_{k-1}`` sent) or its measurement (``delta_{k-1}`` used).

    Missed samples (``periods > 1``): the estimator first runs on over the ``(periods - 1) dt``
    it missed with the input and ``delta`` of its last step held (the plant held the command).
    """

    def reset(self, zhat: np.ndarray) -> None:
        super().reset(zhat)
        self.u_last = (0.0, 0.0)  # the input of the last estimator step
        if self.spec.command_delay:
            self.u_previous = (0.0, 0.0)
        if self.spec.delayed_delta:
            self.delta_previous: np.ndarray | None = None

    def _advance(self, u, delta, periods: int) -> None:
        if self.mode == COARSE:
            self.state = self.coarse.advance(self.state, u, periods)
        else:
            self.state = self.fine.advance(self.state, u, delta, periods)

    def update(self, tip: np.ndarray, periods: int) -> ControlOutput:
        if periods > 1:
            self._advance(self.u_last, self.delta_last, periods - 1)
        delta = self.delta(tip)
        delta_used = delta
        if self.spec.delayed_delta and self.delta_previous is not None:
            delta_used = self.delta_previous
        switched = self.check_switch()
        u = self.law(self.state)
        self._advance(u, delta_used, 1)
        self.u_last, self.delta_last = u, delta_used
        self.time += periods * self.dt
        self.samples += 1
        sent = u
        if self.spec.command_delay:
            sent, self.u_previous = self.u_previous, u
        if self.spec.delayed_delta:
            self.delta_previous = delta
        return ControlOutput(float(sent[0]), float(sent[1]), self.mode, delta, switched)


class PredictiveLoop(_Loop):
    """For a plant that applies each command ``actuation_delay = D`` after its measurement.

    The estimator is driven by the commands as the plant applies them, each from its own
    instant (piecewise exact steps), and ``u_k`` comes from the estimate predicted to
    ``t_k + D`` with the commands already sent, ``delta_k`` held. A new ``dt`` counts from the
    next sample on. With ``D = 0`` it is the standard loop.
    """

    def reset(self, zhat: np.ndarray) -> None:
        super().reset(zhat)
        self.u_active = (0.0, 0.0)  # the plant's command in force
        self.in_flight: list[tuple[int, tuple[float, float]]] = []  # (due ns, u) still to come
        self.prediction: tuple[int, object] | None = None  # coarse: (instant ns, predicted state)
        self.estimate_ns = 0  # the instant the estimate is for

    def _step(self, state, u, delta, h_ns: int):
        if self.mode == FINE:
            return self.fine.advance_by(state, u, delta, h_ns)
        return self.coarse.advance_by(state, u, h_ns)

    def _propagate(self, state, t0_ns: int, t1_ns: int, delta, commit: bool):
        """``state`` from ``t0`` to ``t1`` with each command from the instant the plant applies
        it (``delta`` held); ``commit``: those commands are now in force (the plant's view)."""
        active = self.u_active
        flight = self.in_flight
        i, t = 0, t0_ns
        while t < t1_ns:
            if i < len(flight) and flight[i][0] <= t:
                active = flight[i][1]
                i += 1
                continue
            end = min(t1_ns, flight[i][0]) if i < len(flight) else t1_ns
            state = self._step(state, active, delta, end - t)
            t = end
        if commit:  # a command due exactly at t1 stays in flight: it acts from t1 on
            self.u_active = active
            del flight[:i]
        return state

    def update(self, tip: np.ndarray, periods: int) -> ControlOutput:
        dt_ns = int(round(self.dt * 1e9))
        delay_ns = int(round(self.design.params.actuation_delay * 1e9))
        # the last step ended where the estimate is (a new dt counts from this sample on)
        t_ns = self.estimate_ns + (periods - 1) * dt_ns if self.samples else 0
        if self.estimate_ns < t_ns:  # missed samples: on to t_k with the plant's commands
            self.state = self._propagate(self.state, self.estimate_ns, t_ns, self.delta_last,
                                         commit=True)
        delta = self.delta(tip)
        switched = self.check_switch()
        state = self.state
        step_end, horizon = t_ns + dt_ns, t_ns + delay_ns
        start = t_ns
        if delay_ns >= dt_ns:  # this sample's step is the start of the prediction: take it once
            state = self._propagate(state, t_ns, step_end, delta, commit=True)
            self.state = state
            start = step_end
        cached = self.prediction
        if self.mode == COARSE and cached is not None and start <= cached[0] <= horizon:
            # open loop (no delta): the last prediction is exact, so go on from it (one step
            # instead of the whole horizon)
            start, state = cached
        predicted = self._propagate(state, start, horizon, delta, commit=False)
        self.prediction = (horizon, predicted) if self.mode == COARSE else None
        u = self.law(predicted)
        u = (float(u[0]), float(u[1]))
        if delay_ns > 0:
            self.in_flight.append((horizon, u))
        else:
            self.u_active = u
        if delay_ns < dt_ns:  # on from the prediction: u_k acts from t_k + delay
            self.state = self._propagate(predicted, horizon, step_end, delta, commit=True)
        self.estimate_ns = step_end
        self.delta_last = delta
        self.time = self.estimate_ns * 1e-9
        self.samples += 1
        return ControlOutput(u[0], u[1], self.mode, delta, switched)


# =============================================================================================
def _held_loop_matrix(phi_p, gamma_p, h, c, phi_o, gu, gd) -> np.ndarray:
    """``x = [alpha, alpha-hat]``: the plant gets ``u_k = -C alpha-hat_k`` held."""
    npl, ne = len(gamma_p), len(c)
    out = np.zeros((npl + ne, npl + ne))
    out[:npl, :npl] = phi_p
    out[:npl, npl:] = -np.outer(gamma_p, c)
    out[npl:, :npl] = np.outer(gd, h)
    out[npl:, npl:] = phi_o - np.outer(gu, c)
    return out


def _delay_u_loop_matrix(phi_p, gamma_p, h, c, phi_o, gu, gd) -> np.ndarray:
    """``x = [alpha, alpha-hat, v = u_{k-1}]``: the plant gets the previous command."""
    npl, ne = len(gamma_p), len(c)
    size = npl + ne + 1
    out = np.zeros((size, size))
    out[:npl, :npl] = phi_p
    out[:npl, -1] = gamma_p
    out[npl : npl + ne, :npl] = np.outer(gd, h)
    out[npl : npl + ne, npl : npl + ne] = phi_o - np.outer(gu, c)
    out[-1, npl : npl + ne] = -c
    return out


def _delay_u_delta_loop_matrix(phi_p, gamma_p, h, c, phi_o, gu, gd) -> np.ndarray:
    """``x = [alpha, alpha-hat, v = u_{k-1}, r = delta_{k-1}]``: both a sample late."""
    npl, ne = len(gamma_p), len(c)
    size = npl + ne + 2
    out = np.zeros((size, size))
    out[:npl, :npl] = phi_p
    out[:npl, npl + ne] = gamma_p
    out[npl : npl + ne, npl : npl + ne] = phi_o - np.outer(gu, c)
    out[npl : npl + ne, npl + ne + 1] = gd
    out[npl + ne, npl : npl + ne] = -c
    out[npl + ne + 1, :npl] = h
    return out


_LOOP_MATRICES = {
    (0, False): _held_loop_matrix,
    (1, False): _delay_u_loop_matrix,
    (1, True): _delay_u_delta_loop_matrix,
}


@dataclass(frozen=True)
class LoopSpec:
    """What one loop variant is (see :class:`~.config.LoopVariant` for each in words).

    Attributes
    ----------
    variant : LoopVariant
    fine_method : str
        Fine-stage discretisation: ``'exact'``, ``'rk4'`` or ``'closed'``.
    coarse_method : str
        Coarse-stage estimator step: ``'exact'``, ``'rk4'`` or ``'unheld'``.
    command_delay : int
        Samples by which the command reaching the plant lags the one computed (0 or 1).
    delayed_delta : bool
        The estimator is driven by the previous sample's measurement.
    predictive : bool
        The loop predicts over the plant's actuation delay (:class:`PredictiveLoop`).
    online : bool
        It can run against a plant over DDS (False: the plant would have to evaluate the law).
    """

    variant: LoopVariant
    fine_method: str = "exact"
    coarse_method: str = "exact"
    command_delay: int = 0
    delayed_delta: bool = False
    predictive: bool = False
    online: bool = True

    @property
    def has_linear_loop(self) -> bool:
        """:meth:`loop_matrix` exists (the predictive loop's state depends on the delay)."""
        return not self.predictive

    @property
    def plant_applies_coarse_law(self) -> bool:
        """The plant evaluates the PD law (68)-(69) itself during coarse control (offline)."""
        return self.coarse_method == "unheld"

    def actuation_delay(self, params) -> float:
        """How long (s) after its sample the plant applies a command; 0: at the sample instant
        (zero-order hold over the interval)."""
        return float(params.actuation_delay) if self.predictive else 0.0

    def make_loop(self, design) -> _Loop:
        return PredictiveLoop(design, self) if self.predictive else HeldLoop(design, self)

    def loop_matrix(self, plant, design, channel: int, dt: float) -> np.ndarray:
        """One-sample transition matrix of the linearised sampled loop (fine stage, about the
        target) for ``channel`` (0 or 1) at ``dt`` (s); ``plant``: the plant's linear model."""
        if self.predictive:
            raise ValueError(f"the linear analysis has no {self.variant.value} loop (its state "
                             "depends on actuation_delay); scan it with simulate")
        a = (plant.A1, plant.A2)[channel]
        b = (plant.B1, plant.B2)[channel]
        h = (plant.H1, plant.H2)[channel]
        c = design.control_gain[channel]
        phi_p, gamma_p = exact_step(a, np.asarray(b, dtype=float).reshape(-1, 1), dt)
        gamma_p = gamma_p[:, 0]
        m, g = design.fine_matrix[channel], design.fine_inputs[channel]
        if self.fine_method == "rk4":
            phi_o, gam = rk4_step(m, g, dt)
            gu, gd = gam[:, 0], gam[:, 1]
        elif self.fine_method == "closed":
            step = design.fine_step(dt, "closed")
            phi_o, gu, gd = step.phi[channel], step.gamma_u[channel], step.gamma_delta[channel]
        else:
            phi_o, gam = exact_step(m, g, dt)
            gu, gd = gam[:, 0], gam[:, 1]
        build = _LOOP_MATRICES[(self.command_delay, self.delayed_delta)]
        return build(phi_p, gamma_p, h, c, phi_o, gu, gd)


LOOPS: dict[LoopVariant, LoopSpec] = {
    spec.variant: spec
    for spec in (
        LoopSpec(LoopVariant.STANDARD),
        LoopSpec(LoopVariant.DELAY_U, command_delay=1),
        LoopSpec(LoopVariant.DELAY_U_DELTA, command_delay=1, delayed_delta=True),
        LoopSpec(LoopVariant.COARSE_UNHELD, coarse_method="unheld", online=False),
        LoopSpec(LoopVariant.RK4_FINE, fine_method="rk4"),
        LoopSpec(LoopVariant.RK4_ALL, fine_method="rk4", coarse_method="rk4"),
        LoopSpec(LoopVariant.ESTIMATOR_CLOSED, fine_method="closed"),
        LoopSpec(LoopVariant.DELAY_COMPENSATED, predictive=True),
    )
}


def loop_for(variant: LoopVariant | str) -> LoopSpec:
    """The registry entry of ``variant`` (a :class:`LoopVariant` or its value)."""
    return LOOPS[LoopVariant(variant)]


#: The variant for a plant that applies commands a fixed delay after their measurement (the
#: realtime graph's), from the registry.
DELAYED_ACTUATION_VARIANT = next(v for v, s in LOOPS.items() if s.predictive)
