"""The observer's sample timing, without ROS: the realtime sample grid and its watchdog, the
lockstep answer rule, and the sample-period policy.

:class:`SampleGrid` (realtime). The samples are the measurements on the grid ``t_0 + k dt`` of
measurement stamps (plant time, on the plant's integration grid): each is sampled the moment it
arrives, so consecutive samples are exactly ``dt`` apart in plant time however the wall clock
and DDS jitter. :meth:`SampleGrid.tick`, called every sample period, is the watchdog: when the
plant has gone past a grid instant whose measurement never came, the newest measurement is
sampled with ``periods = k`` (``k - 1`` missed samples) and the grid restarts there (an
off-grid sample). A sample whose measurement is older than one period when it is taken counts
as late. Measurements are refused when they are stamped ahead of the clock by more than a
tolerance (no plant can measure the future: a forged or broken stamp would otherwise count
thousands of missed samples and mask every real measurement), or not after the newest one
(out of order). When no measurement has come for ``measurement_timeout`` the grid counts the
measurements as lost; the next one restarts the grid and asks for a resynchronisation
(:attr:`Sample.resync`) instead of a hold over the gap. The clock is injectable (integer ns).

:class:`LockstepAnswers` (lockstep): one sample per new measurement sequence; the same
sequence again gets the same answer again; older ones are ignored.

:class:`SamplePeriodPolicy`: the one check of a new ``sample_period``: the schema's range, a
lower bound of a few times the measured update cost, and the linear stability prediction
(an unstable period is accepted, with its predicted growth rate named).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from .config import sample_period_spec
from .loops import loop_for
from .stability import GROWTH_THRESHOLD, growth_rate, plant_linear_model, spectral_radius

#: Stamps within this of a grid instant are on it (ns).
GRID_TOLERANCE_NS = 1000


@dataclass(frozen=True)
class Measurement:
    """One tip measurement: its stamp (plant time, ns), sequence and tip position (m)."""

    stamp_ns: int
    sequence: int
    tip: tuple[float, float, float]


@dataclass(frozen=True)
class Sample:
    """A measurement to sample now.

    ``periods``: sample periods since the previous sample (``periods - 1`` missed);
    ``late``: the measurement was older than one period when taken; ``resync``: the
    measurements had been lost (the estimator should start again from this one);
    ``now_ns``: the clock when taken.
    """

    measurement: Measurement
    periods: int
    late: bool
    resync: bool
    now_ns: int


class SampleGrid:
    """The realtime sample grid and measurement watchdog; see the module docstring.

    Parameters
    ----------
    period_ns : int
        Sample period (ns).
    clock : callable
        Current time (ns) on the measurements' clock; default ``time.time_ns``.
    measurement_timeout_ns : int
        No measurement for this long (ns): the measurements are lost.
    future_tolerance_ns : int
        Stamps later than the clock by more than this (ns) are refused.
    history : int
        Recent measurements kept for the watchdog.
    """

    def __init__(self, period_ns: int, clock: Callable[[], int] = time.time_ns,
                 measurement_timeout_ns: int = 500_000_000,
                 future_tolerance_ns: int = 20_000_000, history: int = 64):
        self.clock = clock
        self.measurement_timeout_ns = int(measurement_timeout_ns)
        self.future_tolerance_ns = int(future_tolerance_ns)
        self._recent: deque[Measurement] = deque(maxlen=history)
        self._next_ns: int | None = None  # where the current sample interval ends
        self.set_period(period_ns)
        self.lost = False
        self.missed = 0
        self.late = 0
        self.counts = {"stale_ticks": 0, "off_grid_samples": 0, "future_stamps": 0,
                       "out_of_order": 0, "losses": 0}

    @property
    def period_ns(self) -> int:
        return self._period_ns

    def set_period(self, period_ns: int) -> None:
        """A new sample period (ns): the current interval keeps its own; the next ones use it."""
        if int(period_ns) <= 0:
            raise ValueError(f"period must be positive, got {period_ns!r} ns")
        self._period_ns = int(period_ns)

    def restart(self) -> None:
        """Forget the grid: the next measurement starts a new one (e.g. after a reset)."""
        self._next_ns = None
        self._recent.clear()
        self.lost = False

    def newest_age_ns(self) -> int | None:
        """Age (ns) of the newest measurement, or None if there is none."""
        return self.clock() - self._recent[-1].stamp_ns if self._recent else None

    def measurement(self, stamp_ns: int, sequence: int, tip) -> Sample | None:
        """A measurement arrived: the sample to take now, or None."""
        now = self.clock()
        if stamp_ns - now > self.future_tolerance_ns:
            self.counts["future_stamps"] += 1
            return None
        if self._recent and stamp_ns <= self._recent[-1].stamp_ns:
            self.counts["out_of_order"] += 1
            return None
        m = Measurement(int(stamp_ns), int(sequence), (float(tip[0]), float(tip[1]),
                                                       float(tip[2])))
        self._recent.append(m)
        if self.lost:  # back after a loss: a new grid from here, the estimator resynchronised
            self.lost = False
            self._next_ns = None
            return self._take(m, 1, now, resync=True)
        if self._next_ns is None:  # the first sample starts the grid
            return self._take(m, 1, now)
        j = self._grid_index(m.stamp_ns)
        return self._take(m, j, now) if j else None

    def tick(self) -> Sample | None:
        """Every sample period: the watchdog for a sample whose measurement did not come."""
        if self._next_ns is None or not self._recent:
            return None
        now = self.clock()
        newest = self._recent[-1]
        if now - newest.stamp_ns > self.measurement_timeout_ns:
            self.counts["stale_ticks"] += 1
            if not self.lost:
                self.lost = True
                self.counts["losses"] += 1
            return None
        if newest.stamp_ns - self._next_ns > self._measurement_gap():
            # the plant went past the next grid instant and that measurement never arrived
            # (lost, or sample_period not a multiple of the measurement period): the newest
            # measurement is sampled and the grid restarts at its stamp
            j = 1 + max(0, int(round((newest.stamp_ns - self._next_ns) / self._period_ns)))
            self.counts["off_grid_samples"] += 1
            return self._take(newest, j, now)
        return None

    def _grid_index(self, stamp: int) -> int:
        """``j >= 1`` when ``stamp`` is the grid instant ``next + (j - 1) dt`` (to 1 us), else 0.

        ``next`` is the instant the last sample's interval ends (its ``dt``: a new period takes
        effect from the next sample on, as in the offline loop).
        """
        assert self._next_ns is not None
        offset = stamp - self._next_ns
        if offset < -GRID_TOLERANCE_NS:
            return 0
        m, rest = divmod(max(offset, 0), self._period_ns)
        if rest <= GRID_TOLERANCE_NS:
            return m + 1
        if self._period_ns - rest <= GRID_TOLERANCE_NS:
            return m + 2
        return 0

    def _measurement_gap(self) -> int:
        if len(self._recent) < 2:
            return self._period_ns
        return max(1, self._recent[-1].stamp_ns - self._recent[-2].stamp_ns)

    def _take(self, m: Measurement, periods: int, now: int, resync: bool = False) -> Sample:
        if periods > 1:
            self.missed += periods - 1
        late = now - m.stamp_ns > self._period_ns
        if late:
            self.late += 1
        self._next_ns = m.stamp_ns + self._period_ns  # the grid goes on from this sample
        return Sample(m, periods, late, resync, now)


def reach_band(length: float, slide: float, deflection_fraction: float | None = None,
               margin: float = 1.05) -> tuple[float, float]:
    """The band of :func:`implausible_tip` (multiples of ``length + slide``) for an arm whose
    plant stops it when the tip deflection exceeds ``deflection_fraction`` times ``length``
    (default: :class:`flexarm_plant.simulator.DivergenceRule`'s): any tip the plant still
    integrates lies inside it, so the observer never refuses a measurement the plant publishes
    before the plant itself calls the arm diverged."""
    if deflection_fraction is None:
        from flexarm_plant.simulator import DivergenceRule

        deflection_fraction = DivergenceRule.deflection_fraction
    reach = length + slide
    return 0.5, margin * math.hypot(1.0, deflection_fraction * length / reach)


def implausible_tip(tip, reach: float, band: tuple[float, float] = (0.5, 1.5)) -> str | None:
    """Why a measured tip position (m) cannot be the arm's, or None.

    ``reach`` (m): the beam length plus the slide, the tip's distance from the joints when
    undeflected. A tip outside ``band`` times it (or not finite) is far from anything the arm
    can reach (:func:`reach_band` gives the band of an arm and its divergence rule).
    """
    try:
        x, y, z = (float(v) for v in tip)
    except (TypeError, ValueError):
        return f"tip position must be 3 numbers, got {tip!r}"
    if not all(math.isfinite(v) for v in (x, y, z)):
        return f"tip position is not finite: {(x, y, z)!r}"
    r = math.sqrt(x * x + y * y + z * z)
    if not band[0] * reach <= r <= band[1] * reach:
        return (f"tip position {r:.4g} m from the joints is far outside the arm's reach "
                f"{reach:.4g} m")
    return None


class PlantLink:
    """The observer's side of the start handshake and the plant watchdog (no ROS).

    ``on_plant_state`` reads each ``plant_state``: a WAITING state with a new session asks
    for an initialisation (``'start'`` at plant time 0: the case's initial estimate;
    ``'measured'`` later: from the measured tip), the same session still WAITING after
    ``republish_ns`` asks to publish the ready message again (``'republish'``). ``contact``
    records any sign of the plant (a state or a measurement); :meth:`plant_lost` is true when
    there has been none for ``timeout_ns`` since the first one.
    """

    START, MEASURED, REPUBLISH = "start", "measured", "republish"

    def __init__(self, clock: Callable[[], int] = time.monotonic_ns,
                 timeout_ns: int = 1_000_000_000, republish_ns: int = 500_000_000):
        self.clock = clock
        self.timeout_ns = int(timeout_ns)
        self.republish_ns = int(republish_ns)
        self.session = 0
        self._ready_ns: int | None = None
        self._contact_ns: int | None = None
        self.lost = False
        self.stopped = False

    def contact(self) -> None:
        self._contact_ns = self.clock()

    def on_plant_state(self, waiting: bool, session: int, plant_time: float,
                       stopped: bool = False) -> str | None:
        """Read one plant state; ``stopped``: the plant says it has stopped on purpose (holding
        at its stop time, diverged, faulted), so its silence from then on is no loss."""
        self.contact()
        self.stopped = stopped
        if not waiting or session == 0:
            return None
        if session != self.session:
            self.session = int(session)
            self._ready_ns = self.clock()
            self.lost = False
            return self.START if plant_time == 0.0 else self.MEASURED
        if self._ready_ns is not None and self.clock() - self._ready_ns >= self.republish_ns:
            self._ready_ns = self.clock()
            return self.REPUBLISH
        return None

    def plant_lost(self) -> bool:
        """True once no state or measurement has come for ``timeout_ns`` unless the plant said
        it stopped (latched until :meth:`recover`, e.g. on a new session)."""
        if not self.lost and not self.stopped and self._contact_ns is not None:
            self.lost = self.clock() - self._contact_ns > self.timeout_ns
        return self.lost

    def recover(self) -> None:
        self.lost = False


class LockstepAnswers:
    """Lockstep: which measurement sequences to sample, answer again, or ignore."""

    SAMPLE, RESEND, IGNORE = "sample", "resend", "ignore"

    def __init__(self) -> None:
        self.answered: int | None = None

    def classify(self, sequence: int) -> str:
        if self.answered is not None and sequence <= self.answered:
            return self.RESEND if sequence == self.answered else self.IGNORE
        return self.SAMPLE

    def answer(self, sequence: int) -> None:
        self.answered = int(sequence)

    def restart(self) -> None:
        self.answered = None


@dataclass(frozen=True)
class PeriodVerdict:
    """Outcome of :meth:`SamplePeriodPolicy.check`: ``refused`` (the reason) or accepted with
    ``note`` (the stability prediction, worded) and ``growth_rate`` (1/s, None if unknown)."""

    value: float
    refused: str | None
    note: str
    growth_rate: float | None = None

    @property
    def unstable(self) -> bool:
        return self.growth_rate is not None and self.growth_rate > GROWTH_THRESHOLD


class SamplePeriodPolicy:
    """The one check of a sample period (s) for a running observer.

    Parameters
    ----------
    design : ControllerDesign
    update_cost : float
        Measured wall time (s) of one controller update (``controller.measure_update_cost``).
    factor : float
        Periods below ``factor * update_cost`` are refused: the observer could not keep up.
    """

    def __init__(self, design, update_cost: float, factor: float = 4.0):
        self.design = design
        self.update_cost = float(update_cost)
        self.minimum = factor * self.update_cost
        self._plant: Any = None

    def check(self, value) -> PeriodVerdict:
        try:
            value = sample_period_spec().validate(value)
        except ValueError as error:
            return PeriodVerdict(math.nan, str(error), "")
        if value < self.minimum:
            return PeriodVerdict(value, (
                f"sample_period: {value:g} s is below {self.minimum:.3g} s, a few times the "
                f"measured update cost {self.update_cost * 1e6:.0f} us"), "")
        rate = self.predicted_growth_rate(value)
        if rate is None:
            return PeriodVerdict(value, None, "no linear stability prediction for this loop")
        words = "unstable" if rate > GROWTH_THRESHOLD else "stable"
        return PeriodVerdict(value, None, (
            f"linearised loop predicted {words} at {value:g} s: growth rate {rate:.3g} 1/s "
            f"(threshold {GROWTH_THRESHOLD:g} 1/s)"), rate)

    def predicted_growth_rate(self, dt: float) -> float | None:
        """``ln(rho) / dt`` (1/s) of the linearised sampled loop, or None for loops without
        a linear analysis (:meth:`~.loops.LoopSpec.loop_matrix`)."""
        spec = loop_for(self.design.params.variant)
        if spec.predictive:
            return None
        if self._plant is None:
            self._plant = plant_linear_model(self.design)
        rho = spectral_radius(self._plant, self.design, dt, spec.variant)[0]
        return growth_rate(rho, dt)


def check_parameter_changes(changes: Iterable[tuple[str, object]], policy: SamplePeriodPolicy,
                            schema) -> tuple[str | None, PeriodVerdict | None]:
    """The observer's parameter-callback check of ``(name, value)`` changes.

    ``sample_period`` goes through ``policy``; the other names of ``schema`` (the node's own
    runtime parameters) through their specs; other names are left to the node's descriptors
    (read-only ones are refused there). Returns ``(reason refused or None, the accepted
    sample period's verdict or None)``.
    """
    period = None
    for name, value in changes:
        if name == "sample_period":
            verdict = policy.check(value)
            if verdict.refused:
                return verdict.refused, None
            period = verdict
        elif name in schema:
            try:
                schema[name].validate(value)
            except ValueError as error:
                return str(error), None
    return None, period
