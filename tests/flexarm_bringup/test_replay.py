"""``flexarm replay`` (flexarm_bringup.replay) on synthetic bags written with rosbags.

Each bag is made from an offline run whose actuation is known (a fixed delay after every
sample, lost samples): its plant states, commands and ``actuation`` events are what the plant
would have published. The replay, which reads only the bag, must give that run back exactly;
with the wrong timing it must not.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as QT
from rosbags.rosbag2 import StoragePlugin, Writer

from flexarm_bringup.bag_types import make_typestore, message_definition
from flexarm_bringup.cases import load_case
from flexarm_bringup.replay import replay
from flexarm_observer.simulation import simulate
from flexarm_plant.actuation import FixedDelay

ACT = "flexarm_interfaces/msg/ActuationEvent"
TS = make_typestore([ACT])
T = TS.types
TIP, CMD, PLANT = (f"flexarm_interfaces/msg/{n}" for n in
                   ("TipMeasurement", "JointCommand", "PlantState"))
INF = QT(9223372036, 854775807)
QOS = Qos(QosHistory.UNKNOWN, 0, QosReliability.RELIABLE, QosDurability.VOLATILE, INF, INF,
          QosLiveliness.AUTOMATIC, INF, False)
T0 = 1_700_000_000 * 10**9
DT = 0.004
DURATION = 8.0


def _stamp(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=int(ns) // 10**9, nanosec=int(ns) % 10**9)


def _header(ns: int):
    return T["std_msgs/msg/Header"](stamp=_stamp(ns), frame_id="world")


def write_bag(path: Path, result, delay: float, missed=(), dropped=(), actuation=True,
              overrides=None, mode="realtime", first_event=0, unrecorded=()):
    """A bag of ``result`` as the plant and observer would have published it."""
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    connections = {}

    def write(topic, msgtype, ns, msg):
        if topic not in connections:
            msgdef, rihs01 = message_definition(TS, msgtype)
            connections[topic] = writer.add_connection(topic, msgtype, msgdef=msgdef,
                                                       rihs01=rihs01, offered_qos_profiles=[QOS])
        writer.write(connections[topic], int(ns), bytes(TS.serialize_cdr(msg, msgtype)))

    n_nodes = 12
    dt_ns = int(round(DT * 1e9))
    delay_ns = int(round(delay * 1e9))
    writer.open()
    writer.set_custom_data("case", "fig8")
    writer.set_custom_data("mode", mode)
    writer.set_custom_data("overrides", json.dumps(overrides or {}))
    zeros = np.zeros(n_nodes)
    commands = [k for k in range(len(result.t) - 1) if k not in set(missed)]
    for k in range(len(result.t)):
        ns = T0 + k * dt_ns
        applied = max((c for c in commands if c < k and c not in dropped), default=None)
        p = result.tip[k]
        write("/plant_state", PLANT, ns + 1000, T[PLANT](
            header=_header(ns), sequence=k, theta=result.theta[k], theta_dot=result.theta_dot[k],
            phi=result.phi[k], phi_dot=result.phi_dot[k], slide=0.1, u_y=zeros, u_y_dot=zeros,
            u_z=zeros, u_z_dot=zeros, theta_tip=result.theta_tip[k], phi_tip=result.phi_tip[k],
            torque_theta=0.0, torque_phi=0.0,
            tip_position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            command_sequence=0 if applied is None else applied,
            command_stamp=_stamp(0 if applied is None else T0 + applied * dt_ns),
            command_received=_stamp(0 if applied is None else T0 + applied * dt_ns + 500_000),
            status=0, session=1, time=k * DT, reason=""))
        write("/tip_measurement", TIP, ns + 2000, T[TIP](
            header=_header(ns), sequence=k,
            tip_position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2])))
        if k not in commands:
            continue
        if k not in unrecorded:  # (a command the recorder lost; the plant applied it)
            write("/joint_command", CMD, ns + 300_000, T[CMD](
                header=_header(ns + 300_000), sequence=k, session=1, measurement_sequence=k,
                measurement_stamp=_stamp(ns), theta_acceleration=result.u[k, 0],
                phi_acceleration=result.u[k, 1], slide=0.1, mode=int(result.mode[k]),
                sample_period=DT, missed_samples=0))
        if actuation and k >= first_event:
            outcome = 2 if k in dropped else 0
            write("/actuation", ACT, ns + delay_ns + 1000, T[ACT](
                header=_header(ns + delay_ns), session=1, command_sequence=k,
                measurement_sequence=k, measurement_stamp=_stamp(ns),
                received=_stamp(ns + 500_000), theta_acceleration=result.u[k, 0],
                phi_acceleration=result.u[k, 1], outcome=outcome,
                reason="superseded" if k in dropped else ""))
    writer.close()
    return path


@pytest.fixture(scope="module")
def delayed_run():
    return simulate(*load_case("fig8"), sample_period=DT, duration=DURATION,
                    actuation=FixedDelay(0.002))


def test_replay_from_actuation_events_is_exact(tmp_path, delayed_run):
    bag = write_bag(tmp_path / "bag", delayed_run, 0.002)
    out = replay(bag)
    assert out["replayed"]["application_times"] == "actuation"
    assert out["max_tip_angle_difference_deg"] < 1e-9
    assert out["twin"]["settling_time_s"] == pytest.approx(delayed_run.settling_time_s,
                                                           abs=1e-9)
    assert out["run"]["converged"] == out["twin"]["converged"] and out["same_verdict"]
    json.dumps(out)


def test_fallback_uses_the_recorded_actuation_delay(tmp_path, delayed_run):
    bag = write_bag(tmp_path / "bag", delayed_run, 0.002, actuation=False,
                    overrides={"plant": {"actuation_delay": 0.002}})
    out = replay(bag)
    assert out["replayed"]["application_times"] == "measurement stamp + 0.002 s"
    assert out["max_tip_angle_difference_deg"] < 1e-9
    # the wrong delay gives a different trajectory: the comparison can tell
    wrong = replay(bag, actuation_delay=0.0)
    assert wrong["max_tip_angle_difference_deg"] > 1e-4


def test_commands_before_the_first_recorded_event_act_by_the_recorded_delay(tmp_path,
                                                                          delayed_run):
    """A recorder whose actuation reader matched late: the commands before its first event
    are not dropped but act at their stamp plus the plant's actuation delay."""
    bag = write_bag(tmp_path / "bag", delayed_run, 0.002, first_event=100,
                    overrides={"plant": {"actuation_delay": 0.002}})
    out = replay(bag)
    assert out["replayed"]["application_times"].startswith("actuation (100 commands without")
    assert out["replayed"]["dropped_commands"] == []
    assert out["max_tip_angle_difference_deg"] < 1e-9


def test_commands_the_recorder_lost_but_the_plant_applied_are_not_missed_samples(
        tmp_path, delayed_run):
    """Best-effort commands lost on the way to the recorder: their actuation events (reliable,
    from the plant) say the observer computed them, so the twin's controller must not skip
    those samples."""
    lost = (40, 41, 650, 1200)
    bag = write_bag(tmp_path / "bag", delayed_run, 0.002, unrecorded=lost)
    out = replay(bag)
    assert out["replayed"]["missed_samples"] == []
    assert out["max_tip_angle_difference_deg"] < 1e-9
    # without the events they are lost samples of the twin, which then differs
    blind = replay(bag, use_actuation=False, actuation_delay=0.002)
    assert blind["replayed"]["missed_samples"] == list(lost)
    assert blind["max_tip_angle_difference_deg"] > 1e-6


def test_the_twin_has_the_runs_own_plant_damping(tmp_path):
    arm_case, params = load_case("fig8", damping=0.0)
    paper = simulate(arm_case, params, sample_period=DT, duration=DURATION,
                     actuation=FixedDelay(0.002))
    bag = write_bag(tmp_path / "bag", paper, 0.002,
                    overrides={"plant": {"damping_ratio": 0.0}})
    assert replay(bag)["max_tip_angle_difference_deg"] < 1e-9
    unmarked = write_bag(tmp_path / "unmarked", paper, 0.002)  # read as the case's 0.002
    assert replay(unmarked)["max_tip_angle_difference_deg"] > 1e-6


def test_lost_samples_and_dropped_commands_are_replayed(tmp_path):
    missed = (300, 301, 900)
    truth = simulate(*load_case("fig8"), sample_period=DT, duration=DURATION,
                     actuation=FixedDelay(0.002),
                     missed_samples=missed)
    bag = write_bag(tmp_path / "bag", truth, 0.002, missed=missed)
    out = replay(bag)
    assert out["replayed"]["missed_samples"] == list(missed)
    assert out["max_tip_angle_difference_deg"] < 1e-9
    # without the lost samples the twin differs
    plain = simulate(*load_case("fig8"), sample_period=DT, duration=DURATION,
                     actuation=FixedDelay(0.002))
    assert np.max(np.abs(plain.theta_tip - truth.theta_tip)) > 1e-6


def test_a_dropped_command_never_acts(tmp_path, delayed_run):
    bag = write_bag(tmp_path / "bag", delayed_run, 0.002, dropped={500})
    out = replay(bag)
    assert out["replayed"]["dropped_commands"] == [500]
    # the run (the bag) applied command 500; the twin holds 499 instead: a small difference
    assert 0 < out["max_tip_angle_difference_deg"]


def test_cli_json(tmp_path, delayed_run):
    bag = write_bag(tmp_path / "bag", delayed_run, 0.002)
    done = subprocess.run([sys.executable, "-m", "flexarm_bringup.cli", "replay", str(bag),
                           "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    assert {"run", "twin", "max_tip_angle_difference_deg"} <= set(data)
    assert set(data["twin"]) >= {"converged", "diverged", "settling_time_s", "final_state"}
    done = subprocess.run([sys.executable, "-m", "flexarm_bringup.cli", "replay",
                           str(tmp_path / "missing"), "--json"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "no such bag" in done.stderr


# -- a real on-arrival run over DDS ------------------------------------------------------------
@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_an_on_arrival_realtime_bag_replays_to_the_runs_verdict(tmp_path, ros_env):
    """Fig 8 at 4 ms, realtime, every command acting when it arrives (the paper's loop, no
    actuation delay): the offline twin driven by the plant's recorded application instants
    reaches the run's verdict. (Over loopback these runs diverge after the switch: docs/timing.md.)
    A VM stall beyond the plant's watchdog brakes the arm instead (exit 4, reported); such a
    run has no verdict to reproduce, but its bag must still replay."""
    import shutil

    bag = tmp_path / "bag"
    flexarm = shutil.which("flexarm")
    argv = [flexarm] if flexarm else [sys.executable, "-m", "flexarm_bringup.cli"]
    run = subprocess.run(
        [*argv, "run", "--case", "fig8", "--dt", "0.004", "--mode", "realtime", "--duration",
         "8", "--actuation-delay", "0", "-p", "observer.loop_variant=standard",
         "-p", "plant.damping_ratio=0.0", "--priority", "20", "--record", str(bag), "--json"],
        env=ros_env, capture_output=True, text=True, timeout=200)
    summary = json.loads(run.stdout)
    assert run.returncode in (0, 3, 4), run.stderr[-3000:]
    assert (run.returncode == 3) == (summary["fault"] == "diverged")
    replayed = subprocess.run([*argv, "replay", str(bag), "--json"], env=ros_env,
                              capture_output=True, text=True, timeout=200)
    assert replayed.returncode == 0, replayed.stderr[-3000:]
    result = json.loads(replayed.stdout)
    inputs = result["replayed"]
    assert inputs["application_times"].startswith("actuation") and inputs["commands"] > 0
    assert inputs["variant"] == "standard"
    run_summary, twin = result["run"], result["twin"]
    print(f"\non arrival, 4 ms: run exit {run.returncode} ({summary['fault']}), converged "
          f"{run_summary['converged']} / twin {twin['converged']}, diverged "
          f"{run_summary['diverged']} / twin {twin['diverged']}, latency p50/p99 "
          f"{summary.get('latency_p50_s')}/{summary.get('latency_p99_s')} s, max tip angle "
          f"difference {result['max_tip_angle_difference_deg']} deg")
    if summary["fault"] == "plant fault":
        assert summary["fault_detail"].startswith("watchdog"), summary
        return
    # the verdict is whether the loop converged; once it grows unstable, when its tip crosses
    # the divergence threshold depends on the last µs of timing (the run may still be on its
    # way out at the stop time while its twin has crossed), so ``diverged`` may differ
    assert run_summary["converged"] == twin["converged"], (run_summary, twin)
