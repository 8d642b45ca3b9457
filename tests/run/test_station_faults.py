"""Station loss by a vehicle's own reports: the GCS's battery and fault rule."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.station_faults import StationFaults, reports_of
from vehicle_bridge.autopilots.ardupilot import ArduPilot
from vehicle_bridge.autopilots.px4 import PX4

M = mavlink
OK = {"battery_percent": 80, "battery_unhealthy": False, "vehicle_fault": None}


def test_a_critical_battery_held_for_the_persistence_retires_once() -> None:
    faults = StationFaults(15.0)
    faults.watch(4)
    faults.report(4, 0.0, **OK)
    assert faults.failing(0.0) == []
    low = OK | {"battery_percent": 12}
    faults.report(4, 1.0, **low)
    faults.report(4, 2.5, **low)
    assert faults.failing(2.5) == []  # 1.5 s < 2 s
    faults.report(4, 3.0, **low)
    assert faults.failing(3.0) == [(4, "battery_critical", {"battery_percent": 12})]
    faults.report(4, 4.0, **low)
    assert faults.failing(10.0) == []  # reported once: no longer watched


def test_one_bad_report_retires_no_one() -> None:
    """A sag under load (one low report) or a fault state that clears is no reason."""
    faults = StationFaults(15.0)
    faults.watch(2)
    faults.report(2, 0.0, **OK | {"battery_percent": 5})
    faults.report(2, 1.0, **OK)
    faults.report(2, 1.5, **OK | {"vehicle_fault": M.MAV_STATE_CRITICAL})
    faults.report(2, 2.5, **OK)
    assert faults.failing(5.0) == []


@pytest.mark.parametrize(
    ("report", "reason"),
    [
        ({"battery_unhealthy": True}, "battery_critical"),
        ({"vehicle_fault": M.MAV_STATE_EMERGENCY}, "vehicle_fault"),
        ({"vehicle_fault": M.MAV_STATE_CRITICAL, "battery_percent": 4}, "battery_critical"),
    ],
)
def test_fault_reasons(report: dict, reason: str) -> None:
    faults = StationFaults(15.0)
    faults.watch(9)
    for t in (0.0, 1.0, 2.0):
        faults.report(9, t, **OK | report)
    ((sysid, found, _),) = faults.failing(2.0)
    assert (sysid, found) == (9, reason)


def test_unknown_charge_and_unwatched_vehicles_never_count() -> None:
    faults = StationFaults(15.0)
    faults.watch(1)
    for t in (0.0, 1.0, 2.0, 3.0):
        faults.report(1, t, **OK | {"battery_percent": -1})  # -1: not reported
        faults.report(5, t, **OK | {"battery_percent": 1})  # no station
    assert faults.failing(3.0) == []
    with pytest.raises(ValueError, match=r"0\.\.100"):
        StationFaults(float("nan"))


def test_reports_of_reads_the_battery_health_bit() -> None:
    bit = M.MAV_SYS_STATUS_SENSOR_BATTERY
    msg = M.MAVLink_sys_status_message(bit, bit, 0, 100, 15000, 20, 60, 0, 0, 0, 0, 0, 0)
    faults = PX4.fault_states
    assert reports_of(msg, M.MAV_STATE_STANDBY, faults) == {
        "battery_percent": 60,
        "battery_unhealthy": True,
        "vehicle_fault": None,
    }
    unmonitored = M.MAVLink_sys_status_message(0, 0, 0, 100, 15000, 20, 60, 0, 0, 0, 0, 0, 0)
    assert reports_of(unmonitored, None, faults)["battery_unhealthy"] is False
    assert reports_of(None, None, faults)["battery_percent"] is None


def test_ardupilot_critical_is_a_failsafe_flag_not_a_fault() -> None:
    """ArduCopter reports CRITICAL for any failsafe flag, RC or GCS link loss included, landed
    and disarmed too: a station with no RC transmitter on must not be retired for it. PX4
    reports CRITICAL only armed, in a failsafe; EMERGENCY is a fault on both."""
    healthy = M.MAV_SYS_STATUS_SENSOR_BATTERY
    msg = M.MAVLink_sys_status_message(
        healthy, healthy, healthy, 100, 15000, 20, 60, 0, 0, 0, 0, 0, 0
    )
    critical = M.MAV_STATE_CRITICAL
    assert reports_of(msg, critical, ArduPilot.fault_states)["vehicle_fault"] is None
    assert reports_of(msg, critical, PX4.fault_states)["vehicle_fault"] == critical
    for autopilot in (ArduPilot, PX4):
        assert reports_of(msg, M.MAV_STATE_EMERGENCY, autopilot.fault_states)["vehicle_fault"]
    faults = StationFaults(15.0)
    faults.watch(3)
    for t in (0.0, 1.0, 2.0, 3.0):
        faults.report(3, t, **reports_of(msg, critical, ArduPilot.fault_states))
    assert faults.failing(3.0) == []
