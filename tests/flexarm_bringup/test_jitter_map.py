"""The offline jitter map (flexarm_bringup.jitter_map)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flexarm_bringup.cases import load_case
from flexarm_bringup.executors import LocalExecutor
from flexarm_bringup.jitter_map import JitterMapConfig, parse_range, plot_jitter_map, run_jitter_map
from flexarm_observer.boundary import DelaySampler, PointSpec, run_point

FIG8 = load_case("fig8")


def test_parse_range():
    assert parse_range("0:0.002:0.001", "x") == [0.0, 0.001, 0.002]
    assert parse_range("0.004", "x") == [0.004]
    for bad in ("0.002:0.001:0.001", "1:2", "-1:0:1"):
        with pytest.raises(ValueError):
            parse_range(bad, "x")


def test_models_and_samplers():
    config = JitterMapConfig("fig8", [0.004], [0.0, 0.001], models=["zoh", "delay:0.002"])
    assert config.sampler("zoh", 0.001) is None
    sampler = config.sampler("delay:0.002", 0.001)
    assert sampler.floor == 0.002 and sampler.jitter == 0.001
    assert config.rows("zoh") == [0.0] and config.rows("delay:0.002") == [0.0, 0.001]
    with pytest.raises(ValueError):
        JitterMapConfig("fig8", [0.004], [0.0], models=["later"])



def test_models_name_their_loop_variant():
    """``MODEL+VARIANT``: the actuation model's sampler, the variant per model, and a fixed
    delay's prediction horizon set to the model's delay."""
    config = JitterMapConfig("fig8", [0.004], [0.0, 0.001],
                             models=["on-arrival+instant_corrected",
                                     "delay:0.002+delay_compensated",
                                     "on-arrival"])
    assert config.sampler("on-arrival+instant_corrected", 0.001) == config.sampler(
        "on-arrival", 0.001)
    assert config.variant_of("on-arrival+instant_corrected") == "instant_corrected"
    assert config.variant_of("on-arrival") is None
    params = FIG8[1]
    assert config.controller_params_of("delay:0.002+delay_compensated",
                                       params).actuation_delay == 0.002
    assert config.controller_params_of("on-arrival+instant_corrected", params) == params
    with pytest.raises(ValueError, match="unknown loop variant"):
        JitterMapConfig("fig8", [0.004], [0.0], models=["on-arrival+later"])


@pytest.mark.slow
def test_instant_corrected_row_beside_the_standard_one():
    """One map, the same seeds: on arrival with 0 or 1 ms two-point jitter the standard loop
    diverges at 4 ms and the loop told the application instants converges; the latter has no
    linear constant-delay edge (no linear model)."""
    config = JitterMapConfig("fig8", [0.004], [0.001],
                             models=["on-arrival+standard", "on-arrival+instant_corrected"],
                             distribution="bernoulli", samples=1, duration=8.0)
    with LocalExecutor(2) as executor:
        record = run_jitter_map(config, executor)
    rows = {m["model"]: m["rows"][0] for m in record["maps"]}
    assert [m["variant"] for m in record["maps"]] == ["standard", "instant_corrected"]
    assert rows["on-arrival+standard"]["cells"][0]["converged_probability"] == 0.0
    assert rows["on-arrival+instant_corrected"]["cells"][0]["converged_probability"] == 1.0
    assert rows["on-arrival+instant_corrected"]["linear_constant_delay_critical_s"] is None
    json.dumps(record)


@pytest.mark.slow
def test_two_point_jitter_at_4_ms(tmp_path):
    """Fig 8 at 4 ms: a delay of 0 or 1 ms at random diverges on arrival; the same latency
    behind a fixed 1 ms actuation delay (always 1 ms then) converges, as without a delay."""
    config = JitterMapConfig("fig8", [0.004], [0.0, 0.001],
                             models=["zoh", "on-arrival", "delay:0.001"],
                             distribution="bernoulli", probability=0.5, samples=2, duration=8.0)
    with LocalExecutor(2) as executor:
        record = run_jitter_map(config, executor)
    maps = {m["model"]: m["rows"] for m in record["maps"]}
    assert record["runs"] == 1 + 2 * 2 + 2 * 2

    def probability(model, row):
        return maps[model][row]["cells"][0]["converged_probability"]

    assert probability("zoh", 0) == 1.0
    assert probability("on-arrival", 0) == 1.0  # no jitter: every delay 0
    assert probability("on-arrival", 1) == 0.0
    assert maps["on-arrival"][1]["boundary_dt_s"] == 0.004
    assert maps["on-arrival"][0]["boundary_dt_s"] is None
    assert probability("delay:0.001", 1) == 1.0
    # each cell is the fraction of its own seeds' runs
    for seed in (0, 1):
        spec = PointSpec(FIG8[0], 0.004, 8.0, controller_params=FIG8[1],
                         delays=config.sampler("on-arrival", 0.001),
                         seed=seed)
        assert not run_point(spec)["converged"]
    assert config.sampler("on-arrival", 0.001) == DelaySampler(
        "bernoulli", 0.0, 0.001, probability=0.5, quantum=1e-4)
    json.dumps(record)
    plot_jitter_map(record, tmp_path / "map.png")
    assert (tmp_path / "map.png").stat().st_size > 0


@pytest.mark.slow
def test_sweep_jitter_map_cli(tmp_path):
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "flexarm_bringup.cli", "sweep", "--case", "fig8", "--dt-range",
         "0.004:0.004:0.001", "--jitter-map", "--jitter-range", "0.001",
         "--distribution", "bernoulli", "--models", "on-arrival", "--samples", "1",
         "--duration", "4", "--out", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    cell = data["maps"][0]["rows"][0]["cells"][0]
    assert data["maps"][0]["model"] == "on-arrival" and cell["runs"] == 1
    assert cell["converged_probability"] == 0.0 and cell["diverged"] == 1
    assert (tmp_path / "jitter_map.png").is_file() and (tmp_path / "jitter_map.json").is_file()


def test_latencies_of_a_bag_are_its_command_latencies(tmp_path):
    """--latency-bag draws from the bag's own command latencies (plant receipt - stamp)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).with_name("test_bag_analysis.py")
    spec = importlib.util.spec_from_file_location("bag_analysis_cases", path)
    cases = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cases)

    from flexarm_bringup.bag_analysis import analyze
    from flexarm_bringup.jitter_map import bag_latencies

    bag = cases.good_bag(tmp_path)
    latencies = bag_latencies(bag)
    summary = analyze(bag, case="fig8")
    assert latencies.size == summary["latency_samples"]
    assert float(np.percentile(latencies, 99)) == pytest.approx(summary["latency_p99_s"])
