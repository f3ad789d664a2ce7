"""The absolute schedule and the loop figures, on a fake clock; the command end to end, briefly."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from flexarm_bringup.bench_loop import AbsoluteSchedule, loop_statistics


class FakeTime:
    """A clock that advances only when slept on, or by ``stall``."""

    def __init__(self, t: float = 10.0):
        self.t = t
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.sleeps.append(seconds)
        self.t += seconds


def test_schedule_sleeps_to_absolute_deadlines():
    fake = FakeTime()
    schedule = AbsoluteSchedule(0.001, clock=fake.clock, sleep=fake.sleep, start=10.0)
    ticks = []
    for _ in range(5):
        tick = schedule.next()
        ticks.append(tick)
        fake.t += 0.0003  # the work of one sample
    assert [t.index for t in ticks] == [0, 1, 2, 3, 4]
    assert [t.deadline for t in ticks] == pytest.approx([10.0, 10.001, 10.002, 10.003, 10.004])
    assert [t.woke for t in ticks] == pytest.approx([t.deadline for t in ticks])
    # the work does not accumulate: each sleep is the rest of the period
    assert fake.sleeps == pytest.approx([0.0007] * 4)  # tick 0 is due at once
    assert schedule.overruns == 0 and schedule.missed == 0


def test_schedule_skips_missed_deadlines_instead_of_bunching():
    fake = FakeTime()
    schedule = AbsoluteSchedule(0.001, clock=fake.clock, sleep=fake.sleep, start=10.0)
    schedule.next()  # tick 0 at 10.000
    fake.t += 0.0035  # a stall: deadline 1 (10.001) passed 2.5 periods ago
    tick = schedule.next()
    # the deadlines a whole period or more behind (1, 2) are skipped; 3 runs at once, late
    assert tick.index == 3 and tick.skipped == 2
    assert tick.deadline == pytest.approx(10.003)
    assert tick.woke == pytest.approx(10.0035)
    assert schedule.overruns == 1 and schedule.missed == 2
    fake.t += 0.0004
    on_time = schedule.next()  # back on the grid
    assert on_time.index == 4 and on_time.skipped == 0
    assert on_time.woke == pytest.approx(10.004)
    with pytest.raises(ValueError):
        AbsoluteSchedule(0.0)


def test_loop_statistics_counts_missed_samples_and_latency():
    dt = 0.001
    times = [0.000, 0.001, 0.002, 0.005, 0.006]  # ticks 3 and 4 missing
    replies = {0: 0.0004, 1: 0.0016, 3: 0.0052, 4: 0.0065}
    inferred = loop_statistics(dt, times, replies)
    assert inferred["missed_samples"] == 2
    assert inferred["overruns"] == 1
    assert inferred["lost_replies"] == 1
    assert inferred["samples"] == 5
    assert inferred["latency_max_s"] == pytest.approx(0.0006)
    assert inferred["period_error_max_s"] == pytest.approx(0.002)
    # a schedule of 9 ticks that sampled 5 of them (a late start, two skipped, two at the end)
    scheduled = loop_statistics(dt, times, replies, ticks=9, overruns=2)
    assert scheduled["missed_samples"] == 4 and scheduled["overruns"] == 2


def test_bench_loop_command_reports_both_variants(ros_env):
    done = subprocess.run(
        [sys.executable, "-m", "flexarm_bringup.cli", "bench", "loop", "--dt", "0.002",
         "--duration", "1", "--json"], env=ros_env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    # 1 s at 2 ms: the timer publishes 500 samples (late ticks delay it); the schedule has
    # 500 ticks and skips a tick only on an overrun, which it counts
    assert result["timer"]["samples"] == 500
    absolute = result["absolute"]
    assert 0 < absolute["samples"] <= 500
    assert (absolute["overruns"] == 0) == (absolute["missed_samples"] == 0)
    for variant in ("timer", "absolute"):
        figures = result[variant]
        for name in ("period_error_p99_s", "latency_p99_s"):
            assert figures[name] is not None and figures[name] >= 0
        assert 0 <= figures["lost_replies"] < figures["samples"]
