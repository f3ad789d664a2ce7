"""``flexarm run``'s checks before anything starts, and its exit codes (no DDS here)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from flexarm_bringup.commands.run import exit_code
from flexarm_bringup.run_options import RunOptionError, check_netns, check_parameter, link_options

CLI = [sys.executable, "-m", "flexarm_bringup.cli"]


def test_exit_codes_tell_the_faults_apart():
    assert exit_code(None) == 0
    assert exit_code("diverged") == 3
    assert exit_code("recorder died") == exit_code("start-up failed") == 4
    assert exit_code("wall-clock timeout") == exit_code("no plant states received") == 4
    assert exit_code("plant died") == exit_code("observer died") == 5
    assert exit_code("interrupted") == 130


@pytest.mark.parametrize(("node", "name", "value", "words"), [
    ("observer", "no_such_param", 3, ["observer.no_such_param", "no such parameter"]),
    ("plant", "damping_ratio", "abc", ["plant.damping_ratio", "expected", "'abc'"]),
    ("observer", "sample_period", "abc", ["observer.sample_period", "expected", "'abc'"]),
    ("observer", "sample_period", 1e9, ["observer.sample_period", "range"]),
    ("observer", "sample_period", 0.0, ["observer.sample_period"]),
    ("plant", "divergence_fraction", float("nan"), ["plant.divergence_fraction", "finite"]),
    ("plant", "start_on_request", 1, ["plant.start_on_request", "bool"]),
    ("nobody", "x", 1, ["node must be one of"]),
])
def test_a_bad_override_names_the_parameter(node, name, value, words):
    from flexarm_bringup.cases import node_parameters

    section = node_parameters("fig8", node) if node in ("plant", "observer") else {}
    with pytest.raises(RunOptionError) as raised:
        check_parameter(node, name, value, section)
    message = str(raised.value)
    assert "\n" not in message
    for word in words:
        assert word in message, (word, message)


def test_good_overrides_pass_checked():
    from flexarm_bringup.cases import node_parameters

    plant = node_parameters("fig8", "plant")
    assert check_parameter("plant", "damping_ratio", 0, plant) == 0.0
    assert check_parameter("observer", "sample_period", 0.004, {}) == 0.004
    assert check_parameter("observer", "use_sim_time", True) is True


def test_a_schema_is_used_when_the_node_has_one(monkeypatch):
    from flexarm_bringup import run_options
    from flexarm_plant.schema import ParameterSpec, Schema

    schema = Schema([ParameterSpec("gain", 1.0, "a gain", bounds=(0.0, 2.0))])
    monkeypatch.setattr(run_options, "_schema", lambda node: schema)
    assert check_parameter("plant", "gain", 1) == 1.0
    with pytest.raises(RunOptionError, match=r"plant\.gain: 3\.0 is out of range"):
        check_parameter("plant", "gain", 3.0)
    with pytest.raises(RunOptionError, match="no such parameter; known: gain"):
        check_parameter("plant", "other", 3.0)


def _run(args, tmp_path, timeout=60.0):
    env = {**__import__("os").environ, "TMPDIR": str(tmp_path)}
    t0 = time.monotonic()
    proc = subprocess.run([*CLI, "run", "--case", "fig8", "--mode", "lockstep", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)
    return proc, time.monotonic() - t0


@pytest.mark.parametrize("args", [
    ["--param", "observer.no_such_param=3"],
    ["--param", "plant.damping_ratio=abc"],
    ["--param", "observer.sample_period=abc"],
    ["--dt", "1e9"],
    ["--duration", "-1"],
    ["--priority", "100"],
    ["--param", "plant_damping_ratio=1"],
    ["--link-delay", "2 parsecs"],
    ["--link-loss", "100%"],
    ["--link-jitter=-1ms"],
    ["--netns", "--foxglove"],
])
def test_bad_options_exit_2_with_one_line_before_anything_starts(tmp_path, args):
    proc, _ = _run(args, tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexarm run: error: "), proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert not list(tmp_path.glob("flexarm-run-*"))  # no work dir: nothing was started


def test_an_existing_plot_is_refused_unless_forced(tmp_path):
    plot = tmp_path / "old.png"
    plot.write_bytes(b"keep me")
    proc, _ = _run(["--plot", str(plot)], tmp_path)
    assert proc.returncode == 2 and "--force" in proc.stderr
    assert plot.read_bytes() == b"keep me"


def test_help_documents_the_exit_codes():
    proc = subprocess.run([*CLI, "run", "--help"], capture_output=True, text=True, timeout=60)
    for code in ("0 ", "2 ", "3 ", "4 ", "5 ", "130"):
        assert f"\n  {code}" in proc.stdout, code
    assert '"fault"' in proc.stdout and "--keep-logs" in proc.stdout


def test_link_options_parse_once_for_run_and_sweep():
    assert link_options(None, None, None) is None  # no relay
    link = link_options("2ms", "500us", "1%")
    assert (link.delay, link.jitter, link.loss) == (0.002, 0.0005, 0.01)
    assert link_options(None, None, "0.02").delay == 0.0
    # what flexarm sweep passes on (repr of the parsed values) parses back to the same link
    assert link_options(repr(link.delay), repr(link.jitter), repr(link.loss)) == link
    for args, option in ((("x", None, None), "--link-delay"), ((None, "1 s s", None),
                         "--link-jitter"), ((None, None, "150%"), "--link-loss")):
        with pytest.raises(RunOptionError, match=option):
            link_options(*args)
    with pytest.raises(RunOptionError, match="in \\[0, 10\\] s"):
        link_options("11s", None, None)


def test_netns_unavailable_is_one_line(monkeypatch):
    from flexarm_bringup import netns

    check_netns(False)  # not asked: not probed
    monkeypatch.setattr(netns, "unavailable", lambda: "needs root (network namespaces)")
    with pytest.raises(RunOptionError, match=r"^--netns: needs root \(network namespaces\)$"):
        check_netns(True)
