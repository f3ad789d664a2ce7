"""The realtime plant's absolute step schedule against a fake wall clock."""

from __future__ import annotations

import pytest

from flexarm_plant.realtime import RealtimeStepper

MS = 1_000_000


class FakeClock:
    def __init__(self, now: int = 5_000 * MS):
        self.now = now

    def __call__(self) -> int:
        return self.now


def test_on_time_ticks_hand_out_one_step_each_on_an_absolute_grid():
    clock = FakeClock()
    stepper = RealtimeStepper(MS, clock)
    assert stepper.take() == 0  # not started
    epoch = stepper.start()
    assert epoch == clock.now and stepper.next_deadline() == epoch + MS
    for k in range(1, 101):
        clock.now = epoch + k * MS + 30_000  # each tick 30 us after its instant
        assert stepper.take() == 1
        assert stepper.stamp_ns() == epoch + k * MS  # the grid, not the tick times
    assert stepper.take() == 0  # nothing more due at the same instant
    assert stepper.counts == {"late_steps": 0, "max_catch_up_steps": 0, "overruns": 0,
                              "skipped_steps": 0}
    assert stepper.plant_ns(clock.now) == 100 * MS + 30_000


def test_a_late_tick_catches_up_and_the_grid_does_not_drift():
    clock = FakeClock()
    stepper = RealtimeStepper(MS, clock)
    epoch = stepper.start()
    clock.now = epoch + 1 * MS
    assert stepper.take() == 1
    clock.now = epoch + 5 * MS + 999_999  # a 4.999 ms stall: 4 steps due
    assert stepper.due() == 4 and stepper.take() == 4
    assert stepper.counts["late_steps"] == 3 and stepper.counts["max_catch_up_steps"] == 4
    clock.now = epoch + 6 * MS  # the next deadline is still on the original grid
    assert stepper.next_deadline() == epoch + 6 * MS and stepper.take() == 1
    clock.now = epoch + 8 * MS
    assert stepper.take() == 2
    assert stepper.counts["late_steps"] == 4 and stepper.counts["max_catch_up_steps"] == 4
    assert stepper.steps == 8 and stepper.counts["overruns"] == 0


def test_a_stall_beyond_the_catch_up_limit_skips_the_surplus_and_counts_an_overrun():
    clock = FakeClock()
    stepper = RealtimeStepper(MS, clock, max_catch_up=10)
    epoch = stepper.start()
    clock.now = epoch + 250 * MS + 400_000  # a 250 ms stall
    assert stepper.take() == 10
    assert stepper.counts == {"late_steps": 9, "max_catch_up_steps": 10, "overruns": 1,
                              "skipped_steps": 240}
    assert stepper.epoch_ns == epoch + 240 * MS  # plant time now 240 ms behind the wall
    assert stepper.plant_ns(clock.now) == 10 * MS + 400_000
    assert stepper.stamp_ns() == epoch + 250 * MS  # stamps stay on the wall clock
    clock.now = epoch + 251 * MS
    assert stepper.take() == 1 and stepper.counts["overruns"] == 1


def test_a_clock_that_goes_back_hands_out_nothing():
    clock = FakeClock()
    stepper = RealtimeStepper(MS, clock)
    epoch = stepper.start()
    clock.now = epoch + 3 * MS
    assert stepper.take() == 3
    clock.now = epoch + 1 * MS
    assert stepper.due() == 0 and stepper.take() == 0 and stepper.steps == 3


def test_resume_puts_the_next_step_one_step_from_now():
    clock = FakeClock()
    stepper = RealtimeStepper(2 * MS, clock)
    stepper.resume_at(40)
    assert stepper.steps == 40 and stepper.take() == 0
    clock.now += 2 * MS
    assert stepper.take() == 1 and stepper.steps == 41


def test_invalid_arguments():
    with pytest.raises(ValueError):
        RealtimeStepper(0)
    with pytest.raises(ValueError):
        RealtimeStepper(MS, max_catch_up=0)
