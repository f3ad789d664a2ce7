"""The plant node's parameters, described once: validation, SI conversion and ROS declarations.

No ROS. :data:`ARM_SCHEMA` holds the case parameters every node shares (the ``/**`` section of
a case file: the arm, the target, the initial state, in the paper's units), :data:`PLANT_ARM_SCHEMA`
the plant's own arm parameters (damping, hub), :data:`PLANT_NODE_SCHEMA` the plant's timing and
safety parameters, and :data:`PLANT_SCHEMA` all of them in the order the node declares them.
:meth:`PlantConfig.from_parameters` turns edge values into the validated SI configuration the
node runs with; :func:`flexarm_plant.ros_support.declare_schema` declares the same specs with
their descriptors (ranges, read-only flags). The safety limits are read-only: once the node
runs, nothing on the domain can widen them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from .case import ARM_PARAMETER_DEFAULTS, INITIAL_DEFLECTIONS, PLANT_PARAMETER_DEFAULTS
from .schema import ParameterSpec, Schema

TIMING_MODES = ("lockstep", "realtime")


def _arm(name: str, description: str, unit: str = "", bounds=None,
         choices=None) -> ParameterSpec:
    defaults = {**ARM_PARAMETER_DEFAULTS, **PLANT_PARAMETER_DEFAULTS}
    return ParameterSpec(name, defaults[name], description, unit=unit, bounds=bounds,
                         choices=choices, read_only=True)


#: The case parameters shared by every node (read-only: the model is built once).
ARM_SCHEMA = Schema([
    _arm("case", "case name (informational)"),
    _arm("length_in", "flexible beam length l", "in", (0.1, 1.0e5)),
    _arm("outer_radius_in", "tube outer radius r_o", "in", (1.0e-4, 1.0e3)),
    _arm("inner_radius_in", "tube inner radius r_i (0: a solid rod)", "in", (0.0, 1.0e3)),
    _arm("youngs_modulus_pa", "Young's modulus E", "Pa", (1.0e3, 1.0e13)),
    _arm("density_kg_m3", "material density rho", "kg/m^3", (1.0, 1.0e5)),
    _arm("tip_payload_lbf", "payload weight at the tip", "lbf", (0.0, 1.0e6)),
    _arm("gravity_m_s2", "gravitational acceleration g", "m/s^2", (0.0, 1.0e3)),
    _arm("plant_elements", "beam elements n of the plant model", "", (1, 200)),
    _arm("target_radius_in", "target tip radius r^t", "in", (0.1, 1.0e5)),
    _arm("target_theta_deg", "target azimuth theta^t", "deg", (-360.0, 360.0)),
    _arm("target_phi_deg", "target polar angle phi^t, from +z", "deg", (-360.0, 360.0)),
    _arm("initial_theta_deg", "initial joint angle theta(0)", "deg", (-360.0, 360.0)),
    _arm("initial_phi_deg", "initial joint angle phi(0)", "deg", (-360.0, 360.0)),
    _arm("initial_deflection", "initial beam state: 'deflected' (static sag) or 'undeformed'",
         choices=INITIAL_DEFLECTIONS),
])

#: The plant's own arm parameters (the ``/**/plant`` section of a case file).
PLANT_ARM_SCHEMA = Schema([
    _arm("damping_ratio", "structural damping ratio beta of eq (92); 0 = undamped (the paper's "
         "figures), 0.002 = the paper's steel (the default: a long run stays put)", "",
         (0.0, 0.999)),
    _arm("hub_inertia_kg_m2", "hub transverse inertia I_h, joint torques only", "kg m^2",
         (0.0, 1.0e6)),
    _arm("hub_mass_kg", "hub mass m_h, joint torques only", "kg", (0.0, 1.0e6)),
    _arm("hub_length_m", "hub length L_h, joint torques only", "m", (0.0, 1.0e3)),
])


def _spec(name: str, default: Any, description: str, unit: str = "", bounds=None,
          choices=None, read_only: bool = True, to_si=None) -> ParameterSpec:
    return ParameterSpec(name, default, description, unit=unit, bounds=bounds, choices=choices,
                         read_only=read_only, to_si=to_si)


#: The plant node's timing and safety parameters.
PLANT_NODE_SCHEMA = Schema([
    _spec("timing_mode", "realtime",
          "lockstep: advance exactly the commanded sample period per command (sim time, "
          "publishes /clock); realtime: integrate against the wall clock",
          choices=TIMING_MODES),
    _spec("integration_step", 0.0,
          "integration step bound; 0 = automatic: the arm's accuracy step (as the offline "
          "simulate) in lockstep, 1/measurement_rate_hz (at most that) in realtime",
          "s", (0.0, 0.05)),
    _spec("measurement_rate_hz", 1000.0,
          "realtime: tip measurements per second (the integration runs on this grid)",
          "Hz", (1.0, 10000.0)),
    _spec("state_rate_hz", 250.0,
          "realtime: plant_state messages per second of plant time (each carries the command "
          "in force); lockstep publishes one per sample", "Hz", (1.0, 10000.0)),
    _spec("divergence_fraction", 2.0,
          "divergence when the tip deflection |(U_y(n), U_z(n))| exceeds this times the arm "
          "length (converging runs reach 0.74 for Fig 8 during the coarse swing)", "",
          (0.01, 100.0)),
    _spec("joint_limit_deg", 180.0, "divergence when |theta| or |phi| exceeds this", "deg",
          (1.0, 3600.0), to_si=math.radians),
    _spec("joint_error_limit_deg", 90.0,
          "divergence when theta or phi is further than this from its final value "
          "(theta^f, phi^f)", "deg", (1.0, 3600.0), to_si=math.radians),
    _spec("joint_acceleration_limit", 5000.0,
          "commanded joint accelerations beyond this magnitude are clamped (and counted); "
          "converging runs stay below 720 (Fig 8 at 4-10 ms)", "rad/s^2", (1.0, 1.0e7)),
    _spec("command_watchdog_timeout", 0.0,
          "realtime: no valid command for this long -> the plant brakes and faults; 0 = the "
          "actuation delay plus 3 sample periods of the ready observer, at least 0.05 s", "s",
          (0.0, 60.0)),
    _spec("brake_deceleration", 20.0,
          "the safe action: both joints brought to rest with at most this deceleration",
          "rad/s^2", (0.1, 1.0e4)),
    _spec("command_due_margin", 0.002,
          "realtime: a command due later than now + actuation_delay + this is refused "
          "(its measurement stamp lies in the future)", "s", (0.0, 1.0)),
    _spec("slide_tolerance_m", 1e-6,
          "a command whose slide differs from the arm's slide d (the case's static solution) "
          "by more than this is malformed and dropped", "m", (0.0, 100.0)),
    _spec("mirror_rate_hz", 30.0,
          "rate of joint_states, tip_point and arm_markers per second of plant time; 0 = off",
          "Hz", (0.0, 1000.0), read_only=False),
    _spec("stop_time", 0.0,
          "plant time after which the plant holds (status HOLD); 0 = run until stopped. "
          "lockstep stops after round(stop_time / dt) samples, like the offline simulate",
          "s", (0.0, 1.0e6), read_only=False),
    _spec("actuation_delay", 0.004,
          "realtime: a command takes effect at its measurement's stamp plus this, on the "
          "integration grid, so wall-clock jitter below it does not reach the loop; a command "
          "arriving later acts on arrival (counted late). 0 = every command acts on arrival",
          "s", (0.0, 1.0)),
    _spec("max_catch_up_steps", 0,
          "realtime: most integration steps taken at one wake-up after a stall; the surplus "
          "is skipped (plant time falls behind the wall clock, counted as overruns). "
          "0 = no limit", "", (0, 1_000_000)),
    _spec("min_state_subscribers", 0,
          "hold at t = 0 until plant_state has this many subscribers (the runner, a recorder)",
          "", (0, 64)),
    _spec("min_tip_subscribers", 1,
          "hold at t = 0 until tip_measurement has this many subscribers (the observer, and "
          "every recorder that must have the run from its first sample)", "", (1, 64)),
    _spec("start_on_request", False,
          "also hold at t = 0 until ~/start (std_srvs/Trigger) is called: for a runner that "
          "knows when everything it started is matched"),
    _spec("command_timeout", 0.5,
          "lockstep: re-send the pending measurement after this long without an answer "
          "(wall clock)", "s", (0.01, 60.0), read_only=False),
    _spec("realtime_priority", 0,
          "SCHED_FIFO priority (1-99) for this process's threads while it spins, for realtime "
          "runs on a busy machine; 0 = the normal scheduler", "", (0, 99)),
])

#: Every parameter the plant node declares, in order.
PLANT_SCHEMA = ARM_SCHEMA + PLANT_ARM_SCHEMA + PLANT_NODE_SCHEMA

#: The plant's parameters that can change while it runs.
LIVE_PARAMETERS = tuple(spec.name for spec in PLANT_SCHEMA if not spec.read_only)


@dataclass(frozen=True)
class PlantConfig:
    """The plant node's timing and safety configuration in SI units (see
    :data:`PLANT_NODE_SCHEMA` for each field's meaning; angles in rad, times in s)."""

    timing_mode: str = "realtime"
    integration_step: float = 0.0
    measurement_rate_hz: float = 1000.0
    state_rate_hz: float = 250.0
    divergence_fraction: float = 2.0
    joint_limit: float = math.pi
    joint_error_limit: float = math.radians(90.0)
    joint_acceleration_limit: float = 5000.0
    command_watchdog_timeout: float = 0.0
    brake_deceleration: float = 20.0
    command_due_margin: float = 0.002
    slide_tolerance_m: float = 1e-6
    mirror_rate_hz: float = 30.0
    stop_time: float = 0.0
    actuation_delay: float = 0.004
    max_catch_up_steps: int = 0
    min_state_subscribers: int = 0
    min_tip_subscribers: int = 1
    start_on_request: bool = False
    command_timeout: float = 0.5
    realtime_priority: int = 0

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any]) -> PlantConfig:
        """From node parameters (edge units; missing ones take their defaults).

        Arm parameters among ``values`` are skipped (see :func:`.case.arm_case_from_parameters`);
        other names must be plant parameters. Raises :class:`~.schema.ParameterError`.
        """
        own = {k: v for k, v in values.items() if k not in ARM_SCHEMA and k not in
               PLANT_ARM_SCHEMA}
        si = PLANT_NODE_SCHEMA.parse(own)
        renamed = {"joint_limit_deg": "joint_limit", "joint_error_limit_deg": "joint_error_limit"}
        out = {renamed.get(name, name): value for name, value in si.items()}
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in out.items() if k in names})


def arm_parameters(values: Mapping[str, Any]) -> dict[str, Any]:
    """The validated arm parameters (edge units) among ``values``, defaults filled in."""
    arm = {k: v for k, v in values.items() if k in ARM_SCHEMA or k in PLANT_ARM_SCHEMA}
    return (ARM_SCHEMA + PLANT_ARM_SCHEMA).validate(arm)
