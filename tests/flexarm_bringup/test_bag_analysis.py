"""``flexarm analyze`` and :mod:`flexarm_bringup.bag_analysis` on bags written here.

The bags are real rosbag2 bags written with rosbags (both storages) from series generated in
the test; the expected periods, latencies, counts and Δt changes are computed here from those
inputs, independently of the analysis code. A bag made from an offline ``simulate`` run (the
way the lockstep plant publishes it) must give the offline summary.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as QT
from rosbags.rosbag2 import StoragePlugin, Writer

from flexarm_bringup.bag_analysis import BagError, analyze, read_bag
from flexarm_bringup.bag_types import make_typestore, message_definition
from flexarm_bringup.cases import load_case

TS = make_typestore()
T = TS.types
N_NODES, N_HAT = 12, 4
TIP, CMD, PLANT, OBS = (f"flexarm_interfaces/msg/{n}" for n in
                        ("TipMeasurement", "JointCommand", "PlantState", "ObserverState"))
PEV, LOG = "rcl_interfaces/msg/ParameterEvent", "rcl_interfaces/msg/Log"
INF = QT(9223372036, 854775807)
QOS = Qos(QosHistory.UNKNOWN, 0, QosReliability.RELIABLE, QosDurability.VOLATILE, INF, INF,
          QosLiveliness.AUTOMATIC, INF, False)


def stamp(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=int(ns) // 1_000_000_000,
                                            nanosec=int(ns) % 1_000_000_000)


def header(ns: int):
    return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id="world")


def plant_state(seq, ns, theta, phi, theta_dot, phi_dot, theta_tip, phi_tip, tip, status,
                cmd_seq, cmd_stamp_ns, cmd_received_ns):
    zeros = np.zeros(N_NODES)
    return T[PLANT](
        header=header(ns), sequence=seq, theta=theta, theta_dot=theta_dot, phi=phi,
        phi_dot=phi_dot, slide=0.1, u_y=zeros, u_y_dot=zeros, u_z=zeros, u_z_dot=zeros,
        theta_tip=theta_tip, phi_tip=phi_tip, torque_theta=0.0, torque_phi=0.0,
        tip_position=T["geometry_msgs/msg/Point"](x=tip[0], y=tip[1], z=tip[2]),
        command_sequence=cmd_seq, command_stamp=stamp(cmd_stamp_ns),
        command_received=stamp(cmd_received_ns), status=status, session=1, time=ns * 1e-9,
        reason="")


def command(seq, ns, meas_seq, meas_ns, mode, dt, missed, u=(0.0, 0.0)):
    return T[CMD](header=header(ns), sequence=seq, session=1, measurement_sequence=meas_seq,
                  measurement_stamp=stamp(meas_ns), theta_acceleration=u[0],
                  phi_acceleration=u[1], slide=0.1, mode=mode, sample_period=dt,
                  missed_samples=missed)


def observer_state(seq, ns, mode, dt, missed, late):
    return T[OBS](header=header(ns), sequence=seq, estimate_theta=np.zeros(2 * N_HAT + 2),
                  estimate_phi=np.zeros(2 * N_HAT + 2), mode=mode, delta=np.zeros(3),
                  sample_period=dt, missed_samples=missed, late_samples=late)


def tip_measurement(seq, ns, tip):
    return T[TIP](header=header(ns), sequence=seq,
                  tip_position=T["geometry_msgs/msg/Point"](x=tip[0], y=tip[1], z=tip[2]))


def parameter_event(ns, node, changed=(), new=()):
    def param(name, value):
        empty = dict(bool_value=False, integer_value=0, double_value=0.0, string_value="",
                     byte_array_value=np.zeros(0, dtype=np.uint8),
                     bool_array_value=np.zeros(0, dtype=bool),
                     integer_array_value=np.zeros(0, dtype=np.int64),
                     double_array_value=np.zeros(0), string_array_value=[])
        if isinstance(value, str):
            empty.update(type=4, string_value=value)
        else:
            empty.update(type=3, double_value=float(value))
        return T["rcl_interfaces/msg/Parameter"](
            name=name, value=T["rcl_interfaces/msg/ParameterValue"](**empty))

    return T[PEV](stamp=stamp(ns), node=node,
                  new_parameters=[param(n, v) for n, v in new],
                  changed_parameters=[param(n, v) for n, v in changed], deleted_parameters=[])


class BagWriter:
    """Write (topic, type, receive time, message) into a rosbag2 bag with rosbags."""

    def __init__(self, path: Path, storage: str = "mcap", version: int = 9):
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(path, version=version, storage_plugin=plugin)
        self.connections = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def meta(self, key: str, value: str) -> None:
        self.writer.set_custom_data(key, value)

    def write(self, topic: str, msgtype: str, recv_ns: int, msg) -> None:
        if topic not in self.connections:
            msgdef, rihs01 = message_definition(TS, msgtype)
            self.connections[topic] = self.writer.add_connection(
                topic, msgtype, msgdef=msgdef, rihs01=rihs01, offered_qos_profiles=[QOS])
        self.writer.write(self.connections[topic], int(recv_ns),
                          bytes(TS.serialize_cdr(msg, msgtype)))


# -- a realtime-like run with known timing ----------------------------------------------------

T0 = 1_800_000_000 * 10**9  # wall-clock start of the plant (ns)


def make_realtime_inputs(seed: int = 7, n: int = 3000, change_at: int = 2000):
    """The generated truth: command stamps, measurement stamps, arrival times, Δt, dropped."""
    rng = np.random.default_rng(seed)
    dt = np.where(np.arange(n) < change_at, 0.001, 0.002)
    # sample instants: nominal Δt plus jitter, a few long gaps (missed ticks)
    jitter = rng.normal(0.0, 20e-6, n)
    gaps = rng.random(n) < 0.01
    periods = dt + jitter + np.where(gaps, dt, 0.0)
    periods[0] = 0.0
    stamp_ns = T0 + 500_000 + np.cumsum(np.rint(periods * 1e9)).astype(np.int64)
    # measurement stamps on the plant's 1 ms grid just before each sample
    meas_ns = T0 + ((stamp_ns - T0) // 1_000_000) * 1_000_000
    latency_ns = np.rint((300e-6 + rng.exponential(250e-6, n)) * 1e9).astype(np.int64)
    received_ns = meas_ns + latency_ns
    for i in range(1, n):  # commands arrive in order
        received_ns[i] = max(received_ns[i], received_ns[i - 1] + 1000)
    latency_ns = received_ns - meas_ns
    missed = np.cumsum(gaps).astype(np.int64)
    late = np.cumsum(latency_ns > dt * 1e9).astype(np.int64)
    dropped = {100, 101, 1500}  # commands lost before the recorder (not in the bag)
    return dict(n=n, dt=dt, stamp_ns=stamp_ns, meas_ns=meas_ns, received_ns=received_ns,
                missed=missed, late=late, dropped=dropped, change_at=change_at)


def write_realtime_bag(path: Path, truth: dict, storage: str) -> dict:
    n = truth["n"]
    change_event_ns = int(truth["stamp_ns"][truth["change_at"]] - 300_000)
    with BagWriter(path, storage) as bag:
        bag.meta("case", "fig8")
        # pre-start states (HOLD, stamp 0), as the plant publishes them while waiting
        for seq in range(3):
            bag.write("/plant_state", PLANT, T0 - 10**9 + seq, plant_state(
                seq, 0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.5, (1, 0, 5), 2, 0, 0, 0))
        # the first RUNNING state: the plant's time origin, no command applied yet
        bag.write("/plant_state", PLANT, T0 + 10_000, plant_state(
            3, T0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.5, (1, 0, 5), 0, 0, 0, 0))
        base = 4
        bag.write("/parameter_events", PEV, T0 - 5 * 10**8, parameter_event(
            0, "/plant", new=[("case", "fig8")]))
        for i in range(n):
            s, m, r = (int(truth[k][i]) for k in ("stamp_ns", "meas_ns", "received_ns"))
            mode = 0 if i < 1000 else 1
            if i == truth["change_at"]:
                bag.write("/parameter_events", PEV, change_event_ns + 1000, parameter_event(
                    change_event_ns, "/observer", changed=[("sample_period", 0.002)]))
                # another node's parameter of the same name is not the observer's Δt
                bag.write("/parameter_events", PEV, change_event_ns + 2000, parameter_event(
                    change_event_ns, "/plant", changed=[("sample_period", 0.5)]))
            bag.write("/tip_measurement", TIP, m + 50_000, tip_measurement(i, m, (1, 1, 1)))
            if i not in truth["dropped"]:
                bag.write("/joint_command", CMD, s + 100_000, command(
                    i, s, i, m, mode, float(truth["dt"][i]), int(truth["missed"][i])))
            bag.write("/observer_state", OBS, s + 120_000, observer_state(
                i, s, mode, float(truth["dt"][i]), int(truth["missed"][i]),
                int(truth["late"][i])))
            # the plant reports the command it applied (twice: it publishes at its own rate)
            for rep in range(2):
                ns = r + rep * 500
                bag.write("/plant_state", PLANT, ns + 10_000, plant_state(
                    base, ns, 0.001 * i, 1.5, 0.0, 0.0, 0.001 * i, 1.5, (1, 0, 5), 0, i, s, r))
                base += 1
        bag.write("/rosout", LOG, T0, T[LOG](stamp=stamp(T0), level=20, name="plant",
                                              msg="plant ready: case fig8, realtime", file="x",
                                              function="f", line=1))
    return {"plant_states": 4 + 2 * n,
            "commands": n - len([i for i in truth["dropped"] if i < n])}


def expected_timing(truth: dict) -> dict:
    """Periods and latencies computed from the generated truth (not with the analysis code)."""
    present = [i for i in range(truth["n"]) if i not in truth["dropped"]]
    periods, errors = [], []
    for a, b in zip(present[:-1], present[1:]):
        if b == a + 1:
            p = (truth["stamp_ns"][b] - truth["stamp_ns"][a]) * 1e-9
            periods.append(p)
            errors.append(abs(p - truth["dt"][b]))
    latencies = [(truth["received_ns"][i] - truth["meas_ns"][i]) * 1e-9 for i in present]
    return {
        "period_p50_s": float(np.percentile(periods, 50)),
        "period_p99_s": float(np.percentile(periods, 99)),
        "period_error_p99_s": float(np.percentile(errors, 99)),
        "latency_p50_s": float(np.percentile(latencies, 50)),
        "latency_p99_s": float(np.percentile(latencies, 99)),
        "latency_max_s": float(max(latencies)),
        "periods": len(periods),
        "latencies": len(latencies),
        "missed_from_periods": int(sum(max(0, round(p / truth["dt"][b]) - 1) for p, b in zip(
            periods, [b for a, b in zip(present[:-1], present[1:]) if b == a + 1]))),
    }


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_timing_of_a_synthetic_bag(tmp_path, storage):
    truth = make_realtime_inputs()
    bag = tmp_path / "bag"
    written = write_realtime_bag(bag, truth, storage)
    result = analyze(bag)
    expected = expected_timing(truth)
    for key in ("period_p50_s", "period_p99_s", "period_error_p99_s", "latency_p50_s",
                "latency_p99_s", "latency_max_s"):
        assert result[key] == pytest.approx(expected[key], rel=1e-9, abs=1e-12), key
    assert result["periods"] == expected["periods"]
    assert result["latencies"] == expected["latencies"]
    assert result["missed_samples_from_periods"] == expected["missed_from_periods"]
    assert result["missed_samples"] == int(truth["missed"][-1])
    assert result["late_samples"] == int(truth["late"][-1])
    # the Δt change of the observer, at its time, effective with the first 2 ms command
    change_ns = int(truth["stamp_ns"][truth["change_at"]] - 300_000)
    assert len(result["sample_period_changes"]) == 1
    change = result["sample_period_changes"][0]
    assert change["value"] == 0.002
    assert change["time_s"] == pytest.approx((change_ns - T0) * 1e-9, abs=1e-12)
    assert change["effective_time_s"] == pytest.approx(
        (truth["stamp_ns"][truth["change_at"]] - T0) * 1e-9, abs=1e-12)
    n = truth["n"]
    assert result["messages"] == {"/joint_command": written["commands"],
                                  "/observer_state": n, "/parameter_events": 3,
                                  "/plant_state": written["plant_states"], "/rosout": 1,
                                  "/tip_measurement": n}
    assert result["sequences"]["/joint_command"]["missing"] == len(truth["dropped"])
    assert result["sequences"]["/tip_measurement"]["missing"] == 0
    # the summary: the case from the bag's metadata, the switch at the first FINE command
    assert result["case"] == "fig8"
    assert result["switch_time_s"] == pytest.approx((truth["meas_ns"][1000] - T0) * 1e-9)
    assert result["samples"] == written["commands"]
    assert result["sample_period_s"] == 0.001
    assert result["diverged"] is False
    # plant series: from the first RUNNING state, repeated stamps dropped
    series = read_bag(bag)
    assert series.t0_ns == T0
    assert np.all(np.diff(series.plant["stamp_ns"]) > 0)
    assert series.plant["stamp_ns"].size == 1 + 2 * n


def test_csv_and_plot(tmp_path):
    truth = make_realtime_inputs(n=1200, change_at=800)
    bag = tmp_path / "bag"
    write_realtime_bag(bag, truth, "mcap")
    out = tmp_path / "csv"
    png = tmp_path / "plot.png"
    proc = run_cli("analyze", str(bag), "--json", "--csv", str(out), "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["outputs"]["plot"] == str(png)
    assert png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (out / "series.csv").read_text().splitlines()
    assert lines[0].startswith("t_s,theta_deg,phi_deg,theta_tip_deg,phi_tip_deg")
    assert len(lines) == 1 + 1 + 2 * 1200
    commands = (out / "commands.csv").read_text().splitlines()
    assert len(commands) == 1 + 1200 - len([i for i in truth["dropped"] if i < 1200])
    changes = (out / "sample_period_changes.csv").read_text().splitlines()
    assert len(changes) == 2 and changes[1].split(",")[1] == "0.002"
    timing = (out / "timing.csv").read_text().splitlines()
    assert sum(1 for line in timing if line.startswith("period,")) == result["periods"]


# -- the offline run as a lockstep bag: the same summary ---------------------------------------


def write_lockstep_bag(path: Path, result, storage: str = "mcap", prefix: str = "") -> None:
    """The series of an offline run, published the way the lockstep plant and observer do."""
    dt = result.sample_period
    k_max = len(result.t) - 1
    ns_of = [int(round(t * 1e9)) for t in result.t]
    seq = 0
    with BagWriter(path, storage) as bag:
        for _ in range(3):  # the plant waits (HOLD, stamp 0) until its subscribers matched
            bag.write(f"{prefix}/plant_state", PLANT, T0 - 10**9 + seq, plant_state(
                seq, 0, result.theta[0], result.phi[0], 0.0, 0.0, 0.0, 0.0, (0, 0, 0), 2, 0,
                0, 0))
            seq += 1
        for k in range(k_max + 1):
            ns = ns_of[k]
            recv = T0 + k * 1_000_000
            status = 0 if k < k_max else 2  # the last state: stop time reached, HOLD
            cmd_seq = max(k - 1, 0)
            bag.write(f"{prefix}/tip_measurement", TIP, recv, tip_measurement(
                k, ns, result.tip[k]))
            for _ in range(1 if k < k_max else 3):  # HOLD republished at a low rate
                bag.write(f"{prefix}/plant_state", PLANT, recv + 10 + _, plant_state(
                    seq, ns, result.theta[k], result.phi[k], result.theta_dot[k],
                    result.phi_dot[k], result.theta_tip[k], result.phi_tip[k], result.tip[k],
                    status, cmd_seq, ns_of[cmd_seq], ns_of[cmd_seq]))
                seq += 1
            if k < k_max:
                bag.write(f"{prefix}/joint_command", CMD, recv + 20, command(
                    k, ns, k, ns, int(result.mode[k]), dt, 0, tuple(result.u[k])))


def offline_fig8():
    from flexarm_observer.simulation import simulate

    return simulate(*load_case("fig8"), sample_period=0.004, duration=8.0)


@pytest.fixture(scope="module")
def fig8_offline():
    return offline_fig8()


def assert_same_summary(got: dict, want: dict) -> None:
    for key in ("case", "sample_period_s", "converged", "diverged", "samples"):
        assert got[key] == want[key], key
    for key in ("settling_time_s", "switch_time_s", "final_tip_error_m"):
        assert got[key] == pytest.approx(want[key], abs=1e-9), key
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert got["final_state"][key] == want["final_state"][key], key
    assert got["final_state"]["tip"] == want["final_state"]["tip"]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_lockstep_bag_gives_the_offline_summary(tmp_path, fig8_offline, storage):
    bag = tmp_path / "bag"
    write_lockstep_bag(bag, fig8_offline, storage)
    result = analyze(bag, case="fig8")
    want = fig8_offline.summary_dict()
    assert want["converged"] and want["settling_time_s"] is not None
    assert_same_summary(result, want)
    assert result["period_p50_s"] == pytest.approx(0.004, abs=1e-9)
    assert result["period_p99_s"] == pytest.approx(0.004, abs=1e-9)


def test_namespaced_version8_bag(tmp_path, fig8_offline):
    """A bag like ``ros2 bag record`` writes under a namespace (version 8): found by type."""
    bag = tmp_path / "bag"
    dt = fig8_offline.sample_period
    with BagWriter(bag, "sqlite3", version=8) as writer:
        for k in range(len(fig8_offline.t)):
            ns = int(round(fig8_offline.t[k] * 1e9))
            r = fig8_offline
            writer.write("/arm1/plant_state", PLANT, T0 + k, plant_state(
                k, ns, r.theta[k], r.phi[k], r.theta_dot[k], r.phi_dot[k], r.theta_tip[k],
                r.phi_tip[k], r.tip[k], 0, 0, 0, 0))
            if k < len(r.t) - 1:
                writer.write("/arm1/joint_command", CMD, T0 + k, command(
                    k, ns, k, ns, int(r.mode[k]), dt, 0))
    result = analyze(bag, case="fig8")
    assert_same_summary(result, fig8_offline.summary_dict())


# -- bad bags: a clear one-line error from the CLI, exit code 2, no traceback ------------------


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "flexarm_bringup.cli", *args], env=env,
                          capture_output=True, text=True, timeout=120)


def good_bag(tmp_path: Path, storage: str = "mcap") -> Path:
    truth = make_realtime_inputs(n=300, change_at=200)
    bag = tmp_path / f"good-{storage}"
    write_realtime_bag(bag, truth, storage)
    return bag


def _truncate(path: Path, fraction: float = 0.5) -> None:
    os.truncate(path, int(path.stat().st_size * fraction))


def _bad_bags(tmp_path: Path) -> dict[str, Path]:
    import shutil

    bags = {}
    bags["missing"] = tmp_path / "no-such-bag"
    empty = tmp_path / "empty"
    empty.mkdir()
    bags["empty directory"] = empty
    good = good_bag(tmp_path)
    good_db = good_bag(tmp_path, "sqlite3")

    cut = tmp_path / "cut-off"  # a recording killed before its first complete message
    cut.mkdir()
    (cut / "cut-off_0.mcap").write_bytes((good / "good-mcap.mcap").read_bytes()[:40])
    bags["no metadata.yaml, nothing complete"] = cut

    malformed = tmp_path / "malformed"
    shutil.copytree(good, malformed)
    (malformed / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n : :")
    bags["malformed metadata"] = malformed

    wrong = tmp_path / "wrong-metadata"
    shutil.copytree(good, wrong)
    (wrong / "metadata.yaml").write_text("just: text\n")
    bags["metadata without bag information"] = wrong

    truncated = tmp_path / "truncated"
    shutil.copytree(good, truncated)
    _truncate(truncated / "good-mcap.mcap")
    bags["truncated mcap"] = truncated

    truncated_db = tmp_path / "truncated-db"
    shutil.copytree(good_db, truncated_db)
    _truncate(truncated_db / "good-sqlite3.db3")
    bags["truncated sqlite3"] = truncated_db

    garbage = tmp_path / "garbage"
    shutil.copytree(good, garbage)
    data = bytearray((garbage / "good-mcap.mcap").read_bytes())
    data[2000:30000] = np.random.default_rng(3).integers(0, 256, 28000, dtype=np.uint8).tobytes()
    (garbage / "good-mcap.mcap").write_bytes(bytes(data))
    bags["corrupted mcap"] = garbage

    not_bag = tmp_path / "notes.txt"
    not_bag.write_text("hello")
    bags["not a bag"] = not_bag
    return bags


def test_bad_bags_give_a_clear_error(tmp_path):
    bags = _bad_bags(tmp_path)
    for what, bag in bags.items():
        proc = run_cli("analyze", str(bag), "--json")
        assert proc.returncode == 2, (what, proc.returncode, proc.stdout, proc.stderr)
        assert "Traceback" not in proc.stderr, (what, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("flexarm analyze: error: "), (
            what, proc.stderr)
        assert proc.stdout == "", what
    # and the library raises BagError (a ValueError) for each of them
    for bag in bags.values():
        with pytest.raises(BagError):
            analyze(bag)


def test_a_killed_recording_is_recovered(tmp_path):
    """What a SIGKILLed recorder leaves (no metadata.yaml) is reindexed and gives the good
    bag's result; a file cut inside its only chunk has nothing complete: a clear error."""
    import shutil

    good = good_bag(tmp_path)
    want = analyze(good, case="fig8")
    killed = tmp_path / "killed"
    shutil.copytree(good, killed)
    (killed / "metadata.yaml").unlink()
    got = analyze(killed, case="fig8")
    assert any("recovered" in w for w in got["warnings"])
    for key in ("samples", "switch_time_s", "final_state", "period_p50_s", "latency_p99_s",
                "missed_samples", "sample_period_changes"):
        assert got[key] == want[key], key
    assert got["messages"] == want["messages"]
    assert (killed / "metadata.yaml").is_file()  # the bag is whole again
    cut = tmp_path / "cut"
    shutil.copytree(good, cut)
    (cut / "metadata.yaml").unlink()
    _truncate(cut / "good-mcap.mcap", 0.6)
    with pytest.raises(BagError, match="cannot reindex"):
        analyze(cut, case="fig8")


def test_bag_without_flexarm_topics(tmp_path):
    bag = tmp_path / "other"
    with BagWriter(bag) as writer:
        writer.write("/rosout", LOG, T0, T[LOG](stamp=stamp(T0), level=20, name="x", msg="hi",
                                                 file="f", function="g", line=1))
    proc = run_cli("analyze", str(bag))
    assert proc.returncode == 2 and "no flexarm messages" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_human_output(tmp_path):
    bag = good_bag(tmp_path)
    proc = run_cli("analyze", str(bag))
    assert proc.returncode == 0, proc.stderr
    assert "settling_time_s" in proc.stdout and "latency_p99_s" in proc.stdout
    assert "/joint_command" in proc.stdout


def test_nan_safe_percentiles():
    from flexarm_observer.trajectory import LoopTiming

    timing = LoopTiming.from_commands(np.array([0, 1, 2]), np.array([0, 10**6, 2 * 10**6]),
                                      np.array([0, 10**6, 2 * 10**6]),
                                      np.array([0.001] * 3)).summary()
    assert timing["period_p50_s"] == pytest.approx(0.001)
    assert timing["latency_p50_s"] is None
    assert math.isclose(timing["period_error_max_s"], 0.0, abs_tol=1e-15)


# -- a real lockstep run over DDS (flexarm run --record), analysed ---------------------------


def flexarm_argv() -> list[str]:
    import shutil

    path = shutil.which("flexarm")
    return [path] if path else [sys.executable, "-m", "flexarm_bringup.cli"]


@pytest.mark.integration
def test_lockstep_run_bag_equals_offline(tmp_path, ros_env):
    """``flexarm analyze`` on the bag of a lockstep run gives the offline summary."""
    pytest.importorskip("flexarm_bringup.graph")
    from flexarm_observer.simulation import simulate

    bag = tmp_path / "bag"
    run = subprocess.run(
        [*flexarm_argv(), "run", "--case", "fig8", "--dt", "0.004", "--mode", "lockstep",
         "--duration", "7", "--record", str(bag), "--work-dir", str(tmp_path / "work"),
         "--json"], env=ros_env, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    proc = subprocess.run([*flexarm_argv(), "analyze", str(bag), "--json"], env=ros_env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    want = simulate(*load_case("fig8"), sample_period=0.004, duration=7.0).summary_dict()
    assert want["converged"]
    assert_same_summary(got, want)
    assert got["case"] == "fig8"  # from the bag's metadata (the runner's --meta)
    # lockstep: every sample, exactly Δt apart in sim time, nothing missed
    assert got["period_p50_s"] == pytest.approx(0.004, abs=1e-12)
    assert got["period_p99_s"] == pytest.approx(0.004, abs=1e-12)
    assert got["missed_samples"] == 0
    for topic in ("/tip_measurement", "/joint_command", "/observer_state"):
        assert got["sequences"][topic]["missing"] == 0, topic
        assert got["sequences"][topic]["first"] == 0, topic
    assert got["messages"]["/joint_command"] == want["samples"]
