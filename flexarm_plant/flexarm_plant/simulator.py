"""The plant simulator: the arm's state, integrator, actuation model and one divergence rule.

No ROS. The offline sampled loop (:func:`flexarm_observer.simulation.simulate`), the lockstep
plant node and the realtime plant node all drive a :class:`PlantSimulator`:

* :meth:`PlantSimulator.submit` hands it a command ``u = (theta_ddot, phi_ddot)`` computed for
  the sample at ``sample_time``; the :mod:`actuation model <.actuation>` says when it takes
  effect (its *due* time).
* :meth:`PlantSimulator.advance` / :meth:`PlantSimulator.advance_to` integrate with the command
  in force (a zero-order hold, eq 84), switching commands exactly at their due instants, or,
  with a ``grid_step`` (the realtime plant), at the first grid point at or after them. A command
  whose due time has already passed acts at once and is counted late; a command computed for
  an older sample than the one in force is dropped as superseded (a link that reorders).
* After each advance (offline, lockstep) or each grid step (realtime) the
  :class:`DivergenceRule` is checked; a diverged simulator keeps its last finite state and
  integrates no further.

Times: the simulator keeps its plant time both as a float ``t`` (s) and as integer nanoseconds
``t_ns``; due instants are ordered on nanoseconds. :meth:`advance` of a span in which no command
switches integrates exactly the requested duration, so the sampled loop with a zero-order hold
is the plain ``integrator.advance(z, u, dt)`` of each sample.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .actuation import ActuationModel, ZeroOrderHold
from .dynamics import ArmDynamics
from .integrator import PlantIntegrator

#: Outcomes of a submitted command (the ``ActuationEvent.OUTCOME_*`` of the node, by name).
APPLIED, LATE, DROPPED = "applied", "late", "dropped"


@dataclass(frozen=True)
class DivergenceRule:
    """When the simulated arm counts as diverged.

    Any of: a non-finite state; a tip deflection ``|(U_y(n), U_z(n))|`` above
    ``deflection_fraction`` times the beam length; a joint angle more than ``joint_error_limit``
    from its target ``joint_targets`` (the equilibrium ``theta^f, phi^f``; no such check
    without targets); a joint angle beyond ``joint_limit`` in magnitude.

    Parameters
    ----------
    length : float
        Beam length ``l`` (m).
    joint_targets : tuple of float, optional
        ``(theta^f, phi^f)`` (rad) the joint errors are measured from.
    deflection_fraction : float
        Tip deflection bound as a multiple of ``l``. Not 0.5: converging runs reach 0.17 l
        (Fig 6), 0.74 l (Fig 8), 0.52 l (Figs 9, 10) during the coarse swing (the linear beam
        model far outside small deflections).
    joint_error_limit : float
        Bound (rad) of ``|theta - theta^f|`` and ``|phi - phi^f|``.
    joint_limit : float
        Bound (rad) of ``|theta|`` and ``|phi|``.
    """

    length: float
    joint_targets: tuple[float, float] | None = None
    deflection_fraction: float = 2.0
    joint_error_limit: float = math.radians(90.0)
    joint_limit: float = math.pi

    def __post_init__(self) -> None:
        for name in ("length", "deflection_fraction", "joint_error_limit", "joint_limit"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")

    def reason(self, z: np.ndarray, n: int) -> str | None:
        """Why state ``z`` of an ``n``-element arm counts as diverged, or None."""
        if not np.all(np.isfinite(z)):
            return "non-finite state"
        deflection = math.hypot(z[3 + n], z[3 + 2 * n])
        if deflection > self.deflection_fraction * self.length:
            return (f"tip deflection {deflection:.3g} m above {self.deflection_fraction:g} of "
                    f"the arm length")
        targets = self.joint_targets
        if targets is not None:
            limit = self.joint_error_limit
            if abs(z[0] - targets[0]) > limit or abs(z[1] - targets[1]) > limit:
                return f"joint angle error above {math.degrees(limit):g} deg"
        if abs(z[0]) > self.joint_limit or abs(z[1]) > self.joint_limit:
            return (f"joint angle beyond {math.degrees(self.joint_limit):g} deg "
                    f"(theta {math.degrees(z[0]):.4g}, phi {math.degrees(z[1]):.4g})")
        return None


@dataclass
class ActuationRecord:
    """One submitted command as the simulator handled it (the node's ``ActuationEvent``).

    Attributes
    ----------
    sequence : int
        The command's sequence number.
    sample_time : float
        Plant time (s) of the sample it was computed for.
    arrival_time : float or None
        Plant time (s) it arrived (None offline).
    due : float
        Plant time (s) its actuation model gave.
    u : tuple of float
        The accelerations (rad/s^2) submitted.
    outcome : str
        :data:`APPLIED`, :data:`LATE` (its due time had passed: applied at once) or
        :data:`DROPPED` (never applied: ``reason`` says why); None while it waits.
    time : float or None
        Plant time (s) it took effect or was dropped.
    reason : str
        Why it was dropped (empty otherwise).
    """

    sequence: int
    sample_time: float
    arrival_time: float | None
    due: float
    u: tuple[float, float]
    outcome: str | None = None
    time: float | None = None
    reason: str = ""
    effective_ns: int = field(default=0, repr=False)


def _ns(t: float) -> int:
    return int(round(t * 1e9))


class PlantSimulator:
    """The arm integrated under submitted commands; see the module docstring.

    Parameters
    ----------
    dynamics : ArmDynamics
        The plant's equations of motion.
    z0 : array
        Initial state (copied).
    max_step : float
        Integration step bound (s) of the :class:`~.integrator.PlantIntegrator`.
    actuation : ActuationModel, optional
        When a command takes effect; default :class:`~.actuation.ZeroOrderHold`.
    divergence : DivergenceRule, optional
        Default: the rule's defaults for this arm's length, no joint targets.
    grid_step : float, optional
        The realtime plant's integration grid (s): integration runs in whole grid steps and
        commands switch on grid points. None: exact switching (offline, lockstep).
    keep_records : bool
        Keep an :class:`ActuationRecord` per handled command for :meth:`pop_records`.

    Attributes
    ----------
    z : ndarray
        The state (the last finite one after a divergence).
    t : float
        Plant time (s); ``t_ns`` the same in integer nanoseconds.
    u : tuple of float
        The command in force (rad/s^2).
    command : ActuationRecord or None
        The record of the command in force.
    divergence : dict or None
        ``{"time_s", "reason"}`` once diverged.
    counts : dict
        ``submitted``, ``applied``, ``late``, ``superseded``, ``grid_steps``.
    """

    def __init__(self, dynamics: ArmDynamics, z0: np.ndarray, max_step: float,
                 actuation: ActuationModel | None = None,
                 divergence: DivergenceRule | None = None, grid_step: float | None = None,
                 keep_records: bool = False):
        self.dynamics = dynamics
        self.n = dynamics.n
        self.integrator = PlantIntegrator(dynamics, max_step)
        self.actuation: ActuationModel = actuation if actuation is not None else ZeroOrderHold()
        self.rule = divergence if divergence is not None else DivergenceRule(
            float(dynamics.model.length))
        if grid_step is not None:
            grid_ns = _ns(float(grid_step))
            if grid_ns <= 0:
                raise ValueError(f"grid_step must be positive, got {grid_step!r}")
            self.grid_ns: int | None = grid_ns
        else:
            self.grid_ns = None
        self.keep_records = keep_records
        self.reset(z0)

    # -- state
    def reset(self, z0: np.ndarray, t: float = 0.0) -> None:
        """Back to state ``z0`` at plant time ``t`` (s); no command, nothing queued."""
        self.z = np.array(z0, dtype=float)
        self.t = float(t)
        self.t_ns = _ns(self.t)
        if self.grid_ns is not None and self.t_ns % self.grid_ns:
            raise ValueError(f"t = {t!r} s is not on the plant's grid")
        self.u: tuple[float, float] = (0.0, 0.0)
        self.command: ActuationRecord | None = None
        self.divergence: dict | None = None
        self._queue: list[tuple[int, int, ActuationRecord]] = []
        self._order = itertools.count()
        self._records: list[ActuationRecord] = []
        self.counts = {"submitted": 0, "applied": 0, "late": 0, "superseded": 0,
                       "grid_steps": 0}

    @property
    def diverged(self) -> bool:
        return self.divergence is not None

    @property
    def pending(self) -> int:
        """Commands waiting for their due instant."""
        return len(self._queue)

    def pop_records(self) -> list[ActuationRecord]:
        """The records of the commands handled since the last call (``keep_records``)."""
        out, self._records = self._records, []
        return out

    def tip_position(self) -> np.ndarray:
        return self.dynamics.tip_position(self.z)

    # -- commands
    def submit(self, u, sample_time: float, arrival_time: float | None = None,
               sequence: int = 0) -> float:
        """Queue the command ``u`` computed for the sample at ``sample_time`` (s).

        Returns its due time (s) from the actuation model. A due time that has already passed
        (on the grid: whose grid point has passed) acts at once and counts as late.
        """
        due = float(self.actuation.due(sample_time, arrival_time, sequence))
        record = ActuationRecord(int(sequence), float(sample_time), arrival_time, due,
                                 (float(u[0]), float(u[1])))
        self.counts["submitted"] += 1
        effective = _ns(due)
        if self.grid_ns is not None:
            effective = -(-effective // self.grid_ns) * self.grid_ns
        record.effective_ns = effective
        if effective < self.t_ns:
            self._apply(record, LATE)
        elif effective == self.t_ns and not self._queue:
            self._apply(record, APPLIED)
        else:
            bisect.insort(self._queue, (effective, next(self._order), record),
                          key=lambda entry: entry[:2])
            self._apply_due()
        return due

    def _apply(self, record: ActuationRecord, outcome: str) -> None:
        current = self.command
        if current is not None and record.sample_time < current.sample_time:
            self._finish(record, DROPPED, "superseded")
            self.counts["superseded"] += 1
            return
        self.u = record.u
        self.command = record
        self.counts["applied"] += 1
        if outcome == LATE:
            self.counts["late"] += 1
        self._finish(record, outcome)

    def _finish(self, record: ActuationRecord, outcome: str, reason: str = "") -> None:
        record.outcome = outcome
        record.time = self.t
        record.reason = reason
        if self.keep_records:
            self._records.append(record)

    def _apply_due(self) -> None:
        queue = self._queue
        while queue and queue[0][0] <= self.t_ns:
            self._apply(queue.pop(0)[2], APPLIED)

    # -- integration
    def advance(self, duration: float) -> bool:
        """Integrate ``duration`` seconds; False once diverged.

        Without a grid, a span in which no command switches is integrated as one call of
        exactly ``duration``; otherwise the span is split at the due instants.
        """
        duration = float(duration)
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f"duration must be finite and >= 0, got {duration!r}")
        if self.grid_ns is not None:
            return self.advance_to_ns(self.t_ns + _ns(duration))
        if self.divergence is not None:
            return False
        end = self.t + duration
        end_ns = _ns(end)
        self._apply_due()
        if not self._queue or self._queue[0][0] >= end_ns:
            z = self._integrate(self.z, self.u, duration)
        else:
            z = self._integrate_pieces(end_ns)
        self.t, self.t_ns = end, end_ns
        ok = self._check(z)
        if ok:
            self._apply_due()
        return ok

    def advance_to(self, t: float) -> bool:
        """Integrate up to plant time ``t`` (s; on the grid: the last grid point <= t)."""
        return self.advance_to_ns(_ns(float(t)))

    def advance_to_ns(self, t_ns: int) -> bool:
        """:meth:`advance_to` in integer nanoseconds; False once diverged."""
        if self.divergence is not None:
            return False
        t_ns = int(t_ns)
        if t_ns <= self.t_ns:
            self._apply_due()
            return True
        grid = self.grid_ns
        if grid is None:
            z = self._integrate_pieces(t_ns)
            self.t_ns, self.t = t_ns, t_ns * 1e-9
            ok = self._check(z)
            if ok:
                self._apply_due()
            return ok
        h = grid * 1e-9
        while self.t_ns + grid <= t_ns:
            self._apply_due()
            z = self._integrate(self.z, self.u, h)
            self.counts["grid_steps"] += 1
            self.t_ns += grid
            self.t = self.t_ns * 1e-9
            if not self._check(z):
                return False
        self._apply_due()
        return True

    def advance_with_law(self, duration: float,
                         law: Callable[[np.ndarray], tuple[float, float]]) -> bool:
        """Integrate ``duration`` seconds under the state feedback ``u = law(z)`` acting
        continuously inside the integrator (a plant that evaluates the control law itself);
        the submitted commands are not used. False once diverged."""
        if self.divergence is not None:
            return False
        integrator = self.integrator
        count, h = integrator.steps_for(duration)
        scheme = integrator.scheme(h)
        forcing = self.dynamics.forcing

        def g(state: np.ndarray) -> np.ndarray:
            return forcing(state, law(state))

        z = self.z
        for _ in range(count):
            z = scheme.step(z, g)
        self.t += float(duration)
        self.t_ns = _ns(self.t)
        ok = self._check(z)
        if ok:
            self._apply_due()
        return ok

    def _integrate(self, z: np.ndarray, u: tuple[float, float], duration: float) -> np.ndarray:
        return self.integrator.advance(z, u, duration)

    def _integrate_pieces(self, end_ns: int) -> np.ndarray:
        """The state at ``end_ns``, switching at each due instant from ``t_ns`` on (exact, ns).

        Leaves ``t_ns`` at the last switch; the caller sets the end time and checks the state.
        """
        queue = self._queue
        t_ns = self.t_ns
        z = self.z
        while t_ns < end_ns:
            self.t_ns, self.t = t_ns, t_ns * 1e-9
            self._apply_due()
            stop = min(end_ns, queue[0][0]) if queue else end_ns
            z = self._integrate(z, self.u, (stop - t_ns) * 1e-9)
            t_ns = stop
        return z

    def _check(self, z: np.ndarray) -> bool:
        """Take ``z`` as the state unless it diverged (a non-finite one is never taken)."""
        reason = self.rule.reason(z, self.n)
        if reason is None or np.all(np.isfinite(z)):
            self.z = z
        if reason is None:
            return True
        self.divergence = {"time_s": self.t, "reason": reason}
        return False
