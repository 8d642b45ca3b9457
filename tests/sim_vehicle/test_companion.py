"""The companion simulator's sans-IO core on synthesised messages (no SITL, no sockets)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim_vehicle import companion
from sim_vehicle.companion import (
    DEFAULT_COMPID,
    CompanionCore,
    FleetFileError,
    load_fleet,
    obstacle_distance_cm,
)
from sim_vehicle.fleet import UINT16_MAX, geodetic
from sim_vehicle.protocol import Decoder, Encoder, mavlink
from sim_vehicle.uwb_console import ConsoleEngine
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import ScenarioSpec, World, load_world
from uwb_driver.frame import Role
from uwb_driver.protocols.nlink import NlinkDecoder
from vehicle_bridge.telemetry import decode_obstacle_distance

M = mavlink
HOME = (2.0, 10.0)  # in the small room: west wall 2 m away, pillar at x 12..13.5, y 11..12.5


@pytest.fixture(scope="module")
def small() -> World:
    return load_world("small")


def autopilot(sysid: int = 1) -> Encoder:
    return Encoder(sysid, 1)


def decode(frames: list[tuple[int, bytes]]) -> list[tuple[int, mavlink.MAVLink_message]]:
    dec = Decoder()
    out = []
    for sysid, data in frames:
        for msg in dec.feed(data):
            out.append((sysid, msg))
    assert dec.bad_frames == 0
    return out


def heartbeat(armed: bool = False) -> mavlink.MAVLink_message:
    mode = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, mode, 4,
                                       M.MAV_STATE_STANDBY, 3)  # fmt: skip


def simstate(xy: tuple[float, float], yaw: float) -> mavlink.MAVLink_message:
    lat, lon = geodetic(np.array([xy]))
    return M.MAVLink_simstate_message(0.0, 0.0, yaw, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0,
                                      round(lat[0] * 1e7), round(lon[0] * 1e7))  # fmt: skip


def global_position(xy: tuple[float, float] | None, height_m: float) -> mavlink.MAVLink_message:
    lat = lon = 0
    if xy is not None:
        la, lo = geodetic(np.array([xy]))
        lat, lon = round(la[0] * 1e7), round(lo[0] * 1e7)
    return M.MAVLink_global_position_int_message(
        1000, lat, lon, int((488 + height_m) * 1000), int(height_m * 1000), 0, 0, 0, 0
    )


def attitude(yaw: float) -> mavlink.MAVLink_message:
    return M.MAVLink_attitude_message(0, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)


def from_autopilot(msg: mavlink.MAVLink_message, sysid: int = 1, compid: int = 1):
    """``msg`` as the companion receives it: packed by (sysid, compid), decoded again."""
    (back,) = Decoder().feed(Encoder(sysid, compid).pack(msg))
    return back


def feed(core: CompanionCore, t: float, *msgs: mavlink.MAVLink_message, sysid: int = 1) -> None:
    for m in msgs:
        core.receive(from_autopilot(m, sysid), t)


def of_type(out, mtype: str) -> list[tuple[int, mavlink.MAVLink_message]]:
    return [(s, m) for s, m in decode(out) if m.get_type() == mtype]


def test_heartbeat_once_a_second_from_the_companion_component(small) -> None:
    core = CompanionCore(small, [(1, HOME), (2, (3.0, 9.0))])
    beats = []
    for k in range(301):  # 3 s at 100 Hz
        beats += of_type(core.poll(k * 0.01), "HEARTBEAT")
    assert sorted({s for s, _ in beats}) == [1, 2]
    assert 6 <= len(beats) <= 8
    _, hb = beats[0]
    assert hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == M.MAV_AUTOPILOT_INVALID
    assert all(m.get_srcComponent() == DEFAULT_COMPID for _, m in beats)


def test_streams_are_asked_for_once_the_autopilot_is_heard_and_again_after_silence(small) -> None:
    core = CompanionCore(small, [(1, HOME)])
    assert not of_type(core.poll(0.0), "COMMAND_LONG")  # nobody there yet: nothing asked
    feed(core, 0.5, heartbeat())
    asked = of_type(core.poll(0.5), "COMMAND_LONG")
    assert sorted(m.param1 for _, m in asked) == sorted(companion.TRUTH_MESSAGES)
    (_, first), *_ = asked
    assert first.command == M.MAV_CMD_SET_MESSAGE_INTERVAL
    assert (first.target_system, first.target_component) == (1, 1)
    assert first.param2 == pytest.approx(1e5)  # µs: 10 Hz
    assert not of_type(core.poll(1.0), "COMMAND_LONG")  # not again within REQUEST_RETRY_S
    # SIMSTATE arrives; the others do not: only they are asked again, at most MAX_REQUESTS times.
    counts = {msgid: 1 for msgid in companion.TRUTH_MESSAGES}
    for k in range(1, 40):
        t = 0.5 + 0.5 * k
        feed(core, t, heartbeat(), simstate(HOME, 0.0))
        for _, m in of_type(core.poll(t), "COMMAND_LONG"):
            counts[int(m.param1)] += 1
    assert counts[M.MAVLINK_MSG_ID_SIMSTATE] == 1
    assert counts[M.MAVLINK_MSG_ID_ATTITUDE] == companion.MAX_REQUESTS
    # The autopilot reboots: SIMSTATE stops while heartbeats go on; it is asked for again.
    t = 30.0
    for k in range(10):
        feed(core, t + k, heartbeat())
        for _, m in of_type(core.poll(t + k), "COMMAND_LONG"):
            counts[int(m.param1)] += 1
    assert counts[M.MAVLINK_MSG_ID_SIMSTATE] >= 2


def test_simstate_is_the_truth_and_global_position_the_fallback(small) -> None:
    core = CompanionCore(small, [(1, HOME)])
    track = core.tracks[1]
    feed(core, 0.0, heartbeat(), global_position(None, 0.0))  # EKF warming up: lat = lon = 0
    assert track.xy is None
    feed(core, 0.1, global_position((2.5, 10.5), 0.02), attitude(0.3))
    assert track.position_source == "GLOBAL_POSITION_INT"
    assert track.xy == pytest.approx((2.5, 10.5), abs=0.02)
    assert track.yaw == pytest.approx(0.3)
    # SIMSTATE wins while fresh, both for position and yaw (the EKF's estimate may be off).
    feed(core, 0.2, simstate((3.0, 11.0), -0.5))
    feed(core, 0.3, global_position((2.5, 10.5), 1.2), attitude(0.3))
    assert track.position_source == "SIMSTATE"
    assert track.xy == pytest.approx((3.0, 11.0), abs=0.02)
    assert track.yaw == pytest.approx(-0.5)
    assert track.height_m == pytest.approx(1.2)  # SIMSTATE has no height
    # SIMSTATE stops: GLOBAL_POSITION_INT takes over after POSITION_FRESH_S.
    feed(core, 2.0, global_position((4.0, 12.0), 1.2))
    assert track.position_source == "GLOBAL_POSITION_INT"
    assert track.xy == pytest.approx((4.0, 12.0), abs=0.02)


def test_px4_sih_truth_is_hil_state_quaternion(small) -> None:
    """PX4 SIH's display link: HIL_STATE_QUATERNION (lat/lon degE7, attitude w, x, y, z)."""
    core = CompanionCore(small, [(1, HOME)])
    track = core.tracks[1]
    yaw = math.radians(120.0)
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))  # a pure yaw of 120° (clockwise)
    lat, lon = geodetic(np.array([(3.0, 11.0)]))
    truth = M.MAVLink_hil_state_quaternion_message(
        0, q, 0.0, 0.0, 0.0, round(lat[0] * 1e7), round(lon[0] * 1e7), 489_399,
        0, 0, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip
    feed(core, 0.1, heartbeat(), truth, global_position((2.5, 10.5), 0.8), attitude(0.3))
    assert track.position_source == "HIL_STATE_QUATERNION"
    assert track.xy == pytest.approx((3.0, 11.0), abs=0.02)
    assert track.yaw == pytest.approx(yaw)
    assert track.height_m == pytest.approx(0.8)  # the height is the autopilot's relative_alt
    assert companion.quaternion_yaw((math.cos(-0.4), 0.0, 0.0, math.sin(-0.4))) == pytest.approx(
        -0.8
    )


def test_default_ports_follow_the_fleets_autopilot(tmp_path: Path, small) -> None:
    def fleet(url: str) -> companion.FleetInput:
        return companion.FleetInput(tmp_path, {}, small, [(1, HOME)], [url], 1.0, None)

    assert companion.default_templates(fleet("tcp:127.0.0.1:5760")) == (
        "tcp:127.0.0.1:{5762+10*i}",
        None,
    )
    assert companion.default_templates(fleet("udpin:127.0.0.1:14540")) == (
        "udpin:127.0.0.1:{14030+i}",
        "udpin:127.0.0.1:{19410+i}",
    )
    with pytest.raises(ValueError, match="give --url-template"):
        companion.default_templates(fleet("serial:/dev/ttyUSB0"))


def test_only_the_fleets_autopilots_are_listened_to(small) -> None:
    core = CompanionCore(small, [(1, HOME)])
    core.receive(from_autopilot(simstate((5.0, 5.0), 0.0), sysid=1, compid=196), 0.0)
    core.receive(from_autopilot(simstate((5.0, 5.0), 0.0), sysid=7, compid=1), 0.0)
    gcs_beat = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    core.receive(from_autopilot(gcs_beat, sysid=255, compid=190), 0.0)
    assert core.tracks[1].xy is None
    assert not core.tracks[1].link_alive(0.0)


def test_armed_state_follows_the_autopilot_heartbeat(small) -> None:
    core = CompanionCore(small, [(1, HOME)])
    feed(core, 0.0, heartbeat(armed=True))
    assert core.tracks[1].armed
    feed(core, 1.0, heartbeat(armed=False))
    assert not core.tracks[1].armed


def scans(core: CompanionCore, t0: float, t1: float, step: float = 0.01):
    out = []
    t = t0
    while t <= t1 + 1e-9:
        out += [(t, s, m) for s, m in of_type(core.poll(t), "OBSTACLE_DISTANCE")]
        t += step
    return out


def test_obstacle_distance_in_the_body_frame_matches_the_north_up_truth(small) -> None:
    """A vehicle turned 90° (east): sector 0 looks east; the GCS bridge turns it back north."""
    core = CompanionCore(small, [(1, HOME)])
    yaw = math.radians(90.0)
    feed(core, 0.0, heartbeat(), simstate(HOME, yaw))
    got = scans(core, 0.0, 0.5)
    assert got, "no OBSTACLE_DISTANCE within a scan period"
    _, sysid, msg = got[0]
    assert (sysid, msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1, DEFAULT_COMPID)
    assert msg.frame == M.MAV_FRAME_BODY_FRD
    assert msg.increment_f == 5.0 and msg.angle_offset == 0.0
    assert (msg.min_distance, msg.max_distance) == (10, 800)
    pos = core.tracks[1].xy
    truth = small.scan(np.array([pos]))[0]  # north-up, sector k at bearing 5k°
    body = np.roll(truth, -18)  # body sector j looks at bearing 90° + 5j°
    expected = obstacle_distance_cm(body, small.spec.sensor)[0]
    assert np.abs(np.array(msg.distances) - expected).max() <= 1
    assert msg.distances[36] == pytest.approx(pos[0] * 100, abs=2)  # behind: the west wall
    assert msg.distances[0] == 801  # ahead (east): nothing within 8 m (max_distance + 1)
    assert msg.distances[54] == 801  # left (north): the wall is 10 m away
    scan = decode_obstacle_distance(msg, yaw, 0.0)  # what the ground station makes of it
    north = np.argmin(np.abs((scan.bearings_ned - 0.0 + math.pi) % (2 * math.pi) - math.pi))
    west = np.argmin(
        np.abs((scan.bearings_ned - 1.5 * math.pi + math.pi) % (2 * math.pi) - math.pi)
    )
    assert scan.distances_m[west] == pytest.approx(pos[0], abs=0.02)
    assert scan.distances_m[north] == math.inf  # 10 m to the north wall: out of range


def test_scans_at_the_sensor_rate_only_while_the_position_is_fresh(small) -> None:
    core = CompanionCore(small, [(1, HOME)])
    assert not scans(core, 0.0, 1.0)  # no position yet
    for k in range(11):
        feed(core, 1.0 + 0.1 * k, simstate(HOME, 0.0))
    got = scans(core, 1.0, 2.0)
    rate = small.spec.sensor.rate_hz
    assert abs(len(got) - rate) <= 1
    later = scans(core, 2.0 + companion.POSITION_FRESH_S, 4.0)
    assert not later  # SIMSTATE stopped: no scan from a stale position


def test_no_lidar_sends_heartbeats_only(small) -> None:
    core = CompanionCore(small, [(1, HOME)], lidar=False)
    feed(core, 0.0, simstate(HOME, 0.0))
    assert not scans(core, 0.0, 1.0)


def test_distance_encoding_with_fewer_sectors(small) -> None:
    raw = small.spec.model_dump()
    raw["sensor"] = {**raw["sensor"], "sectors": 36, "max_range_m": 4.0, "min_range_m": 0.2}
    world = World(ScenarioSpec.model_validate(raw))
    ranges = np.full((1, 36), 4.0)
    ranges[0, :3] = (0.05, 1.234, 3.9999)
    cm = obstacle_distance_cm(ranges, world.spec.sensor)[0]
    assert cm[:3].tolist() == [20, 123, 401]  # clipped to min; in range; at max: nothing seen
    assert (cm[3:36] == 401).all()
    assert (cm[36:] == UINT16_MAX).all()
    core = CompanionCore(world, [(1, HOME)])
    feed(core, 0.0, simstate(HOME, 0.0))
    (_, _, msg), *_ = scans(core, 0.0, 1.0)
    assert msg.increment_f == 10.0
    assert (np.array(msg.distances[36:]) == UINT16_MAX).all()


def test_uwb_nodes_anchor_on_the_floor_disarmed_and_tags_walk(small) -> None:
    core = CompanionCore(small, [(1, HOME), (2, (3.0, 9.0))])
    assert set(core.uwb_nodes(0.0)) == {200}  # positions unknown: only the scenario's tag
    feed(core, 0.0, heartbeat(), simstate(HOME, 0.0), global_position(HOME, 0.01))
    feed(core, 0.0, heartbeat(armed=True), simstate((3.0, 9.0), 0.0), sysid=2)
    feed(core, 0.0, global_position((3.0, 9.0), 1.5), sysid=2)
    nodes = core.uwb_nodes(0.0)
    assert nodes[1].role == Role.ANCHOR
    assert nodes[1].position_m == pytest.approx((*HOME, 0.11), abs=0.02)
    assert nodes[2].role == Role.NODE
    assert nodes[2].position_m[2] == pytest.approx(1.6, abs=0.01)
    assert nodes[200].role == Role.TAG
    assert core.uwb_nodes(5.0)[200].position_m != nodes[200].position_m  # walking
    # The console serves them as sim_vehicle's does: NodeFrame2 for nodes 1 and 2.
    engine = ConsoleEngine(small, core.uwb_nodes, UwbErrorModel(max_range_m=40.0), seed=1)
    decoder = NlinkDecoder()
    frames = []
    for k in range(50):
        frames += decoder.feed(engine.step(k * engine.tick_s))
    by_id = {f.id: f for f in frames if f.kind == "nodeframe2"}
    assert set(by_id) == {1, 2}
    assert by_id[1].role == Role.ANCHOR
    assert by_id[1].pose.position_m[:2] == pytest.approx(HOME, abs=0.02)


def test_tag_ids_that_clash_with_system_ids_are_refused(small) -> None:
    with pytest.raises(ValueError, match="clash"):
        CompanionCore(small, [(200, HOME)])
    with pytest.raises(ValueError, match="component id"):
        CompanionCore(small, [(1, HOME)], compid=1)


def test_fleet_file_scenario_and_key_paths_resolve_beside_the_file(tmp_path: Path) -> None:
    sub = tmp_path / "run"
    sub.mkdir()
    scenario = (Path(companion.__file__).parent / "scenarios" / "small.yaml").read_text()
    (sub / "room.yaml").write_text(scenario)
    (sub / "fleet.key").write_text("ab" * 32)
    doc = {
        "scenario": "room.yaml",
        "vehicles": [{"url": "tcp:127.0.0.1:5760", "sysid": 1, "uwb_node": 1, "origin": [1, 2]}],
        "signing": {"key_file": "fleet.key"},
        "speedup": 2,
    }
    (sub / "fleet.yaml").write_text(yaml.safe_dump(doc))
    fleet = load_fleet(sub / "fleet.yaml")
    assert fleet.document["scenario"] == str((sub / "room.yaml").resolve())
    assert fleet.document["signing"]["key_file"] == str((sub / "fleet.key").resolve())
    assert fleet.key == bytes.fromhex("ab" * 32)
    assert fleet.vehicles == [(1, (1.0, 2.0))]
    assert fleet.gcs_urls == ["tcp:127.0.0.1:5760"]
    assert fleet.speedup == 2.0
    (sub / "bad.yaml").write_text(yaml.safe_dump({"scenario": "small", "vehicles": [{"x": 1}]}))
    with pytest.raises(FleetFileError, match=r"vehicles\.0"):
        load_fleet(sub / "bad.yaml")


def test_cli_names_a_bad_fleet_file(tmp_path: Path, capsys) -> None:
    assert companion.main(["--fleet", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err


def test_frames_are_signed_with_the_fleets_key(small) -> None:
    from sim_vehicle.protocol import SignatureGate

    key = bytes(range(32))
    core = CompanionCore(small, [(1, HOME)], key=key)
    core.set_signing_clock(1.7e9)
    gate = SignatureGate(key)
    gate.set_clock(1.7e9)
    feed(core, 0.0, heartbeat(), simstate(HOME, 0.0))
    msgs = [m for _, m in decode(core.poll(0.5))]
    assert {m.get_type() for m in msgs} >= {"HEARTBEAT", "OBSTACLE_DISTANCE", "COMMAND_LONG"}
    assert all(gate.verify(m) for m in msgs)
