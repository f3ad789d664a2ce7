"""Wall-clock stepping of the realtime plant: which integration steps are due, on an absolute grid.

No ROS. The realtime plant integrates on a fixed grid of ``step`` seconds whose instants are
``epoch + k * step`` of the wall clock (absolute deadlines, never relative sleeps, so waking up
late does not shift the grid). Each time the node wakes up (a timer tick, a command's arrival)
it asks :meth:`RealtimeStepper.take` how many steps are due and integrates that many:

* on time, one step is due per tick;
* a tick that comes late finds several due: all are integrated at once (a *catch-up*); the
  steps beyond the first count as late, and the largest catch-up is kept;
* beyond ``max_catch_up`` due steps (a long stall of the process), the surplus is *skipped*:
  the epoch moves forward by the skipped steps, so plant time falls behind the wall clock by
  exactly that much instead of the integration racing to catch up. Each such wake-up counts
  as an overrun.

Stamps: the wall-clock stamp of plant grid point ``k`` is ``epoch + k * step`` with the epoch
in force, so stamps stay close to the wall clock and the plant's clock is
``plant time = wall time - epoch``.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class RealtimeStepper:
    """The realtime plant's absolute step schedule; see the module docstring.

    Parameters
    ----------
    step_ns : int
        Grid step (ns), > 0.
    clock : callable, optional
        Wall clock returning integer nanoseconds (default :func:`time.time_ns`); tests inject
        a fake one.
    max_catch_up : int, optional
        Most steps integrated in one wake-up; the surplus is skipped. None: no limit.

    Attributes
    ----------
    steps : int
        Grid steps handed out since :meth:`start` (the plant's grid index).
    epoch_ns : int
        Wall time (ns) of plant time 0 (moved forward by skipped steps).
    counts : dict
        ``late_steps`` (steps handed out beyond the first of a wake-up: integrated after
        their deadline), ``max_catch_up_steps`` (most steps handed out at one wake-up, when
        > 1), ``overruns`` (wake-ups that skipped steps) and ``skipped_steps``.
    """

    def __init__(self, step_ns: int, clock: Callable[[], int] = time.time_ns,
                 max_catch_up: int | None = None):
        step_ns = int(step_ns)
        if step_ns <= 0:
            raise ValueError(f"step_ns must be positive, got {step_ns!r}")
        if max_catch_up is not None and int(max_catch_up) < 1:
            raise ValueError(f"max_catch_up must be >= 1 or None, got {max_catch_up!r}")
        self.step_ns = step_ns
        self.clock = clock
        self.max_catch_up = None if max_catch_up is None else int(max_catch_up)
        self.started = False
        self.epoch_ns = 0
        self.steps = 0
        self.counts = {"late_steps": 0, "max_catch_up_steps": 0, "overruns": 0,
                       "skipped_steps": 0}

    def start(self, now_ns: int | None = None) -> int:
        """Plant time 0 is now (or ``now_ns``); returns the epoch (ns)."""
        self.epoch_ns = self.clock() if now_ns is None else int(now_ns)
        self.steps = 0
        self.started = True
        return self.epoch_ns

    def resume_at(self, steps: int, now_ns: int | None = None) -> None:
        """Continue with grid index ``steps`` due now (a restart of the stepping: the epoch is
        moved so that the next step falls one step from now)."""
        now = self.clock() if now_ns is None else int(now_ns)
        self.steps = int(steps)
        self.epoch_ns = now - self.steps * self.step_ns
        self.started = True

    def due(self, now_ns: int | None = None) -> int:
        """Steps due at wall time ``now_ns`` (default: the clock) and not yet handed out."""
        if not self.started:
            return 0
        now = self.clock() if now_ns is None else int(now_ns)
        return max(0, (now - self.epoch_ns) // self.step_ns - self.steps)

    def take(self, now_ns: int | None = None) -> int:
        """Hand out the steps due now (counted as described in the module docstring)."""
        steps = self.due(now_ns)
        if steps <= 0:
            return 0
        limit = self.max_catch_up
        if limit is not None and steps > limit:
            skipped = steps - limit
            self.epoch_ns += skipped * self.step_ns
            self.counts["overruns"] += 1
            self.counts["skipped_steps"] += skipped
            steps = limit
        if steps > 1:
            self.counts["late_steps"] += steps - 1
            self.counts["max_catch_up_steps"] = max(self.counts["max_catch_up_steps"], steps)
        self.steps += steps
        return steps

    def next_deadline(self) -> int:
        """Wall time (ns) at which the next step falls due."""
        return self.epoch_ns + (self.steps + 1) * self.step_ns

    def stamp_ns(self, steps: int | None = None) -> int:
        """Wall-clock stamp (ns) of grid point ``steps`` (default: the current one)."""
        return self.epoch_ns + (self.steps if steps is None else int(steps)) * self.step_ns

    def plant_ns(self, wall_ns: int) -> int:
        """Plant time (ns) of wall time ``wall_ns``."""
        return int(wall_ns) - self.epoch_ns
