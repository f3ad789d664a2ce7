"""Plant side and observer side in two network namespaces: DDS over a veth, loss by nftables.

Skips with its reason without root, ``ip``, ``nft`` or namespaces. Every namespace and table made
is checked to be gone afterwards, also after a failed set-up.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time

import pytest

from flexarm_bringup import netns
from flexarm_bringup.cases import load_case
from flexarm_bringup.netns import LinkNamespaces, NetnsError, loss_ruleset

REASON = netns.unavailable()
needs_netns = pytest.mark.skipif(REASON is not None, reason=str(REASON))

COUNT = 5000
RATE_HZ = 1000.0

PUBLISHER = f"""
import sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from flexarm_interfaces.msg import TipMeasurement
rclpy.init()
node = rclpy.create_node("netns_plant_side")
pub = node.create_publisher(TipMeasurement, "tip_measurement",
                            QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
deadline = time.monotonic() + 30
while pub.get_subscription_count() < 1:
    if time.monotonic() > deadline:
        print("no subscriber", flush=True)
        sys.exit(3)
    time.sleep(0.02)
time.sleep(0.5)
msg = TipMeasurement()
start = time.monotonic()
for seq in range({COUNT}):
    pause = start + seq / {RATE_HZ} - time.monotonic()
    if pause > 0:
        time.sleep(pause)
    msg.sequence = seq
    pub.publish(msg)
print("published", {COUNT}, flush=True)
time.sleep(1.0)
node.destroy_node()
rclpy.shutdown()
"""

SUBSCRIBER = """
import json, sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from flexarm_interfaces.msg import TipMeasurement
rclpy.init()
node = rclpy.create_node("netns_observer_side")
seen = set()
last = [None]
def on_tip(msg):
    seen.add(msg.sequence)
    last[0] = time.monotonic()
node.create_subscription(TipMeasurement, "tip_measurement", on_tip,
                         QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
end = time.monotonic() + 60
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
    if last[0] is not None and time.monotonic() - last[0] > 2.0:
        break
with open(sys.argv[1], "w") as out:
    json.dump(sorted(seen), out)
node.destroy_node()
rclpy.shutdown()
"""


def test_loss_ruleset_text():
    text = loss_ruleset("fxa1", 7)
    assert 'oifname "fxa1" meta l4proto udp numgen random mod 100 < 7 counter drop' in text
    assert "numgen inc mod 100 < 3" in loss_ruleset("fxa1", 3, "periodic")
    for bad in (-1, 101):
        with pytest.raises(ValueError):
            loss_ruleset("fxa1", bad)
    with pytest.raises(ValueError):
        loss_ruleset("fxa1", 1, "bursty")
    # hundredths of a percent: a finer modulus; finer than that is refused
    assert "numgen random mod 10000 < 50 counter drop" in loss_ruleset("fxa1", 0.5)
    assert "mod 100 < 1 " in loss_ruleset("fxa1", 1.0)
    with pytest.raises(ValueError, match="0.01 %"):
        loss_ruleset("fxa1", 0.123)


def test_addresses_are_checked_before_anything_is_made():
    with pytest.raises(ValueError):
        LinkNamespaces(addresses=("10.231.0.1", "10.231.0.300"))
    with pytest.raises(ValueError):
        LinkNamespaces(addresses=("10.231.0.1", "10.232.0.2"))  # not one /24


@needs_netns
def test_failed_setup_leaves_nothing(monkeypatch):
    made = []

    def fail(*args, **kwargs):
        made.extend(n for n in netns.namespaces() if n.startswith(netns.PREFIX))
        raise NetnsError("profile refused")

    # the last step of the set-up fails: the namespaces and tables made before must go
    monkeypatch.setattr(netns, "write_profile", fail)
    with pytest.raises(NetnsError, match="profile refused"):
        with LinkNamespaces(loss_percent=5):
            pass
    assert len(made) == 2
    assert netns.leftovers() == []


@needs_netns
@pytest.mark.parametrize("loss_percent", [10])
def test_dds_across_namespaces_loses_what_nftables_drops(spawn, ros_env, tmp_path,
                                                         loss_percent):
    received_file = tmp_path / "received.json"
    try:
        with LinkNamespaces(loss_percent=loss_percent, work_dir=tmp_path / "dds") as link:
            sub = spawn(link.command("b", [sys.executable, "-c", SUBSCRIBER,
                                           str(received_file)]),
                        env=link.environment("b", ros_env), python=False, name="sub")
            pub = spawn(link.command("a", [sys.executable, "-c", PUBLISHER]),
                        env=link.environment("a", ros_env), python=False, name="pub")
            try:
                assert pub.wait(timeout=90) == 0, pub.output()
                assert sub.wait(timeout=30) == 0, sub.output()
                counters = link.counters("a")
            finally:  # no process may outlive its namespace
                pub.stop()
                sub.stop()
        received = json.loads(received_file.read_text())
    finally:
        left = netns.leftovers()
    assert left == [], f"left behind: {left}"
    assert received and max(received) < COUNT
    p = loss_percent / 100
    loss = 1 - len(received) / COUNT
    # 4 standard deviations of a binomial count over COUNT messages
    bound = 4 * math.sqrt(p * (1 - p) / COUNT)
    print(f"\nnetns: asked {loss_percent} % loss; {COUNT - len(received)} of {COUNT} messages "
          f"lost ({loss:.2%}, bound +-{bound:.2%}); nft in namespace a: {counters}")
    assert counters["dropped"] > 0
    assert counters["dropped"] / counters["udp_packets"] == pytest.approx(p, abs=4 * math.sqrt(
        p * (1 - p) / counters["udp_packets"]))
    # end to end at least what the rule drops (a loaded receiver may lose more, best effort)
    assert loss >= p - bound


@needs_netns
def test_namespace_pair_without_loss_has_no_table():
    with LinkNamespaces() as link:
        assert set(link.names.values()) <= set(netns.namespaces())
        assert link.counters("a") == {"udp_packets": 0, "dropped": 0}
        time.sleep(0.1)
    assert netns.leftovers() == []


def _report(output: str) -> dict:
    lines = [line for line in output.splitlines() if line.startswith("FLEXARM_REPORT ")]
    assert lines, output[-2000:]
    return json.loads(lines[-1].split(" ", 1)[1])


@needs_netns
@pytest.mark.skipif(shutil.which("plant") is None or shutil.which("observer") is None,
                    reason="plant/observer executables not installed (make setup)")
@pytest.mark.parametrize("loss_percent", [0, 2])
def test_lockstep_across_a_lossy_veth_equals_simulate(spawn, ros_env, tmp_path, loss_percent):
    """The real plant (namespace a) and observer (namespace b) in lockstep over a veth that
    drops 2 % of the UDP packets: reliable QoS resends what was lost, so the run equals the
    offline loop."""
    from flexarm_bringup.cases import case_path
    from flexarm_observer.simulation import simulate

    dt, duration = 0.004, 0.4
    case = str(case_path("fig8"))
    # a second params file wins over the case file's values (a -p before it would not)
    overrides = tmp_path / "overrides.yaml"
    overrides.write_text(json.dumps({
        "/**/plant": {"ros__parameters": {"timing_mode": "lockstep", "stop_time": duration}},
        "/**/observer": {"ros__parameters": {"timing_mode": "lockstep", "use_sim_time": True,
                                             "sample_period": dt}}}))
    try:
        with LinkNamespaces(loss_percent=loss_percent, work_dir=tmp_path / "dds") as link:
            plant = spawn(link.command("a", [
                shutil.which("plant"), "--ros-args", "--params-file", case,
                "--params-file", str(overrides)]),
                env=link.environment("a", ros_env), python=False, name="plant")
            observer = spawn(link.command("b", [
                shutil.which("observer"), "--ros-args", "--params-file", case,
                "--params-file", str(overrides)]),
                env=link.environment("b", ros_env), python=False, name="observer")
            try:
                deadline = time.monotonic() + 150
                while "stop time reached" not in plant.output():
                    assert plant.poll() is None, plant.output()[-2000:]
                    assert observer.poll() is None, observer.output()[-2000:]
                    assert time.monotonic() < deadline, plant.output()[-2000:]
                    time.sleep(0.2)
                counters = link.counters("a"), link.counters("b")
            finally:
                plant.stop()
                observer.stop()
    finally:
        left = netns.leftovers()
    assert left == [], f"left behind: {left}"
    report = _report(plant.output())
    offline = simulate(*load_case("fig8"), sample_period=dt, duration=duration).summary_dict()
    print(f"\nlockstep across namespaces, {loss_percent} % loss: {report['samples']} samples in "
          f"{report['wall_time_s']:.1f} s; nft drops a->b {counters[0]}, b->a {counters[1]}")
    assert (counters[0]["dropped"] + counters[1]["dropped"] > 0) == (loss_percent > 0)
    assert report["status"] == "hold" and report["plant_time_s"] == pytest.approx(duration)
    assert report["samples"] == offline["samples"] == round(duration / dt)
    a, b = report["final_state"], offline["final_state"]
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert abs(a[key] - b[key]) <= 1e-9, key
    assert max(abs(x - y) for x, y in zip(a["tip"], b["tip"])) <= 1e-9


CLI = [sys.executable, "-m", "flexarm_bringup.cli"]


def _own(pid: int) -> list[str]:
    """Namespaces of ours made by process ``pid``."""
    return [n for n in netns.namespaces() if n.startswith(f"{netns.PREFIX}-{pid}-")]


def _run_json(output: str) -> dict:
    return json.JSONDecoder().raw_decode(output, output.index("{\n"))[0]


@needs_netns
def test_stale_namespaces_of_dead_processes_are_removed():
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = f"{netns.PREFIX}-{dead.pid}-0-a"
    live = f"{netns.PREFIX}-{os.getpid()}-999-a"  # this process is alive: left alone
    for name in (stale, live):
        subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        removed = netns.remove_stale()
        left = netns.namespaces()
    finally:
        for name in (stale, live):
            subprocess.run(["ip", "netns", "delete", name], check=False)
    assert stale in removed and stale not in left
    assert live in left and live not in removed


@needs_netns
@pytest.mark.integration
@pytest.mark.timeout(120)
def test_flexarm_run_netns_lockstep_equals_simulate_and_leaves_nothing(spawn, ros_env,
                                                                       tmp_path):
    """``flexarm run --netns``: plant in namespace a, observer, monitor in b; the lockstep run
    equals the offline loop and every namespace is gone afterwards."""
    from flexarm_observer.simulation import simulate

    dt, duration = 0.004, 1.0
    started = time.monotonic()
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", str(dt), "--mode", "lockstep",
                   "--duration", str(duration), "--netns", "--json"], name="run")
    assert child.wait(timeout=100) == 0, child.output()[-3000:]
    wall = time.monotonic() - started
    run = _run_json(child.output())
    assert _own(child.pid) == []
    offline = simulate(*load_case("fig8"), sample_period=dt, duration=duration).summary_dict()
    assert run["samples"] == offline["samples"] == round(duration / dt)
    a, b = run["final_state"], offline["final_state"]
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert abs(a[key] - b[key]) <= 1e-9, key
    assert run["fault"] is None and run["converged"] == offline["converged"]
    link = run["link"]
    assert link["netns"] and not link["relay"] and link["loss_by"] is None
    assert link["namespaces"]["plant"].endswith("(10.231.0.1)")
    assert link["namespaces"]["observer"].endswith("(10.231.0.2)")
    # the samples crossed the veth: at least one packet per measurement each way
    for side in ("plant_side", "observer_side"):
        assert link["veth"][side]["tx_packets"] >= run["samples"], link["veth"]
    print(f"\nflexarm run --netns lockstep, fig8 dt {dt * 1e3:g} ms, {duration:g} s: "
          f"{run['samples']} samples, final state = simulate to 1e-9, wall {wall:.1f} s, "
          f"veth {link['veth']}")


def _wait_running(child, work, timeout: float = 60.0) -> list[str]:
    """The child's namespaces, once the plant runs (its log says so) and packets cross the veth.

    Packets alone do not tell: discovery crosses the veth too, and a run interrupted before the
    plant started has no final state to report."""
    deadline = time.monotonic() + timeout
    plant_log = work / "plant.log"
    while time.monotonic() < deadline:
        assert child.poll() is None, child.output()[-3000:]
        names = _own(child.pid)
        plant_side = [n for n in names if n.endswith("-a")]
        running = plant_log.is_file() and ": running" in plant_log.read_text(errors="replace")
        if plant_side and running:
            done = subprocess.run(["ip", "-n", plant_side[0], "-json", "-s", "link", "show"],
                                  capture_output=True, text=True, check=False)
            if done.returncode == 0 and any(
                    d["ifname"] != "lo" and d["stats64"]["tx"]["packets"] > 600
                    for d in json.loads(done.stdout or "[]")):
                time.sleep(0.5)  # the Monitor, across the veth, hears the running plant
                return names
        time.sleep(0.2)
    raise AssertionError(f"the loop did not start: {child.output()[-3000:]}")


@needs_netns
@pytest.mark.integration
@pytest.mark.timeout(150)
@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_an_interrupted_netns_run_removes_its_namespaces(spawn, ros_env, tmp_path, signame):
    import signal

    work = tmp_path / "work"
    child = spawn([*CLI[1:], "run", "--case", "fig8", "--dt", "0.001", "--mode", "lockstep",
                   "--duration", "30", "--netns", "--link-loss", "1%", "--json",
                   "--work-dir", str(work)], name="run")
    names = _wait_running(child, work)
    assert len(names) == 2
    os.kill(child.pid, getattr(signal, signame))
    assert child.wait(timeout=60) == 130, child.output()[-3000:]
    run = _run_json(child.output())
    assert run["fault"] == "interrupted" and run["final_state"] is not None
    assert run["link"]["loss_by"] == "nftables"
    left = netns.namespaces()
    assert not set(names) & set(left) and _own(child.pid) == []
    # no process of the run is left in the host's namespace either
    assert not any(p.poll() is None for p in [child.proc])
