"""flexarm_interfaces: the definitions, and a round trip of every type between two processes."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

import _interfaces_peer as peer

PEER = Path(__file__).parents[1] / "_interfaces_peer.py"

EXPECTED_FIELDS = {
    "TipMeasurement": {
        "header": "std_msgs/Header",
        "sequence": "uint64",
        "tip_position": "geometry_msgs/Point",
    },
    "JointCommand": {
        "header": "std_msgs/Header",
        "sequence": "uint64",
        "session": "uint64",
        "measurement_sequence": "uint64",
        "measurement_stamp": "builtin_interfaces/Time",
        "theta_acceleration": "double",
        "phi_acceleration": "double",
        "slide": "double",
        "mode": "uint8",
        "sample_period": "double",
        "missed_samples": "uint64",
    },
    "PlantState": {
        "header": "std_msgs/Header",
        "sequence": "uint64",
        "session": "uint64",
        "time": "double",
        "theta": "double",
        "theta_dot": "double",
        "phi": "double",
        "phi_dot": "double",
        "slide": "double",
        "u_y": "sequence<double>",
        "u_y_dot": "sequence<double>",
        "u_z": "sequence<double>",
        "u_z_dot": "sequence<double>",
        "theta_tip": "double",
        "phi_tip": "double",
        "torque_theta": "double",
        "torque_phi": "double",
        "tip_position": "geometry_msgs/Point",
        "command_sequence": "uint64",
        "command_stamp": "builtin_interfaces/Time",
        "command_received": "builtin_interfaces/Time",
        "status": "uint8",
        "reason": "string",
    },
    "ObserverReady": {
        "header": "std_msgs/Header",
        "session": "uint64",
        "plant_state_sequence": "uint64",
        "plant_time": "double",
        "sample_period": "double",
        "loop_variant": "string",
        "ready": "boolean",
    },
    "ActuationEvent": {
        "header": "std_msgs/Header",
        "session": "uint64",
        "command_sequence": "uint64",
        "measurement_sequence": "uint64",
        "measurement_stamp": "builtin_interfaces/Time",
        "received": "builtin_interfaces/Time",
        "theta_acceleration": "double",
        "phi_acceleration": "double",
        "outcome": "uint8",
        "reason": "string",
    },
    "ObserverState": {
        "header": "std_msgs/Header",
        "sequence": "uint64",
        "estimate_theta": "sequence<double>",
        "estimate_phi": "sequence<double>",
        "mode": "uint8",
        "delta": "double[3]",
        "sample_period": "double",
        "missed_samples": "uint64",
        "late_samples": "uint64",
    },
}


def test_message_definitions():
    from flexarm_interfaces import msg, srv

    for name, fields in EXPECTED_FIELDS.items():
        cls = getattr(msg, name)
        actual = cls.get_fields_and_field_types()
        assert actual == fields, name
        assert list(actual) == list(fields), f"{name}: field order"

    assert (msg.JointCommand.MODE_COARSE, msg.JointCommand.MODE_FINE) == (0, 1)
    assert msg.JointCommand.MODE_HOLD == 2
    assert msg.PlantState.STATUS_RUNNING == 0
    assert (msg.PlantState.STATUS_WAITING, msg.PlantState.STATUS_FAULT) == (3, 4)
    assert msg.PlantState.STATUS_DIVERGED == 1
    assert msg.PlantState.STATUS_HOLD == 2

    assert srv.Reset.Request.get_fields_and_field_types() == {}
    assert srv.Reset.Response.get_fields_and_field_types() == {
        "success": "boolean",
        "message": "string",
    }


def test_msg_files_installed():
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("flexarm_interfaces"))
    for name in EXPECTED_FIELDS:
        assert (share / "msg" / f"{name}.msg").is_file()
    assert (share / "srv" / "Reset.srv").is_file()


def _assert_same(received, expected, path: str = "") -> None:
    """Field-by-field comparison, so a failure names the field."""
    fields = type(expected).get_fields_and_field_types()
    for field in fields:
        got, want = getattr(received, field), getattr(expected, field)
        where = f"{path}{field}"
        if hasattr(want, "get_fields_and_field_types"):
            _assert_same(got, want, where + ".")
        elif isinstance(want, float):
            assert got == want and not math.isnan(got), where
        elif isinstance(want, (int, str, bool)):
            assert got == want, where
        else:  # array.array or numpy array
            assert list(got) == list(want), where


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_round_trip_between_processes(spawn, rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from flexarm_interfaces.srv import Reset

    child = spawn([str(PEER), "--lifetime", "90"], name="peer")

    node = rclpy.create_node("flexarm_interfaces_test", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    try:
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        received: dict = {}
        types = peer.message_types()
        for key, topic in peer.TOPICS.items():
            node.create_subscription(
                types[key], topic, lambda m, k=key: received.setdefault(k, m), qos
            )

        deadline = time.monotonic() + 30.0
        while len(received) < len(peer.TOPICS) and time.monotonic() < deadline:
            assert child.poll() is None, f"peer exited early:\n{child.output()}"
            executor.spin_once(timeout_sec=0.1)
        missing = set(peer.TOPICS) - set(received)
        assert not missing, f"no message on {missing} within 30 s; peer log:\n{child.output()}"

        expected = peer.make_messages()
        for key, want in expected.items():
            got = received[key]
            assert type(got) is type(want)
            _assert_same(got, want, f"{key}.")
            assert got == want, key

        plant = received["plant"]
        assert len(plant.u_y) == peer.N_NODES
        assert plant.status == plant.STATUS_HOLD
        assert received["command"].mode == received["command"].MODE_FINE
        assert list(received["observer"].delta) == [0.001, -0.002, 0.003]

        client = node.create_client(Reset, peer.SERVICE)
        assert client.wait_for_service(timeout_sec=20.0), "Reset service not available"
        for expected_message in ("reset 1", "reset 2"):
            future = client.call_async(Reset.Request())
            executor.spin_until_future_complete(future, timeout_sec=20.0)
            assert future.done(), "Reset call timed out"
            response = future.result()
            assert response.success is True
            assert response.message == expected_message
    finally:
        executor.shutdown()
        node.destroy_node()

    assert child.stop() is not None
