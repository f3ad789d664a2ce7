"""What the runner received, as a Trajectory (no DDS: the monitor's decoded tuples)."""

from __future__ import annotations

import types

import pytest

from flexarm_bringup.cases import load_case
from flexarm_bringup.monitor import run_summary, run_trajectory
from flexarm_bringup.runner import GraphConfig

pytest.importorskip("flexarm_interfaces.msg")

MS = 1_000_000
RUNNING, DIVERGED, HOLD = 0, 1, 2


def _state(seq, stamp_ms, status=RUNNING, theta=0.1, cmd_seq=0, received_ms=0):
    # (sequence, stamp, status, theta, phi, theta_dot, phi_dot, theta_tip, phi_tip, x, y, z,
    #  command_sequence, command_received)
    return (seq, stamp_ms * MS, status, theta, 0.2, 0.0, 0.0, 0.3, 0.4, 1.0, 0.5, 0.25,
            cmd_seq, received_ms * MS)


def _command(seq, stamp_ms, mode=0, dt=0.004, missed=0):
    # (sequence, stamp, measurement_sequence, measurement_stamp, mode, sample_period,
    #  missed_samples, u_theta, u_phi)
    return (seq, stamp_ms * MS, seq, stamp_ms * MS, mode, dt, missed, 1.0 + seq, -1.0)


def _monitor(states, commands):
    return types.SimpleNamespace(states=states, commands=commands)


def test_one_state_per_instant_and_a_diverged_repeat_counts():
    states = [_state(0, 0, HOLD), _state(1, 0), _state(2, 4, cmd_seq=0, received_ms=1),
              _state(3, 8, theta=0.3, cmd_seq=1, received_ms=6),
              _state(4, 8, DIVERGED, theta=9.0, cmd_seq=1, received_ms=6)]
    commands = [_command(0, 0), _command(1, 4, mode=1), _command(1, 4, mode=1)]
    config = GraphConfig(case="fig8", mode="realtime", sample_period=0.004)
    traj = run_trajectory(config, _monitor(states, commands), 0.5, {})
    assert traj.t.tolist() == pytest.approx([0.0, 0.004, 0.008])
    assert traj.theta[-1] == 0.3  # the first state of the instant, not the repeat
    assert traj.diverged
    assert traj.samples == 2  # duplicates of a command counted once
    assert traj.switch_time_s == pytest.approx(0.004)
    assert traj.mode.tolist() == [0, 1, 1]
    assert traj.u[:, 0].tolist() == [1.0, 2.0, 2.0]
    summary = run_summary(config, traj, {})
    assert summary["latency_samples"] == 2
    assert summary["latency_max_s"] == pytest.approx(0.002)  # command 1: 6 ms - 4 ms
    assert summary["plant_time_s"] == pytest.approx(0.008)
    assert summary["settling_time_s"] is None and not summary["converged"]
    arm_case, _ = load_case("fig8")
    assert list(traj.target) == list(arm_case.target.cartesian)


def test_lockstep_has_no_timing_but_its_loop_rate():
    states = [_state(i, 4 * i) for i in range(5)]
    commands = [_command(i, 4 * i) for i in range(5)]
    config = GraphConfig(case="fig8", mode="lockstep", sample_period=0.004)
    traj = run_trajectory(config, _monitor(states, commands), 0.5, {})
    assert traj.timing is None
    summary = run_summary(config, traj, {"plant": {"wall_time_s": 0.25}})
    assert "latency_p50_s" not in summary
    assert summary["samples_per_s"] == pytest.approx(20.0)


def test_nothing_received_gives_a_well_formed_summary():
    config = GraphConfig(case="fig8", mode="realtime", sample_period=0.004)
    summary = run_summary(config, run_trajectory(config, _monitor([], []), 0.0, {}), {})
    assert summary["converged"] is False and summary["final_state"] is None
    assert summary["samples"] == 0


def test_commands_of_another_session_are_not_the_runs():
    from rclpy.serialization import serialize_message

    from flexarm_bringup.monitor import Monitor
    from flexarm_interfaces.msg import JointCommand, PlantState

    def state(seq, session, status=PlantState.STATUS_RUNNING):
        return serialize_message(PlantState(sequence=seq, session=session, status=status))

    def command(seq, session):
        return serialize_message(JointCommand(sequence=seq, session=session))

    fake = types.SimpleNamespace(
        PlantState=PlantState, JointCommand=JointCommand, first_running_wall=None,
        raw_states=[state(0, 7, PlantState.STATUS_WAITING), state(1, 7), state(2, 7)],
        state_times=[0.0, 0.1, 0.2],
        raw_commands=[command(0, 7), command(0, 99), command(1, 7), command(5, 99)])
    Monitor.finalize(fake)
    assert [c[0] for c in fake.commands] == [0, 1] and fake.foreign_commands == 2
    assert fake.first_running_wall == 0.1
