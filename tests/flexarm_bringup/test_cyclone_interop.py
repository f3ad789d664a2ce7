"""Another DDS vendor on the graph: an Eclipse Cyclone DDS participant reads the tip topic.

The participant (tests/_cyclone_peer.py, the ``cyclonedds`` package) declares IDL types
equivalent to our message and subscribes ``rt/tip_measurement`` on the test's domain,
loopback only: unicast on 127.0.0.1, no multicast, ``ParticipantIndex none`` and a peer list.
It joins a lockstep run that is already under way (the graph in its default environment, the
loopback profile), so its reliable reader matches the plant's writer mid-stream, the case a
vendor's late-join handling decides: from its first sample on it must receive every
measurement, in order, none lost, to the last one, and the run must converge and equal its
offline twin (the other vendor on the domain changes nothing in the loop).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("cyclonedds")

TESTS = Path(__file__).resolve().parents[1]
PEER = TESTS / "_cyclone_peer.py"


def flexarm_argv() -> list[str]:
    path = shutil.which("flexarm")
    return [path] if path else [sys.executable, "-m", "flexarm_bringup.cli"]


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _wait_for_measurement(context, sequence: int, run, timeout: float = 90.0) -> int:
    """Block until the plant has published measurement ``sequence`` (read here, best effort)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from flexarm_interfaces.msg import TipMeasurement

    node = rclpy.create_node("cyclone_test_watch", context=context)
    seen = [-1]
    node.create_subscription(TipMeasurement, "tip_measurement",
                             lambda m: seen.__setitem__(0, max(seen[0], int(m.sequence))),
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    deadline = time.monotonic() + timeout
    try:
        while seen[0] < sequence:
            assert run.poll() is None, "the run ended before the Cyclone participant joined"
            assert time.monotonic() < deadline, f"measurement {sequence} not seen in {timeout} s"
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        node.destroy_node()
    return seen[0]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_cyclone_participant_joining_mid_run_receives_every_tip_measurement(
        spawn, ros_env, rclpy_context, tmp_path):
    from _cyclone_peer import loopback_config
    from flexarm_bringup.cases import load_case
    from flexarm_observer.simulation import simulate

    dt, duration = 0.004, 16.0
    out, err = tmp_path / "run.out", tmp_path / "run.err"
    with out.open("w") as stdout, err.open("w") as stderr:
        run = subprocess.Popen(
            [*flexarm_argv(), "run", "--case", "fig8", "--dt", str(dt), "--mode", "lockstep",
             "--duration", str(duration), "--work-dir", str(tmp_path / "work"), "--json"],
            env=ros_env, stdout=stdout, stderr=stderr)
    try:
        joined_after = _wait_for_measurement(rclpy_context, 200, run)
        config = tmp_path / "cyclonedds.xml"
        config.write_text(loopback_config(participant_index="none"))
        seen = tmp_path / "cyclone.json"
        peer = spawn([str(PEER), "--domain", ros_env["ROS_DOMAIN_ID"], "--out", str(seen),
                      "--lifetime", "240"], env=dict(ros_env, CYCLONEDDS_URI=config.as_uri()),
                     name="cyclone")
        run.wait(timeout=240)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err.read_text()[-3000:]
    result = json.loads(out.read_text())
    assert peer.stop() == 0, peer.output()
    cyclone = read_json(seen)
    assert cyclone and cyclone.get("done"), peer.output()

    measurements = result["nodes"]["plant"]["measurements"]
    assert measurements == result["samples"] == round(duration / dt), json.dumps(
        {"measurements": measurements, "samples": result["samples"],
         "plant": result["nodes"].get("plant"), "messages": result.get("messages")})
    got = cyclone["sequences"]
    print(f"\ncyclone started after measurement {joined_after}, received {len(got)} of "
          f"{measurements} tip measurements "
          f"(first {got[:1]}, last {got[-1:]}; plant resent "
          f"{result['nodes']['plant'].get('resent_measurements')})")
    # from its match on every sample, in order, to the last; a measurement the plant resent
    # (lockstep: no command within command_timeout) is on the wire twice
    assert got, "the Cyclone participant received nothing"
    assert got[0] > joined_after, (got[0], joined_after)  # it joined mid-stream, as intended
    resent = result["nodes"]["plant"].get("resent_measurements", 0)
    assert sorted(set(got)) == list(range(got[0], measurements))
    assert measurements - got[0] <= len(got) <= measurements - got[0] + resent
    assert all(b >= a for a, b in zip(got, got[1:]))

    # the loop it watched: converged, and equal to its offline twin
    offline = simulate(*load_case("fig8"), sample_period=dt, duration=duration).summary_dict()
    assert result["converged"] and offline["converged"] and not result["diverged"]
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert abs(result["final_state"][key] - offline["final_state"][key]) <= 1e-9, key
    assert result["settling_time_s"] == pytest.approx(offline["settling_time_s"], abs=1e-9)
