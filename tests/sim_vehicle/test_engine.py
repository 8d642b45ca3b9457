"""The sans-IO fleet engine, driven message by message in simulated time (no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.autopilots import FLAVORS
from sim_vehicle.fleet import Fleet
from sim_vehicle.protocol import Decoder
from sim_vehicle.world import load_world

M = mavlink
NAN = math.nan


class Bench:
    """A fleet plus an independent pymavlink encoder/decoder standing in for the GCS."""

    def __init__(
        self, flavor: str = "px4", count: int = 2, scenario: str = "small", drift: float = 0.0
    ) -> None:
        self.fleet = Fleet(load_world(scenario), FLAVORS[flavor], count, seed=3, drift_sigma=drift)
        self.members = {i + 1: i for i in range(count)}
        self.gcs = M.MAVLink(None, 255, 190)
        self.decoder = Decoder()
        self.received: list[M.MAVLink_message] = []

    def send(self, msg: M.MAVLink_message, src: M.MAVLink | None = None) -> None:
        for m in Decoder().feed(msg.pack(src or self.gcs)):
            self.fleet.receive(self.members, m)
        self._collect()

    def _collect(self) -> None:
        for _, data in self.fleet.outbox:
            self.received += self.decoder.feed(data)
        self.fleet.outbox.clear()

    def run(self, seconds: float, heartbeat: bool = True) -> None:
        for _ in range(round(seconds / self.fleet.dt)):
            self.fleet.step()
            if heartbeat and self.fleet.ticks % 25 == 0:
                self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, 8, 0, 0, 0, 3))
        self._collect()

    def take(self, mtype: str, sysid: int | None = None) -> list[M.MAVLink_message]:
        got = [
            m
            for m in self.received
            if m.get_type() == mtype and (sysid is None or m.get_srcSystem() == sysid)
        ]
        self.received = [m for m in self.received if m not in got]
        return got

    def command(self, sysid: int, cmd: int, *p: float, comp: int = 1) -> list[int]:
        params = list(p) + [NAN] * (7 - len(p))
        self.send(M.MAVLink_command_long_message(sysid, comp, cmd, 0, *params))
        return [a.result for a in self.take("COMMAND_ACK", sysid) if a.command == cmd]


def test_messages_for_another_system_or_component_are_ignored() -> None:
    b = Bench()
    assert b.command(3, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == []  # no system 3 here
    assert b.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, comp=154) == []  # a camera
    assert not b.fleet.vehicles[1].armed
    assert b.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == [M.MAV_RESULT_ACCEPTED]
    assert b.fleet.vehicles[1].armed and not b.fleet.vehicles[0].armed


def test_ack_is_addressed_to_the_sender_and_unknown_commands_are_unsupported() -> None:
    b = Bench()
    other = M.MAVLink(None, 42, 7)
    b.send(M.MAVLink_command_long_message(1, 1, 31000, 0, *[NAN] * 7), src=other)
    (ack,) = b.take("COMMAND_ACK", 1)
    assert (ack.command, ack.result) == (31000, M.MAV_RESULT_UNSUPPORTED)
    assert (ack.target_system, ack.target_component) == (42, 7)


def test_arm_and_mode_change_send_an_extra_heartbeat() -> None:
    b = Bench()
    b.run(1.5)
    b.take("HEARTBEAT")
    assert b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == [0]
    (hb,) = b.take("HEARTBEAT", 1)
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert (hb.autopilot, hb.type, hb.get_srcComponent()) == (12, M.MAV_TYPE_QUADROTOR, 1)


def test_px4_command_int_takeoff_and_nan_default_altitude() -> None:
    b = Bench()
    b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    b.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    home = b.fleet.home_amsl_m
    b.send(
        M.MAVLink_command_int_message(
            1, 1, 0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, *[NAN] * 4, 0, 0, home + 2.5
        )
    )
    assert [a.result for a in b.take("COMMAND_ACK", 1)] == [0]
    assert b.command(2, M.MAV_CMD_NAV_TAKEOFF) == [0]  # NaN: MIS_TAKEOFF_ALT (1.5 m)
    b.run(8)
    assert b.fleet.pos[0, 2] == pytest.approx(2.5, abs=0.05)
    assert b.fleet.pos[1, 2] == pytest.approx(1.5, abs=0.05)
    assert b.fleet.vehicles[0].mode == "HOLD"


def test_px4_set_mode_needs_the_custom_flag_and_ignores_the_armed_flag() -> None:
    b = Bench(count=1)
    assert b.command(1, M.MAV_CMD_DO_SET_MODE, 129, 4, 6) == [0]  # 128 | 1: custom, "armed"
    v = b.fleet.vehicles[0]
    assert v.mode == "LAND" and not v.armed
    assert b.command(1, M.MAV_CMD_DO_SET_MODE, 0, 4, 3) == [0]  # no custom flag: no change
    assert v.mode == "LAND"
    assert b.command(1, M.MAV_CMD_DO_SET_MODE, 1, 3) == [M.MAV_RESULT_TEMPORARILY_REJECTED]


def test_message_interval_and_request_message() -> None:
    b = Bench(count=1)
    assert b.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 50_000) == [0]  # 20 Hz
    b.run(5)
    assert len(b.take("LOCAL_POSITION_NED")) == pytest.approx(100, abs=3)
    assert b.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, -1) == [0]
    b.run(2)
    assert b.take("LOCAL_POSITION_NED") == []
    assert b.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0) == [0]  # back to 10 Hz
    b.run(5)
    assert len(b.take("LOCAL_POSITION_NED")) == pytest.approx(50, abs=3)
    assert b.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1e5) == [M.MAV_RESULT_DENIED]
    b.received.clear()
    assert b.command(1, M.MAV_CMD_REQUEST_MESSAGE, 148) == [0]
    (ver,) = b.take("AUTOPILOT_VERSION")
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert b.command(1, M.MAV_CMD_REQUEST_MESSAGE, 242) == [0]
    (home,) = b.take("HOME_POSITION")
    assert home.x == home.y == home.z == 0.0


def test_timesync_is_answered() -> None:
    b = Bench(count=1)
    b.run(1)
    b.send(M.MAVLink_timesync_message(0, 123456789))
    (reply,) = b.take("TIMESYNC")
    assert reply.ts1 == 123456789 and reply.tc1 == pytest.approx(1e9, rel=0.05)


def test_obstacle_distance_is_ray_cast_against_the_world() -> None:
    b = Bench(count=1)
    b.run(1)
    msgs = b.take("OBSTACLE_DISTANCE")
    assert len(msgs) == 5  # 5 Hz
    m = msgs[-1]
    assert (m.frame, m.increment, m.increment_f, m.angle_offset) == (
        M.MAV_FRAME_LOCAL_NED,
        5,
        5.0,
        0.0,
    )
    assert (m.min_distance, m.max_distance) == (10, 800)
    truth = b.fleet.world.scan(b.fleet.pos[:1, :2])[0]
    d = np.array(m.distances[:72])
    hit = truth < 8.0 - 1e-3
    assert np.all(d[~hit] == 801)  # max_distance + 1: nothing in range
    assert np.allclose(d[hit], truth[hit] * 100, atol=1.0)
    # The start box is the room's north-west corner: the north wall is near, south is open.
    x, y = b.fleet.pos[0, :2]
    assert d[0] == pytest.approx((20 - y) * 100, abs=5)  # sector 0 looks north
    assert d[54] == pytest.approx(x * 100, abs=5)  # sector 54 (270°) looks west


def test_position_setpoint_flies_to_the_local_target() -> None:
    b = Bench(count=1)
    b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    b.command(1, M.MAV_CMD_NAV_TAKEOFF)
    b.run(5)
    sp = M.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0xDF8, -3.0, 2.0, -2.0, NAN, NAN, NAN, 0, 0, 0, 0, 0
    )
    b.send(sp)
    assert b.command(1, M.MAV_CMD_DO_SET_MODE, 1, 6) == [0]
    for _ in range(100):
        b.send(sp)
        b.run(0.1)
    (*_, lpn) = b.take("LOCAL_POSITION_NED")
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((-3.0, 2.0, -2.0), abs=0.05)
    # The vehicle ends where it thinks the target is: truth = target − its drift error.
    x0, y0 = b.fleet.origin[0]
    ex, ey = b.fleet.nav.error[0]
    assert b.fleet.pos[0] == pytest.approx((x0 + 2.0 - ex, y0 - 3.0 - ey, 2.0), abs=0.05)


def test_ardupilot_request_data_stream_and_set_mode_message() -> None:
    b = Bench("ardupilot", count=1)
    b.run(6)
    b.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 25, 1))
    b.received.clear()
    b.run(4)
    assert len(b.take("LOCAL_POSITION_NED")) == pytest.approx(100, abs=3)
    assert len(b.take("GLOBAL_POSITION_INT")) == pytest.approx(100, abs=3)
    b.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    acks = b.take("COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(11, 0)]
    assert b.fleet.vehicles[0].mode == "GUIDED"


def test_ardupilot_reports_no_position_until_the_ekf_is_ready() -> None:
    b = Bench("ardupilot", count=1)
    b.run(3)
    assert b.take("EKF_STATUS_REPORT") == []  # off until asked, as SR0_EXTRA3 on SITL
    assert b.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
                     500_000) == [M.MAV_RESULT_ACCEPTED]  # fmt: skip
    b.run(1)
    assert b.take("LOCAL_POSITION_NED") == []
    ekf = b.take("EKF_STATUS_REPORT")
    assert ekf and not ekf[-1].flags & M.EKF_POS_HORIZ_REL
    assert b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == [M.MAV_RESULT_FAILED]
    b.run(2)
    assert b.take("LOCAL_POSITION_NED")
    assert b.take("EKF_STATUS_REPORT")[-1].flags & M.EKF_POS_HORIZ_REL


def test_ardupilot_auto_disarms_when_not_taking_off() -> None:
    b = Bench("ardupilot", count=1)
    b.run(6)
    b.command(1, M.MAV_CMD_DO_SET_MODE, 1, 4)
    assert b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == [0]
    b.run(9)
    assert b.fleet.vehicles[0].armed
    b.run(2)  # DISARM_DELAY = 10 s
    assert not b.fleet.vehicles[0].armed


@pytest.mark.parametrize("drift", [0.0, 0.05])
def test_odometry_time_walk_is_off_by_default(drift: float) -> None:
    """--drift adds a random walk per √s aloft; without it a hovering vehicle (no distance
    flown) keeps an exact estimate, the scenario's distance-driven drift notwithstanding."""
    b = Bench(count=1, drift=drift)
    b.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    b.command(1, M.MAV_CMD_NAV_TAKEOFF)
    b.run(60)
    (*_, lpn) = b.take("LOCAL_POSITION_NED")
    x0, y0 = b.fleet.origin[0]
    x, y, _ = b.fleet.pos[0]
    error = math.hypot(lpn.x - (y - y0), lpn.y - (x - x0))
    if drift == 0:
        assert error < 1e-3
    else:
        assert 0.02 < error < 2.0  # a random walk of 5 cm/sqrt(s) over about 58 s aloft


def test_start_positions_are_seeded_and_apart() -> None:
    a, b = Bench(count=8).fleet, Bench(count=8).fleet
    assert np.array_equal(a.origin, b.origin)
    d = np.linalg.norm(a.origin[:, None] - a.origin[None], axis=-1)
    assert d[~np.eye(8, dtype=bool)].min() >= 1.0
    assert a.world.start_box.contains(shapely.MultiPoint(a.origin))
