"""The observer/controller (eqs 63-70, 82-87): :class:`Controller` (sampled), :class:`UnifiedLoop`.

:class:`ControllerDesign` holds everything that depends on the arm, the target and the
parameters but not on the sample period: the plant's final state, the ``n-hat``-element
observer model (undamped, ``equations.md`` §12) and its linear model, and the verified gains.

:class:`Controller` is the sampled controller, the object the ROS observer node wraps. One
:meth:`Controller.update` is one sample at ``t_k``:

1. ``delta_k`` from the measured tip position, exactly (eq 58);
2. the switch check (eq 70) on the estimator's joint angles at ``t_k``: both within the
   threshold of ``theta^f``, ``phi^f``; once, no switching back. It comes *before* ``u_k`` so
   that the fine law acts from ``t_1 = t_k`` on, as (70) says;
3. ``u_k`` from the estimator state at ``t_k``: coarse PD (68)-(69) on ``theta-hat``,
   ``phi-hat`` (``u = c (theta^f - theta-hat) - d theta-hat-dot``) or fine ``u = -C alpha-hat``;
4. the estimator advanced over ``[t_k, t_k + dt]`` with ``u_k`` and ``delta_k`` held
   (84)-(87). Fine stage: the exact step ``alpha <- Phi alpha + Gamma_u u + Gamma_delta delta``,
   the top block of ``expm([[A - L H, B u + L delta], [0, 0]] h)`` (precomputed per ``h``). Coarse
   stage: the open-loop estimator (no ``L`` injection, (67)): the nonlinear ``n-hat`` model
   integrated with :class:`flexarm_plant.integrator.PlantIntegrator` (``u`` held), or the
   linear model (exact step) when ``estimator_nonlinear_coarse`` is false.

``delay_compensated`` (a plant that applies each command ``actuation_delay`` = ``D`` after its
measurement, as the realtime graph does): the estimator is driven by the commands as the plant
applies them, each from its own instant (piecewise exact steps), and ``u_k`` comes from the
estimate predicted to ``t_k + D`` with the commands already sent, ``delta_k`` held.

Missed samples (``update(tip, periods=k)``, ``k > 1``: the previous sample was ``k dt`` ago):
the plant held the last command all that time, so before step 1 the estimator runs on over the
``(k - 1) dt`` it missed with the input and ``delta`` of its last step held, and the sample then
proceeds as above from ``t_k``.

:class:`UnifiedLoop` is the continuous (``dt -> 0``) closed loop, offline only: plant and
estimator integrated together as ``w' = L w + g(w)`` with ETDRK4
(:class:`flexarm_plant.integrator.ExponentialRK4`); see its docstring.

Pure Python, no ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

from flexarm_plant.case import ArmCase
from flexarm_plant.dynamics import ArmDynamics, rotation
from flexarm_plant.equilibrium import Equilibrium
from flexarm_plant.integrator import ExponentialRK4, PlantIntegrator, accuracy_step
from flexarm_plant.model import ArmModel

from .config import ControllerParameters, LoopVariant
from .linear_model import LinearModel, linear_model, measurement_delta
from .poles import Gains, design_gains

#: Largest accepted sample period (s). Beyond it no paper case is near stable (the slowest
#: closed-loop poles are ~0.25 1/s, the controlled modes up to 3400 rad/s).
MAX_SAMPLE_PERIOD = 0.1

COARSE = "coarse"
FINE = "fine"


def unified_step(model: ArmModel) -> float:
    """Default ETDRK4 step (s) of :class:`UnifiedLoop`: half of :func:`accuracy_step`.

    In the continuous loop the forcing carries ``L (delta - H alpha)`` and
    ``N(alpha, -C alpha-hat)``
    of the fast plant modes, so it is rougher than with ``u`` held. Against DOP853 (rtol 1e-11,
    with the switch as a terminal event), max tip-position errors over the first second of fine
    control: Fig 8 5.5e-4 m at 5 ms, 4.0e-5 m at 2.5 ms, 2.7e-6 m at 1.25 ms; Fig 6 1.6e-5 m at
    2.5 ms, 9.5e-6 m at 1.25 ms; Fig 10 9.0e-6 m at 10 ms, 5.8e-7 m at 5 ms.
    """
    return 0.5 * accuracy_step(model)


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


@dataclass(frozen=True)
class FineStep:
    """Discretised fine-stage estimator for one interval ``h``, per channel ``k = 0, 1``.

    ``alpha_k <- phi[k] @ alpha_k + gamma_u[k] * u_k + gamma_delta[k] * delta_k``.
    """

    h: float
    phi: tuple[np.ndarray, np.ndarray]
    gamma_u: tuple[np.ndarray, np.ndarray]
    gamma_delta: tuple[np.ndarray, np.ndarray]


def exact_step(matrix: np.ndarray, inputs: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of ``x' = M x + G w`` with ``w`` held over ``h``.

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
    """``(Phi, Gamma)`` of one classical RK4 step ``h`` of ``x' = M x + G w`` (``w`` held)."""
    x = matrix * h
    ident = np.eye(matrix.shape[0])
    x2 = x @ x
    x3 = x2 @ x
    phi = ident + x + x2 / 2 + x3 / 6 + x3 @ x / 24
    series = ident + x / 2 + x2 / 6 + x3 / 24
    return phi, h * series @ inputs


def _repeat(phi: np.ndarray, gamma: np.ndarray, times: int) -> tuple[np.ndarray, np.ndarray]:
    """``times`` consecutive steps of ``x <- phi x + gamma w`` with ``w`` held."""
    out_phi, out_gamma = phi.copy(), gamma.copy()
    for _ in range(times - 1):
        out_phi, out_gamma = phi @ out_phi, phi @ out_gamma + gamma
    return out_phi, out_gamma


class ControllerDesign:
    """Everything of the controller that depends on the arm, target and parameters, not on ``dt``.

    Attributes
    ----------
    arm_case : ArmCase
    params : ControllerParameters
    equilibrium : Equilibrium
        The final state from the *plant* model (``equations.md`` §6, §17).
    observer_model : ArmModel
        The ``n-hat``-element model (same arm, undamped).
    observer_dynamics : ArmDynamics
        Its nonlinear dynamics at the plant's slide ``d`` (the coarse estimator, eq 67).
    linear : LinearModel
        ``A-hat_k, B-hat_k, H-hat_k`` (also as :attr:`A1`, :attr:`A2`, :attr:`B1`, ...).
    gains : Gains
        ``C_k``, ``L_k`` and their pole verification.
    estimator_max_step : float
        ETDRK4 step bound (s) of the nonlinear coarse estimator (:func:`accuracy_step` of the
        plant).
    """

    def __init__(
        self,
        arm_case: ArmCase,
        params: ControllerParameters,
        equilibrium: Equilibrium,
        observer_model: ArmModel,
        linear: LinearModel,
        gains: Gains,
        estimator_max_step: float,
    ):
        self.arm_case = arm_case
        self.params = params
        self.equilibrium = equilibrium
        self.observer_model = observer_model
        self.observer_dynamics = ArmDynamics(observer_model, equilibrium.slide)
        self.linear = linear
        self.gains = gains
        self.estimator_max_step = float(estimator_max_step)
        self.length = float(observer_model.length)
        c = (gains.C1.reshape(-1), gains.C2.reshape(-1))
        l_ = (gains.L1.reshape(-1), gains.L2.reshape(-1))
        a = (linear.A1, linear.A2)
        b = (linear.B1, linear.B2)
        h = (linear.H1, linear.H2)
        self.control_gain = c
        self.observer_gain = l_
        #: ``A-hat_k - L_k H-hat_k`` and its inputs ``[B-hat_k, L_k]`` (fine estimator, eq 85)
        self.fine_matrix = tuple(a[k] - np.outer(l_[k], h[k]) for k in (0, 1))
        self.fine_inputs = tuple(np.column_stack((b[k], l_[k])) for k in (0, 1))

    @classmethod
    def from_case(cls, arm_case: ArmCase, params: ControllerParameters) -> ControllerDesign:
        equilibrium = arm_case.equilibrium()
        observer_arm = replace(
            arm_case.arm, elements=int(params.observer_elements), damping_ratio=0.0
        )
        observer_model = ArmModel(observer_arm)
        linear = linear_model(observer_model, equilibrium, include_damping=False)
        gains = design_gains(linear, params)
        step = accuracy_step(arm_case.model())
        return cls(arm_case, params, equilibrium, observer_model, linear, gains, step)

    # convenience views of the linear model
    @property
    def A1(self) -> np.ndarray:
        return self.linear.A1

    @property
    def A2(self) -> np.ndarray:
        return self.linear.A2

    @property
    def B1(self) -> np.ndarray:
        return self.linear.B1

    @property
    def B2(self) -> np.ndarray:
        return self.linear.B2

    @property
    def H1(self) -> np.ndarray:
        return self.linear.H1

    @property
    def H2(self) -> np.ndarray:
        return self.linear.H2

    # -- laws ---------------------------------------------------------------------------------
    def coarse_law(
        self, theta_hat: float, phi_hat: float, theta_dot_hat: float, phi_dot_hat: float
    ) -> tuple[float, float]:
        """Eqs (68)-(69): ``u = c (target - angle) - d rate`` on the estimator's joint state."""
        c, d = self.params.coarse_gains
        eq = self.equilibrium
        return (
            c * (eq.theta - theta_hat) - d * theta_dot_hat,
            c * (eq.phi - phi_hat) - d * phi_dot_hat,
        )

    def fine_law(self, alpha_1, alpha_2) -> tuple[float, float]:
        """Eq (66): ``u_k = -C_k alpha-hat_k``."""
        return (-float(self.control_gain[0] @ alpha_1), -float(self.control_gain[1] @ alpha_2))

    def within_switch_threshold(self, theta_hat: float, phi_hat: float) -> bool:
        """Eq (70): both joint-angle errors within the threshold; never without fine control."""
        if not self.params.fine_control:
            return False
        e = self.params.switch_threshold
        return (
            abs(theta_hat - self.equilibrium.theta) <= e
            and abs(phi_hat - self.equilibrium.phi) <= e
        )

    def coarse_pd_matrix(self) -> np.ndarray:
        """Row ``K`` with ``u_k = -K alpha_k``: the coarse PD law in linear coordinates."""
        c, d = self.params.coarse_gains
        k = np.zeros(self.linear.size)
        k[self.linear.angle_index] = c
        k[self.linear.rate_index] = d
        return k

    def fine_step(self, h: float, method: str = "exact", repeats: int = 1) -> FineStep:
        """The fine estimator over ``repeats`` intervals ``h``: exact, or one RK4 step per ``h``."""
        phis, gus, gds = [], [], []
        for k in (0, 1):
            if method == "exact":
                phi, gamma = exact_step(self.fine_matrix[k], self.fine_inputs[k], h * repeats)
            elif method == "rk4":
                phi, gamma = _repeat(
                    *rk4_step(self.fine_matrix[k], self.fine_inputs[k], h), repeats
                )
            elif method == "closed":  # eq (83) inside the interval, only delta held
                closed = self.fine_matrix[k] - np.outer(self.fine_inputs[k][:, 0],
                                                        self.control_gain[k])
                phi, gamma = exact_step(closed, self.fine_inputs[k], h * repeats)
                gamma = np.column_stack((np.zeros(len(phi)), gamma[:, 1]))
            else:
                raise ValueError(f"unknown discretisation {method!r}")
            phis.append(phi)
            gus.append(np.ascontiguousarray(gamma[:, 0]))
            gds.append(np.ascontiguousarray(gamma[:, 1]))
        return FineStep(h * repeats, tuple(phis), tuple(gus), tuple(gds))


class Controller:
    """The sampled observer/controller (eqs 63-70, 84-87); see the module docstring.

    Parameters
    ----------
    design : ControllerDesign
    sample_period : float
        ``dt`` (s), ``0 < dt <=`` :data:`MAX_SAMPLE_PERIOD`.

    The loop structure is ``design.params.variant`` (:class:`~.config.LoopVariant`); the
    default is the paper's. After construction the estimator is :meth:`reset` to the case's
    initial state.
    """

    def __init__(self, design: ControllerDesign, sample_period: float):
        self._design = design
        self.variant = LoopVariant(design.params.variant)
        self._integrator = PlantIntegrator(design.observer_dynamics, design.estimator_max_step)
        lin = design.linear
        self._coarse_inputs = tuple(b.reshape(-1, 1) for b in (lin.B1, lin.B2))
        self._dt = float("nan")
        self._steps: dict[int, object] = {}
        self._fine_steps: dict[int, FineStep] = {}  # delay_compensated: per step length (ns)
        self.set_sample_period(sample_period)
        case = design.arm_case
        self.reset(case.initial_theta, case.initial_phi, case.initial_deflection)

    # -- properties ---------------------------------------------------------------------------
    @property
    def design(self) -> ControllerDesign:
        return self._design

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def sample_period(self) -> float:
        return self._dt

    @property
    def time(self) -> float:
        """Estimator time (s) since :meth:`reset`."""
        return self._time

    @property
    def samples(self) -> int:
        return self._samples

    @property
    def switch_time(self) -> float | None:
        """Estimator time of the switch to fine control, or ``None``."""
        return self._switch_time

    @property
    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """``(alpha-hat_1, alpha-hat_2)`` in the observer's linear coordinates."""
        if self._zhat is not None:
            return self._design.linear.state_to_alpha(self._zhat)
        return self._alpha[0].copy(), self._alpha[1].copy()

    @property
    def estimated_angles(self) -> tuple[float, float, float, float]:
        """``(theta-hat, phi-hat, theta-hat-dot, phi-hat-dot)``."""
        return self._angles_of(self._get_estimate())

    def _angles_of(self, state) -> tuple[float, float, float, float]:
        """The joint angles and rates of an estimator state (n-hat state or ``alpha`` pair)."""
        if self._zhat is not None:
            z = state
            return float(z[0]), float(z[1]), float(z[2]), float(z[3])
        lin = self._design.linear
        a1, a2 = state
        return (
            lin.theta_f + float(a1[lin.angle_index]),
            lin.phi_f + float(a2[lin.angle_index]),
            float(a1[lin.rate_index]),
            float(a2[lin.rate_index]),
        )

    # -- configuration ------------------------------------------------------------------------
    def set_sample_period(self, dt: float) -> None:
        """Set ``dt`` and re-discretise; ``ValueError`` with the reason if it is not usable."""
        if isinstance(dt, bool) or not isinstance(dt, int | float | np.floating | np.integer):
            raise ValueError(f"sample period must be a number, got {dt!r}")
        dt = float(dt)
        if math.isnan(dt) or math.isinf(dt):
            raise ValueError(f"sample period must be finite, got {dt}")
        if dt <= 0:
            raise ValueError(f"sample period must be positive, got {dt}")
        if dt > MAX_SAMPLE_PERIOD:
            raise ValueError(f"sample period {dt} s exceeds the maximum {MAX_SAMPLE_PERIOD} s")
        try:
            steps = {1: self._discretise(dt, 1)}
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"cannot discretise the estimator at dt = {dt} s: {exc}") from exc
        self._dt = dt
        self._steps = steps
        # warm the coarse integrator's scheme for this interval
        count, h = self._integrator.steps_for(dt)
        self._integrator.scheme(h)

    def _discretise(self, dt: float, periods: int) -> dict:
        d = self._design
        rk4_fine = self.variant in (LoopVariant.RK4_FINE, LoopVariant.RK4_ALL)
        method = "rk4" if rk4_fine else "exact"
        if self.variant == LoopVariant.ESTIMATOR_CLOSED:
            method = "closed"
        out = {"fine": d.fine_step(dt, method, periods)}
        if not d.params.estimator_nonlinear_coarse:
            lin = d.linear
            a = (lin.A1, lin.A2)
            coarse = []
            for k in (0, 1):
                if self.variant == LoopVariant.COARSE_UNHELD:
                    m = a[k] - np.outer(self._coarse_inputs[k][:, 0], d.coarse_pd_matrix())
                    phi, _ = exact_step(m, self._coarse_inputs[k], dt * periods)
                    gamma = np.zeros_like(self._coarse_inputs[k])
                elif self.variant == LoopVariant.RK4_ALL:
                    phi, gamma = _repeat(*rk4_step(a[k], self._coarse_inputs[k], dt), periods)
                else:
                    phi, gamma = exact_step(a[k], self._coarse_inputs[k], dt * periods)
                coarse.append((phi, gamma[:, 0].copy()))
            out["coarse"] = coarse
        for key, value in out.items():
            arrays = (
                [*value.phi, *value.gamma_u, *value.gamma_delta]
                if key == "fine"
                else [x for pair in value for x in pair]
            )
            if not all(np.all(np.isfinite(x)) for x in arrays):
                raise ValueError(f"non-finite {key} discretisation")
        return out

    def _step_for(self, periods: int) -> dict:
        step = self._steps.get(periods)
        if step is None:
            if len(self._steps) > 16:
                self._steps = {1: self._steps[1]}
            step = self._discretise(self._dt, periods)
            self._steps[periods] = step
        return step

    def reset(
        self, initial_theta: float, initial_phi: float, deflection: str = "deflected"
    ) -> None:
        """Restart: coarse mode, time 0, the estimator at rest at ``(initial_theta, initial_phi)``.

        ``deflection``: ``'deflected'`` (the n-hat model's static sag at ``initial_phi``) or
        ``'undeformed'``.
        """
        dyn = self._design.observer_dynamics
        for name, value in (("initial_theta", initial_theta), ("initial_phi", initial_phi)):
            if isinstance(value, bool) or not math.isfinite(float(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if deflection == "deflected":
            zhat = dyn.static_state(float(initial_theta), float(initial_phi))
        elif deflection == "undeformed":
            zero = np.zeros(dyn.n)
            zhat = dyn.layout.pack(float(initial_theta), float(initial_phi), zero, zero)
        else:
            raise ValueError(f"deflection must be 'deflected' or 'undeformed', got {deflection!r}")
        self._mode = COARSE
        self._time = 0.0
        self._samples = 0
        self._switch_time: float | None = None
        self._u_previous = (0.0, 0.0)
        self._delta_previous: np.ndarray | None = None
        self._u_last = (0.0, 0.0)  # the input and delta of the last estimator step
        self._delta_last: np.ndarray | None = None
        # delay_compensated: the plant's command in force and those still to come (ns, u)
        self._u_active = (0.0, 0.0)
        self._in_flight: list[tuple[int, tuple[float, float]]] = []
        self._prediction: tuple[int, object] | None = None  # coarse: (instant, predicted state)
        self._estimate_ns = 0  # the instant the estimate is for
        if self._design.params.estimator_nonlinear_coarse:
            self._zhat: np.ndarray | None = zhat
            self._alpha: tuple[np.ndarray, np.ndarray] | None = None
        else:
            self._zhat = None
            self._alpha = self._design.linear.state_to_alpha(zhat)

    # -- the sample ---------------------------------------------------------------------------
    def update(self, tip_position, periods: int = 1) -> ControlOutput:
        """One sample at ``t_k`` from the measured tip position (m); see the module docstring.

        ``periods``: sample periods since the previous sample (``periods - 1`` missed). The
        estimator first runs on over the missed ``(periods - 1) dt`` with its last input and
        ``delta`` held (the plant held the last command), then takes this sample at ``t_k``.
        """
        tip = np.asarray(tip_position, dtype=float)
        if tip.shape != (3,) or not np.all(np.isfinite(tip)):
            raise ValueError(f"tip position must be 3 finite numbers, got {tip_position!r}")
        if isinstance(periods, bool) or int(periods) != periods or periods < 1:
            raise ValueError(f"periods must be a positive integer, got {periods!r}")
        periods = int(periods) if self._samples else 1  # nothing to hold before the first
        d = self._design
        if self.variant == LoopVariant.DELAY_COMPENSATED:
            return self._update_compensated(tip, periods)
        if periods > 1:
            self._hold(periods - 1)
        delta = measurement_delta(tip, d.equilibrium, d.length)
        delta_used = delta
        if self.variant == LoopVariant.DELAY_U_DELTA and self._delta_previous is not None:
            delta_used = self._delta_previous
        switched = self._check_switch()
        if self._mode == COARSE:
            u = d.coarse_law(*self.estimated_angles)
            self._advance_coarse(u, 1)
        else:
            u = d.fine_law(*self._alpha)
            self._advance_fine(u, delta_used, 1)
        self._u_last, self._delta_last = u, delta_used
        self._time += periods * self._dt
        self._samples += 1
        sent = u
        if self.variant in (LoopVariant.DELAY_U, LoopVariant.DELAY_U_DELTA):
            sent, self._u_previous = self._u_previous, u
        self._delta_previous = delta
        mode = FINE if (self._mode == FINE) else COARSE
        return ControlOutput(float(sent[0]), float(sent[1]), mode, delta, switched)

    # -- delay_compensated ----------------------------------------------------------------------
    def _update_compensated(self, tip: np.ndarray, periods: int) -> ControlOutput:
        d = self._design
        dt_ns = int(round(self._dt * 1e9))
        delay_ns = int(round(d.params.actuation_delay * 1e9))
        # the last step ended where the estimate is (a new dt counts from this sample on)
        t_ns = self._estimate_ns + (periods - 1) * dt_ns if self._samples else 0
        if self._estimate_ns < t_ns:  # missed samples: on to t_k with the plant's commands
            self._set_estimate(self._propagate(self._get_estimate(), self._estimate_ns, t_ns,
                                               self._delta_last, commit=True))
        delta = measurement_delta(tip, d.equilibrium, d.length)
        switched = self._check_switch()
        state = self._get_estimate()
        step_end, horizon = t_ns + dt_ns, t_ns + delay_ns
        start = t_ns
        if delay_ns >= dt_ns:  # this sample's step is the start of the prediction: take it once
            state = self._propagate(state, t_ns, step_end, delta, commit=True)
            self._set_estimate(state)
            start = step_end
        cached = self._prediction
        if self._mode == COARSE and cached is not None and start <= cached[0] <= horizon:
            # open loop (no delta): the last prediction is exact, so go on from it (one step
            # instead of the whole horizon)
            start, state = cached
        predicted = self._propagate(state, start, horizon, delta, commit=False)
        self._prediction = (horizon, predicted) if self._mode == COARSE else None
        if self._mode == COARSE:
            u = d.coarse_law(*self._angles_of(predicted))
        else:
            u = d.fine_law(*predicted)
        u = (float(u[0]), float(u[1]))
        if delay_ns > 0:
            self._in_flight.append((horizon, u))
        else:
            self._u_active = u
        if delay_ns < dt_ns:  # on from the prediction: u_k acts from t_k + delay
            self._set_estimate(self._propagate(predicted, horizon, step_end, delta, commit=True))
        self._estimate_ns = step_end
        self._delta_last = delta
        self._time = self._estimate_ns * 1e-9
        self._samples += 1
        mode = FINE if self._mode == FINE else COARSE
        return ControlOutput(u[0], u[1], mode, delta, switched)

    def _get_estimate(self):
        return self._zhat if self._zhat is not None else self._alpha

    def _set_estimate(self, state) -> None:
        if self._zhat is not None:
            self._zhat = state
        else:
            self._alpha = state

    def _propagate(self, state, t0_ns: int, t1_ns: int, delta, commit: bool):
        """``state`` from ``t0`` to ``t1`` with each command from the instant the plant applies
        it (``delta`` held); ``commit``: those commands are now in force (the plant's view)."""
        active = self._u_active
        flight = self._in_flight
        i, t = 0, t0_ns
        while t < t1_ns:
            if i < len(flight) and flight[i][0] <= t:
                active = flight[i][1]
                i += 1
                continue
            end = min(t1_ns, flight[i][0]) if i < len(flight) else t1_ns
            state = self._step_state(state, active, delta, end - t)
            t = end
        if commit:  # a command due exactly at t1 stays in flight: it acts from t1 on
            self._u_active = active
            del flight[:i]
        return state

    def _step_state(self, state, u, delta, h_ns: int):
        """One exact step of ``h_ns`` with ``u`` (and, fine, ``delta``) held."""
        h = h_ns * 1e-9
        if self._mode == FINE:
            step = self._fine_steps.get(h_ns)
            if step is None:
                if len(self._fine_steps) > 64:
                    self._fine_steps.clear()
                step = self._design.fine_step(h)
                self._fine_steps[h_ns] = step
            a1, a2 = state
            return (step.phi[0] @ a1 + step.gamma_u[0] * u[0] + step.gamma_delta[0] * delta[1],
                    step.phi[1] @ a2 + step.gamma_u[1] * u[1] + step.gamma_delta[1] * delta[2])
        if self._zhat is not None:
            return self._integrator.advance(state, u, h)
        lin = self._design.linear
        out = []
        for k, a in enumerate((lin.A1, lin.A2)):
            phi, gamma = exact_step(a, self._coarse_inputs[k], h)
            out.append(phi @ state[k] + gamma[:, 0] * u[k])
        return tuple(out)

    def _check_switch(self) -> bool:
        """Eq (70) on the estimate at ``t_k``: enter fine control (once); True if it did now."""
        if self._mode != COARSE:
            return False
        theta, phi, _, _ = self.estimated_angles
        if not self._design.within_switch_threshold(theta, phi):
            return False
        self._enter_fine()
        return True

    def _hold(self, missed: int) -> None:
        """The missed samples: ``missed * dt`` more of the last step's input and ``delta``."""
        if self._mode == COARSE:
            self._advance_coarse(self._u_last, missed)
        else:
            self._advance_fine(self._u_last, self._delta_last, missed)

    def _enter_fine(self) -> None:
        if self._zhat is not None:
            self._alpha = self._design.linear.state_to_alpha(self._zhat)
            self._zhat = None
        self._mode = FINE
        self._switch_time = self._time

    def _advance_fine(self, u, delta, periods: int) -> None:
        step: FineStep = self._step_for(periods)["fine"]
        a1, a2 = self._alpha
        self._alpha = (
            step.phi[0] @ a1 + step.gamma_u[0] * u[0] + step.gamma_delta[0] * delta[1],
            step.phi[1] @ a2 + step.gamma_u[1] * u[1] + step.gamma_delta[1] * delta[2],
        )

    def _advance_coarse(self, u, periods: int) -> None:
        h = periods * self._dt
        if self._zhat is None:  # linear coarse estimator (N-hat omitted)
            step = self._step_for(periods)["coarse"]
            a1, a2 = self._alpha
            self._alpha = (step[0][0] @ a1 + step[0][1] * u[0], step[1][0] @ a2 + step[1][1] * u[1])
            return
        dyn = self._design.observer_dynamics
        if self.variant == LoopVariant.COARSE_UNHELD:
            law = self._design.coarse_law
            count, sub = self._integrator.steps_for(h)
            scheme = self._integrator.scheme(sub)

            def forcing(s: np.ndarray) -> np.ndarray:
                return dyn.forcing(s, law(s[0], s[1], s[2], s[3]))

            z = self._zhat
            for _ in range(count):
                z = scheme.step(z, forcing)
            self._zhat = z
        elif self.variant == LoopVariant.RK4_ALL:
            z = self._zhat
            for _ in range(periods):
                z = rk4_classic(dyn.derivative, z, u, self._dt)
            self._zhat = z
        else:
            self._zhat = self._integrator.advance(self._zhat, u, h)


def rk4_classic(derivative, z: np.ndarray, u, h: float) -> np.ndarray:
    """One classical RK4 step of ``z' = derivative(z, u)`` with ``u`` held."""
    k1 = derivative(z, u)
    k2 = derivative(z + 0.5 * h * k1, u)
    k3 = derivative(z + 0.5 * h * k2, u)
    k4 = derivative(z + h * k3, u)
    return z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


# =============================================================================================
class UnifiedLoop:
    """The continuous closed loop (``dt -> 0``, "plant and observer as a unified system").

    Offline only. The plant (``n`` elements, damping included) is carried in its linear
    coordinates ``alpha = (alpha_1, alpha_2)`` (exact: ``alpha' = A alpha + B u + N``); the
    estimator is the ``n-hat`` nonlinear model in physical variables during coarse control
    (or ``alpha-hat`` in linear coordinates if ``estimator_nonlinear_coarse`` is false), and
    ``alpha-hat`` during fine control. The combined state ``w`` obeys ``w' = L w + g(w)``:

    * coarse: ``L = diag(A_plant, L-hat)`` (``L-hat`` the estimator's structural operator), and
      ``g`` = ``B u + N(alpha, u)`` on the plant's rate rows and the estimator's forcing, with
      ``u`` = the PD law (68)-(69) on the estimator's joint state;
    * fine: ``L = [[A, -B C], [L H, A-hat - B-hat C - L H-hat]]`` exact (eqs 82-83 linear
      part) and ``g`` = ``N(alpha, -C alpha-hat)`` on the plant's displacement-rate rows and
      ``L (delta(alpha) - H alpha)`` on the estimator rows (``delta`` exact, eq 58).

    Both are integrated with fixed-step ETDRK4 (step :attr:`step`). The switch (70) is
    detected at each step end; its instant ``t_1`` inside the step is then located by a root of
    the cubic Hermite interpolants of ``theta-hat``, ``phi-hat`` (values and rates at both
    ends; error O(h^4), i.e. well below 1 microsecond for the steps used), the step is redone
    as a coarse step to ``t_1`` and a fine step from ``t_1`` to the step end, so the time grid
    is kept.
    """

    def __init__(
        self,
        design: ControllerDesign,
        plant_model: ArmModel | None = None,
        step: float | None = None,
    ):
        self.design = design
        eq = design.equilibrium
        self.plant_model = plant_model if plant_model is not None else design.arm_case.model()
        self.plant = linear_model(self.plant_model, eq, include_damping=True)
        self.plant_dynamics = ArmDynamics(self.plant_model, eq.slide)
        self.step = float(step) if step is not None else unified_step(self.plant_model)
        if not (self.step > 0 and math.isfinite(self.step)):
            raise ValueError(f"step must be positive and finite, got {step!r}")
        p, lin = self.plant, design.linear
        n, m = p.n, lin.n
        np_, ne = p.size, lin.size
        self._np, self._ne = np_, ne
        self.nonlinear_estimator = bool(design.params.estimator_nonlinear_coarse)
        est_size = 4 * m + 4 if self.nonlinear_estimator else 2 * ne
        self.size = 2 * np_ + est_size
        assert est_size == 2 * ne

        # coarse operator and forcing rows
        lc = np.zeros((self.size, self.size))
        lc[:np_, :np_] = p.A1
        lc[np_ : 2 * np_, np_ : 2 * np_] = p.A2
        rate_rows = np.arange(n + 1, 2 * n + 2)
        plant_rate_rows = np.concatenate((rate_rows, np_ + rate_rows))
        if self.nonlinear_estimator:
            lc[2 * np_ :, 2 * np_ :] = design.observer_dynamics.linear_operator()
            est_rows = 2 * np_ + design.observer_dynamics.layout.forcing_rows
        else:
            lc[2 * np_ : 2 * np_ + ne, 2 * np_ : 2 * np_ + ne] = lin.A1
            lc[2 * np_ + ne :, 2 * np_ + ne :] = lin.A2
            est_rate = np.arange(m + 1, 2 * m + 2)
            est_rows = np.concatenate((2 * np_ + est_rate, 2 * np_ + ne + est_rate))
        self.coarse_operator = lc
        self.coarse_rows = np.concatenate((plant_rate_rows, est_rows))
        self._plant_rate = rate_rows

        # fine operator and forcing rows
        c1, c2 = design.control_gain
        l1, l2 = design.observer_gain
        lf = np.zeros((self.size, self.size))
        e0 = 2 * np_
        lf[:np_, :np_] = p.A1
        lf[np_ : 2 * np_, np_ : 2 * np_] = p.A2
        lf[:np_, e0 : e0 + ne] = -np.outer(p.B1, c1)
        lf[np_ : 2 * np_, e0 + ne :] = -np.outer(p.B2, c2)
        lf[e0 : e0 + ne, :np_] = np.outer(l1, p.H1)
        lf[e0 + ne :, np_ : 2 * np_] = np.outer(l2, p.H2)
        lf[e0 : e0 + ne, e0 : e0 + ne] = lin.A1 - np.outer(lin.B1, c1) - np.outer(l1, lin.H1)
        lf[e0 + ne :, e0 + ne :] = lin.A2 - np.outer(lin.B2, c2) - np.outer(l2, lin.H2)
        self.fine_operator = lf
        flex_rate = np.arange(n + 1, 2 * n + 1)
        self._plant_flex_rate = flex_rate
        self.fine_rows = np.concatenate((flex_rate, np_ + flex_rate, np.arange(e0, self.size)))

        self._coarse_buffer = np.zeros(len(self.coarse_rows))
        self._tip_lever = p.tip_lever
        self._tip_sag_model = float(p.u_z_f[-1])
        self._tip_sag_target = float(eq.tip_deflection)
        self._q_target = rotation(eq.theta, eq.phi)
        self._coarse_scheme = ExponentialRK4(lc, self.step, self.coarse_rows)
        self._fine_scheme = ExponentialRK4(lf, self.step, self.fine_rows)

    # -- state handling -----------------------------------------------------------------------
    def initial_state(self, plant_state: np.ndarray, estimator_state: np.ndarray) -> np.ndarray:
        """Combined coarse-stage ``w`` from the physical plant and n-hat estimator states."""
        a1, a2 = self.plant.state_to_alpha(plant_state)
        if self.nonlinear_estimator:
            est = np.asarray(estimator_state, dtype=float)
        else:
            est = np.concatenate(self.design.linear.state_to_alpha(estimator_state))
        return np.concatenate((a1, a2, est))

    def plant_state(self, w: np.ndarray) -> np.ndarray:
        """Physical plant state from ``w``."""
        np_ = self._np
        return self.plant.alpha_to_state(w[:np_], w[np_ : 2 * np_])

    def estimator_angles(self, w: np.ndarray, mode: str) -> tuple[float, float, float, float]:
        """``(theta-hat, phi-hat, theta-hat-dot, phi-hat-dot)`` from ``w``."""
        e0 = 2 * self._np
        if mode == COARSE and self.nonlinear_estimator:
            return float(w[e0]), float(w[e0 + 1]), float(w[e0 + 2]), float(w[e0 + 3])
        lin, ne = self.design.linear, self._ne
        i, r = lin.angle_index, lin.rate_index
        return (
            lin.theta_f + float(w[e0 + i]),
            lin.phi_f + float(w[e0 + ne + i]),
            float(w[e0 + r]),
            float(w[e0 + ne + r]),
        )

    def control(self, w: np.ndarray, mode: str) -> tuple[float, float]:
        """``u`` at state ``w``."""
        if mode == COARSE:
            return self.design.coarse_law(*self.estimator_angles(w, mode))
        e0, ne = 2 * self._np, self._ne
        return self.design.fine_law(w[e0 : e0 + ne], w[e0 + ne :])

    def to_fine(self, w: np.ndarray) -> np.ndarray:
        """Convert a coarse-stage ``w`` to the fine stage (estimator into ``alpha-hat``)."""
        if not self.nonlinear_estimator:
            return w.copy()
        e0 = 2 * self._np
        a1, a2 = self.design.linear.state_to_alpha(w[e0:])
        return np.concatenate((w[:e0], a1, a2))

    # -- forcing ------------------------------------------------------------------------------
    def _delta_yz(self, a1: np.ndarray, a2: np.ndarray) -> tuple[float, float]:
        """``(delta_y, delta_z)`` of eq (58) for the plant state ``alpha`` (scalar arithmetic)."""
        p, n = self.plant, self.plant.n
        th = p.theta_f + float(a1[n])
        ph = p.phi_f + float(a2[n])
        x0, x1, x2 = self._tip_lever, float(a1[n - 1]), float(a2[n - 1]) + self._tip_sag_model
        st, ct, sp, cp = math.sin(th), math.cos(th), math.sin(ph), math.cos(ph)
        # x* = Q x (eq 2)
        gx = sp * ct * x0 - st * x1 - cp * ct * x2
        gy = sp * st * x0 + ct * x1 - cp * st * x2
        gz = cp * x0 + sp * x2
        q = self._q_target  # delta = Q_t^T x* - [l + d, 0, Delta]
        dy = q[0, 1] * gx + q[1, 1] * gy + q[2, 1] * gz
        dz = q[0, 2] * gx + q[1, 2] * gy + q[2, 2] * gz - self._tip_sag_target
        return dy, dz

    def coarse_forcing(self, w: np.ndarray) -> np.ndarray:
        np_, e0 = self._np, 2 * self._np
        u = self.control(w, COARSE)
        p = self.plant
        rows = p.remainder_rows(w[:np_], w[np_:e0], u)
        out = self._coarse_buffer
        n = p.n
        out[:n] = p.B1[n + 1 : 2 * n + 1] * u[0] + rows[0]
        out[n] = u[0]
        out[n + 1 : 2 * n + 1] = p.B2[n + 1 : 2 * n + 1] * u[1] + rows[1]
        out[2 * n + 1] = u[1]
        if self.nonlinear_estimator:
            out[2 * n + 2 :] = self.design.observer_dynamics.forcing(w[e0:], u)
        else:
            lin, m = self.design.linear, self.design.linear.n
            rr = slice(m + 1, 2 * m + 2)
            out[2 * n + 2 :] = np.concatenate((lin.B1[rr] * u[0], lin.B2[rr] * u[1]))
        return out.copy()

    def fine_forcing(self, w: np.ndarray) -> np.ndarray:
        np_, e0, ne = self._np, 2 * self._np, self._ne
        a1, a2 = w[:np_], w[np_:e0]
        c1, c2 = self.design.control_gain
        u = (-float(c1 @ w[e0 : e0 + ne]), -float(c2 @ w[e0 + ne :]))
        p = self.plant
        n = p.n
        rows = p.remainder_rows(a1, a2, u)
        dy, dz = self._delta_yz(a1, a2)
        dy -= float(p.H1 @ a1)
        dz -= float(p.H2 @ a2)
        l1, l2 = self.design.observer_gain
        out = np.empty(2 * n + 2 * ne)
        out[:n] = rows[0]
        out[n : 2 * n] = rows[1]
        out[2 * n : 2 * n + ne] = l1 * dy
        out[2 * n + ne :] = l2 * dz
        return out

    def rhs(self, w: np.ndarray, mode: str) -> np.ndarray:
        """Full time derivative ``L w + g(w)`` (for reference integrators)."""
        if mode == COARSE:
            out = self.coarse_operator @ w
            out[self.coarse_rows] += self.coarse_forcing(w)
        else:
            out = self.fine_operator @ w
            out[self.fine_rows] += self.fine_forcing(w)
        return out

    # -- integration --------------------------------------------------------------------------
    def _switch_instant(self, w0: np.ndarray, w1: np.ndarray, h: float) -> float:
        """``tau`` in ``(0, h]`` where (70) first holds, from cubic Hermite interpolation."""
        a0 = self.estimator_angles(w0, COARSE)
        a1 = self.estimator_angles(w1, COARSE)
        eq, e = self.design.equilibrium, self.design.params.switch_threshold

        def hermite(y0, y1, d0, d1, tau):
            s = tau / h
            h00 = 2 * s**3 - 3 * s**2 + 1
            h10 = s**3 - 2 * s**2 + s
            h01 = -2 * s**3 + 3 * s**2
            h11 = s**3 - s**2
            return h00 * y0 + h10 * h * d0 + h01 * y1 + h11 * h * d1

        def excess(tau):
            th = hermite(a0[0], a1[0], a0[2], a1[2], tau)
            ph = hermite(a0[1], a1[1], a0[3], a1[3], tau)
            return max(abs(th - eq.theta) - e, abs(ph - eq.phi) - e)

        if excess(h) > 0:  # interpolant disagrees at the end (cannot happen: it interpolates)
            return h
        return float(brentq(excess, 0.0, h, xtol=1e-12))

    def run(
        self, plant_state: np.ndarray, estimator_state: np.ndarray, duration: float, stop=None
    ) -> dict:
        """Integrate for ``duration`` s from physical plant / estimator states.

        ``stop(t, z_plant)`` (optional) is called after each step and ends the run when true.
        Returns ``{'t', 'z' (plant physical states), 'u', 'mode' (0 coarse, 1 fine),
        'switch_time', 'steps', 'stopped'}``; row ``j`` is ``t_j = j h`` (``u`` at ``t_j``).
        """
        h = self.step
        count = max(1, int(round(duration / h)))
        w = self.initial_state(plant_state, estimator_state)
        mode = COARSE
        switch_time = None
        if self.design.within_switch_threshold(*self.estimator_angles(w, COARSE)[:2]):
            w, mode, switch_time = self.to_fine(w), FINE, 0.0
        ts = [0.0]
        zs = [self.plant_state(w)]
        us = [self.control(w, mode)]
        modes = [1 if mode == FINE else 0]
        stopped = False
        for j in range(count):
            t_next = (j + 1) * h
            if mode == COARSE:
                w_next = self._coarse_scheme.step(w, self.coarse_forcing)
                if self.design.within_switch_threshold(*self.estimator_angles(w_next, COARSE)[:2]):
                    tau = self._switch_instant(w, w_next, h)
                    mid = w
                    if tau > 1e-12:
                        mid = ExponentialRK4(self.coarse_operator, tau, self.coarse_rows).step(
                            w, self.coarse_forcing
                        )
                    mid = self.to_fine(mid)
                    rest = h - tau
                    if rest > 1e-12:
                        w_next = ExponentialRK4(self.fine_operator, rest, self.fine_rows).step(
                            mid, self.fine_forcing
                        )
                    else:
                        w_next = mid
                    mode = FINE
                    switch_time = j * h + tau
            else:
                w_next = self._fine_scheme.step(w, self.fine_forcing)
            w = w_next
            z = self.plant_state(w)
            ts.append(t_next)
            zs.append(z)
            us.append(self.control(w, mode) if np.all(np.isfinite(w)) else (math.nan, math.nan))
            modes.append(1 if mode == FINE else 0)
            if stop is not None and stop(t_next, z):
                stopped = True
                break
        return {
            "t": np.array(ts),
            "z": np.array(zs),
            "u": np.array(us, dtype=float),
            "mode": np.array(modes, dtype=np.int8),
            "switch_time": switch_time,
            "steps": len(ts) - 1,
            "stopped": stopped,
        }
