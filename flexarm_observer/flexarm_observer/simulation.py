"""The offline closed loop: the 12-element plant and the controller, no ROS.

Sampled loop (the same operations the ROS lockstep run performs, so the two can agree to
rounding): for each sample ``k``::

    out = controller.update(dynamics.tip_position(z))        # t_k
    z = integrator.advance(z, (out.theta_acceleration, out.phi_acceleration), dt)

with :class:`flexarm_plant.integrator.PlantIntegrator` at ``max_step = min(dt, accuracy step)``
(:func:`~.controller.accuracy_step`: 2.5 ms Fig 6, 5 ms Figs 7-9, 10 ms Fig 10; with ``u`` held
the plant's tip is then within 1e-5 m of a 16-times finer integration, e.g. Fig 8 at 4 ms:
9e-6 m, Fig 10 at 10 ms: 2e-7 m). The unified (continuous) loop is
:class:`~.controller.UnifiedLoop` at :func:`~.controller.unified_step` (half the accuracy step).

Definitions (used everywhere):

* **settling time**: the last instant either tip angle (eqs 94-95) is outside the
  :data:`SETTLING_BAND_DEG` = 0.1 degree band around its target (``theta^t``, ``phi^t``),
  interpolated linearly between records; reported only when the run has *converged*, i.e. both
  tip angles stay inside the band from then to the end and for at least :data:`MIN_DWELL_S`.
* **divergence**: a non-finite state, a tip deflection ``|(U_y(n), U_z(n))|`` above
  :data:`DIVERGENCE_DEFLECTION` times the beam length, or a joint-angle error above
  :data:`DIVERGENCE_ANGLE_DEG`; the run stops there with ``diverged = True``.
* **switch time**: the sample (sampled) or the instant inside the step (unified) of eq (70).

Runs are deterministic (bit-identical reruns): fixed steps, no randomness, no threads.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from flexarm_plant.actuation import ActuationModel, FixedDelay, ZeroOrderHold
from flexarm_plant.case import ArmCase, arm_case_from_parameters
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.simulator import DivergenceRule, PlantSimulator

from .config import ControllerParameters, LoopVariant, controller_parameters_from
from .controller import (
    COARSE,
    FINE,
    Controller,
    ControllerDesign,
    UnifiedLoop,
    accuracy_step,
    unified_step,
)

SETTLING_BAND_DEG = 0.1
MIN_DWELL_S = 1.0
#: The divergence rule's bounds offline (:class:`flexarm_plant.simulator.DivergenceRule`):
#: tip deflection as a multiple of the beam length, joint error from the target (deg).
DIVERGENCE_DEFLECTION = DivergenceRule.deflection_fraction
DIVERGENCE_ANGLE_DEG = math.degrees(DivergenceRule.joint_error_limit)


def load_case(name: str) -> tuple[ArmCase, ControllerParameters]:
    """The plant case and the controller parameters of a shipped case file (``fig6``..``fig12``)."""
    from flexarm_bringup.cases import node_parameters

    arm_case = arm_case_from_parameters(node_parameters(name, "plant"))
    params = controller_parameters_from(node_parameters(name, "observer"))
    return arm_case, params


@dataclass
class SimulationResult:
    """Time series and summary of one closed-loop run (SI units; angles in rad)."""

    case: str
    sample_period: float | None
    variant: str
    t: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    theta_dot: np.ndarray
    phi_dot: np.ndarray
    theta_tip: np.ndarray
    phi_tip: np.ndarray
    tip: np.ndarray  # (K, 3)
    mode: np.ndarray  # 0 coarse, 1 fine
    u: np.ndarray  # (K, 2), u held from t_k (sampled) / at t_k (unified)
    target: np.ndarray  # (3,) target tip position
    target_angles: tuple[float, float]  # (theta^t, phi^t)
    joint_targets: tuple[float, float]  # (theta^f, phi^f)
    converged: bool
    diverged: bool
    divergence_reason: str | None
    settling_time_s: float | None
    switch_time_s: float | None
    final_tip_error_m: float
    final_state: dict[str, Any]
    samples: int
    wall_time_s: float
    startup_time_s: float
    duration_s: float
    max_step_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    def summary_dict(self) -> dict[str, Any]:
        """The JSON summary of issue 3 item 4 (exactly these fields)."""
        return {
            "case": self.case,
            "sample_period_s": self.sample_period,
            "converged": bool(self.converged),
            "diverged": bool(self.diverged),
            "settling_time_s": self.settling_time_s,
            "switch_time_s": self.switch_time_s,
            "final_tip_error_m": _finite_or_none(self.final_tip_error_m),
            "final_state": self.final_state,
            "samples": int(self.samples),
            "wall_time_s": float(self.wall_time_s),
        }

    @property
    def stem(self) -> str:
        tag = "unified" if self.sample_period is None else f"dt{self.sample_period * 1e3:g}ms"
        if self.variant != LoopVariant.STANDARD.value:
            tag += f"_{self.variant}"
        return f"{self.case}_{tag}"

    def save(self, out_dir: str | os.PathLike) -> dict[str, Path]:
        """Write ``<stem>`` .csv, .npz, .png and .json into ``out_dir``; return the paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {k: out / f"{self.stem}.{k}" for k in ("csv", "npz", "png", "json")}
        deg = np.degrees
        with open(paths["csv"], "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(
                [
                    "t_s",
                    "theta_deg",
                    "phi_deg",
                    "theta_tip_deg",
                    "phi_tip_deg",
                    "tip_x_m",
                    "tip_y_m",
                    "tip_z_m",
                    "mode",
                    "u_theta_rad_s2",
                    "u_phi_rad_s2",
                ]
            )
            for i in range(len(self.t)):
                writer.writerow(
                    [
                        f"{self.t[i]:.9g}",
                        f"{deg(self.theta[i]):.12g}",
                        f"{deg(self.phi[i]):.12g}",
                        f"{deg(self.theta_tip[i]):.12g}",
                        f"{deg(self.phi_tip[i]):.12g}",
                        f"{self.tip[i, 0]:.12g}",
                        f"{self.tip[i, 1]:.12g}",
                        f"{self.tip[i, 2]:.12g}",
                        FINE if self.mode[i] else COARSE,
                        f"{self.u[i, 0]:.12g}",
                        f"{self.u[i, 1]:.12g}",
                    ]
                )
        np.savez_compressed(
            paths["npz"],
            t=self.t,
            theta=self.theta,
            phi=self.phi,
            theta_dot=self.theta_dot,
            phi_dot=self.phi_dot,
            theta_tip=self.theta_tip,
            phi_tip=self.phi_tip,
            tip=self.tip,
            mode=self.mode,
            u=self.u,
            target=self.target,
        )
        with open(paths["json"], "w", encoding="utf-8") as handle:
            json.dump(self.summary_dict(), handle, indent=2)
        self.plot(paths["png"])
        return paths

    def plot(self, path: str | os.PathLike) -> None:
        """Paper style: joint angles (solid), tip angles (solid with marks) vs time, degrees."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        deg = np.degrees
        fig, ax = plt.subplots(figsize=(7.0, 4.6), dpi=120)
        every = max(1, len(self.t) // 40)
        ax.plot(self.t, deg(self.theta), "k-", lw=1.2, label=r"$\theta$ (joint)")
        ax.plot(self.t, deg(self.phi), "b-", lw=1.2, label=r"$\phi$ (joint)")
        ax.plot(
            self.t,
            deg(self.theta_tip),
            "k-",
            lw=0.8,
            marker="o",
            ms=3.5,
            markevery=every,
            mfc="none",
            label=r"$\theta_{tip}$",
        )
        ax.plot(
            self.t,
            deg(self.phi_tip),
            "b-",
            lw=0.8,
            marker="^",
            ms=3.5,
            markevery=every,
            mfc="none",
            label=r"$\phi_{tip}$",
        )
        for value in self.target_angles:
            ax.axhline(deg(value), color="0.6", lw=0.6, ls=":")
        if self.switch_time_s is not None:
            ax.axvline(self.switch_time_s, color="r", lw=0.6, ls="--", label="switch to fine")
        if self.settling_time_s is not None:
            ax.axvline(
                self.settling_time_s,
                color="g",
                lw=0.6,
                ls="--",
                label=f"settled ({SETTLING_BAND_DEG:g}$^\\circ$)",
            )
        timing = (
            "unified"
            if self.sample_period is None
            else f"$\\Delta t$ = {self.sample_period * 1e3:g} ms"
        )
        ax.set_title(f"{self.case}: joint and tip angles ({timing})")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("angle (deg)")
        ax.set_xlim(self.t[0], self.t[-1])
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8, loc="best")
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def _finite_or_none(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def settling_time(
    t: np.ndarray,
    theta_tip: np.ndarray,
    phi_tip: np.ndarray,
    target: tuple[float, float],
    band_deg: float = SETTLING_BAND_DEG,
    min_dwell: float = MIN_DWELL_S,
) -> float | None:
    """Settling time (s) per the module definition, or ``None`` if the run did not settle."""
    band = math.radians(band_deg)
    err = np.maximum(np.abs(theta_tip - target[0]), np.abs(phi_tip - target[1])) - band
    if not np.all(np.isfinite(err)):
        return None
    outside = np.nonzero(err > 0)[0]
    if len(outside) == 0:
        ts = float(t[0])
    else:
        last = int(outside[-1])
        if last == len(t) - 1:
            return None
        e0, e1 = err[last], err[last + 1]  # e0 > 0 >= e1
        frac = e0 / (e0 - e1) if e0 != e1 else 1.0
        ts = float(t[last] + frac * (t[last + 1] - t[last]))
    if t[-1] - ts < min(min_dwell, 0.5 * (t[-1] - t[0])):
        return None
    return ts


def summarize_series(
    case: str,
    t,
    theta,
    phi,
    theta_dot,
    phi_dot,
    theta_tip,
    phi_tip,
    tip,
    *,
    sample_period: float | None,
    switch_time_s: float | None,
    diverged: bool,
    samples: int,
    wall_time_s: float,
    target=None,
) -> dict[str, Any]:
    """The summary of one run from its time series: the one definition used everywhere.

    ``flexarm simulate``, the DDS runner and ``flexarm analyze`` (on a bag) all call this, so
    converged / settling time / final tip error mean the same thing for each. Series are
    ``(K,)`` arrays (SI, rad), ``tip`` is ``(K, 3)`` (m). ``target`` is the
    :class:`~flexarm_plant.equilibrium.Target`; default: the one of case file ``case``.
    Returns exactly the fields of :meth:`SimulationResult.summary_dict`.
    """
    if target is None:
        arm_case, _ = load_case(case)
        target = arm_case.target
    t = np.asarray(t, dtype=float)
    tip = np.asarray(tip, dtype=float).reshape(-1, 3)
    goal = np.asarray(target.cartesian, dtype=float)
    angles = (float(target.theta), float(target.phi))
    ts = None
    if not diverged and len(t) > 1:
        ts = settling_time(t, np.asarray(theta_tip, float), np.asarray(phi_tip, float), angles)
    tip_end = tip[-1] if len(tip) else np.full(3, math.nan)

    def last(values) -> float | None:
        values = np.asarray(values, dtype=float)
        return _finite_or_none(values[-1]) if len(values) else None

    return {
        "case": case,
        "sample_period_s": None if sample_period is None else float(sample_period),
        "converged": ts is not None,
        "diverged": bool(diverged),
        "settling_time_s": ts,
        "switch_time_s": None if switch_time_s is None else float(switch_time_s),
        "final_tip_error_m": _finite_or_none(float(np.linalg.norm(tip_end - goal))),
        "final_state": {
            "theta": last(theta),
            "phi": last(phi),
            "theta_dot": last(theta_dot),
            "phi_dot": last(phi_dot),
            "tip": [_finite_or_none(x) for x in tip_end],
        },
        "samples": int(samples),
        "wall_time_s": float(wall_time_s),
    }


def divergence(
    z: np.ndarray, layout_n: int, length: float, targets: tuple[float, float]
) -> str | None:
    """Reason the plant state counts as diverged (the default :class:`DivergenceRule`), or None."""
    return DivergenceRule(float(length), (float(targets[0]), float(targets[1]))).reason(
        z, layout_n)


def _plant_actuation(params: ControllerParameters,
                     actuation: ActuationModel | None) -> ActuationModel:
    """The plant's actuation model: the one given, else what the loop variant implies."""
    if actuation is not None:
        return actuation
    if params.variant == LoopVariant.DELAY_COMPENSATED and params.actuation_delay > 0.0:
        return FixedDelay(params.actuation_delay)
    return ZeroOrderHold()


def _resolve(case, controller_params, damping, initial) -> tuple[ArmCase, ControllerParameters]:
    if isinstance(case, str):
        arm_case, params = load_case(case)
    elif isinstance(case, ArmCase):
        arm_case, params = case, ControllerParameters()
    else:
        raise TypeError(f"case must be a case name or an ArmCase, got {type(case).__name__}")
    if controller_params is not None:
        params = controller_params
    if damping is not None:
        arm_case = replace(arm_case, arm=replace(arm_case.arm, damping_ratio=float(damping)))
    if initial is not None:
        if initial not in ("deflected", "undeformed"):
            raise ValueError(f"initial must be 'deflected' or 'undeformed', got {initial!r}")
        arm_case = replace(arm_case, initial_deflection=initial)
    return arm_case, params


def simulate(
    case,
    controller_params: ControllerParameters | None = None,
    sample_period: float | None = None,
    duration: float = 30.0,
    damping: float | None = None,
    initial: str | None = None,
    max_step: float | None = None,
    unified: bool | None = None,
    variant: LoopVariant | str | None = None,
    design: ControllerDesign | None = None,
    missed_samples: Iterable[int] = (),
    actuation: ActuationModel | None = None,
) -> SimulationResult:
    """Run the closed loop; see the module docstring.

    Parameters
    ----------
    case : str or ArmCase
        A case name (its ``observer`` section gives the parameters) or an :class:`ArmCase`
        (with default :class:`ControllerParameters` unless ``controller_params`` is given).
    sample_period : float, optional
        ``dt`` (s) of a sampled run. ``None``: as the parameters say (``unified``, else their
        ``sample_period``).
    unified : bool, optional
        Force the unified (continuous) loop (``True``) or a sampled run (``False``).
    damping, initial : optional overrides of the plant's ``beta`` and initial deflection.
    max_step : float, optional
        Integration step bound (s); default :func:`~.controller.accuracy_step` of the plant
        (and never more than ``dt``).
    variant : optional :class:`~.config.LoopVariant` override.
    design : ControllerDesign, optional
        Reuse a design (for the same arm); saves the start-up. Its parameters are used unless
        ``controller_params`` or ``variant`` are given and differ (then a new design is made).
    missed_samples : iterable of int, optional
        Sampled runs: indices ``k`` of samples the controller misses (as a lost measurement
        over DDS). The plant holds the last command over ``[t_k, t_k + dt]``; the next sample
        taken tells the controller how many periods have passed (``Controller.update(periods)``).
    actuation : ActuationModel, optional
        Sampled runs: when the plant applies each command
        (:mod:`flexarm_plant.actuation`). Default: a zero-order hold from the sample instant,
        or for ``delay_compensated`` a :class:`~flexarm_plant.actuation.FixedDelay` of the
        parameters' ``actuation_delay``.
    """
    t_start = time.perf_counter()
    arm_case, params = _resolve(case, controller_params, damping, initial)
    if design is not None and controller_params is None:
        params = design.params
    if variant is not None:
        params = replace(params, variant=LoopVariant(variant))
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"duration must be positive and finite, got {duration!r}")
    if unified is None:
        unified = sample_period is None and params.unified
    if not unified and sample_period is None:
        sample_period = params.sample_period
    if design is None or design.params != params:
        design = ControllerDesign.from_case(arm_case, params)
    plant_model = arm_case.model()
    dynamics = ArmDynamics(plant_model, design.equilibrium.slide)
    if max_step is not None:
        step = float(max_step)
    else:
        step = unified_step(plant_model) if unified else accuracy_step(plant_model)
    eq = design.equilibrium
    targets = (eq.theta, eq.phi)
    rule = DivergenceRule(float(plant_model.length), (float(eq.theta), float(eq.phi)))
    n = plant_model.n
    z0 = arm_case.initial_state(dynamics)
    name = arm_case.name

    if unified:
        loop = UnifiedLoop(design, plant_model, step)
        zhat0 = arm_case.initial_state(design.observer_dynamics)
        reasons: list[str] = []

        def stop(_t, z):
            reason = rule.reason(z, n)
            if reason:
                reasons.append(reason)
            return reason is not None

        startup = time.perf_counter() - t_start
        t0 = time.perf_counter()
        run = loop.run(z0, zhat0, duration, stop=stop)
        wall = time.perf_counter() - t0
        t, zs, us, modes = run["t"], run["z"], run["u"], run["mode"]
        switch = run["switch_time"]
        samples = run["steps"]
        reason = reasons[0] if reasons else None
        dt_out = None
        used_step = loop.step
    else:
        dt = float(sample_period)
        controller = Controller(design, dt)
        controller.reset(arm_case.initial_theta, arm_case.initial_phi, arm_case.initial_deflection)
        plant_step = min(dt, step)
        plant = PlantSimulator(dynamics, z0, plant_step, _plant_actuation(design.params, actuation),
                               rule)
        count = max(1, int(round(duration / dt)))
        zs = np.empty((count + 1, z0.size))
        us = np.zeros((count + 1, 2))
        modes = np.zeros(count + 1, dtype=np.int8)
        unheld = design.params.variant == LoopVariant.COARSE_UNHELD
        law = design.coarse_law

        def pd_law(s):
            return law(s[0], s[1], s[2], s[3])

        switch = None
        reason = None
        last = count
        startup = time.perf_counter() - t_start
        t0 = time.perf_counter()
        missed = {int(k) for k in missed_samples if int(k) > 0}
        u, mode, periods = (0.0, 0.0), COARSE, 1
        for k in range(count):
            zs[k] = plant.z
            if k in missed:  # the plant holds the last command
                periods += 1
            else:
                out = controller.update(plant.tip_position(), periods)
                periods = 1
                u, mode = (out.theta_acceleration, out.phi_acceleration), out.mode
                if out.switched:
                    switch = k * dt
                plant.submit(u, plant.t, sequence=k)
            us[k] = u
            modes[k] = 1 if mode == FINE else 0
            if unheld and mode == COARSE:
                running = plant.advance_with_law(dt, pd_law)
            else:
                running = plant.advance(dt)
            if not running:
                reason = plant.divergence["reason"]
                last = k + 1
                break
        z = plant.z
        zs[last] = z
        us[last] = us[last - 1]
        modes[last] = modes[last - 1]
        wall = time.perf_counter() - t0
        zs, us, modes = zs[: last + 1], us[: last + 1], modes[: last + 1]
        t = np.arange(last + 1) * dt
        samples = controller.samples
        dt_out = dt
        used_step = plant_step

    tips = np.array([dynamics.tip_position(z) for z in zs])
    with np.errstate(invalid="ignore"):
        tip_angles = np.array(
            [dynamics.tip_angles(z) if np.all(np.isfinite(z)) else (math.nan, math.nan) for z in zs]
        )
    target_angles = (float(arm_case.target.theta), float(arm_case.target.phi))
    diverged = reason is not None
    summary = summarize_series(
        name, t, zs[:, 0], zs[:, 1], zs[:, 2], zs[:, 3], tip_angles[:, 0], tip_angles[:, 1],
        tips, sample_period=dt_out, switch_time_s=switch, diverged=diverged, samples=samples,
        wall_time_s=wall, target=arm_case.target,
    )
    return SimulationResult(
        case=name,
        sample_period=dt_out,
        variant=design.params.variant.value,
        t=t,
        theta=zs[:, 0].copy(),
        phi=zs[:, 1].copy(),
        theta_dot=zs[:, 2].copy(),
        phi_dot=zs[:, 3].copy(),
        theta_tip=tip_angles[:, 0],
        phi_tip=tip_angles[:, 1],
        tip=tips,
        mode=modes,
        u=us,
        target=np.asarray(arm_case.target.cartesian),
        target_angles=target_angles,
        joint_targets=targets,
        converged=summary["converged"],
        diverged=diverged,
        divergence_reason=reason,
        settling_time_s=summary["settling_time_s"],
        switch_time_s=switch,
        final_tip_error_m=float(np.linalg.norm(tips[-1] - arm_case.target.cartesian)),
        final_state=summary["final_state"],
        samples=int(samples),
        wall_time_s=float(wall),
        startup_time_s=float(startup),
        duration_s=float(t[-1]),
        max_step_s=float(used_step),
        extra={"phi_f_deg": math.degrees(eq.phi), "slide_m": eq.slide},
    )
