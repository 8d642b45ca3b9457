"""Failsafes, timed in simulated time: offboard loss, GUID_TIMEOUT, GCS heartbeat loss."""

from __future__ import annotations

import math
import signal

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sim_vehicle.helpers import (
    AP_GUIDED,
    AP_LAND,
    PX4_HOLD,
    PX4_LAND,
    PX4_OFFBOARD,
    VELOCITY_MASK_MAVSDK,
)
from tests.util import free_port

M = mavlink
SPEEDUP = 10


def launch(start_sim, open_gcs, flavor: str, heartbeats: bool = True):
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count",
        1,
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
    if heartbeats:
        gcs.start_heartbeats(SPEEDUP)
    return sim, gcs


def px4_airborne(gcs) -> None:
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(1, custom_mode=PX4_HOLD, armed=True)  # takeoff done: Hold


def ap_airborne(gcs) -> None:
    gcs.command(
        1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 500_000
    )  # SR0_EXTRA3 = 0
    gcs.recv("EKF_STATUS_REPORT", 1, lambda m: m.flags & M.EKF_POS_HORIZ_REL, timeout=30)
    assert gcs.set_mode(1, AP_GUIDED) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == M.MAV_RESULT_ACCEPTED
    gcs.recv("LOCAL_POSITION_NED", 1, lambda m: m.z < -1.4, timeout=20)


def sim_time(gcs) -> float:
    return gcs.recv("LOCAL_POSITION_NED", 1).time_boot_ms / 1000


@pytest.mark.timeout(120)
def test_px4_offboard_loss_holds_then_lands(start_sim, open_gcs) -> None:
    sim, gcs = launch(start_sim, open_gcs, "px4")
    px4_airborne(gcs)
    # Without a recent setpoint OFFBOARD is refused.
    assert gcs.set_mode(1, 6) == M.MAV_RESULT_TEMPORARILY_REJECTED

    def setpoint() -> None:
        gcs.velocity(1, -0.5, 0.5, 0.0, VELOCITY_MASK_MAVSDK)

    gcs.stream_setpoints(setpoint, 0.2, 50)
    assert gcs.set_mode(1, 6) == M.MAV_RESULT_ACCEPTED
    seen = gcs.stream_setpoints(setpoint, 0.3, 50)
    modes = [m.custom_mode for m in seen if m.get_type() == "HEARTBEAT"]
    assert modes and set(modes) == {PX4_OFFBOARD}
    stopped_at = sim_time(gcs)
    gcs.wait_heartbeat(1, custom_mode=PX4_HOLD, timeout=10)
    hold_at = sim_time(gcs)
    assert 0.5 <= hold_at - stopped_at <= 2.5  # COM_OF_LOSS_T = 1 s (± message lag)
    gcs.wait_heartbeat(1, custom_mode=PX4_LAND, timeout=10)
    land_at = sim_time(gcs)
    assert 4.0 <= land_at - hold_at <= 6.5  # COM_FAIL_ACT_T = 5 s in Hold first
    gcs.wait_heartbeat(1, armed=False, timeout=20)
    assert any("offboard signal lost" in t for _, t in gcs.statustexts)
    sim.stop()


@pytest.mark.timeout(120)
def test_ardupilot_guid_timeout_stops_the_vehicle(start_sim, open_gcs) -> None:
    sim, gcs = launch(start_sim, open_gcs, "ardupilot")
    ap_airborne(gcs)
    gcs.stream_setpoints(lambda: gcs.velocity(1, -1.0, 0.0, 0.0), 0.3, 50)
    last = sim_time(gcs)
    moving = gcs.recv("LOCAL_POSITION_NED", 1)
    assert moving.vx < -0.8  # still flying the old setpoint
    still = gcs.recv("LOCAL_POSITION_NED", 1, lambda m: abs(m.vx) < 0.05, timeout=10)
    stopped_after = still.time_boot_ms / 1000 - last
    assert 2.5 <= stopped_after <= 5.0, stopped_after  # GUID_TIMEOUT = 3 s, then brake
    hb = gcs.wait_heartbeat(1)
    assert hb.custom_mode == AP_GUIDED and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert gcs.recv("LOCAL_POSITION_NED", 1).z < -1.0  # still airborne, hovering
    sim.stop()


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("flavor", "timeout_s", "land_mode"), [("px4", 10 + 5, PX4_LAND), ("ardupilot", 5, AP_LAND)]
)
def test_gcs_heartbeat_loss_lands(start_sim, open_gcs, flavor, timeout_s, land_mode) -> None:
    sim, gcs = launch(start_sim, open_gcs, flavor)
    px4_airborne(gcs) if flavor == "px4" else ap_airborne(gcs)
    gcs.stop_heartbeats()
    lost_at = sim_time(gcs)
    gcs.wait_heartbeat(1, custom_mode=land_mode, timeout=10)
    landing_at = sim_time(gcs)
    assert timeout_s - 1.0 <= landing_at - lost_at <= timeout_s + 2.0
    gcs.wait_heartbeat(1, armed=False, timeout=20)
    sim.stop()


@pytest.mark.timeout(120)
def test_ardupilot_on_the_floor_reports_critical_while_its_gcs_is_unheard(
    start_sim, open_gcs
) -> None:
    """ArduCopter sets its GCS failsafe flag disarmed on the floor too, and reports CRITICAL
    while it is set: not a fault of the vehicle (gcs.station_faults does not retire on it)."""
    sim, gcs = launch(start_sim, open_gcs, "ardupilot")
    sim_time(gcs)  # its EKF warmed up: it reports a position, and the clock with it
    assert gcs.wait_heartbeat(1).system_status == M.MAV_STATE_STANDBY
    gcs.stop_heartbeats()
    lost_at = sim_time(gcs)
    gcs.recv("HEARTBEAT", 1, lambda m: m.system_status == M.MAV_STATE_CRITICAL, timeout=20)
    assert sim_time(gcs) - lost_at >= 5.0 - 1.0  # FS_GCS_TIMEOUT
    hb = gcs.wait_heartbeat(1)
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    gcs.start_heartbeats(SPEEDUP)
    gcs.recv("HEARTBEAT", 1, lambda m: m.system_status == M.MAV_STATE_STANDBY, timeout=20)
    sim.stop()


@pytest.mark.timeout(120)
def test_no_gcs_failsafe_before_a_gcs_heartbeat_was_seen(start_sim, open_gcs) -> None:
    sim, gcs = launch(start_sim, open_gcs, "ardupilot", heartbeats=False)
    ap_airborne(gcs)
    start = sim_time(gcs)
    while sim_time(gcs) < start + 12:  # well past FS_GCS_TIMEOUT
        pass
    hb = gcs.wait_heartbeat(1)
    assert hb.custom_mode == AP_GUIDED and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    sim.stop()


@pytest.mark.timeout(120)
def test_a_starved_simulator_invents_no_offboard_failsafe(start_sim, open_gcs) -> None:
    """SIGSTOP the simulator for 1.5 s while the ground station streams setpoints on time:
    once it runs again it reads them before its timers move on, slows its clock instead of
    bursting ahead, and no vehicle declares offboard loss (COM_OF_LOSS_T = 1 s)."""
    count = 3
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count", count, "--flavor", "px4", "--scenario", "small",
        "--url", f"udpout:127.0.0.1:{port}",
    )  # fmt: skip
    for sysid in range(1, count + 1):
        gcs.wait_heartbeat(sysid)
    gcs.start_heartbeats(1.0)

    def setpoints() -> None:
        for sysid in range(1, count + 1):
            gcs.velocity(sysid, 0.0, 0.0, 0.0, VELOCITY_MASK_MAVSDK)

    for sysid in range(1, count + 1):
        assert gcs.command(sysid, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert gcs.command(sysid, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    for sysid in range(1, count + 1):
        gcs.wait_heartbeat(sysid, custom_mode=PX4_HOLD, armed=True)
    gcs.stream_setpoints(setpoints, 0.3, 10)
    for sysid in range(1, count + 1):
        assert gcs.set_mode(sysid, 6) == M.MAV_RESULT_ACCEPTED
    gcs.stream_setpoints(setpoints, 1.0, 10)

    sim.proc.send_signal(signal.SIGSTOP)
    try:
        gcs.stream_setpoints(setpoints, 1.5, 10)  # sent on time, waiting in its socket
    finally:
        sim.proc.send_signal(signal.SIGCONT)
    seen = gcs.stream_setpoints(setpoints, 3.0, 10)

    modes = {(m.get_srcSystem(), m.custom_mode) for m in seen if m.get_type() == "HEARTBEAT"}
    assert modes == {(sysid, PX4_OFFBOARD) for sysid in range(1, count + 1)}
    assert not [t for _, t in gcs.statustexts if "Failsafe" in t], gcs.statustexts
    stats = sim.stop()["stats"]
    assert stats["clock_slip_s"] >= 1.2, stats  # the clock slowed by about the stop
    assert stats["slips"] >= 1
