"""The linearised loop as python-control ``StateSpace`` objects (continuous and sampled).

Per channel ``k`` (0: theta, 1: phi; the channels do not couple linearly), about the target:

``plant_system``
    The ``n``-element plant (12 elements in the paper's cases) with its damping:
    ``alpha' = A_k alpha + B_k u``, ``delta_k = H_k alpha`` (eqs 40-52, 59-60). Input ``u``
    (rad/s^2), output ``delta_k`` (m); states as :class:`~.linear_model.LinearModel`.
``observer_system``
    The ``n-hat``-element estimator of the fine stage (4 elements): ``alpha-hat' = (A-hat_k -
    L_k H-hat_k) alpha-hat + B-hat_k u + L_k delta`` (eqs 82-83). Inputs ``[u, delta]``,
    output the estimate ``alpha-hat`` (identity output).
``controller_system``
    Observer plus the control law ``u = -C_k alpha-hat`` (eq 66): input ``delta``, output ``u``.
``closed_loop``
    Plant and controller in positive feedback (``u`` is already ``-C alpha-hat``).

Sampled (``dt`` given): plant and estimator through ``control.c2d(..., dt, "zoh")``, the held
``u`` and ``delta`` of eq (85); the discrete controller reads ``u_k = -C alpha-hat_k`` before
the estimate is advanced, so its feed-through is zero and the loop matrix equals
:func:`~.stability.loop_matrix`'s ``[[Phi_p, -Gamma_p C], [Gamma_delta H, Phi - Gamma_u C]]``.
The ``delay_u`` / ``delay_u_delta`` variants put a one-sample delay (``z^-1``) on ``u`` / on
``u`` and ``delta``. :func:`cross_check` compares the spectral radius of these systems with the
project's exact discretisation (:func:`~.stability.spectral_radius`) over a ``dt`` grid.

The gains themselves stay with the extended-precision Bass-Gura design (:mod:`.poles`):
:func:`placement_comparison` runs ``control.acker`` and ``control.place`` on the same channels
and poles and reports what they reach (docs/python_control.md).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from typing import Any

import numpy as np

from .config import LoopVariant
from .controller import ControllerDesign
from .linear_model import LinearModel, linear_model
from .loops import LOOPS, LoopSpec, loop_for
from .stability import spectral_radius


def _built_here(spec: LoopSpec) -> bool:
    """A loop these python-control blocks express: the exact ZOH estimator step, held over the
    interval, with a whole number of samples of delay on u (and delta)."""
    return (spec.fine_method == "exact" and spec.coarse_method == "exact"
            and not spec.predictive)


#: Loop variants that :func:`closed_loop` builds from python-control blocks.
SUPPORTED_VARIANTS = tuple(v for v, spec in LOOPS.items() if _built_here(spec))


def _control():
    import control

    return control


def design_for(arm_case, params=None) -> ControllerDesign:
    """The controller design of an :class:`~flexarm_plant.case.ArmCase` and its parameters
    (default ones when None), as the CLI builds it; a design is returned as it is. A case by
    name: ``flexarm_bringup.cases.load_case(name)`` gives both arguments."""
    if isinstance(arm_case, ControllerDesign):
        return arm_case
    if isinstance(arm_case, str):
        raise TypeError(f"design_for takes an ArmCase, not the name {arm_case!r}: "
                        "flexarm_bringup.cases.load_case(name) looks it up")
    if params is None:
        from .config import ControllerParameters

        params = ControllerParameters()
    return ControllerDesign.from_case(arm_case, params)


def plant_model(design: ControllerDesign, damping: float | None = None) -> LinearModel:
    """The plant's ``n``-element linear model at the target, its damping included."""
    from flexarm_plant.model import ArmModel

    arm = design.arm_case.arm
    if damping is not None:
        arm = replace(arm, damping_ratio=float(damping))
    return linear_model(ArmModel(arm), design.equilibrium, include_damping=True)


def _channel(model: LinearModel, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return ((model.A1, model.A2)[k], (model.B1, model.B2)[k], (model.H1, model.H2)[k])


def plant_system(design: ControllerDesign, channel: int, dt: float | None = None,
                 damping: float | None = None, model: LinearModel | None = None):
    """The plant's channel ``u -> delta_k`` (continuous, or ZOH-sampled at ``dt`` s)."""
    control = _control()
    a, b, h = _channel(model or plant_model(design, damping), channel)
    system = control.ss(a, b.reshape(-1, 1), h.reshape(1, -1), 0.0,
                        inputs=["u"], outputs=["delta"])
    return system if dt is None else control.c2d(system, float(dt), "zoh")


def observer_system(design: ControllerDesign, channel: int, dt: float | None = None):
    """The fine estimator ``[u, delta] -> alpha-hat`` (eq 83; sampled: eq 85 with both held)."""
    control = _control()
    size = design.linear.size
    system = control.ss(design.fine_matrix[channel], design.fine_inputs[channel],
                        np.eye(size), np.zeros((size, 2)), inputs=["u", "delta"])
    return system if dt is None else control.c2d(system, float(dt), "zoh")


def controller_system(design: ControllerDesign, channel: int, dt: float | None = None):
    """Estimator and control law, ``delta -> u = -C alpha-hat`` (eqs 66, 83/85)."""
    control = _control()
    c = design.control_gain[channel].reshape(1, -1)
    estimator = observer_system(design, channel, dt)
    a, b = np.asarray(estimator.A), np.asarray(estimator.B)
    gu, gd = b[:, :1], b[:, 1:]
    # u feeds back into the estimator: A - Gamma_u C (continuous: A-hat - L H-hat - B-hat C)
    kwargs = {} if dt is None else {"dt": float(dt)}
    return control.ss(a - gu @ c, gd, -c, 0.0, inputs=["delta"], outputs=["u"], **kwargs)


def _unit_delay(dt: float):
    control = _control()
    return control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], dt=float(dt))


def closed_loop(design: ControllerDesign, channel: int, dt: float | None = None,
                variant: LoopVariant | str = LoopVariant.STANDARD,
                damping: float | None = None, model: LinearModel | None = None):
    """The linearised loop of one channel (continuous, or sampled at ``dt``) as a StateSpace.

    ``variant``: ``standard``; sampled also ``delay_u`` (the command computed at ``t_k`` acts
    from ``t_{k+1}``) and ``delay_u_delta`` (the measurement is one sample old as well).
    """
    control = _control()
    spec = loop_for(variant)
    delayed = spec.command_delay > 0 or spec.delayed_delta
    if not _built_here(spec) or (dt is None and delayed):
        raise ValueError(f"closed_loop builds {', '.join(v.value for v in SUPPORTED_VARIANTS)} "
                         f"(sampled), standard (continuous); got {spec.variant.value}")
    plant = plant_system(design, channel, dt, damping, model)
    controller = controller_system(design, channel, dt)
    if dt is not None:
        for _ in range(spec.command_delay):
            plant = control.series(_unit_delay(dt), plant)  # u through z^-1, then the plant
        if spec.delayed_delta:
            controller = control.series(_unit_delay(dt), controller)  # delta through z^-1
    return control.feedback(plant, controller, sign=+1)


def poles(system) -> np.ndarray:
    """Poles of a StateSpace (eigenvalues of its A)."""
    return np.linalg.eigvals(np.asarray(system.A))


def loop_spectral_radius(design: ControllerDesign, dt: float,
                         variant: LoopVariant | str = LoopVariant.STANDARD,
                         damping: float | None = None,
                         model: LinearModel | None = None) -> tuple[float, float, float]:
    """``(rho, rho_1, rho_2)`` of the sampled loop built with python-control."""
    model = model or plant_model(design, damping)
    radii = [float(np.max(np.abs(poles(closed_loop(design, k, dt, variant, model=model)))))
             for k in (0, 1)]
    return max(radii), radii[0], radii[1]


def cross_check(design: ControllerDesign, dts: Iterable[float],
                variant: LoopVariant | str = LoopVariant.STANDARD,
                damping: float | None = None) -> dict[str, Any]:
    """Spectral radius through ``control.c2d`` against the exact discretisation, over ``dts``.

    Returns ``{"max_difference", "at_dt_s", "points", "variant"}`` (``max_difference`` the
    largest ``|rho_control - rho_exact|`` over the grid and both channels), or
    ``max_difference`` None with a ``reason`` for a variant python-control is not used for.
    """
    variant = LoopVariant(variant)
    if variant not in SUPPORTED_VARIANTS:
        return {"max_difference": None, "variant": variant.value,
                "reason": "no python-control model of this variant (only "
                          + ", ".join(v.value for v in SUPPORTED_VARIANTS) + ")"}
    model = plant_model(design, damping)
    worst, where, count = 0.0, None, 0
    for dt in dts:
        ours = spectral_radius(model, design, float(dt), variant)
        theirs = loop_spectral_radius(design, float(dt), variant, model=model)
        diff = max(abs(a - b) for a, b in zip(ours[1:], theirs[1:]))
        count += 1
        if diff >= worst:
            worst, where = diff, float(dt)
    return {"max_difference": worst, "at_dt_s": where, "points": count,
            "variant": variant.value}


def damping_table(system) -> list[dict[str, float]]:
    """Natural frequency (rad/s) and damping ratio of each pole (``control.damp``; sampled
    systems through ``ln(z) / dt``)."""
    control = _control()
    wn, zeta, p = control.damp(system, doprint=False)
    return [{"pole_real": float(np.real(q)), "pole_imag": float(np.imag(q)),
             "natural_frequency_rad_s": float(w), "damping_ratio": float(z)}
            for w, z, q in zip(wn, zeta, p)]


def placement_comparison(design: ControllerDesign) -> dict[str, Any]:
    """``control.acker`` and ``control.place`` on each channel's pole-placement problem.

    For each of ``control_1, control_2`` (``A-hat_k, B-hat_k``, the control poles) and
    ``observer_1, observer_2`` (the dual ``A-hat_k^T, H-hat_k^T``, the observer poles): the
    condition number of the controllability matrix, and for acker / place (also place with
    the double pole split by +-0.1 %) either the error message or the largest relative pole
    error of the float64 gain against the poles it was given, measured like
    :mod:`.poles` measures its own (extended-precision eigenvalues, matched poles); the
    Bass-Gura result is listed beside them.
    """
    control = _control()
    from .poles import eigenvalues_extended, match_poles

    lin = design.linear
    gains = design.gains
    out: dict[str, Any] = {}
    problems = {
        "control_1": (lin.A1, lin.B1, gains.control_poles, False),
        "control_2": (lin.A2, lin.B2, gains.control_poles, False),
        "observer_1": (lin.A1, lin.H1, gains.observer_poles, True),
        "observer_2": (lin.A2, lin.H2, gains.observer_poles, True),
    }
    for name, (a, v, requested, dual) in problems.items():
        a_ = a.T if dual else a
        b_ = np.asarray(v, dtype=float).reshape(-1, 1)
        ctrb = control.ctrb(a_, b_)
        entry: dict[str, Any] = {"ctrb_condition_float64": float(np.linalg.cond(ctrb)),
                                 "bass_gura_condition": float(gains.conditions[name]),
                                 "bass_gura_residual": float(gains.residuals[name])}
        # place() refuses the double pole at -lambda_0 with one input: also try it split by
        # +-0.1 % (the design's poles otherwise), against those split poles
        split = np.array(requested, dtype=complex)
        doubles = [i for i in range(len(split)) if np.sum(np.isclose(split, split[i])) > 1]
        for sign, i in zip((1.0 + 1e-3, 1.0 - 1e-3), doubles[:2]):
            split[i] = split[i] * sign
        attempts = {"acker": ("acker", requested), "place": ("place", requested),
                    "place_split_double_pole": ("place", split)}
        for method, (function, target) in attempts.items():
            try:
                k = np.asarray(getattr(control, function)(a_, b_, target), dtype=float)
                k = k.reshape(1, -1)
            except Exception as error:  # noqa: BLE001 - the failure is the finding
                entry[method] = {"error": f"{type(error).__name__}: {error}"}
                continue
            closed = a_ - b_ @ k
            if not np.all(np.isfinite(closed)):
                entry[method] = {"error": "non-finite gain"}
                continue
            _, rel = match_poles(eigenvalues_extended(closed), target)
            entry[method] = {"max_relative_pole_error": float(rel.max()),
                             "gain_norm": float(np.linalg.norm(k))}
        out[name] = entry
    return out


__all__ = [
    "SUPPORTED_VARIANTS",
    "closed_loop",
    "controller_system",
    "cross_check",
    "damping_table",
    "design_for",
    "loop_spectral_radius",
    "observer_system",
    "placement_comparison",
    "plant_model",
    "plant_system",
    "poles",
]
