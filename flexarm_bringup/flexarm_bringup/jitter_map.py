"""The jitter map: where the loop converges in the plane (sample period, actuation jitter).

Actuation models (what a command's delay after its sample is, per sample, in s):

* ``zoh``: 0 (the paper's loop; the reference row, no jitter);
* ``delay:D``: ``max(D, L)``: the plant applies the command ``D`` after its sample unless it
  arrives later (a fixed actuation delay that jitter above it still reaches);
* ``on-arrival``: ``L``, the command acts when it arrives.

A model may name the observer's loop variant after a ``+`` (``on-arrival+instant_corrected``,
``delay:0.002+delay_compensated``); without one it runs ``variant`` (the map's, default the
case's). So one map compares loops at the same seeds. A ``delay:D`` model with a loop that
predicts over a fixed actuation delay (``delay_compensated``) sets the observer's
``actuation_delay`` to ``D``.

The latency ``L`` is ``base + jitter * X`` with ``X`` from a parametric distribution
(:class:`flexarm_observer.boundary.DelaySampler`: uniform, exponential or a two-point
``bernoulli``), or drawn from a measured histogram (a bag's command latencies; then the map has
one row). Delays are rounded up to ``quantum`` (default 0.1 ms, as a plant applying commands on
its integration grid; unrounded random piece lengths make the plant integrator build a new
scheme per piece, about 15 times slower). Each cell runs ``samples`` offline Monte-Carlo runs
(seeds 0..samples-1) through the executor (:mod:`.executors`) and reports the probability of
converging; the boundary of a row is the first ``dt`` where that probability drops below one
half. Beside it, the linear analysis (:mod:`flexarm_observer.jitter`): the critical ``dt`` of
the loop with the row's *constant* delay (its lower edge, ``base`` or ``D``), and, with
``mean_square``, the mean-square growth rate of each cell's random delay.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexarm_observer.boundary import DelaySampler, PointSpec, run_point
from flexarm_observer.config import LoopVariant
from flexarm_observer.loops import loop_for


def split_model(model: str) -> tuple[str, str | None]:
    """``"ACTUATION[+VARIANT]"`` -> ``(actuation, variant or None)``."""
    actuation, _, variant = model.partition("+")
    return actuation.strip(), (variant.strip() or None)


def parse_range(text: str, what: str) -> list[float]:
    """``A:B:STEP`` (s) -> [A, A + STEP, ... <= B]; ``A`` alone -> [A]."""
    try:
        parts = [float(x) for x in text.split(":")]
    except ValueError as error:
        raise ValueError(f"{what} must be A:B:STEP in seconds, got {text!r}") from error
    if len(parts) == 1:
        parts = [parts[0], parts[0], 1.0]
    if len(parts) != 3:
        raise ValueError(f"{what} must be A:B:STEP in seconds, got {text!r}")
    a, b, step = parts
    if not (0 <= a <= b and step > 0):
        raise ValueError(f"{what} {text!r}: need 0 <= A <= B and STEP > 0")
    count = int(math.floor((b - a) / step + 1e-9)) + 1
    return [round(a + step * i, 12) for i in range(count)]


def bag_latencies(path) -> np.ndarray:
    """Command latencies (s) of a recorded run: plant receipt minus measurement stamp."""
    from flexarm_observer.trajectory import LoopTiming

    from .bag_analysis import read_bag

    series = read_bag(path)
    c, p = series.commands, series.plant
    if not len(c.get("sequence", ())) or not len(p.get("sequence", ())):
        raise ValueError(f"{path}: no commands and plant states to take latencies from")
    timing = LoopTiming.from_commands(c["sequence"], c["stamp_ns"], c["measurement_stamp_ns"],
                                      c["sample_period"], p["command_sequence"],
                                      p["command_received_ns"])
    latency = np.asarray(timing.latency_s, dtype=float)
    latency = latency[np.isfinite(latency) & (latency >= 0)]
    if not latency.size:
        raise ValueError(f"{path}: the bag has no command latencies")
    return latency


@dataclass
class JitterMapConfig:
    """What the map runs (times in s)."""

    case: str
    dts: list[float]
    jitters: list[float]
    models: list[str] = field(default_factory=lambda: ["zoh", "on-arrival"])
    distribution: str = "uniform"
    base: float = 0.0
    probability: float = 0.5
    latencies: tuple[float, ...] = ()  # a measured histogram instead of base + jitter * X
    samples: int = 8
    quantum: float = 1e-4  # delays rounded up to this grid (s)
    duration: float | None = None
    variant: str | None = None
    initial: str | None = None
    mean_square: bool = False
    damping: float | None = None  # the plant's beta (eq 92); None: the case file's

    def __post_init__(self) -> None:
        for spelling in self.models:
            model, variant = split_model(spelling)
            if model not in ("zoh", "on-arrival") and not model.startswith("delay:"):
                raise ValueError(f"model must be zoh, on-arrival or delay:S[+VARIANT], got "
                                 f"{spelling!r}")
            if model.startswith("delay:") and not float(model.partition(":")[2]) >= 0:
                raise ValueError(f"{model}: the delay must be >= 0 s")
            if variant is not None:
                try:
                    LoopVariant(variant)
                except ValueError:
                    raise ValueError(f"{spelling}: unknown loop variant {variant!r}") from None
        if self.samples < 1:
            raise ValueError("samples must be >= 1")
        if self.duration is None:
            self.duration = 40.0 if self.case in ("fig10", "fig11") else 30.0

    def sampler(self, model: str, jitter: float) -> DelaySampler | None:
        """The per-sample delay of ``model`` at ``jitter`` (``None``: zoh)."""
        model = split_model(model)[0]
        if model == "zoh":
            return None
        floor = float(model.partition(":")[2]) if model.startswith("delay:") else 0.0
        if self.latencies:
            return DelaySampler("empirical", samples=tuple(self.latencies), floor=floor,
                                quantum=self.quantum)
        return DelaySampler(self.distribution, base=self.base, jitter=jitter,
                            probability=self.probability, floor=floor, quantum=self.quantum)

    def rows(self, model: str) -> list[float]:
        return [0.0] if split_model(model)[0] == "zoh" or self.latencies else list(self.jitters)

    def variant_of(self, model: str) -> str | None:
        """The loop variant ``model`` runs (None: the case's)."""
        return split_model(model)[1] or self.variant

    def controller_params_of(self, model: str, case_params):
        """The observer's parameters for ``model``: a fixed-delay prediction predicts over the
        model's delay."""
        actuation, _ = split_model(model)
        variant = self.variant_of(model)
        spec = loop_for(variant if variant is not None else case_params.variant)
        if actuation.startswith("delay:") and spec.predictive and not spec.reported_instants:
            from dataclasses import replace

            return replace(case_params, actuation_delay=float(actuation.partition(":")[2]))
        return case_params


def _specs(config: JitterMapConfig):
    from .cases import load_case

    arm_case, case_params = load_case(config.case, damping=config.damping)
    cells = []
    for model in config.models:
        for jitter in config.rows(model):
            sampler = config.sampler(model, jitter)
            for dt in config.dts:
                seeds = [None] if sampler is None else list(range(config.samples))
                for seed in seeds:
                    cells.append(((model, jitter, dt), PointSpec(
                        case=arm_case, sample_period=float(dt),
                        duration=float(config.duration or 0.0),
                        variant=config.variant_of(model), initial=config.initial,
                        delays=sampler, seed=seed,
                        controller_params=config.controller_params_of(model, case_params))))
    return cells


def run_jitter_map(config: JitterMapConfig, executor, progress=None) -> dict[str, Any]:
    """Run the map; returns the JSON record (``maps`` per model, ``linear``, timings)."""
    from flexarm_observer.boundary import _design_for
    from flexarm_observer.jitter import (
        constant_delay_critical,
        delay_growth,
        mean_square_growth,
        quadrature,
    )

    started = time.monotonic()
    cells = _specs(config)
    if progress is not None:
        progress.plan(len(cells))

    def done(_i, rec):
        if progress is not None:
            progress.step(f"{rec['dt_s'] * 1e3:.4g} ms")

    results = executor.map(run_point, [spec for _, spec in cells], on_done=done)
    mc_wall = time.monotonic() - started
    grouped: dict[tuple, list[dict]] = {}
    for (key, _), rec in zip(cells, results, strict=True):
        grouped.setdefault(key, []).append(rec)

    from .cases import load_case

    arm_case, case_params = load_case(config.case, damping=config.damping)
    _, params, design = _design_for(PointSpec(arm_case, config.dts[0], 1.0,
                                              variant=config.variant, initial=config.initial,
                                              controller_params=case_params))
    dt_min, dt_max = min(config.dts), max(config.dts)
    maps: list[dict[str, Any]] = []
    row_variant: dict[int, LoopVariant] = {}
    for model in config.models:
        named = config.variant_of(model)
        variant = LoopVariant(named) if named is not None else params.variant
        rows: list[dict[str, Any]] = []
        for jitter in config.rows(model):
            sampler = config.sampler(model, jitter)
            cells_out: list[dict[str, Any]] = []
            for dt in config.dts:
                runs = grouped[(model, jitter, dt)]
                p = sum(r["converged"] for r in runs) / len(runs)
                settled = [r["settling_time_s"] for r in runs if r["converged"]]
                cell = {"dt_s": dt, "converged_probability": p, "runs": len(runs),
                        "diverged": sum(r["diverged"] for r in runs),
                        "settling_time_mean_s": float(np.mean(settled)) if settled else None}
                if sampler is not None:
                    cell["mean_delay_s"] = sampler.mean()
                    if config.mean_square and loop_for(variant).has_linear_loop:
                        delays, weights = quadrature(sampler, dt)
                        cell["mean_square_growth_1_s"] = mean_square_growth(
                            design, dt, delays, weights, variant)
                cells_out.append(cell)
            boundary = next((c["dt_s"] for c in cells_out if c["converged_probability"] < 0.5),
                            None)
            edge = 0.0 if sampler is None else max(sampler.floor, sampler.base
                                                   if sampler.distribution != "empirical"
                                                   else float(np.min(sampler.samples)))
            row: dict[str, Any] = {"jitter_s": jitter, "boundary_dt_s": boundary,
                                   "cells": cells_out, "constant_delay_s": edge}
            rows.append(row)
            row_variant[id(row)] = variant
        maps.append({"model": model, "actuation": split_model(model)[0],
                     "variant": variant.value, "rows": rows})
    # the linear edge: the constant-delay loop (modified z-transform), per distinct delay and
    # loop (none for a loop without a linear model: its state depends on the instants)
    linear: dict[tuple[float, LoopVariant], dict[str, Any]] = {}
    for row in (r for m in maps for r in m["rows"]):
        delay = float(row["constant_delay_s"])
        variant = row_variant[id(row)]
        if not loop_for(variant).has_linear_loop:
            row["linear_constant_delay_critical_s"] = None
            continue
        key = (delay, variant)
        if key not in linear:
            linear[key] = {
                "delay_s": delay, "variant": variant.value,
                "critical_dt_s": constant_delay_critical(design, delay, dt_min, dt_max,
                                                         variant=variant),
                "growth_1_s": [delay_growth(design, dt, delay, variant)
                               for dt in config.dts],
            }
        row["linear_constant_delay_critical_s"] = linear[key]["critical_dt_s"]
    return {
        "case": config.case, "variant": params.variant.value, "initial": config.initial,
        "duration_s": config.duration, "samples": config.samples,
        "distribution": "empirical" if config.latencies else config.distribution,
        "latency_base_s": config.base,
        "latency_histogram": (_histogram(config.latencies) if config.latencies else None),
        "delay_quantum_s": config.quantum,
        "dts_s": list(config.dts), "jitters_s": list(config.jitters),
        "maps": maps, "linear_constant_delay": list(linear.values()),
        "runs": len(cells), "monte_carlo_wall_time_s": mc_wall,
        "wall_time_s": time.monotonic() - started,
    }


def _histogram(values) -> dict[str, Any]:
    values = np.asarray(values, dtype=float)
    return {"count": int(values.size), "p50_s": float(np.percentile(values, 50)),
            "p99_s": float(np.percentile(values, 99)), "max_s": float(values.max()),
            "mean_s": float(values.mean())}


def plot_jitter_map(record: dict[str, Any], path) -> None:
    """One panel per model: probability of converging over (dt, jitter), the boundaries."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = record["maps"]
    fig, axes = plt.subplots(1, len(maps), figsize=(4.6 * len(maps), 4.2), dpi=120,
                             squeeze=False)
    dts = np.array(record["dts_s"]) * 1e3
    for ax, entry in zip(axes[0], maps, strict=True):
        rows = entry["rows"]
        jit = np.array([r["jitter_s"] for r in rows]) * 1e3
        grid = np.array([[c["converged_probability"] for c in r["cells"]] for r in rows])
        step_x = (dts[1] - dts[0]) if len(dts) > 1 else 1.0
        step_y = (jit[1] - jit[0]) if len(jit) > 1 else 1.0
        image = ax.imshow(grid, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="RdYlGn",
                          extent=(dts[0] - step_x / 2, dts[-1] + step_x / 2,
                                  jit[0] - step_y / 2, jit[-1] + step_y / 2))
        bx = [(r["boundary_dt_s"] * 1e3, r["jitter_s"] * 1e3) for r in rows
              if r["boundary_dt_s"] is not None]
        if bx:
            ax.plot(*zip(*bx), "k^", ms=5, label="MC boundary (P < 0.5)")
        lin = [(r["linear_constant_delay_critical_s"] * 1e3, r["jitter_s"] * 1e3) for r in rows
               if r.get("linear_constant_delay_critical_s") is not None]
        if lin:
            ax.plot(*zip(*lin), "bx", ms=6, label="linear, constant delay")
        ax.set_title(entry["model"])
        ax.set_xlabel(r"$\Delta t$ (ms)")
        ax.set_ylabel("jitter (ms)" if record["distribution"] != "empirical"
                      else "(measured latency histogram)")
        if bx or lin:
            ax.legend(fontsize=7, loc="upper right")
    fig.colorbar(image, ax=axes[0].tolist(), label="P(converged)")
    fig.suptitle(f"{record['case']}: jitter map ({record['distribution']} latency, "
                 f"{record['samples']} runs per cell)")
    fig.savefig(path)
    plt.close(fig)


__all__ = ["JitterMapConfig", "bag_latencies", "parse_range", "plot_jitter_map",
           "run_jitter_map"]
