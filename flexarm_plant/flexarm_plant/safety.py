"""The plant's safety rules: the command watchdog, plausible input, and the brake. No ROS.

* :class:`CommandWatchdog`: a realtime plant that has received no valid command for
  ``timeout`` seconds of plant time is no longer controlled: it brakes and faults.
* :class:`InputLimits`: a command is screened before it reaches the simulator: accelerations
  beyond the joint limit are clamped (and counted), a due time outside
  ``[now - max_lateness, now + actuation_delay + due_margin]`` is refused.
* :class:`PublishedMeasurements`: a command must answer a measurement this plant published
  (its sequence and stamp), which also tells the plant time of the sample it was computed for.
* :func:`brake_command`: the safe action, joint accelerations that bring both joint rates to
  zero with a bounded deceleration (the joints are driven by their accelerations, eq 84, so a
  held ``u = -rate / h`` stops a joint within one step ``h`` exactly).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

#: The shortest default watchdog timeout (s). This 2-core VM stalls a process for 10-25 ms a
#: few times a minute even at SCHED_FIFO priority (a 1 kHz run faulted on an 18 ms stall with
#: the bare 15 ms rule), while a held command takes 0.39 s (observer stopped) to 0.94 s
#: (observer killed) to diverge Fig 8 at 4 ms: 50 ms brakes the arm well before either.
WATCHDOG_FLOOR = 0.05


def default_watchdog_timeout(actuation_delay: float, sample_period: float,
                             periods: float = 3.0, floor: float = WATCHDOG_FLOOR) -> float:
    """The watchdog timeout (s) when none is configured: the actuation delay plus ``periods``
    sample periods (a command is due every period; its effect comes ``actuation_delay`` late),
    and at least ``floor``."""
    return max(float(actuation_delay) + periods * float(sample_period), float(floor))


class CommandWatchdog:
    """Expires when no valid command has come for ``timeout`` seconds (plant time).

    Parameters
    ----------
    timeout : float
        Seconds (> 0).
    """

    def __init__(self, timeout: float):
        self.timeout = self._checked(timeout)
        self.first_timeout = self.timeout
        self.armed = False
        self.fed = False
        self.last = 0.0
        self.expiries = 0

    @staticmethod
    def _checked(timeout: float) -> float:
        timeout = float(timeout)
        if not (math.isfinite(timeout) and timeout > 0.0):
            raise ValueError(f"watchdog timeout must be positive, got {timeout!r}")
        return timeout

    def arm(self, t: float, timeout: float | None = None,
            first_timeout: float | None = None) -> None:
        """Start watching at plant time ``t``, with a new ``timeout`` (s) if given; the first
        command is due within ``first_timeout`` (default: the timeout) of ``t``."""
        if timeout is not None:
            self.timeout = self._checked(timeout)
        self.first_timeout = (self.timeout if first_timeout is None
                              else max(self.timeout, self._checked(first_timeout)))
        self.armed = True
        self.fed = False
        self.last = float(t)

    def disarm(self) -> None:
        self.armed = False

    def feed(self, t: float) -> None:
        """A valid command arrived at plant time ``t``."""
        self.last = max(self.last, float(t))
        self.fed = True

    def silence(self, t: float) -> float:
        """Seconds since the last valid command (or the arming) at plant time ``t``."""
        return float(t) - self.last

    def expired(self, t: float) -> bool:
        """True once (then disarmed) when ``t`` is more than the timeout after the last feed."""
        limit = self.timeout if self.fed else self.first_timeout
        if self.armed and self.silence(t) > limit:
            self.armed = False
            self.expiries += 1
            return True
        return False


@dataclass(frozen=True)
class Screened:
    """The outcome of :meth:`InputLimits.screen`: the accelerations to submit (rad/s^2),
    whether they were clamped, and the reason for refusing the command (None: accepted)."""

    u: tuple[float, float]
    clamped: bool = False
    refused: str | None = None


@dataclass(frozen=True)
class InputLimits:
    """What a plausible command is.

    Parameters
    ----------
    acceleration_limit : float
        Largest joint acceleration magnitude (rad/s^2); beyond it a command is clamped.
    actuation_delay : float
        The plant's actuation delay (s): no command is due later than this after now.
    due_margin : float
        Tolerance (s) on that bound (clock granularity, the grid).
    max_lateness : float
        A command whose due time passed more than this (s) ago is stale and refused.
    """

    acceleration_limit: float = 5000.0
    actuation_delay: float = 0.0
    due_margin: float = 0.002
    max_lateness: float = math.inf

    def screen(self, u, due: float, now: float) -> Screened:
        """Screen the command ``u`` due at plant time ``due`` (s), received at ``now`` (s)."""
        a, b = float(u[0]), float(u[1])
        if not (math.isfinite(a) and math.isfinite(b)):
            return Screened((a, b), refused="non-finite acceleration")
        if not math.isfinite(due):
            return Screened((a, b), refused="non-finite due time")
        if due > now + self.actuation_delay + self.due_margin:
            return Screened((a, b), refused=(
                f"due {due - now:.4g} s ahead, beyond the actuation delay "
                f"{self.actuation_delay:g} s"))
        if due < now - self.max_lateness:
            return Screened((a, b), refused=f"stale: due {now - due:.4g} s ago")
        limit = self.acceleration_limit
        ca, cb = max(-limit, min(limit, a)), max(-limit, min(limit, b))
        return Screened((ca, cb), clamped=(ca, cb) != (a, b))


def brake_command(theta_dot: float, phi_dot: float, deceleration: float,
                  step: float) -> tuple[float, float]:
    """Joint accelerations (rad/s^2) that reduce both joint rates towards zero over a step of
    ``step`` seconds, never exceeding ``deceleration`` in magnitude and never overshooting."""
    if step <= 0.0:
        return (0.0, 0.0)

    def one(rate: float) -> float:
        return -max(-deceleration, min(deceleration, rate / step))

    return (one(float(theta_dot)), one(float(phi_dot)))


class PublishedMeasurements:
    """The measurements a plant published lately: sequence -> (stamp, plant time).

    Parameters
    ----------
    capacity : int
        How many of the newest are remembered (a command answering an older one is refused).
    """

    def __init__(self, capacity: int = 4096):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self._items: OrderedDict[int, tuple[int, int]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def add(self, sequence: int, stamp_ns: int, plant_ns: int) -> None:
        """Measurement ``sequence`` went out with ``stamp_ns`` at plant time ``plant_ns``."""
        self._items[int(sequence)] = (int(stamp_ns), int(plant_ns))
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def clear(self) -> None:
        self._items.clear()

    def plant_ns(self, sequence: int, stamp_ns: int) -> int | None:
        """Plant time (ns) of measurement ``sequence`` if it went out with ``stamp_ns``, else
        None (not published by this plant, forged, or too old)."""
        known = self._items.get(int(sequence))
        if known is None or known[0] != int(stamp_ns):
            return None
        return known[1]
