"""An observer that dies mid-run, end to end: the installed `plant` and `observer` executables as
`ros2 run` starts them, with the launch file's realtime parameters (Fig 8, dt = 4 ms,
delay_compensated, 12 ms actuation delay), and this test's rclpy node listening.

After the fine switch, once the loop has settled (t > KILL_AFTER), the observer is killed
(SIGKILL: no withdrawal, it just stops). The plant's
watchdog must brake the arm to rest into FAULT (reported on /plant_state with the reason); a new
observer process must not command while the plant is in FAULT (it has no WAITING session to
answer); after ~/rearm (a new session) it initialises from the measured tip and brings the arm
back into the 0.1 deg band. The arm must stay bounded throughout.

A VM stall longer than the watchdog timeout after the re-arm faults the plant again: accepted
only as the plant reports it (watchdog, braked to rest), and then the end is not judged.
Timings (kill to fault, re-arm to the band) are printed, not asserted.

Killed earlier, in the fine transient (t = 3 s, joints 25 deg ahead of the tip), the re-armed loop
diverges: the brake stops the joints, the beam swings on (tip azimuth 39..111 deg about the held
joint at 73 deg, barely damped), and the new observer initialises from the measured tip as if
the arm were at rest in static equilibrium (Controller.resynchronise), so its estimate is 33 deg
off the joint; the estimate being within 5 deg of the target, it switches to fine control at
once and commands -2800 rad/s^2 (seen in 2 of 2 such runs; not tested here, see the notes).
"""

from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import pytest
import yaml

from _launch import launch
from conftest import INSTALL_DIR

#: Plant time (s) the re-armed loop gets before it is judged (offline from the braked rest near
#: the target the loop is back in the band within a few seconds; coarse control first).
AFTER_REARM = 12.0
#: Plant time (s) after which the first observer is killed: past the fine switch (2.36 s) and the
#: settling (5.68 s, delay_compensated at 4 ms).
KILL_AFTER = 7.0
#: The end is judged on the last this much plant time (s): both tip angles inside the band.
FINAL_WINDOW = 1.0
BAND_DEG = 0.1
PRIORITY = {"realtime_priority": 20}


def _start(spawn, tmp_path, nodes: dict, name: str, extra: dict, tag: str):
    """``name``'s executable as `ros2 run` starts it with the launch file's parameters (the
    case file, then the run's overrides as a params file) and ``extra``."""
    node = nodes[name]
    path = INSTALL_DIR / node["package"] / "lib" / node["package"] / node["executable"]
    if not path.exists():
        pytest.skip(f"{path} not built (make setup)")
    args = [str(path), "--ros-args"]
    for index, entry in enumerate([*node["parameters"], extra]):
        if isinstance(entry, dict):
            file = tmp_path / f"{tag}-parameters-{index}.yaml"
            file.write_text(yaml.safe_dump({f"/**/{name}": {"ros__parameters": entry}}))
            entry = str(file)
        args += ["--params-file", entry]
    return spawn(args, python=False, name=tag)


def _report(child) -> dict:
    from flexarm_plant.ros_support import REPORT_PREFIX

    lines = [line for line in child.output().splitlines() if line.startswith(REPORT_PREFIX)]
    assert lines, f"no report:\n{child.output()[-3000:]}"
    return json.loads(lines[-1][len(REPORT_PREFIX):])


class Listener:
    """This test's node: plant_state, actuation and joint_command, kept in arrival order."""

    def __init__(self, context):
        import rclpy
        from rclpy.experimental.events_executor import EventsExecutor
        from rclpy.task import Future

        from flexarm_interfaces.msg import ActuationEvent, JointCommand, PlantState
        from flexarm_plant.ros_support import STATE_QOS, control_qos

        self.node = rclpy.create_node("restart_test_listener", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.never = Future()
        self.states: list = []
        self.events: list = []
        self.commands: list = []  # (wall time of arrival, JointCommand)
        sub = self.node.create_subscription
        sub(PlantState, "plant_state", self.states.append, STATE_QOS)
        sub(ActuationEvent, "actuation", self.events.append, STATE_QOS)
        sub(JointCommand, "joint_command",
            lambda m: self.commands.append((time.monotonic(), m)),
            control_qos("realtime", subscription=True))
        self.PlantState = PlantState
        self.JointCommand = JointCommand
        self.ActuationEvent = ActuationEvent

    def spin_until(self, condition, timeout: float, children=()) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            for child in children:
                assert child.poll() is None, f"{child.args[0]} exited:\n{child.output()[-3000:]}"
            assert time.monotonic() < deadline, (
                f"timed out; last state: {self.states[-1] if self.states else None}")
            self.executor.spin_until_future_complete(self.never, timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_until_future_complete(self.never, timeout_sec=0.02)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _rearm(listener, timeout: float = 10.0):
    from std_srvs.srv import Trigger

    return _call(listener, Trigger, "/plant/rearm", timeout)


def _call(listener, service_type, name: str, timeout: float = 10.0):
    client = listener.node.create_client(service_type, name)
    try:
        assert client.wait_for_service(timeout_sec=timeout)
        future = client.call_async(service_type.Request())
        listener.executor.spin_until_future_complete(future, timeout_sec=timeout)
        result = future.result()
        assert result is not None, "no answer from ~/rearm"
        return result
    finally:
        listener.node.destroy_client(client)


def _tip_error_deg(states, target) -> np.ndarray:
    """max(|theta_tip - theta^t|, |phi_tip - phi^t|) (deg, eqs 94-95) of each state."""
    theta = np.array([s.theta_tip for s in states])
    phi = np.array([s.phi_tip for s in states])
    return np.degrees(np.maximum(np.abs(theta - target.theta), np.abs(phi - target.phi)))


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_observer_killed_after_the_switch_faults_then_a_new_one_resumes_after_rearm(
        spawn, tmp_path, rclpy_context):
    from flexarm_bringup.cases import load_case

    arm_case, _ = load_case("fig8")
    target, length = arm_case.target, arm_case.arm.length
    _, nodes = launch({"case": "fig8", "mode": "realtime", "sample_period": "0.004",
                       "duration": "0"})
    listener = Listener(rclpy_context)
    ps, cmd_type = listener.PlantState, listener.JointCommand
    states, events, commands = listener.states, listener.events, listener.commands
    try:
        plant = _start(spawn, tmp_path, nodes, "plant", PRIORITY, "plant")
        first = _start(spawn, tmp_path, nodes, "observer", PRIORITY, "observer1")
        # the first observer's loop past the fine switch and settled, in fine control
        listener.spin_until(lambda: states and (
            states[-1].status == ps.STATUS_FAULT
            or (any(m.mode == cmd_type.MODE_FINE for _, m in commands)
                and states[-1].status == ps.STATUS_RUNNING and states[-1].time > KILL_AFTER)),
            120.0, (plant, first))
        # a VM stall beyond the watchdog may have braked it already: the kill follows anyway
        early_fault = states[-1].status == ps.STATUS_FAULT
        session = states[-1].session
        os.killpg(first.proc.pid, signal.SIGKILL)
        killed = time.monotonic()
        killed_at = states[-1].time
        first.proc.wait(timeout=10.0)

        listener.spin_until(lambda: states[-1].status != ps.STATUS_RUNNING, 30.0, (plant,))
        faulted = time.monotonic()
        fault = states[-1]
        assert fault.status == ps.STATUS_FAULT, fault
        assert fault.reason.startswith("watchdog: no valid command"), fault.reason
        assert fault.session == session
        # braked to rest (the plant integrates on, the joints held)
        listener.spin_until(lambda: states[-1].theta_dot == 0.0 and states[-1].phi_dot == 0.0,
                            30.0, (plant,))
        assert states[-1].status == ps.STATUS_FAULT and states[-1].session == session
        at_rest = time.monotonic()

        # a new observer: matched to the plant, and silent while the plant is in FAULT
        second = _start(spawn, tmp_path, nodes, "observer", PRIORITY, "observer2")
        started = time.monotonic()
        listener.spin_until(lambda: listener.node.count_publishers("joint_command") >= 1
                            and listener.node.count_subscribers("plant_state") >= 2
                            and "SCHED_FIFO priority" in second.output(),  # it spins
                            120.0, (plant, second))
        spinning = time.monotonic()
        listener.spin_for(1.5)  # it has seen FAULT states all this time
        assert [m for t, m in commands if t >= started] == [], "a command while in FAULT"
        assert states[-1].status == ps.STATUS_FAULT and states[-1].session == session
        before_rearm = len(events)

        rearm_called = time.monotonic()
        result = _rearm(listener)
        rearmed = time.monotonic()
        assert result.success, result.message
        listener.spin_until(lambda: states[-1].session != session, 10.0, (plant, second))
        new_session = states[-1].session
        rearm_index = len(states) - 1
        rearm_time = states[rearm_index].time
        assert states[rearm_index].status in (ps.STATUS_WAITING, ps.STATUS_RUNNING)
        listener.spin_until(lambda: states[-1].status != ps.STATUS_WAITING, 30.0, (plant, second))
        resumed = time.monotonic()
        listener.spin_until(lambda: states[-1].time >= rearm_time + AFTER_REARM
                            or states[-1].status != ps.STATUS_RUNNING, 120.0, (plant, second))
    finally:
        listener.spin_for(0.3)
        listener.close()
    assert plant.stop() == 0, plant.output()[-3000:]  # the plant first: no fault at the end
    second.stop()
    report = _report(plant)
    print("\nplant log:\n" + "\n".join(line for line in plant.output().splitlines()
                                       if not line.startswith("FLEXARM_REPORT"))[-3000:])
    print("observer 2 log:\n" + second.output()[-2000:])

    stopped = [s for s in states if s.status in (ps.STATUS_FAULT, ps.STATUS_WAITING)]
    print("joints / tip angles (deg) while stopped:\n" + "\n".join(
        f"  t {s.time:.3f} status {s.status} joints {math.degrees(s.theta):.3f} "
        f"{math.degrees(s.phi):.3f} rates {s.theta_dot:.2g} {s.phi_dot:.2g} tip angles "
        f"{math.degrees(s.theta_tip):.3f} {math.degrees(s.phi_tip):.3f} tip "
        f"{s.tip_position.x:.3f} {s.tip_position.y:.3f} {s.tip_position.z:.3f}"
        for s in stopped[::max(1, len(stopped) // 25)]))
    # bounded throughout: never diverged, finite, the tip within its swing (0.74 l offline)
    diverged = [s for s in states if s.status == ps.STATUS_DIVERGED]
    if diverged:  # what the re-armed loop did, for the message
        resumed_states = [s for s in states[rearm_index:] if s.status == ps.STATUS_RUNNING]
        trace = "\n".join(
            f"  t {s.time:.3f} theta {math.degrees(s.theta):.2f} phi {math.degrees(s.phi):.2f} "
            f"rates {s.theta_dot:.3g} {s.phi_dot:.3g} cmd {s.command_sequence}"
            for s in resumed_states[::10][:40])
        sent = "\n".join(
            f"  seq {m.sequence} meas {m.measurement_sequence} mode {m.mode} u "
            f"{m.theta_acceleration:.4g} {m.phi_acceleration:.4g}"
            for _, m in [c for c in commands if c[0] >= started][:40])
        applied = "\n".join(
            f"  seq {e.command_sequence} outcome {e.outcome} {e.reason}"
            for e in [e for e in events if e.session != session][:40])
        print(f"re-armed loop:\n{trace}\ncommands:\n{sent}\nactuation:\n{applied}")
    assert not diverged, (
        ("the plant had faulted (VM stall) in the fine transient before the kill, where a "
         "re-arm diverges (module docstring); " if early_fault and fault.time < KILL_AFTER
         else "") +
        f"diverged at plant t {diverged[0].time:.3f} s (re-armed at {rearm_time:.3f} s): "
        f"{diverged[0].reason}\nplant:\n{plant.output()[-2500:]}\nobserver 2:\n"
        f"{second.output()[-2500:]}")
    tips = np.array([(s.tip_position.x, s.tip_position.y, s.tip_position.z) for s in states])
    assert np.all(np.isfinite(tips))
    assert np.linalg.norm(tips, axis=1).max() < 2.0 * length
    joints = np.array([(s.theta, s.phi) for s in states])
    assert np.abs(joints).max() < math.pi

    # nothing applied from the kill to the re-arm; the old session's late arrivals are dropped
    outcome = listener.ActuationEvent
    taken = (outcome.OUTCOME_APPLIED, outcome.OUTCOME_LATE, outcome.OUTCOME_CLAMPED)
    old = [e for e in events if e.session == session]
    assert old and all(e.session in (session, new_session) for e in events)
    assert all(e.outcome not in taken for e in events[before_rearm:] if e.session == session)
    dropped_old = [e for e in old if e.outcome == outcome.OUTCOME_DROPPED]
    new_commands = [m for t, m in commands if t >= started]
    assert new_commands and all(m.session == new_session for m in new_commands)
    assert all(t >= rearm_called for t, m in commands if t >= started)

    second_fault = [s for s in states[rearm_index:] if s.status == ps.STATUS_FAULT]
    if early_fault:
        print("\nthe plant faulted (VM stall) before the kill")
    print(f"\nkill at plant t {killed_at:.3f} s -> FAULT at {fault.time:.3f} s "
          f"({fault.time - killed_at:.3f} s plant, {faulted - killed:.3f} s wall; at rest "
          f"{at_rest - killed:.2f} s after the kill); second observer spinning "
          f"{spinning - started:.1f} s after its start, silent; "
          f"re-armed at plant t {rearm_time:.3f} s, running {resumed - rearmed:.2f} s after; "
          f"old-session drops {len(dropped_old)}; report faults {report['faults']}, rearms "
          f"{report['rearms']}, dropped {report.get('dropped_commands')}, late "
          f"{report.get('late_commands')}")
    assert report["rearms"] == 1 and report["session"] == new_session
    if second_fault:  # a VM stall beyond the watchdog after the re-arm: reported, braked
        assert report["faults"] == 2, report
        assert second_fault[0].reason.startswith("watchdog"), second_fault[0].reason
        assert report["fault"]["reason"].startswith("watchdog"), report
        assert states[-1].theta_dot == 0.0 and states[-1].phi_dot == 0.0
        print(f"second fault at plant t {second_fault[0].time:.3f} s: {second_fault[0].reason}")
        return
    assert report["faults"] == 1, report
    assert report["fault"]["reason"].startswith("watchdog"), report

    # back at the target: the re-armed session's last FINAL_WINDOW s inside the band
    after = [s for s in states[rearm_index:] if s.session == new_session
             and s.status == ps.STATUS_RUNNING]
    t = np.array([s.time for s in after])
    assert t[-1] >= rearm_time + AFTER_REARM - 0.1
    err = _tip_error_deg(after, target)
    outside = np.nonzero(err > BAND_DEG)[0]
    back = (None if len(outside) and outside[-1] == len(t) - 1
            else t[outside[-1] + 1] if len(outside) else t[0])
    final = np.linalg.norm(tips[-1] - np.asarray(target.cartesian))
    print(f"re-armed loop inside the {BAND_DEG} deg band from plant t {back} s "
          f"(re-armed at {rearm_time:.3f} s); final tip error {final:.3g} m; "
          f"max error in the last {FINAL_WINDOW:g} s {err[t >= t[-1] - FINAL_WINDOW].max():.3g} "
          "deg")
    assert err[t >= t[-1] - FINAL_WINDOW].max() <= BAND_DEG


#: Plant time (s) of each lockstep session (the stop time; the plant runs ~4 s of it per wall
#: second, so the first session is always killed well before its end).
LOCKSTEP_DURATION = 20.0


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_lockstep_observer_killed_waits_then_a_reset_runs_as_offline(spawn, tmp_path,
                                                                      rclpy_context):
    """Lockstep has no watchdog: with its observer killed the plant waits on its pending
    measurement (plant time frozen, no FAULT) and re-sends it; ~/rearm is refused (not in FAULT).
    A new observer answers those re-sent measurements without a session (0: it never saw a
    WAITING state), and the plant drops every such command ("foreign session"): plant time stays
    frozen. ~/reset starts a new session at t = 0, and the new observer's run ends where the
    offline loop ends (1e-9), as a fresh start does."""
    from flexarm_bringup.cases import load_case
    from flexarm_interfaces.srv import Reset
    from flexarm_observer.simulation import simulate

    _, nodes = launch({"case": "fig8", "mode": "lockstep", "sample_period": "0.004",
                       "duration": str(LOCKSTEP_DURATION)})
    listener = Listener(rclpy_context)
    ps = listener.PlantState
    states, commands = listener.states, listener.commands
    try:
        plant = _start(spawn, tmp_path, nodes, "plant", {}, "plant")
        first = _start(spawn, tmp_path, nodes, "observer", {}, "observer1")
        listener.spin_until(lambda: states and states[-1].status == ps.STATUS_RUNNING
                            and states[-1].time > 0.2, 120.0, (plant, first))
        session = states[-1].session
        os.killpg(first.proc.pid, signal.SIGKILL)
        first.proc.wait(timeout=10.0)
        # this listener may lag the lockstep plant: read until no state comes for 1 s
        count = -1
        while count != len(states):
            count = len(states)
            listener.spin_for(1.0)
        frozen = states[-1].time
        assert frozen < LOCKSTEP_DURATION - 0.5, "the first session ran to its end before the kill"
        second = _start(spawn, tmp_path, nodes, "observer", {}, "observer2")
        started = time.monotonic()
        listener.spin_until(lambda: "observer ready: case" in second.output()
                            and listener.node.count_publishers("joint_command") >= 1,
                            120.0, (plant, second))
        before = len(listener.events)
        listener.spin_for(1.5)
        assert states[-1].time == frozen and states[-1].session == session
        assert all(s.status in (ps.STATUS_WAITING, ps.STATUS_RUNNING) for s in states), (
            "a FAULT in lockstep")
        early = [m for t, m in commands if t >= started]
        assert all(m.session == 0 for m in early), [m.session for m in early]
        drops = listener.events[before:]
        outcome = listener.ActuationEvent
        assert all(e.outcome == outcome.OUTCOME_DROPPED and "foreign session" in e.reason
                   for e in drops), [(e.outcome, e.reason) for e in drops]
        refused = _rearm(listener)
        assert not refused.success and "not in FAULT" in refused.message, refused.message
        reset = _call(listener, Reset, "/plant/reset")
        assert reset.success, reset.message
        reset_at = time.monotonic()
        listener.spin_until(lambda: "stop time reached" in plant.output(), 120.0,
                            (plant, second))
    finally:
        listener.spin_for(0.3)
        listener.close()
    assert plant.stop() == 0, plant.output()[-3000:]
    second.stop()
    report = _report(plant)
    assert report["status"] == "hold" and report["resets"] == 1 and report["faults"] == 0
    assert report["session"] != session
    new_commands = [m for t, m in commands if t >= reset_at + 1.0]
    assert new_commands and all(m.session == report["session"] for m in new_commands)
    print(f"\nkilled: plant time frozen at {frozen:.3f} s; the new observer's session-0 "
          f"commands before the reset: {len(early)} seen, {len(drops)} dropped by the plant "
          f"(report foreign_commands {report.get('foreign_commands')}); after the reset the run "
          f"ended at {report['plant_time_s']:.3f} s")
    want = simulate(*load_case("fig8"), sample_period=0.004,
                    duration=LOCKSTEP_DURATION).final_state
    got = report["final_state"]
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert got[key] == pytest.approx(want[key], abs=1e-9), key
