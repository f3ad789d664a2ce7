"""The sampled loop's structures: one registry entry per :class:`~.config.LoopVariant`.

A :class:`LoopSpec` says everything the other modules need of a variant: how its estimator is
discretised (fine and coarse stage), whether the command or the measurement reaches the loop a
sample late, whether it predicts over a delayed actuation, whether it can run online, what
the plant does with its commands (:meth:`LoopSpec.actuation_delay`,
:attr:`LoopSpec.plant_applies_coarse_law`) and its linearised one-sample loop matrix for
:mod:`~.stability` (:meth:`LoopSpec.loop_matrix`). :func:`loop_for` looks a variant up;
nothing else in the package branches on the variant.

The loop strategies that :class:`~.controller.Controller` runs are :class:`HeldLoop` (the
paper's loop, eqs 84-87, and its variants), :class:`PredictiveLoop` (a plant that applies
each command a fixed delay after its measurement) and :class:`InstantLoop` (a plant that
applies each command at an instant of its own and reports it). Each keeps the state its
variant needs and nothing more. Pure Python, no ROS.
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

    def report_actuation(self, index: int, latency: float | None, u=None) -> None:
        """The plant's report of when command ``index`` took effect: unused by this loop."""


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


@dataclass
class _Command:
    """A command the loop sent: its sample instant, value and (once known) application instant."""

    index: int  # the loop's command number since reset
    sample_ns: int
    u: tuple[float, float]
    instant_ns: int | None = None  # reported (or frozen) application instant
    dropped: bool = False  # the plant reported it never applied it


class InstantLoop(_Loop):
    """For a plant that applies each command at an instant of its own and reports it.

    The loop keeps an *anchor*: the estimate at a past sample instant before which every
    command's application instant is known, with the command in force there, and the
    measurements ``delta_j`` (held from each ``t_j``) and commands since. At ``t_k`` it first
    takes the reports that came (:meth:`report_actuation`: command ``j`` acted ``latency``
    after ``t_j``), then re-propagates the estimate from the anchor to ``t_k`` in piecewise
    exact steps: each command from its reported instant, a command not reported yet from
    ``t_j`` plus the assumed latency (the last reported one; ``predict``: the expected one),
    an older command that would act after a newer one skipped (the plant drops it as
    superseded), a dropped one never. The anchor then moves to the sample instant of the
    oldest command still unreported (or to ``t_k``), so a late report corrects the estimate
    at the next sample, at the cost of re-propagating the samples since. A command unreported
    for :attr:`MAX_PENDING` samples is frozen at its assumed instant (the anchor must move on).

    The switch (70) and ``u_k`` are then as in :class:`HeldLoop` on the estimate at ``t_k``
    (``predict``: on the estimate predicted to ``t_k`` plus the expected latency, the mean of
    the last :attr:`LATENCY_WINDOW` reports rounded to :attr:`PREDICTION_QUANTUM_NS`), and the
    estimate is propagated on to ``t_k + dt`` with ``u_k`` at its assumed instant (the
    *tentative* estimate, kept as the loop's state like :class:`HeldLoop`'s). When the next
    sample's schedule equals the tentative one (the report confirmed the assumption) the
    tentative estimate is taken as it is: with every latency 0 the loop is
    :class:`HeldLoop` (standard) step for step. A switch re-propagated over keeps its sample:
    the decision is not revisited, the state is converted to ``alpha`` at that instant.
    """

    #: samples a command may stay unreported before its assumed instant is taken as final
    MAX_PENDING = 8
    #: reported latencies the expected latency (``predict``) is the mean of
    LATENCY_WINDOW = 16
    #: the prediction horizon is rounded to this (ns): the coarse integrator caches one scheme
    #: per piece length, and precision below 0.1 ms changes nothing here
    PREDICTION_QUANTUM_NS = 100_000

    def __init__(self, design, spec: LoopSpec):
        super().__init__(design, spec)
        self.predict = spec.predict_latency

    def reset(self, zhat: np.ndarray) -> None:
        super().reset(zhat)
        self.anchor_ns = 0
        self.anchor = (self.state, COARSE, (0.0, 0.0), -1)  # (state, mode, u in force, index)
        self.commands: list[_Command] = []  # unreported, or acting at or after the anchor
        self.marks: list[tuple[int, np.ndarray]] = []  # (t_j ns, delta_j) from the anchor on
        self.next_ns = 0  # the next sample's instant if none is missed
        self.switch_ns: int | None = None
        self.reported: list[int] = []  # the last reported latencies (ns)
        self.assumed_ns = 0  # the latency assumed for a command not reported yet
        self.tentative: tuple | None = None  # (schedule, (state, mode, u, index))
        self.counts = {"reports": 0, "late_reports": 0, "frozen": 0, "repropagations": 0}

    # -- reports
    def report_actuation(self, index: int, latency: float | None, u=None) -> None:
        """Command ``index`` (0 the first since reset) took effect ``latency`` (s) after its
        sample instant, with the accelerations ``u`` (rad/s^2, default as sent); ``latency``
        None: the plant dropped it."""
        command = next((c for c in self.commands if c.index == index), None)
        if command is None or command.instant_ns is not None or command.dropped:
            self.counts["late_reports"] += 1  # before the anchor (frozen), or unknown
            return
        self.counts["reports"] += 1
        if latency is None:
            command.dropped = True
            return
        latency_ns = max(0, int(round(float(latency) * 1e9)))
        command.instant_ns = command.sample_ns + latency_ns
        if u is not None:
            command.u = (float(u[0]), float(u[1]))
        self.reported.append(latency_ns)
        del self.reported[: -self.LATENCY_WINDOW]
        if self.predict:
            q = self.PREDICTION_QUANTUM_NS
            self.assumed_ns = q * int(round(sum(self.reported) / len(self.reported) / q))
        else:
            self.assumed_ns = latency_ns

    # -- the schedule and the piecewise propagation
    def _instant(self, command: _Command) -> int:
        if command.instant_ns is not None:
            return command.instant_ns
        return command.sample_ns + self.assumed_ns

    def _schedule(self, t0_ns: int, t1_ns: int) -> tuple:
        """The commands acting in ``[t0, t1)``: ``(instant ns, index, u)`` in time order."""
        return tuple(sorted((self._instant(c), c.index, c.u) for c in self.commands
                            if not c.dropped and t0_ns <= self._instant(c) < t1_ns))

    def _step(self, state, mode: str, u, delta, h_ns: int):
        dt_ns = int(round(self.dt * 1e9))
        if h_ns % dt_ns == 0:  # whole periods: the held steps of HeldLoop (bit for bit)
            periods = h_ns // dt_ns
            if mode == FINE:
                return self.fine.advance(state, u, delta, periods)
            return self.coarse.advance(state, u, periods)
        if mode == FINE:
            return self.fine.advance_by(state, u, delta, h_ns)
        return self.coarse.advance_by(state, u, h_ns)

    def _propagate(self, start: tuple, t0_ns: int, t1_ns: int, snap_ns: int | None = None):
        """``start = (state, mode, u in force, its index)`` at ``t0`` on to ``t1``; returns that
        tuple at ``t1`` and, with ``snap_ns``, at that sample instant (before what acts there)."""
        state, mode, active, index = start
        events = self._schedule(t0_ns, t1_ns)
        marks = self.marks
        snap = None
        t, i = t0_ns, 0
        while True:
            if t == snap_ns and snap is None:
                snap = (state, mode, active, index)
            while i < len(events) and events[i][0] <= t:
                if events[i][1] > index:  # an older command after a newer one: superseded
                    active, index = events[i][2], events[i][1]
                i += 1
            if mode == COARSE and self.switch_ns is not None and t == self.switch_ns:
                state, mode = self.coarse.to_alpha(state), FINE
            if t >= t1_ns:
                break
            delta, end = self.delta_last, t1_ns
            for mark_ns, mark_delta in marks:
                if mark_ns <= t:
                    delta = mark_delta
                elif mark_ns < end:
                    end = mark_ns
                    break
            if i < len(events):
                end = min(end, events[i][0])
            if mode == COARSE and self.switch_ns is not None and t < self.switch_ns < end:
                end = self.switch_ns
            if snap_ns is not None and t < snap_ns < end:
                end = snap_ns
            state = self._step(state, mode, active, delta, end - t)
            t = end
        return (state, mode, active, index), snap

    def _freeze(self, t_ns: int) -> None:
        limit = t_ns - self.MAX_PENDING * int(round(self.dt * 1e9))
        for c in self.commands:
            if c.instant_ns is None and not c.dropped and c.sample_ns < limit:
                c.instant_ns = self._instant(c)
                self.counts["frozen"] += 1

    def _new_anchor(self, t_ns: int) -> int:
        pending = [c.sample_ns for c in self.commands if c.instant_ns is None and not c.dropped]
        return min(pending) if pending else t_ns

    def _move_anchor(self, anchor_ns: int, snap: tuple) -> None:
        self.anchor_ns, self.anchor = anchor_ns, snap
        self.commands = [c for c in self.commands if not c.dropped and (
            c.instant_ns is None or c.instant_ns >= anchor_ns)]
        keep = max((j for j, (m, _) in enumerate(self.marks) if m <= anchor_ns), default=0)
        del self.marks[:keep]

    def update(self, tip: np.ndarray, periods: int) -> ControlOutput:
        dt_ns = int(round(self.dt * 1e9))
        t_ns = self.next_ns + (periods - 1) * dt_ns if self.samples else 0
        self._freeze(t_ns)
        anchor_ns = self._new_anchor(t_ns)
        schedule = (self.anchor_ns, t_ns, self.switch_ns, self._schedule(self.anchor_ns, t_ns))
        if (self.tentative is not None and self.tentative[0] == schedule
                and anchor_ns in (self.anchor_ns, t_ns)):
            now = self.tentative[1]  # the assumption held: the estimate stands
            snap = now if anchor_ns == t_ns else self.anchor
        else:
            if self.samples:
                self.counts["repropagations"] += 1
            now, snap = self._propagate(self.anchor, self.anchor_ns, t_ns, anchor_ns)
        self._move_anchor(anchor_ns, snap)
        self.state, self.mode, active, index = now
        self.time = t_ns * 1e-9
        delta = self.delta(tip)
        self.marks.append((t_ns, delta))
        switched = self.check_switch()
        if switched:
            self.switch_ns = t_ns
        if self.predict and self.assumed_ns > 0:
            horizon = t_ns + self.assumed_ns
            predicted, _ = self._propagate((self.state, self.mode, active, index), t_ns,
                                           horizon)
            u = self.law(predicted[0])
        else:
            u = self.law(self.state)
        u = (float(u[0]), float(u[1]))
        self.commands.append(_Command(self.samples, t_ns, u))
        self.next_ns = t_ns + dt_ns
        self.delta_last = delta
        tentative, _ = self._propagate((self.state, self.mode, active, index), t_ns,
                                       self.next_ns)
        self.tentative = ((self.anchor_ns, self.next_ns, self.switch_ns,
                           self._schedule(self.anchor_ns, self.next_ns)), tentative)
        self.state = tentative[0]
        self.time = self.next_ns * 1e-9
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
        The loop models the instants at which the plant applies its commands (a fixed delay:
        :class:`PredictiveLoop`; reported instants: :class:`InstantLoop`); its state depends
        on them, so it has no linear loop matrix.
    reported_instants : bool
        The loop takes the plant's reports of the application instants
        (:class:`InstantLoop`, :meth:`~.controller.Controller.report_actuation`).
    predict_latency : bool
        :class:`InstantLoop`: ``u_k`` from the estimate predicted over the expected latency.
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
    reported_instants: bool = False
    predict_latency: bool = False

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
        (zero-order hold over the interval); a loop that takes reported instants leaves them
        to the plant's actuation model (default: the zero-order hold)."""
        if self.reported_instants:
            return 0.0
        return float(params.actuation_delay) if self.predictive else 0.0

    def make_loop(self, design) -> _Loop:
        if self.reported_instants:
            return InstantLoop(design, self)
        return PredictiveLoop(design, self) if self.predictive else HeldLoop(design, self)

    def loop_matrix(self, plant, design, channel: int, dt: float) -> np.ndarray:
        """One-sample transition matrix of the linearised sampled loop (fine stage, about the
        target) for ``channel`` (0 or 1) at ``dt`` (s); ``plant``: the plant's linear model."""
        if self.predictive:
            raise ValueError(f"the linear analysis has no {self.variant.value} loop (its state "
                             "depends on the actuation instants); scan it with simulate")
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
        LoopSpec(LoopVariant.INSTANT_CORRECTED, predictive=True, reported_instants=True),
        LoopSpec(LoopVariant.INSTANT_PREDICTED, predictive=True, reported_instants=True,
                 predict_latency=True),
    )
}


def loop_for(variant: LoopVariant | str) -> LoopSpec:
    """The registry entry of ``variant`` (a :class:`LoopVariant` or its value)."""
    return LOOPS[LoopVariant(variant)]


#: The variant for a plant that applies commands a fixed delay after their measurement (the
#: realtime graph's), from the registry.
DELAYED_ACTUATION_VARIANT = next(v for v, s in LOOPS.items()
                                 if s.predictive and not s.reported_instants)
