"""Obstacle reports over real UDP, as each autopilot makes them: ArduPilot's proximity sectors
as DISTANCE_SENSOR (never OBSTACLE_DISTANCE), PX4's OBSTACLE_DISTANCE, and a companion lidar's
OBSTACLE_DISTANCE from its own component (``--companion-lidar``)."""

from __future__ import annotations

import itertools
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.fleet import obstacle_cm
from sim_vehicle.world import load_world, wedge_minima
from tests.util import free_port

M = mavlink
SPEEDUP = 4
KEY = bytes(range(100, 132))


def expected(sim, world):
    """Per vehicle (by sysid): the ray scan at its start point (it stays on the floor)."""
    origins = {v["sysid"]: np.array(v["origin"], float) for v in sim.fleet["vehicles"]}
    sensor = world.spec.sensor
    scans = {s: world.scan(o[None])[0] for s, o in origins.items()}
    return scans, sensor


@pytest.mark.timeout(120)
def test_ardupilot_reports_proximity_sectors_not_obstacle_distance(start_sim, open_gcs) -> None:
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count", 2, "--flavor", "ardupilot", "--scenario", "small",
        "--url", f"udpout:127.0.0.1:{port}", "--speedup", SPEEDUP,
    )  # fmt: skip
    world = load_world("small")
    scans, sensor = expected(sim, world)
    gcs.start_heartbeats(SPEEDUP)
    msgs = gcs.drain(2.0)
    assert not [m for m in msgs if m.get_type() == "OBSTACLE_DISTANCE"]
    sectors = [m for m in msgs if m.get_type() == "DISTANCE_SENSOR"]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in sectors} == {(1, 1), (2, 1)}
    ids = Counter((m.get_srcSystem(), m.id, m.orientation) for m in sectors)
    for sysid in (1, 2):
        # 10 + i with orientation i (MAV_SENSOR_ROTATION_NONE .. YAW_315), and 19 upward.
        want = {(sysid, 10 + k, k) for k in range(8)} | {
            (sysid, 19, M.MAV_SENSOR_ROTATION_PITCH_90)
        }
        assert {key for key in ids if key[0] == sysid} == want
        # 5 Hz for every sector: about 2 s × speed-up × 5 of each
        assert all(20 <= ids[key] <= 60 for key in want), ids
    min_cm, max_cm = round(sensor.min_range_m * 100), round(sensor.max_range_m * 100)
    for sysid, scan in scans.items():
        wedges = wedge_minima(scan[None], sensor.increment_deg, 8)[0]
        want_cm = np.where(wedges < sensor.max_range_m - 1e-3, np.round(wedges * 100), max_cm)
        last = {m.orientation: m for m in sectors if m.get_srcSystem() == sysid}
        for k in range(8):
            m = last[k]
            assert (m.min_distance, m.max_distance) == (min_cm, max_cm)
            assert m.current_distance == want_cm[k], (sysid, k)  # least range in the 45° wedge
            assert (m.horizontal_fov, m.covariance, m.type) == (0.0, 0, M.MAV_DISTANCE_SENSOR_LASER)
        assert last[M.MAV_SENSOR_ROTATION_PITCH_90].current_distance == max_cm  # no ceiling
    # Like ArduPilot: no ap_message for OBSTACLE_DISTANCE, so its interval FAILS; DISTANCE_SENSOR
    # takes one.
    assert gcs.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 330, 200_000) == M.MAV_RESULT_FAILED
    assert gcs.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 132, 100_000) == M.MAV_RESULT_ACCEPTED
    gcs.drain(0.5)
    assert (1, "No ap_message for mavlink id (330)") in gcs.statustexts
    sim.stop()


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("flavor", "compid"), [("ardupilot", 196), ("px4", 158)])
def test_companion_lidar_sends_obstacle_distance_from_its_component(
    start_sim, open_gcs, tmp_path, flavor: str, compid: int
) -> None:
    port = free_port()
    key_file = tmp_path / "fleet.key"
    key_file.write_bytes(KEY)
    gcs = open_gcs(f"udpin:127.0.0.1:{port}", KEY)  # only validly signed frames get through
    sim = start_sim(
        "--count", 2, "--flavor", flavor, "--scenario", "small",
        "--url", f"udpout:127.0.0.1:{port}", "--speedup", SPEEDUP,
        "--companion-lidar", compid, "--signing-key", key_file,
    )  # fmt: skip
    world = load_world("small")
    scans, sensor = expected(sim, world)
    gcs.start_heartbeats(SPEEDUP)
    msgs = gcs.drain(2.0)
    od = [m for m in msgs if m.get_type() == "OBSTACLE_DISTANCE"]
    sources = Counter((m.get_srcSystem(), m.get_srcComponent()) for m in od)
    autopilot_od = {(1, 1), (2, 1)} if flavor == "px4" else set()
    assert set(sources) == {(1, compid), (2, compid)} | autopilot_od
    assert all(20 <= n <= 60 for n in sources.values()), sources  # 5 Hz each, 2 s × 4
    beats = {
        (m.get_srcSystem(), m.type, m.autopilot)
        for m in msgs
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == compid
    }
    assert beats == {(s, M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID) for s in (1, 2)}
    for sysid, scan in scans.items():
        (m,) = [m for m in od if (m.get_srcSystem(), m.get_srcComponent()) == (sysid, compid)][-1:]
        assert m.frame == M.MAV_FRAME_BODY_FRD and (m.increment, m.increment_f) == (5, 5.0)
        # nose north on the floor: body sector k is NED bearing 5k°
        want = obstacle_cm(scan, sensor.min_range_m, sensor.max_range_m)
        assert list(m.distances) == want.tolist()
    # Each component numbers its own frames: no gap seen in the companion's sequence.
    seqs = [m.get_seq() for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == (1, compid)]
    assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))
    if flavor == "ardupilot":
        assert any(m.get_type() == "DISTANCE_SENSOR" for m in msgs)
    sim.stop()
