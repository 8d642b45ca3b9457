"""The ground station killed (``kill -9``) mid-deployment, then ``gcs run --resume``: the
deployment completes, with the first run's stations and every line of its events kept.

Real processes on real sockets: sim_vehicle and two ``gcs run`` processes, one after the
other, on the same run directory. So that the vehicles' failsafes do not land them while the
ground station is down (PX4: offboard loss puts a vehicle in Hold for COM_FAIL_ACT_T, 5 s,
then lands it; ArduPilot lands FS_GCS_TIMEOUT, 5 s, after the last GCS heartbeat), the test
sets COM_FAIL_ACT_T to 300 s (FS_GCS_TIMEOUT to 120 s) over MAVLink before the first run. One
explorer is landed while the ground station is down (a pymavlink peer sends it NAV_LAND, as
its failsafe would have): the resumed run must take it as a ground spare and fly it again.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from bench.bench_faults import set_fleet_param
from tests.e2e.helpers import Gcs, Listener, Sim, assert_all_landed, wait_for

VEHICLES = 12  # of 12, spares still fly when the first flown stations register
# So that the vehicles wait in the air for the resumed ground station: PX4 holds this long
# after losing offboard setpoints (then lands), ArduPilot's GCS failsafe waits this long for
# a heartbeat (at its maximum, 120 s; meanwhile GUIDED stops and hovers on a velocity timeout).
HOLD_PARAMS = {"px4": ("COM_FAIL_ACT_T", 300.0), "ardupilot": ("FS_GCS_TIMEOUT", 120.0)}


def land_while_down(port: int, sysid: int) -> None:
    """NAV_LAND to ``sysid`` from a pymavlink peer on the fleet's port, until it is down."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    listener = Listener(port)
    nan = float("nan")
    try:

        def down() -> bool:
            listener.conn.mav.command_long_send(
                sysid, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, nan, nan, nan, nan
            )
            return listener.all_down({sysid})

        wait_for(down, 60, f"sysid {sysid} landed and disarmed")
    finally:
        listener.close()


def lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_gcs_killed_mid_deployment_resumes_and_completes(tmp_path: Path, flavor: str) -> None:
    sim = Sim(tmp_path / "sim", "--seed", 2, "--flavor", flavor, count=VEHICLES)
    sysids = [v["sysid"] for v in sim.fleet["vehicles"]]
    run = tmp_path / "run"
    first = second = None
    try:
        first_engine = None
        name, value = HOLD_PARAMS[flavor]
        set_fleet_param(sim.port, sysids, name, value)
        first = Gcs(sim.fleet_path, run, "--exit-when-deployed", "--time-limit", "400")
        first_engine = first.wait_event(lambda e: e["event"] == "engine_created", 300, "engine")
        surveyed = set(first_engine["first_three"])
        flown = first.wait_event(
            lambda e: (
                e["event"] == "station_registered"
                and e["source"] == "engine"
                and e["sysid"] not in surveyed
            ),
            300,
            "a station registered by flight",
        )
        airborne = {e["sysid"] for e in first.events() if e["event"] == "under_velocity_control"}
        assert len(airborne) >= 2, first.story()
        first.proc.send_signal(signal.SIGKILL)
        first.proc.wait(30)
        killed_at = time.time()
        before = lines(run / "events.jsonl")
        checkpoint = json.loads((run / "checkpoint.json").read_text())
        kept = [s["sysid"] for s in checkpoint["stations"]]
        registered_before = {
            e["sysid"]
            for e in first.events()
            if e["event"] == "station_registered" and e["source"] == "engine"
        }
        # Landing order is the order the engine told them to land (land_station).
        landing_order = [
            e["sysid"]
            for e in first.events()
            if e["event"] == "land_station" and e["sysid"] in registered_before
        ]
        first.kill()
        # An explorer lands while the ground station is down (its failsafe, sooner).
        flying = [
            sysid
            for sysid, phase in zip(checkpoint["sysids"], checkpoint["phases"], strict=True)
            if phase in ("explore", "transit", "wait", "return")
        ]
        victim = flying[-1] if len(flying) >= 2 else None  # and the others are taken back
        if victim is not None:
            land_while_down(sim.port, victim)
        restarted_at = time.time()

        second = Gcs(
            sim.fleet_path, run, "--exit-when-deployed", "--time-limit", "400", resume=True
        )
        code = second.wait(300)
        stats = sim.stop()
    finally:
        for gcs in (first, second):
            if gcs is not None:
                gcs.kill()
        sim.kill()
    out = second.output()
    assert "Traceback" not in out, out
    assert code == 0, second.story()
    after = lines(run / "events.jsonl")
    assert after[: len(before)] == before  # nothing the first run logged is lost
    events = [json.loads(line) for line in after]
    starts = [e for e in events if e["event"] == "run_start"]
    assert len(starts) == 2 and starts[0]["pid"] != starts[1]["pid"], starts
    assert starts[1]["resume"] is True
    (resumed,) = [e for e in events if e["event"] == "resumed"]
    assert events.index(resumed) >= len(before)
    # Every station registered before the kill is kept, in landing order.
    assert kept == landing_order, (kept, landing_order)
    assert flown["sysid"] in kept
    # ... with those told to land before the kill that were down when it resumed, in the
    # engine's landing order.
    landed_while_down = resumed["stations_landed_while_down"]
    assert sorted(resumed["stations"]) == sorted(kept + landed_while_down), resumed
    assert [s for s in resumed["stations"] if s in kept] == kept, resumed
    summary = second.summary()
    cover = {
        k: summary[k]
        for k in ("los3_fraction", "localizable", "completion_time_s", "gcs_cover_time_s",
                  "belief_cover_fraction")
    }  # fmt: skip
    assert cover["gcs_cover_time_s"] is not None, f"{cover}\n{second.story()}"
    # The cover is judged on the sight lines of the map at the plan; scans after it refine
    # the map the final figure is taken on (ArduPilot's 8 sectors most: 0.9987 seen once).
    assert cover["belief_cover_fraction"] >= 0.99, f"{cover}\n{second.story()}"
    if flavor == "px4":
        # In ground truth too. ArduPilot's coarse proximity sectors leave the belief map
        # short of the truth at times (a few cells; test_deploy asserts no truth cover for
        # it either): there the GCS's own cover is what the resume is judged on.
        assert cover["los3_fraction"] == 1.0 and cover["localizable"], f"{cover}\n{second.story()}"
        assert cover["completion_time_s"] is not None, f"{cover}\n{second.story()}"
    collided = {k: summary[k] for k in ("collisions", "wall_collisions_reported", "uav_contacts")}
    assert summary["collisions"] == 0, f"{collided}\n{second.story()}"
    stations = json.loads((run / "base_stations.json").read_text())
    assert [s["sysid"] for s in stations if s["sysid"] in kept] == kept
    # The trajectory holds both runs: ticks from before the kill and after the restart.
    traj = np.load(run / "trajectory.npz")
    t = traj["t"]
    assert np.all(np.diff(t) > 0), "trajectory not in time order"
    assert t[0] < flown["engine_t"] < resumed["engine_t"] < t[-1]
    assert resumed["reacquire_failed"] == [], second.story()
    if victim is not None:  # a ground spare, flown again (the cover was not met yet)
        assert victim in resumed["ground_spares"] and victim in resumed["relaunch"], resumed
        assert any(
            e["event"] == "under_velocity_control" and e["sysid"] == victim
            for e in events[events.index(resumed) :]
        ), f"victim {victim} never flew again\n{second.story()}"
    print(
        f"resume ({flavor}): killed after {len(before)} events with {len(kept)} stations {kept} "
        f"(+ landed while down {resumed['stations_landed_while_down']}); "
        f"resumed control {resumed['time'] - killed_at:.1f} s after the kill, "
        f"{resumed['time'] - restarted_at:.1f} s after the restart (recover "
        f"{resumed['recover_s']} s); re-acquired {resumed['airborne_reacquired']}, "
        f"failed {resumed['reacquire_failed']}, landing {resumed['landing']}, ground spares "
        f"{resumed['ground_spares']} (victim {victim}), relaunch {resumed['relaunch']}; "
        f"deployed with {summary['base_stations']} stations, truth los3 "
        f"{summary['los3_fraction']:.4f} localizable {summary['localizable']}, "
        f"GCS cover at {summary['gcs_cover_time_s']} s (truth completion "
        f"{summary['completion_time_s']} s), {len(t)} ticks"
    )
    assert_all_landed(stats, sim.output())
