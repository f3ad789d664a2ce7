"""The offline closed loop: the 12-element plant and the controller, no ROS.

Sampled loop (the same operations the ROS lockstep run performs, so the two can agree to
rounding): for each sample ``k``::

    out = controller.update(dynamics.tip_position(z))        # t_k
    z = integrator.advance(z, (out.theta_acceleration, out.phi_acceleration), dt)

with :class:`flexarm_plant.integrator.PlantIntegrator` at ``max_step = min(dt, accuracy step)``
(:func:`~flexarm_plant.integrator.accuracy_step`: 2.5 ms Fig 6, 5 ms Figs 7-9, 10 ms Fig 10;
with ``u`` held the plant's tip is then within 1e-5 m of a 16-times finer integration, e.g.
Fig 8 at 4 ms: 9e-6 m, Fig 10 at 10 ms: 2e-7 m). The unified (continuous) loop is
:class:`~.unified.UnifiedLoop` at :func:`~.unified.unified_step` (half the accuracy step).

Definitions: settling time, convergence and the summary are those of
:mod:`~.trajectory` (a :class:`SimulationResult` is a :class:`~.trajectory.Trajectory`);
**divergence** (:func:`divergence`): a non-finite state, a tip deflection ``|(U_y(n), U_z(n))|``
above :data:`DIVERGENCE_DEFLECTION` times the beam length, or a joint-angle error above
:data:`DIVERGENCE_ANGLE_DEG`; the run stops there with ``diverged = True``; **switch time**:
the sample (sampled) or the instant inside the step (unified) of eq (70).

A case is given as an :class:`~flexarm_plant.case.ArmCase` (and its controller parameters);
looking a case file up by name is the bringup package's (``flexarm_bringup.cases.load_case``).

Runs are deterministic (bit-identical reruns): fixed steps, no randomness, no threads.
"""

from __future__ import annotations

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
from flexarm_plant.case import ArmCase
from flexarm_plant.dynamics import ArmDynamics
from flexarm_plant.integrator import accuracy_step
from flexarm_plant.simulator import DROPPED, DivergenceRule, PlantSimulator

from .config import ControllerParameters, LoopVariant
from .controller import Controller, ControllerDesign
from .loops import COARSE, FINE, loop_for
from .trajectory import (  # noqa: F401 - settling_time is re-exported for callers
    MIN_DWELL_S,
    SETTLING_BAND_DEG,
    Trajectory,
    settling_time,
)
from .unified import UnifiedLoop, unified_step

#: The divergence rule's bounds offline (:class:`flexarm_plant.simulator.DivergenceRule`):
#: tip deflection as a multiple of the beam length, joint error from the target (deg).
DIVERGENCE_DEFLECTION = DivergenceRule.deflection_fraction
DIVERGENCE_ANGLE_DEG = math.degrees(DivergenceRule.joint_error_limit)


@dataclass(kw_only=True)
class SimulationResult(Trajectory):
    """One offline closed-loop run: its :class:`~.trajectory.Trajectory` plus the run's facts.

    ``u`` is held from ``t_k`` (sampled) or taken at ``t_k`` (unified). The summary fields
    (``converged``, ``settling_time_s``, ``final_tip_error_m``, ``final_state``) are those of
    :meth:`~.trajectory.Trajectory.summarize`, kept as attributes.
    """

    joint_targets: tuple[float, float]  # (theta^f, phi^f), rad
    converged: bool
    divergence_reason: str | None
    settling_time_s: float | None
    final_tip_error_m: float
    final_state: dict[str, Any]
    startup_time_s: float
    duration_s: float
    max_step_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    def summary_dict(self) -> dict[str, Any]:
        """The JSON summary of ``flexarm simulate`` (:meth:`~.trajectory.Trajectory.summarize`)."""
        return self.summarize()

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
        self.write_csv(paths["csv"])
        arrays = {name: getattr(self, name) for name in (
            "t", "theta", "phi", "theta_dot", "phi_dot", "theta_tip", "phi_tip", "tip", "mode",
            "u")}
        if self.target is not None:
            arrays["target"] = self.target
        np.savez_compressed(paths["npz"], **arrays)
        with open(paths["json"], "w", encoding="utf-8") as handle:
            json.dump(self.summary_dict(), handle, indent=2)
        self.plot(paths["png"])
        return paths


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
    delay = loop_for(params.variant).actuation_delay(params)
    return FixedDelay(delay) if delay > 0.0 else ZeroOrderHold()


def _resolve(case, controller_params, damping, initial) -> tuple[ArmCase, ControllerParameters]:
    if isinstance(case, ArmCase):
        arm_case, params = case, ControllerParameters()
    else:
        raise TypeError(f"case must be an ArmCase (look a name up with "
                        f"flexarm_bringup.cases.load_case), got {type(case).__name__}")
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
    case : ArmCase
        The plant case (with default :class:`ControllerParameters` unless
        ``controller_params`` is given: a case file's come with it from
        ``flexarm_bringup.cases.load_case``).
    sample_period : float, optional
        ``dt`` (s) of a sampled run. ``None``: as the parameters say (``unified``, else their
        ``sample_period``).
    unified : bool, optional
        Force the unified (continuous) loop (``True``) or a sampled run (``False``).
    damping, initial : optional overrides of the plant's ``beta`` and initial deflection.
    max_step : float, optional
        Integration step bound (s); default :func:`~flexarm_plant.integrator.accuracy_step` of
        the plant (and never more than ``dt``).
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
        parameters' ``actuation_delay``. The loops that take reported application instants
        (``instant_corrected``, ``instant_predicted``) are told, before each sample ``t_k``,
        of every command the plant applied (or dropped) up to ``t_k``, as the plant's
        ``actuation`` topic would have told them: the instant of ``u_{k-1}`` one sample later.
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
        assert sample_period is not None  # a sampled run has one (the parameters' at least)
        dt = float(sample_period)
        controller = Controller(design, dt)
        controller.reset(arm_case.initial_theta, arm_case.initial_phi, arm_case.initial_deflection)
        plant_step = min(dt, step)
        spec = loop_for(design.params.variant)
        reports = spec.reported_instants
        plant = PlantSimulator(dynamics, z0, plant_step, _plant_actuation(design.params, actuation),
                               rule, keep_records=reports)
        count = max(1, int(round(duration / dt)))
        zs = np.empty((count + 1, z0.size))
        us = np.zeros((count + 1, 2))
        modes = np.zeros(count + 1, dtype=np.int8)
        unheld = spec.plant_applies_coarse_law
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
            if reports:  # what the plant reported up to t_k (ActuationEvent): learnt now
                for record in plant.pop_records():
                    latency = (None if record.outcome == DROPPED or record.time is None
                               else (round(record.time * 1e9) - round(record.sample_time * 1e9))
                               * 1e-9)
                    index = record.tag
                    assert isinstance(index, int)  # the loop's command number (submit)
                    controller.report_actuation(index, latency)
            if k in missed:  # the plant holds the last command
                periods += 1
            else:
                out = controller.update(plant.tip_position(), periods)
                periods = 1
                u, mode = (out.theta_acceleration, out.phi_acceleration), out.mode
                if out.switched:
                    switch = k * dt
                plant.submit(u, plant.t, sequence=k, tag=controller.samples - 1)
            us[k] = u
            modes[k] = 1 if mode == FINE else 0
            if unheld and mode == COARSE:
                running = plant.advance_with_law(dt, pd_law)
            else:
                running = plant.advance(dt)
            if not running:
                assert plant.divergence is not None  # advance stops only on divergence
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
    diverged = reason is not None
    trajectory = Trajectory(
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
        target_angles=(float(arm_case.target.theta), float(arm_case.target.phi)),
        switch_time_s=switch,
        diverged=diverged,
        samples=int(samples),
        wall_time_s=float(wall),
    )
    summary = trajectory.summarize()
    return SimulationResult(
        **vars(trajectory),
        joint_targets=targets,
        converged=summary["converged"],
        divergence_reason=reason,
        settling_time_s=summary["settling_time_s"],
        final_tip_error_m=float(np.linalg.norm(tips[-1] - arm_case.target.cartesian)),
        final_state=summary["final_state"],
        startup_time_s=float(startup),
        duration_s=float(t[-1]),
        max_step_s=float(used_step),
        extra={"phi_f_deg": math.degrees(eq.phi), "slide_m": eq.slide},
    )
