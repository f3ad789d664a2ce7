"""The continuous closed loop (eqs 82-83, ``dt -> 0``): :class:`UnifiedLoop`, offline only.

The paper's "plant and observer as a unified system": plant and estimator integrated together
as ``w' = L w + g(w)`` with ETDRK4 (:class:`flexarm_plant.integrator.ExponentialRK4`), the
switch (70) located inside the step; see the class docstring. The sampled loop is
:class:`~.controller.Controller`; both are run by :func:`~.simulation.simulate`.

Pure Python, no ROS.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from flexarm_plant.dynamics import ArmDynamics, rotation
from flexarm_plant.integrator import ExponentialRK4, accuracy_step
from flexarm_plant.model import ArmModel

from .controller import ControllerDesign
from .linear_model import linear_model
from .loops import COARSE, FINE


def unified_step(model: ArmModel) -> float:
    """Default ETDRK4 step (s) of :class:`UnifiedLoop`: half of :func:`accuracy_step`.

    In the continuous loop the forcing carries ``L (delta - H alpha)`` and
    ``N(alpha, -C alpha-hat)`` of the fast plant modes, so it is rougher than with ``u`` held.
    Against DOP853 (rtol 1e-11, with the switch as a terminal event), max tip-position errors
    over the first second of fine control: Fig 8 5.5e-4 m at 5 ms, 4.0e-5 m at 2.5 ms,
    2.7e-6 m at 1.25 ms; Fig 6 1.6e-5 m at 2.5 ms, 9.5e-6 m at 1.25 ms; Fig 10 9.0e-6 m at
    10 ms, 5.8e-7 m at 5 ms.
    """
    return 0.5 * accuracy_step(model)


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
