"""Hazard zones declared during a deployment (issue 14): DeploymentEngine.declare_hazard, the
simulator's incursion count, the cover on the floor outside the hazards."""

from __future__ import annotations

import json
import re
import subprocess

import numpy as np
import pytest
import shapely

from gcs.deployment import DeploymentEngine
from gcs.hazard import HazardZones, parse_rectangle, rectangle
from gcs.landing import ANY_STATUS
from gcs.scenario import mission_of
from gcs.simulate import simulate
from sim_vehicle.world import HazardSpec, ScenarioError, World, load_world
from tests.util import module_command, subprocess_env

HAZARD_KEYS = {
    "hazards",
    "hazard_declared_at_s",
    "hazard_floor_fraction",
    "hazard_incursions",
    "hazard_vehicles_caught",
    "hazard_evacuated_after_s",
    "hazard_stations_lost",
    "hazard_cover_after_s",
    "hazard_min_clearance_m",
    "los3_fraction_whole_floor",
    "hazard_not_covered_reason",
}
# A 34 m × 13 m band across the middle of the paper floor, between block-8 and block-5, its
# east edge on block-9's west face: 442 m², 9.9 % of the free floor.
PAPER_HAZARD = (13.0, 25.0, 47.0, 38.0)


def _with_hazard(name: str, rect: tuple[float, float, float, float], at_s: float) -> World:
    world = load_world(name)
    hazards = [HazardSpec(at_s=at_s, rect=rect)]
    return World(world.spec.model_copy(update={"hazards": hazards}), world.label)


def _assert_nothing_in(
    engine: DeploymentEngine, rect: tuple[float, float, float, float], at_s: float
) -> None:
    """No station is left in the hazard, and every site planned since it was declared was
    planned clear of it by the path clearance (and landed within the landing tolerance)."""
    box = shapely.box(*rect)
    tolerance = engine.params.stations.landing_tolerance_m
    for site in engine.planner.sites:
        gap = box.distance(shapely.Point(site.position))
        assert gap > 0.0, site
        if site.planned_at >= at_s:
            assert gap >= engine.clearance - tolerance, site


def test_hazard_zones_geometry():
    zones = HazardZones()
    assert not zones and not zones.contains(np.array([[1.0, 1.0]])).any()
    zones.add(rectangle(0, 0, 2, 2), 5.0)
    points = np.array([[1.0, 1.5], [3.0, 1.0], [1.0, 0.5]])
    assert zones.contains(points).tolist() == [True, False, True]
    foot, inside = zones.nearest(points)
    np.testing.assert_allclose(foot, [[1.0, 2.0], [2.0, 1.0], [1.0, 0.0]])
    assert inside.tolist() == [True, False, True]
    np.testing.assert_allclose(zones.exits(points[:1], 0.45), [[1.0, 2.65]])
    assert zones.within(points, 1.01).all()
    assert parse_rectangle("1,2,3,4@40") == ([(1, 2), (3, 2), (3, 4), (1, 4)], 40.0)
    for bad in ("1,2,3@40", "3,2,1,4@40", "1,2,3,4", "1,2,3,4@-1"):
        with pytest.raises(ValueError):
            parse_rectangle(bad)


def test_declare_hazard_masks_cells_sites_and_paths_and_retires_stations_in_it():
    world = load_world("small")
    mission = mission_of(world)
    start = world.start_positions(8, np.random.default_rng(1))
    engine = DeploymentEngine(mission, start)
    n = len(start)
    engine.observe_scans(np.arange(n), start, world.scan(start))
    zero = np.zeros_like(start)
    engine.step(0.1, start, zero, 0.1)  # the first three land where they are
    doomed = engine.first_three[0]
    x, y = start[doomed]
    rect = (x - 1.0, y - 1.0, x + 1.0, y + 1.0)
    lost = engine.declare_hazard(rectangle(*rect), 0.2)
    assert lost == [doomed]
    retired = [e for e in engine.events if e.kind == "station_retired"]
    assert [(e.uav, e.detail["reason"]) for e in retired] == [(doomed, "hazard")]
    assert any(e.kind == "hazard_declared" for e in engine.events)
    engine.step(0.3, start, zero, 0.1)  # the refresh: a graph without the hazard
    centres = engine.belief.centres()
    inside = shapely.intersects_xy(shapely.box(*rect), centres[..., 0], centres[..., 1])
    assert inside.any()
    # Its cells need no cover and draw no explorer, …
    np.testing.assert_array_equal(engine.planner.excluded, inside)
    demand = engine.planner.demand(engine.planner.count(ANY_STATUS))
    assert not demand[inside].any() and demand[~inside].any()
    assert (engine.belief.coverage[inside] >= mission.law.coverage.C0).all()
    # … and no path or site comes within the path clearance of it.
    near = shapely.distance(shapely.box(*rect), shapely.points(centres)) < engine.clearance
    assert not (engine._traversable & near).any()
    assert not (engine._landable & near).any() and not (engine._cramped & near).any()
    assert (engine._traversable & ~near).any()


def test_hazard_during_exploration_evacuates_and_keeps_vehicles_out():
    # On small seed 1 a UAV is inside this 40 m² corner (10 % of the floor) at t = 10 s.
    rect = (12.0, 2.0, 17.0, 10.0)
    result = simulate(_with_hazard("small", rect, 10.0), seed=1)
    s = result.summary
    assert s.keys() >= HAZARD_KEYS
    assert 0.09 < s["hazard_floor_fraction"] < 0.11
    assert s["hazard_vehicles_caught"] >= 1
    assert s["hazard_incursions"] == 0
    assert s["hazard_evacuated_after_s"] is not None and s["hazard_evacuated_after_s"] < 10.0
    assert s["los3_fraction"] == 1.0 and s["localizable"] is True
    assert s["completion_time_s"] is not None
    assert s["collisions"] == 0 and s["boundary_exits"] == 0
    _assert_nothing_in(result.engine, rect, 10.0)
    # Vehicles outside at declaration kept the braking filter's clearance from it (less what
    # their velocity tracking overshoots, as at walls: min_obstacle_clearance_m).
    assert s["hazard_min_clearance_m"] > 0.3


def test_hazard_over_stations_retires_them_and_the_repair_covers_the_rest():
    # Declared once deployed (29.3 s): it takes two of the stations of small seed 1, 12 UAVs.
    rect = (15.5, 8.0, 20.0, 17.0)
    result = simulate(_with_hazard("small", rect, 35.0), seed=1, uavs=12)
    s, engine = result.summary, result.engine
    assert s["hazard_stations_lost"] == 2
    retired = [e for e in engine.events if e.kind == "station_retired"]
    assert len(retired) == 2 and {e.detail["reason"] for e in retired} == {"hazard"}
    assert {e.uav for e in retired}.isdisjoint(st.uav for st in engine.stations)
    assert any(e.kind == "repair_plan" for e in engine.events)
    assert s["hazard_incursions"] == 0 and s["hazard_not_covered_reason"] is None
    assert s["los3_fraction"] == 1.0 and s["localizable"] is True
    assert 0.0 < s["hazard_cover_after_s"] < 60.0
    assert not shapely.box(*rect).intersects(shapely.multipoints(result.base_stations))
    _assert_nothing_in(engine, rect, 35.0)


def test_hazard_over_planned_sites_gives_them_up_and_plans_again():
    # Small seed 1, 12 UAVs: at 18 s three UAVs wait at their sites in this corner, to land at
    # 24.7 s. The sites are given up, the UAVs leave, the cover is planned again outside.
    rect = (15.5, 8.0, 20.0, 17.0)
    result = simulate(_with_hazard("small", rect, 18.0), seed=1, uavs=12)
    s, engine = result.summary, result.engine
    given_up = [e for e in engine.events if e.kind == "site_in_hazard"]
    assert len(given_up) == 3 and s["hazard_vehicles_caught"] == 3
    assert sum(e.kind == "plan_complete" for e in engine.events) == 2
    assert s["hazard_incursions"] == 0 and s["hazard_stations_lost"] == 0
    assert s["los3_fraction"] == 1.0 and s["localizable"] is True
    assert s["completion_time_s"] is not None
    _assert_nothing_in(engine, rect, 18.0)


def test_paper_hazard_of_a_tenth_of_the_floor_at_40_s():
    """Issue 14's acceptance: no vehicle enters it after it is declared, cover 1.0 on the rest."""
    result = simulate(_with_hazard("paper", PAPER_HAZARD, 40.0), seed=1)
    s = result.summary
    assert 0.095 < s["hazard_floor_fraction"] < 0.105
    assert s["hazard_declared_at_s"] == 40.0
    assert s["hazard_incursions"] == 0
    assert s["los3_fraction"] == 1.0 and s["localizable"] is True
    assert s["completion_time_s"] is not None and s["collisions"] == 0
    _assert_nothing_in(result.engine, PAPER_HAZARD, 40.0)


def test_no_hazard_no_hazard_keys():
    summary = simulate(load_world("small"), seed=2).summary
    assert not HAZARD_KEYS & summary.keys()


def test_scenario_file_hazards_are_validated(tmp_path):
    base = (
        "name: h\narea: [[0, 0], [20, 0], [20, 20], [0, 20]]\n"
        "start_box: {min: [0, 7.5], max: [5, 12.5]}\nuavs: 8\n"
    )
    good = tmp_path / "good.yaml"
    good.write_text(base + "hazards:\n  - {at_s: 10, polygon: [[12, 2], [17, 2], [17, 10]]}\n")
    (hazard,) = load_world(good).spec.hazards
    assert hazard.at_s == 10 and len(hazard.vertices()) == 3
    bad = tmp_path / "bad.yaml"
    bad.write_text(base + "hazards:\n  - {at_s: 10, rect: [17, 2, 12, 10]}\n")
    with pytest.raises(ScenarioError, match="x_max > x_min"):
        load_world(bad)


def test_simulate_command_declares_a_hazard(tmp_path):
    out = tmp_path / "summary.json"
    command = module_command(
        "gcs", "simulate", "--scenario", "small", "--seed", "1",
        "--hazard", "12,2,17,10@10", "--json", str(out),
    )  # fmt: skip
    subprocess.run(command, check=True, env=subprocess_env(), capture_output=True, timeout=120)
    summary = json.loads(out.read_text())
    assert summary["hazard_declared_at_s"] == 10.0 and summary["hazard_incursions"] == 0
    assert summary["los3_fraction"] == 1.0


def test_setpoint_safety_brakes_for_a_declared_hazard_and_lets_a_vehicle_inside_out():
    from gcs import law
    from gcs.safety import SetpointSafety
    from gcs.scenario import load_scenario

    _, mission = load_scenario("small")
    hold = 0.25
    b = mission.law.braking
    safety = SetpointSafety(mission, 2, hold)
    # UAV 0 heads east 2 m short of the hazard; UAV 1, inside it, heads east out of it.
    positions = np.array([[10.0, 5.0], [15.0, 5.0]])
    desired = np.array([[2.5, 0.0], [2.5, 0.0]])
    steered = np.ones(2, dtype=bool)
    free = safety.filter(np.arange(2), positions, desired, steered, desired)
    np.testing.assert_allclose(free, desired)  # no hazard yet: nothing in the way
    safety.declare_hazard(rectangle(12.0, 2.0, 16.0, 8.0), 10.0)
    v = safety.filter(np.arange(2), positions, desired, steered, desired)
    cap = float(
        law.held_braking_curve(2.0 - b.obstacle_clearance_m, b.accel_m_s2, b.gain_per_s, hold)
    )
    assert v[0, 0] == pytest.approx(cap, abs=1e-6) and cap < 2.5
    np.testing.assert_allclose(v[1], desired[1])


def test_engine_worker_declares_the_operators_hazard_at_the_tick():
    from gcs.engine_process import EngineWorker, TickInput

    world = load_world("small")
    start = world.start_positions(8, np.random.default_rng(1))
    worker = EngineWorker(DeploymentEngine(mission_of(world), start))
    empty = np.zeros(0, dtype=np.intp)
    zero = np.zeros_like(start)

    def tick(t: float, hazards: list[np.ndarray]) -> None:
        ranges = np.zeros((0, world.spec.sensor.sectors))
        inp = TickInput(t, 0.1, start, zero, empty, np.zeros((0, 2)), ranges, [], [], [])
        inp.hazards = hazards
        worker.tick(inp)

    tick(0.1, [])
    assert not worker.engine.hazards
    tick(0.2, [np.array(rectangle(12.0, 2.0, 17.0, 10.0))])
    assert worker.engine.hazards.declared_at_s == [0.2]
    assert worker.engine.planner.excluded.any()


def test_control_channel_passes_a_hazard_polygon_and_refuses_a_bad_one(tmp_path):
    import asyncio

    from gcs.operator import ControlChannel, send_command

    seen: list[dict] = []

    async def handler(request: dict) -> dict:
        seen.append(request)
        return {"ok": True}

    async def main() -> tuple[dict, dict]:
        channel = ControlChannel(tmp_path, handler, lambda **_: None)
        await channel.start()
        try:
            square = [[12, 2], [17, 2], [17, 10], [12, 10]]
            good = await asyncio.to_thread(send_command, tmp_path, "hazard", polygon=square)
            bad = await asyncio.to_thread(send_command, tmp_path, "hazard", polygon=[[1, 2]])
            return good, bad
        finally:
            await channel.close()

    good, bad = asyncio.run(main())
    assert good == {"command": "hazard", "ok": True}
    assert seen[0]["polygon"] == [[12, 2], [17, 2], [17, 10], [12, 10]]
    assert bad["ok"] is False and "at least 3 vertices" in bad["reason"] and len(seen) == 1


def test_supervisor_declares_the_operators_hazard_to_the_filter_and_the_next_tick():
    import asyncio
    from types import SimpleNamespace

    from gcs.mission import Supervisor
    from gcs.safety import SetpointSafety
    from gcs.scenario import load_scenario

    _, mission = load_scenario("small")
    said: list[str] = []
    supervisor = SimpleNamespace(
        mission=mission,
        deploy_start=0.0,
        safety=SetpointSafety(mission, 2, 0.25),
        _engine_time=lambda: 12.5,
        _pending_hazards=[],
        hazards_declared=[],
        say=said.append,
    )
    square = [[12, 2], [17, 2], [17, 10], [12, 10]]
    reply = asyncio.run(
        Supervisor._on_operator(supervisor, {"command": "hazard", "polygon": square})
    )
    assert reply == {"ok": True, "engine_t": 12.5} and said
    assert supervisor.safety.hazards.declared_at_s == [12.5]
    np.testing.assert_array_equal(supervisor._pending_hazards[0], square)
    flat = [[0, 0], [1, 1], [2, 2]]  # no area: refused, nothing declared
    reply = asyncio.run(Supervisor._on_operator(supervisor, {"command": "hazard", "polygon": flat}))
    assert reply["ok"] is False and len(supervisor._pending_hazards) == 1
    for bad, why in (
        ([[2, 2], [6, 6], [6, 2], [2, 6]], "must not cross itself"),  # a bow tie
        ([[30, 30], [35, 30], [35, 35]], "outside the floor"),
    ):
        reply = asyncio.run(
            Supervisor._on_operator(supervisor, {"command": "hazard", "polygon": bad})
        )
        assert reply["ok"] is False and why in reply["reason"], reply
    assert len(supervisor._pending_hazards) == 1 and len(supervisor.safety.hazards.polygons) == 1


def test_check_polygon_says_what_is_wrong():
    from gcs.hazard import check_polygon

    floor = [[0, 0], [20, 0], [20, 20], [0, 20]]
    assert check_polygon([[18, 18], [25, 18], [25, 25]], floor).shape == (3, 2)  # partly on it
    for bad, why in (
        ([[1, 1], [5, 1]], "at least 3 vertices"),
        ([[1, 1], [np.nan, 1], [5, 5]], "finite"),
        ([[1, 1], [np.inf, 1], [5, 5]], "finite"),
        ([[1, 1], [2, 2], [3, 3]], "positive area"),
        ([[2, 2], [6, 6], [6, 2], [2, 6]], "must not cross itself"),
        ([[30, 30], [35, 30], [35, 35]], "wholly outside the floor"),
        ([[1, 1, 1], [2, 2, 2], [3, 1, 1]], "[[x, y], ...]"),
        ("here", "[[x, y], ...]"),
    ):
        with pytest.raises(ValueError, match=re.escape(why)):
            check_polygon(bad, floor)
