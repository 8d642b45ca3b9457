"""sim_vehicle's battery: charge drawn by state, and an injected battery fault as a pymavlink
ground station sees it over real UDP."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs.station_faults import reports_of
from sim_vehicle.battery import Battery
from tests.util import free_port

M = mavlink


def test_battery_draws_by_state_and_fails() -> None:
    battery = Battery()
    battery.update(0.0, flying=False, armed=False)
    battery.update(60.0, flying=True, armed=True)  # a minute at hover current: 12 A
    assert battery.remaining_percent == 87  # 200 mAh of 1500
    assert 16_000 < battery.voltage_mv < 16_800 and battery.current_ca == 1200
    battery.update(3660.0, flying=False, armed=False)  # an hour on the floor: 0.2 A
    assert battery.remaining_percent == 73
    assert not battery.critical
    battery.fail()
    assert battery.remaining_percent == 4 and battery.critical
    assert battery.voltage_mv < 3 * 3600  # a cell gone


def test_sim_vehicle_reports_a_failed_battery_as_its_autopilot_would(start_sim, open_gcs) -> None:
    """``--battery-fault 2@3``: from 3 s of simulated time, vehicle 2's SYS_STATUS says 4 %
    with the battery unhealthy, its HEARTBEAT says CRITICAL, and it says so in STATUSTEXT;
    vehicle 1 is untouched."""
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    start_sim(
        "--count", 2, "--scenario", "small", "--url", f"udpout:127.0.0.1:{port}",
        "--speedup", 5, "--battery-fault", "2@3",
    )  # fmt: skip
    first = gcs.recv("SYS_STATUS", 2, timeout=20)
    assert first.battery_remaining == 100 and first.voltage_battery > 16_000
    text = gcs.recv("STATUSTEXT", 2, lambda m: "Battery critical" in m.text, timeout=30)
    assert text.severity == M.MAV_SEVERITY_CRITICAL
    status = gcs.recv("SYS_STATUS", 2, lambda m: m.battery_remaining < 50, timeout=10)
    assert status.battery_remaining == 4
    assert reports_of(status, None, frozenset())["battery_unhealthy"] is True
    gcs.recv("HEARTBEAT", 2, lambda m: m.system_status == M.MAV_STATE_CRITICAL, timeout=10)
    other = gcs.recv("SYS_STATUS", 1, timeout=10)
    assert (
        other.battery_remaining == 100
        and not reports_of(other, None, frozenset())["battery_unhealthy"]
    )
    beat = gcs.recv("HEARTBEAT", 1, timeout=10)
    assert beat.system_status == M.MAV_STATE_STANDBY
