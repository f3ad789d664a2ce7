"""``flexarm run`` as a library: start the graph, run it, stop it, summarise what it sent.

:func:`run_graph` starts the processes (:mod:`.runner`) in the order recorder, observer, plant;
the plant holds at ``t = 0`` until the observer and ``min_state_subscribers`` listeners (the
:class:`~.monitor.Monitor` in this process, the recorder) have matched and the runner has
called its ``~/start`` (:func:`~.monitor.start_plant`: once the Monitor and the recorder have
matched every topic), so every series starts at the first sample and no endpoint of the run is
matched while it runs. After the run, what the Monitor received becomes a
:class:`~flexarm_observer.trajectory.Trajectory` (:func:`~.monitor.run_trajectory`) whose
summary is the one of ``flexarm simulate`` (plus loop timing in realtime), and
:func:`loss_accounting` compares the recorder's counts with the publishers'.

The names of :mod:`.runner` are importable from here too (the launch file uses
``flexarm_bringup.graph.GraphConfig``).
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .cases import load_case
from .monitor import Monitor, progress_info, run_summary, run_trajectory, start_plant
from .runner import (  # noqa: F401 - the runner's names, importable from here
    DOMAIN_RANGE,
    NODE_EXECUTABLES,
    REALTIME_ACTUATION_DELAY,
    REPORT_PREFIX,
    Graph,
    GraphConfig,
    GraphError,
    NodeProcess,
    _domain_ports,
    domain_in_use,
    graph_environment,
    node_command,
    pick_domain_id,
    recorder_command,
)


@dataclass
class RunResult:
    """What :func:`run_graph` returns: the summary, the nodes' reports, the received series."""

    summary: dict[str, Any]
    reports: dict[str, Any]
    domain_id: int
    work_dir: Path
    monitor: Monitor | None = None
    interrupted: bool = False
    trajectory: Any = None  # flexarm_observer.trajectory.Trajectory
    #: what went wrong, or None: "interrupted", "plant died", "observer died", "diverged",
    #: "recorder died", "start-up failed", "wall-clock timeout", "no plant states received"
    fault: str | None = None
    #: the error behind the fault (with the log tail of a process that died)
    fault_detail: str | None = None
    warnings: list[str] = field(default_factory=list)
    #: what stood between plant and observer (:meth:`GraphConfig.link_description`) and the loss
    #: measured on it (:func:`measured_link`); None for the plain graph
    link: dict[str, Any] | None = None


#: After the run: the runner's Monitor takes what is still in flight until nothing new has
#: come for DRAIN_QUIET_S (s), at most DRAIN_MAX_S.
DRAIN_QUIET_S, DRAIN_MAX_S = 0.3, 3.0


def run_graph(config: GraphConfig, *, domain_id: int | None = None, work_dir: str | None = None,
              wall_timeout: float | None = None, startup_timeout: float = 60.0,
              progress: Callable[[dict], None] | None = None,
              on_domain: Callable[[int, bool], None] | None = None,
              keep_monitor: bool = False, keep_logs: bool = True) -> RunResult:
    """Start the graph, run ``config.duration`` of plant time, stop it, summarise what was received.

    With ``config.netns`` the plant runs in one network namespace and everything else (the
    observer, the relay, the recorder and this process's Monitor) in the other, joined by a veth
    (:class:`~.netns.LinkNamespaces`, ``link.loss`` dropped by its nftables rule); the
    namespaces are removed before this returns, also after a failure or an interrupt
    (Ctrl-C, SIGTERM; not SIGKILL: :func:`~.netns.remove_stale` clears those at the next run).
    """
    kwargs = dict(domain_id=domain_id, work_dir=work_dir, wall_timeout=wall_timeout,
                  startup_timeout=startup_timeout, progress=progress, on_domain=on_domain,
                  keep_monitor=keep_monitor, keep_logs=keep_logs)
    if not config.netns:
        # this process's Monitor is confined to loopback like the nodes (and the nodes get the
        # same profile through the environment), also when run_graph is used as a library
        from flexarm_plant.dds_profile import default_dds_environment

        default_dds_environment()
        result = _run_graph(config, **kwargs)
        result.link = measured_link(config, result.reports, None)
        return result
    from .netns import LinkNamespaces, NetnsError, remove_stale

    handlers = _terminate_as_interrupt()  # SIGTERM during the set-up still tears it down
    try:
        remove_stale()
        loss = config.link.loss if config.link is not None else 0.0
        try:
            with LinkNamespaces(loss_percent=round(loss * 100.0, 6)) as namespaces:
                with namespaces.entered("b"):
                    result = _run_graph(config, namespaces=namespaces, **kwargs)
                counters = veth = None
                try:
                    if namespaces.loss_percent:
                        counters = {"plant_side": namespaces.counters("a"),
                                    "observer_side": namespaces.counters("b")}
                    veth = {"plant_side": namespaces.veth_counters("a"),
                            "observer_side": namespaces.veth_counters("b")}
                except (NetnsError, ValueError, KeyError) as error:
                    result.warnings.append(f"no veth or nftables counters: {error}")
                names = {"plant": f"{namespaces.names['a']} ({namespaces.addresses['a']})",
                         "observer": f"{namespaces.names['b']} ({namespaces.addresses['b']})"}
        except NetnsError as error:
            raise GraphError(f"--netns: {error}") from None
    finally:
        _restore_signals(handlers)
    result.link = measured_link(config, result.reports, counters)
    if result.link is not None:
        result.link["namespaces"] = names
        result.link["veth"] = veth
    return result


def measured_link(config: GraphConfig, reports: Mapping[str, Any],
                  nft: Mapping[str, Mapping[str, int]] | None) -> dict[str, Any] | None:
    """:meth:`GraphConfig.link_description` and the loss measured where it was made.

    ``measured_loss``: messages the relay dropped over messages it received (both control
    topics; a lockstep re-send counts again), or, for loss by nftables, UDP packets dropped
    over UDP packets out of the veth on both sides (``nft``: the rule's counters; discovery,
    ``plant_state`` and re-sent packets included). Realtime across namespaces with a relay,
    ``tip_measurement_loss``: measurements the plant sent that never reached the relay.
    """
    info = config.link_description()
    if info is None:
        return None
    info["measured_loss"] = None
    relay = reports.get("link") if isinstance(reports.get("link"), dict) else None
    if relay is not None:
        streams = relay.get("streams") or {}
        info["relay_streams"] = streams
        received = sum(int(v.get("received", 0)) for v in streams.values())
        dropped = sum(int(v.get("dropped", 0)) for v in streams.values())
        if info["loss_by"] == "relay" and received:
            info["measured_loss"] = dropped / received
        plant = reports.get("plant") if isinstance(reports.get("plant"), dict) else {}
        sent = plant.get("measurements")
        arrived = (streams.get("tip_measurement") or {}).get("received")
        if config.netns and sent and arrived is not None and config.mode == "realtime":
            # every measurement the plant sent that did not reach the relay across the veth
            # (realtime: each sent once, best effort)
            info["tip_measurement_loss"] = max(0, int(sent) - int(arrived)) / int(sent)
    if nft is not None:
        info["nftables"] = {k: dict(v) for k, v in nft.items()}
        packets = sum(v["udp_packets"] for v in nft.values())
        dropped = sum(v["dropped"] for v in nft.values())
        if info["loss_by"] == "nftables" and packets:
            info["measured_loss"] = dropped / packets
    return info


def _run_graph(config: GraphConfig, *, domain_id: int | None = None, work_dir: str | None = None,
               wall_timeout: float | None = None, startup_timeout: float = 60.0,
               progress: Callable[[dict], None] | None = None,
               on_domain: Callable[[int, bool], None] | None = None,
               keep_monitor: bool = False, keep_logs: bool = True,
               namespaces: Any = None) -> RunResult:
    """:func:`run_graph` in this process's network namespace; the processes where
    ``namespaces`` (a :class:`~.netns.LinkNamespaces`) puts them, if given.

    The plant's ``stop_time`` is the duration (plant time: simulated in lockstep, wall in
    realtime), so the plant itself ends the loop exactly there; the runner waits for that (or for
    DIVERGED, or ``wall_timeout``) and then stops every process cleanly.

    Whatever happens after the start (a node exits, the start-up times out, Ctrl-C or SIGTERM,
    the recorder exits: the loop goes on without it), the processes are stopped and the result
    carries the summary of what was received and :attr:`RunResult.fault`. Without
    ``keep_logs`` a work directory this call created is removed at the end.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental.events_executor import EventsExecutor
    from rclpy.task import Future

    from flexarm_interfaces.msg import PlantState

    if config.duration is None or not (config.duration > 0 and math.isfinite(config.duration)):
        raise GraphError(f"duration must be positive, got {config.duration!r}")

    target = tuple(float(v) for v in load_case(config.case)[0].target.cartesian)
    env, domain, picked = graph_environment(domain_id)
    if on_domain is not None:
        on_domain(domain, picked)
    work = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix="flexarm-run-"))
    env.setdefault("ROS_LOG_DIR", str(work / "ros_log"))
    config.min_state_subscribers = max(config.min_state_subscribers, 1)  # the Monitor
    config.start_on_request = True  # started below, once everything this run started is matched
    if wall_timeout is None:
        wall_timeout = (120.0 + 20.0 * config.duration if config.mode == "lockstep"
                        else 60.0 + 2.0 * config.duration)

    # this process joins the same domain (its own context)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", env["ROS_AUTOMATIC_DISCOVERY_RANGE"])
    context = Context()
    rclpy.init(context=context, domain_id=domain)  # no signal handlers: Ctrl-C stops us
    monitor = Monitor(context, config.mode)
    executor = EventsExecutor(context=context)
    executor.add_node(monitor.node)
    never = Future()  # spin_until_future_complete(never, t): every event for t seconds
    graph = Graph(config, env, work)
    graph.namespaces = namespaces
    t_begin = time.monotonic()
    interrupted = False
    handlers = _terminate_as_interrupt()
    fault: str | None = None
    fault_detail: str | None = None
    warnings: list[str] = []

    def check() -> None:
        for name in graph.check_alive(optional=("recorder",)):
            message = (f"the {name} exited with {graph.processes[name].popen.returncode}; "
                       "the loop went on without it")
            if message not in warnings:
                warnings.append(message)

    try:
        graph.start_recorder()
        graph.start_node("observer")
        deadline = time.monotonic() + startup_timeout
        # the observer (and the recorder's control-topic subscriptions) before the plant
        while monitor.command_sub.get_publisher_count() < 1 or not graph.recorder_ready(
                ("/joint_command", "/observer_state")):
            check()
            if time.monotonic() > deadline:
                raise GraphError("the observer did not appear on the graph within "
                                 f"{startup_timeout:g} s:\n{graph.processes['observer'].tail()}")
            executor.spin_until_future_complete(never, timeout_sec=0.05)
        graph.start_node("plant")
        start_plant(monitor, graph, executor, never, deadline, startup_timeout)
        # until the plant has left WAITING (a burst of states may already end in FAULT or
        # DIVERGED, after RUNNING states this loop did not get to see as the last one)
        while (monitor.last_state is None
               or monitor.last_state.status == PlantState.STATUS_WAITING):
            check()
            if time.monotonic() > deadline:
                raise GraphError("the plant did not start running within "
                                 f"{startup_timeout:g} s:\n{graph.processes['plant'].tail()}")
            executor.spin_until_future_complete(never, timeout_sec=0.05)
        t_run = time.monotonic()
        wall_deadline = t_run + wall_timeout
        next_progress = 0.0
        start_stamp: list = []
        done = False
        while not done:
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            now = time.monotonic()
            last = monitor.last_state
            if last is not None and last.status != PlantState.STATUS_RUNNING:
                done = True  # finished (stop_time reached) or diverged
            if now > wall_deadline:
                done = True
                fault = "wall-clock timeout"
                fault_detail = f"the run did not end within {wall_timeout:g} s of wall time"
            if progress is not None and (now >= next_progress or done):
                next_progress = now + 0.25
                progress(progress_info(monitor, now - t_run, config, target, start_stamp))
            if not done:
                check()
        # drain what is still in flight (and what the readers hold: a starved runner may be
        # behind), until nothing new has come for DRAIN_QUIET_S, at most DRAIN_MAX_S
        drain_end = time.monotonic() + DRAIN_MAX_S
        seen, quiet_since = -1, time.monotonic()
        while time.monotonic() < drain_end:
            executor.spin_until_future_complete(never, timeout_sec=0.05)
            count = len(monitor.raw_states) + len(monitor.raw_commands)
            if count != seen:
                seen, quiet_since = count, time.monotonic()
            elif time.monotonic() - quiet_since >= DRAIN_QUIET_S:
                break
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: stop, then summarise
        interrupted = True
        fault = "interrupted"
    except GraphError as error:
        fault = f"{error.node} died" if error.node else "start-up failed"
        fault_detail = str(error)
    finally:
        _ignore_signals()  # the nodes get their signals from graph.stop(), not from the terminal
        try:
            graph.stop()
        finally:
            _restore_signals(handlers)
            executor.shutdown()
            if not keep_monitor:
                monitor.destroy()
            context.try_shutdown()
    reports = graph.reports()
    monitor.finalize()
    wall = (monitor.last_state_wall - monitor.first_running_wall
            if monitor.first_running_wall is not None else 0.0)
    trajectory = run_trajectory(config, monitor, wall, reports)
    summary = run_summary(config, trajectory, reports)
    # commands of another session on the domain: not the run's, left out of its figures
    summary["foreign_commands_seen"] = int(getattr(monitor, "foreign_commands", 0))
    if reports.get("recorder"):
        summary["messages"] = loss_accounting(reports)
    reports["domain_id"] = domain
    reports["total_wall_time_s"] = time.monotonic() - t_begin
    if fault is None and summary.get("diverged"):
        fault = "diverged"
    last = monitor.last_state
    if fault is None and last is not None and last.status == PlantState.STATUS_FAULT:
        fault = "plant fault"  # the plant braked the arm: watchdog, withdrawn observer, ...
        fault_detail = last.reason or None
    if fault is None and any(w.startswith("the recorder") for w in warnings):
        fault = "recorder died"
    if fault is None and summary.get("final_state") is None:
        fault = "no plant states received"
    if not keep_logs and work_dir is None:
        shutil.rmtree(work, ignore_errors=True)
    return RunResult(summary, reports, domain, work if work.exists() else None,
                     monitor if keep_monitor else None, interrupted, trajectory, fault,
                     fault_detail, warnings)


#: Which node report counts the messages each recorded topic carried (published = sent once
#: per sequence number; re-sent duplicates in lockstep are not counted).
PUBLISHED_COUNTS = {
    "/tip_measurement": ("plant", "measurements"),
    "/joint_command": ("observer", "samples"),
}


def loss_accounting(reports: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Per recorded topic: messages published (from the publishing node's report, where it
    counts them) against messages recorded (the recorder's report), and the difference."""
    recorder = reports.get("recorder") or {}
    out: dict[str, dict[str, Any]] = {}
    for topic, record in sorted((recorder.get("topics") or {}).items()):
        recorded = int(record.get("recorded", 0))
        published = None
        source = PUBLISHED_COUNTS.get(topic)
        if source is not None:
            node_report = reports.get(source[0]) or {}
            if source[1] in node_report:
                published = int(node_report[source[1]])
        out[topic] = {
            "published": published,
            "recorded": recorded,
            "lost": None if published is None else max(0, published - recorded),
            "missing_in_range": record.get("missing_in_range"),
        }
    return out


def _terminate_as_interrupt() -> dict | None:
    """SIGTERM raises KeyboardInterrupt too (so a terminated run still stops its nodes)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    return {signal.SIGTERM: signal.signal(signal.SIGTERM, interrupt),
            signal.SIGINT: signal.getsignal(signal.SIGINT)}


def _ignore_signals() -> None:
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _restore_signals(handlers: dict | None) -> None:
    if handlers:
        for signum, handler in handlers.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
