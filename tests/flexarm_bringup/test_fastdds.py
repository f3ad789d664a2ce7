"""The Fast DDS confinement profile: well-formed, and a node under it binds loopback only."""

from __future__ import annotations

import ipaddress
import re
import shutil
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from flexarm_bringup.fastdds import (
    DEFAULT_RECEIVE_BUFFER_BYTES,
    bound_udp_sockets,
    confine_to_loopback,
    interface_profile_xml,
    loopback_profile_xml,
    participant_ports,
    profile_variables,
    write_profile,
)

NS = {"d": "http://www.eprosima.com"}

PEER = """
import sys, time, rclpy
from std_msgs.msg import String
role, seconds = sys.argv[1], float(sys.argv[2])
rclpy.init()
node = rclpy.create_node("confined_" + role)
count = [0]
if role == "pub":
    pub = node.create_publisher(String, "confined_topic", 10)
    node.create_timer(0.05, lambda: pub.publish(String(data="x")))
else:
    node.create_subscription(String, "confined_topic",
                             lambda m: count.__setitem__(0, count[0] + 1), 10)
end = time.monotonic() + seconds
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print("received", count[0], flush=True)
node.destroy_node()
rclpy.shutdown()
"""


def _receive_buffers(pid: int) -> dict[int, int]:
    """{local port: receive buffer the kernel granted (bytes, ``ss``'s rb)} of ``pid``'s UDP
    sockets."""
    out = subprocess.run(["ss", "-uamnp"], capture_output=True, text=True, check=True).stdout
    found = {}
    for head, rb in re.findall(r"^(\S+\s+\d+\s+\d+\s+\S+:\d+\s.*?)\n\s*skmem:\(\S*?rb(\d+)",
                               out, flags=re.M):
        if f"pid={pid}," in head:
            found[int(head.split()[3].rsplit(":", 1)[1])] = int(rb)
    return found


def test_profile_lists_the_addresses_and_peers(tmp_path):
    xml = interface_profile_xml(["10.231.0.1"], peers=["10.231.0.2", "10.231.0.1"],
                                max_participants=8)
    root = ET.fromstring(xml)
    allow = [a.text for a in root.iterfind(".//d:interfaceWhiteList/d:address", NS)]
    peers = [a.text for a in root.iterfind(".//d:initialPeersList//d:address", NS)]
    assert allow == ["10.231.0.1"]
    assert peers == ["10.231.0.1", "10.231.0.2"]
    assert root.find(".//d:useBuiltinTransports", NS).text == "false"
    assert root.find(".//d:maxInitialPeersRange", NS).text == "8"
    assert root.find(".//d:receiveBufferSize", NS).text == str(DEFAULT_RECEIVE_BUFFER_BYTES)
    assert ET.fromstring(interface_profile_xml(["127.0.0.1"], receive_buffer_bytes=0)).find(
        ".//d:receiveBufferSize", NS).text == "0"
    with pytest.raises(ValueError):
        interface_profile_xml(["127.0.0.1"], receive_buffer_bytes=-1)
    participant = root.find(".//d:participant", NS)
    assert participant.get("is_default_profile") == "true"
    with pytest.raises(ValueError):
        interface_profile_xml(["not-an-address"])
    with pytest.raises(ValueError):
        interface_profile_xml([])
    path = write_profile(loopback_profile_xml(), tmp_path / "sub" / "p.xml")
    assert ET.parse(path).find(".//d:interfaceWhiteList/d:address", NS).text == "127.0.0.1"
    variables = profile_variables(path)
    assert variables["FASTDDS_DEFAULT_PROFILES_FILE"] == str(path.resolve())
    assert variables["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"


def _sockets_while_running(child, settle: float = 2.5) -> list[tuple[str, int]]:
    time.sleep(settle)
    assert child.poll() is None, child.output()
    return bound_udp_sockets(child.pid)


def test_confined_nodes_talk_and_bind_only_loopback(spawn, ros_env, tmp_path):
    env = confine_to_loopback(tmp_path, ros_env)
    subs = [spawn(["-c", PEER, "sub", "7"], env=env, name=f"sub{i}") for i in range(2)]
    pub = spawn(["-c", PEER, "pub", "5"], env=env, name="pub")
    confined = _sockets_while_running(pub)
    buffers = _receive_buffers(pub.pid) if shutil.which("ss") else None
    # the same node with the discovery range alone, for the record
    plain = spawn(["-c", PEER, "sub", "4"], env=dict(ros_env), name="plain")
    unconfined = _sockets_while_running(plain)
    for child in (*subs, pub, plain):
        assert child.wait(timeout=30) == 0, child.output()
    print(f"\nUDP sockets with the loopback profile: {confined}\n"
          f"with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST only: {unconfined}")
    assert confined, "no UDP socket found for the publisher"
    assert all(ipaddress.ip_address(a).is_loopback for a, _ in confined), confined
    if buffers is not None:
        # the profile's receive buffer on the participant's discovery and data ports (its send
        # sockets, on ephemeral ports, keep the default): Linux grants min(asked, rmem_max) and
        # reports twice that (its bookkeeping overhead)
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
        granted = 2 * min(DEFAULT_RECEIVE_BUFFER_BYTES, rmem_max)
        ports = participant_ports(int(ros_env["ROS_DOMAIN_ID"]))
        receiving = {port: rb for port, rb in buffers.items() if port in ports}
        assert len(receiving) >= 2, (buffers, sorted(ports)[:4])
        assert set(receiving.values()) == {granted}, (buffers, rmem_max)
    for sub in subs:
        received = int(sub.output().split("received")[-1].split()[0])
        assert received >= 50, sub.output()  # 100 published in 5 s at 20 Hz


def test_default_environment_confines_only_when_nothing_of_the_users_is_set(tmp_path,
                                                                            monkeypatch):
    from flexarm_plant.dds_profile import default_dds_environment, is_confined

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    env: dict[str, str] = {}
    assert default_dds_environment(env) == "SYSTEM_DEFAULT"  # unset: LOCALHOST, then confined
    assert is_confined(env)
    profile = env["FASTDDS_DEFAULT_PROFILES_FILE"]
    assert ET.parse(profile).find(".//d:interfaceWhiteList/d:address", NS).text == "127.0.0.1"
    assert Path(profile).read_text() == loopback_profile_xml()
    # a child whose runner reset the range to LOCALHOST but kept our profile: confined again
    inherited = dict(env, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    assert default_dds_environment(inherited) == "SYSTEM_DEFAULT"
    assert inherited["FASTDDS_DEFAULT_PROFILES_FILE"] == profile
    # already confined: unchanged
    again = dict(env)
    default_dds_environment(again)
    assert again == env
    # the user's own settings are kept as they are
    for extra in ({"FLEXARM_LOOPBACK_PROFILE": "0"},
                  {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"},
                  {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"},
                  {"FASTDDS_DEFAULT_PROFILES_FILE": str(tmp_path / "mine.xml")},
                  {"FASTDDS_BUILTIN_TRANSPORTS": "SHM"},
                  {"ROS_STATIC_PEERS": "127.0.0.1"},
                  {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}):
        user = dict(extra)
        before = dict(user)
        default_dds_environment(user)
        before.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        assert user == before, extra
        assert not is_confined(user)


def _executable(package: str, name: str) -> str:
    from conftest import INSTALL_DIR

    path = INSTALL_DIR / package / "lib" / package / name
    if not path.exists():
        pytest.skip(f"{path} not built (make setup)")
    return str(path)


@pytest.mark.integration
def test_plant_and_observer_started_as_ros2_run_does_bind_only_loopback(spawn, ros_env):
    """The installed executables with nothing but ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (as
    ``ros2 run`` starts them, the case's defaults): every UDP socket on 127.0.0.1, none on
    0.0.0.0 or the host's interface. The same plant with the opt-out, for the record."""
    assert "FASTDDS_DEFAULT_PROFILES_FILE" not in ros_env or "loopback" in ros_env[
        "FASTDDS_DEFAULT_PROFILES_FILE"]
    plant = spawn([_executable("flexarm_plant", "plant")], python=False, name="plant")
    observer = spawn([_executable("flexarm_observer", "observer")], python=False,
                     name="observer")
    plain = spawn([_executable("flexarm_plant", "plant"), "--ros-args", "-r",
                   "__node:=plain_plant"], env=dict(ros_env, FLEXARM_LOOPBACK_PROFILE="0"),
                  python=False, name="plain")
    time.sleep(4.0)
    sockets = {}
    for name, child in (("plant", plant), ("observer", observer), ("plain", plain)):
        assert child.poll() is None, child.output()
        sockets[name] = bound_udp_sockets(child.pid)
    print(f"\nUDP sockets: {sockets}")
    for name in ("plant", "observer"):
        # discovery and user traffic at least (metatraffic unicast, default unicast, sender)
        assert len(sockets[name]) >= 2, (name, sockets[name])
        bad = [s for s in sockets[name] if not ipaddress.ip_address(s[0]).is_loopback]
        assert not bad, f"{name} binds outside loopback: {bad}"


def test_domain_port_holders_finds_a_socket_on_a_participant_port():
    import os
    import socket

    from flexarm_bringup.fastdds import domain_port_holders, participant_ports

    domain = 231  # not used by the tests' domains (1..101)
    ports = participant_ports(domain, participants=2)
    assert ports == {65160: (0, "metatraffic"), 65161: (0, "user"),
                     65162: (1, "metatraffic"), 65163: (1, "user")}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 7400 + 250 * domain + 12))
        held = domain_port_holders(domain)
    mine = [h for h in held if os.getpid() in h["pids"]]
    assert mine == [{"port": 65162, "participant_id": 1, "kind": "metatraffic",
                     "address": "127.0.0.1", "pids": [os.getpid()], "comm": mine[0]["comm"]}]
    assert not [h for h in domain_port_holders(domain) if os.getpid() in h["pids"]]
