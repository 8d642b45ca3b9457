"""A raw pymavlink client flies an ardupilot-flavor vehicle, as it would ArduPilot SITL."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sim_vehicle.helpers import AP_GUIDED, AP_LAND, VELOCITY_MASK_ARDUPILOT
from tests.util import free_port

M = mavlink

SPEEDUP = 5


@pytest.mark.timeout(180)
def test_guided_arm_takeoff_velocity_land_disarm(start_sim, open_gcs) -> None:
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count",
        1,
        "--flavor",
        "ardupilot",
        "--scenario",
        "small",
        "--url",
        f"udpout:127.0.0.1:{port}",
        "--speedup",
        SPEEDUP,
    )
    assert sim.fleet["vehicles"][0]["url"] == f"udpin:127.0.0.1:{port}"
    hb = gcs.wait_heartbeat(1)
    assert (hb.autopilot, hb.type) == (M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_QUADROTOR)
    assert hb.get_srcComponent() == 1 and hb.custom_mode == 0  # STABILIZE
    gcs.start_heartbeats(SPEEDUP)

    # No position before the EKF has warmed up: arming is refused. Its report is off until
    # asked for, as on SITL's SERIAL0 (SR0_EXTRA3 = 0).
    assert (
        gcs.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 500_000)
        == M.MAV_RESULT_ACCEPTED
    )
    ekf = gcs.recv("EKF_STATUS_REPORT", 1)
    if not ekf.flags & M.EKF_POS_HORIZ_REL:
        assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    gcs.recv("EKF_STATUS_REPORT", 1, lambda m: m.flags & M.EKF_POS_HORIZ_ABS, timeout=30)
    start = gcs.recv("LOCAL_POSITION_NED", 1)
    assert abs(start.x) < 0.01 and abs(start.y) < 0.01  # origin at the start point

    # Takeoff is refused outside GUIDED.
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, 1.5) == M.MAV_RESULT_FAILED
    assert gcs.set_mode(1, AP_GUIDED) == M.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(1, custom_mode=AP_GUIDED, armed=True)
    assert gcs.command(1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 1.5) == 0
    up = gcs.recv("LOCAL_POSITION_NED", 1, lambda m: m.z < -1.4, timeout=20)
    state = gcs.recv("EXTENDED_SYS_STATE", 1)
    assert state.landed_state == M.MAV_LANDED_STATE_IN_AIR

    # Velocity setpoints (type_mask 3527): 1 m/s south, 0.5 m/s east, away from the walls.
    gcs.stream_setpoints(lambda: gcs.velocity(1, -1.0, 0.5, 0.0, VELOCITY_MASK_ARDUPILOT), 1.0, 10)
    moved = gcs.recv("LOCAL_POSITION_NED", 1)
    assert moved.x < up.x - 1.0, "flew north instead of south"
    assert moved.y > up.y + 0.4, "did not fly east"
    assert abs(moved.vx + 1.0) < 0.3 and abs(moved.vy - 0.5) < 0.3

    assert gcs.set_mode(1, AP_LAND) == M.MAV_RESULT_ACCEPTED
    gcs.recv("LOCAL_POSITION_NED", 1, lambda m: m.z > -0.02, timeout=30)
    gcs.wait_heartbeat(1, custom_mode=AP_LAND, armed=False, timeout=30)
    stats = sim.stop()
    vehicle = stats["vehicles"][0]
    assert vehicle["armed"] is False and vehicle["mode"] == "LAND"
    assert vehicle["collisions"] == 0
    assert "sysid" in sim.output()  # the per-vehicle summary table was printed
