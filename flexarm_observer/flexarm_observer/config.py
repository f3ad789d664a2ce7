"""Controller parameters (SI inside) from the ``observer`` section of a case file.

The case files (``flexarm_bringup/config/figN.yaml``) give the observer's parameters in the
paper's units at the edge (degrees for the switch threshold); :func:`controller_parameters_from`
is the one place that converts them. Pure Python, no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any


class LoopVariant(str, Enum):
    """Structures of the sampled loop (the sampling-rate study, issue 3).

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


@dataclass(frozen=True)
class ControllerParameters:
    """Observer/controller parameters, SI units.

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
    actuation_delay : float
        ``DELAY_COMPENSATED``: how long after its measurement the plant applies a command (s).
        Optional key ``actuation_delay``.
    fine_control : bool
        ``False``: coarse control only, never switch (the paper's remark that coarse control
        with damping converges, slowly). Optional key ``fine_control``.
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
        n = self.observer_elements
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"observer_elements must be a positive integer, got {n!r}")
        gains = tuple(self.coarse_gains)
        if len(gains) != 2 or not all(_is_number(g) and g > 0 and math.isfinite(g) for g in gains):
            raise ValueError(
                f"coarse_gains must be two positive finite numbers, got {self.coarse_gains!r}"
            )
        object.__setattr__(self, "coarse_gains", (float(gains[0]), float(gains[1])))
        for name in ("control_shift", "observer_shift", "switch_threshold", "sample_period"):
            value = getattr(self, name)
            if not (_is_number(value) and value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("control_decay", "observer_decay", "actuation_delay"):
            value = getattr(self, name)
            if not (_is_number(value) and value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("estimator_nonlinear_coarse", "unified", "fine_control"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a boolean, got {getattr(self, name)!r}")
        try:
            object.__setattr__(self, "variant", LoopVariant(self.variant))
        except ValueError:
            known = ", ".join(v.value for v in LoopVariant)
            raise ValueError(f"variant must be one of {known}, got {self.variant!r}") from None


def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float)


#: Keys read from the observer section (paper units at the edge), in the case files' order.
OBSERVER_KEYS = (
    "observer_elements",
    "coarse_gains",
    "control_shift",
    "observer_shift",
    "control_decay",
    "observer_decay",
    "switch_threshold_deg",
    "estimator_nonlinear_coarse",
    "sample_period",
    "unified",
)


def controller_parameters_from(params: Mapping[str, Any]) -> ControllerParameters:
    """:class:`ControllerParameters` from an observer section.

    E.g. ``controller_parameters_from(node_parameters(case, "observer"))``.

    Keys as in the case files (:data:`OBSERVER_KEYS`, plus the optional ``loop_variant``,
    ``fine_control`` and ``actuation_delay``); a
    missing key takes the :class:`ControllerParameters` default, keys of other sections (the
    arm's) are ignored. Raises ``ValueError`` naming the offending key.
    """
    defaults = ControllerParameters()
    values: dict[str, Any] = {}

    def get(key: str, default: Any) -> Any:
        return params[key] if key in params else default

    def number(key: str, default: float, positive: bool = True) -> float:
        value = get(key, default)
        if not _is_number(value) or not math.isfinite(float(value)):
            raise ValueError(f"observer parameter {key!r} must be a finite number, got {value!r}")
        value = float(value)
        if (positive and value <= 0) or value < 0:
            raise ValueError(f"observer parameter {key!r} must be positive, got {value!r}")
        return value

    def flag(key: str, default: bool) -> bool:
        value = get(key, default)
        if not isinstance(value, bool):
            raise ValueError(f"observer parameter {key!r} must be true or false, got {value!r}")
        return value

    elements = get("observer_elements", defaults.observer_elements)
    if isinstance(elements, bool) or not isinstance(elements, int) or elements < 1:
        raise ValueError(
            f"observer parameter 'observer_elements' must be a positive integer, got {elements!r}"
        )
    values["observer_elements"] = elements
    gains = get("coarse_gains", defaults.coarse_gains)
    try:
        gains = tuple(gains)
    except TypeError:
        gains = (gains,)
    if len(gains) != 2 or not all(_is_number(g) and math.isfinite(g) and g > 0 for g in gains):
        raise ValueError(
            "observer parameter 'coarse_gains' must be [c, d], two positive numbers, "
            f"got {params.get('coarse_gains')!r}"
        )
    values["coarse_gains"] = (float(gains[0]), float(gains[1]))
    values["control_shift"] = number("control_shift", defaults.control_shift)
    values["observer_shift"] = number("observer_shift", defaults.observer_shift)
    values["control_decay"] = number("control_decay", defaults.control_decay, positive=False)
    values["observer_decay"] = number("observer_decay", defaults.observer_decay, positive=False)
    values["switch_threshold"] = math.radians(
        number("switch_threshold_deg", math.degrees(defaults.switch_threshold))
    )
    values["estimator_nonlinear_coarse"] = flag(
        "estimator_nonlinear_coarse", defaults.estimator_nonlinear_coarse
    )
    values["sample_period"] = number("sample_period", defaults.sample_period)
    values["unified"] = flag("unified", defaults.unified)
    values["fine_control"] = flag("fine_control", defaults.fine_control)
    values["actuation_delay"] = number("actuation_delay", defaults.actuation_delay,
                                       positive=False)
    variant = get("loop_variant", defaults.variant.value)
    try:
        values["variant"] = LoopVariant(variant)
    except ValueError:
        known = ", ".join(v.value for v in LoopVariant)
        raise ValueError(
            f"observer parameter 'loop_variant' must be one of {known}, got {variant!r}"
        ) from None
    return ControllerParameters(**values)
