"""The observer/controller (eqs 63-70, 84-87): :class:`ControllerDesign`, :class:`Controller`.

:class:`ControllerDesign` holds everything that depends on the arm, the target and the
parameters but not on the sample period: the plant's final state, the ``n-hat``-element
observer model (undamped, ``docs/physics.md``) and its linear model, and the verified gains.

:class:`Controller` is the sampled controller, the object the ROS observer node wraps. It is an
estimator (:mod:`~.estimator`: the nonlinear or linear coarse stage, the linear fine stage) run
by the loop strategy of its variant (:mod:`~.loops`). One :meth:`Controller.update` is one
sample at ``t_k``:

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

Missed samples (``update(tip, periods=k)``, ``k > 1``: the previous sample was ``k dt`` ago):
the plant held the last command all that time, so before step 1 the estimator runs on over the
``(k - 1) dt`` it missed with the input and ``delta`` of its last step held, and the sample then
proceeds as above from ``t_k``. (``delay_compensated``: :class:`~.loops.PredictiveLoop`.)

The continuous (``dt -> 0``) closed loop, offline only, is :class:`~.unified.UnifiedLoop`.

Pure Python, no ROS.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from flexarm_plant.case import ArmCase
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.equilibrium import Equilibrium
from flexarm_plant.integrator import accuracy_step
from flexarm_plant.model import ArmModel

from .config import MAX_SAMPLE_PERIOD, ControllerParameters, LoopVariant, sample_period_spec
from .discretise import FineStep, exact_step, repeat_step, rk4_step
from .linear_model import LinearModel, linear_model
from .loops import COARSE, FINE, ControlOutput, LoopSpec, loop_for
from .poles import Gains, design_gains

__all__ = [
    "COARSE",
    "FINE",
    "MAX_SAMPLE_PERIOD",
    "ControlOutput",
    "Controller",
    "ControllerDesign",
    "measure_update_cost",
]


class ControllerDesign:
    """Everything of the controller that depends on the arm, target and parameters, not on ``dt``.

    Attributes
    ----------
    arm_case : ArmCase
    params : ControllerParameters
    equilibrium : Equilibrium
        The final state from the *plant* model (docs/model.md §6).
    observer_model : ArmModel
        The ``n-hat``-element model (same arm, undamped).
    observer_dynamics : ArmDynamics
        Its nonlinear dynamics at the plant's slide ``d`` (the coarse estimator, eq 67).
    linear : LinearModel
        ``A-hat_k, B-hat_k, H-hat_k``.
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
                phi, gamma = repeat_step(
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
        return FineStep(h * repeats, (phis[0], phis[1]), (gus[0], gus[1]), (gds[0], gds[1]))



class Controller:
    """The sampled observer/controller (eqs 63-70, 84-87); see the module docstring.

    Parameters
    ----------
    design : ControllerDesign
    sample_period : float
        ``dt`` (s), ``0 < dt <=`` :data:`MAX_SAMPLE_PERIOD`.

    The loop structure is ``design.params.variant`` (:class:`~.config.LoopVariant`, run as its
    :class:`~.loops.LoopSpec`); the default is the paper's. After construction the estimator
    is :meth:`reset` to the case's initial state.
    """

    def __init__(self, design: ControllerDesign, sample_period: float):
        self._design = design
        self.variant = LoopVariant(design.params.variant)
        self.spec: LoopSpec = loop_for(self.variant)
        self._loop = self.spec.make_loop(design)
        self._dt = float("nan")
        self.set_sample_period(sample_period)
        case = design.arm_case
        self.reset(case.initial_theta, case.initial_phi, case.initial_deflection)

    # -- properties ---------------------------------------------------------------------------
    @property
    def design(self) -> ControllerDesign:
        return self._design

    @property
    def mode(self) -> str:
        return self._loop.mode

    @property
    def sample_period(self) -> float:
        return self._dt

    @property
    def time(self) -> float:
        """Estimator time (s) since :meth:`reset`."""
        return self._loop.time

    @property
    def samples(self) -> int:
        return self._loop.samples

    @property
    def switch_time(self) -> float | None:
        """Estimator time (s) of the switch to fine control, or ``None``."""
        return self._loop.switch_time

    @property
    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """``(alpha-hat_1, alpha-hat_2)`` in the observer's linear coordinates."""
        return self._loop.estimate()

    @property
    def estimated_angles(self) -> tuple[float, float, float, float]:
        """``(theta-hat, phi-hat, theta-hat-dot, phi-hat-dot)`` (rad, rad/s)."""
        return self._loop.angles_of(self._loop.state)

    # -- configuration ------------------------------------------------------------------------
    def set_sample_period(self, dt: float) -> None:
        """Set ``dt`` (s) and re-discretise; ``ValueError`` with the reason if it is not usable.

        The bounds are those of the ``sample_period`` parameter
        (:func:`~.config.sample_period_spec`); the estimator must also discretise it.
        """
        if isinstance(dt, np.floating | np.integer) and not isinstance(dt, bool):
            dt = float(dt)
        dt = sample_period_spec().validate(dt)
        loop = self._loop
        try:
            fine = loop.fine.discretise(dt)
            coarse = loop.coarse.discretise(dt)
            if not fine.finite():
                raise ValueError("non-finite fine discretisation")
            if coarse is not None and not all(np.all(np.isfinite(x)) for pair in coarse
                                              for x in pair):
                raise ValueError("non-finite coarse discretisation")
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"cannot discretise the estimator at dt = {dt} s: {exc}") from exc
        self._dt = dt
        loop.dt = dt
        loop.fine.set_sample_period(dt, fine)
        loop.coarse.set_sample_period(dt, coarse)

    def reset(
        self, initial_theta: float, initial_phi: float, deflection: str = "deflected"
    ) -> None:
        """Restart: coarse mode, time 0, the estimator at rest at ``(initial_theta, initial_phi)``
        (rad).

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
        self._loop.reset(zhat)

    def resynchronise(self, tip_position, iterations: int = 30) -> tuple[float, float]:
        """Restart in coarse control from a measured tip position (m): the estimator at rest in
        static equilibrium at the joint angles whose deflected tip is there.

        The joint angles solve ``tip_angles(static_state(theta, phi)) = tip angles of the
        measurement`` (eqs 94-95) by fixed-point iteration from the measured tip angles (the
        static sag only shifts them slightly). Returns ``(theta, phi)`` (rad).
        """
        tip = np.asarray(tip_position, dtype=float)
        if tip.shape != (3,) or not np.all(np.isfinite(tip)) or not np.any(tip):
            raise ValueError(f"tip position must be 3 finite numbers, not all 0, "
                             f"got {tip_position!r}")
        dyn = self._design.observer_dynamics
        x, y, z = (float(v) for v in tip)
        goal = (math.atan2(y, x), math.acos(max(-1.0, min(1.0, z / float(np.linalg.norm(tip))))))
        theta, phi = goal
        for _ in range(iterations):
            at = dyn.tip_angles(dyn.static_state(theta, phi))
            theta, phi = theta + (goal[0] - at[0]), phi + (goal[1] - at[1])
        self.reset(theta, phi, "deflected")
        return theta, phi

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
        periods = int(periods) if self._loop.samples else 1  # nothing to hold before the first
        return self._loop.update(tip, periods)

    def report_actuation(self, index: int, latency: float | None, u=None) -> None:
        """The plant's report (``ActuationEvent``) of command ``index``: it took effect
        ``latency`` (s) after its sample instant with the accelerations ``u`` (rad/s^2; None:
        as sent), or was dropped (``latency`` None). ``index`` counts the commands
        :meth:`update` returned since the last reset (0 the first). Only loops with
        :attr:`~.loops.LoopSpec.reported_instants` use it; the others ignore it.
        """
        self._loop.report_actuation(int(index), latency, u)


def measure_update_cost(design: ControllerDesign, sample_period: float,
                        samples: int = 40) -> float:
    """CPU time (s) of one :meth:`Controller.update`: the larger of both stages' medians.

    Measured on a scratch controller (coarse samples from the case's start, fine samples from
    the target), so a live controller is not touched. CPU time of this thread, not wall time,
    so that other processes' load at start-up does not count as the observer's own cost.
    """
    scratch = Controller(design, sample_period)
    eq = design.equilibrium
    tip = np.asarray(design.arm_case.target.cartesian, dtype=float)
    costs = []
    for theta, phi in ((design.arm_case.initial_theta, design.arm_case.initial_phi),
                       (eq.theta, eq.phi)):
        scratch.reset(theta, phi)
        times = []
        for _ in range(samples):
            t0 = time.thread_time()
            scratch.update(tip)
            times.append(time.thread_time() - t0)
        costs.append(float(np.median(times)))
    return max(costs)
