"""``flexarm reproduce`` (docs/reproduction.md): one small piece, against direct library calls."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flexarm_bringup import reproduce as rep
from flexarm_bringup.cases import load_case
from flexarm_bringup.cli import main
from flexarm_observer.controller import ControllerDesign
from flexarm_observer.simulation import settling_time, simulate
from flexarm_observer.stability import stability_report


@pytest.fixture(scope="module")
def fig6_quick(tmp_path_factory):
    """``flexarm reproduce --quick --only figures,modes --cases fig6 --json`` into a tmp dir."""
    out = tmp_path_factory.mktemp("repro")
    import contextlib
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(
            [
                "reproduce",
                "--quick",
                "--out",
                str(out),
                "--only",
                "figures,modes",
                "--cases",
                "fig6",
                "--json",
            ]
        )
    assert code == 0
    printed = json.loads(buffer.getvalue())
    return out, printed


def test_quick_run_writes_json_and_figure(fig6_quick):
    out, printed = fig6_quick
    assert not (out / "reproduction.json").exists()  # a partial run never replaces the record
    stored = json.loads((out / "reproduction_partial.json").read_text())
    assert stored == printed
    assert stored["complete"] is False
    assert stored["sections"] == {"figures": "done", "modes": "done"}
    for key in ("settling_time", "settling_band_deg", "min_dwell_s", "divergence"):
        assert key in stored["definitions"]
    # the paper's figures at the paper's beta = 0, said so (the case files default to 0.002)
    assert stored["definitions"]["paper_damping_ratio"] == 0.0
    assert "beta = 0" in stored["definitions"]["damping"]
    (row,) = stored["figures"]
    assert row["case"] == "fig6" and row["loop"] == "unified" and row["damping_ratio"] == 0.0
    assert set(row["paper"]) >= {"phi_f_deg", "payload_ratio", "settling_time_s"}
    assert (out / row["figure"]).is_file() and (out / row["figure"]).stat().st_size > 10_000
    ours = row["ours"]
    for key in (
        "converged",
        "diverged",
        "settling_time_s",
        "switch_time_s",
        "final_tip_error_m",
        "final_state",
        "samples",
        "phi_f_deg",
        "payload_ratio",
        "settling_time_by_band_s",
    ):
        assert key in ours
    assert "wall_time_s" not in ours  # the record is deterministic
    assert [m["case"] for m in stored["modes"]] == ["fig6"]
    # the markdown tables render from the stored record
    tables = rep.markdown_tables(stored)
    assert "| 6 |" in tables and "φ^f" in tables


def test_fig6_row_equals_a_direct_simulation(fig6_quick):
    out, printed = fig6_quick
    (row,) = printed["figures"]
    # the figures are the paper's: beta = 0, whatever the case file's default
    direct = simulate(*load_case("fig6"), duration=30.0, damping=0.0)
    summary = direct.summary_dict()
    ours = row["ours"]
    for key in (
        "converged",
        "diverged",
        "settling_time_s",
        "switch_time_s",
        "final_tip_error_m",
        "final_state",
        "samples",
        "sample_period_s",
    ):
        assert ours[key] == summary[key], key
    assert ours["phi_f_deg"] == direct.extra["phi_f_deg"]
    arm_case, _ = load_case("fig6")
    assert ours["payload_ratio"] == arm_case.model().payload_ratio
    for band, value in ours["settling_time_by_band_s"].items():
        assert value == settling_time(
            direct.t, direct.theta_tip, direct.phi_tip, direct.target_angles, float(band)
        )
    assert ours["settling_time_by_band_s"]["0.1"] == summary["settling_time_s"]


def test_modes_row_matches_the_models():
    row = rep.modes_row("fig8")
    arm_case, _ = load_case("fig8")
    assert row["observer_omega_rad_s"] == [float(w) for w in arm_case.model(4).natural_frequencies]
    assert row["plant_omega_rad_s"] == [float(w) for w in arm_case.model().natural_frequencies]
    # every mode of (K, beam mass) gets beta; the payload-dominated fundamental much less
    assert 0 < row["effective_damping_fundamental"] < row["damping_ratio"]
    assert row["effective_damping_top"] == pytest.approx(row["damping_ratio"], rel=0.2)


def test_linear_critical_agrees_with_the_stability_scan():
    arm_case, params = load_case("fig8")
    design = ControllerDesign.from_case(arm_case, params)
    record, coarse, fine = rep.linear_critical(design, "standard", 0.0)
    report = stability_report("fig8", rep.LINEAR_COARSE_GRID, "standard", 0.0, design=design)
    assert record["critical_coarse_s"] == report.critical_sample_period
    np.testing.assert_array_equal(coarse.radii, report.radii)
    # the fine grid finds the same boundary (no narrow window for this arm)
    assert record["critical_s"] == pytest.approx(report.critical_sample_period, abs=2e-6)
    assert record["fine_step_s"] <= rep.LINEAR_FINE_MAX_STEP_S
    assert fine.dts[-1] <= report.critical_sample_period + rep.LINEAR_COARSE_GRID[2] + 1e-12


def test_envelope_decay_recovers_an_exponential():
    t = np.linspace(0.0, 400.0, 40001)
    err = np.radians(2.0) * np.exp(-0.01 * t) * np.cos(2.0 * t)
    centres, peaks = rep.error_envelope(t, 0.25 + err, 0.5 + 0 * t, (0.25, 0.5), window=20.0)
    fit = rep.envelope_decay(centres, peaks)
    assert fit["decay_rate_1_s"] == pytest.approx(0.01, rel=0.02)
    assert fit["extrapolated_settling_s"] == pytest.approx(math.log(20.0) / 0.01, rel=0.05)


def test_critical_files_are_validated(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"case": "fig8"}))
    with pytest.raises(ValueError, match="find-critical"):
        rep.reproduce(
            tmp_path,
            quick=True,
            sections=["modes"],
            cases=["fig8"],
            critical_files=[bad],
            log=lambda _m: None,
        )
    with pytest.raises(ValueError, match="unknown section"):
        rep.reproduce(tmp_path, sections=["nope"], log=lambda _m: None)


def test_sampled_rows_and_bisections_run_at_the_paper_beta(monkeypatch):
    """Every figure, sampled and critical-dt run of the record passes beta = 0 explicitly,
    whatever the case file's default."""
    from flexarm_bringup.reproduce import runs, sections
    from flexarm_bringup.reproduce.spec import PAPER_DAMPING, SAMPLED_RUNS

    seen = []

    def fake_simulate(*args, grid=(), **kwargs):
        seen.append(kwargs.get("damping"))
        raise RuntimeError("stop")

    import flexarm_observer.simulation as simulation
    import flexarm_observer.stability as stability

    monkeypatch.setattr(simulation, "simulate", fake_simulate)
    monkeypatch.setattr(stability, "find_critical_sample_period", fake_simulate)
    for call in (lambda: runs.figure_row("fig8"), lambda: runs.sampled_row(SAMPLED_RUNS[0]),
                 lambda: sections._bisect("fig8", "standard")):
        with pytest.raises(RuntimeError, match="stop"):
            call()
    assert seen == [PAPER_DAMPING] * 3 and PAPER_DAMPING == 0.0
