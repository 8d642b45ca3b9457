"""``gcs positioning`` end to end, as a child process, and its error handling."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.util import REPO_ROOT, module_command, subprocess_env

ROW_KEYS = {
    "sigma_m",
    "baseline_rmse_m",
    "baseline_robust_rmse_m",
    "baseline_detour_rmse_m",
    "deployed_rmse_m",
    "deployed_crlb_m",
    "deployed_nearest3_rmse_m",
    "baseline_real_rmse_m",
    "baseline_real_robust_rmse_m",
    "baseline_real_no_fix_fraction",
    "deployed_hint_los_as_nlos",
    "deployed_hint_nlos_as_los",
}


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        module_command("gcs.positioning", *args),
        cwd=REPO_ROOT,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_writes_json_with_the_keys_and_the_figures(tmp_path, standin_paper_file):
    out = tmp_path / "figs"
    report_path = tmp_path / "report.json"
    proc = run_cli(
        "--scenario",
        "paper",
        "--seed",
        "3",
        "--anchors",
        standin_paper_file,
        "--trials",
        "400",
        "--floor-resolution",
        "2.5",
        "--floor-trials",
        "3",
        "--chain-trials",
        "20",
        "--json",
        str(report_path),
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(report_path.read_text())
    assert [r["sigma_m"] for r in report["rows"]] == [0.2, 0.4, 0.6, 0.8, 1.0]
    for row in report["rows"]:
        assert row.keys() >= ROW_KEYS
        assert row["baseline_rmse_m"] > 5.0
        assert row["baseline_anchors_used"] == 8 and row["baseline_nlos_used"] == 7
        assert row["deployed_rmse_m"] <= 1.25 * row["deployed_crlb_m"]
        # The realistic hint is wrong on some links both ways, so a few NLOS ranges pass the
        # hint (the ideal run below uses none); the residual check keeps the fix on the bound.
        assert row["deployed_nlos_used"] < 2.0
        assert 0.02 < row["deployed_hint_los_as_nlos"] < 0.15
        assert 0.02 < row["deployed_hint_nlos_as_los"] < 0.15
        assert row["deployed_nearest3_anchors_used"] == 3
        assert row["baseline_real_rmse_fixed_m"] > row["deployed_rmse_m"]
    assert report["rows"][-1]["deployed_rmse_m"] <= 1.2
    assert not report["ideal"] and report["range_calibration_m"] > 0
    assert report["floor"]["hint_nlos_as_los"] > 0
    assert report["baseline_max_range_m"] >= 73.0 > report["deployed_max_range_m"]
    assert [link["obstacles"] > 0 for link in report["baseline_links"]].count(True) == 7
    assert report["deployed_p95_error_m"] > 0
    assert report["tag_m"] == [55.0, 48.0]
    assert len(report["baseline_anchors_m"]) == 8
    for name in (
        "fig3_layout.png",
        "fig4_baseline_errors.png",
        "fig5_deployed_errors.png",
        "floor_error_map.png",
        "chain_growth.png",
        "error_vs_sigma.png",
    ):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "whole floor" in proc.stdout


def test_same_seed_same_numbers(tmp_path, standin_paper_file):
    args = [
        "--anchors",
        standin_paper_file,
        "--trials",
        "50",
        "--sigmas",
        "0.5",
        "--floor-resolution",
        "5",
        "--floor-trials",
        "2",
        "--chain-trials",
        "5",
    ]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert run_cli(*args, "--json", str(a)).returncode == 0
    assert run_cli(*args, "--json", str(b)).returncode == 0
    assert json.loads(a.read_text())["rows"] == json.loads(b.read_text())["rows"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--anchors", "/nonexistent/stations.json"], "does not exist"),
        (["--scenario", "nowhere"], "unknown scenario"),
        (["--trials", "1"], "--trials"),
        (["--sigmas", "0", "--anchors", "x.json"], "--sigmas"),
        (["--tag", "22", "60"], "not in free space"),
    ],
)
def test_bad_input_is_named(args, message, standin_paper_file):
    if "--anchors" not in args:
        args = [*args, "--anchors", standin_paper_file]
    proc = run_cli(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_anchor_file_contents(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"stations": []}')
    proc = run_cli("--anchors", str(bad))
    assert proc.returncode == 2 and "base_stations" in proc.stderr
    bad.write_text("[[1, 2], [3]]")
    proc = run_cli("--anchors", str(bad))
    assert proc.returncode == 2 and "base stations" in proc.stderr


def test_deploys_with_gcs_simulate_and_saves_the_stations_for_reuse(tmp_path):
    """The product path: no --anchors, so ``gcs simulate`` lands the stations (small floor)."""
    saved, first, second = tmp_path / "stations.json", tmp_path / "a.json", tmp_path / "b.json"
    common = ["--scenario", "small", "--seed", "1", "--trials", "100", "--sigmas", "0.3", "1.0",
              "--floor-resolution", "2", "--floor-trials", "2", "--chain-trials", "5"]  # fmt: skip
    proc = subprocess.run(
        module_command("gcs", "positioning", *common, "--save-anchors", str(saved),
                       "--json", str(first)),
        cwd=REPO_ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads(first.read_text())
    assert report["deployment_source"] == "gcs simulate"
    stations = json.loads(saved.read_text())["base_stations"]
    assert report["deployed_anchors_m"] == stations and len(stations) >= 3
    assert report["deployed_p95_error_m"] > 0 and report["floor"]["cells"] > 0
    again = run_cli(*common, "--anchors", str(saved), "--json", str(second))
    assert again.returncode == 0, again.stderr
    assert json.loads(second.read_text())["rows"] == report["rows"]


def test_ideal_switch_gives_the_papers_premise(tmp_path, standin_paper_file):
    report_path = tmp_path / "ideal.json"
    proc = run_cli(
        "--ideal", "--anchors", standin_paper_file, "--trials", "200", "--sigmas", "0.4",
        "--floor-resolution", "5", "--floor-trials", "2", "--chain-trials", "10",
        "--json", str(report_path),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads(report_path.read_text())
    assert report["ideal"] and report["range_calibration_m"] == 0
    (row,) = report["rows"]
    assert row["deployed_nlos_used"] == 0
    assert row["deployed_hint_los_as_nlos"] == 0 and row["deployed_hint_nlos_as_los"] == 0
    assert row["deployed_rmse_m"] <= 1.1 * row["deployed_crlb_m"]
