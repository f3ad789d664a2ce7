"""The loop starts itself right however it is started: the two executables as `ros2 run` starts
them (the installed `plant` and `observer`), in either order and at once, and with the
parameters the launch file gives them. No runner calls ~/start here: the plant waits for the
observer's ObserverReady of its session.

Lockstep runs are deterministic, so each must end where the offline loop ends (1e-9). A
realtime run is recorded; it must converge unless its offline twin, driven by the command
instants the plant actually applied (`flexarm replay`), fails too (a VM stall can delay
commands beyond the actuation delay; the start race diverged in every run, 25 ms after the
fine switch, with the twin converging).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from _launch import launch
from conftest import INSTALL_DIR

DURATION = 3.0  # lockstep plant time (s): coarse swing, switch at 2.36 s, fine control
REALTIME_DURATION = 7.0  # past the settling (5.68 s) by more than the 1 s dwell


def _executable(package: str, name: str) -> str:
    path = INSTALL_DIR / package / "lib" / package / name
    if not path.exists():
        pytest.skip(f"{path} not built (make setup)")
    return str(path)


def _ros_args(parameters: list, tmp_path: Path, node: str) -> list[str]:
    """What launch_ros passes for ``parameters``: files as they are, dicts as a params file."""
    args = ["--ros-args"]
    for index, entry in enumerate(parameters):
        if isinstance(entry, dict):
            path = tmp_path / f"{node}-parameters-{index}.yaml"
            path.write_text(yaml.safe_dump({f"/**/{node}": {"ros__parameters": entry}}))
            entry = str(path)
        args += ["--params-file", entry]
    return args


def _start(spawn, tmp_path, nodes: dict, name: str, extra: dict | None = None):
    node = nodes[name]
    parameters = list(node["parameters"])
    if extra:
        parameters.append(extra)
    argv = [_executable(node["package"], node["executable"]),
            *_ros_args(parameters, tmp_path, name)]
    return spawn(argv, python=False, name=name)


def _wait_for(child, text: str, timeout: float, others=()) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in child.output():
            return
        for proc in (child, *others):
            if proc.proc.poll() is not None:
                raise AssertionError(f"{proc.args[0]} exited early:\n{proc.output()[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"no {text!r} within {timeout} s:\n{child.output()[-3000:]}")


def _report(child) -> dict:
    from flexarm_plant.ros_support import REPORT_PREFIX

    lines = [line for line in child.output().splitlines() if line.startswith(REPORT_PREFIX)]
    assert lines, f"no report:\n{child.output()[-3000:]}"
    return json.loads(lines[-1][len(REPORT_PREFIX):])


def _offline_final_state(sample_period: float, duration: float) -> dict:
    from flexarm_bringup.cases import load_case
    from flexarm_observer.simulation import simulate

    return simulate(*load_case("fig8"), sample_period=sample_period,
                    duration=duration).final_state


@pytest.mark.integration
@pytest.mark.timeout(240)
@pytest.mark.parametrize("order", ["plant first", "observer first", "together"])
def test_lockstep_in_any_start_order_ends_as_offline(order, spawn, tmp_path):
    """The launch file's lockstep parameter set; the nodes started one after the other (with a
    pause long enough for the first to be spinning) or at once."""
    _, nodes = launch({"case": "fig8", "mode": "lockstep", "sample_period": "0.004",
                       "duration": str(DURATION)})
    first, second = (("observer", "plant") if order == "observer first"
                     else ("plant", "observer"))
    a = _start(spawn, tmp_path, nodes, first)
    if order != "together":
        time.sleep(2.0)
    b = _start(spawn, tmp_path, nodes, second)
    plant, observer = (a, b) if first == "plant" else (b, a)
    _wait_for(plant, "stop time reached", 120.0, others=(observer,))
    assert "running" in plant.output()
    plant.stop()
    observer.stop()
    report = _report(plant)
    assert report["status"] == "hold", report
    want = _offline_final_state(0.004, DURATION)
    got = report["final_state"]
    for key in ("theta", "phi", "theta_dot", "phi_dot"):
        assert got[key] == pytest.approx(want[key], abs=1e-9), key


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("order", ["plant first", "observer first"])
def test_realtime_with_the_launch_parameters_settles(order, spawn, tmp_path, ros_env):
    """The launch file's realtime defaults (delay_compensated, 12 ms actuation delay), recorded
    by the recorder started first, then the nodes in the given order; judged with the run's own
    offline twin."""
    _, nodes = launch({"case": "fig8", "mode": "realtime", "sample_period": "0.004",
                       "duration": str(REALTIME_DURATION)})
    bag = tmp_path / "bag"
    ready = tmp_path / "recorder-ready.json"
    # what `flexarm run` stores too: the twin needs the loop the nodes ran
    overrides = {name: nodes[name]["parameters"][1] for name in ("plant", "observer")}
    recorder = spawn([_executable("flexarm_bringup", "recorder"), "--output", str(bag),
                      "--ready-file", str(ready), "--quiet", "--meta", "case=fig8",
                      "mode=realtime", "sample_period=0.004",
                      f"overrides={json.dumps(overrides)}"], python=False, name="recorder")
    deadline = time.monotonic() + 60.0
    while not ready.exists():
        assert time.monotonic() < deadline and recorder.proc.poll() is None, recorder.output()
        time.sleep(0.05)
    # the plant also waits for the recorder's plant_state subscription (the observer's is one)
    wait = {"min_state_subscribers": 2}
    first, second = (("observer", "plant") if order == "observer first"
                     else ("plant", "observer"))
    a = _start(spawn, tmp_path, nodes, first, wait if first == "plant" else None)
    time.sleep(2.0)
    b = _start(spawn, tmp_path, nodes, second, wait if second == "plant" else None)
    plant, observer = (a, b) if first == "plant" else (b, a)
    _wait_for(plant, "stop time reached", 120.0, others=(observer,))
    plant.stop()
    observer.stop()
    recorder.stop()
    report = _report(plant)
    if report["status"] == "fault":  # a VM stall beyond the watchdog timeout: braked to rest
        assert report["fault"]["reason"].startswith("watchdog"), report
        final = report["final_state"]
        assert final["theta_dot"] == 0.0 and final["phi_dot"] == 0.0
        return
    assert report["status"] in ("hold", "diverged"), report
    replay = subprocess.run(
        [sys.executable, "-m", "flexarm_bringup.cli", "replay", str(bag), "--json"],
        env=ros_env, capture_output=True, text=True, timeout=240)
    assert replay.returncode == 0, replay.stderr
    result = json.loads(replay.stdout)
    run, twin = result["run"], result["twin"]
    print(f"\n{order}: run t_s {run['settling_time_s']}, twin t_s {twin['settling_time_s']}, "
          f"late commands {report.get('late_commands')}, max tip difference "
          f"{result['max_tip_angle_difference_deg']} deg")
    assert run["converged"] or not twin["converged"], (run, twin, report)
    assert result["same_verdict"], (run, twin)
