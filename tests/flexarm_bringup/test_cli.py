"""The ``flexarm`` CLI's physics commands, run as the installed console script."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import pytest

from conftest import REPO_ROOT
from flexarm_bringup.cases import node_parameters
from flexarm_plant.case import arm_case_from_parameters


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    flexarm = shutil.which("flexarm")
    assert flexarm, "flexarm is not on PATH: run the suite through env.sh (make test)"
    return subprocess.run([flexarm, *args], capture_output=True, text=True, timeout=120,
                          check=check)


def test_cases_lists_every_figure():
    records = json.loads(run("cases", "--json").stdout)
    names = [r["case"] for r in records]
    assert names == ["fig6", "fig7", "fig8", "fig9", "fig10", "fig11", "fig12"]
    assert all("plant" in r and "observer" in r for r in records)
    table = run("cases").stdout
    assert "fig12" in table and "lambda_0" in table


def test_equilibrium_json_fields_and_values():
    record = json.loads(run("equilibrium", "--case", "fig8", "--json").stdout)
    assert set(record) == {"case", "theta_f_deg", "phi_f_deg", "slide_m", "tip_deflection_m",
                           "payload_ratio"}
    eq = arm_case_from_parameters(node_parameters("fig8", "plant")).equilibrium()
    assert record["phi_f_deg"] == pytest.approx(math.degrees(eq.phi), abs=1e-12)
    assert record["slide_m"] == pytest.approx(eq.slide, abs=1e-12)
    assert record["tip_deflection_m"] < 0


def test_modes_json_is_ascending_and_elements_apply():
    record = json.loads(run("modes", "--case", "fig6", "--elements", "4", "--json").stdout)
    assert set(record) == {"case", "elements", "frequencies_rad_s", "static_tip_deflection_m"}
    assert record["elements"] == 4 and len(record["frequencies_rad_s"]) == 4
    assert record["frequencies_rad_s"] == sorted(record["frequencies_rad_s"])
    plant = json.loads(run("modes", "--case", "fig6", "--json").stdout)
    assert plant["elements"] == 12


def test_bad_input_is_a_clear_error():
    result = run("equilibrium", "--case", "fig99", check=False)
    assert result.returncode == 2
    assert "unknown case" in result.stderr and "Traceback" not in result.stderr
    result = run("modes", "--case", "fig8", "--elements", "0", check=False)
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_simulate_with_an_actuation_delay_matches_the_library():
    """`flexarm simulate --variant delay_compensated --actuation-delay S`: the realtime graph's
    loop offline; a bad delay exits 2 with the reason."""
    from dataclasses import replace

    from flexarm_bringup.cases import load_case
    from flexarm_observer.simulation import simulate

    record = json.loads(run("simulate", "--case", "fig8", "--dt", "0.004", "--duration", "9",
                            "--variant", "delay_compensated", "--actuation-delay", "0.012",
                            "--json").stdout)
    case, params = load_case("fig8")
    direct = simulate(case, sample_period=0.004, duration=9.0, controller_params=replace(
        params, variant="delay_compensated", actuation_delay=0.012))
    assert record["settling_time_s"] == direct.settling_time_s
    bad = run("simulate", "--case", "fig8", "--actuation-delay", "2", check=False)
    assert bad.returncode == 2 and "--actuation-delay must be in 0..1 s" in bad.stderr


def test_cases_table_keeps_the_loop_apart_from_dt():
    lines = run("cases").stdout.splitlines()
    header = lines[0].split()
    loop, dt = header.index("loop"), header.index("(s)")  # "dt (s)" is the last column
    assert dt == len(header) - 1
    rows = {line.split()[0]: line.split() for line in lines[2:]}
    assert rows["fig8"][-2] == "unified" and rows["fig8"][-1] == "-"
    assert rows["fig12"][-2] == "sampled" and float(rows["fig12"][-1]) == pytest.approx(0.004)
    assert loop < dt


def test_simulate_help_lists_every_loop_variant():
    from flexarm_observer.config import LoopVariant

    text = " ".join(run("simulate", "--help").stdout.split())
    for variant in LoopVariant:
        assert variant.value in text, variant


def test_reproduce_quick_says_where_it_writes_and_git_ignores_it(tmp_path):
    text = " ".join(run("reproduce", "--help").stdout.split())
    assert "out/reproduce/reproduction_partial.json" in text
    ignored = subprocess.run(["git", "check-ignore", "-q", "out/reproduce/x.json"],
                             cwd=REPO_ROOT, check=False)
    assert ignored.returncode == 0


def _run_processes(work) -> dict[int, str]:
    """The processes a run started, by PID: their command lines name its own work dir."""
    import os
    from pathlib import Path

    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(work) + "/" in cmdline:
            found[int(entry.name)] = cmdline
    return found


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_sigint_during_start_up_exits_130_with_a_summary_and_a_readable_bag(tmp_path, ros_env):
    """``flexarm run --record`` interrupted before the plant starts (the recorder ready, the
    runner waiting for the observer): exit 130, the summary with fault "interrupted", nothing
    left running, and a closed bag that ``flexarm analyze`` opens: it holds no flexarm message
    yet, which analyze says in one line (exit 2) naming the bag's topics."""
    import os
    import signal
    import time

    flexarm = shutil.which("flexarm")
    assert flexarm, "flexarm is not on PATH: run the suite through env.sh (make test)"
    bag, work = tmp_path / "bag", tmp_path / "work"
    out, err = open(tmp_path / "run.json", "wb"), open(tmp_path / "run.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen(
        [flexarm, "run", "--case", "fig8", "--dt", "0.004", "--mode", "lockstep",
         "--duration", "5", "--record", str(bag), "--work-dir", str(work), "--json"],
        env=ros_env, stdout=out, stderr=err, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        while not (work / "recorder-ready.json").exists():
            assert proc.poll() is None and time.monotonic() < deadline, (
                (tmp_path / "run.log").read_text(errors="replace"))
            time.sleep(0.01)
        started = _run_processes(work)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        out.close()
        err.close()
        left = _run_processes(work)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
    log = (tmp_path / "run.log").read_text(errors="replace")
    assert not any("flexarm_plant" in c for c in started.values()), "the plant had started"
    assert not left, f"left running: {left}\n{log[-2000:]}"
    assert rc == 130, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    summary = json.loads((tmp_path / "run.json").read_text())
    assert summary["fault"] == "interrupted" and summary["interrupted"] is True
    assert summary["final_state"] is None and summary["samples"] == 0
    assert summary["bag"] == str(bag)
    assert (bag / "metadata.yaml").is_file()  # closed by the recorder
    analyzed = subprocess.run([flexarm, "analyze", str(bag), "--json"], env=ros_env,
                              capture_output=True, text=True, timeout=120)
    if analyzed.returncode != 0:  # opened and read: no flexarm message in it yet
        assert analyzed.returncode == 2, analyzed.stderr
        assert "no flexarm messages" in analyzed.stderr and "(topics: " in analyzed.stderr
        assert "Traceback" not in analyzed.stderr
        assert len(analyzed.stderr.strip().splitlines()) == 1, analyzed.stderr
    else:
        assert json.loads(analyzed.stdout)["bag"]["path"] == str(bag)
