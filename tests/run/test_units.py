"""The live path's pure parts: tag positioning on real console frames, scan resampling, the
fleet file's paths, `gcs report` on an incomplete run directory."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
import yaml

from gcs.fleet import FleetFileError, load_fleet
from gcs.mission import resample_scan
from gcs.tags import TagPositioning
from sim_vehicle.uwb_console import ConsoleEngine, ScenarioNodes, scenario_base_stations
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import load_world
from tests.util import REPO_ROOT
from vehicle_bridge.telemetry import ObstacleDistances


@pytest.fixture(scope="module")
def console():
    world = load_world("small")
    bases = scenario_base_stations(world)
    nodes = ScenarioNodes(world, bases)
    engine = ConsoleEngine(
        world, nodes, UwbErrorModel(max_range_m=40), tag_rate_hz=20, base_rate_hz=5, seed=3
    )
    return world, bases, nodes, engine


def test_tags_tracked_from_console_frames(console) -> None:
    """The simulated LinkTrack console's frames (tag NodeFrame3, anchor NodeFrame2): the
    walking tag is tracked to about a decimetre; ranges between anchors are not tags."""
    _world, bases, nodes, engine = console
    positioning = TagPositioning([], tag_height_m=1.2, anchor_height_m=0.1, sigma_m=0.1)
    for k, xy in enumerate(bases):
        positioning.set_anchor(k + 1, xy)
    errors, fixes, seen = [], [], set()
    for step in range(1200):
        t = step * 0.05
        for frame in engine.frames(t):
            for est in positioning.on_frame(frame):
                seen.add(est.tag)
                truth = nodes.tags[200].position(t)
                if t > 5.0:
                    errors.append(math.dist(est.position, truth))
                    if est.fix is not None:
                        fixes.append(est.fix_hdop)
    assert seen == {200}  # anchors ranging each other are never taken for tags
    assert np.median(errors) < 0.2 and np.percentile(errors, 95) < 0.6, np.median(errors)
    assert fixes and all(h < 10 for h in fixes)


def test_a_tag_is_never_placed_off_the_floor() -> None:
    """Three start-box anchors, the tag walking across the floor: when its links all go NLOS,
    a tracker coasting on a few biased ranges slid onto the mirror image behind the anchors
    (every range fits it) and stayed there, 10-15 m off, until the end of the walk (this
    seed). Given the floor outline, a tracker off the floor is restarted at the fix."""
    world = load_world("small")
    bases = [(2.787, 11.966), (3.898, 7.929), (1.538, 7.912)]  # an e2e run's start box
    nodes = ScenarioNodes(world, bases)
    engine = ConsoleEngine(world, nodes, UwbErrorModel(), tag_rate_hz=20, seed=5)
    floor = shapely.Polygon(world.spec.area).buffer(1.0)
    positioning = TagPositioning([], floor=world.spec.area)
    for k, xy in enumerate(bases):
        positioning.set_anchor(k + 1, xy)
    errors = []
    for step in range(200, 1000):
        t = step * 0.05
        for frame in engine.frames(t):
            for est in positioning.on_frame(frame):
                assert floor.contains(shapely.Point(est.position)), (t, est)
                errors.append(math.dist(est.position, nodes.tags[200].position(t)))
    errors = np.array(errors)
    assert positioning.restarts >= 1
    assert np.median(errors) < 0.3 and (errors > 3.0).mean() < 0.08, (errors > 3.0).mean()


def test_unregistered_nodes_are_not_anchors(console) -> None:
    _world, bases, _nodes, engine = console
    positioning = TagPositioning([1, 2, 3, 4, 5, 6, 7, 8])  # vehicles, none registered yet
    for step in range(100):
        for frame in engine.frames(50.0 + step * 0.05):
            assert positioning.on_frame(frame) == []
    positioning.set_anchor(1, bases[0])
    positioning.set_anchor(2, bases[1])
    for step in range(100):
        for frame in engine.frames(60.0 + step * 0.05):
            assert positioning.on_frame(frame) == []  # two anchors: no fix, no track
    assert len(positioning.bank) > 0  # their ranges are smoothed meanwhile


def scan(distances, bearings_deg) -> ObstacleDistances:
    b = np.radians(np.asarray(bearings_deg, dtype=float))
    return ObstacleDistances(np.asarray(distances, float), b, b, 1, 0.1, 8.0, 0, 0.0)


def test_resample_scan() -> None:
    d = np.linspace(0.5, 7.5, 72)
    d[3], d[4] = np.inf, np.nan
    out = resample_scan(scan(d, np.arange(72) * 5), 72, 8.0)
    assert out[3] == 8.0 and np.isnan(out[4]) and out[10] == d[10]  # inf: nothing seen
    coarse = resample_scan(scan(d, np.arange(72) * 5), 36, 8.0)
    assert np.array_equal(coarse[5:], d[10::2][: 36 - 5])
    shifted = resample_scan(scan(np.arange(36.0), np.arange(36) * 10 + 90), 72, 8.0)
    # 90° is sector 18 of 72 (reading 0); 0° is the 27th reading (27 m, clipped to 8 m)
    assert shifted[18] == 0.0 and shifted[0] == 8.0


def test_fleet_paths_are_relative_to_the_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "key").write_bytes(bytes(32))
    scenario = (REPO_ROOT / "sim_vehicle/scenarios/small.yaml").read_text()
    (tmp_path / "sub" / "room.yaml").write_text(scenario)
    doc = {
        "scenario": "room.yaml",
        "vehicles": [{"url": "udpin:127.0.0.1:14550", "sysid": 1, "uwb_node": 1, "origin": [0, 1]}],
        "uwb": {"url": "/dev/ttyUSB0", "protocol": "dwm1001"},
        "signing": {"key_file": "key"},
        "log_dir": "logs",
    }
    path = tmp_path / "sub" / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc))
    fleet = load_fleet(path)
    assert Path(fleet.scenario) == (tmp_path / "sub" / "room.yaml").resolve()
    assert fleet.signing.key_file == tmp_path / "sub" / "key"
    assert fleet.log_dir == tmp_path / "sub" / "logs"
    doc["vehicles"][0]["origin"] = [0, float("inf")]
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(FleetFileError, match=r"field 'vehicles.0.origin': origin y must be"):
        load_fleet(path)


def test_report_needs_a_run_directory(tmp_path: Path) -> None:
    from gcs.report import RunDirError, write_run_figures

    with pytest.raises(RunDirError, match="not a gcs run directory"):
        write_run_figures(tmp_path, tmp_path)
    # A run that ended before the deployment: no trajectory, still a cover map.
    (tmp_path / "run.json").write_text(json.dumps({"scenario": "small"}))
    (tmp_path / "events.jsonl").write_text('{"source": "gcs", "event": "mission_error"}\n')
    paths = write_run_figures(tmp_path, tmp_path / "fig")
    assert [p.name for p in paths] == ["small_los_cover.png"]


def test_tag_out_of_reach_is_dropped_and_found_again() -> None:
    """Three corner stations, then none in reach, then eight: the tracker stops reporting once
    it only coasts, and when the stations come back it is (re)started from a fix and tracks
    within decimetres. A tracker knocked 6 m off (and confident) is restarted at the fix."""
    from sim_vehicle.uwb_console import BASE_HEIGHT_M, TAG_HEIGHT_M, NodeState, TagWalk
    from uwb_driver.frame import Role

    world = load_world("small")
    corner = [(1.0, 8.0), (4.0, 8.0), (2.5, 12.0)]
    spread = [*corner, (10.0, 2.0), (18.0, 3.0), (18.0, 18.0), (10.0, 18.0), (16.0, 10.0)]
    walk = TagWalk([(15, 5), (15, 15), (5, 5)], 1.0, True)

    def stations(t: float) -> list[tuple[float, float]]:
        return corner if t < 20 else [] if t < 35 else spread

    def nodes(t: float) -> dict[int, NodeState]:
        out = {
            k + 1: NodeState(Role.ANCHOR, (*xy, BASE_HEIGHT_M)) for k, xy in enumerate(stations(t))
        }
        out[200] = NodeState(Role.TAG, (*walk.position(t), TAG_HEIGHT_M))
        return out

    engine = ConsoleEngine(world, nodes, UwbErrorModel(max_range_m=40), tag_rate_hz=20, seed=5)
    positioning = TagPositioning(range(1, 9))
    last_report = {}
    late_errors = []
    for step in range(1200):
        t = step * 0.05
        if t >= 35:
            for k, xy in enumerate(spread):
                positioning.set_anchor(k + 1, xy)
        elif t < 20:
            for k, xy in enumerate(corner):
                positioning.set_anchor(k + 1, xy)
        for frame in engine.frames(t):
            for est in positioning.on_frame(frame):
                last_report[200] = t
                assert est.std_m <= 5.0
                if t > 40:
                    late_errors.append(math.dist(est.position, walk.position(t)))
        if 30 < t < 35:
            assert 200 not in positioning.estimates  # coasting without ranges: dropped
        if step == 1000:  # t = 50 s: a wrong, confident state
            kf = positioning.tags[200].tracker.kf
            kf.x[:2] += 6.0
            kf.P[:2, :2] = np.eye(2) * 0.01
    assert positioning.restarts >= 1
    assert np.median(late_errors) < 0.2 and np.percentile(late_errors, 90) < 0.5
    recovered = late_errors[-100:]  # the last 5 s
    assert max(recovered) < 0.5


def test_preflight_progress_says_who_waits_for_what() -> None:
    from gcs.preflight import progress_line as _preflight_progress

    line = _preflight_progress(
        {
            2: ["no LOCAL_POSITION_NED yet"],
            1: ["no LOCAL_POSITION_NED yet", "already armed"],
            3: ["no LOCAL_POSITION_NED yet"],
            5: ["no LOCAL_POSITION_NED yet"],
        },
        10.2,
        109.8,
    )
    assert line == (
        "gcs run: preflight 10 s, 4 vehicle(s) waiting (110 s left): "
        "no LOCAL_POSITION_NED yet (sysid 1–3, 5); already armed (sysid 1)"
    )


def test_coarse_proximity_scan_fills_each_wedge_with_its_minimum() -> None:
    from gcs.scans import engine_scan

    yaw = 12.0  # ArduPilot's body-frame sectors turned to NED: wedge k spans 45k + 12 ± 22.5°
    b = np.radians(45.0 * np.arange(8) + yaw)
    d = np.array([1.0, 2.0, np.inf, np.nan, 5.0, 6.0, 7.0, 8.5])
    widths = np.full(8, math.radians(45.0))
    coarse = ObstacleDistances(d, b, b, 12, 0.0, 20.0, 0, 0.0, "distance_sensor", widths)
    ranges, localized = engine_scan(coarse, 72, 8.0)
    assert not localized  # the hit is somewhere on a 45° arc: the map must not place it
    assert ranges.shape == (72,)
    # Engine sector j (5j ± 2.5°) takes the least wedge it overlaps; straddled edges the min.
    assert ranges[0] == 1.0 and ranges[6] == 1.0  # 0°, 30°: wedge 0 (-10.5° .. 34.5°)
    assert ranges[7] == 1.0  # 35° straddles wedges 0 and 1
    assert ranges[8] == 2.0 and ranges[15] == 2.0  # 40° .. 75°: wedge 1
    assert ranges[16] == 2.0  # 80° straddles 1 and 2 (nothing in range): the least
    assert ranges[17] == 8.0  # 85°: wedge 2 alone, nothing within range → max range
    assert np.isnan(ranges[25:35]).all()  # 125° .. 170°: wedge 3 unknown, and its edges
    assert ranges[35] == 5.0  # 175°: wedge 4
    assert ranges[69] == 8.0  # 345°: wedge 7 alone (8.5 m clipped to the range)
    assert ranges[70] == 1.0 and ranges[71] == 1.0  # 350° straddles wedges 7 and 0; 355°: 0
    fine = scan(np.linspace(0.5, 7.5, 72), np.arange(72) * 5)
    fine_ranges, fine_localized = engine_scan(fine, 72, 8.0)
    assert fine_localized and np.array_equal(fine_ranges, resample_scan(fine, 72, 8.0))
