"""Peer process for tests/test_interfaces.py.

Publishes one of each flexarm_interfaces message, again and again, and serves
flexarm_interfaces/srv/Reset until it is interrupted or ``--lifetime`` seconds
have passed (so it can never outlive a crashed test for long).

``make_messages()`` is imported by the test too: it is the single source of the
expected values.
"""

from __future__ import annotations

import argparse
import sys
import time

TOPICS = {
    "tip": "flexarm_test/tip_measurement",
    "command": "flexarm_test/joint_command",
    "plant": "flexarm_test/plant_state",
    "observer": "flexarm_test/observer_state",
}
SERVICE = "flexarm_test/reset"
N_NODES = 12  # plant elements: arrays of this length
N_HAT = 4  # observer elements: state vectors of length 2 * N_HAT + 2


def _time(sec: int, nanosec: int):
    from builtin_interfaces.msg import Time

    return Time(sec=sec, nanosec=nanosec)


def _header(frame: str, sec: int, nanosec: int):
    from std_msgs.msg import Header

    return Header(stamp=_time(sec, nanosec), frame_id=frame)


def make_messages() -> dict:
    """One message of each type, with distinctive values in every field."""
    from geometry_msgs.msg import Point

    from flexarm_interfaces.msg import JointCommand, ObserverState, PlantState, TipMeasurement

    tip = TipMeasurement(
        header=_header("world", 1_700_000_001, 123_456_789),
        sequence=2**40 + 7,
        tip_position=Point(x=1.25, y=-0.5, z=0.125),
    )
    command = JointCommand(
        header=_header("observer", 1_700_000_002, 1),
        sequence=42,
        measurement_sequence=2**40 + 7,
        measurement_stamp=_time(1_700_000_001, 123_456_789),
        theta_acceleration=-3.5,
        phi_acceleration=0.015625,
        slide=0.3,
        mode=JointCommand.MODE_FINE,
        sample_period=0.004,
        missed_samples=3,
    )
    plant = PlantState(
        header=_header("world", 1_700_000_003, 999_999_999),
        sequence=2**63 + 5,
        theta=0.1,
        theta_dot=-0.2,
        phi=1.5707963267948966,
        phi_dot=0.25,
        slide=0.3,
        u_y=[1e-3 * i for i in range(1, N_NODES + 1)],
        u_y_dot=[-2e-3 * i for i in range(1, N_NODES + 1)],
        u_z=[3e-4 * i * i for i in range(1, N_NODES + 1)],
        u_z_dot=[(-1.0) ** i * 1e-2 for i in range(1, N_NODES + 1)],
        theta_tip=0.0123,
        phi_tip=-0.0456,
        torque_theta=12.5,
        torque_phi=-7.75,
        tip_position=Point(x=1.0, y=2.0, z=-3.0),
        command_sequence=41,
        command_stamp=_time(1_700_000_002, 1),
        command_received=_time(1_700_000_002, 2_000_000),
        status=PlantState.STATUS_HOLD,
    )
    observer = ObserverState(
        header=_header("observer", 1_700_000_004, 5),
        sequence=17,
        estimate_theta=[0.5 * i for i in range(2 * N_HAT + 2)],
        estimate_phi=[-0.25 * i for i in range(2 * N_HAT + 2)],
        mode=JointCommand.MODE_COARSE,
        delta=[0.001, -0.002, 0.003],
        sample_period=0.01,
        missed_samples=9,
        late_samples=2**33,
    )
    return {"tip": tip, "command": command, "plant": plant, "observer": observer}


def message_types() -> dict:
    from flexarm_interfaces.msg import JointCommand, ObserverState, PlantState, TipMeasurement

    return {
        "tip": TipMeasurement,
        "command": JointCommand,
        "plant": PlantState,
        "observer": ObserverState,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--lifetime", type=float, default=120.0)
    parser.add_argument("--period", type=float, default=0.1)
    args = parser.parse_args(argv)

    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from flexarm_interfaces.srv import Reset

    rclpy.init()
    node = rclpy.create_node("flexarm_interfaces_peer")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    messages = make_messages()
    types = message_types()
    publishers = {k: node.create_publisher(types[k], TOPICS[k], qos) for k in TOPICS}
    resets = 0

    def on_reset(request, response):
        nonlocal resets
        resets += 1
        response.success = True
        response.message = f"reset {resets}"
        return response

    node.create_service(Reset, SERVICE, on_reset)

    def publish_all():
        for key, pub in publishers.items():
            pub.publish(messages[key])

    node.create_timer(args.period, publish_all)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    print("peer ready", flush=True)
    deadline = time.monotonic() + args.lifetime
    try:
        while rclpy.ok() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
