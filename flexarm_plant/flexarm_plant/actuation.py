"""Actuation models: when a joint command takes effect on the plant. No ROS.

An actuation model answers one question: given the sample instant ``t_k`` a command was
computed for (its measurement's stamp), the instant it arrived (if it travelled over a link)
and its sequence number, at which plant time (s) does it take effect? The
:class:`~flexarm_plant.simulator.PlantSimulator` asks it for every submitted command, so the
offline loop, the lockstep node and the realtime node share one definition.

======================  =======================  ====================================
model                   due time                 used by
======================  =======================  ====================================
:class:`ZeroOrderHold`  ``t_k``                  the paper's loop: offline, lockstep
:class:`FixedDelay`     ``t_k + delay``          realtime (``actuation_delay``)
:class:`OnArrival`      arrival time             realtime with ``actuation_delay = 0``
:class:`Replayed`       ``times[sequence]``      the offline twin of a DDS run
:class:`RandomDelay`    ``t_k + a drawn delay``  offline Monte-Carlo of link jitter
======================  =======================  ====================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ActuationModel(Protocol):
    """When a command computed for the sample at ``sample_time`` takes effect."""

    name: str

    def due(self, sample_time: float, arrival_time: float | None, sequence: int) -> float:
        """Plant time (s) at which the command computed for the sample at ``sample_time``
        takes effect."""
        ...


def _finite_time(value: float, what: str) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return value


class ZeroOrderHold:
    """The command acts from its own sample instant ``t_k`` (the paper's sampled loop, eq 84)."""

    name = "zoh"

    def due(self, sample_time: float, arrival_time: float | None, sequence: int) -> float:
        return _finite_time(sample_time, "sample_time")

    def __repr__(self) -> str:
        return "ZeroOrderHold()"


class FixedDelay:
    """The command acts ``delay`` seconds after its sample instant.

    Parameters
    ----------
    delay : float
        Actuation delay (s), >= 0. A realtime plant with this delay keeps link jitter below
        it out of the loop: every command acts at the same offset from its measurement.
    """

    def __init__(self, delay: float):
        delay = float(delay)
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ValueError(f"delay must be finite and >= 0 s, got {delay!r}")
        self.delay = delay
        self.name = f"delay:{delay:g}"

    def due(self, sample_time: float, arrival_time: float | None, sequence: int) -> float:
        return _finite_time(sample_time, "sample_time") + self.delay

    def __repr__(self) -> str:
        return f"FixedDelay({self.delay!r})"


class OnArrival:
    """The command acts when it arrives (``arrival_time``, plant clock)."""

    name = "on-arrival"

    def due(self, sample_time: float, arrival_time: float | None, sequence: int) -> float:
        if arrival_time is None:
            raise ValueError("OnArrival needs the command's arrival time")
        return _finite_time(arrival_time, "arrival_time")

    def __repr__(self) -> str:
        return "OnArrival()"


class Replayed:
    """The application instants a run recorded (``ActuationEvent`` stamps), by command sequence.

    Parameters
    ----------
    times : mapping of int to float
        Command sequence -> plant time (s) at which that command took effect.
    """

    name = "replayed"

    def __init__(self, times: Mapping[int, float]):
        self.times = {int(k): _finite_time(v, f"times[{k}]") for k, v in times.items()}

    def due(self, sample_time: float, arrival_time: float | None, sequence: int) -> float:
        try:
            return self.times[int(sequence)]
        except KeyError:
            raise KeyError(f"no recorded application time for command {sequence}") from None

    def __repr__(self) -> str:
        return f"Replayed(<{len(self.times)} commands>)"


class RandomDelay:
    """The command acts a random delay after its sample instant (reproducible from ``seed``).

    Parameters
    ----------
    sampler : callable or sequence of float
        ``sampler(rng) -> delay (s)`` with a :class:`numpy.random.Generator`, or delays (s) to
        draw from uniformly with replacement (e.g. a recorded latency histogram's samples).
    seed : int
        Seed of the generator; the same seed gives the same delays in the same order.
    """

    name = "random-delay"

    def __init__(self, sampler: Callable[[np.random.Generator], float] | Sequence[float]
                 | np.ndarray, seed: int = 0):
        if callable(sampler):
            self._draw: Callable[[np.random.Generator], float] = sampler
        else:
            pool = np.asarray(sampler, dtype=float).ravel()
            if pool.size == 0 or not np.all(np.isfinite(pool)) or np.any(pool < 0.0):
                raise ValueError("the delays to draw from must be finite, >= 0 and not empty")
            self._draw = lambda rng: float(pool[rng.integers(pool.size)])
        self.seed = int(seed)
        self.reset()

    def reset(self) -> None:
        """Start the sequence of draws again (same seed, same delays)."""
        self._rng = np.random.default_rng(self.seed)

    def due(self, sample_time: float, arrival_time: float | None, sequence: int) -> float:
        delay = float(self._draw(self._rng))
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ValueError(f"the sampler drew an invalid delay {delay!r} s")
        return _finite_time(sample_time, "sample_time") + delay

    def __repr__(self) -> str:
        return f"RandomDelay(seed={self.seed})"


def parse_actuation(text: str) -> ActuationModel:
    """A model from its command-line spelling: ``zoh``, ``on-arrival`` or ``delay:SECONDS``."""
    spec = text.strip().lower()
    if spec in ("zoh", "zero-order-hold"):
        return ZeroOrderHold()
    if spec in ("on-arrival", "arrival"):
        return OnArrival()
    if spec.startswith("delay:"):
        try:
            value = float(spec.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"actuation {text!r}: the delay must be a number of seconds") from None
        return FixedDelay(value)
    raise ValueError(f"actuation {text!r}: expected zoh, on-arrival or delay:SECONDS")
