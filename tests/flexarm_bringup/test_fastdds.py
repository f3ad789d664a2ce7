"""The Fast DDS confinement profile: well-formed, and a node under it binds loopback only."""

from __future__ import annotations

import ipaddress
import time
import xml.etree.ElementTree as ET

import pytest

from flexarm_bringup.fastdds import (
    bound_udp_sockets,
    confine_to_loopback,
    interface_profile_xml,
    loopback_profile_xml,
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
    # the same node with the discovery range alone, for the record
    plain = spawn(["-c", PEER, "sub", "4"], env=dict(ros_env), name="plain")
    unconfined = _sockets_while_running(plain)
    for child in (*subs, pub, plain):
        assert child.wait(timeout=30) == 0, child.output()
    print(f"\nUDP sockets with the loopback profile: {confined}\n"
          f"with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST only: {unconfined}")
    assert confined, "no UDP socket found for the publisher"
    assert all(ipaddress.ip_address(a).is_loopback for a, _ in confined), confined
    for sub in subs:
        received = int(sub.output().split("received")[-1].split()[0])
        assert received >= 50, sub.output()  # 100 published in 5 s at 20 Hz
