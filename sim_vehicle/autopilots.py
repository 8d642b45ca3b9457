"""Flavor policy: one :class:`~sim_vehicle.vehicle.Vehicle` subclass per autopilot.

Each class holds what tells PX4 and ArduPilot apart on the wire and in behaviour: mode
numbers, the parameter set (real names, units and meanings), arming rules, takeoff and landing
semantics, and failsafes. Defaults that differ from the real autopilot's are marked
``(sim default)`` with the reason; everything else follows the autopilot's documentation.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar

from sim_vehicle.params import INT8, INT16, INT32, ParamDef
from sim_vehicle.protocol import mavlink
from sim_vehicle.vehicle import (
    LAND_DETECT_S,
    OFFBOARD_FRESH_S,
    Guidance,
    Vehicle,
    as_int,
    finite,
)

if TYPE_CHECKING:
    from sim_vehicle.fleet import Fleet

M = mavlink

# Message id -> default rate in Hz (0: off until requested). The obstacle stream (each
# flavor's ``obstacle_stream``) follows the scenario's sensor spec and is filled in by the fleet.
COMMON_STREAMS: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 5.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 2.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
}


def _version(major: int, minor: int, patch: int) -> int:
    return major << 24 | minor << 16 | patch << 8 | 255  # 255: official release


class Px4Vehicle(Vehicle):
    """PX4 multicopter: Hold/Takeoff/Land/Offboard, commander-style failsafes.

    Modes are ``custom_mode = main << 16 | sub << 24``. DO_SET_MODE needs the custom-mode
    flag in param1 (the armed flag there is ignored, as PX4's commander does). OFFBOARD is
    refused unless a setpoint arrived in the last 0.5 s. Offboard loss (COM_OF_LOSS_T) or GCS
    heartbeat loss (COM_DL_LOSS_T) puts the vehicle in Hold for COM_FAIL_ACT_T, then runs
    COM_OBL_RC_ACT or NAV_DLL_ACT.
    """

    flavor = "px4"
    autopilot_type = M.MAV_AUTOPILOT_PX4
    bytewise_params = True
    software_version = _version(1, 15, 0)
    capabilities = (
        M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    )
    initial_mode = "HOLD"
    hold_mode = "HOLD"
    land_mode = "LAND"
    unknown_mode_result = M.MAV_RESULT_TEMPORARILY_REJECTED
    _main_sub: ClassVar[dict[str, tuple[int, int]]] = {
        "MANUAL": (1, 0),
        "ALTCTL": (2, 0),
        "POSCTL": (3, 0),
        "MISSION": (4, 4),
        "HOLD": (4, 3),
        "TAKEOFF": (4, 2),
        "RTL": (4, 5),
        "LAND": (4, 6),
        "ACRO": (5, 0),
        "OFFBOARD": (6, 0),
        "STABILIZED": (7, 0),
    }
    modes: ClassVar[dict[str, int]] = {n: m << 16 | s << 24 for n, (m, s) in _main_sub.items()}
    # PX4's collision prevention publishes OBSTACLE_DISTANCE (72 sectors) itself.
    obstacle_stream = M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE
    streams: ClassVar[dict[int, float]] = {**COMMON_STREAMS, obstacle_stream: 5.0}
    # COM_OBL_RC_ACT / NAV_DLL_ACT values this simulator can fly.
    OBL_LAND, OBL_HOLD, OBL_DISARM = 4, 5, 7

    def param_defs(self, fleet: Fleet) -> list[ParamDef]:
        v = fleet.spec.vehicle
        return [
            ParamDef(
                "MIS_TAKEOFF_ALT",
                v.takeoff_altitude_m,
                units="m",
                description="Takeoff altitude above home (NaN takeoff altitude)",
                minimum=0,
            ),
            ParamDef(
                "MPC_XY_VEL_MAX",
                v.v_max_m_s,
                units="m/s",
                description="Maximum horizontal velocity",
                minimum=0,
            ),
            ParamDef(
                "MPC_Z_VEL_MAX_UP",
                v.climb_rate_m_s,
                units="m/s",
                description="Maximum ascent velocity",
                minimum=0,
            ),
            ParamDef(
                "MPC_Z_VEL_MAX_DN",
                v.descent_rate_m_s,
                units="m/s",
                description="Maximum descent velocity",
                minimum=0,
            ),
            ParamDef(
                "MPC_TKO_SPEED",
                v.climb_rate_m_s,
                units="m/s",
                description="Takeoff climb rate",
                minimum=0,
            ),
            ParamDef(
                "MPC_LAND_SPEED",
                v.descent_rate_m_s,
                units="m/s",
                description="Landing descent rate",
                minimum=0,
            ),
            ParamDef(
                "COM_OF_LOSS_T",
                1.0,
                units="s",
                description="Offboard setpoint loss timeout",
                minimum=0,
                maximum=60,
            ),
            ParamDef(
                "COM_OBL_RC_ACT",
                4,
                INT32,
                description="Offboard loss action: 4 Land, 5 Hold, 7 Disarm; 0-3 fly as "
                "Land (sim default 4: no RC for Position mode)",
            ),
            ParamDef(
                "COM_FAIL_ACT_T",
                5.0,
                units="s",
                description="Hold this long before a failsafe action",
                minimum=0,
            ),
            ParamDef(
                "COM_DL_LOSS_T",
                10,
                INT32,
                units="s",
                description="GCS heartbeat (datalink) loss timeout",
                minimum=5,
                maximum=300,
            ),
            ParamDef(
                "NAV_DLL_ACT",
                3,
                INT32,
                description="Datalink loss action: 0 off, 1 Hold, 2/3 Land, 5/6 Disarm "
                "(sim default 3 Land; PX4's is 0)",
            ),
            ParamDef(
                "COM_DISARM_LAND",
                2.0,
                units="s",
                description="Auto-disarm this long after landing (<= 0: never)",
            ),
            ParamDef(
                "COM_DISARM_PRFLT",
                10.0,
                units="s",
                description="Auto-disarm if no takeoff this long after arming (<= 0: never)",
            ),
            ParamDef("MAV_SYS_ID", self.sysid, INT32, description="MAVLink system id (reboot)"),
            ParamDef("SYS_HITL", 0, INT32, description="Hardware-in-the-loop (read by MAVSDK)"),
        ]

    def climb_speed(self) -> float:
        return min(self.params["MPC_TKO_SPEED"], self.params["MPC_Z_VEL_MAX_UP"])

    def land_speed(self) -> float:
        return min(self.params["MPC_LAND_SPEED"], self.params["MPC_Z_VEL_MAX_DN"])

    def horizontal_speed(self) -> float:
        return self.params["MPC_XY_VEL_MAX"]

    def mode_from_command(self, base: int, p2: float, p3: float) -> str | None:
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self.mode  # PX4 maps bare base modes onto manual modes; nothing changes
        main, sub = as_int(p2), as_int(p3)
        if main == 4 and sub == 0:
            sub = 4  # AUTO without a sub mode is Mission
        if main != 4:
            sub = 0
        for name, pair in self._main_sub.items():
            if pair == (main, sub):
                return name
        return None

    def mode_from_set_mode(self, base: int, custom: int) -> str | None:
        return self.mode_from_command(base, float(custom >> 16 & 0xFF), float(custom >> 24 & 0xFF))

    def setpoint_fresh(self) -> bool:
        return self.fleet.time - self.last_setpoint_t <= OFFBOARD_FRESH_S

    def request_mode(self, mode: str) -> int:
        on_ground = self.fleet.on_ground(self.index)
        if mode == "OFFBOARD":
            if not self.setpoint_fresh():
                self.text(
                    M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available"
                )
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self.clear_failsafe()
            self.set_mode(mode)
            if self.armed:
                self.fly_last_setpoint()
            return M.MAV_RESULT_ACCEPTED
        if mode == "HOLD":
            self.clear_failsafe()
            self.set_mode(mode)
            if self.armed and not on_ground:
                self.hold()
            elif self.armed:
                self.fleet.control_ground(self.index)
                self.guidance = Guidance.GROUND
            return M.MAV_RESULT_ACCEPTED
        if mode == "TAKEOFF":
            self.clear_failsafe()
            self.set_mode(mode)
            if self.armed:
                self.start_takeoff(self.params["MIS_TAKEOFF_ALT"])
            return M.MAV_RESULT_ACCEPTED
        if mode == "LAND":
            self.clear_failsafe()
            self.set_mode(mode)
            if self.armed:
                self.start_land()
            return M.MAV_RESULT_ACCEPTED
        self.text(M.MAV_SEVERITY_CRITICAL, f"Switching to {mode} is currently not available")
        return M.MAV_RESULT_TEMPORARILY_REJECTED

    def cmd_arm(self, arm: bool, force: bool) -> int:
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if self.mode == "OFFBOARD" and not self.setpoint_fresh() and not force:
                self.text(M.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self.set_armed(True, "command")
            if self.mode == "TAKEOFF":
                self.start_takeoff(self.params["MIS_TAKEOFF_ALT"])
            elif self.mode == "OFFBOARD":
                self.fly_last_setpoint()
            else:
                self.fleet.control_ground(self.index)
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.fleet.on_ground(self.index) and not force:
            self.text(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self.set_armed(False, "command")
        return M.MAV_RESULT_ACCEPTED

    def cmd_takeoff(self, p: list[float]) -> int:
        alt = p[6] - self.fleet.home_amsl_m if finite(p[6]) else self.params["MIS_TAKEOFF_ALT"]
        if not alt > 0:
            self.text(M.MAV_SEVERITY_CRITICAL, "Takeoff denied: altitude below home")
            return M.MAV_RESULT_DENIED
        self.clear_failsafe()
        self.set_mode("TAKEOFF")
        if self.armed:
            self.start_takeoff(alt)
        else:
            self.takeoff_alt = alt
        return M.MAV_RESULT_ACCEPTED

    def accepts_setpoints(self) -> bool:
        return self.mode == "OFFBOARD" and self.armed

    def on_takeoff_complete(self) -> None:
        self.set_mode("HOLD", "Takeoff complete, holding")
        self.hold()

    def _action(self, code: int) -> None:
        """Run a failsafe action coded as COM_OBL_RC_ACT: 5 Hold, 7 Disarm, anything else Land."""
        if code == self.OBL_HOLD:
            self.set_mode("HOLD")
            self.hold()
        elif code == self.OBL_DISARM and self.fleet.on_ground(self.index):
            self.set_armed(False, "failsafe")
        else:
            self.set_mode("LAND", "Failsafe: landing")
            self.start_land()

    def check_failsafes(self, now: float) -> None:
        if not self.armed:
            return
        if self.mode == "OFFBOARD" and now - self.last_setpoint_t > self.params["COM_OF_LOSS_T"]:
            code = as_int(self.params["COM_OBL_RC_ACT"], self.OBL_LAND)
            self.start_failsafe(
                "offboard signal lost", lambda: self._action(code), self.params["COM_FAIL_ACT_T"]
            )
        self._auto_disarm(now)

    def _auto_disarm(self, now: float) -> None:
        if not self.fleet.on_ground(self.index) or self.guidance == Guidance.TAKEOFF:
            return
        landed = self.landed_for(now)
        after_land = self.params["COM_DISARM_LAND"]
        preflight = self.params["COM_DISARM_PRFLT"]
        if self.took_off and after_land > 0 and landed >= LAND_DETECT_S + after_land:
            self.set_armed(False, "landed")
        elif not self.took_off and preflight > 0 and now - self.armed_at >= preflight:
            self.set_armed(False, "no takeoff")

    def gcs_timeout(self) -> float:
        return self.params["COM_DL_LOSS_T"]

    def on_gcs_lost(self, now: float) -> None:
        code = as_int(self.params["NAV_DLL_ACT"])
        if code == 0:
            self.text(M.MAV_SEVERITY_CRITICAL, "GCS connection lost")
            return
        mapped = {1: self.OBL_HOLD, 5: self.OBL_DISARM, 6: self.OBL_DISARM}.get(code, self.OBL_LAND)
        self.start_failsafe(
            "GCS connection lost", lambda: self._action(mapped), self.params["COM_FAIL_ACT_T"]
        )


class ArduPilotVehicle(Vehicle):
    """ArduCopter: GUIDED/LOITER/LAND/STABILIZE/BRAKE, EKF warm-up, GUID_TIMEOUT.

    Takeoff needs GUIDED and armed. Position and velocity setpoints act in GUIDED once
    airborne; a velocity setpoint older than GUID_TIMEOUT stops the vehicle. The vehicle
    reports no position until its simulated EKF has warmed up (EKF_STATUS_REPORT flags), and
    refuses to arm before. LAND disarms on touchdown; DISARM_DELAY disarms an idle landed
    vehicle. The GCS failsafe watches heartbeats from SYSID_MYGCS.
    """

    flavor = "ardupilot"
    autopilot_type = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise_params = False
    software_version = _version(4, 5, 7)
    capabilities = (
        M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    )
    initial_mode = "STABILIZE"
    hold_mode = "LOITER"
    land_mode = "LAND"
    unknown_mode_result = M.MAV_RESULT_FAILED
    modes: ClassVar[dict[str, int]] = {
        "STABILIZE": 0,
        "ACRO": 1,
        "ALT_HOLD": 2,
        "AUTO": 3,
        "GUIDED": 4,
        "LOITER": 5,
        "RTL": 6,
        "CIRCLE": 7,
        "LAND": 9,
        "POSHOLD": 16,
        "BRAKE": 17,
        "SMART_RTL": 21,
    }
    _flyable: ClassVar[set[str]] = {
        "STABILIZE",
        "ALT_HOLD",
        "GUIDED",
        "LOITER",
        "LAND",
        "POSHOLD",
        "BRAKE",
    }
    _armable: ClassVar[set[str]] = {"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"}
    # AP_Proximity never sends OBSTACLE_DISTANCE: GCS_MAVLINK::send_proximity reports its 8
    # sectors (and the upward distance) as DISTANCE_SENSOR, all at the DISTANCE_SENSOR rate.
    obstacle_stream = M.MAVLINK_MSG_ID_DISTANCE_SENSOR
    streams: ClassVar[dict[int, float]] = {
        **COMMON_STREAMS,
        obstacle_stream: 5.0,
        # Off until asked, as on ArduCopter SITL's SERIAL0 (SR0_EXTRA3 = 0: no report in 120 s
        # until a SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM).
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 0.0,
    }
    EKF_WARMUP_S: ClassVar[float] = 5.0
    # EKF_STATUS_REPORT flags (EKF_STATUS_FLAGS) before and after the warm-up.
    EKF_WARMING = M.EKF_ATTITUDE | M.EKF_VELOCITY_VERT | M.EKF_POS_VERT_ABS | M.EKF_CONST_POS_MODE
    EKF_READY = (
        M.EKF_ATTITUDE
        | M.EKF_VELOCITY_HORIZ
        | M.EKF_VELOCITY_VERT
        | M.EKF_POS_HORIZ_REL
        | M.EKF_POS_HORIZ_ABS
        | M.EKF_POS_VERT_ABS
        | M.EKF_PRED_POS_HORIZ_REL
        | M.EKF_PRED_POS_HORIZ_ABS
    )
    # REQUEST_DATA_STREAM groups (ArduPilot's SRx_ streams) -> messages.
    _data_streams: ClassVar[dict[int, tuple[int, ...]]] = {
        M.MAV_DATA_STREAM_EXTENDED_STATUS: (
            M.MAVLINK_MSG_ID_SYS_STATUS,
            M.MAVLINK_MSG_ID_GPS_RAW_INT,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        ),
        M.MAV_DATA_STREAM_POSITION: (
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        ),
        M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
        M.MAV_DATA_STREAM_EXTRA3: (
            M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
            M.MAVLINK_MSG_ID_DISTANCE_SENSOR,
        ),
    }

    def __init__(self, fleet: Fleet, index: int, sysid: int, key: bytes | None) -> None:
        super().__init__(fleet, index, sysid, key)
        self.ekf_ready_at = fleet.time + self.EKF_WARMUP_S
        self.ekf_announced = False
        self.guided_stopped = False

    def param_defs(self, fleet: Fleet) -> list[ParamDef]:
        v = fleet.spec.vehicle
        return [
            ParamDef(
                "PILOT_TKOFF_ALT",
                round(v.takeoff_altitude_m * 100),
                units="cm",
                description="Takeoff altitude when NAV_TAKEOFF gives none",
                minimum=0,
                maximum=1000,
            ),
            ParamDef(
                "GUID_TIMEOUT",
                3.0,
                units="s",
                description="Guided velocity setpoint timeout: then stop",
                minimum=0.1,
                maximum=5,
            ),
            ParamDef(
                "FS_GCS_ENABLE",
                5,
                INT8,
                description="GCS failsafe: 0 off, 1/3/4/5/6/7 Land (sim default 5: Land; "
                "no GPS for RTL)",
                minimum=0,
                maximum=7,
            ),
            ParamDef(
                "FS_GCS_TIMEOUT",
                5.0,
                units="s",
                description="GCS heartbeat loss timeout",
                minimum=2,
                maximum=120,
            ),
            ParamDef(
                "WPNAV_SPEED",
                round(v.v_max_m_s * 100),
                units="cm/s",
                description="Horizontal speed limit",
                minimum=10,
                maximum=2000,
            ),
            ParamDef(
                "WPNAV_SPEED_UP",
                round(v.climb_rate_m_s * 100),
                units="cm/s",
                description="Climb speed limit (takeoff)",
                minimum=10,
                maximum=1000,
            ),
            ParamDef(
                "WPNAV_SPEED_DN",
                round(v.descent_rate_m_s * 100),
                units="cm/s",
                description="Descent speed limit",
                minimum=10,
                maximum=500,
            ),
            ParamDef(
                "LAND_SPEED",
                round(v.descent_rate_m_s * 100),
                INT16,
                units="cm/s",
                description="Final landing descent rate",
                minimum=30,
                maximum=200,
            ),
            ParamDef(
                "DISARM_DELAY",
                10,
                INT8,
                units="s",
                description="Disarm an idle landed vehicle after this (0: never)",
                minimum=0,
                maximum=127,
            ),
            ParamDef("SYSID_THISMAV", self.sysid, INT16, description="MAVLink system id"),
            ParamDef(
                "SYSID_MYGCS",
                255,
                INT16,
                description="Ground station system id watched by the GCS failsafe",
                minimum=1,
                maximum=255,
            ),
        ]

    def climb_speed(self) -> float:
        return self.params["WPNAV_SPEED_UP"] / 100

    def land_speed(self) -> float:
        return self.params["LAND_SPEED"] / 100

    def horizontal_speed(self) -> float:
        return self.params["WPNAV_SPEED"] / 100

    def is_gcs_heartbeat(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.get_srcSystem() == int(self.params["SYSID_MYGCS"])

    def position_valid(self, now: float) -> bool:
        return now >= self.ekf_ready_at

    def mode_from_command(self, base: int, p2: float, p3: float) -> str | None:
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        number = as_int(p2, -1)
        for name, value in self.modes.items():
            if value == number:
                return name
        return None

    def ack_set_mode(self, result: int, msg: mavlink.MAVLink_message) -> None:
        self.send(
            M.MAVLink_command_ack_message(
                M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def request_mode(self, mode: str) -> int:
        if mode not in self._flyable:
            self.text(M.MAV_SEVERITY_WARNING, f"Flight mode change failed: {mode}")
            return M.MAV_RESULT_FAILED
        if mode != "STABILIZE" and not self.position_valid(self.fleet.time):
            self.text(M.MAV_SEVERITY_WARNING, f"Flight mode change failed: {mode} needs position")
            return M.MAV_RESULT_FAILED
        self.clear_failsafe()
        self.set_mode(mode)
        if mode == "LAND":
            if self.armed:
                self.start_land()
        elif self.armed and not self.fleet.on_ground(self.index):
            self.hold()
        return M.MAV_RESULT_ACCEPTED

    def cmd_arm(self, arm: bool, force: bool) -> int:
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not force and not self.position_valid(self.fleet.time):
                self.text(M.MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
                return M.MAV_RESULT_FAILED
            if not force and self.mode not in self._armable:
                self.text(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")
                return M.MAV_RESULT_FAILED
            self.set_armed(True, "command")
            self.fleet.control_ground(self.index)
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.fleet.on_ground(self.index) and not force:
            self.text(M.MAV_SEVERITY_CRITICAL, "Disarm: not landed")
            return M.MAV_RESULT_FAILED
        self.set_armed(False, "command")
        return M.MAV_RESULT_ACCEPTED

    def cmd_takeoff(self, p: list[float]) -> int:
        if self.mode != "GUIDED" or not self.armed:
            self.text(M.MAV_SEVERITY_WARNING, "Takeoff needs GUIDED mode and armed motors")
            return M.MAV_RESULT_FAILED
        if not self.fleet.on_ground(self.index):
            return M.MAV_RESULT_FAILED  # can't take off again
        alt = p[6] if finite(p[6]) and p[6] > 0 else self.params["PILOT_TKOFF_ALT"] / 100
        if not alt > 0:
            return M.MAV_RESULT_FAILED
        self.start_takeoff(alt)
        return M.MAV_RESULT_ACCEPTED

    def accepts_setpoints(self) -> bool:
        # On the ground GUIDED ignores targets until a takeoff has lifted it off.
        return self.mode == "GUIDED" and self.armed and not self.fleet.on_ground(self.index)

    def on_takeoff_complete(self) -> None:
        self.hold()  # GUIDED holds at the takeoff altitude until told otherwise

    def on_landed(self, now: float) -> None:
        if self.armed and self.mode == "LAND":
            self.set_armed(False, "landed")

    def check_failsafes(self, now: float) -> None:
        if not self.ekf_announced and self.position_valid(now):
            self.ekf_announced = True
            self.text(M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using external nav data")
            self.text(M.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        if not self.armed:
            return
        if (
            self.mode == "GUIDED"
            and self.guidance == Guidance.EXTERNAL
            and self.setpoint_is_velocity
            and now - self.last_setpoint_t > self.params["GUID_TIMEOUT"]
        ):
            self.hold()
            self.text(M.MAV_SEVERITY_INFO, "Guided: velocity timeout, stopping")
        delay = self.params["DISARM_DELAY"]
        if (
            delay > 0
            and self.fleet.on_ground(self.index)
            and self.guidance != Guidance.TAKEOFF
            and self.ground_since is not None
            and now - max(self.armed_at, self.ground_since) >= delay
        ):
            self.set_armed(False, "auto disarm")

    def gcs_timeout(self) -> float:
        return self.params["FS_GCS_TIMEOUT"] if self.params["FS_GCS_ENABLE"] else math.inf

    def reports_critical(self, now: float) -> bool:
        # Any failsafe flag, armed or not (GCS_MAVLINK_Copter::vehicle_system_status); the GCS
        # one (Copter::failsafe_gcs_check) is set while SYSID_MYGCS is unheard, landed too.
        return self.gcs_unheard(now) or super().reports_critical(now)

    def on_gcs_lost(self, now: float) -> None:
        def land() -> None:
            if self.fleet.on_ground(self.index):
                self.set_armed(False, "GCS failsafe")
            else:
                self.set_mode("LAND")
                self.start_land()

        self.start_failsafe("GCS", land, 0.0)

    def interval_refused(self, msgid: int) -> int:
        # GCS_MAVLINK::set_mavlink_message_id_interval: a message ArduPilot cannot schedule (no
        # ap_message, e.g. OBSTACLE_DISTANCE) gets this text, and set_message_interval FAILED.
        self.text(M.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msgid})")
        return M.MAV_RESULT_FAILED

    def _on_request_data_stream(self, msg: mavlink.MAVLink_message) -> None:
        groups = (
            list(self._data_streams)
            if msg.req_stream_id == M.MAV_DATA_STREAM_ALL
            else [msg.req_stream_id]
        )
        rate = msg.req_message_rate if msg.start_stop else 0
        interval = 1.0 / rate if rate > 0 else math.inf
        for g in groups:
            for msgid in self._data_streams.get(g, ()):
                self.fleet.set_interval(self.index, msgid, interval)


FLAVORS: dict[str, type[Vehicle]] = {"px4": Px4Vehicle, "ardupilot": ArduPilotVehicle}
