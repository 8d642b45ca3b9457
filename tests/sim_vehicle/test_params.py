"""The parameter protocol: list, read by name or index, set with echo, flavor encodings."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sim_vehicle.helpers import AP_GUIDED, PX4_HOLD
from tests.util import free_port

M = mavlink
SPEEDUP = 5
PX4_NAMES = {
    "MIS_TAKEOFF_ALT",
    "COM_OF_LOSS_T",
    "COM_DL_LOSS_T",
    "NAV_DLL_ACT",
    "MPC_XY_VEL_MAX",
    "COM_DISARM_LAND",
}
AP_NAMES = {
    "PILOT_TKOFF_ALT",
    "GUID_TIMEOUT",
    "FS_GCS_ENABLE",
    "FS_GCS_TIMEOUT",
    "WPNAV_SPEED",
    "DISARM_DELAY",
}


def launch(start_sim, open_gcs, flavor: str):
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count",
        2,
        "--flavor",
        flavor,
        "--scenario",
        "small",
        "--url",
        f"udpout:127.0.0.1:{port}",
        "--speedup",
        SPEEDUP,
    )
    gcs.wait_heartbeat(1)
    gcs.start_heartbeats(SPEEDUP)
    return sim, gcs


def param_list(gcs, sysid: int) -> dict[str, M.MAVLink_message]:
    gcs.send(M.MAVLink_param_request_list_message(sysid, 1))
    first = gcs.recv("PARAM_VALUE", sysid)
    got = {first.param_index: first}
    while len(got) < first.param_count:
        m = gcs.recv("PARAM_VALUE", sysid)
        got[m.param_index] = m
    assert sorted(got) == list(range(first.param_count))
    return {m.param_id: m for m in got.values()}


def read(gcs, sysid: int, name: str = "", index: int = -1) -> M.MAVLink_message:
    gcs.send(M.MAVLink_param_request_read_message(sysid, 1, name.encode(), index))
    return gcs.recv("PARAM_VALUE", sysid, lambda m: index >= 0 or m.param_id == name)


def set_param(gcs, sysid: int, name: str, value: float, ptype: int) -> M.MAVLink_message:
    gcs.send(M.MAVLink_param_set_message(sysid, 1, name.encode(), value, ptype))
    return gcs.recv("PARAM_VALUE", sysid, lambda m: m.param_id == name)


def px4_int(wire: float) -> int:
    return struct.unpack("<i", struct.pack("<f", wire))[0]


def px4_wire(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", value))[0]


@pytest.mark.timeout(120)
def test_px4_parameters(start_sim, open_gcs) -> None:
    sim, gcs = launch(start_sim, open_gcs, "px4")
    params = param_list(gcs, 1)
    assert set(params) >= PX4_NAMES
    assert params["MIS_TAKEOFF_ALT"].param_type == M.MAV_PARAM_TYPE_REAL32
    dl = params["COM_DL_LOSS_T"]
    assert dl.param_type == M.MAV_PARAM_TYPE_INT32 and px4_int(dl.param_value) == 10  # bytewise
    by_index = read(gcs, 1, index=dl.param_index)
    assert by_index.param_id == "COM_DL_LOSS_T"

    echo = set_param(gcs, 1, "MIS_TAKEOFF_ALT", 2.5, M.MAV_PARAM_TYPE_REAL32)
    assert echo.param_value == pytest.approx(2.5)
    echo = set_param(gcs, 1, "NAV_DLL_ACT", px4_wire(1), M.MAV_PARAM_TYPE_INT32)
    assert px4_int(echo.param_value) == 1
    rejected = set_param(gcs, 1, "COM_OF_LOSS_T", math.nan, M.MAV_PARAM_TYPE_REAL32)
    assert rejected.param_value == pytest.approx(1.0)  # NaN refused: the old value echoes
    assert read(gcs, 2, "MIS_TAKEOFF_ALT").param_value == pytest.approx(1.5)  # per vehicle

    # The takeoff altitude parameter is what a NaN takeoff climbs to.
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert gcs.command(1, M.MAV_CMD_NAV_TAKEOFF) == 0
    gcs.wait_heartbeat(1, custom_mode=PX4_HOLD, armed=True)
    assert gcs.recv("LOCAL_POSITION_NED", 1).z == pytest.approx(-2.5, abs=0.1)
    sim.stop()


@pytest.mark.timeout(120)
def test_ardupilot_parameters(start_sim, open_gcs) -> None:
    sim, gcs = launch(start_sim, open_gcs, "ardupilot")
    params = param_list(gcs, 2)
    assert set(params) >= AP_NAMES
    fs = params["FS_GCS_ENABLE"]
    assert fs.param_type == M.MAV_PARAM_TYPE_INT8 and fs.param_value == 5.0  # C cast
    assert params["PILOT_TKOFF_ALT"].param_value == 150.0  # cm
    assert params["GUID_TIMEOUT"].param_value == pytest.approx(3.0)
    assert set_param(gcs, 2, "PILOT_TKOFF_ALT", 220, M.MAV_PARAM_TYPE_REAL32).param_value == 220
    assert set_param(gcs, 2, "FS_GCS_ENABLE", 300, M.MAV_PARAM_TYPE_INT8).param_value == 5.0

    gcs.command(
        2, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 500_000
    )  # SR0_EXTRA3 = 0
    gcs.recv("EKF_STATUS_REPORT", 2, lambda m: m.flags & M.EKF_POS_HORIZ_REL, timeout=30)
    assert gcs.set_mode(2, AP_GUIDED) == 0
    assert gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert gcs.command(2, M.MAV_CMD_NAV_TAKEOFF) == 0  # NaN altitude: PILOT_TKOFF_ALT
    top = gcs.recv("LOCAL_POSITION_NED", 2, lambda m: abs(m.vz) < 0.02 and m.z < -2, timeout=20)
    assert top.z == pytest.approx(-2.2, abs=0.1)
    sim.stop()
