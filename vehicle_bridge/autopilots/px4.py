"""PX4 multicopters.

Sources matched (PX4-Autopilot, MAVSDK):

- Modes: ``custom_mode = main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h). Main modes
  MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5, OFFBOARD 6, STABILIZED 7; AUTO sub-modes READY 1,
  TAKEOFF 2, LOITER 3, MISSION 4, RTL 5, LAND 6, FOLLOW_TARGET 8, PRECLAND 9.
- Heartbeat base_mode always carries MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; SAFETY_ARMED (128) is
  the armed state.
- Arming: MAV_CMD_COMPONENT_ARM_DISARM p1 = 1. PX4 runs its own preflight checks and answers
  DENIED/TEMPORARILY_REJECTED; the bridge first waits for a local position sample (asking for
  LOCAL_POSITION_NED if none came yet), which the deployment law needs anyway.
- Takeoff (commander: NAV_TAKEOFF → AUTO_TAKEOFF, TEMPORARILY_REJECTED when not possible). As
  MAVSDK's ``takeoff_async_px4`` does, the altitude goes in parameter MIS_TAKEOFF_ALT
  (PARAM_SET, confirmed by PARAM_VALUE) and NAV_TAKEOFF carries NaN params, since PX4's param7
  is AMSL. Once the altitude is reached PX4 holds (AUTO.LOITER).
- Offboard (commander DO_SET_MODE, MAVSDK ``offboard.start()``): setpoints must already be
  streaming (PX4 wants > 2 Hz and drops out after COM_OF_LOSS_T without them), then
  DO_SET_MODE p1 = CUSTOM_MODE_ENABLED | SAFETY_ARMED (129), p2 = 6.
- Land: MAV_CMD_NAV_LAND → AUTO.LAND; PX4 disarms after touchdown (COM_DISARM_LAND).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .base import NAN, Autopilot, register

if TYPE_CHECKING:
    from ..vehicle import Vehicle

MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
    9: "SIMPLE",
    10: "TERMINATION",
}
AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
}
MAIN_MODE_AUTO = 4
MAIN_MODE_OFFBOARD = 6
TAKEOFF_ALTITUDE_PARAM = "MIS_TAKEOFF_ALT"


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


@register(mavlink.MAV_AUTOPILOT_PX4)
class PX4(Autopilot):
    flavor: ClassVar[str] = "px4"
    min_setpoint_rate_hz: ClassVar[float] = 4.0  # twice PX4's documented 2 Hz minimum
    obstacle_setup_hint: ClassVar[str] = (
        "enable collision prevention (CP_DIST > 0 with a distance sensor) so PX4 streams "
        "OBSTACLE_DISTANCE, or run a companion lidar sending it (`python -m sim_vehicle.companion`)"
    )
    offboard_warmup_s: ClassVar[float] = 0.5  # stream this long before asking for OFFBOARD

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        main_mode = (custom_mode >> 16) & 0xFF
        sub_mode = (custom_mode >> 24) & 0xFF
        name = MAIN_MODES.get(main_mode)
        if name is None:
            return f"PX4_{main_mode}_{sub_mode}"
        if main_mode == MAIN_MODE_AUTO:
            return f"AUTO.{AUTO_SUB_MODES.get(sub_mode, str(sub_mode))}"
        return name

    async def arm(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        if t.position_ned is None:  # not every PX4 link mode streams it: ask for it
            await vehicle.request_rates({"LOCAL_POSITION_NED": 10})
        await vehicle.wait_until(
            lambda: t.position_ned is not None, self.ready_timeout, "a local position"
        )
        await self._arm_command(vehicle)

    async def takeoff(self, vehicle: Vehicle, altitude: float) -> None:
        await vehicle.set_param(TAKEOFF_ALTITUDE_PARAM, altitude)
        await self._takeoff_command(vehicle, NAN, NAN, NAN, NAN, NAN, NAN, NAN)
        await self._wait_altitude(vehicle, altitude)

    async def start_velocity_control(self, vehicle: Vehicle) -> None:
        vehicle.set_velocity_ned(0.0, 0.0, 0.0)
        vehicle.start_setpoints()
        await vehicle.wait_setpoints_streamed(self.offboard_warmup_s)
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        await vehicle.command_long(
            mavlink.MAV_CMD_DO_SET_MODE, base_mode, MAIN_MODE_OFFBOARD, 0, 0, 0, 0, 0
        )
        await vehicle.wait_until(
            lambda: vehicle.telemetry.mode == "OFFBOARD", self.mode_timeout, "mode OFFBOARD"
        )
