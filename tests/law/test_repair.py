"""Station loss and repair, and vehicles lost during a deployment (gcs.repair, Faults)."""

from __future__ import annotations

import json
import subprocess

import numpy as np

from gcs import metrics, repair
from gcs.landing import SiteStatus
from gcs.simulate import Faults, simulate
from sim_vehicle.world import load_world
from tests.util import module_command, subprocess_env

FAULT_KEYS = {
    "cover_restored",
    "time_to_restore_s",
    "stations_retired",
    "stations_unlocated",
    "stations_unlocalisable",
    "vehicles_lost",
    "repair_stations",
    "not_restored_reason",
}


def test_located_order_drops_what_sees_too_few_located_stations():
    # 0, 1, 2 are the base; 3 sees all three; 4 sees 1, 2, 3 but only once 3 is located;
    # 5 and 6 see each other and only 4 besides: no order locates them.
    sees = np.zeros((7, 7), dtype=bool)
    for station, seen_from in {3: (0, 1, 2), 4: (1, 2, 3), 5: (4, 6), 6: (4, 5)}.items():
        sees[station, list(seen_from)] = True
    order, lost = repair.located_order(sees)
    assert order == [0, 1, 2, 3, 4]
    assert lost == [5, 6]
    # Order is not landing order: a station may be located from one that landed after it.
    sees[3, 2], sees[3, 4] = False, True
    sees[4, 0] = True
    order, lost = repair.located_order(sees)
    assert order == [0, 1, 2, 4, 3] and lost == [5, 6]


def test_shortfall_reason_says_what_is_missing():
    assert repair.shortfall_reason(0, 3, 0) is None
    assert repair.shortfall_reason(4, 1, 0) == "needs 4 more stations, 1 vehicle left"
    assert "no localisable site" in repair.shortfall_reason(0, 5, 12)


def test_retired_stations_are_repaired_with_a_localisable_order():
    world = load_world("small")
    result = simulate(world, seed=1, uavs=12, faults=Faults(retire_stations=2))
    summary, engine = result.summary, result.engine
    assert summary.keys() >= FAULT_KEYS
    assert summary["stations_retired"] == 2
    assert summary["cover_restored"] is True, summary["not_restored_reason"]
    assert summary["los3_fraction"] == 1.0 and summary["localizable"] is True
    assert summary["collisions"] == 0 and summary["boundary_exits"] == 0
    assert 0 < summary["time_to_restore_s"] <= 120.0
    assert summary["repair_stations"] >= 2
    retired = {e.uav for e in engine.events if e.kind == "station_retired"}
    assert len(retired) == 2 and retired.isdisjoint(s.uav for s in engine.stations)
    # Every repair site was localisable when planned, and the chain holds on the belief map …
    repaired = [s for s in engine.stations if s.index in engine.repair_sites]
    assert repaired and all(s.support_needed == 3 for s in repaired)
    _, unlocated = repair.reorder_located(engine.planner, engine.landing_order)
    assert unlocated == []
    assert all(s.status is SiteStatus.REGISTERED for s in engine.planner.sites)
    # … and in truth: each station after the first three ranges to ≥ 3 earlier ones in LOS.
    views = metrics.localisable_chain(world, result.base_stations, world.spec.uwb.los_range_m)
    assert min(views[3:]) >= 3


def test_a_surveyed_station_lost_is_repaired_with_the_spares_landed():
    """Paper seed 330 (the fault campaign's), five stations retired once deployed, one of them
    of the surveyed three: the chain is judged again from the first three survivors and 56
    stations wait unlocated. The spares sent home used to hover in the start box until the
    cover was met; the repair's site there, next to the lost station, was walled off by them
    and the repair stalled with 11 vehicles flying at the 240 s limit. In a repair they land,
    and each repair plan flies them again."""
    from gcs.deployment import Phase

    result = simulate(load_world("paper"), seed=330, faults=Faults(retire_stations=5))
    engine, summary = result.engine, result.summary
    retired = {e.uav for e in engine.events if e.kind == "station_retired"}
    assert retired & set(engine.first_three), "no surveyed station retired: not exercised"
    assert summary["cover_restored"] is True, summary["not_restored_reason"]
    assert summary["collisions"] == 0 and summary["time_to_restore_s"] < 120
    assert Phase.RETURN not in set(engine.phase) and summary["settled_time_s"] is not None


def test_a_vehicle_lost_en_route_has_its_site_reassigned():
    world = load_world("small")
    # A loss just after the first plan strikes a UAV flying to its site (the plan's time is
    # the fault-free run's: the loss draws from its own generator, so it is the same until then).
    plain = simulate(world, seed=3, uavs=9).engine.events
    planned = min(e.t for e in plain if e.kind == "site_assigned" and e.t > 1.0)
    faults = Faults(lose_fraction=1 / 9, lose_after_s=planned + 0.1, lose_within_s=planned + 1.4)
    result = simulate(world, seed=3, uavs=9, faults=faults)  # one spare
    summary, events = result.summary, result.engine.events
    assert summary["vehicles_lost"] == 1
    (lost,) = [e for e in events if e.kind == "uav_lost"]
    site = next(
        e.detail["position"]
        for e in reversed(events[: events.index(lost)])
        if e.kind == "site_assigned" and e.uav == lost.uav
    )
    later = [e for e in events[events.index(lost) :] if e.kind == "site_assigned"]
    assert later and all(e.uav != lost.uav for e in later)
    # Its site went back to the planner, which re-plans it there or on a neighbouring candidate.
    assert min(np.hypot(*np.subtract(e.detail["position"], site)) for e in later) < 1.5
    assert summary["cover_restored"] is True and summary["los3_fraction"] == 1.0
    assert summary["repair_stations"] >= 1 and summary["collisions"] == 0


def test_a_repair_without_spares_says_why():
    world = load_world("small")
    # 8 UAVs, 7 stations: one spare for two retired stations (and any they leave unlocated).
    summary = simulate(world, seed=1, faults=Faults(retire_stations=2)).summary
    assert summary["cover_restored"] is False
    assert summary["time_to_restore_s"] is None
    assert "more station" in summary["not_restored_reason"]
    assert "0 vehicles left" in summary["not_restored_reason"]
    assert summary["collisions"] == 0


def test_fault_free_summary_has_no_fault_keys():
    summary = simulate(load_world("small"), seed=1).summary
    assert FAULT_KEYS.isdisjoint(summary)


def test_simulate_command_injects_faults(tmp_path):
    path = tmp_path / "summary.json"
    proc = subprocess.run(
        module_command(
            "gcs", "simulate", "--scenario", "small", "--seed", "1", "--uavs", "12",
            "--retire-stations", "2", "--retire-at", "deployed", "--json", path,
        ),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(path.read_text())
    assert summary["stations_retired"] == 2 and summary["cover_restored"] is True


def test_engine_worker_retires_at_the_tick_and_answers_the_take_offs():
    """The live path: TickInput.retired goes to retire_stations with its reason, and the
    spares it re-launches come back in TickOutput.take_off."""
    from gcs.deployment import DeploymentEngine
    from gcs.engine_process import EngineWorker, TickInput
    from gcs.phases import Phase
    from gcs.scenario import mission_of

    world = load_world("small")
    start = world.start_positions(8, np.random.default_rng(1))
    worker = EngineWorker(DeploymentEngine(mission_of(world), start))
    engine = worker.engine
    empty = np.zeros(0, dtype=np.intp)
    ranges = np.zeros((0, world.spec.sensor.sectors))

    def tick(t: float, **extra):
        inp = TickInput(t, 0.1, start, np.zeros_like(start), empty, np.zeros((0, 2)), ranges,
                        extra.pop("landed", []), [], [], **extra)  # fmt: skip
        return worker.tick(inp)

    first = tick(0.1).land  # the first three land where they stand
    assert sorted(first) == sorted(engine.first_three)
    assert len(tick(0.2, landed=[(u, start[u], 0.2) for u in first]).stations) == 3
    spare = next(u for u in range(8) if u not in first)
    engine._enter(spare, Phase.PARKED)  # as if it had landed at home
    out = tick(0.3, retired=[(first[0], "uwb_silent")])
    (event,) = [e for e in out.events if e.kind == "station_retired"]
    assert event.uav == first[0] and event.detail["reason"] == "uwb_silent"
    assert out.phase[first[0]] is Phase.RETIRED
    assert out.take_off == [spare] and out.phase[spare] is Phase.EXPLORE
    assert first[0] not in [u for u, _ in out.stations]
