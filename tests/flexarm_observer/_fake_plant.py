"""A small fake plant for the observer's tests: the plant's side of the topics and handshake.

It publishes ``plant_state`` (WAITING with a session, or RUNNING) and ``tip_measurement``,
collects ``joint_command``, ``observer_state`` and ``observer_ready`` (reliable + transient
local), in this test process on the test's rclpy context.
"""

from __future__ import annotations

import time


class FakePlant:
    def __init__(self, context, mode: str):
        import rclpy
        from rclpy.experimental.events_executor import EventsExecutor
        from rclpy.task import Future

        from flexarm_interfaces.msg import (
            JointCommand,
            ObserverReady,
            ObserverState,
            PlantState,
            TipMeasurement,
        )
        from flexarm_observer.observer_node import READY_QOS
        from flexarm_plant.ros_support import STATE_QOS, control_qos

        self.node = rclpy.create_node("fake_plant", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.never = Future()
        self.commands: list = []
        self.states: list = []
        self.ready: list = []
        self.node.create_subscription(JointCommand, "joint_command", self.commands.append,
                                      control_qos(mode, subscription=True))
        self.node.create_subscription(ObserverState, "observer_state", self.states.append,
                                      STATE_QOS)
        self.node.create_subscription(ObserverReady, "observer_ready", self.ready.append,
                                      READY_QOS)
        self.tips = self.node.create_publisher(TipMeasurement, "tip_measurement",
                                               control_qos(mode))
        self.plant_state = self.node.create_publisher(PlantState, "plant_state", STATE_QOS)
        self.TipMeasurement, self.PlantState = TipMeasurement, PlantState
        self.sequence = 0

    def spin(self, seconds: float) -> None:
        self.executor.spin_until_future_complete(self.never, timeout_sec=seconds)

    def spin_until(self, condition, timeout: float, child=None) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if child is not None:
                assert child.poll() is None, f"observer exited:\n{child.output()}"
            assert time.monotonic() < deadline, "timed out"
            self.spin(0.02)

    def matched(self) -> bool:
        return (self.tips.get_subscription_count() > 0
                and self.plant_state.get_subscription_count() > 0
                and self.node.count_publishers("/joint_command") > 0)

    def publish_state(self, session: int, plant_time: float, tip, waiting: bool = True) -> None:
        msg = self.PlantState()
        msg.header.frame_id = "world"
        msg.sequence = self.sequence
        self.sequence += 1
        msg.session = session
        msg.time = float(plant_time)
        msg.tip_position.x, msg.tip_position.y, msg.tip_position.z = (float(v) for v in tip)
        msg.status = self.PlantState.STATUS_WAITING if waiting else self.PlantState.STATUS_RUNNING
        msg.reason = "observer ready" if waiting else ""
        self.plant_state.publish(msg)

    def wait_ready(self, session: int, timeout: float, child=None) -> object:
        """Publish WAITING every 0.1 s until an ObserverReady for ``session`` comes."""
        found = []

        def seen() -> bool:
            found[:] = [r for r in self.ready if r.session == session and r.ready]
            return bool(found)

        deadline = time.monotonic() + timeout
        while not seen():
            assert time.monotonic() < deadline, f"no ObserverReady for session {session}"
            if child is not None:
                assert child.poll() is None, f"observer exited:\n{child.output()}"
            self.publish_state(session, self._waiting_time, self._waiting_tip)
            self.spin(0.1)
        return found[0]

    def handshake(self, session: int, plant_time: float, tip, timeout: float = 30.0,
                  child=None):
        self._waiting_time, self._waiting_tip = plant_time, tip
        return self.wait_ready(session, timeout, child)

    def measure(self, seq: int, stamp_ns: int, tip) -> None:
        msg = self.TipMeasurement(sequence=seq)
        msg.header.frame_id = "world"
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 10**9)
        msg.tip_position.x, msg.tip_position.y, msg.tip_position.z = (float(v) for v in tip)
        self.tips.publish(msg)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
