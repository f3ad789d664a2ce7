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
