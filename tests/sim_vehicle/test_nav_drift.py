"""The on-board navigation drift (sim_vehicle.nav_drift): growth, frames, landing, schema."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim_vehicle.autopilots import FLAVORS
from sim_vehicle.fleet import Fleet
from sim_vehicle.nav_drift import DriftParams, NavDrift, rotate, rotate_scan
from sim_vehicle.protocol import mavlink
from sim_vehicle.world import ScenarioError, load_world, read_scenario_file
from tests.sim_vehicle.test_engine import NAN, Bench

M = mavlink


def _fly_straight(nav: NavDrift, distance_m: float, step_m: float = 0.1, dt: float = 0.04):
    """Every vehicle flies ``distance_m`` in a straight line of its own random bearing."""
    n = len(nav.error)
    bearing = np.random.default_rng(5).uniform(0, 2 * math.pi, n)
    d = step_m * np.stack([np.sin(bearing), np.cos(bearing)], axis=1)
    xy = np.zeros((n, 2))
    airborne = np.ones(n, dtype=bool)
    for _ in range(round(distance_m / step_m)):
        nav.step(xy, xy + d, airborne, dt)
        xy = xy + d


def test_position_error_grows_as_the_fraction_of_distance_flown() -> None:
    """Without heading drift E‖e‖² = f²D² + 2 q_d² D exactly (scale error along the track plus
    the per-√m walk on both axes): checked on 4000 vehicles over 50 m, within 6 %."""
    f, q = 0.01, 0.02
    nav = NavDrift(4000, DriftParams(f, q, 0.0, 0.0), np.random.default_rng(1))
    _fly_straight(nav, 50.0)
    rms = math.sqrt(float((nav.error**2).sum(axis=1).mean()))
    expected = math.sqrt(f**2 * 50.0**2 + 2 * q**2 * 50.0)
    assert rms == pytest.approx(expected, rel=0.06)
    assert nav.distance == pytest.approx(50.0)
    # With the defaults (heading drift too) the error is of the order of 1 % of the distance
    # flown, as VIO benchmarks report (0.5–2 %).
    nav = NavDrift(2000, DriftParams(), np.random.default_rng(2))
    _fly_straight(nav, 50.0)
    fraction = float(np.linalg.norm(nav.error, axis=1).mean()) / 50.0
    assert 0.005 < fraction < 0.02


def test_heading_error_is_a_random_walk_in_time_aloft() -> None:
    nav = NavDrift(4000, DriftParams(0.0, 0.0, 0.5, 0.0), np.random.default_rng(3))
    still = np.zeros((4000, 2))
    for _ in range(1500):  # 60 s at 25 Hz, hovering
        nav.step(still, still, np.ones(4000, dtype=bool), 0.04)
    sigma = math.radians(0.5) * math.sqrt(60.0 / 60.0)  # 0.5 °/√min over one minute
    assert float(nav.heading.std()) == pytest.approx(sigma, rel=0.06)
    assert not nav.error.any()  # hovering: no distance flown, no position error


def test_frames_rotate_as_documented() -> None:
    """R(ψ) adds ψ to a bearing (clockwise from north); to_truth undoes to_estimate."""
    north = np.array([[0.0, 1.0]])
    east_of_north = rotate(north, np.array([math.pi / 2]))
    assert east_of_north == pytest.approx(np.array([[1.0, 0.0]]))
    nav = NavDrift(1, DriftParams(), np.random.default_rng(4))
    nav.heading[:] = 0.2
    nav.scale[:] = 0.03
    v = np.array([[0.3, -1.2]])
    assert nav.to_truth(nav.to_estimate(v)) == pytest.approx(v)
    # A scan: report sector k is true bearing k·inc − ψ̃; one sector of error shifts by one.
    ranges = np.arange(72, dtype=float)[None, :] + 1.0
    shifted = rotate_scan(ranges, np.array([math.radians(5.0)]), math.radians(5.0))
    assert shifted[0, 1:] == pytest.approx(ranges[0, :-1])
    half = rotate_scan(ranges, np.array([math.radians(-2.5)]), math.radians(5.0))
    assert half[0, 3] == pytest.approx(4.5)


def _takeoff_and_steer(b: Bench, vn: float, ve: float, seconds: float) -> None:
    b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    b.command(1, M.MAV_CMD_NAV_TAKEOFF)
    b.run(4)
    sp = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x9C7, 0, 0, 0, vn, ve, 0.0, NAN, NAN, NAN, 0, 0
    )
    b.send(sp)
    assert b.command(1, M.MAV_CMD_DO_SET_MODE, 1, 6) == [0]
    for _ in range(round(seconds / 0.1)):
        b.send(sp)
        b.run(0.1)


def test_velocity_setpoints_are_flown_in_the_drifted_frame(tmp_path: Path) -> None:
    b = Bench(count=1, scenario=str(_scenario_with(tmp_path, {})))
    b.fleet.nav.heading[0] = -0.1  # it believes its nose 5.7° left of truth: flies east of north
    b.fleet.nav.scale[0] = 0.02
    _takeoff_and_steer(b, 1.0, 0.0, 4.0)  # "north" at 1 m/s, in its own frame
    expected = b.fleet.nav.to_truth(np.array([[0.0, 1.0]]))[0]
    assert b.fleet.vel[0, :2] == pytest.approx(expected, abs=0.01)
    (*_, lpn) = b.take("LOCAL_POSITION_NED")
    assert (lpn.vx, lpn.vy) == pytest.approx((1.0, 0.0), abs=0.01)  # it reports what it flies
    (*_, att) = b.take("ATTITUDE")
    # Its yaw loop holds the estimate on target (0): the true nose is ψ̃ off it.
    assert att.yaw == pytest.approx(0.0, abs=1e-3)
    assert b.fleet.yaw[0] == pytest.approx(-b.fleet.nav.heading[0], abs=1e-3)
    assert b.fleet.yaw[0] == pytest.approx(0.1, abs=0.02)


def test_a_landed_vehicle_stops_drifting_and_reports_its_estimate(tmp_path: Path) -> None:
    b = Bench(count=1, scenario=str(_scenario_with(tmp_path, {})))
    _takeoff_and_steer(b, 0.8, 0.6, 12.0)
    nav = b.fleet.nav
    assert nav.distance[0] > 8.0 and np.linalg.norm(nav.error[0]) > 0
    b.command(1, M.MAV_CMD_NAV_LAND)
    b.run(8)
    assert b.fleet.on_ground(0)
    error, heading = nav.error[0].copy(), float(nav.heading[0])
    b.run(20)
    assert np.array_equal(nav.error[0], error) and float(nav.heading[0]) == heading
    (*_, lpn) = b.take("LOCAL_POSITION_NED")
    x0, y0 = b.fleet.origin[0]
    x, y, _ = b.fleet.pos[0]
    assert (lpn.y + x0 - x, lpn.x + y0 - y) == pytest.approx(tuple(error), abs=1e-4)
    assert b.fleet.summary()[0]["nav_error_m"] == pytest.approx(error.tolist(), abs=1e-3)


def test_drift_is_off_by_default_and_ideal_turns_it_off(tmp_path: Path) -> None:
    assert load_world("small").spec.vehicle.nav_drift is None  # docs/navigation.md: not yet
    assert not Fleet(load_world("small"), FLAVORS["px4"], 2).nav.active
    world = load_world(_scenario_with(tmp_path, {}))
    assert Fleet(world, FLAVORS["px4"], 2).nav.active
    assert not Fleet(world, FLAVORS["px4"], 2, ideal=True).nav.active


def _scenario_with(tmp_path: Path, nav_drift: object) -> Path:
    raw, _ = read_scenario_file("small")
    raw["vehicle"] = {"nav_drift": nav_drift}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_scenario_nav_drift_block_is_validated(tmp_path: Path) -> None:
    assert load_world(_scenario_with(tmp_path, "none")).spec.vehicle.nav_drift is None
    custom = load_world(_scenario_with(tmp_path, {"distance_fraction": 0.02}))
    assert custom.spec.vehicle.nav_drift.params() == DriftParams(0.02, 0.02, 0.5, 0.0)
    for value in ("bogus", 0.01, True):
        with pytest.raises(ScenarioError, match=r"vehicle\.nav_drift': Value error, .*'none'"):
            load_world(_scenario_with(tmp_path, value))
    with pytest.raises(
        ScenarioError, match=r"nav_drift\.distance_fraction'.*greater than or equal"
    ):
        load_world(_scenario_with(tmp_path, {"distance_fraction": -0.01}))
    with pytest.raises(ScenarioError, match=r"nav_drift\.heading_deg_per_sqrt_min'.*less than"):
        load_world(_scenario_with(tmp_path, {"heading_deg_per_sqrt_min": 90}))
    with pytest.raises(ScenarioError, match=r"nav_drift\.scale'.*Extra inputs"):
        load_world(_scenario_with(tmp_path, {"scale": 0.01}))


def test_true_airframe_contacts_are_counted_once_per_episode() -> None:
    """With drift the GCS's separation figures are on estimates: the simulator counts true
    contacts of airborne airframes itself (sim_stats uav_contacts)."""
    b = Bench(count=2)
    for sysid in (1, 2):
        b.command(sysid, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        b.command(sysid, M.MAV_CMD_NAV_TAKEOFF)
    b.run(4)
    assert b.fleet.uav_contacts.tolist() == [0, 0]
    b.fleet.pos[1, :2] = b.fleet.pos[0, :2] + (0.3, 0.0)  # closer than two radii (0.5 m)
    b.run(1)
    assert b.fleet.uav_contacts.tolist() == [1, 1]
    assert b.fleet.min_uav_separation_m < 0.5
    assert [v["uav_contacts"] for v in b.fleet.summary()] == [1, 1]
