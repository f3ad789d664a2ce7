"""``flexarm sweep`` (flexarm_bringup.sweep, .executors): offline, over DDS, local and on Dask."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import pytest

from flexarm_bringup.cases import load_case
from flexarm_bringup.executors import DaskExecutor, LocalExecutor, make_executor
from flexarm_bringup.sweep import (
    DdsPoint,
    ProgressBar,
    SweepConfig,
    SweepResult,
    aggregate,
    parse_domain_ids,
    parse_dt_range,
    run_command,
    run_faulted,
    run_sweep,
)
from flexarm_observer.simulation import simulate

#: Three sample periods around Fig 10's critical dt (41.66 ms): converges, fails, converges.
FIG10_POINTS = "0.0415:0.042:0.00025"


def test_dt_range_and_domain_ids_parse():
    assert parse_dt_range("0.001:0.002:0.0005") == [0.001, 0.0015, 0.002]
    assert parse_dt_range("0.004:0.004:0.001") == [0.004]
    for bad in ("0.002:0.001:0.001", "0:0.1:0.01", "1:2", "a:b:c"):
        with pytest.raises(ValueError):
            parse_dt_range(bad)
    assert parse_domain_ids("75:78") == [75, 76, 77, 78]
    assert parse_domain_ids("80") == [80]
    assert parse_domain_ids("75,77") == [75, 77]
    with pytest.raises(ValueError):
        parse_domain_ids("100:110")


def test_config_checks():
    with pytest.raises(ValueError):
        SweepConfig("fig8", [0.004], mode="bogus")
    with pytest.raises(ValueError):
        SweepConfig("fig8", [0.004], actuation="later")
    with pytest.raises(ValueError):
        SweepConfig("fig8", [0.004], mode="lockstep", actuation="on-arrival")
    with pytest.raises(ValueError):
        SweepConfig("fig8", [0.004], record=True)
    assert SweepConfig("fig10", [0.04]).duration == 40.0


def test_aggregate_counts_repeats():
    runs = [{"converged": True, "diverged": False, "settling_time_s": 5.0, "latency_p50_s": 1e-3},
            {"converged": False, "diverged": True, "settling_time_s": None,
             "latency_p50_s": 3e-3},
            {"converged": True, "diverged": False, "settling_time_s": 6.0, "latency_p50_s": 2e-3}]
    rec = aggregate(0.004, runs)
    assert rec["converged_fraction"] == pytest.approx(2 / 3) and rec["ok"]
    assert rec["settling_time_s"] == pytest.approx(5.5)
    assert rec["latency_p50_s"] == pytest.approx(2e-3)
    assert rec["diverged"] and rec["repeats"] == 3
    assert not aggregate(0.004, runs[1:2])["ok"]


def test_dds_run_command_maps_the_options():
    point = DdsPoint("fig8", 0.004, "realtime", 8.0, actuation="on-arrival", initial="undeformed")
    argv = run_command(point, 77, None)
    text = " ".join(argv)
    assert "--actuation-delay 0" in text and "observer.loop_variant=standard" in text
    assert "--domain-id 77" in text and "--mode realtime" in text and "--json" in text
    assert "plant.initial_deflection=undeformed" in text
    point = DdsPoint("fig8", 0.004, "realtime", 8.0, actuation="delay:0.004")
    assert "--actuation-delay 0.004" in " ".join(run_command(point, 77, "/tmp/x"))
    with pytest.raises(ValueError):
        run_command(DdsPoint("fig8", 0.004, "realtime", 8.0, actuation="zoh"), 77, None)


def test_link_netns_and_priority_go_to_every_dds_run():
    from flexarm_bringup.cli import build_parser
    from flexarm_bringup.run_options import link_options

    link = link_options("1ms", "0.3ms", "1%")
    point = DdsPoint("fig8", 0.004, "realtime", 8.0, actuation="delay:0.012", link=link,
                     netns=True, priority=20)
    argv = run_command(point, 77, None)
    # the child's own parser and link parser read back exactly the link asked for
    args = build_parser().parse_args(argv[3:])
    assert link_options(args.link_delay, args.link_jitter, args.link_loss) == link
    assert args.netns and args.priority == 20
    lockstep = run_command(DdsPoint("fig8", 0.004, "lockstep", 8.0, priority=20), 77, None)
    assert "--priority" not in lockstep and "--link-delay" not in lockstep
    assert "--netns" not in lockstep


def test_link_options_are_refused_offline():
    from flexarm_bringup.run_options import link_options

    link = link_options("1ms", None, None)
    for kwargs in ({"link": link}, {"netns": True}, {"priority": 20}):
        with pytest.raises(ValueError, match="--mode"):
            SweepConfig("fig8", [0.004], **kwargs)
    with pytest.raises(ValueError, match="priority"):
        SweepConfig("fig8", [0.004], mode="realtime", priority=100)
    assert SweepConfig("fig8", [0.004], mode="lockstep", link=link, netns=True).link == link


@pytest.mark.parametrize("args", [
    ["--mode", "offline", "--link-loss", "1%"],
    ["--mode", "offline", "--netns"],
    ["--mode", "offline", "--priority", "20"],
    ["--mode", "lockstep", "--link-delay", "soon"],
    ["--mode", "lockstep", "--link-loss", "1.5"],
])
def test_bad_link_options_exit_2_before_any_point(args, tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "flexarm_bringup.cli", "sweep", "--case", "fig8", "--dt-range",
         "0.004:0.004:0.001", "--out", str(tmp_path / "out"), *args],
        capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("flexarm sweep: error: "), done.stderr
    assert not (tmp_path / "out").exists()


def test_a_faulted_run_is_neither_converged_nor_diverged():
    runs = [{"converged": True, "diverged": False, "settling_time_s": 5.0, "fault": None},
            {"converged": False, "diverged": False, "settling_time_s": None,
             "fault": "plant fault"},
            {"converged": False, "diverged": True, "settling_time_s": None, "fault": "diverged"}]
    for r in runs:
        r["faulted"] = run_faulted(r["fault"])
    rec = aggregate(0.004, runs)
    assert rec["converged_fraction"] == pytest.approx(1 / 3)  # over every run, as before
    assert rec["faulted_fraction"] == pytest.approx(1 / 3)
    assert rec["diverged_fraction"] == pytest.approx(1 / 3)
    assert rec["faults"] == {"plant fault": 1}
    assert not run_faulted(None) and not run_faulted("diverged")
    assert run_faulted("plant fault") and run_faulted("observer died")
    config = SweepConfig("fig8", [0.004], mode="realtime", priority=20)
    result = SweepResult(config, None, (None, None), None, None, [], [rec], 1.0, "test")
    rows, headers = result.table()
    assert rows[0][headers.index("faults")] == "1 plant fault"
    assert rows[0][headers.index("converged")] == "1/3"
    data = result.to_dict()
    assert (data["run_count"], data["faulted_runs"], data["priority"]) == (3, 1, 20)
    assert data["points"][0]["faulted_fraction"] == pytest.approx(1 / 3)
    assert data["link"] is None
    from flexarm_bringup.sweep_report import header_text

    assert "3 runs, 1 faulted" in header_text(result)


def test_progress_bar_shows_an_eta():
    stream = io.StringIO()
    bar = ProgressBar(stream)
    bar.plan(4)
    bar.step("a")
    bar.step("b")
    bar.close()
    text = stream.getvalue()
    assert "2/4 points" in text and "ETA" in text and "ETA ?" in text.split("\r")[1]
    assert bar.eta_s() is not None and bar.eta_s() >= 0


def _verdicts(result):
    return {round(p["dt_s"], 9): p["converged"] for p in result.points}


@pytest.mark.slow
def test_offline_sweep_matches_direct_runs_and_bisects():
    config = SweepConfig("fig10", parse_dt_range(FIG10_POINTS), damping=0.0, tolerance=5e-5)
    with LocalExecutor(2) as executor:
        result = run_sweep(config, executor)
    verdicts = _verdicts(result)
    for dt in parse_dt_range(FIG10_POINTS):
        direct = simulate(*load_case("fig10", damping=0.0), sample_period=dt, duration=40.0)
        assert verdicts[round(dt, 9)] == direct.converged
    assert verdicts[0.0415] and not verdicts[0.04175] and verdicts[0.042]
    lo, hi = result.bracket_s
    assert lo < hi <= lo + 5e-5 and result.critical_sample_period_s == hi
    assert 0.0415 <= lo and hi <= 0.04175
    data = result.to_dict()
    assert {"critical_sample_period_s", "bracket_s", "points"} <= set(data)
    json.dumps(data)


@pytest.mark.slow
def test_dask_local_cluster_gives_the_local_results():
    from dask.distributed import Client, LocalCluster

    config = SweepConfig("fig10", parse_dt_range(FIG10_POINTS), damping=0.0, bisect=False,
                         windows=False)
    with LocalExecutor(2) as executor:
        local = run_sweep(config, executor)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dask_executor = DaskExecutor(client)
        assert dask_executor.workers == 2
        remote = run_sweep(config, dask_executor)
        # a scheduler address works the same way
        with make_executor(scheduler=cluster.scheduler_address) as by_address:
            assert isinstance(by_address, DaskExecutor)
            assert by_address.map(abs, [-1, 2, -3]) == [1, 2, 3]
    assert [p["dt_s"] for p in remote.points] == [p["dt_s"] for p in local.points]
    for a, b in zip(local.points, remote.points, strict=True):
        assert a["converged"] == b["converged"]
        assert a["settling_time_s"] == b["settling_time_s"]  # deterministic: bit-identical


@pytest.mark.integration
@pytest.mark.slow
def test_lockstep_sweep_gives_the_offline_verdicts(ros_env, tmp_path, monkeypatch):
    for key in ("ROS_DOMAIN_ID", "ROS_LOG_DIR", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(key, ros_env[key])
    dts = parse_dt_range(FIG10_POINTS)
    offline = run_sweep(SweepConfig("fig10", dts, damping=0.0, bisect=False, windows=False))
    lockstep = run_sweep(SweepConfig("fig10", dts, damping=0.0, mode="lockstep", bisect=False,
                                     windows=False, domain_ids=[int(ros_env["ROS_DOMAIN_ID"])]))
    assert all(not r.get("error") for p in lockstep.points for r in p["runs"])
    assert _verdicts(lockstep) == _verdicts(offline)
    assert set(_verdicts(offline).values()) == {True, False}
    for a, b in zip(offline.points, lockstep.points, strict=True):
        if a["converged"]:
            assert b["settling_time_s"] == pytest.approx(a["settling_time_s"], abs=1e-6)
    assert lockstep.critical_sample_period_s == offline.critical_sample_period_s == 0.04175


@pytest.mark.slow
def test_cli_writes_json_table_and_png(tmp_path):
    out = tmp_path / "sweep"
    done = subprocess.run(
        [sys.executable, "-m", "flexarm_bringup.cli", "sweep", "--case", "fig10",
         "--dt-range", "0.0415:0.042:0.00025", "--damping", "0", "--no-bisect", "--jobs", "2",
         "--out", str(out), "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    data = json.loads(done.stdout)
    assert data["critical_sample_period_s"] == pytest.approx(0.04175)
    assert data["bracket_s"][1] == pytest.approx(0.04175)
    assert len(data["points"]) >= 3
    assert "ETA" in done.stderr
    assert (out / "sweep.png").stat().st_size > 0
    assert json.loads((out / "sweep.json").read_text())["points"] == data["points"]
    assert data["damping_ratio"] == 0.0


#: Fig 8 at 4 ms converges within 8 s (t_s 5.18 s offline); at 13.9 ms it diverges early.
FIG8_POINTS = "0.004:0.0139:0.0099"


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_lockstep_sweep_through_a_lossy_relay_gives_the_offline_verdicts(ros_env, tmp_path):
    """Lockstep over the relay with 1 ms delay and 1 % loss: the plant re-sends what was lost
    (a short resend timeout keeps the run quick) and every re-send gets a draw of its own, so
    the loop is the offline loop: same verdicts, same settling time."""
    out = tmp_path / "sweep"
    done = subprocess.run(
        [sys.executable, "-m", "flexarm_bringup.cli", "sweep", "--case", "fig8", "--dt-range",
         FIG8_POINTS, "--mode", "lockstep", "--duration", "8", "--no-bisect", "--no-windows",
         "--link-delay", "1ms", "--link-loss", "1%", "-p", "plant.command_timeout=0.05",
         "--domain-ids", ros_env["ROS_DOMAIN_ID"], "--out", str(out), "--json"],
        env=ros_env, capture_output=True, text=True, timeout=110)
    assert done.returncode == 0, done.stderr[-3000:]
    data = json.loads(done.stdout)
    assert data["link"] == {"delay_s": 0.001, "jitter_s": 0.0, "loss": 0.01, "loss_by": "relay",
                            "netns": False, "relay": True}
    assert json.loads((out / "sweep.json").read_text())["link"] == data["link"]
    offline = run_sweep(SweepConfig("fig8", parse_dt_range(FIG8_POINTS), duration=8.0,
                                    bisect=False, windows=False))
    assert {round(p["dt_s"], 9): p["converged"] for p in data["points"]} == _verdicts(offline)
    assert set(_verdicts(offline).values()) == {True, False}
    runs = [r for p in data["points"] for r in p["runs"]]
    assert data["faulted_runs"] == 0 and all(r["fault"] in (None, "diverged") for r in runs)
    # the relay did drop messages (every one re-sent and through)
    assert sum(r["measured_loss"] for r in runs) > 0
    for a, b in zip(offline.points, data["points"], strict=True):
        if a["converged"]:
            assert b["settling_time_s"] == pytest.approx(a["settling_time_s"], abs=1e-6)
    print(f"\nlockstep sweep through the relay: {data['wall_time_s']:.1f} s, measured loss "
          f"{[r['measured_loss'] for r in runs]}")
