"""`gcs demo` end to end on a small fleet: it flies, reports, and leaves no process behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest

from tests.e2e.helpers import wait_for
from tests.util import REPO_ROOT, module_command, subprocess_env


def processes_mentioning(text: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmdline:
            found.append(int(entry.name))
    return found


def demo(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        module_command(
            "gcs", "demo", "--scenario", "small", "--uavs", "8", "--speedup", "3",
            "--view", "none", "--out", out, *extra,
        ),
        cwd=REPO_ROOT, env=subprocess_env(), stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def test_demo_flies_reports_and_cleans_up(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = demo(out)
    try:
        output, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode in (0, 1), output
    assert "Traceback" not in output, output
    summary = json.loads((out / "run" / "summary.json").read_text())
    assert summary["uavs"] == 8 and summary["base_stations"] >= 4
    for name in ("small_deployment.png", "small_los_cover.png", "small_tags.png"):
        assert (out / "run" / name).stat().st_size > 10_000, name
    assert "gcs demo: tag 200 (whole run): median error" in output
    assert "deployed" in summary["tags"]["200"]  # the figures once the cover was met, or None
    # The final network solve, scored against the simulator's truth after the run.
    truth = summary["network"]["truth"]
    assert truth["stations"] == summary["base_stations"] - 3, summary["network"]
    # Within 3σ of the truth (5 cm at least): the range offset calibrated on the start box
    # takes the LOS multipath bias out, and each pair's own spread is in the covariance.
    assert truth["solved_rmse_m"] < max(3 * truth["predicted_rmse_m"], 0.05), truth
    assert "gcs demo: network solve of" in output
    stats = json.loads((out / "sim_stats.json").read_text())  # written as the simulator stops
    assert all(not v["armed"] for v in stats["vehicles"])
    assert processes_mentioning(str(out)) == []


def test_a_fleet_too_small_for_the_floor_lands_and_says_so(tmp_path: Path) -> None:
    """Five vehicles cannot cover `small` localisably (the oracle's optimum is six): every one
    lands as a station, and the run ends with exit 1 saying the fleet is too small, not with
    "cover objective met"."""
    out = tmp_path / "demo"
    proc = demo(out, "--uavs", "5")
    try:
        output, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, output[-3000:]
    assert "Traceback" not in output, output[-3000:]
    assert "gcs run: fleet too small for the floor: all 5 stations landed" in output, output
    assert "cover objective met" not in output, output[-3000:]
    summary = json.loads((out / "run" / "summary.json").read_text())
    assert summary["base_stations"] == 5 and summary["los3_fraction"] < 1.0, summary
    assert all(not v["armed"] for v in summary["vehicles"]), summary["vehicles"]
    events = [json.loads(line) for line in (out / "run" / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert "cover_short_of_vehicles" in kinds and "cover_complete" not in kinds


def test_demo_interrupted_still_stops_the_simulator(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = demo(out)
    try:
        wait_for(lambda: (out / "run" / "events.jsonl").exists(), 120, "the run to start")
        wait_for(
            lambda: "deployment_start" in (out / "run" / "events.jsonl").read_text(),
            120,
            "the deployment",
        )
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=200)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in output, output
    assert proc.returncode == 130, output
    stats = json.loads((out / "sim_stats.json").read_text())
    assert all(not v["armed"] for v in stats["vehicles"])
    assert processes_mentioning(str(out)) == []


def test_demo_killed_takes_its_children_along(tmp_path: Path) -> None:
    """SIGKILL leaves no cleanup code to run: the simulator and the engine process still go
    (the parent-death signal), so nothing lingers on the machine."""
    out = tmp_path / "demo"
    proc = demo(out)
    try:
        wait_for(lambda: (out / "run" / "events.jsonl").exists(), 120, "the run to start")
        wait_for(
            lambda: "deployment_start" in (out / "run" / "events.jsonl").read_text(),
            120,
            "the deployment",
        )
        children = [
            int(pid)
            for task in Path(f"/proc/{proc.pid}/task").iterdir()
            for pid in (task / "children").read_text().split()
        ]
        assert len(children) >= 2  # the simulator and the engine process at least
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        wait_for(
            lambda: not any(Path(f"/proc/{pid}").exists() for pid in children),
            60,
            "the demo's children to exit",
        )
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_readme_demo_deploys_the_paper_floor(tmp_path: Path) -> None:
    """The README's first command as a user runs it: `gcs demo` with its defaults (paper,
    78 PX4 vehicles, one UDP link, the UWB console, real time) must deploy, cleanly."""
    out = tmp_path / "demo"
    proc = subprocess.Popen(
        module_command("gcs", "demo", "--view", "lines", "--out", out),
        cwd=REPO_ROOT, env=subprocess_env(), stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        output, _ = proc.communicate(timeout=1700)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=120)
    assert proc.returncode == 0, output[-5000:]
    summary = json.loads((out / "run" / "summary.json").read_text())
    assert summary["uavs"] == 78
    assert summary["los3_fraction"] == 1.0, summary
    assert summary["localizable"] is True
    assert summary["collisions"] == 0 and summary["uav_contacts"] == 0, summary
    assert summary["boundary_exits"] == 0
    assert summary["commands_failed"] == 0, summary
    assert summary["late_ticks_fraction"] <= 0.01, summary
    assert all(v["armed"] is False for v in summary["vehicles"])
    stats = json.loads((out / "sim_stats.json").read_text())
    assert all(not v["armed"] and v["position"][2] <= 0.02 for v in stats["vehicles"])
    assert all(v["collisions"] == 0 for v in stats["vehicles"])
    sim = stats["stats"]
    assert sim["late_share"] <= 0.01, sim  # the simulator kept real time
    assert "cover objective met" in output and "Traceback" not in output
    assert processes_mentioning(str(out)) == []
