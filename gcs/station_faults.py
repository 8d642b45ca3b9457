"""Base stations whose vehicle reports a critical battery or a fault (sans-IO).

A landed station's autopilot keeps reporting: SYS_STATUS (``battery_remaining`` %, the battery
sensor's health bit) and HEARTBEAT (``system_status``). A station is retired
(``DeploymentEngine.retire_stations(..., reason)``) and the cover repaired when, for
``persist_s`` of vehicle time, it reports

- ``battery_remaining`` at or below ``min_battery_percent`` (fleet file
  ``station_min_battery_percent``): it will not last, so it is replaced while it still works
  (reason ``battery_critical``);
- the battery sensor present and enabled but unhealthy (``battery_critical``); or
- a HEARTBEAT ``system_status`` that its autopilot uses for a fault (reason
  ``vehicle_fault``; :attr:`vehicle_bridge.autopilots.Autopilot.fault_states`): CRITICAL or
  EMERGENCY on PX4 (it reports CRITICAL only armed, in a failsafe), EMERGENCY alone on
  ArduPilot, whose CRITICAL means any failsafe flag, radio and GCS link loss included
  (``GCS_MAVLINK_Copter::vehicle_system_status``): a landed station with no RC transmitter or
  a lossy uplink still ranges, and its battery failsafe clears the SYS_STATUS battery health
  bit, judged above.

An unknown remaining charge (−1) never counts. The persistence keeps a single bad report (a
voltage sag under load, a bit flipped on the link) from retiring a working station.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

PERSIST_S = 2.0  # a condition must hold this long (vehicle time) to retire
BATTERY_SENSOR = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY


class StationFaults:
    """Watches registered stations' vehicle reports; reports those that must be retired."""

    def __init__(self, min_battery_percent: float, persist_s: float = PERSIST_S) -> None:
        if not (math.isfinite(min_battery_percent) and 0 <= min_battery_percent <= 100):
            raise ValueError(
                f"station battery threshold must be 0..100 %, got {min_battery_percent}"
            )
        self.min_battery_percent = min_battery_percent
        self.persist_s = persist_s
        self.watched: set[int] = set()
        self._since: dict[int, tuple[str, float, dict]] = {}  # sysid -> (reason, since, detail)

    def watch(self, sysid: int) -> None:
        """``sysid`` became a station (a no-op for one watched already)."""
        self.watched.add(int(sysid))

    def forget(self, sysid: int) -> None:
        """``sysid`` is no station any more (retired, or it took off again)."""
        self.watched.discard(int(sysid))
        self._since.pop(int(sysid), None)

    def report(
        self,
        sysid: int,
        t: float,
        *,
        battery_percent: int | None,
        battery_unhealthy: bool,
        vehicle_fault: int | None,
    ) -> None:
        """The vehicle's latest reports at vehicle time ``t``; ``vehicle_fault`` the
        heartbeat's ``system_status`` if its autopilot means a fault by it, else None."""
        sysid = int(sysid)
        if sysid not in self.watched:
            return
        found: tuple[str, dict] | None = None
        # The battery first: a critical one also puts the autopilot in a critical state.
        if battery_unhealthy or (
            battery_percent is not None and 0 <= battery_percent <= self.min_battery_percent
        ):
            found = ("battery_critical", {"battery_percent": battery_percent})
        elif vehicle_fault is not None:
            found = ("vehicle_fault", {"system_status": int(vehicle_fault)})
        if found is None:
            self._since.pop(sysid, None)
            return
        reason, detail = found
        held = self._since.get(sysid)
        if held is None or held[0] != reason:
            self._since[sysid] = (reason, t, detail)
        else:
            self._since[sysid] = (reason, held[1], detail)

    def failing(self, t: float) -> list[tuple[int, str, dict]]:
        """(sysid, reason, detail) of the stations whose condition held ``persist_s`` at
        ``t``; they are no longer watched."""
        found = [
            (sysid, reason, detail)
            for sysid, (reason, since, detail) in self._since.items()
            if t - since >= self.persist_s
        ]
        for sysid, _, _ in found:
            self.forget(sysid)
        return found


def reports_of(sys_status, system_status: int | None, fault_states: frozenset[int]) -> dict:
    """:meth:`StationFaults.report`'s keywords from a SYS_STATUS message (or None), the
    heartbeat's ``system_status`` and the states the vehicle's autopilot means a fault by."""
    fault = system_status if system_status in fault_states else None
    if sys_status is None:
        return {"battery_percent": None, "battery_unhealthy": False, "vehicle_fault": fault}
    monitored = (
        sys_status.onboard_control_sensors_present & sys_status.onboard_control_sensors_enabled
    )
    unhealthy = bool(monitored & BATTERY_SENSOR) and not (
        sys_status.onboard_control_sensors_health & BATTERY_SENSOR
    )
    return {
        "battery_percent": int(sys_status.battery_remaining),
        "battery_unhealthy": unhealthy,
        "vehicle_fault": fault,
    }
