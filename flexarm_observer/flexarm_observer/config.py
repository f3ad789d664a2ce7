"""Controller parameters: one schema (edge units) from which the SI dataclass is made.

The case files (``flexarm_bringup/config/figN.yaml``) and the observer node give the
observer's parameters in the paper's units at the edge (degrees for the switch threshold).
:data:`OBSERVER_SCHEMA` describes each once (unit, range, description); the node declares its
parameters from it (``flexarm_plant.ros_support.declare_schema``), and
:class:`ControllerParameters` is validated by it, whether built from a mapping
(:func:`controller_parameters_from`) or directly. Pure Python, no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any

from flexarm_plant.schema import ParameterError, ParameterSpec, Schema


class LoopVariant(str, Enum):
    """Structures of the sampled loop (the sampling-rate study); see :mod:`~.loops`.

    ``STANDARD``
        eqs (84)-(87): at ``t_k`` the controller sees the tip of ``t_k``, sends ``u_k`` for
        ``[t_k, t_k + dt]``, and advances its estimator exactly with ``u_k``, ``delta_k`` held.
    ``DELAY_U``
        one-sample transport delay on ``u``: the plant receives ``u_{k-1}`` over
        ``[t_k, t_k + dt]`` (``u_{-1} = 0``); the estimator, unaware of it, uses ``u_k``.
    ``DELAY_U_DELTA``
        as ``DELAY_U`` and the estimator is also driven by the previous measurement
        ``delta_{k-1}`` (``delta_{-1} = delta_0``).
    ``COARSE_UNHELD``
        the coarse stage is not sampled: the PD law (68)-(69) acts continuously on the plant and
        the estimator; only the fine stage is held. (Offline only: the plant must evaluate the law.)
    ``RK4_FINE``
        the fine-stage estimator is advanced by one explicit classical RK4 step per ``dt``
        instead of exactly.
    ``RK4_ALL``
        one RK4 step per ``dt`` in both stages (coarse: the nonlinear n-hat model).
    ``DELAY_COMPENSATED``
        for a plant that applies each command ``actuation_delay`` after its measurement (the
        realtime graph): the estimator is driven by the commands as the plant applies them
        (each from its own instant), and ``u_k`` is computed from the estimate predicted to
        ``t_k + actuation_delay``, when it takes effect. With a delay of 0 it is ``STANDARD``.
    ``INSTANT_CORRECTED``
        for a plant that applies each command at an instant of its own (on arrival, jitter) and
        reports it (the ``actuation`` topic): at ``t_k`` the estimator is re-propagated over
        the past intervals with every command from its reported application instant (a
        command not reported yet: from ``t_j`` plus the last reported latency, corrected once
        its report comes), then ``u_k`` comes from the estimate at ``t_k`` as in
        ``STANDARD``. With every latency 0 it is ``STANDARD``.
    ``INSTANT_PREDICTED``
        as ``INSTANT_CORRECTED``, and ``u_k`` comes from the estimate predicted to ``t_k``
        plus the expected latency (the mean of the last reported ones), with the commands
        in flight; for a fixed delay it is ``DELAY_COMPENSATED`` corrected by the reports.
    ``ESTIMATOR_CLOSED``
        the plant gets ``u_k`` held, but the fine-stage estimator integrates eq (83),
        ``(A - B C - L H) alpha-hat + L delta_k``, over the interval: its own ``u = -C alpha-hat``
        acts continuously inside the estimator while only ``delta`` is held. A plausible reading
        of the paper's "unified" equations (82)-(83) combined with its held ``delta`` (87).
    """

    STANDARD = "standard"
    DELAY_U = "delay_u"
    DELAY_U_DELTA = "delay_u_delta"
    COARSE_UNHELD = "coarse_unheld"
    RK4_FINE = "rk4_fine"
    RK4_ALL = "rk4_all"
    ESTIMATOR_CLOSED = "estimator_closed"
    DELAY_COMPENSATED = "delay_compensated"
    INSTANT_CORRECTED = "instant_corrected"
    INSTANT_PREDICTED = "instant_predicted"


#: Largest accepted sample period (s). Beyond it no paper case is near stable (the slowest
#: closed-loop poles are ~0.25 1/s, the controlled modes up to 3400 rad/s).
MAX_SAMPLE_PERIOD = 0.1


def _positive(value: float) -> str | None:
    return None if value > 0 else f"must be positive, got {value!r}"


def _two_gains(value: list) -> str | None:
    if len(value) != 2 or not all(
        isinstance(g, int | float) and not isinstance(g, bool) and math.isfinite(g) and g > 0
        for g in value
    ):
        return f"must be [c, d], two positive finite numbers, got {value!r}"
    return None


def _gains_si(value: list) -> tuple[float, float]:
    return (float(value[0]), float(value[1]))


#: The observer's parameters as the case files and the node name them (edge units).
OBSERVER_SCHEMA = Schema([
    ParameterSpec("observer_elements", 4, "beam elements n-hat of the observer model",
                  bounds=(1, 64), read_only=True),
    ParameterSpec("coarse_gains", [40.0, 40.0],
                  "coarse PD gains [c (1/s^2), d (1/s)], eqs (68)-(69), both channels",
                  read_only=True, check=_two_gains, to_si=_gains_si),
    ParameterSpec("control_shift", 25.0, "lambda_0, eq (73)", unit="1/s", bounds=(0.0, 1e4),
                  read_only=True, check=_positive),
    ParameterSpec("observer_shift", 26.25, "gamma_0, eq (74)", unit="1/s", bounds=(0.0, 1e4),
                  read_only=True, check=_positive),
    ParameterSpec("control_decay", 4.0, "xi, eq (75)", bounds=(0.0, 1e3), read_only=True),
    ParameterSpec("observer_decay", 4.0, "zeta, eq (76)", bounds=(0.0, 1e3), read_only=True),
    ParameterSpec("switch_threshold_deg", 5.0,
                  "theta^e = phi^e: switch to fine control, eq (70)", unit="deg",
                  bounds=(0.0, 180.0), read_only=True, check=_positive, to_si=math.radians),
    ParameterSpec("estimator_nonlinear_coarse", True,
                  "keep N-hat in eq (67) during coarse control (nonlinear n-hat model)",
                  read_only=True),
    ParameterSpec("sample_period", 0.001,
                  "controller sample period dt; changes take effect at the next sample",
                  unit="s", bounds=(0.0, MAX_SAMPLE_PERIOD), check=_positive),
    ParameterSpec("unified", False,
                  "offline only (plant and observer as one continuous system); the node "
                  "always samples", read_only=True),
    ParameterSpec("loop_variant", LoopVariant.STANDARD.value,
                  "structure of the sampled loop (flexarm_observer.loops); "
                  "'coarse_unheld' is offline only",
                  choices=tuple(v.value for v in LoopVariant), read_only=True,
                  to_si=LoopVariant),
    ParameterSpec("fine_control", True,
                  "false: coarse control only, never switch to fine control", read_only=True),
    ParameterSpec("actuation_delay", 0.004,
                  "delay_compensated: the plant applies a command this long after its "
                  "measurement; the plant's actuation_delay", unit="s", bounds=(0.0, 1.0),
                  read_only=True),
])

#: dataclass field -> (schema name, SI value -> edge value)
_FIELDS: dict[str, tuple[str, Any]] = {
    "observer_elements": ("observer_elements", None),
    "coarse_gains": ("coarse_gains", list),
    "control_shift": ("control_shift", None),
    "observer_shift": ("observer_shift", None),
    "control_decay": ("control_decay", None),
    "observer_decay": ("observer_decay", None),
    "switch_threshold": ("switch_threshold_deg", math.degrees),
    "estimator_nonlinear_coarse": ("estimator_nonlinear_coarse", None),
    "sample_period": ("sample_period", None),
    "unified": ("unified", None),
    "variant": ("loop_variant", lambda v: v.value if isinstance(v, LoopVariant) else v),
    "fine_control": ("fine_control", None),
    "actuation_delay": ("actuation_delay", None),
}


def sample_period_spec() -> ParameterSpec:
    """The one description (and check) of the sample period (s)."""
    return OBSERVER_SCHEMA["sample_period"]


@dataclass(frozen=True)
class ControllerParameters:
    """Observer/controller parameters, SI units, validated by :data:`OBSERVER_SCHEMA`.

    Attributes
    ----------
    observer_elements : int
        ``n-hat``, elements of the observer's beam model.
    coarse_gains : (float, float)
        ``(c, d)`` of eqs (68)-(69), 1/s^2 and 1/s, applied to both channels.
    control_shift, observer_shift : float
        ``lambda_0``, ``gamma_0`` (1/s), eqs (73)-(76).
    control_decay, observer_decay : float
        ``xi``, ``zeta`` of eqs (75)-(76).
    switch_threshold : float
        ``theta^e = phi^e`` (rad), eq (70).
    estimator_nonlinear_coarse : bool
        Keep ``N-hat`` in eq (67) during coarse control (the nonlinear n-hat model).
    sample_period : float
        ``dt`` (s) of the sampled loop.
    unified : bool
        Plant and observer as one continuous system (``dt -> 0``), offline only.
    variant : LoopVariant
        Structure of the sampled loop; :attr:`LoopVariant.STANDARD` is the paper's.
    fine_control : bool
        ``False``: coarse control only, never switch (the paper's remark that coarse control
        with damping converges, slowly).
    actuation_delay : float
        ``DELAY_COMPENSATED``: how long after its measurement the plant applies a command (s).
    """

    observer_elements: int = 4
    coarse_gains: tuple[float, float] = (40.0, 40.0)
    control_shift: float = 25.0
    observer_shift: float = 26.25
    control_decay: float = 4.0
    observer_decay: float = 4.0
    switch_threshold: float = math.radians(5.0)
    estimator_nonlinear_coarse: bool = True
    sample_period: float = 0.001
    unified: bool = False
    variant: LoopVariant = LoopVariant.STANDARD
    fine_control: bool = True
    actuation_delay: float = 0.004

    def __post_init__(self) -> None:
        for name, (key, to_edge) in _FIELDS.items():
            value = getattr(self, name)
            if name == "coarse_gains" and not isinstance(value, list | tuple):
                raise ParameterError(f"{key}: must be [c, d], two positive finite numbers, "
                                     f"got {value!r}")
            spec = OBSERVER_SCHEMA[key]
            edge = value if to_edge is None else to_edge(value)
            spec.validate(edge)
            if name == "switch_threshold":
                value = float(value)  # SI already: no round trip through degrees
            elif name == "variant":
                value = LoopVariant(value)
            else:
                value = spec.si(edge)
            object.__setattr__(self, name, value)


def controller_parameters_from(params: Mapping[str, Any]) -> ControllerParameters:
    """:class:`ControllerParameters` from an observer section (edge units).

    E.g. ``controller_parameters_from(node_parameters(case, "observer"))``. Keys are the names
    of :data:`OBSERVER_SCHEMA`; a missing key takes its default, keys of other sections (the
    arm's, the node's) are ignored. Raises :class:`~flexarm_plant.schema.ParameterError` (a
    ``ValueError``) naming the offending key.
    """
    values = OBSERVER_SCHEMA.parse({k: v for k, v in params.items() if k in OBSERVER_SCHEMA})
    return ControllerParameters(**{name: values[key] for name, (key, _) in _FIELDS.items()})
