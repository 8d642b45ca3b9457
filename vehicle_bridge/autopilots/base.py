"""What every autopilot flavor provides: mode names, and the flight sequences the GCS uses."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..errors import UnsupportedAutopilotError

if TYPE_CHECKING:
    from ..vehicle import Vehicle

NAN = math.nan


class Autopilot:
    """One autopilot firmware family. Subclasses register themselves by MAV_AUTOPILOT value.

    The sequences are coroutines taking the :class:`~vehicle_bridge.vehicle.Vehicle`; they
    send commands through it and wait on its telemetry, and they raise
    :class:`~vehicle_bridge.errors.CommandError` or
    :class:`~vehicle_bridge.errors.VehicleTimeoutError` naming the vehicle on failure.
    """

    flavor: ClassVar[str] = "unknown"
    #: Lowest fleet-wide setpoint rate that keeps velocity control alive, Hz.
    min_setpoint_rate_hz: ClassVar[float] = 0.0
    #: Timeouts of the sequences, s.
    ready_timeout: ClassVar[float] = 30.0
    mode_timeout: ClassVar[float] = 5.0
    arm_timeout: ClassVar[float] = 5.0
    takeoff_timeout: ClassVar[float] = 30.0
    #: Fraction of the takeoff altitude that counts as "reached".
    takeoff_altitude_fraction: ClassVar[float] = 0.9
    #: The message the autopilot itself reports obstacle ranges in (the one to ask a rate of).
    obstacle_message: ClassVar[str] = "OBSTACLE_DISTANCE"
    #: Further streams a ground station needs from this autopilot before arming, Hz.
    preflight_rates: ClassVar[dict[str, float]] = {}
    #: What to set up when no obstacle ranges arrive (said by a failed preflight).
    obstacle_setup_hint: ClassVar[str] = (
        "stream OBSTACLE_DISTANCE or DISTANCE_SENSOR from the autopilot, or run a companion "
        "lidar (component 196 or 158) sending OBSTACLE_DISTANCE"
    )

    #: HEARTBEAT ``system_status`` values by which this autopilot reports a fault of its own
    #: (a landed base station with one is retired).
    fault_states: ClassVar[frozenset[int]] = frozenset(
        {mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY}
    )

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        """Human-readable mode name of a HEARTBEAT."""
        return f"custom_{custom_mode}"

    async def arm(self, vehicle: Vehicle) -> None:
        raise self._unsupported(vehicle)

    async def takeoff(self, vehicle: Vehicle, altitude: float) -> None:
        raise self._unsupported(vehicle)

    async def start_velocity_control(self, vehicle: Vehicle) -> None:
        raise self._unsupported(vehicle)

    async def land(self, vehicle: Vehicle) -> None:
        """MAV_CMD_NAV_LAND at the current position (both PX4 and ArduPilot accept it)."""
        await vehicle.command_long(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, NAN, NAN, NAN)
        vehicle.stop_setpoints()

    def _unsupported(self, vehicle: Vehicle) -> UnsupportedAutopilotError:
        return UnsupportedAutopilotError(
            f"vehicle {vehicle.sysid}: no flight sequence for autopilot {self.flavor!r}"
        )

    # Shared steps ---------------------------------------------------------------------------

    async def _arm_command(self, vehicle: Vehicle) -> None:
        await vehicle.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0)
        await vehicle.wait_until(lambda: vehicle.telemetry.armed, self.arm_timeout, "armed")

    async def _takeoff_command(self, vehicle: Vehicle, *params: float) -> None:
        # Marked before the command goes out: a takeoff whose ACK is lost must still be landed.
        vehicle.commanded_airborne = True
        await vehicle.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, *params)

    async def _wait_altitude(self, vehicle: Vehicle, altitude: float) -> None:
        target = altitude * self.takeoff_altitude_fraction
        t = vehicle.telemetry

        def reached() -> bool:
            return (t.altitude or 0.0) >= target

        await vehicle.wait_until(reached, self.takeoff_timeout, f"altitude {target:.2f} m")


class UnknownAutopilot(Autopilot):
    """An autopilot the bridge reads telemetry from but does not fly."""


_REGISTRY: dict[int, type[Autopilot]] = {}


def register(*autopilot_ids: int):
    """Class decorator: the flavor for HEARTBEATs with these MAV_AUTOPILOT values."""

    def decorate(cls: type[Autopilot]) -> type[Autopilot]:
        for autopilot_id in autopilot_ids:
            _REGISTRY[autopilot_id] = cls
        return cls

    return decorate


def autopilot_for(autopilot_id: int) -> Autopilot:
    """The flavor object for a HEARTBEAT.autopilot value."""
    return _REGISTRY.get(autopilot_id, UnknownAutopilot)()
