"""Stability of the sampled loop: the linearised analysis and the nonlinear bisection.

Linearised sampled loop (fine stage, about the target): per channel ``k`` (the channels do not
couple linearly, docs/model.md §8) the plant is the ``n``-element linear model ``A_k, B_k``
*with* its damping, discretised with a zero-order hold over ``dt``; the measurement is
``delta_k = H_k alpha_k``; the estimator is the ``n-hat`` design with the exact discretisation
``alpha-hat <- Phi alpha-hat + Gamma_u u + Gamma_delta delta`` and ``u_k = -C_k alpha-hat_k``:

    x_{k+1} = [[Phi_p, -Gamma_p C], [Gamma_delta H, Phi - Gamma_u C]] x_k,  x = [alpha; alpha-hat]

Loop variants (:class:`~.config.LoopVariant`; each builds its own matrix,
:meth:`~.loops.LoopSpec.loop_matrix`) add states: ``DELAY_U`` the held previous ``u``,
``DELAY_U_DELTA`` also the previous ``delta``; ``RK4_FINE`` / ``RK4_ALL`` replace ``Phi, Gamma``
by one RK4 step. (``COARSE_UNHELD`` changes nothing near the target: same matrix as standard.)

The spectral radius ``rho(dt)`` is not monotone in ``dt``: lightly damped plant modes alias
into and out of instability windows (``omega dt`` near multiples of ``pi``). So the scan is fine
and *every* crossing is reported. Undamped (``beta = 0``), the continuous loop is itself only
marginal (max Re about +1e-5 .. +0.02 1/s from the unmodelled plant modes, docs/model.md
§11), so ``rho`` is barely above 1 for all small ``dt``. The criterion therefore uses the
equivalent continuous growth rate ``sigma = ln(rho) / dt`` (1/s): the loop counts as unstable
where ``sigma`` exceeds :data:`GROWTH_THRESHOLD` (0.05 1/s: a factor ``e^1.5`` over 30 s, the
run length). The *critical* ``dt`` is the first (smallest) crossing, found by bisection after
the scan; all crossings are listed.

The nonlinear critical ``dt`` (:func:`find_critical_sample_period`) scans and bisects the full
closed-loop simulation on its ``converged`` flag (0.1 degree settling band), with the same
first-crossing logic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import brentq

from .config import ControllerParameters, LoopVariant
from .controller import ControllerDesign
from .discretise import exact_step
from .linear_model import LinearModel, linear_model
from .loops import loop_for

#: Equivalent continuous growth rate (1/s) above which the linear sampled loop counts as unstable.
GROWTH_THRESHOLD = 0.05


def plant_linear_model(design: ControllerDesign, damping: float | None = None) -> LinearModel:
    """The plant's (``n``-element) linear model at the target, damping included."""
    arm = design.arm_case.arm
    if damping is not None:
        arm = replace(arm, damping_ratio=float(damping))
    from flexarm_plant.model import ArmModel

    return linear_model(ArmModel(arm), design.equilibrium, include_damping=True)


def zero_order_hold(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` of ``x' = A x + b u`` with ``u`` held over ``dt``."""
    phi, gamma = exact_step(a, np.asarray(b, dtype=float).reshape(-1, 1), dt)
    return phi, gamma[:, 0]


def loop_matrix(
    plant: LinearModel,
    design: ControllerDesign,
    channel: int,
    dt: float,
    variant: LoopVariant | str = LoopVariant.STANDARD,
) -> np.ndarray:
    """The one-sample transition matrix of the linearised sampled loop for ``channel`` (0 or 1)
    at ``dt`` (s): the variant's own (:meth:`~.loops.LoopSpec.loop_matrix`)."""
    return loop_for(variant).loop_matrix(plant, design, channel, dt)


def continuous_loop_matrix(
    plant: LinearModel, design: ControllerDesign, channel: int
) -> np.ndarray:
    """The continuous (unified) linear closed loop of eqs (82)-(83) for one channel."""
    a = (plant.A1, plant.A2)[channel]
    b = (plant.B1, plant.B2)[channel]
    h = (plant.H1, plant.H2)[channel]
    c = design.control_gain[channel]
    lin = design.linear
    ah = (lin.A1, lin.A2)[channel]
    bh = (lin.B1, lin.B2)[channel]
    hh = (lin.H1, lin.H2)[channel]
    lg = design.observer_gain[channel]
    npl, ne = len(b), len(c)
    out = np.zeros((npl + ne, npl + ne))
    out[:npl, :npl] = a
    out[:npl, npl:] = -np.outer(b, c)
    out[npl:, :npl] = np.outer(lg, h)
    out[npl:, npl:] = ah - np.outer(bh, c) - np.outer(lg, hh)
    return out


def spectral_radius(
    plant: LinearModel,
    design: ControllerDesign,
    dt: float,
    variant: LoopVariant | str = LoopVariant.STANDARD,
) -> tuple[float, float, float]:
    """``(rho, rho_channel_1, rho_channel_2)`` of the linearised sampled loop at ``dt``."""
    radii = [
        float(np.max(np.abs(np.linalg.eigvals(loop_matrix(plant, design, k, dt, variant)))))
        for k in (0, 1)
    ]
    return max(radii), radii[0], radii[1]


def growth_rate(rho: float, dt: float) -> float:
    """Equivalent continuous growth rate ``ln(rho) / dt`` (1/s)."""
    return math.log(rho) / dt if rho > 0 else -math.inf


@dataclass
class LinearStability:
    """Result of a spectral-radius scan."""

    case: str
    variant: str
    damping: float
    dts: np.ndarray
    radii: np.ndarray  # max over channels
    radii_channels: np.ndarray  # (len(dts), 2)
    growth: np.ndarray  # ln(rho) / dt
    continuous_max_real: float  # max Re of the continuous loop (dt -> 0 limit)
    threshold: float
    crossings: list[dict[str, Any]] = field(
        default_factory=list
    )  # every sigma = threshold crossing
    unit_crossings: list[float] = field(default_factory=list)  # every rho = 1 crossing (bracketed)
    critical_sample_period: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "case": self.case,
            "variant": self.variant,
            "damping_ratio": self.damping,
            "critical_sample_period_s": self.critical_sample_period,
            "criterion": f"ln(rho)/dt > {self.threshold:g} 1/s (first crossing, bisected)",
            "continuous_max_real_1_s": self.continuous_max_real,
            "crossings": self.crossings,
            "unit_radius_crossings_s": self.unit_crossings,
            "note": (
                "the spectral radius is not monotone in dt (aliasing windows): the scan is "
                "fine and every crossing is listed; critical = the first"
            ),
            "scan": [[float(d), float(r)] for d, r in zip(self.dts, self.radii)],
        }

    def plot(self, path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), dpi=120, sharex=True)
        ms = self.dts * 1e3
        ax1.plot(ms, self.radii_channels[:, 0], "k-", lw=0.8, label=r"channel 1 ($\theta$)")
        ax1.plot(ms, self.radii_channels[:, 1], "b-", lw=0.8, label=r"channel 2 ($\phi$)")
        ax1.axhline(1.0, color="r", lw=0.6, ls=":")
        ax1.set_ylabel("spectral radius")
        ax1.legend(fontsize=8)
        ax1.grid(True, lw=0.3)
        ax2.plot(ms, self.growth, "k-", lw=0.8)
        ax2.axhline(
            self.threshold, color="r", lw=0.6, ls=":", label=f"threshold {self.threshold:g} 1/s"
        )
        if self.critical_sample_period is not None:
            for ax in (ax1, ax2):
                ax.axvline(self.critical_sample_period * 1e3, color="g", lw=0.6, ls="--")
        ax2.set_yscale("symlog", linthresh=0.01)
        ax2.set_ylabel(r"$\ln\rho/\Delta t$ (1/s)")
        ax2.set_xlabel(r"$\Delta t$ (ms)")
        ax2.legend(fontsize=8)
        ax2.grid(True, lw=0.3)
        fig.suptitle(
            f"{self.case}: linearised sampled loop ({self.variant}, beta = {self.damping:g})"
        )
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


def scan_linear(
    design: ControllerDesign,
    dts,
    variant: LoopVariant | str = LoopVariant.STANDARD,
    damping: float | None = None,
    threshold: float = GROWTH_THRESHOLD,
    bisect: bool = True,
    tolerance: float = 1e-6,
) -> LinearStability:
    """Scan the spectral radius over ``dts`` (ascending), then bisect each crossing."""
    variant = LoopVariant(variant)
    plant = plant_linear_model(design, damping)
    dts = np.asarray(sorted(float(d) for d in dts))
    radii = np.array([spectral_radius(plant, design, d, variant) for d in dts])
    growth = np.array([growth_rate(r, d) for r, d in zip(radii[:, 0], dts)])
    cont = max(
        float(np.max(np.linalg.eigvals(continuous_loop_matrix(plant, design, k)).real))
        for k in (0, 1)
    )

    def excess(d: float) -> float:
        return growth_rate(spectral_radius(plant, design, d, variant)[0], d) - threshold

    crossings: list[dict[str, Any]] = []
    over = growth > threshold
    for i in range(1, len(dts)):
        if over[i] != over[i - 1]:
            lo, hi = dts[i - 1], dts[i]
            where = float(brentq(excess, lo, hi, xtol=tolerance)) if bisect else float(hi)
            crossings.append({"dt_s": where, "direction": "unstable" if over[i] else "stable"})
    unit = [float(dts[i]) for i in range(1, len(dts)) if (radii[i, 0] > 1) != (radii[i - 1, 0] > 1)]
    critical = None
    if over[0]:
        critical = float(dts[0])
    else:
        first = next((c for c in crossings if c["direction"] == "unstable"), None)
        critical = first["dt_s"] if first else None
    beta = design.arm_case.arm.damping_ratio if damping is None else float(damping)
    return LinearStability(
        case=design.arm_case.name,
        variant=variant.value,
        damping=float(beta),
        dts=dts,
        radii=radii[:, 0],
        radii_channels=radii[:, 1:],
        growth=growth,
        continuous_max_real=cont,
        threshold=threshold,
        crossings=crossings,
        unit_crossings=unit,
        critical_sample_period=critical,
    )


def stability_report(
    case,
    dt_range: tuple[float, float, float] = (2e-4, 0.05, 2e-4),
    variant: LoopVariant | str = LoopVariant.STANDARD,
    damping: float | None = None,
    controller_params: ControllerParameters | None = None,
    design: ControllerDesign | None = None,
) -> LinearStability:
    """``flexarm stability``: scan ``dt`` over ``[A, B]`` by ``STEP`` (s); case name or ArmCase."""
    if design is None:
        from .simulation import _resolve

        arm_case, params = _resolve(case, controller_params, None, None)
        design = ControllerDesign.from_case(arm_case, params)
    a, b, step = (float(x) for x in dt_range)
    if not (0 < a <= b and step > 0):
        raise ValueError(f"invalid dt range {dt_range!r}: need 0 < A <= B and STEP > 0")
    count = int(math.floor((b - a) / step + 1e-9)) + 1
    dts = a + step * np.arange(count)
    return scan_linear(design, dts, variant, damping)


# -- nonlinear ---------------------------------------------------------------------------------
@dataclass
class NonlinearCritical:
    case: str
    variant: str
    critical_sample_period: float | None  # first failing dt (bisected); None if none failed
    last_converged: float | None
    first_failed: float | None
    scan: list[dict[str, Any]]
    runs: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "case": self.case,
            "variant": self.variant,
            "critical_sample_period_s": self.critical_sample_period,
            "last_converged_s": self.last_converged,
            "first_failed_s": self.first_failed,
            "runs": self.runs,
            "scan": self.scan,
        }


def find_critical_sample_period(
    case,
    controller_params: ControllerParameters | None = None,
    grid=(1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 6e-3, 8e-3, 10e-3, 12e-3, 15e-3, 20e-3, 30e-3, 50e-3),
    tolerance: float = 1e-4,
    duration: float = 30.0,
    damping: float | None = None,
    initial: str | None = None,
    variant: LoopVariant | str | None = None,
    criterion: str = "converged",
) -> NonlinearCritical:
    """Critical ``dt`` of the nonlinear closed loop (:func:`.boundary.find_boundary`).

    ``criterion``: ``'converged'`` (settles in the 0.1 degree band within ``duration``) or
    ``'not_diverged'``. The grid is run together with the worst point of every unstable window
    of the linear loop inside its range, and the first failure is bisected to ``tolerance`` s;
    the whole scan is returned (it may not be monotone).
    """
    from .boundary import find_boundary

    found = find_boundary(case, duration=duration,
                          grid=grid, tolerance=tolerance, variant=variant, initial=initial,
                          damping=damping, criterion=criterion,
                          controller_params=controller_params)
    lo, _ = found.bracket_s
    # the record is deterministic: the runs' wall times stay out of it
    points = [{k: v for k, v in point.items() if k != "wall_time_s"} for point in found.points]
    return NonlinearCritical(found.case, found.variant, found.critical_sample_period_s, lo,
                             found.first_failed_s, points, found.runs)


__all__ = [
    "GROWTH_THRESHOLD",
    "LinearStability",
    "NonlinearCritical",
    "continuous_loop_matrix",
    "find_critical_sample_period",
    "growth_rate",
    "loop_matrix",
    "plant_linear_model",
    "scan_linear",
    "spectral_radius",
    "stability_report",
    "zero_order_hold",
]
