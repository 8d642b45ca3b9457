"""`gcs run` deploys 8 simulated vehicles on `small` over real MAVLink, then everything lands.

sim_vehicle (its own process, sped up, with its UWB console) and `gcs run` (its own process)
talk over UDP on 127.0.0.1; both flavours, with and without 20 % packet loss on the link,
PX4 signed; the lossy PX4 run also drifts (odometry, 0.05 m/√s while flying), so its stations
land where they believe they are, tens of centimetres from where they are, and the live
network solve has something to correct. What is asserted is what must hold whatever the engine's
tuning: no crash, a summary with `gcs simulate`'s keys, stations registered, every vehicle
disarmed on the floor by the simulator's own truth, a complete run directory whose tlogs
pymavlink reads, and a network solve within a few σ of the simulator's truth.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gcs import rundir
from tests.e2e.helpers import Gcs, Sim, assert_all_landed

os.environ.setdefault("MAVLINK20", "1")


@pytest.fixture(scope="module")
def simulate_keys() -> set[str]:
    from gcs.simulate import simulate
    from sim_vehicle.world import load_world

    return set(simulate(load_world("small"), seed=0, uavs=8).summary)


def read_tlog(path: Path) -> tuple[Counter, set[int], list]:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    kinds: Counter = Counter()
    systems: set[int] = set()
    setpoints = []
    while (msg := conn.recv_match()) is not None:
        kind = msg.get_type()
        kinds[kind] += 1
        if kind == "HEARTBEAT" and msg.get_srcSystem() != 255:
            systems.add(msg.get_srcSystem())
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            setpoints.append((msg.vx, msg.vy, msg.vz))
    return kinds, systems, setpoints


@pytest.mark.parametrize(
    ("flavor", "loss", "drift"),
    [("px4", 0.0, 0.0), ("ardupilot", 0.0, 0.0), ("px4", 0.2, 0.05), ("ardupilot", 0.2, 0.0)],
    ids=["px4", "ardupilot", "px4-loss20-drift", "ardupilot-loss20"],
)
def test_deploy_small(
    flavor: str, loss: float, drift: float, tmp_path: Path, simulate_keys: set[str]
) -> None:
    extra: list[object] = ["--flavor", flavor, "--loss", loss, "--seed", 3, "--drift", drift]
    if flavor == "px4":
        key = tmp_path / "fleet.key"
        key.write_text(bytes(range(40, 72)).hex())
        extra += ["--signing-key", key]
    sim = Sim(tmp_path / "sim", *extra)
    gcs = Gcs(sim.fleet_path, tmp_path / "run", "--exit-when-deployed")
    try:
        code = gcs.wait(300)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert code in (0, 1), gcs.story()  # 1: the objective was not met in time (engine tuning)
    summary = gcs.summary()
    print(json.dumps({k: v for k, v in summary.items() if k not in ("vehicles", "links")}))

    # The summary: gcs simulate's keys, plus the live run's own.
    assert simulate_keys <= set(summary), simulate_keys - set(summary)
    for key in ("commands_sent", "commands_failed", "late_ticks_fraction"):
        assert key in summary
    assert summary["uavs"] == 8
    assert summary["commands_sent"] > 8 * 3  # rates, arm, takeoff, mode, land at least
    assert 0.0 <= summary["late_ticks_fraction"] < 1.0
    assert summary["base_stations"] >= 4, (
        "the first three and at least one flown station\n" + gcs.story()
    )
    if code == 0:
        assert summary["gcs_cover_time_s"] is not None
        assert summary["exit_reason"].startswith("deployed")

    # Every vehicle disarmed on the floor, by the simulator's own state.
    assert_all_landed(stats, sim.output())
    assert all(v["setpoints_rejected"] == 0 for v in stats["vehicles"])

    # The run directory.
    run = tmp_path / "run"
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    kinds = Counter(e["event"] for e in events)
    assert {e["source"] for e in events} == {"bridge", "engine", "gcs"}
    assert kinds["command_acked"] > 0 and kinds["station_registered"] >= 4
    # Landed by the engine's orders, or (a run that ran out of time) by the shutdown's land_all.
    (land_all,) = [e["results"] for e in events if e["event"] == "land_all"]
    landed_at_exit = sum(r == "landed" for r in land_all.values())
    assert (
        kinds["landed"] + kinds["station_in_place"] + landed_at_exit >= 8 - summary["vehicles_lost"]
    ), kinds
    stations = json.loads((run / "base_stations.json").read_text())
    assert len(stations) == summary["base_stations"]
    assert {s["sysid"] for s in stations} <= {v["sysid"] for v in sim.fleet["vehicles"]}
    # The network solve ran off the loop, on the stations' own ranges, and its final answer is
    # in the summary and base_stations.json, each flown station with a σ; against the
    # simulator's truth (evaluation only) it is within a few σ.
    solves = [e for e in events if e["event"] == "network_solve"]
    assert solves and kinds["network_solve_failed"] == 0, kinds
    assert all(e["converged"] and e["solve_s"] < 5.0 for e in solves)
    # The final solve ranges every station; an early one may hold a station at its prior: with
    # the realistic UWB model and a drifting fleet's (optimistic) aided landing prior, the first
    # flown station's three links were all rejected against it (docs/navigation.md).
    assert solves[-1]["links_used"] >= summary["base_stations"] - 3, solves[-1]
    network = summary["network"]
    assert network["solves"] == len(solves) and network["final"] == {
        k: v for k, v in solves[-1].items() if k in network["final"]
    }
    flown = [s for s in network["stations"] if not s["fixed"]]
    assert len(flown) == summary["base_stations"] - 3
    # Each flown station is known better than by its landing report alone (the prior's 2-D σ,
    # √2·σ per axis); the last to land, heard only for the seconds before the run ends, the
    # least (0.31 m once, in CI), the rest at 0.15-0.2 m.
    prior = math.sqrt(2.0) * network["prior_sigma_m"]
    assert all(0 < s["sigma_m"] < prior and len(s["cov"]) == 3 for s in flown), flown
    assert np.median([s["sigma_m"] for s in flown]) < 0.25, flown
    assert [s.get("sigma_m") for s in stations] == [s["sigma_m"] for s in network["stations"]]
    truth = {v["sysid"]: v["position"] for v in stats["vehicles"]}
    scored = rundir.network_errors(network, truth)
    assert scored["stations"] == len(flown), scored
    # Within 3σ of the truth (5 cm at least): the range offset calibrated on the start box
    # takes the LOS multipath bias out, and each pair's own spread is in the covariance.
    assert scored["solved_rmse_m"] < max(3 * scored["predicted_rmse_m"], 0.05), scored
    if drift:  # UWB aiding took the drift out of the landing reports (issue 11: ≤ 0.3 m); the
        # solve, on the same ranges, keeps them there (it cut un-aided reports by 3×)
        assert scored["registered_rmse_m"] < 0.3, scored
        assert scored["solved_rmse_m"] < scored["registered_rmse_m"] + scored["predicted_rmse_m"]
    tags = [json.loads(line) for line in (run / "tags.jsonl").read_text().splitlines()]
    assert tags and all(t["tag"] == 200 and math.isfinite(t["x"]) for t in tags)
    assert summary["tags"]["200"]["median_error_m"] < 2.0
    trajectory = np.load(run / "trajectory.npz")
    assert trajectory["position"].shape[1:] == (8, 3)
    assert len(trajectory["t"]) == summary["law_ticks"]
    (tlog,) = (run / "tlogs").glob("*.tlog")
    tlog_kinds, systems, setpoints = read_tlog(tlog)
    assert systems == set(range(1, 9))
    assert tlog_kinds["COMMAND_LONG"] > 0 and tlog_kinds["LOCAL_POSITION_NED"] > 0
    assert setpoints and np.isfinite(np.array(setpoints)).all()

    # gcs report draws the simulator's figures from it.
    from gcs.report import write_run_figures

    paths = write_run_figures(run, tmp_path / "figures")
    assert {p.name for p in paths} >= {"small_deployment.png", "small_los_cover.png"}
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_allow_partial_goes_on_without_the_missing(tmp_path: Path) -> None:
    """A ninth vehicle in the fleet file never answers: an error naming it, unless
    --allow-partial, which deploys the other eight."""
    from tests.e2e.helpers import run_gcs
    from tests.util import free_port

    sim = Sim(tmp_path / "sim", "--seed", 8)
    ghost_url = f"udpin:127.0.0.1:{free_port()}"
    try:
        ghost = {"url": ghost_url, "sysid": 9, "uwb_node": 9, "origin": [2.0, 18.0]}
        vehicles = [*sim.fleet["vehicles"], ghost]
        fleet = sim.write_fleet(
            tmp_path / "fleet.yaml", vehicles=vehicles, timeouts={"connect_s": 4}
        )
        strict = run_gcs("run", "--fleet", fleet, "--out", tmp_path / "strict", timeout=120)
        assert strict.returncode == 2, strict.stdout + strict.stderr
        assert "1 of 9 vehicle(s) not heard" in strict.stderr
        assert f"sysid 9 at {ghost_url}" in strict.stderr
        gcs = Gcs(fleet, tmp_path / "run", "--allow-partial", "--exit-when-deployed")
        code = gcs.wait(300)
        stats = sim.stop()
    finally:
        sim.kill()
    assert code in (0, 1), gcs.output()
    summary = gcs.summary()
    assert summary["uavs"] == 8 and summary["vehicles_absent"] == 1
    (row,) = [v for v in summary["vehicles"] if v["sysid"] == 9]
    assert row["state"] == "absent"
    assert_all_landed(stats, sim.output())


def test_deploys_without_uwb_and_says_positioning_is_off(tmp_path: Path) -> None:
    """A fleet file with no `uwb` entry (any SITL, a first hardware bring-up) deploys:
    stations come from the vehicles' reported positions, and the run says plainly that
    firefighter positioning is off."""
    import yaml

    sim = Sim(tmp_path / "sim", "--seed", 3)
    doc = {k: v for k, v in sim.fleet.items() if k != "uwb"}
    fleet = tmp_path / "fleet.yaml"
    fleet.write_text(yaml.safe_dump(doc, sort_keys=False))
    gcs = Gcs(fleet, tmp_path / "run", "--exit-when-deployed")
    try:
        code = gcs.wait(300)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert "firefighter positioning is off" in out
    assert code == 0, out
    summary = gcs.summary()
    assert summary["los3_fraction"] == 1.0 and summary["localizable"], summary
    assert summary["uwb"] is None and summary["positioning"]["frames"] == 0
    assert any(e["event"] == "uwb_off" for e in gcs.events())
    assert_all_landed(stats, sim.output())


def test_a_lagging_fleet_is_measured_in_flight_and_kept_off_the_walls(tmp_path: Path) -> None:
    """Vehicles that follow velocity setpoints through a 1 s first-order lag (PX4 SIH's
    offboard loop is 0.7–1.3 s): the GCS measures each one's lag in flight and holds its
    commands that much longer in the safety filter. Without that, the same run (seed 3)
    hit the walls 6 times."""
    sim = Sim(tmp_path / "sim", "--seed", 3, "--velocity-lag", 1.0)
    # Slower near walls: cover takes ~115 s, about the scenario's whole time limit.
    gcs = Gcs(sim.fleet_path, tmp_path / "run", "--exit-when-deployed", "--time-limit", "300")
    try:
        code = gcs.wait(400)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert code == 0, out
    summary = gcs.summary()
    assert summary["los3_fraction"] == 1.0 and summary["localizable"]
    assert summary["collisions"] == 0 and summary["wall_collisions_reported"] == 0
    assert summary["min_obstacle_clearance_m"] > 0.0
    assert summary["commands_failed"] == 0
    fits = [v["velocity_response"] for v in summary["vehicles"] if v["velocity_response"]]
    assert len(fits) >= 3
    for fit in fits:  # the lag itself, plus a few ticks of report age (more on a busy host)
        assert 0.9 <= fit["lag_s"] <= 1.8, fit
        assert 0.8 <= fit["time_constant_s"] <= 1.3, fit  # the grid's neighbours of 1.0 s
    logged = [e for e in gcs.events() if e["event"] == "velocity_response"]
    assert logged and all(e["hold_s"] >= e["lag_s"] for e in logged)
    assert_all_landed(stats, sim.output())
