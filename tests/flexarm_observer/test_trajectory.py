"""The one trajectory type: summary, one-record-per-instant rule, loop timing, CSV, title."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from flexarm_observer.trajectory import (
    CSV_COLUMNS,
    LoopTiming,
    Trajectory,
    commands_in_force,
    one_per_instant,
    settling_time,
)

TARGET = (0.25, 0.5)


def _trajectory(t, theta_tip, phi_tip, **kwargs) -> Trajectory:
    k = len(t)
    tip = np.column_stack([np.cos(theta_tip), np.sin(theta_tip), np.zeros(k)])
    base = dict(case="figX", sample_period=0.01, t=np.asarray(t, float),
                theta=np.asarray(theta_tip, float), phi=np.asarray(phi_tip, float),
                theta_dot=np.zeros(k), phi_dot=np.zeros(k), theta_tip=np.asarray(theta_tip, float),
                phi_tip=np.asarray(phi_tip, float), tip=tip, mode=np.zeros(k, dtype=np.int8),
                u=np.zeros((k, 2)), target=np.array([1.0, 0.0, 0.0]), target_angles=TARGET,
                samples=k, wall_time_s=1.5)
    base.update(kwargs)
    return Trajectory(**base)


def _decaying(duration: float = 8.0):
    t = np.arange(0.0, duration, 0.01)
    err = math.radians(1.0) * np.exp(-t)
    return t, TARGET[0] + err, np.full_like(t, TARGET[1])


def test_summary_has_the_simulate_fields_and_the_settling_time():
    t, theta, phi = _decaying()
    summary = _trajectory(t, theta, phi).summarize()
    assert list(summary) == ["case", "sample_period_s", "converged", "diverged",
                             "settling_time_s", "switch_time_s", "final_tip_error_m",
                             "final_state", "samples", "wall_time_s"]
    # 1 deg * exp(-t) leaves the 0.1 deg band at t = ln 10
    assert summary["settling_time_s"] == pytest.approx(math.log(10.0), abs=1e-4)
    assert summary["converged"] is True and summary["diverged"] is False
    assert summary["settling_time_s"] == settling_time(t, theta, phi, TARGET)
    assert summary["final_state"]["theta"] == pytest.approx(theta[-1])
    want = math.dist((math.cos(theta[-1]), math.sin(theta[-1]), 0.0), (1.0, 0.0, 0.0))
    assert summary["final_tip_error_m"] == pytest.approx(want)


def test_converged_needs_the_band_to_hold_to_the_end():
    t, theta, phi = _decaying()
    theta = theta.copy()
    theta[-1] = TARGET[0] + math.radians(0.2)  # leaves the band at the very end
    summary = _trajectory(t, theta, phi).summarize()
    assert summary["converged"] is False and summary["settling_time_s"] is None


def test_diverged_or_unknown_target_gives_no_settling():
    t, theta, phi = _decaying()
    assert _trajectory(t, theta, phi, diverged=True).summarize()["settling_time_s"] is None
    unknown = _trajectory(t, theta, phi, target=None, target_angles=None).summarize()
    assert unknown["converged"] is None and unknown["final_tip_error_m"] is None
    assert unknown["final_state"] is not None


def test_one_record_per_instant_keeps_the_first_of_each_stamp():
    stamps = np.array([0, 10, 10, 20, 15, 30, 30])
    assert one_per_instant(stamps).tolist() == [0, 1, 3, 5]


def test_commands_in_force_are_the_latest_at_or_before_each_sample():
    mode, u = commands_in_force(np.array([0, 5, 10, 15]), np.array([10, 0]), np.array([1, 0]),
                                np.array([[2.0, 3.0], [1.0, 1.0]]))
    assert mode.tolist() == [0, 0, 1, 1]
    assert u.tolist() == [[1.0, 1.0], [1.0, 1.0], [2.0, 3.0], [2.0, 3.0]]
    before, held = commands_in_force(np.array([0, 5]), np.array([7]), np.array([1]),
                                     np.array([[4.0, 4.0]]))
    assert before.tolist() == [0, 0] and held.tolist() == [[0.0, 0.0], [0.0, 0.0]]


def test_loop_timing_counts_periods_latency_missed_and_late():
    ms = 1_000_000
    # commands 0..4 at 0, 4, 8, 16 (one sample missed), 20 ms; dt 4 ms; 3 is missing
    seq = np.array([0, 1, 2, 4, 5])
    stamp = np.array([0, 4, 8, 16, 20]) * ms
    timing = LoopTiming.from_commands(
        seq, stamp, stamp, np.full(5, 0.004),
        applied_sequence=np.array([0, 0, 1, 2, 2, 4, 5]),
        applied_received_ns=np.array([0, 1, 5, 14, 14, 17, 21]) * ms,
        missed_samples=1, late_samples=0)
    summary = timing.summary()
    # pairs with consecutive sequence: (0,1), (1,2), (4,5): periods 4, 4, 4 ms
    assert summary["periods"] == 3
    assert summary["period_p50_s"] == pytest.approx(0.004)
    # latencies: seq 0 arrives at 1 ms (the record with 0 received is no arrival), 1: 1 ms,
    # 2: 6 ms (late: above dt), 4: 1 ms, 5: 1 ms
    assert summary["latencies"] == summary["latency_samples"] == 5
    assert summary["latency_max_s"] == pytest.approx(0.006)
    assert summary["late_samples_from_latency"] == 1
    assert summary["missed_samples"] == 1 and summary["late_samples"] == 0
    # the gap 8 -> 16 ms is between sequences 2 and 4: not a period, so nothing missed there
    assert summary["missed_samples_from_periods"] == 0
    gap = LoopTiming.from_commands(np.array([0, 1]), np.array([0, 12]) * ms,
                                   np.array([0, 12]) * ms, np.full(2, 0.004)).summary()
    assert gap["missed_samples_from_periods"] == 2


def test_a_run_with_timing_summarises_it_too():
    t, theta, phi = _decaying(3.0)
    timing = LoopTiming.from_commands(np.arange(3), np.arange(3) * 10_000_000,
                                      np.arange(3) * 10_000_000, np.full(3, 0.01))
    summary = _trajectory(t, theta, phi, timing=timing).summarize()
    for key in ("period_p50_s", "period_p99_s", "latency_p50_s", "latency_p99_s",
                "missed_samples", "late_samples", "sample_period_changes"):
        assert key in summary
    assert summary["latency_p50_s"] is None  # no applied commands given


def test_csv_has_the_simulate_columns_and_status_when_known(tmp_path):
    t, theta, phi = _decaying(0.05)
    path = _trajectory(t, theta, phi).write_csv(tmp_path / "a.csv")
    rows = list(csv.reader(path.open()))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == len(t) + 1
    assert float(rows[1][3]) == pytest.approx(math.degrees(theta[0]))
    status = _trajectory(t, theta, phi, status=np.zeros(len(t), dtype=int))
    rows = list(csv.reader(status.write_csv(tmp_path / "b.csv").open()))
    assert rows[0][-1] == "status" and rows[1][-1] == "0"


def test_the_title_names_the_source_once():
    t, theta, phi = _decaying(0.05)
    traj = _trajectory(t, theta, phi, source="bag run-fig8")
    assert traj.title().count("run-fig8") == 1
    assert traj.title("fig12 (estimator_closed)").startswith("fig12 (estimator_closed):")


def test_window_cuts_every_series():
    t, theta, phi = _decaying(1.0)
    cut = _trajectory(t, theta, phi).window(0.5)
    assert cut.t[-1] == pytest.approx(0.5) and len(cut.tip) == len(cut.t) == len(cut.u)
