"""Base stations whose vehicle reports a critical battery or a fault (sans-IO).

A landed station's autopilot keeps reporting: SYS_STATUS (``battery_remaining`` %, the battery
sensor's health bit) and HEARTBEAT (``system_status``). A station is retired
(``DeploymentEngine.retire_stations(..., reason)``) and the cover repaired when, for
``persist_s`` of vehicle time, it reports

- ``battery_remaining`` at or below ``min_battery_percent`` (fleet file
  ``station_min_battery_percent``): it will not last, so it is replaced while it still works
  (reason ``battery_critical``);
- the battery sensor present and enabled but unhealthy (``battery_critical``); or
- ``system_status`` CRITICAL or EMERGENCY: its autopilot is in a failsafe or has found a
  fault (reason ``vehicle_fault``).

An unknown remaining charge (−1) never counts. The persistence keeps a single bad report (a
voltage sag under load, a bit flipped on the link) from retiring a working station.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

PERSIST_S = 2.0  # a condition must hold this long (vehicle time) to retire
FAULT_STATES = {mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY}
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
        system_status: int | None,
    ) -> None:
        """The vehicle's latest reports at vehicle time ``t``."""
        sysid = int(sysid)
        if sysid not in self.watched:
            return
        found: tuple[str, dict] | None = None
        # The battery first: a critical one also puts the autopilot in a critical state.
        if battery_unhealthy or (
            battery_percent is not None and 0 <= battery_percent <= self.min_battery_percent
        ):
            found = ("battery_critical", {"battery_percent": battery_percent})
        elif system_status in FAULT_STATES:
            found = ("vehicle_fault", {"system_status": int(system_status)})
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


def reports_of(sys_status, system_status: int | None) -> dict:
    """:meth:`StationFaults.report`'s keywords from a SYS_STATUS message (or None) and the
    heartbeat's ``system_status``."""
    if sys_status is None:
        return {"battery_percent": None, "battery_unhealthy": False, "system_status": system_status}
    monitored = (
        sys_status.onboard_control_sensors_present & sys_status.onboard_control_sensors_enabled
    )
    unhealthy = bool(monitored & BATTERY_SENSOR) and not (
        sys_status.onboard_control_sensors_health & BATTERY_SENSOR
    )
    return {
        "battery_percent": int(sys_status.battery_remaining),
        "battery_unhealthy": unhealthy,
        "system_status": system_status,
    }
