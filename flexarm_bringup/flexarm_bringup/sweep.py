"""``flexarm sweep``: the closed loop over a range of sample periods, offline or over DDS.

Each point runs in its own process: offline points in the workers of an executor
(:mod:`.executors`: a local process pool or a Dask cluster), lockstep and realtime points as a
``flexarm run`` child process each, on a domain id of their own (``ROS_AUTOMATIC_DISCOVERY_RANGE``
LOCALHOST). Every point is run ``repeats`` times; a point *converges* when at least half of its
repeats settle in the 0.1 degree band. The grid is completed with the worst point of every
unstable window of the linear loop (:func:`flexarm_observer.boundary.linear_windows`), and the
first failure is refined by k-section (:func:`flexarm_observer.boundary.search_boundary`), so the
reported critical ``dt`` has a bracket (last converged, first failing) and no linear window
below it was skipped.
"""

from __future__ import annotations

import json
import math
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from flexarm_observer.boundary import (
    DEFAULT_LINEAR_STEP,
    PointSpec,
    _growth_function,
    linear_windows,
    run_point,
    search_boundary,
)
from flexarm_observer.config import LoopVariant
from flexarm_observer.loops import loop_for

MODES = ("offline", "lockstep", "realtime")
#: The run's own timing fields of ``flexarm run --json`` that a DDS point keeps.
TIMING_FIELDS = ("latency_p50_s", "latency_p99_s", "period_p50_s", "period_p99_s",
                 "missed_samples", "late_samples", "samples_per_s")


def parse_dt_range(text: str) -> list[float]:
    """``A:B:STEP`` (s) -> the sample periods A, A + STEP, ... <= B."""
    try:
        a, b, step = (float(x) for x in text.split(":"))
    except ValueError as error:
        raise ValueError(f"--dt-range must be A:B:STEP in seconds, got {text!r}") from error
    if not (0 < a <= b and step > 0 and all(map(math.isfinite, (a, b, step)))):
        raise ValueError(f"--dt-range {text!r}: need 0 < A <= B and STEP > 0")
    count = int(math.floor((b - a) / step + 1e-9)) + 1
    return [round(a + step * i, 12) for i in range(count)]


def parse_domain_ids(text: str) -> list[int]:
    """``A:B`` or ``A-B`` or ``A,B,C`` -> the domain ids (0..101)."""
    if "," in text:
        ids = [int(x) for x in text.split(",")]
    else:
        sep = ":" if ":" in text else "-"
        a, _, b = text.partition(sep)
        ids = list(range(int(a), int(b or a) + 1))
    if not ids or not all(0 <= i <= 101 for i in ids):
        raise ValueError(f"--domain-ids {text!r}: ids must be in 0..101")
    return ids


@dataclass
class SweepConfig:
    """What a sweep runs (times in s)."""

    case: str
    dts: list[float]
    mode: str = "offline"
    actuation: str | None = None
    variant: str | None = None
    initial: str | None = None
    duration: float | None = None
    repeats: int = 1
    tolerance: float = 2e-5
    bisect: bool = True
    linear_step: float = DEFAULT_LINEAR_STEP
    windows: bool = True
    record: bool = False
    out: str | None = None
    domain_ids: list[int] = field(default_factory=list)
    extra_params: list[str] = field(default_factory=list)
    #: the plant's damping ratio beta (eq 92); None: the case file's
    damping: float | None = None
    #: the link between plant and observer of every DDS run (a ``flexarm_bringup.link.
    #: LinkConfig``, from :func:`~.run_options.link_options`), or None: no relay
    link: Any = None
    #: every DDS run with plant and observer in two network namespaces (``flexarm run --netns``)
    netns: bool = False
    #: SCHED_FIFO priority of the realtime runs' nodes (``flexarm run --priority``); 0: none
    priority: int = 0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.mode == "offline" and (self.link is not None or self.netns):
            raise ValueError("--link-delay, --link-jitter, --link-loss and --netns put a link "
                             "between the plant and observer processes: use them with --mode "
                             "lockstep|realtime")
        if not 0 <= int(self.priority) <= 99:
            raise ValueError(f"--priority must be in 0..99, got {self.priority}")
        if self.priority and self.mode == "offline":
            raise ValueError("--priority schedules the realtime runs' nodes: use it with "
                             "--mode realtime")
        if self.repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {self.repeats}")
        if self.variant is not None:
            self.variant = LoopVariant(self.variant).value
        if self.duration is None:
            self.duration = 40.0 if self.case in ("fig10", "fig11") else 30.0
        if not (self.duration > 0 and math.isfinite(self.duration)):
            raise ValueError(f"duration must be positive, got {self.duration}")
        if self.record and self.mode == "offline":
            raise ValueError("--record records DDS runs: use it with --mode lockstep|realtime")
        if self.actuation is not None:
            _check_actuation(self.actuation)
            if self.mode == "lockstep" and self.actuation != "zoh":
                raise ValueError("lockstep applies each command at its sample (zoh) only")
            if self.mode == "offline" and self.actuation == "on-arrival":
                raise ValueError("offline commands have no arrival time: give their latency "
                                 "with flexarm jitter-map (or sweep --jitter-map)")


def _check_actuation(text: str) -> None:
    if text in ("zoh", "on-arrival"):
        return
    kind, _, value = text.partition(":")
    try:
        ok = kind == "delay" and float(value) >= 0
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"--actuation must be zoh, on-arrival or delay:S, got {text!r}")


# -- points ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RepeatedPoint:
    """``repeats`` runs of one offline point (seeds 0..repeats-1 for a random actuation)."""

    spec: PointSpec
    repeats: int = 1


def aggregate(dt: float, runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One point's record from its repeats: the fraction converged and the means."""
    converged = [r for r in runs if r.get("converged")]
    fraction = len(converged) / len(runs) if runs else 0.0
    record: dict[str, Any] = {
        "dt_s": float(dt),
        "ok": fraction >= 0.5,
        "repeats": len(runs),
        "converged_fraction": fraction,
        "diverged_fraction": (sum(bool(r.get("diverged")) for r in runs) / len(runs)
                              if runs else 0.0),
        "converged": fraction >= 0.5,
        "diverged": any(bool(r.get("diverged")) for r in runs),
        "settling_time_s": (float(np.mean([r["settling_time_s"] for r in converged]))
                            if converged else None),
    }
    for key in TIMING_FIELDS:
        values = [r[key] for r in runs if r.get(key) is not None]
        if values:
            record[key] = float(np.median(values))
    faulted = [r for r in runs if r.get("faulted")]
    record["faulted_fraction"] = len(faulted) / len(runs) if runs else 0.0
    record["faults"] = {}
    for r in faulted:
        record["faults"][r["fault"]] = record["faults"].get(r["fault"], 0) + 1
    record["runs"] = runs
    return record


def run_faulted(fault: str | None) -> bool:
    """A run that ended on a fault (``flexarm run``'s ``fault``: the plant braked after a VM
    stall, a node died, a timeout, no summary) rather than on its own dynamics: neither
    converged nor a divergence of the loop. ``"diverged"`` is the loop's verdict, not a fault."""
    return fault is not None and fault != "diverged"


def run_repeated(point: RepeatedPoint) -> dict[str, Any]:
    """Run an offline point ``repeats`` times (in this worker) and aggregate."""
    runs = []
    for i in range(point.repeats):
        spec = point.spec if point.repeats == 1 else replace(point.spec, seed=i)
        runs.append(run_point(spec))
    return aggregate(point.spec.sample_period, runs)


@dataclass(frozen=True)
class DdsPoint:
    """``repeats`` ``flexarm run`` child processes of one lockstep or realtime point."""

    case: str
    sample_period: float
    mode: str
    duration: float
    repeats: int = 1
    actuation: str | None = None
    variant: str | None = None
    initial: str | None = None
    record_dir: str | None = None
    extra_params: tuple[str, ...] = ()
    link: Any = None  # a LinkConfig: --link-delay/--link-jitter/--link-loss of every run
    netns: bool = False
    priority: int = 0  # realtime: --priority


def run_command(point: DdsPoint, domain_id: int, record: str | None) -> list[str]:
    """The ``flexarm run`` command line of one DDS run."""
    argv = [sys.executable, "-m", "flexarm_bringup.cli", "run", "--case", point.case,
            "--dt", repr(point.sample_period), "--mode", point.mode,
            "--duration", repr(point.duration), "--domain-id", str(domain_id), "--json"]
    variant = point.variant
    if point.mode == "realtime" and point.actuation is not None:
        if point.actuation == "on-arrival":
            argv += ["--actuation-delay", "0"]
            variant = variant or LoopVariant.STANDARD.value
        elif point.actuation.startswith("delay:"):
            argv += ["--actuation-delay", point.actuation.partition(":")[2]]
        else:
            raise ValueError("a realtime plant has no zoh actuation (commands cannot act before "
                             "they arrive): use on-arrival or delay:S")
    if variant is not None:
        argv += ["-p", f"observer.loop_variant={variant}"]
    if point.initial is not None:
        argv += ["-p", f"plant.initial_deflection={point.initial}",
                 "-p", f"observer.initial_deflection={point.initial}"]
    for item in point.extra_params:
        argv += ["-p", item]
    if point.link is not None:  # seconds and fractions, which flexarm run parses back exactly
        argv += ["--link-delay", repr(point.link.delay), "--link-jitter", repr(point.link.jitter),
                 "--link-loss", repr(point.link.loss)]
    if point.netns:
        argv += ["--netns"]
    if point.priority and point.mode == "realtime":
        argv += ["--priority", str(int(point.priority))]
    if record:
        argv += ["--record", record]
    return argv


def run_dds_once(point: DdsPoint, domain_id: int, index: int) -> dict[str, Any]:
    """One ``flexarm run`` of a DDS point; its JSON summary (or the reason it failed)."""
    record = None
    if point.record_dir:
        record = str(Path(point.record_dir) / f"{point.case}_{point.mode}_"
                     f"dt{point.sample_period * 1e3:.5g}ms_r{index}")
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    argv = run_command(point, domain_id, record)
    timeout = 180.0 + (20.0 if point.mode == "lockstep" else 3.0) * point.duration
    started = time.monotonic()
    try:
        done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"converged": False, "diverged": False, "error": f"timed out after {timeout:g} s",
                "domain_id": domain_id, "fault": "sweep timeout", "faulted": True}
    try:
        summary = json.loads(done.stdout)
    except json.JSONDecodeError:
        tail = (done.stderr or "").strip().splitlines()[-5:]
        return {"converged": False, "diverged": False, "domain_id": domain_id,
                "error": f"flexarm run exited {done.returncode}: " + " | ".join(tail),
                "fault": "no summary", "faulted": True, "returncode": done.returncode}
    out = {key: summary.get(key) for key in ("converged", "diverged", "settling_time_s",
                                             "switch_time_s", "final_tip_error_m",
                                             *TIMING_FIELDS)}
    fault = summary.get("fault")
    link = summary.get("link") or {}
    out.update({"domain_id": domain_id, "bag": record, "returncode": done.returncode,
                "wall_time_s": time.monotonic() - started, "fault": fault,
                "fault_detail": summary.get("fault_detail"), "faulted": run_faulted(fault),
                "measured_loss": link.get("measured_loss")})
    return out


class DomainPool:
    """Domain ids handed out to the DDS points that run at the same time."""

    def __init__(self, ids: list[int]):
        self._free: queue.Queue[int] = queue.Queue()
        for i in ids:
            self._free.put(i)
        self.size = len(ids)

    def run(self, point: DdsPoint) -> dict[str, Any]:
        runs = []
        for i in range(point.repeats):
            domain = self._free.get()
            try:
                runs.append(run_dds_once(point, domain, i))
            finally:
                self._free.put(domain)
        return aggregate(point.sample_period, runs)


class ThreadMap:
    """``map`` of DDS points: ``workers`` threads, each waiting on its ``flexarm run`` child."""

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))

    def map(self, fn, items, on_done=None):
        from concurrent.futures import ThreadPoolExecutor, as_completed

        items = list(items)
        results: list[Any] = [None] * len(items)
        with ThreadPoolExecutor(self.workers) as pool:
            futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
            for future in as_completed(futures):
                i = futures[future]
                results[i] = future.result()
                if on_done is not None:
                    on_done(i, results[i])
        return results


# -- progress ----------------------------------------------------------------------------------
class ProgressBar:
    """``[#####-----] 5/12 points  elapsed 0:12  ETA 0:17`` on a stream (stderr)."""

    def __init__(self, stream=sys.stderr, width: int = 24):
        self.stream = stream
        self.width = width
        self.planned = 0
        self.done = 0
        self.started = time.monotonic()
        self._line = 0
        self._lock = threading.Lock()

    def plan(self, count: int) -> None:
        with self._lock:
            self.planned += count
            self._draw()

    def step(self, note: str = "") -> None:
        with self._lock:
            self.done += 1
            self._draw(note)

    def eta_s(self) -> float | None:
        if not self.done:
            return None
        elapsed = time.monotonic() - self.started
        return elapsed / self.done * max(self.planned - self.done, 0)

    def _draw(self, note: str = "") -> None:
        total = max(self.planned, 1)
        fill = int(round(self.width * min(self.done / total, 1.0)))
        eta = self.eta_s()
        text = (f"[{'#' * fill}{'-' * (self.width - fill)}] {self.done}/{self.planned} points"
                f"  elapsed {_clock(time.monotonic() - self.started)}"
                f"  ETA {'?' if eta is None else _clock(eta)}  {note}")
        self.stream.write("\r" + text.ljust(self._line))
        self._line = len(text)
        self.stream.flush()

    def close(self) -> None:
        if self._line:
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


# -- the sweep ---------------------------------------------------------------------------------
@dataclass
class SweepResult:
    config: SweepConfig
    critical_sample_period_s: float | None
    bracket_s: tuple[float | None, float | None]
    first_failed_s: float | None
    linear_critical_s: float | None
    windows: list[dict[str, Any]]
    points: list[dict[str, Any]]
    wall_time_s: float
    executor: str
    linear_scan: tuple[np.ndarray, np.ndarray] | None = None

    def link(self) -> dict[str, Any] | None:
        """The link of every DDS run, as ``flexarm run`` describes it
        (``GraphConfig.link_description``), or None (no relay, no namespaces)."""
        from .runner import GraphConfig

        c = self.config
        return GraphConfig(c.case, link=c.link, netns=c.netns).link_description()

    def fault_counts(self) -> tuple[int, int]:
        """``(runs, faulted runs)`` over every point."""
        runs = [r for p in self.points for r in (p.get("runs") or [])]
        return len(runs), sum(bool(r.get("faulted")) for r in runs)

    def to_dict(self) -> dict[str, Any]:
        c = self.config
        runs, faulted = self.fault_counts()
        return {
            "case": c.case, "mode": c.mode, "actuation": c.actuation or "default",
            "variant": c.variant, "initial": c.initial, "duration_s": c.duration,
            "damping_ratio": c.damping,
            "repeats": c.repeats, "link": self.link(),
            "priority": c.priority if c.mode == "realtime" else None,
            "run_count": runs, "faulted_runs": faulted,
            "critical_sample_period_s": self.critical_sample_period_s,
            "bracket_s": list(self.bracket_s),
            "first_failed_s": self.first_failed_s,
            "linear_critical_s": self.linear_critical_s,
            "linear_windows": self.windows,
            "tolerance_s": c.tolerance if c.bisect else None,
            "executor": self.executor,
            "wall_time_s": self.wall_time_s,
            "points": [{k: v for k, v in p.items() if k != "runs"} | {"runs": p.get("runs")}
                       for p in self.points],
        }

    def table(self) -> tuple[list[list[Any]], list[str]]:
        """Rows and headers of the sweep's table (:func:`~.sweep_report.sweep_table`)."""
        from .sweep_report import sweep_table

        return sweep_table(self)

    def plot(self, path: str | os.PathLike) -> None:
        """The sweep's figure at ``path`` (:func:`~.sweep_report.plot_sweep`)."""
        from .sweep_report import plot_sweep

        plot_sweep(self, path)


def run_sweep(config: SweepConfig, executor=None, progress: ProgressBar | None = None,
              on_point: Callable[[dict[str, Any]], None] | None = None) -> SweepResult:
    """Run the sweep of ``config``.

    ``executor`` (:mod:`.executors`) runs the offline points; DDS points run in threads, one
    ``flexarm run`` child each, as many at once as there are ``domain_ids`` (default: one).
    """
    from flexarm_observer.boundary import _design_for

    started = time.monotonic()
    c = config
    from .cases import load_case

    arm_case, case_params = load_case(c.case, damping=c.damping)
    base = PointSpec(case=arm_case, sample_period=c.dts[0], duration=float(c.duration or 0.0),
                     variant=c.variant, initial=c.initial,
                     actuation=None if c.mode != "offline" else c.actuation,
                     controller_params=case_params)
    _, params, design = _design_for(base)
    windows = []
    scan = None
    sigma = None
    linear_critical = None
    lo_dt, hi_dt = min(c.dts), max(c.dts)
    if loop_for(params.variant).has_linear_loop and hi_dt > lo_dt:
        found, dts, growth = linear_windows(design, lo_dt, hi_dt, c.linear_step, params.variant)
        windows = found if c.windows else []
        scan = (dts, growth)
        sigma = _growth_function(design, params.variant, None)
        linear_critical = found[0].start_s if found else None

    own = None
    run: Callable[[Any], dict[str, Any]]
    if c.mode == "offline":
        if executor is None:
            from .executors import LocalExecutor

            executor = own = LocalExecutor(1)
        mapper, run = executor, run_repeated

        def make(dt: float):
            return RepeatedPoint(replace(base, sample_period=float(dt)), c.repeats)
        name = type(executor).__name__
    else:
        ids = c.domain_ids or [_free_domain()]
        pool = DomainPool(ids)
        mapper, run = ThreadMap(pool.size), pool.run
        record_dir = None
        if c.record:
            record_dir = c.out or tempfile.mkdtemp(prefix="flexarm-sweep-")
            Path(record_dir).mkdir(parents=True, exist_ok=True)

        def make(dt: float):
            extra = tuple(c.extra_params)
            if c.damping is not None:
                extra = (f"plant.damping_ratio={c.damping!r}", *extra)
            return DdsPoint(c.case, float(dt), c.mode, float(c.duration or 0.0), c.repeats,
                            c.actuation, c.variant, c.initial, record_dir,
                            extra, c.link, c.netns, c.priority)
        name = f"flexarm run x{pool.size} (domains {ids})"

    def map_fn(fn, items):
        if progress is not None:
            progress.plan(len(items))

        def done(_i, rec):
            if progress is not None:
                verdict = f"{rec['dt_s'] * 1e3:.4g} ms: {rec['converged_fraction']:.0%} conv."
                if rec.get("faulted_fraction"):
                    verdict += f", {rec['faulted_fraction']:.0%} faulted"
                progress.step(verdict)
        return mapper.map(fn, items, on_done=done)

    try:
        critical, bracket, first_bad, points, _ = search_boundary(
            make, run, grid=c.dts, windows=windows,
            tolerance=c.tolerance if c.bisect else math.inf, map_fn=map_fn,
            batch=getattr(mapper, "workers", 1), exhaustive=True, on_point=on_point,
            growth=sigma)
    finally:
        if own is not None:
            own.close()
    if not c.bisect and first_bad is not None:
        critical = first_bad
    return SweepResult(c, critical, bracket, first_bad, linear_critical,
                       [w.__dict__ for w in windows], points, time.monotonic() - started, name,
                       scan)


def _free_domain() -> int:
    from .graph import pick_domain_id

    return pick_domain_id()


__all__ = ["MODES", "ProgressBar", "SweepConfig", "SweepResult", "aggregate",
           "parse_domain_ids", "parse_dt_range", "run_faulted", "run_repeated", "run_sweep"]
