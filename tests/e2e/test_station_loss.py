"""A base station's UWB module falls silent, its battery fails or it is kicked away: the GCS
retires it, the engine repairs the cover (with parked spares taken off again), and everything
ends on the floor. Once deployed (the law loop starts again), and mid-deployment with
``--exit-when-deployed``.

Real processes on real sockets: sim_vehicle (its UWB console switches the first flown
station's module off: ``--uwb-silence station@usr1`` on SIGUSR1, ``station@S`` S after it
landed; ``--battery-fault station@usr1`` fails its battery, which its autopilot then reports
critical in SYS_STATUS and HEARTBEAT; ``--kick-station station@usr1`` pushes it 1.5 m, and
its ranges to the others tell) and ``gcs run``.
"""

from __future__ import annotations

import re
import signal
from pathlib import Path

import pytest
import yaml

from sim_vehicle.world import read_scenario_file
from tests.e2e.helpers import Gcs, Sim, assert_all_landed, wait_for

# The plan spends the fleet on slivers as the map is explored, differently from run to run:
# on seed 2 it used 7, 7 and 10 stations of 10 vehicles, 12 of 12. With 10 most runs leave
# spares parked to fly again; 12 draw the landings out, so a retirement comes before the end.
VEHICLES_AFTER = 10
VEHICLES_DURING = 12


RESERVE = 2  # law.stations.reserve_spares: spares held back for the repair when the cover allows


def with_reserve(folder: Path, spares: int) -> Path:
    """``small`` with ``spares`` held back by the plan (a scenario file in ``folder``)."""
    raw, _ = read_scenario_file("small")
    law = dict(raw.get("law") or {})
    law["stations"] = dict(law.get("stations") or {}) | {"reserve_spares": spares}
    path = folder / "small-reserve.yaml"
    path.write_text(yaml.safe_dump(raw | {"law": law}, sort_keys=False))
    return path


# fault option, what sim_vehicle prints when it strikes, the GCS's reason
FAULTS = {
    "uwb_silent": ("--uwb-silence", r"UWB module of sysid (\d+) off"),
    "battery_critical": ("--battery-fault", r"battery of sysid (\d+) failed"),
    "moved": ("--kick-station", r"sysid (\d+) kicked"),
}


@pytest.mark.parametrize("reason", FAULTS)
def test_failed_station_is_retired_and_the_cover_repaired(tmp_path: Path, reason: str) -> None:
    """Silenced, its battery failed or kicked, once deployed (SIGUSR1): retired, the law loop starts
    again, the parked spares fly again (when the plan left any: then the cover must be whole
    in ground truth too) and it is deployed again."""
    option, struck = FAULTS[reason]
    scenario = with_reserve(tmp_path, RESERVE)
    sim = Sim(
        tmp_path / "sim", "--scenario", scenario, "--seed", 2, option, "station@usr1",
        count=VEHICLES_AFTER,
    )  # fmt: skip
    gcs = Gcs(sim.fleet_path, tmp_path / "run", "--time-limit", "240")
    try:
        first = gcs.wait_event(lambda e: e["event"] == "deployed", 300, "the first deployment")
        parked = {e["sysid"] for e in gcs.events() if e["event"] == "spare_parked"}
        sim.proc.send_signal(signal.SIGUSR1)
        silenced = wait_for(lambda: re.search(struck, sim.output()), 60, "the fault")
        victim = int(silenced.group(1))
        retired = gcs.wait_event(
            lambda e: e["event"] == "station_retired" and e["source"] == "gcs", 120, "the retire"
        )
        again = gcs.wait_event(
            lambda e: (
                (e["event"] == "deployed" and e["t"] > retired["t"])
                or e["event"] in ("objective_failed", "run_end")
            ),
            240,
            "the repair, or the end of the run",
        )
        gcs.proc.send_signal(signal.SIGINT)
        code = gcs.wait(180)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert retired["sysid"] == victim and retired["reason"] == reason, retired
    if again["event"] != "deployed":
        # The plan took every vehicle (even the reserve): no spare to fly, the repair cannot
        # be made, and the GCS says so and lands everything. With a spare this is a failure.
        assert not parked, gcs.story()
        assert code == 1 and again["event"] == "objective_failed", gcs.story()
        assert_all_landed(stats, sim.output())
        print(f"retire ({reason}): victim {victim}, no spare parked: {again['reason']}")
        return
    assert code == 0, gcs.story()  # stopped after deployment
    if reason == "uwb_silent":
        assert 5.0 <= retired["silent_s"] < 8.0, retired  # station_silent_s 5, 0.1 s watch
    elif reason == "battery_critical":
        assert retired["battery_percent"] == 4, retired  # the failed pack's 4 %
    else:  # kicked 1.5 m: most of its ranges are off by more than 0.5 m
        assert retired["links_bad"] >= 2 and retired["median_residual_m"] > 0.5, retired
    events = gcs.events()
    assert any(
        e["source"] == "engine" and e["event"] == "station_retired" and e["sysid"] == victim
        for e in events
    ), gcs.story()
    assert any(e["event"] == "deployment_resumed" for e in events), gcs.story()
    assert any(e["event"] == "cover_complete" and e["t"] > retired["t"] for e in events), (
        gcs.story()
    )
    relaunched = [e["sysid"] for e in events if e["event"] == "relaunch"]
    # Every parked spare (and any station the repair left unlocalisable), never the victim.
    assert parked <= set(relaunched) and victim not in relaunched, gcs.story()
    back = {
        e["sysid"]
        for e in events
        if e["event"] == "under_velocity_control" and e["t"] > retired["t"]
    }
    assert set(relaunched) <= back, gcs.story()  # each flew again under velocity control
    summary = gcs.summary()
    assert summary["stations_retired"] == [victim], summary["stations_retired"]
    assert summary["relaunched"] == len(relaunched)
    if parked:  # with no spare the belief's cover may still miss a cell of the truth's
        assert summary["los3_fraction"] == 1.0 and summary["localizable"], gcs.story()
        assert summary["completion_time_s"] is not None, gcs.story()
    assert summary["collisions"] == 0, gcs.story()
    stations = {row["sysid"] for row in summary["network"]["stations"]}
    assert victim not in stations  # no longer a station of the cover
    print(
        f"retire ({reason}): victim {victim}, first deployed at "
        f"t = {first['t']} s, retired at {retired['t']} s, deployed again at {again['t']} s; "
        f"spares parked {sorted(parked)}, relaunched {relaunched}; "
        f"{summary['base_stations']} stations; los3 {summary['los3_fraction']}"
    )
    assert_all_landed(stats, sim.output())


def test_station_silent_mid_deployment_delays_the_end_until_repaired(tmp_path: Path) -> None:
    """``--exit-when-deployed``: the first flown station falls silent 0.5 s after it landed
    and is retired 2 s later (``uwb.station_silent_s`` 2), while the others still land and the
    spares fly home; the run ends only once the repair is in (exit 0)."""
    sim = Sim(tmp_path / "sim", "--seed", 2, "--uwb-silence", "station@0.5", count=VEHICLES_DURING)
    uwb = dict(sim.fleet["uwb"]) | {"station_silent_s": 2.0}
    fleet = sim.write_fleet(tmp_path / "fleet.yaml", uwb=uwb)
    gcs = Gcs(fleet, tmp_path / "run", "--exit-when-deployed", "--time-limit", "240")
    try:
        code = gcs.wait(300)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    out = gcs.output()
    assert "Traceback" not in out, out
    assert code == 0, gcs.story()
    victim = int(re.search(r"UWB module of sysid (\d+) off", sim.output()).group(1))
    events = gcs.events()
    (retired,) = [e for e in events if e["event"] == "station_retired" and e["source"] == "gcs"]
    assert retired["sysid"] == victim, retired
    (deployed,) = [e for e in events if e["event"] == "deployed"]
    assert deployed["t"] > retired["t"], gcs.story()  # not deployed before the repair
    summary = gcs.summary()
    assert summary["stations_retired"] == [victim]
    assert summary["los3_fraction"] == 1.0 and summary["localizable"], gcs.story()
    assert summary["collisions"] == 0, gcs.story()
    print(
        f"retire mid-deployment: victim {victim} retired at t = {retired['t']} s, deployed at "
        f"{deployed['t']} s, relaunched {summary['relaunched']}, cover at "
        f"{summary['gcs_cover_time_s']} s"
    )
    assert_all_landed(stats, sim.output())
