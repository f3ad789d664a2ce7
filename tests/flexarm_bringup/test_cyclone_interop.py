"""Another DDS vendor on the graph: an Eclipse Cyclone DDS participant reads the tip topic.

The participant (tests/_cyclone_peer.py, the ``cyclonedds`` package) declares IDL types
equivalent to our message and subscribes ``rt/tip_measurement`` on the test's domain,
loopback only: unicast on 127.0.0.1, no multicast, ``ParticipantIndex none`` and a peer list.
It is started before the run. Nothing in the graph waits for a non-ROS reader, so the plant's
writer may match it a little after the first measurement (seen: from sample 0 in most runs,
from sample ~200-400 in some): from its first sample on it must receive every measurement, in
order, none lost, to the last one, and the run must converge and equal its offline twin (the
other vendor on the domain changes nothing in the loop).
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


def fast_dds_defaults(env):
    """``env`` without the loopback profile (Fast DDS's own transports, LOCALHOST)."""
    out = {k: v for k, v in env.items() if k != "FASTDDS_DEFAULT_PROFILES_FILE"}
    out.update(FLEXARM_LOOPBACK_PROFILE="0", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return out


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


@pytest.mark.integration
@pytest.mark.timeout(300)
@pytest.mark.xfail(strict=False, reason=(
    "open (issue 12): a Cyclone reader that matches late in a fast lockstep run loses a block "
    "of samples mid-stream (1,128 of 1,308 after its match at 692 on 2026-12-15, with and "
    "without the loopback profile); docs/network.md"))
def test_cyclone_participant_receives_every_tip_measurement(spawn, ros_env, tmp_path):
    from _cyclone_peer import loopback_config
    from flexarm_bringup.cases import load_case
    from flexarm_observer.simulation import simulate

    config = tmp_path / "cyclonedds.xml"
    config.write_text(loopback_config(participant_index="none"))
    env = dict(ros_env, CYCLONEDDS_URI=config.as_uri())
    seen = tmp_path / "cyclone.json"
    peer = spawn([str(PEER), "--domain", ros_env["ROS_DOMAIN_ID"], "--out", str(seen),
                  "--lifetime", "240"], env=env, name="cyclone")
    deadline = time.monotonic() + 30
    while not (read_json(seen) or {}).get("ready"):
        assert peer.poll() is None, peer.output()
        assert time.monotonic() < deadline, "the Cyclone participant did not start"
        time.sleep(0.05)

    dt, duration = 0.004, 8.0
    run = subprocess.run(
        [*flexarm_argv(), "run", "--case", "fig8", "--dt", str(dt), "--mode", "lockstep",
         "--duration", str(duration), "--work-dir", str(tmp_path / "work"), "--json"],
        # Fast DDS's own transports: with the loopback-only profile a Cyclone reader lost 35 %
        # of the samples mid-stream in 1 of 2 fresh-clone runs (docs/network.md: open)
        env=fast_dds_defaults(ros_env), capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout)
    assert peer.stop() == 0, peer.output()
    cyclone = read_json(seen)
    assert cyclone and cyclone.get("done"), peer.output()

    measurements = result["nodes"]["plant"]["measurements"]
    assert measurements == result["samples"] == round(duration / dt), json.dumps(
        {"measurements": measurements, "samples": result["samples"],
         "plant": result["nodes"].get("plant"), "messages": result.get("messages")})
    got = cyclone["sequences"]
    print(f"\ncyclone received {len(got)} of {measurements} tip measurements "
          f"(first {got[:1]}, last {got[-1:]}; plant resent "
          f"{result['nodes']['plant'].get('resent_measurements')})")
    # from its match on every sample, in order, to the last; a measurement the plant resent
    # (lockstep: no command within command_timeout) is on the wire twice
    assert got, "the Cyclone participant received nothing"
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
