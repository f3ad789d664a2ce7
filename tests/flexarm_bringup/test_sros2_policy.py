"""The SROS2 policy covers what the nodes really publish, subscribe and serve, and no more
commanders than intended."""

from __future__ import annotations

import shutil
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

POLICY = Path(__file__).resolve().parents[2] / "flexarm_bringup" / "config" / "sros2" / "policy.xml"


def _policy() -> dict[str, dict[str, set[str]]]:
    """{node: {'publish'|'subscribe'|'reply'|'request': {names}}} of the policy file."""
    root = ET.parse(POLICY).getroot()
    assert root.tag == "policy" and root.get("version") == "0.2.0"
    out: dict[str, dict[str, set[str]]] = {}
    for enclave in root.iterfind("enclaves/enclave"):
        assert enclave.get("path", "").startswith("/flexarm/")
        for profile in enclave.iterfind("profiles/profile"):
            rules = out.setdefault(profile.get("node"), {})
            for group in profile:
                items = {e.text.strip() for e in group}
                for verb in ("publish", "subscribe", "reply", "request"):
                    if group.get(verb) == "ALLOW":
                        rules.setdefault(verb, set()).update(items)
    return out


def test_only_the_intended_nodes_may_command_or_measure():
    policy = _policy()
    assert set(policy) == {"plant", "observer", "link", "recorder", "flexarm_run_monitor"}
    publishers = {topic: {node for node, rules in policy.items()
                          if topic in rules.get("publish", set())}
                  for topic in ("joint_command", "tip_measurement", "plant_state", "actuation",
                                "observer_ready")}
    assert publishers == {"joint_command": {"observer", "link"},
                          "tip_measurement": {"plant"}, "plant_state": {"plant"},
                          "actuation": {"plant"}, "observer_ready": {"observer"}}
    assert {n for n, r in policy.items() if "/plant/start" in r.get("request", set())} == {
        "flexarm_run_monitor"}


def _relative(name: str, node: str) -> str:
    prefix = f"/{node}/"
    return "~/" + name[len(prefix):] if name.startswith(prefix) else name.lstrip("/")


@pytest.mark.skipif(shutil.which("plant") is None or shutil.which("observer") is None,
                    reason="plant/observer executables not installed (make setup)")
def test_policy_covers_the_running_nodes(spawn, rclpy_context):
    import rclpy

    from flexarm_bringup.cases import case_path

    case = str(case_path("fig8"))
    for name in ("plant", "observer"):
        spawn([shutil.which(name), "--ros-args", "--params-file", case, "-p",
               "timing_mode:=realtime", *(["-p", "start_on_request:=true"]
                                          if name == "plant" else [])],
              python=False, name=name)
    node = rclpy.create_node("policy_probe", context=rclpy_context)
    policy = _policy()
    wanted = {"plant", "observer"}
    deadline = time.monotonic() + 30
    while wanted - set(node.get_node_names()) and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)  # the nodes' endpoints announced after the node itself
    for name in ("plant", "observer"):
        rules = policy[name]
        used = {
            "publish": node.get_publisher_names_and_types_by_node(name, "/"),
            "subscribe": node.get_subscriber_names_and_types_by_node(name, "/"),
            "reply": node.get_service_names_and_types_by_node(name, "/"),
            "request": node.get_client_names_and_types_by_node(name, "/"),
        }
        assert used["publish"], f"no publisher of {name} seen"
        for verb, entries in used.items():
            names = {_relative(topic, name) for topic, _ in entries}
            missing = names - rules.get(verb, set())
            assert not missing, f"{name}: {verb} {sorted(missing)} not allowed by {POLICY.name}"
    node.destroy_node()
