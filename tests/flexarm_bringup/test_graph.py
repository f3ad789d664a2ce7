"""The node graph end to end: ``flexarm run`` and ``flexarm param`` with real processes over DDS.

Fast unit tests first (no DDS), then integration tests (each on its own ROS_DOMAIN_ID), then
the slow realtime ones (``-m slow``). The realtime runs ask for SCHED_FIFO when running as root:
the controller does not tolerate the timing noise of a loaded 2-core machine otherwise. Even
so this VM stalls every process now and then for several ms (a FIFO-priority 1 kHz sleep loop
in plain Python: about 7 gaps > 3 ms in 10 s, the longest ~8 ms); a stall longer than the
plant's actuation delay makes late commands, which can spoil a run. So the realtime tests
assert what holds even then: the run is well-formed, its late and missed samples are counted,
and its own offline twin (``flexarm replay``: the offline loop driven by the instants at which
the plant actually applied each command) gives the same verdict. Timing figures belong to
``flexarm bench loop`` and the sweeps, not to assertions.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from flexarm_bringup.cases import load_case

CLI = [sys.executable, "-m", "flexarm_bringup.cli"]
PRIORITY = ["--priority", "20"] if os.geteuid() == 0 else []


def _cli(args, env, timeout=60.0):
    return subprocess.run([*CLI, *args], env=env, capture_output=True, text=True, timeout=timeout)


def _run_json(child) -> dict:
    out = child.output()
    return json.JSONDecoder().raw_decode(out, out.index("{\n"))[0]


# -- unit ----------------------------------------------------------------------------------------
def test_overrides_match_what_the_nodes_get():
    from flexarm_bringup.graph import GraphConfig

    config = GraphConfig(case="fig8", mode="lockstep", sample_period=0.004, duration=2.5,
                         min_state_subscribers=1, record="/tmp/x")
    sections = config.overrides()
    assert sections["/**/plant"]["ros__parameters"] == {
        "timing_mode": "lockstep", "stop_time": 2.5, "min_state_subscribers": 2,
        "min_tip_subscribers": 2}
    assert sections["/**/observer"]["ros__parameters"] == {
        "timing_mode": "lockstep", "use_sim_time": True, "sample_period": 0.004}
    realtime = GraphConfig(case="fig8").node_overrides()
    assert realtime == {"plant": {"timing_mode": "realtime", "actuation_delay": 0.012},
                        "observer": {"timing_mode": "realtime", "use_sim_time": False,
                                     "actuation_delay": 0.012,
                                     "loop_variant": "delay_compensated"}}
    plain = GraphConfig(case="fig8", actuation_delay=None).node_overrides()
    assert plain["observer"] == {"timing_mode": "realtime", "use_sim_time": False}


def test_a_realtime_period_off_the_millisecond_grid_gets_a_plant_grid_of_its_own():
    from flexarm_bringup.graph import GraphConfig

    whole = GraphConfig(case="fig8", sample_period=0.004).node_overrides()["plant"]
    assert "integration_step" not in whole and "measurement_rate_hz" not in whole
    overrides = GraphConfig(case="fig8", sample_period=0.01228).node_overrides()
    plant, observer = overrides["plant"], overrides["observer"]
    step = plant["integration_step"]
    # 12.28 ms = 16 steps of 767,500 ns (13, 14 and 15 steps do not divide it in whole ns)
    assert round(step * 1e9) == 767_500 and round(step * 1e9) * 16 == 12_280_000
    assert plant["measurement_rate_hz"] == pytest.approx(1 / step)
    # the 12 ms delay rounded up to whole steps, the same for the observer's model
    assert plant["actuation_delay"] == observer["actuation_delay"] == pytest.approx(16 * step)
    given = GraphConfig(case="fig8", sample_period=0.01228,
                        plant_parameters={"measurement_rate_hz": 2000.0}).node_overrides()
    assert given["plant"]["measurement_rate_hz"] == 2000.0
    assert "integration_step" not in given["plant"]
    assert given["plant"]["actuation_delay"] == 0.012
    # 1,000,003 ns is prime: no step of 0.25-1 ms divides it, so the default grid stays
    prime = GraphConfig(case="fig8", sample_period=1.000003e-3).node_overrides()["plant"]
    assert "integration_step" not in prime and prime["actuation_delay"] == 0.012
    lockstep = GraphConfig(case="fig8", mode="lockstep", sample_period=0.01228).node_overrides()
    assert "integration_step" not in lockstep["plant"]


def test_environment_is_kept_whole_and_local(monkeypatch):
    from flexarm_bringup.graph import graph_environment

    base = {"PATH": "/bin", "LD_LIBRARY_PATH": "/x", "ROS_DOMAIN_ID": "17"}
    env, domain, picked = graph_environment(base=base)
    assert (domain, picked) == (17, False)
    assert env["LD_LIBRARY_PATH"] == "/x" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    env, domain, picked = graph_environment(
        base={"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_DOMAIN_ID": "3"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"  # the user's choice is kept
    env, domain, picked = graph_environment(base={})
    assert picked and 1 <= domain <= 101 and env["ROS_DOMAIN_ID"] == str(domain)
    env, domain, picked = graph_environment(domain_id=5, base={"ROS_DOMAIN_ID": "9"})
    assert (domain, picked) == (5, False)


def test_domain_in_use_sees_a_held_discovery_port():
    from flexarm_bringup.graph import _domain_ports, domain_in_use

    for domain in range(101, 60, -1):
        if not domain_in_use(domain):
            break
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("0.0.0.0", _domain_ports(domain)[1]))
        assert domain_in_use(domain)


def test_param_values_parse_like_ros2_param():
    from rcl_interfaces.msg import ParameterType

    from flexarm_bringup.commands.param import _coerce, parse_value

    assert parse_value("0.004") == 0.004
    assert parse_value("4") == 4 and _coerce(4, ParameterType.PARAMETER_DOUBLE) == 4.0
    assert parse_value("true") is True
    assert parse_value("[1.0, 2.5]") == [1.0, 2.5]
    assert parse_value("lockstep") == "lockstep"
    value = _coerce(parse_value("nan"), ParameterType.PARAMETER_DOUBLE)
    assert value != value  # NaN


def test_launch_file_mirrors_the_runner():
    """generate_launch_description, run with stand-ins for launch/launch_ros (not installed)."""
    from _launch import launch

    args, created = launch({"case": "fig8", "mode": "realtime", "sample_period": "0.004"})
    assert args == {"case": "fig8", "sample_period": "", "mode": "realtime", "duration": "0",
                    "actuation_delay": "", "params_file": ""}

    from flexarm_bringup.graph import GraphConfig

    expected = GraphConfig(case="fig8", mode="realtime", sample_period=0.004).node_overrides()
    for name, package in (("plant", "flexarm_plant"), ("observer", "flexarm_observer")):
        node = created[name]
        assert (node["package"], node["executable"]) == (package, name)
        params_file, overrides = node["parameters"]
        assert params_file.endswith(os.path.join("flexarm_bringup", "config", "fig8.yaml"))
        assert overrides == expected[name]


# -- integration ---------------------------------------------------------------------------------
@pytest.mark.integration
@pytest.mark.timeout(240)
def test_lockstep_run_equals_simulate(spawn, ros_env, tmp_path):
    from flexarm_observer.simulation import simulate

    dt, duration = 0.004, 2.5
    bag = tmp_path / "bag"
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", str(dt), "--mode", "lockstep",
                   "--duration", str(duration), "--json", "--record", str(bag),
                   "--work-dir", str(tmp_path / "run")], name="run")
    assert child.wait(timeout=200) == 0, child.output()
    run = _run_json(child)
    offline = simulate(*load_case("fig8"), sample_period=dt, duration=duration).summary_dict()
    a, b = run["final_state"], offline["final_state"]
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert abs(a[key] - b[key]) <= 1e-9, key
    assert max(abs(x - y) for x, y in zip(a["tip"], b["tip"])) <= 1e-9
    assert run["samples"] == offline["samples"] == round(duration / dt)
    assert run["switch_time_s"] == pytest.approx(offline["switch_time_s"], abs=1e-9)
    assert run["converged"] == offline["converged"] and run["diverged"] is False
    assert run["final_tip_error_m"] == pytest.approx(offline["final_tip_error_m"], abs=1e-9)
    assert run["samples_per_s"] > 0
    assert run["nodes"]["plant"]["status"] == "hold"
    # the recorder ran as one more process and got every sample
    assert (bag / "metadata.yaml").is_file()
    # every sequence is in the bag, once or more: a lockstep measurement that the observer was
    # slow to answer (a stall beyond the plant's command_timeout) is re-sent, and so is its
    # answer, which the recorder records again
    from rosbags.highlevel import AnyReader

    sequences: dict[str, list[int]] = {}
    with AnyReader([bag]) as reader:
        for connection, _stamp, raw in reader.messages():
            if connection.topic in ("/tip_measurement", "/joint_command"):
                msg = reader.deserialize(raw, connection.msgtype)
                sequences.setdefault(connection.topic, []).append(int(msg.sequence))
    recorder = run["nodes"]["recorder"]
    messages = run["messages"]  # loss accounting: published (the nodes' counts) and recorded
    for topic in ("/tip_measurement", "/joint_command"):
        got = sequences[topic]
        assert sorted(set(got)) == list(range(messages[topic]["published"])), topic
        assert recorder["topics"][topic]["recorded"] == messages[topic]["recorded"] == len(got)
        assert messages[topic]["lost"] == 0
    assert messages["/joint_command"]["published"] == run["nodes"]["observer"]["samples"]
    assert len(set(sequences["/joint_command"])) == run["samples"]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_param_cli_refuses_invalid_sample_periods_and_the_run_goes_on(
        spawn, ros_env, rclpy_context, tmp_path):
    """Refused values reach the caller and change nothing: the lockstep run still equals simulate.

    25,000 samples (20-40 s on this machine), so that the calls happen while it runs.
    """
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from flexarm_observer.simulation import simulate

    dt, duration = 0.001, 25.0
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", str(dt), "--mode", "lockstep",
                   "--duration", str(duration), "--json",
                   "--work-dir", str(tmp_path / "run")], name="run")
    got = _cli(["param", "get", "observer", "sample_period", "--timeout", "60"], ros_env, 90)
    assert got.returncode == 0, got.stderr
    assert float(got.stdout.strip()) == dt
    refused = _cli(["param", "set", "observer", "sample_period", "nan", "--timeout", "30"],
                   ros_env)
    assert refused.returncode == 1
    assert "sample_period" in refused.stderr and "out of range" in refused.stderr
    refused = _cli(["param", "set", "/observer", "sample_period", "0", "--timeout", "30"],
                   ros_env)
    assert refused.returncode == 1 and "positive" in refused.stderr, refused.stderr
    # errors name the parameter, the expected type and the allowed range
    refused = _cli(["param", "set", "observer", "sample_period", "abc", "--timeout", "30"],
                   ros_env)
    assert refused.returncode == 1
    assert "sample_period: expected double in [0, 0.1]" in refused.stderr, refused.stderr
    assert "'abc' (string)" in refused.stderr
    refused = _cli(["param", "set", "observer", "no_such_param", "3", "--timeout", "30"],
                   ros_env)
    assert refused.returncode == 1
    assert "no parameter 'no_such_param'" in refused.stderr and "sample_period" in refused.stderr
    described = _cli(["param", "describe", "observer", "sample_period", "--json",
                      "--timeout", "30"], ros_env)
    assert described.returncode == 0, described.stderr
    assert json.loads(described.stdout)["range"][1] == 0.1

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.create_node("param_test", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    try:
        client = AsyncParameterClient(node, "/observer")
        assert client.wait_for_services(timeout_sec=20.0)
        for value in (-1.0, 0.2, 1e9, "x", True):
            future = client.set_parameters([Parameter("sample_period", value=value)])
            executor.spin_until_future_complete(future, timeout_sec=10.0)
            result = future.result().results[0]
            assert not result.successful and result.reason, value
    finally:
        executor.shutdown()
        node.destroy_node()
    assert child.wait(timeout=240) == 0, child.output()
    run = _run_json(child)
    observer = run["nodes"]["observer"]
    assert observer["refused_sample_periods"] >= 1  # (the range refusals are rclpy's own)
    assert observer["sample_period_changes"] == 0 and observer["sample_period_s"] == dt
    assert run["nodes"]["plant"]["plant_time_s"] == pytest.approx(duration)
    offline = simulate(*load_case("fig8"), sample_period=dt, duration=duration).summary_dict()
    for key in ("theta", "phi", "theta_dot", "phi_dot"):  # unharmed: still the offline run
        assert abs(run["final_state"][key] - offline["final_state"][key]) <= 1e-9
    assert run["converged"] and run["settling_time_s"] == pytest.approx(
        offline["settling_time_s"], abs=1e-6)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_param_cli_reports_an_unreachable_node(ros_env):
    result = _cli(["param", "get", "observer", "sample_period", "--timeout", "1"], ros_env)
    assert result.returncode == 3
    assert "not reachable" in result.stderr and ros_env["ROS_DOMAIN_ID"] in result.stderr


# -- slow: realtime --------------------------------------------------------------------------------
class PlantClock:
    """Follows the plant's time from /plant_state (for timing a parameter change)."""

    def __init__(self, context):
        import rclpy
        from rclpy.experimental.events_executor import EventsExecutor
        from rclpy.task import Future

        from flexarm_interfaces.msg import PlantState
        from flexarm_plant.ros_support import STATE_QOS

        self.node = rclpy.create_node("plant_clock", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.never = Future()
        self.start = None
        self.t = None
        self.status = None
        self.node.create_subscription(PlantState, "plant_state", self._on_state, STATE_QOS)

    def _on_state(self, msg):
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if self.start is None and msg.status == msg.STATUS_RUNNING:
            self.start = stamp
        if self.start is not None:
            self.t = stamp - self.start
        self.status = msg.status

    def wait_until(self, t: float, child, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while self.t is None or self.t < t:
            assert child.poll() is None, child.output()
            assert time.monotonic() < deadline, "timed out waiting for the plant"
            self.executor.spin_until_future_complete(self.never, timeout_sec=0.005)

    def set_sample_period(self, value: float) -> None:
        from rclpy.parameter import Parameter
        from rclpy.parameter_client import AsyncParameterClient

        if not hasattr(self, "client"):
            self.client = AsyncParameterClient(self.node, "/observer")
            assert self.client.wait_for_services(timeout_sec=20.0)
        future = self.client.set_parameters([Parameter("sample_period", value=value)])
        self.executor.spin_until_future_complete(future, timeout_sec=10.0)
        assert future.result().results[0].successful

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def _realtime_fig8(spawn, tmp_path, duration: float, dt: float = 0.004, record=None):
    """``flexarm run`` of Fig 8 in realtime mode (FIFO priority where allowed), as a child."""
    extra = ["--record", str(record)] if record is not None else []
    return spawn([*CLI[1:], "run", "--case", "fig8", "--dt", str(dt), "--mode", "realtime",
                  "--duration", str(duration), "--json", *PRIORITY, *extra,
                  "--work-dir", str(tmp_path / "run")], name="run")


def _replay(bag, env) -> dict:
    """``flexarm replay BAG --json``: the run and its offline twin."""
    proc = _cli(["replay", str(bag), "--json"], env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _braked_by_the_watchdog(code: int, run: dict) -> bool:
    """True when a VM stall longer than the plant's watchdog timeout (>= 50 ms) stopped the
    commands and the plant braked the arm: then the run must say so (exit 4, the reason) and
    the arm must be at rest. Such a run has no twin to compare with."""
    if run["fault"] != "plant fault":
        return False
    plant = run["nodes"]["plant"]
    print(f"\nthe plant braked: {run['fault_detail']} (stale commands "
          f"{plant['stale_commands']}, late {plant['late_commands']})")
    assert code == 4 and run["fault_detail"].startswith("watchdog"), run
    assert plant["status"] == "fault"
    final = plant["final_state"]
    assert final["theta_dot"] == 0.0 and final["phi_dot"] == 0.0  # braked to rest
    return True


def _well_formed(run: dict) -> None:
    """What a realtime run's summary must carry whatever the VM did: its timing, counted."""
    for key in ("latency_p50_s", "latency_p99_s", "period_p50_s", "period_p99_s",
                "missed_samples", "late_samples", "samples"):
        assert run[key] is not None, key
    assert run["samples"] > 0 and run["missed_samples"] >= 0 and run["late_samples"] >= 0


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(400)
def test_realtime_converges_like_its_offline_twin(spawn, ros_env, tmp_path):
    """The default realtime graph (delay_compensated, 12 ms actuation delay), recorded: its
    verdict is its twin's, and a converged run settles where its twin does."""
    from dataclasses import replace

    from flexarm_bringup.graph import REALTIME_ACTUATION_DELAY
    from flexarm_observer.simulation import simulate

    dt, duration = 0.004, 9.0
    bag = tmp_path / "bag"
    child = _realtime_fig8(spawn, tmp_path, duration, dt, record=bag)
    code = child.wait(timeout=200)
    run = _run_json(child)
    _well_formed(run)
    if _braked_by_the_watchdog(code, run):
        return
    assert code == (0 if not run["diverged"] else 3), child.output()
    assert run["period_p50_s"] == pytest.approx(dt, rel=0.05)
    result = _replay(bag, ros_env)
    twin = result["twin"]
    case, params = load_case("fig8")
    loop = replace(params, variant="delay_compensated", actuation_delay=REALTIME_ACTUATION_DELAY)
    offline = simulate(case, controller_params=loop, sample_period=dt, duration=duration)
    print(f"\nrealtime t_s {run['settling_time_s']}, its twin {twin['settling_time_s']}, the "
          f"same loop with on-time commands {offline.settling_time_s:.4f}; late samples "
          f"{run['late_samples']}, missed {run['missed_samples']}, max tip difference "
          f"{result['max_tip_angle_difference_deg']} deg")
    assert result["same_verdict"], (run, twin)
    if run["converged"]:
        assert run["settling_time_s"] == pytest.approx(twin["settling_time_s"], rel=0.02)


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_sample_period_beyond_critical_diverges_and_the_plant_stops(
        spawn, ros_env, rclpy_context, tmp_path):
    """4 ms, then at t = 3 s `flexarm param set observer sample_period 0.03` from a second
    process (offline: diverges). The change lands when the client has discovered the observer
    (1.5-3 s here, more under load); the run is long enough for the divergence after it."""
    duration = 20.0
    child = _realtime_fig8(spawn, tmp_path, duration=duration)
    clock = PlantClock(rclpy_context)
    try:
        clock.wait_until(3.0, child)
        switched = _cli(["param", "set", "observer", "sample_period", "0.03",
                         "--timeout", "30"], ros_env)
        assert switched.returncode == 0, switched.stderr
        clock.wait_until(clock.t + 0.1, child)  # the plant time by which the change had landed
        changed_by = clock.t - 0.1
    finally:
        clock.close()
    code = child.wait(timeout=120)
    run = _run_json(child)
    assert run["nodes"]["observer"]["sample_period_changes"] == 1
    if _braked_by_the_watchdog(code, run):
        return  # the new parameter client's discovery can stall the loop (docs/network.md)
    assert code == 3, child.output()  # exit code of a diverged run
    assert run["diverged"] and not run["converged"] and run["fault"] == "diverged"
    plant = run["nodes"]["plant"]
    diverged_at = plant["divergence"]["time_s"]
    print(f"\nΔt = 0.03 s in place by t = {changed_by:.2f} s; diverged at t = {diverged_at:.2f} s")
    assert plant["status"] == "diverged" and 3.0 < diverged_at < duration - 0.5  # stopped early
    assert run["nodes"]["observer"]["sample_period_changes"] == 1


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_switching_back_in_time_recovers(spawn, ros_env, rclpy_context, tmp_path):
    """30 ms for 0.15 s of plant time, then 4 ms again: the loop settles (offline: within 0.3 s),
    unless the run counted late or missed samples (the offline loop has no runtime dt change to
    be a twin here)."""
    child = _realtime_fig8(spawn, tmp_path, duration=12.0)
    clock = PlantClock(rclpy_context)
    try:
        clock.wait_until(3.0, child)
        clock.set_sample_period(0.03)
        switched_at = clock.t
        clock.wait_until(switched_at + 0.15, child)
        clock.set_sample_period(0.004)
        back_at = clock.t
    finally:
        clock.close()
    code = child.wait(timeout=120)
    run = _run_json(child)
    _well_formed(run)
    assert run["nodes"]["observer"]["sample_period_changes"] == 2
    if _braked_by_the_watchdog(code, run):
        return
    timing_faults = run["late_samples"] + run["missed_samples"]
    assert (code == 0 and run["converged"]) or timing_faults > 0, (switched_at, back_at, run)


# -- honest exits ----------------------------------------------------------------------------------
def _children(pid: int) -> dict[str, int]:
    """The direct child processes of ``pid``: executable name -> pid."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as handle:
                fields = handle.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{entry}/cmdline", "rb") as handle:
                argv = handle.read().split(b"\0")
        except OSError:
            continue
        if int(fields[1]) == pid:
            for name in ("plant", "observer", "recorder"):
                if any(os.path.basename(a.decode(errors="replace")) == name
                       or a.decode(errors="replace").endswith(f".{name}_node")
                       or a.decode(errors="replace").endswith(f"bringup.{name}")
                       for a in argv if a):
                    found[name] = int(entry)
    return found


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_a_clean_run_exits_0_and_leaves_no_temp_dir(spawn, ros_env, tmp_path):
    env = {**ros_env, "TMPDIR": str(tmp_path)}
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", "0.004", "--mode", "lockstep",
                   "--duration", "1", "--json"], env=env, name="run")
    assert child.wait(timeout=200) == 0, child.output()
    run = _run_json(child)
    assert run["fault"] is None and run["work_dir"] is None and run["warnings"] == []
    assert not list(tmp_path.glob("flexarm-run-*"))


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_a_diverged_run_exits_3_with_its_summary(spawn, ros_env, tmp_path):
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", "0.004", "--mode", "lockstep",
                   "--duration", "5", "--json", "--param", "plant.divergence_fraction=0.01"],
                  name="run")
    assert child.wait(timeout=200) == 3, child.output()
    run = _run_json(child)
    assert run["fault"] == "diverged" and run["diverged"] and not run["converged"]
    assert run["final_state"] is not None


def _start_and_wait(spawn, ros_env, rclpy_context, tmp_path, *extra):
    env = {**ros_env, "TMPDIR": str(tmp_path)}
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", "0.001", "--mode", "lockstep",
                   "--duration", "12", "--json", *extra], env=env, name="run")
    clock = PlantClock(rclpy_context)
    try:
        clock.wait_until(1.0, child)
    finally:
        clock.close()
    return child


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_a_dead_observer_exits_5_with_the_summary(spawn, ros_env, rclpy_context, tmp_path):
    import signal

    child = _start_and_wait(spawn, ros_env, rclpy_context, tmp_path)
    os.kill(_children(child.pid)["observer"], signal.SIGKILL)
    assert child.wait(timeout=120) == 5, child.output()
    run = _run_json(child)
    assert run["fault"] == "observer died"
    assert run["final_state"] is not None and run["samples"] > 0
    assert "observer died" in child.output()
    assert not list(tmp_path.glob("flexarm-run-*"))


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_a_dead_recorder_leaves_the_loop_running(spawn, ros_env, rclpy_context, tmp_path):
    import signal

    child = _start_and_wait(spawn, ros_env, rclpy_context, tmp_path,
                            "--record", str(tmp_path / "bag"))
    os.kill(_children(child.pid)["recorder"], signal.SIGKILL)
    assert child.wait(timeout=240) == 4, child.output()
    run = _run_json(child)
    assert run["fault"] == "recorder died"
    assert any("recorder" in w for w in run["warnings"])
    # the loop went on to the end of the run
    assert run["nodes"]["plant"]["plant_time_s"] == pytest.approx(12.0)
    assert run["samples"] == 12000 and run["converged"]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_an_interrupted_run_exits_130_with_the_summary(spawn, ros_env, rclpy_context, tmp_path):
    import signal

    child = _start_and_wait(spawn, ros_env, rclpy_context, tmp_path)
    os.kill(child.pid, signal.SIGINT)
    assert child.wait(timeout=120) == 130, child.output()
    run = _run_json(child)
    assert run["fault"] == "interrupted" and run["interrupted"]
    assert run["final_state"] is not None
    assert not list(tmp_path.glob("flexarm-run-*"))


def test_an_interrupt_during_a_spawn_acts_after_the_process_is_registered():
    import signal as _signal

    from flexarm_bringup.runner import _deferred_interrupts

    registered = []
    with pytest.raises(KeyboardInterrupt):
        with _deferred_interrupts():
            _signal.raise_signal(_signal.SIGINT)  # what a Ctrl-C inside Popen would be
            registered.append("recorder")  # still runs: the interrupt waits for the block end
    assert registered == ["recorder"]
    assert _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler
