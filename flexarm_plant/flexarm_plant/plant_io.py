"""The plant supervisor's inputs and outputs as plain records. No ROS.

The ``plant`` node turns its messages into these (:class:`Ready` from ``ObserverReady``,
:class:`Command` from ``JointCommand``, :class:`Links` from its publishers' and
subscriptions' match counts), hands them to :class:`~.supervisor.PlantSupervisor`, and turns
what the supervisor sends to its :class:`PlantPort` back into messages
(:class:`Measurement` -> ``TipMeasurement``, :class:`StateReport` -> ``PlantState``,
:class:`ActuationReport` -> ``ActuationEvent``). Units SI; stamps integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol

import numpy as np

#: Outcomes of an :class:`ActuationReport` (``ActuationEvent.OUTCOME_*`` by name).
CLAMPED = "clamped"
DROPPED = "dropped"


class Status(IntEnum):
    """The plant's run state (the values of ``PlantState.STATUS_*``)."""

    RUNNING = 0
    DIVERGED = 1
    HOLD = 2
    WAITING = 3
    FAULT = 4


STATUS_NAMES = {status: status.name.lower() for status in Status}


@dataclass(frozen=True)
class Ready:
    """An observer's ``ObserverReady``: it synchronised to plant state ``plant_state_sequence``
    at plant time ``plant_time`` (s) and runs with ``sample_period`` (s)."""

    session: int
    ready: bool = True
    plant_state_sequence: int = 0
    plant_time: float = 0.0
    sample_period: float = 0.0
    loop_variant: str = ""


@dataclass(frozen=True)
class Command:
    """A ``JointCommand`` as plain values; stamps as ``(sec, nanosec)`` as they came."""

    session: int
    sequence: int
    measurement_sequence: int
    measurement_stamp: tuple[int, int]
    theta_acceleration: float
    phi_acceleration: float
    slide: float
    sample_period: float
    stamp: tuple[int, int] = (0, 0)

    @property
    def measurement_stamp_ns(self) -> int:
        return self.measurement_stamp[0] * 1_000_000_000 + self.measurement_stamp[1]


@dataclass(frozen=True)
class Links:
    """What the plant's graph looks like: subscribers of its measurements, publishers of
    commands, subscribers of its state."""

    tip_subscribers: int = 0
    command_publishers: int = 0
    state_subscribers: int = 0


@dataclass(frozen=True)
class Measurement:
    """A tip measurement to publish: ``sequence``, plant-clock ``stamp_ns``, tip (m)."""

    sequence: int
    stamp_ns: int
    tip: np.ndarray


@dataclass(frozen=True)
class StateReport:
    """A ``PlantState`` to publish (``z``: the full state, read at once; SI units)."""

    stamp_ns: int
    session: int
    time: float
    z: np.ndarray
    u: tuple[float, float]
    tip: np.ndarray
    status: Status
    reason: str
    command: Command | None
    command_received_ns: int


@dataclass(frozen=True)
class ActuationReport:
    """An ``ActuationEvent``: what became of one received command.

    ``stamp_ns``: plant-clock instant it took effect or was dropped; ``received_ns``: its
    arrival (realtime: wall clock; lockstep: the plant clock); ``u`` (rad/s^2): as applied (the
    command in force for a dropped one); ``outcome``: applied, late, clamped or dropped.
    """

    command: Command | None
    session: int
    stamp_ns: int
    received_ns: int
    u: tuple[float, float]
    outcome: str
    reason: str


class PlantPort(Protocol):
    """Where a :class:`PlantSupervisor`'s outputs go, in the order they happen."""

    def measurement(self, m: Measurement) -> None: ...

    def clock(self, stamp_ns: int) -> None: ...

    def state(self, s: StateReport) -> None: ...

    def event(self, e: ActuationReport) -> None: ...

    def mirrors(self, force: bool) -> None: ...

    def log(self, level: str, text: str) -> None:
        """``level``: "info", "warning" or "error"."""

    def schedule(self, timer: str, on: bool) -> None:
        """Run or stop a timer: "start" (polls :meth:`PlantSupervisor.poll_start`), "steps"
        (realtime: :meth:`PlantSupervisor.step` every grid step; started before the grid's
        epoch is taken) or "resend" (lockstep: :meth:`PlantSupervisor.resend`)."""
