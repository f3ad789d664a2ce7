"""The stability boundary in the sample period: linear windows first, then the nonlinear loop.

The linearised sampled loop's growth rate ``sigma(dt) = ln(rho(dt)) / dt`` is not monotone in
``dt``: lightly damped modes alias into narrow unstable windows (some are 0.06 ms wide). A
nonlinear search that only looks at a coarse grid of ``dt`` skips them. The search here:

1. scans ``sigma`` on a fine grid and lists every *unstable window* (``sigma`` above the
   threshold of :mod:`.stability`), each with its edges (bisected) and its worst point
   (largest ``sigma``, refined by a bounded scalar search inside the window);
2. runs the nonlinear closed loop on the union of a coarse grid and the worst point of every
   window, in ascending batches (one batch = as many points as the executor runs at once),
   stopping after the first batch that holds a failing point;
3. refines the bracket (last converged, first failing) by k-section with the nonlinear loop,
   to ``tolerance``.

Every window below the reported critical ``dt`` has had its worst point run and converge, so no
window below it is skipped; between grid points outside the windows the nonlinear loop can
still fail where the linear loop does not (a large-signal effect), which only a finer grid finds.

Points are described by :class:`PointSpec` and run by :func:`run_point`, a module-level
function, so that a process pool or a Dask cluster can run them (``map_fn``); this module runs
nothing in parallel itself and imports no ROS.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from .config import LoopVariant
from .loops import loop_for
from .stability import GROWTH_THRESHOLD, growth_rate, plant_linear_model, spectral_radius

#: Default coarse grid of the nonlinear search (s).
DEFAULT_GRID = (1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 6e-3, 8e-3, 10e-3, 12e-3, 15e-3, 20e-3, 30e-3,
                50e-3)
#: Default step of the linear scan (s): finer than the narrowest window seen (Fig 8, 59 us).
DEFAULT_LINEAR_STEP = 2e-5


# -- linear windows ----------------------------------------------------------------------------
@dataclass(frozen=True)
class LinearWindow:
    """One interval of ``dt`` (s) where the linear sampled loop grows faster than the threshold.

    ``end_s`` is ``None`` when the loop is still unstable at the end of the scan.
    """

    start_s: float
    end_s: float | None
    worst_s: float
    worst_growth_1_s: float


def _growth_function(design, variant: LoopVariant, damping: float | None):
    plant = plant_linear_model(design, damping)

    def sigma(dt: float) -> float:
        return growth_rate(spectral_radius(plant, design, dt, variant)[0], dt)

    return sigma


def linear_windows(
    design,
    dt_min: float,
    dt_max: float,
    step: float = DEFAULT_LINEAR_STEP,
    variant: LoopVariant | str = LoopVariant.STANDARD,
    damping: float | None = None,
    threshold: float = GROWTH_THRESHOLD,
    tolerance: float = 1e-7,
) -> tuple[list[LinearWindow], np.ndarray, np.ndarray]:
    """Every unstable window of the linear loop in ``[dt_min, dt_max]`` (s).

    Returns ``(windows, dts, growth)``: the windows in ascending order and the scan itself
    (growth rate in 1/s at each ``dt``). Raises ``ValueError`` for a variant without a linear
    loop matrix (``delay_compensated``).
    """
    from scipy.optimize import brentq

    variant = LoopVariant(variant)
    if not (0 < dt_min < dt_max and step > 0):
        raise ValueError(f"need 0 < dt_min < dt_max and step > 0, got {dt_min}, {dt_max}, {step}")
    sigma = _growth_function(design, variant, damping)
    count = int(math.floor((dt_max - dt_min) / step + 1e-9)) + 1
    dts = dt_min + step * np.arange(count)
    growth = np.array([sigma(float(d)) for d in dts])
    over = growth > threshold

    def excess(d: float) -> float:
        return sigma(d) - threshold

    windows: list[LinearWindow] = []
    i = 0
    while i < count:
        if not over[i]:
            i += 1
            continue
        j = i
        while j + 1 < count and over[j + 1]:
            j += 1
        start = float(dts[0]) if i == 0 else float(brentq(excess, dts[i - 1], dts[i],
                                                          xtol=tolerance))
        end = None if j == count - 1 else float(brentq(excess, dts[j], dts[j + 1],
                                                       xtol=tolerance))
        peak = i + int(np.argmax(growth[i : j + 1]))
        lo = float(dts[max(peak - 1, 0)])
        hi = float(dts[min(peak + 1, count - 1)])
        worst, worst_growth = float(dts[peak]), float(growth[peak])
        if hi > lo:
            found = minimize_scalar(lambda d: -sigma(d), bounds=(lo, hi), method="bounded",
                                    options={"xatol": tolerance})
            if found.success and -found.fun > worst_growth:
                worst, worst_growth = float(found.x), float(-found.fun)
        windows.append(LinearWindow(start, end, worst, worst_growth))
        i = j + 1
    return windows, dts, growth


# -- nonlinear points --------------------------------------------------------------------------
@dataclass(frozen=True)
class PointSpec:
    """One offline closed-loop run: everything a worker process needs, picklable.

    ``actuation`` is a CLI string of the actuation model (``"zoh"``, ``"on-arrival"``,
    ``"delay:S"``) or ``None`` (the loop's default); ``delays`` a random actuation delay
    (see :class:`DelaySampler`) drawn with ``seed``; ``controller_params`` replaces the
    case's observer parameters. ``case`` is a case name or an ``ArmCase``. Times in s.
    """

    case: Any
    sample_period: float
    duration: float
    variant: str | None = None
    initial: str | None = None
    damping: float | None = None
    actuation: str | None = None
    delays: DelaySampler | None = None
    seed: int | None = None
    criterion: str = "converged"
    controller_params: Any = None


@dataclass(frozen=True)
class DelaySampler:
    """A random actuation delay per sample (s): ``base + jitter * X`` or a draw from samples.

    ``distribution``: ``"uniform"`` (``X`` uniform on [0, 1]), ``"exponential"`` (``X``
    exponential with mean 1), ``"bernoulli"`` (``X`` = 1 with probability ``probability``,
    else 0) or ``"empirical"`` (a delay drawn from ``samples``, e.g. a bag's command
    latencies; ``base`` and ``jitter`` then unused). ``floor``: the delay is at least this
    (a fixed actuation delay that a late command can only push later). ``quantum``: the delay
    is rounded up to a multiple of this (a plant that applies commands on its integration grid;
    it also lets the plant integrator reuse its per-step-length schemes), 0 = not rounded.
    """

    distribution: str = "uniform"
    base: float = 0.0
    jitter: float = 0.0
    probability: float = 0.5
    samples: tuple[float, ...] = ()
    floor: float = 0.0
    quantum: float = 0.0

    def __post_init__(self) -> None:
        if self.distribution not in ("uniform", "exponential", "bernoulli", "empirical"):
            raise ValueError(f"unknown delay distribution {self.distribution!r}")
        if self.distribution == "empirical" and not self.samples:
            raise ValueError("an empirical delay distribution needs samples")
        if min(self.base, self.jitter, self.floor, self.quantum) < 0 \
                or not 0 <= self.probability <= 1:
            raise ValueError("delays, jitter and floor must be >= 0, probability in [0, 1]")

    def __call__(self, rng: np.random.Generator) -> float:
        if self.distribution == "empirical":
            value = float(self.samples[int(rng.integers(len(self.samples)))])
        elif self.distribution == "uniform":
            value = self.base + self.jitter * float(rng.random())
        elif self.distribution == "exponential":
            value = self.base + self.jitter * float(rng.exponential())
        else:
            value = self.base + (self.jitter if rng.random() < self.probability else 0.0)
        value = max(value, self.floor)
        if self.quantum > 0:
            value = self.quantum * math.ceil(value / self.quantum - 1e-9)
        return value

    def mean(self) -> float:
        """Mean of the distribution before the floor is applied (s)."""
        if self.distribution == "empirical":
            return float(np.mean(self.samples))
        scale = {"uniform": 0.5, "exponential": 1.0, "bernoulli": self.probability}
        return self.base + self.jitter * scale[self.distribution]


_DESIGNS: dict[tuple, Any] = {}


def _design_for(spec: PointSpec):
    """The controller design of a point, built once per process and reused."""
    from .controller import ControllerDesign
    from .simulation import _resolve

    delay = _fixed_delay(spec.actuation)
    key = (spec.case, spec.variant, spec.initial, spec.damping, spec.controller_params, delay)
    if key not in _DESIGNS:
        arm_case, params = _resolve(spec.case, spec.controller_params, spec.damping,
                                    spec.initial)
        if spec.variant is not None:
            params = replace(params, variant=LoopVariant(spec.variant))
        if delay is not None:  # the observer is told the plant's delay, as flexarm run does
            params = replace(params, actuation_delay=delay)
        _DESIGNS[key] = (arm_case, params, ControllerDesign.from_case(arm_case, params))
    return _DESIGNS[key]


def _fixed_delay(actuation: str | None) -> float | None:
    """The delay S (s) of an actuation spelled ``delay:S``, else None."""
    if actuation is None or not actuation.startswith("delay:"):
        return None
    return float(actuation.partition(":")[2])


def actuation_model(spec: PointSpec):
    """The plant actuation model of a point (``None``: the loop's default)."""
    if spec.delays is None and spec.actuation in (None, "zoh"):
        return None
    from flexarm_plant import actuation

    if spec.delays is not None:
        return actuation.RandomDelay(spec.delays, 0 if spec.seed is None else spec.seed)
    assert spec.actuation is not None  # a named model other than the default
    return actuation.parse_actuation(spec.actuation)


def run_point(spec: PointSpec) -> dict[str, Any]:
    """Run one offline point; returns its verdict (``ok``) and the ``flexarm simulate`` summary.

    ``ok`` follows ``spec.criterion``: ``"converged"`` (settles in the 0.1 degree band) or
    ``"not_diverged"``.
    """
    from .simulation import simulate

    arm_case, params, design = _design_for(spec)
    model = actuation_model(spec)
    extra = {} if model is None else {"actuation": model}
    result = simulate(arm_case, params, sample_period=spec.sample_period,
                      duration=spec.duration, design=design, unified=False, **extra)
    ok = result.converged if spec.criterion == "converged" else not result.diverged
    return {
        "dt_s": float(spec.sample_period),
        "ok": bool(ok),
        "converged": bool(result.converged),
        "diverged": bool(result.diverged),
        "settling_time_s": result.settling_time_s,
        "switch_time_s": result.switch_time_s,
        "final_tip_error_m": result.summary_dict()["final_tip_error_m"],
        "divergence_reason": result.divergence_reason,
        "seed": spec.seed,
        "wall_time_s": result.wall_time_s,
    }


# -- the search --------------------------------------------------------------------------------
@dataclass
class BoundaryResult:
    """The critical sample period of the nonlinear loop and how it was found (times in s).

    ``critical_sample_period_s`` is the smallest failing ``dt`` found (after refinement) and
    ``bracket_s`` = (last converged, first failing) around it, ``None`` entries where there is
    none. ``first_failed_s`` is the smallest failing point before the refinement.
    """

    case: str
    variant: str
    initial: str | None
    criterion: str
    critical_sample_period_s: float | None
    bracket_s: tuple[float | None, float | None]
    first_failed_s: float | None
    linear_critical_s: float | None
    windows: list[LinearWindow]
    points: list[dict[str, Any]] = field(default_factory=list)
    runs: int = 0
    tolerance_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "case": self.case,
            "variant": self.variant,
            "initial": self.initial,
            "criterion": self.criterion,
            "critical_sample_period_s": self.critical_sample_period_s,
            "bracket_s": list(self.bracket_s),
            "first_failed_s": self.first_failed_s,
            "linear_critical_s": self.linear_critical_s,
            "linear_windows": [asdict(w) for w in self.windows],
            "tolerance_s": self.tolerance_s,
            "runs": self.runs,
            "points": self.points,
        }


def _batches(values: Sequence[float], size: int) -> Iterable[list[float]]:
    for i in range(0, len(values), size):
        yield list(values[i : i + size])


def search_boundary(
    make_spec: Callable[[float], Any],
    run: Callable[[Any], dict[str, Any]] = run_point,
    *,
    grid: Iterable[float] = DEFAULT_GRID,
    windows: Sequence[LinearWindow] = (),
    tolerance: float = 1e-4,
    map_fn: Callable[[Callable, list], list] | None = None,
    batch: int = 1,
    exhaustive: bool = False,
    on_point: Callable[[dict[str, Any]], None] | None = None,
    growth: Callable[[float], float] | None = None,
) -> tuple[float | None, tuple[float | None, float | None], float | None, list[dict], int]:
    """The window-aware search of the module docstring on any point runner.

    Parameters
    ----------
    make_spec : callable(dt) -> spec
        The point to run at ``dt`` (s); ``run(spec)`` returns a dict with ``ok``.
    grid : the coarse ``dt`` grid (s); the worst point of every window is added to it.
    windows : the linear unstable windows (:func:`linear_windows`).
    tolerance : refinement stops when the bracket is this narrow (s).
    map_fn : callable(fn, specs) -> results in order (a process pool's or a cluster's map);
        default: run one after the other here.
    batch : points run at once (the executor's workers); also the k of the k-section.
    exhaustive : run every grid point (a sweep) instead of stopping after the first failure.
    on_point : called with each finished point's record.
    growth : callable(dt) -> linear growth rate (1/s), added to each record.

    Returns ``(critical, (last_ok, first_bad), first_failed_before_refinement, points, runs)``.
    """
    mapper = map_fn or (lambda fn, items: [fn(x) for x in items])
    batch = max(1, int(batch))
    window_worst = {round(w.worst_s, 12) for w in windows}
    candidates = sorted({round(float(d), 12) for d in grid} | window_worst)
    points: list[dict[str, Any]] = []

    def evaluate(dts: list[float], role: str) -> list[dict[str, Any]]:
        results = mapper(run, [make_spec(d) for d in dts])
        out = []
        for dt, rec in zip(dts, results, strict=True):
            rec = dict(rec)
            rec["dt_s"] = float(dt)
            rec["role"] = "window_worst" if round(dt, 12) in window_worst else role
            if growth is not None:
                rec["linear_growth_1_s"] = float(growth(dt))
            points.append(rec)
            if on_point is not None:
                on_point(rec)
            out.append(rec)
        return out

    first_bad: float | None = None
    for chunk in _batches(candidates, len(candidates) if exhaustive else batch):
        for rec in evaluate(chunk, "grid"):
            if not rec["ok"] and first_bad is None:
                first_bad = rec["dt_s"]
        if first_bad is not None and not exhaustive:
            break
    if first_bad is None:
        good = [p["dt_s"] for p in points if p["ok"]]
        points.sort(key=lambda p: p["dt_s"])
        return None, (max(good) if good else None, None), None, points, len(points)
    below = [p["dt_s"] for p in points if p["ok"] and p["dt_s"] < first_bad]
    lo = max(below) if below else None
    hi = first_bad
    if lo is not None:
        while hi - lo > tolerance:
            inner = [lo + (hi - lo) * (i + 1) / (batch + 1) for i in range(batch)]
            results = evaluate(inner, "refine")
            bad = [r["dt_s"] for r in results if not r["ok"]]
            if bad:
                hi = min(bad)
            good = [r["dt_s"] for r in results if r["ok"] and r["dt_s"] < hi]
            if good:
                lo = max(good)
    points.sort(key=lambda p: p["dt_s"])
    return hi, (lo, hi), first_bad, points, len(points)


def find_boundary(
    case: Any,
    *,
    duration: float = 30.0,
    grid: Iterable[float] = DEFAULT_GRID,
    tolerance: float = 1e-4,
    linear_step: float = DEFAULT_LINEAR_STEP,
    variant: LoopVariant | str | None = None,
    initial: str | None = None,
    damping: float | None = None,
    actuation: str | None = None,
    criterion: str = "converged",
    controller_params: Any = None,
    map_fn: Callable[[Callable, list], list] | None = None,
    batch: int = 1,
    exhaustive: bool = False,
    on_point: Callable[[dict[str, Any]], None] | None = None,
) -> BoundaryResult:
    """Critical sample period of case ``case`` offline: :func:`search_boundary` on
    :func:`run_point`, with the linear windows scanned over the grid's range (s).

    ``case`` is a case name or an ``ArmCase``; the other arguments are those of
    :class:`PointSpec` and :func:`search_boundary`.
    """
    if criterion not in ("converged", "not_diverged"):
        raise ValueError(f"criterion must be 'converged' or 'not_diverged', got {criterion!r}")
    grid = sorted(float(d) for d in grid)
    if not grid or grid[0] <= 0:
        raise ValueError("the grid needs positive sample periods")
    base = PointSpec(case=case, sample_period=grid[0], duration=float(duration),
                     variant=None if variant is None else LoopVariant(variant).value,
                     initial=initial, damping=damping, actuation=actuation,
                     criterion=criterion, controller_params=controller_params)
    _, params, design = _design_for(base)
    loop_variant = params.variant
    windows: list[LinearWindow] = []
    sigma = None
    linear_critical = None
    if loop_for(loop_variant).has_linear_loop and grid[-1] > grid[0]:
        windows, _, _ = linear_windows(design, grid[0], grid[-1], linear_step, loop_variant,
                                       damping)
        sigma = _growth_function(design, loop_variant, damping)
        linear_critical = windows[0].start_s if windows else None
    critical, bracket, first_bad, points, runs = search_boundary(
        lambda dt: replace(base, sample_period=float(dt)), run_point, grid=grid,
        windows=windows, tolerance=tolerance, map_fn=map_fn, batch=batch,
        exhaustive=exhaustive, on_point=on_point, growth=sigma)
    return BoundaryResult(
        case=design.arm_case.name, variant=loop_variant.value, initial=initial,
        criterion=criterion, critical_sample_period_s=critical, bracket_s=bracket,
        first_failed_s=first_bad, linear_critical_s=linear_critical, windows=windows,
        points=points, runs=runs, tolerance_s=tolerance)


__all__ = [
    "DEFAULT_GRID",
    "DEFAULT_LINEAR_STEP",
    "BoundaryResult",
    "DelaySampler",
    "LinearWindow",
    "PointSpec",
    "actuation_model",
    "find_boundary",
    "linear_windows",
    "run_point",
    "search_boundary",
]
