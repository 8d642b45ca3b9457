"""ArduPilot Copter.

Sources matched (ArduPilot ArduCopter/GCS_Mavlink.cpp, mode_guided.cpp, takeoff.cpp, autotest):

- Modes: ``custom_mode`` is the Copter mode number (GUIDED 4, LOITER 5, LAND 9, ...).
- Readiness: EKF_STATUS_REPORT flags as autotest's ``wait_ekf_happy`` without absolute
  position (GPS-denied): ATTITUDE, VELOCITY_HORIZ, VELOCITY_VERT, POS_HORIZ_REL and
  PRED_POS_HORIZ_REL set; CONST_POS_MODE and ACCEL_ERROR clear. EKF_STATUS_REPORT rides the
  EXTRA3 stream, which may be off on a link, so the bridge asks for it when none came yet.
- EKF origin: without GPS the EKF must be given an origin by SET_GPS_GLOBAL_ORIGIN before it
  navigates (ardupilot.org "Setting Home and/or EKF origin"); ArduPilot echoes
  GPS_GLOBAL_ORIGIN. That is :meth:`Vehicle.set_ekf_origin`, for the GCS to call with the
  building's location before :meth:`arm`; the bridge does not invent an origin.
- Mode change: MAV_CMD_DO_SET_MODE p1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2 = 4 (GUIDED).
- Arm: MAV_CMD_COMPONENT_ARM_DISARM p1 = 1 (refusals come as FAILED plus "PreArm:" text).
- Takeoff: MAV_CMD_NAV_TAKEOFF, param7 = altitude above the current position in m (Copter
  multiplies by 100 and calls ``do_user_takeoff``, FAILED when not armed / not landed). It must
  follow arming within DISARM_DELAY (10 s), else the copter disarms itself.
- Velocity control: SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED, type_mask 3527, in
  GUIDED; the copter stops after GUID_TIMEOUT (3 s) without one, so at least 2 / 3 s per setpoint
  — the fleet streamer's rate is far above that.
- Land: MAV_CMD_NAV_LAND switches to LAND; the copter disarms about 2 s after touchdown.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from ..errors import VehicleStateError
from .base import Autopilot, register

if TYPE_CHECKING:
    from ..vehicle import Vehicle

COPTER_MODES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
    28: "TURTLE",
}
GUIDED = 4
GUID_TIMEOUT_S = 3.0
DISARM_DELAY_S = 10.0


@register(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
class ArduPilot(Autopilot):
    flavor: ClassVar[str] = "ardupilot"
    min_setpoint_rate_hz: ClassVar[float] = 2.0 / GUID_TIMEOUT_S
    # AP_Proximity never sends OBSTACLE_DISTANCE: its sectors go out as DISTANCE_SENSOR
    # (GCS_MAVLINK::send_proximity), all of them at the DISTANCE_SENSOR rate.
    obstacle_message: ClassVar[str] = "DISTANCE_SENSOR"
    # Its EKF's readiness; SRx_EXTRA3, which carries it, is 0 on a SITL's SERIAL0.
    preflight_rates: ClassVar[dict[str, float]] = {"EKF_STATUS_REPORT": 2.0}
    # CRITICAL is any failsafe flag, RC and GCS link loss included, armed or not
    # (GCS_MAVLINK_Copter::vehicle_system_status): no fault of the vehicle itself. A battery
    # failsafe also clears SYS_STATUS's battery health bit.
    fault_states: ClassVar[frozenset[int]] = frozenset({mavlink.MAV_STATE_EMERGENCY})
    obstacle_setup_hint: ClassVar[str] = (
        "configure a proximity sensor (PRX1_TYPE; in SITL 10 measures to the polygon fence: "
        "`python -m sim_vehicle.companion --upload-fence`), or run a companion lidar sending "
        "OBSTACLE_DISTANCE (`python -m sim_vehicle.companion`)"
    )

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        return COPTER_MODES.get(custom_mode, f"MODE_{custom_mode}")

    async def arm(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        if t.estimator_flags is None:  # SRx_EXTRA3 may be 0 on this link: ask for the report
            await vehicle.request_rates({"EKF_STATUS_REPORT": 2})
        await vehicle.wait_until(
            lambda: t.position_valid, self.ready_timeout, "EKF position (EKF_STATUS_REPORT)"
        )
        if t.mode != "GUIDED":
            await vehicle.command_long(
                mavlink.MAV_CMD_DO_SET_MODE,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                GUIDED,
                0,
                0,
                0,
                0,
                0,
            )
            await vehicle.wait_until(lambda: t.mode == "GUIDED", self.mode_timeout, "mode GUIDED")
        await self._arm_command(vehicle)

    async def takeoff(self, vehicle: Vehicle, altitude: float) -> None:
        if not vehicle.telemetry.armed:
            raise VehicleStateError(
                f"vehicle {vehicle.sysid}: takeoff needs armed motors; ArduPilot disarms "
                f"{DISARM_DELAY_S:g} s (DISARM_DELAY) after arming unless it takes off"
            )
        await self._takeoff_command(vehicle, 0, 0, 0, 0, 0, 0, altitude)
        await self._wait_altitude(vehicle, altitude)

    async def start_velocity_control(self, vehicle: Vehicle) -> None:
        vehicle.set_velocity_ned(0.0, 0.0, 0.0)
        vehicle.start_setpoints()
