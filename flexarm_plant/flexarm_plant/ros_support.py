"""ROS helpers shared by every flexarm node, the runner and the tools.

QoS profiles of the control and state topics, parameter declaration with descriptors, the
spin loop with SCHED_FIFO while spinning, and the ``main`` of a node executable
(:func:`run_node`), which defaults the discovery range to LOCALHOST when it is unset and then
confines Fast DDS to loopback (:func:`flexarm_plant.dds_profile.default_dds_environment`).
"""

from __future__ import annotations

import array
import copy
import gc
import json
import os
import signal
import sys
import time
from collections.abc import MutableMapping
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from .dds_profile import DEFAULT_DISCOVERY_RANGE as DEFAULT_DISCOVERY_RANGE
from .dds_profile import default_dds_environment as default_dds_environment
from .parameters import ARM_SCHEMA, PLANT_ARM_SCHEMA
from .parameters import TIMING_MODES as TIMING_MODES
from .schema import ParameterSpec, Schema


def default_discovery_range(env: MutableMapping[str, str] | None = None) -> str:
    """Set ``ROS_AUTOMATIC_DISCOVERY_RANGE`` to LOCALHOST in ``env`` (``os.environ``) if unset."""
    if env is None:
        env = os.environ
    if not env.get("ROS_AUTOMATIC_DISCOVERY_RANGE"):
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = DEFAULT_DISCOVERY_RANGE
    return env["ROS_AUTOMATIC_DISCOVERY_RANGE"]


FRAME_ID = "world"
REPORT_PREFIX = "FLEXARM_REPORT "

# -- QoS: shared by the nodes, the runner and anything that wants to listen
#: lockstep control topics: nothing may be lost (one sample in flight at a time).
LOCKSTEP_CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)
#: realtime control topics: the newest sample only; a lost one is replaced by the next.
REALTIME_CONTROL_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE)
#: realtime control subscriptions: best effort too, but deep (100 ms at 1 kHz), so that after a
#: stall of the reader the sample the loop needs is still there (late beats missed: a missed
#: sample breaks the estimator's timing, a late one only shifts one command).
REALTIME_SUBSCRIPTION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE)
#: state and diagnostic series (plant_state, observer_state): reliable with a deep queue.
STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE)
#: observer_ready (the start handshake): the observer's latest word reaches a plant that starts
#: later, and none is lost.
READY_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: the standard-type mirrors (RViz, PlotJuggler, Foxglove defaults).
MIRROR_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
CLOCK_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def control_qos(mode: str, subscription: bool = False) -> QoSProfile:
    """QoS of ``tip_measurement`` and ``joint_command`` in a timing mode."""
    if mode == "lockstep":
        return LOCKSTEP_CONTROL_QOS
    return REALTIME_SUBSCRIPTION_QOS if subscription else REALTIME_CONTROL_QOS


def with_deadline(profile: QoSProfile, seconds: float) -> QoSProfile:
    """A copy of ``profile`` with a DDS deadline of ``seconds``: offered by a publisher (it
    promises a sample at least that often; a gap fires its offered-deadline-missed event) or
    requested by a subscription. A subscription's requested deadline must be at least its
    publishers' offered one, or they do not match: so only publishers offer one here, and
    subscriptions keep the default (no deadline), compatible with any offer."""
    out = copy.copy(profile)
    out.deadline = Duration(nanoseconds=int(round(float(seconds) * 1e9)))
    return out


# -- parameter helpers
def declare(node: Node, name: str, default: Any, description: str, *, read_only: bool = False,
            fp_range: tuple[float, float] | None = None,
            int_range: tuple[int, int] | None = None, constraints: str = "") -> Any:
    """Declare one parameter with a descriptor and return its value."""
    descriptor = ParameterDescriptor(
        description=description, read_only=read_only, additional_constraints=constraints)
    if fp_range is not None:
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=float(fp_range[0]), to_value=float(fp_range[1]),
                               step=0.0)]
    if int_range is not None:
        descriptor.integer_range = [
            IntegerRange(from_value=int(int_range[0]), to_value=int(int_range[1]), step=1)]
    return node.declare_parameter(name, default, descriptor).value


def descriptor_of(spec: ParameterSpec) -> ParameterDescriptor:
    """The ROS parameter descriptor of a schema entry (ranges, read-only, constraints)."""
    unit = f" ({spec.unit})" if spec.unit else ""
    descriptor = ParameterDescriptor(
        description=spec.description + unit, read_only=spec.read_only,
        additional_constraints=spec.constraints)
    if spec.bounds is not None and spec.kind is float:
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=float(spec.bounds[0]), to_value=float(spec.bounds[1]),
                               step=0.0)]
    if spec.bounds is not None and spec.kind is int:
        descriptor.integer_range = [
            IntegerRange(from_value=int(spec.bounds[0]), to_value=int(spec.bounds[1]), step=1)]
    return descriptor


def declare_schema(node: Node, schema: Schema) -> dict[str, Any]:
    """Declare every parameter of ``schema`` on ``node``; return the validated edge values.

    A value from a params file or ``-p`` that the schema refuses raises
    :class:`~flexarm_plant.schema.ParameterError` naming the parameter (the node does not start).
    """
    values = {}
    for spec in schema:
        value = node.declare_parameter(spec.name, spec.default, descriptor_of(spec)).value
        values[spec.name] = spec.validate(value)
    return values


def _descriptions(schema: Schema) -> dict[str, str]:
    return {spec.name: spec.description + (f" ({spec.unit})" if spec.unit else "")
            for spec in schema}


#: The shared (``/**``) case parameters: the arm, the target, the initial state (paper units).
ARM_PARAMETER_DESCRIPTIONS = _descriptions(ARM_SCHEMA)
PLANT_PARAMETER_DESCRIPTIONS = _descriptions(PLANT_ARM_SCHEMA)


def declare_arm_parameters(node: Node, extra: dict[str, str] | None = None) -> dict[str, Any]:
    """Declare the case's arm parameters (read-only: the model is built once) and return them.

    ``extra`` (the plant): also the plant's own arm parameters (damping, hub).
    """
    return declare_schema(node, ARM_SCHEMA + PLANT_ARM_SCHEMA if extra else ARM_SCHEMA)


def time_msg(stamp_ns: int, msg: Time | None = None) -> Time:
    """Fill (or create) a builtin_interfaces/Time from integer nanoseconds."""
    msg = Time() if msg is None else msg
    msg.sec, msg.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return msg


def time_ns(msg: Time) -> int:
    return msg.sec * 1_000_000_000 + msg.nanosec


def doubles(values: np.ndarray) -> array.array:
    """A float64 ``array.array`` (what rosidl stores for sequence<double>) without a Python loop."""
    out = array.array("d")
    out.frombytes(np.ascontiguousarray(values, dtype=float).tobytes())
    return out


def sched_fifo(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` for every thread of this process (DDS threads included).

    Returns an error message when the OS refuses (no privilege), else None. 0: no change.
    """
    if priority <= 0:
        return None
    try:
        param = os.sched_param(int(priority))
        for tid in os.listdir("/proc/self/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, param)
    except (OSError, AttributeError) as error:
        return f"cannot set SCHED_FIFO priority {priority}: {error}"
    return None


def sched_other() -> None:
    """Every thread of this process back to the normal scheduler (before the teardown)."""
    try:
        tids = os.listdir("/proc/self/task")
        param = os.sched_param(0)
    except (OSError, AttributeError):
        return
    for tid in tids:
        try:
            os.sched_setscheduler(int(tid), os.SCHED_OTHER, param)
        except OSError:
            pass  # the thread has gone


def set_realtime_priority(node: Node, priority: int) -> str | None:
    """:func:`sched_fifo`, logged through ``node``."""
    message = sched_fifo(priority)
    if message is not None:
        node.get_logger().warning(message)
    elif priority > 0:
        node.get_logger().info(f"SCHED_FIFO priority {priority}")
    return message


def declare_priority(node: Node) -> int:
    return declare(
        node, "realtime_priority", 0,
        "SCHED_FIFO priority (1-99) for this process's threads at start, for realtime runs on a "
        "busy machine; 0 = the normal scheduler", read_only=True, int_range=(0, 99))


def print_report(report: dict) -> None:
    """The node's final report: one line on stdout that the runner collects."""
    print(REPORT_PREFIX + json.dumps(report, default=float), flush=True)


def spin(node: Node, priority: int = 0, stop: StopRequest | None = None) -> None:
    """Spin ``node`` on the EventsExecutor until ``stop`` is requested (or rclpy shutdown).

    ``priority`` > 0: SCHED_FIFO for the spinning only. It is raised after the start-up's
    garbage collection and dropped before the teardown, so that neither (10^5 objects, up to
    hundreds of ms of CPU) runs at real-time priority and stalls another real-time loop.

    ``EventsExecutor.spin()`` does not return on SIGINT with the pinned rclpy, so the loop spins
    for 0.2 s at a time (``spin_until_future_complete`` on a future that never completes:
    every event in that time, less per-event Python than ``spin_once``), checking ``rclpy.ok()``.
    """
    from rclpy.experimental.events_executor import EventsExecutor
    from rclpy.task import Future

    executor = EventsExecutor(context=node.context)
    executor.add_node(node)
    never: Future = Future()
    # Everything built so far (numpy, scipy, the models: some 10^5 objects) goes out of the
    # cyclic collector's reach, so that a full collection no longer stalls the loop for ms.
    gc.collect()
    gc.freeze()
    if priority > 0:
        set_realtime_priority(node, priority)  # the executor's threads exist now: all get it
    try:
        while rclpy.ok(context=node.context) and not (stop is not None and stop.requested):
            executor.spin_until_future_complete(never, timeout_sec=0.2)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A callback that was running when SIGINT/SIGTERM shut the context down fails to
        # publish ("publisher's context is invalid"): part of the shutdown, not an error.
        if rclpy.ok(context=node.context):
            raise
    finally:
        if priority > 0:
            sched_other()
        executor.shutdown()  # before destroying the node, or Fast DDS leaves /dev/shm files


class StopRequest:
    """SIGINT/SIGTERM as a request to stop spinning, with the context still valid.

    rclpy's own handlers shut the context down at the signal, so a node could no longer wait
    for its reliable subscribers (a recorder that lags after a stall) to acknowledge what it
    published: those samples were lost with the writer. These handlers only set a flag.
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}

    def install(self) -> StopRequest:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._on_signal)
        return self

    def _on_signal(self, signum, frame) -> None:
        if self.requested:  # a second signal: stop waiting, as rclpy's handler would
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


#: How long a stopping node waits, over all its reliable publishers, for its subscribers to
#: acknowledge every sample (well inside the runner's 5 s between SIGINT and SIGTERM).
ACK_WAIT_S = 2.0


def wait_for_acknowledgements(node: Node, budget: float = ACK_WAIT_S) -> list[str]:
    """Wait up to ``budget`` seconds in all until every reliable publisher of ``node`` has its
    samples acknowledged; the topics that were still waiting."""
    deadline = time.monotonic() + budget
    waiting = []
    for publisher in list(node.publishers):
        left = max(0.0, deadline - time.monotonic())
        try:
            done = publisher.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
        except Exception:  # noqa: BLE001 - a publisher already destroyed: nothing to wait for
            continue
        if not done:
            waiting.append(publisher.topic_name)
    return waiting


def run_node(factory, name: str, args: list[str] | None = None) -> int:
    """``main`` of a node executable: init, build ``factory()``, spin, report, tear down.

    The node's ``realtime_priority`` (if any) applies while it spins (:func:`spin`). SIGINT and
    SIGTERM stop the spinning (:class:`StopRequest`); before the node is destroyed, its reliable
    publishers wait for their subscribers' acknowledgements (:func:`wait_for_acknowledgements`),
    so a recorder still gets every sample. Start-up errors are printed as ``NAME: error: ...``
    (exit status 1); the report line is printed on every exit of a node that was built.
    """
    default_dds_environment()  # LOCALHOST when unset, then the loopback profile (dds_profile)
    stop = StopRequest().install()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = factory()
        spin(node, int(getattr(node, "realtime_priority", 0)), stop)
        if rclpy.ok(context=node.context):
            waiting = wait_for_acknowledgements(node)
            if waiting:
                node.get_logger().warning(
                    f"stopping with unacknowledged samples on {', '.join(waiting)}")
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as error:  # noqa: BLE001 - report start-up errors plainly
        print(f"{name}: error: {error}", file=sys.stderr, flush=True)
        return 1
    finally:
        if node is not None:
            print_report(node.report())
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    return 0
