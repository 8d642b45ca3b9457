"""Faults mid-mission: a vehicle goes silent, Ctrl-C, the GCS killed, a non-finite command.

Each ends with every vehicle disarmed on the floor, by the vehicles' own state: the
simulator's summary, or an independent pymavlink listener once the GCS is gone.
"""

from __future__ import annotations

import asyncio
import json
import signal
from pathlib import Path

import numpy as np
import pytest

from gcs.deployment import FLYING, DeploymentEngine
from gcs.scenario import load_scenario
from tests.e2e.helpers import (
    Gcs,
    Listener,
    Sim,
    UdpRelay,
    assert_all_landed,
    flying_events,
    udp_port_free,
    wait_for,
)
from tests.util import free_port


def consecutive_ports(count: int) -> int:
    for _ in range(50):
        base = free_port()
        if base + count < 65536 and all(udp_port_free(base + k) for k in range(count)):
            return base
    raise AssertionError("no run of free UDP ports")


def relayed_fleet(
    tmp_path: Path, seed: int, count: int = 8
) -> tuple[Sim, UdpRelay, int, int, Path]:
    """``count`` vehicles on their own links; one (not of the first three) through a relay
    process."""
    base = consecutive_ports(count)
    sim = Sim(
        tmp_path / "sim", "--url-template", f"udpout:127.0.0.1:{{{base}+i}}", "--seed", seed,
        count=count,
    )  # fmt: skip
    _, mission = load_scenario("small")
    origins = np.array([v["origin"] for v in sim.fleet["vehicles"]])
    first_three = set(DeploymentEngine(mission, origins).first_three)
    victim = max(set(range(count)) - first_three)
    gcs_port = free_port()
    relay = UdpRelay(base + victim, gcs_port)
    vehicles = [dict(v) for v in sim.fleet["vehicles"]]
    vehicles[victim]["url"] = f"udpin:127.0.0.1:{gcs_port}"
    fleet = sim.write_fleet(tmp_path / "fleet.yaml", vehicles=vehicles)
    return sim, relay, base + victim, sim.fleet["vehicles"][victim]["sysid"], fleet


def test_silent_vehicle_is_lost_and_the_law_goes_on(tmp_path: Path) -> None:
    """One vehicle's link runs through its own process; killing it silences the vehicle."""
    sim, relay, victim_port, victim_sysid, fleet = relayed_fleet(tmp_path, seed=2)
    gcs = Gcs(fleet, tmp_path / "run", "--exit-when-deployed", "--time-limit", "150")
    listener = None
    try:
        gcs.wait_event(
            lambda e: e["event"] == "under_velocity_control" and e["sysid"] == victim_sysid,
            120,
            "the victim under velocity control",
        )
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 60, "the deployment")
        relay.kill()
        code = gcs.wait(300)
        # The vehicle itself is fine: its failsafe (offboard and GCS link loss) lands it.
        listener = Listener(victim_port)
        wait_for(lambda: listener.all_down({victim_sysid}), 120, "the victim's failsafe landing")
        stats = sim.stop()
    finally:
        relay.kill()
        gcs.kill()
        sim.kill()
        if listener is not None:
            listener.close()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert code in (0, 1), out
    events = gcs.events()
    assert any(e["event"] == "vehicle_silent" and e["sysid"] == victim_sysid for e in events)
    assert any(
        e["source"] == "engine" and e["event"] == "uav_lost" and e["sysid"] == victim_sysid
        for e in events
    )
    summary = gcs.summary()
    assert summary["vehicles_lost"] == 1
    (victim_row,) = [v for v in summary["vehicles"] if v["sysid"] == victim_sysid]
    assert victim_row["state"] == "lost"
    assert summary["base_stations"] >= 4  # the law went on with the others
    assert_all_landed(stats, sim.output())


def test_every_explorer_lost_fails_without_claiming_cover(tmp_path: Path) -> None:
    """Four vehicles: the first three are stations where they stand, the fourth is the only
    explorer, and its link dies once the deployment has started. The floor was never
    explored: the run must fail (exit 1) and never claim the cover objective."""
    sim, relay, victim_port, victim_sysid, fleet = relayed_fleet(tmp_path, seed=3, count=4)
    gcs = Gcs(fleet, tmp_path / "run", "--exit-when-deployed", "--time-limit", "150")
    listener = None
    try:
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 120, "the deployment")
        relay.kill()
        code = gcs.wait(300)
        listener = Listener(victim_port)
        wait_for(lambda: listener.all_down({victim_sysid}), 120, "the victim's failsafe landing")
        stats = sim.stop()
    finally:
        relay.kill()
        gcs.kill()
        sim.kill()
        if listener is not None:
            listener.close()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert code == 1, out
    assert "cover objective met" not in out, out
    events = gcs.events()
    assert not [e for e in events if e["event"] in ("cover_complete", "deployed")], events
    assert any(e["event"] == "exploration_starved" for e in events)
    summary = gcs.summary()
    assert summary["exit_code"] == 1
    assert "lost before the floor was explored" in summary["exit_reason"], summary["exit_reason"]
    assert summary["completion_time_s"] is None and summary["gcs_cover_time_s"] is None
    assert_all_landed(stats, sim.output())


def test_vehicle_heard_again_resumes(tmp_path: Path) -> None:
    """The vehicle's own messages stop for a while (the GCS still reaches it, so it stays
    under velocity control and hovers); when they come back it is given back to the law."""
    sim, relay, _port, victim_sysid, fleet = relayed_fleet(tmp_path, seed=7)
    gcs = Gcs(fleet, tmp_path / "run", "--exit-when-deployed", "--time-limit", "150")
    try:
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 120, "the deployment")
        gcs.wait_event(
            lambda e: e["event"] == "under_velocity_control" and e["sysid"] == victim_sysid,
            60,
            "the victim under velocity control",
        )
        relay.toggle_mute()
        gcs.wait_event(
            lambda e: e["event"] == "vehicle_silent" and e["sysid"] == victim_sysid,
            60,
            "the victim marked silent",
        )
        relay.toggle_mute()
        resumed = gcs.wait_event(
            lambda e: (
                e["event"] in ("vehicle_resumes", "vehicle_not_resumable", "landing")
                and e["sysid"] == victim_sysid
            ),
            60,
            "the victim heard again",
        )
        code = gcs.wait(300)
        stats = sim.stop()
    finally:
        relay.kill()
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out and code in (0, 1), out
    assert resumed["event"] == "vehicle_resumes", resumed
    events = gcs.events()
    assert any(
        e["source"] == "engine" and e["event"] == "uav_regained" and e["sysid"] == victim_sysid
        for e in events
    )
    assert gcs.summary()["vehicles_lost"] == 0
    assert_all_landed(stats, sim.output())


@pytest.mark.parametrize(
    ("flavor", "sig", "terminal"),
    [("ardupilot", signal.SIGINT, True), ("px4", signal.SIGTERM, False)],
    ids=["ctrl-c-on-a-terminal", "sigterm"],
)
def test_stopped_mid_mission_lands_everything(
    flavor: str, sig: signal.Signals, terminal: bool, tmp_path: Path
) -> None:
    """Ctrl-C on a terminal (with the live view) or SIGTERM: the fleet lands, the summary is
    printed and written."""
    sim = Sim(tmp_path / "sim", "--flavor", flavor, "--seed", 4)
    gcs = Gcs(sim.fleet_path, tmp_path / "run", terminal=terminal)
    try:
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 120, "the deployment")
        wait_for(
            lambda: len(flying_events(gcs)) >= 3, 60, "three vehicles flying", progress=gcs.progress
        )
        gcs.proc.send_signal(sig)
        code = gcs.wait(120)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert code == 130, out
    assert '"base_stations"' in out and sig.name in out  # the printed summary and reason
    if terminal:
        assert "FireField gcs run" in out and "sysid" in out and "late ticks" in out
    summary = gcs.summary()
    assert summary["exit_reason"] == sig.name
    assert set(summary["vehicles"][0]) >= {"sysid", "state", "armed", "land_all"}
    landed_by_land_all = [v for v in summary["vehicles"] if v["land_all"] is not None]
    assert landed_by_land_all and all(v["land_all"] == "landed" for v in landed_by_land_all)
    assert_all_landed(stats, sim.output())


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_gcs_killed_vehicles_failsafes_land_them(flavor: str, tmp_path: Path) -> None:
    sim = Sim(tmp_path / "sim", "--flavor", flavor, "--seed", 5)
    gcs = Gcs(sim.fleet_path, tmp_path / "run")
    listener = None
    try:
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 120, "the deployment")
        wait_for(
            lambda: len(flying_events(gcs)) >= 3, 60, "three vehicles flying", progress=gcs.progress
        )
        gcs.proc.send_signal(signal.SIGKILL)
        gcs.proc.wait(30)
        # The GCS's port is free again: an independent pymavlink peer watches the vehicles.
        listener = Listener(sim.port)
        sysids = {v["sysid"] for v in sim.fleet["vehicles"]}
        wait_for(lambda: listener.all_down(sysids), 150, "every vehicle landed by its failsafe")
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
        if listener is not None:
            listener.close()
    assert_all_landed(stats, sim.output())
    took_off = [v for v in stats["vehicles"] if v["distance_m"] > 1.0]
    assert len(took_off) >= 3, "vehicles were flying when the GCS died"


def test_non_finite_command_is_never_sent(tmp_path: Path, monkeypatch) -> None:
    """Fault injection: the engine answers NaN for one steered UAV. The supervisor must not
    crash, never send it (the bridge would refuse it anyway), hover the vehicle and land it."""
    from gcs import mission as mission_module
    from gcs.fleet import load_fleet
    from gcs.rundir import RunDir

    sim = Sim(tmp_path / "sim", "--seed", 6)
    fleet = load_fleet(sim.fleet_path)
    world, mission = load_scenario(fleet.scenario)
    apply = mission_module.Supervisor._apply
    poisoned: list[int] = []

    def poisoned_apply(self, out, t):
        if t > 3.0:
            steered = [
                i
                for i, p in enumerate(out.phase)
                if p in FLYING and i not in self.engine.first_three
            ]
            if steered and not poisoned:
                poisoned.append(steered[0])
            if poisoned and out.phase[poisoned[0]] in FLYING:
                out.velocity[poisoned[0]] = np.nan
        return apply(self, out, t)

    monkeypatch.setattr(mission_module.Supervisor, "_apply", poisoned_apply)
    run_dir = RunDir(tmp_path / "run")
    supervisor = mission_module.Supervisor(
        fleet, world, mission, run_dir, exit_when_deployed=True, time_limit_s=150, say=print
    )
    try:
        result = asyncio.run(asyncio.wait_for(supervisor.run(), 400))
        stats = sim.stop()
    finally:
        sim.kill()
    assert result.exit_code in (0, 1), result.reason
    assert poisoned
    victim = supervisor.uavs[poisoned[0]].sysid
    events = [json.loads(line) for line in (tmp_path / "run/events.jsonl").open()]
    faults = [e for e in events if e["event"] == "fault" and e["sysid"] == victim]
    assert faults and faults[0]["problem"] == "non-finite setpoint refused"
    assert result.summary["vehicles_failed"] == 1
    assert any(e["event"] == "landed" and e["sysid"] == victim for e in events)
    assert all(v["setpoints_rejected"] == 0 for v in stats["vehicles"])  # none reached them
    assert_all_landed(stats, sim.output())


def test_time_limit_ends_the_run_with_everything_landed(tmp_path: Path) -> None:
    """--time-limit without --exit-when-deployed: the run still ends at the limit, lands
    every vehicle it flew and says why."""
    sim = Sim(tmp_path / "sim", "--seed", 9)
    gcs = Gcs(sim.fleet_path, tmp_path / "run", "--time-limit", "15")
    try:
        code = gcs.wait(300)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert code == 1, out
    summary = gcs.summary()
    assert summary["exit_reason"].startswith("time limit 15 s reached"), summary["exit_reason"]
    assert 15.0 <= summary["simulated_time_s"] < 60.0
    assert any(e["event"] == "objective_failed" for e in gcs.events())
    assert_all_landed(stats, sim.output())
    flown = [v for v in stats["vehicles"] if v["distance_m"] > 1.0]
    assert len(flown) >= 3  # it did fly before the limit
