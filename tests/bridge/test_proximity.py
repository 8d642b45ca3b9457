"""Obstacle ranges from every real source: ArduPilot's DISTANCE_SENSOR proximity sectors (from a
real ArduCopter SITL capture), OBSTACLE_DISTANCE from a companion component over a real UDP
socket, and the rule that picks the vehicle's one scan."""

from __future__ import annotations

import math
import socket
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.bridge.conftest import run, until
from tests.bridge.peer import ARDUPILOT, Transport
from tests.util import free_port
from vehicle_bridge import Network
from vehicle_bridge.codec import MavlinkCodec
from vehicle_bridge.driver import Driver
from vehicle_bridge.links import Link
from vehicle_bridge.telemetry import (
    SECTOR_STALE_S,
    ProximityScan,
    Telemetry,
    decode_distance_sensor,
    decode_obstacle_distance,
)
from vehicle_bridge.urls import parse_url
from vehicle_bridge.vehicle import SetpointStreamer

TLOG = Path(__file__).resolve().parent.parent / "data" / "ardupilot-sitl-proximity.tlog"
TWO_PI = 2 * math.pi


def replay(path: Path):
    """Every frame of a tlog through the bridge's own codec and driver, at its recorded time.

    Yields (time, message as the driver saw it, the vehicle's telemetry or None).
    """
    driver = Driver(lambda *a, **k: None, SetpointStreamer(10))
    codec = MavlinkCodec()
    link = Link(parse_url("udpin:127.0.0.1:1"), codec, driver.handle, lambda *a, **k: None)
    log = mavutil.mavlink_connection(str(path))
    while (raw := log.recv_match()) is not None:
        for msg in codec.receive(bytes(raw.get_msgbuf())):  # the real bytes, parsed again
            driver.handle(msg, link, None, raw._timestamp)
            vehicle = driver.vehicles.get(1)
            yield raw._timestamp, msg, None if vehicle is None else vehicle.telemetry
    assert set(driver.vehicles) == {1}


def test_ardupilot_sitl_capture_assembles_8_sector_scans() -> None:
    latest: dict[int, tuple[int, int, float]] = {}  # orientation -> (cm, max cm, yaw) as sent
    yaw = 0.0
    scans = []
    held = None
    for now, msg, t in replay(TLOG):
        kind = msg.get_type()
        if kind == "ATTITUDE":
            yaw = msg.yaw
        if kind != "DISTANCE_SENSOR" or t is None:
            continue
        if msg.orientation < 8:
            assert msg.id == 10 + msg.orientation  # PROXIMITY_SENSOR_ID_START + sector
            latest[msg.orientation] = (msg.current_distance, msg.max_distance, yaw)
        scan = t.obstacle_distances
        if scan is held:
            continue
        held = scan
        # A new scan: exactly what the raw messages said, sector by sector.
        assert scan.source == "distance_sensor"
        assert scan.frame == mavlink.MAV_FRAME_BODY_FRD
        assert scan.distances_m.shape == scan.bearings_ned.shape == (8,)
        np.testing.assert_allclose(scan.widths_rad, math.radians(45.0))
        np.testing.assert_allclose(scan.bearings_frame, np.radians(45.0 * np.arange(8)))
        assert scan.receive_time == now
        for k in range(8):
            if k not in latest:  # the very first scan: only sector 0 heard of yet
                assert not scans and math.isnan(scan.distances_m[k])
                continue
            cm, max_cm, yaw_k = latest[k]
            want = math.inf if cm >= max_cm else cm / 100.0
            assert scan.distances_m[k] == pytest.approx(want), (now, k)
            bearing = (math.radians(45.0 * k) + yaw_k) % TWO_PI  # body frame + yaw → NED
            assert scan.bearings_ned[k] == pytest.approx(bearing, abs=1e-9)
        assert (scan.min_distance_m, scan.max_distance_m) == (0.0, 200.0)
        scans.append(scan)
    # ArduPilot sends all 8 sectors in one burst per period: one scan per burst (294 bursts;
    # the first scan closes on the second burst's first message).
    assert 290 <= len(scans) <= 294
    d = np.array([s.distances_m for s in scans[1:]])
    assert np.isfinite(d).all()  # every sector saw the fence, always, and all were fresh
    assert len(np.unique(d[:, 0])) > 5  # the north wall came closer as it flew north
    up = t.distance_sensors[mavlink.MAV_SENSOR_ROTATION_PITCH_90]
    assert (up.sensor_id, up.orientation) == (19, 24) and math.isnan(up.bearing_ned)
    assert math.isfinite(up.distance_m)  # FENCE_ALT_MAX − height, not part of the scan
    assert t.obstacle_sources.keys() == {"distance_sensor"}


def distance_sensor(orientation: int, cm: int, *, min_cm=0, max_cm=2000, fov=0.0, quality=0):
    return mavlink.MAVLink_distance_sensor_message(
        1000, min_cm, max_cm, cm, mavlink.MAV_DISTANCE_SENSOR_LASER, 10 + orientation,
        orientation, 0, fov, 0.0, [0.0] * 4, quality,
    )  # fmt: skip


def test_distance_sensor_values_and_geometry() -> None:
    r = decode_distance_sensor(distance_sensor(2, 350), yaw=0.5, now=3.0)
    assert r.distance_m == pytest.approx(3.5)
    assert r.bearing_ned == pytest.approx(math.pi / 2 + 0.5)  # YAW_90: right of the nose
    assert r.width_rad == pytest.approx(math.radians(45))  # ArduPilot sends no FOV
    assert decode_distance_sensor(distance_sensor(0, 2000), 0.0, 0.0).distance_m == math.inf
    assert decode_distance_sensor(distance_sensor(0, 0), 0.0, 0.0).distance_m == 0.0  # touching
    assert math.isnan(decode_distance_sensor(distance_sensor(0, 5, min_cm=20), 0.0, 0.0).distance_m)
    assert math.isnan(decode_distance_sensor(distance_sensor(0, 500, quality=1), 0, 0).distance_m)
    narrow = decode_distance_sensor(distance_sensor(7, 500, fov=0.05), yaw=-0.5, now=0.0)
    assert narrow.width_rad == pytest.approx(0.05)
    assert narrow.bearing_ned == pytest.approx(math.radians(315) - 0.5)
    down = decode_distance_sensor(distance_sensor(25, 150), 0.0, 0.0)
    assert math.isnan(down.bearing_ned) and down.distance_m == pytest.approx(1.5)


def test_stale_sectors_are_unknown_and_do_not_hold_scans_up() -> None:
    prox = ProximityScan()

    def feed(orientation: int, cm: int, now: float):
        return prox.update(decode_distance_sensor(distance_sensor(orientation, cm), 0.0, now), now)

    first = feed(0, 100, 0.0)  # the only sector known: a scan at once
    assert first is not None and first.distances_m[0] == 1.0
    assert np.isnan(first.distances_m[1:]).all()
    assert [feed(k, 100 + k, 0.01) for k in range(1, 8)] == [None] * 7  # sector 0 not yet again
    full = feed(0, 111, 0.2)
    np.testing.assert_allclose(full.distances_m, [1.11, 1.01, 1.02, 1.03, 1.04, 1.05, 1.06, 1.07])
    # Sector 3 stops coming: older than SECTOR_STALE_S it is unknown and no longer waited for.
    for k in (0, 1, 2, 4, 5, 6):
        assert feed(k, 200, 0.4) is None
    later = feed(7, 200, 0.01 + SECTOR_STALE_S + 0.05)
    assert later is not None and np.isnan(later.distances_m[3])
    assert later.distances_m[7] == 2.0 and later.distances_m[0] == 2.0


def od_message(raw_cm, frame=mavlink.MAV_FRAME_LOCAL_NED, increment=5):
    raw = list(raw_cm) + [0xFFFF] * (72 - len(raw_cm))
    return mavlink.MAVLink_obstacle_distance_message(
        1, 0, raw, increment, 10, 1000, 0.0, 0.0, frame
    )


def test_the_finer_scan_keeps_its_place_while_fresh() -> None:
    from vehicle_bridge.codec import LinkQuality

    t = Telemetry(LinkQuality())
    fine = decode_obstacle_distance(od_message([300] * 72), 0.0, 10.0, "companion:196")
    t.offer_scan(fine)
    prox = ProximityScan()
    for k in range(8):
        prox.update(decode_distance_sensor(distance_sensor(k, 250), 0.0, 10.5), 10.5)
    t.offer_scan(prox.scan(10.5))
    assert t.obstacle_distances is fine  # 5° beats 45° while it is at most 1 s old
    assert set(t.obstacle_sources) == {"companion:196", "distance_sensor"}
    later = prox.scan(11.2)
    t.offer_scan(later)
    assert t.obstacle_distances is later  # the companion went quiet: the proximity sectors
    t.offer_scan(decode_obstacle_distance(od_message([300] * 72), 0.0, 11.3, "obstacle_distance"))
    assert t.obstacle_distances.source == "obstacle_distance"


def test_negative_increment_f_runs_counter_clockwise() -> None:
    msg = mavlink.MAVLink_obstacle_distance_message(
        1, 0, [100] * 8 + [0xFFFF] * 64, 0, 10, 1000, -45.0, 0.0, mavlink.MAV_FRAME_BODY_FRD
    )
    od = decode_obstacle_distance(msg, yaw=0.0, now=0.0)
    assert od.distances_m.shape == (8,)
    assert od.bearings_ned[1] == pytest.approx(math.radians(315))
    np.testing.assert_allclose(od.widths_rad, math.radians(45))


def test_companion_obstacle_distance_over_udp_reaches_the_vehicle(make_peer) -> None:
    port = free_port()
    companion = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=5, srcComponent=mavlink.MAV_COMP_ID_OBSTACLE_AVOIDANCE)
    stranger = mavlink.MAVLink(None, srcSystem=9, srcComponent=196)  # no autopilot of its own
    raw = [400] * 72
    raw[0] = 150  # straight ahead of the nose
    raw[18] = 1001  # right: nothing within max_distance

    def send(m, sender=mav):
        companion.sendto(m.pack(sender), ("127.0.0.1", port))
        sender.seq = (sender.seq + 1) % 256

    def beat(sender=mav):
        send(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3
            ),
            sender,
        )

    async def main():
        events = []
        async with Network([f"udpin:127.0.0.1:{port}"], on_event=events.append) as net:
            beat()  # a companion beating before its autopilot: no vehicle of it
            send(od_message(raw, mavlink.MAV_FRAME_BODY_FRD))
            peer = make_peer(Transport.udp_to("127.0.0.1", port), (5,), ARDUPILOT)
            assert await net.wait_for_vehicles({5}, timeout=10) == set()
            t = net.vehicles[5].telemetry
            await until(lambda: t.attitude is not None)
            for _ in range(5):
                beat()
                beat(stranger)
                send(od_message(raw, mavlink.MAV_FRAME_BODY_FRD))
                send(od_message([100] * 72), stranger)
            await until(lambda: net.driver.component_messages.get((5, 196)) == 5)
            scan = t.obstacle_distances
            assert scan.source == "companion:196"
            assert scan.distances_m[0] == pytest.approx(1.5)
            assert scan.distances_m[18] == math.inf and scan.distances_m[1] == pytest.approx(4)
            yaw = t.attitude[2]  # the peer flies at yaw 0.5 rad: body sector 0 points there
            assert scan.bearings_ned[0] == pytest.approx(yaw)
            assert scan.bearings_ned[18] == pytest.approx(yaw + math.pi / 2)
            assert set(net.vehicles) == {5}  # neither companion became a vehicle
            # Commands still go to the autopilot's address, not the companion's.
            assert net.vehicles[5].address[1] == peer.transport.sock.getsockname()[1]
            assert net.driver.component_messages == {(5, 196): 5}
            assert t.link_quality is net.links[0].codec.link_quality(5, 1)  # its own stream
            peer.stop()
        assert [e.detail["flavor"] for e in events if e.kind == "vehicle_discovered"] == [
            "ardupilot"
        ]

    try:
        run(main())
    finally:
        companion.close()
