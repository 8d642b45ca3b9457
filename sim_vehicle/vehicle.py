"""One simulated multicopter's MAVLink behaviour: a sans-IO state machine.

A :class:`Vehicle` takes decoded messages and the simulated time and answers by appending
packed bytes to its fleet's outbox. It never moves itself: it tells the :class:`~sim_vehicle.
fleet.Fleet` what to track (hold here, climb to h, descend, follow this velocity), and the
fleet integrates all vehicles at once. Flavor differences (modes, failsafes, parameters,
arming rules) live in one subclass per autopilot (:mod:`sim_vehicle.autopilots`).

Frames: the vehicle speaks its own local NED frame (origin at its start point); the fleet
holds scenario-frame ENU truth. ``north = y − y0``, ``east = x − x0``, ``down = −z``.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from sim_vehicle.battery import Battery
from sim_vehicle.params import ParamDef, ParamTable
from sim_vehicle.protocol import Encoder, FieldLayout, mavlink

if TYPE_CHECKING:
    from sim_vehicle.fleet import Fleet

log = logging.getLogger(__name__)
M = mavlink
FORCE_MAGIC = 21196.0
OFFBOARD_FRESH_S = 0.5
LAND_DETECT_S = 1.0

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK).
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
IGNORE_YAW = 1 << 10

# Sensors reported present, enabled and healthy in SYS_STATUS. MAVSDK's health_all_ok needs
# gyro, accel and mag bits, GPS for global position (local position accepts GPS, optical
# flow or vision) and a HOME_POSITION; PREARM_CHECK tells it the vehicle is armable.
SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | M.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_PREARM_CHECK
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
)
POSITION_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | M.MAV_SYS_STATUS_PREARM_CHECK
)


class Guidance(enum.IntEnum):
    """What the vehicle's controller is doing, whatever the flavor calls its mode."""

    GROUND = 0  # on the ground, motors off or idling
    HOLD = 1  # hold the position where the hold began
    TAKEOFF = 2  # climb to the takeoff altitude above the start point
    LAND = 3  # descend at the landing speed, holding x, y
    EXTERNAL = 4  # follow the latest setpoint (OFFBOARD / GUIDED)


def finite(x: float) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def as_int(x: float, default: int = 0) -> int:
    return int(x) if finite(x) else default


class Vehicle:
    """The flavor-independent core; subclasses set the flavor's policy hooks."""

    flavor: ClassVar[str] = ""
    autopilot_type: ClassVar[int] = M.MAV_AUTOPILOT_GENERIC
    capabilities: ClassVar[int] = 0
    initial_mode: ClassVar[str] = ""
    # name -> custom_mode value, for the modes this flavor knows.
    modes: ClassVar[dict[str, int]] = {}
    # Message id -> default rate (Hz) of the telemetry this flavor streams.
    streams: ClassVar[dict[int, float]] = {}
    # The message the autopilot reports obstacle ranges in (at the scenario's sensor rate).
    obstacle_stream: ClassVar[int] = M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE

    def __init__(self, fleet: Fleet, index: int, sysid: int, key: bytes | None) -> None:
        self.fleet = fleet
        self.index = index
        self.sysid = sysid
        self.encoder = Encoder(sysid, 1, key, link_id=index % 256)
        self.params = ParamTable(self.param_defs(fleet), bytewise=self.bytewise_params)
        self.mode = self.initial_mode
        self.guidance = Guidance.GROUND
        self.armed = False
        self.armed_at = 0.0
        self.took_off = False
        self.takeoff_alt = 0.0
        self.ground_since: float | None = 0.0
        self.last_setpoint_t = -math.inf
        self.setpoint_is_velocity = False
        self.setpoint_active = False
        self.last_setpoint: tuple[np.ndarray | None, np.ndarray, float | None] | None = None
        self.gcs_seen = False
        self.last_gcs_t = -math.inf
        self.gcs_lost = False
        self.failsafe: str | None = None
        self.battery = Battery()
        self.failsafe_action: tuple[float, Callable[[], None]] | None = None
        self._last_text: dict[str, float] = {}
        # Counters for the summary.
        self.rx = 0
        self.errors = 0
        self.commands = 0
        self.setpoints = 0
        self.setpoints_rejected = 0
        self.collisions = 0
        self.dropped_unsigned = 0
        self.dropped_bad_signature = 0
        self.events: list[str] = []

    # ----- flavor hooks (overridden per autopilot) -----------------------------------------
    bytewise_params: ClassVar[bool] = True

    def param_defs(self, fleet: Fleet) -> list[ParamDef]:
        return []

    def is_gcs_heartbeat(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.type == M.MAV_TYPE_GCS

    def mode_from_command(self, base: int, p2: float, p3: float) -> str | None:
        return None

    def cmd_arm(self, arm: bool, force: bool) -> int:
        raise NotImplementedError

    def cmd_takeoff(self, p: list[float]) -> int:
        raise NotImplementedError

    def cmd_land(self) -> int:
        return self.request_mode(self.land_mode)

    def request_mode(self, mode: str) -> int:
        raise NotImplementedError

    def accepts_setpoints(self) -> bool:
        raise NotImplementedError

    def check_failsafes(self, now: float) -> None:
        pass

    def on_takeoff_complete(self) -> None:
        pass

    def on_landed(self, now: float) -> None:
        pass

    def position_valid(self, now: float) -> bool:
        return True

    def extra_telemetry(self, now: float) -> None:
        pass

    land_mode: ClassVar[str] = "LAND"
    hold_mode: ClassVar[str] = "HOLD"

    # ----- mode and arming plumbing ----------------------------------------------------------
    def base_mode(self) -> int:
        flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.guidance in (Guidance.EXTERNAL, Guidance.HOLD, Guidance.TAKEOFF, Guidance.LAND):
            flags |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def set_mode(self, mode: str, reason: str = "") -> None:
        if mode != self.mode:
            self.mode = mode
            if reason:
                self.text(M.MAV_SEVERITY_INFO, reason)
            self.send_heartbeat()

    def set_armed(self, armed: bool, reason: str) -> None:
        if armed == self.armed:
            return
        now = self.fleet.time
        self.armed = armed
        self.fleet.motors[self.index] = armed
        if armed:
            self.armed_at = now
            self.took_off = False
        else:
            self.guidance = Guidance.GROUND
            self.setpoint_active = False
            self.clear_failsafe()
        self.events.append(f"{now:.2f}s {'armed' if armed else 'disarmed'}: {reason}")
        self.text(M.MAV_SEVERITY_INFO, f"{'Armed' if armed else 'Disarmed'}: {reason}")
        self.send_heartbeat()

    def hold(self) -> None:
        self.guidance = Guidance.HOLD if self.armed else Guidance.GROUND
        self.setpoint_active = False
        self.fleet.control_hold(self.index)

    def start_takeoff(self, alt: float) -> None:
        self.takeoff_alt = alt
        self.guidance = Guidance.TAKEOFF
        self.took_off = True
        self.fleet.control_takeoff(self.index, alt, self.climb_speed())

    def start_land(self) -> None:
        self.guidance = Guidance.LAND if self.armed else Guidance.GROUND
        self.setpoint_active = False
        self.fleet.control_land(self.index, self.land_speed())

    def climb_speed(self) -> float:
        return self.fleet.spec.vehicle.climb_rate_m_s

    def land_speed(self) -> float:
        return self.fleet.spec.vehicle.descent_rate_m_s

    def horizontal_speed(self) -> float:
        return self.fleet.spec.vehicle.v_max_m_s

    def start_failsafe(self, name: str, action: Callable[[], None], delay: float) -> None:
        """Enter a failsafe: hold now (when flying), run ``action`` after ``delay`` s."""
        if self.failsafe == name:
            return
        now = self.fleet.time
        self.failsafe = name
        self.events.append(f"{now:.2f}s failsafe: {name}")
        self.text(M.MAV_SEVERITY_CRITICAL, f"Failsafe: {name}")
        if delay > 0 and not self.fleet.on_ground(self.index):
            self.set_mode(self.hold_mode)
            self.hold()
            self.failsafe_action = (now + delay, action)
        else:
            self.failsafe_action = None
            action()

    def clear_failsafe(self) -> None:
        self.failsafe = None
        self.failsafe_action = None

    # ----- outgoing -------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.fleet.outbox.append((self.index, self.encoder.pack(msg)))

    def send_fields(self, layout: FieldLayout, args: list[object]) -> None:
        """Send the message of ``layout``'s type with constructor arguments ``args``."""
        self.fleet.outbox.append((self.index, self.encoder.pack_fields(layout, args)))

    def text(self, severity: int, text: str) -> None:
        """STATUSTEXT, at most once a second for the same text."""
        now = self.fleet.time
        if now - self._last_text.get(text, -math.inf) < 1.0:
            return
        self._last_text[text] = now
        self.send(M.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))

    def reports_critical(self, now: float) -> bool:
        """HEARTBEAT system_status CRITICAL: a failsafe under way, or a critical battery."""
        return self.failsafe is not None or self.battery.critical

    def send_heartbeat(self) -> None:
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.reports_critical(self.fleet.time):
            status = M.MAV_STATE_CRITICAL
        self.send(
            M.MAVLink_heartbeat_message(
                M.MAV_TYPE_QUADROTOR,
                self.autopilot_type,
                self.base_mode(),
                self.modes[self.mode],
                status,
                3,
            )
        )

    def send_sys_status(self) -> None:
        now = self.fleet.time
        ok = self.position_valid(now)
        health = SENSORS if ok else SENSORS & ~POSITION_SENSORS
        battery = self.battery
        battery.update(now, not self.fleet.on_ground(self.index), self.armed)
        if battery.critical:
            health &= ~M.MAV_SYS_STATUS_SENSOR_BATTERY
        self.send(
            M.MAVLink_sys_status_message(
                SENSORS,
                SENSORS,
                health,
                100,
                battery.voltage_mv,
                battery.current_ca,
                battery.remaining_percent,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )

    def fail_battery(self) -> None:
        """A battery fault (``--battery-fault``): reported critical from now on."""
        self.battery.fail()
        self.events.append(f"{self.fleet.time:.2f}s battery fault")
        self.text(M.MAV_SEVERITY_CRITICAL, "Battery critical: failure detected")

    def landed_state(self) -> int:
        on_ground = self.fleet.on_ground(self.index)
        if self.guidance == Guidance.TAKEOFF:
            return M.MAV_LANDED_STATE_TAKEOFF
        if not self.armed or (on_ground and self.guidance != Guidance.EXTERNAL):
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.guidance == Guidance.LAND:
            return M.MAV_LANDED_STATE_LANDING
        if on_ground:
            return M.MAV_LANDED_STATE_ON_GROUND
        return M.MAV_LANDED_STATE_IN_AIR

    def send_extended_sys_state(self) -> None:
        self.send(
            M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        )

    def send_home_position(self) -> None:
        f = self.fleet
        lat, lon = f.geodetic(f.origin[self.index : self.index + 1])
        self.send(
            M.MAVLink_home_position_message(
                int(lat[0] * 1e7),
                int(lon[0] * 1e7),
                int(f.home_amsl_m * 1000),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(f.time * 1e6),
            )
        )

    def send_autopilot_version(self) -> None:
        self.send(
            M.MAVLink_autopilot_version_message(
                self.capabilities,
                self.software_version,
                0,
                0,
                0,
                b"\x00" * 8,
                b"\x00" * 8,
                b"\x00" * 8,
                0,
                0,
                0x46460000 + self.sysid,
                b"\x00" * 18,
            )
        )

    software_version: ClassVar[int] = 0

    def send_protocol_version(self) -> None:
        self.send(M.MAVLink_protocol_version_message(200, 100, 200, b"\x00" * 8, b"\x00" * 8))

    def send_param(self, i: int) -> None:
        self.send(self.params.value_message(i))

    # ----- incoming -------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message) -> None:
        """React to one message addressed to this vehicle (or broadcast)."""
        self.rx += 1
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return
        try:
            handler(self, msg)
        except Exception as exc:  # a malformed field must not take the simulator down
            self.errors += 1
            log.warning("vehicle %d: %s handling failed: %r", self.sysid, msg.get_type(), exc)

    def _on_heartbeat(self, msg: mavlink.MAVLink_message) -> None:
        if self.is_gcs_heartbeat(msg):
            self.gcs_seen = True
            self.last_gcs_t = self.fleet.time
            if self.gcs_lost:
                self.gcs_lost = False
                self.text(M.MAV_SEVERITY_INFO, "GCS connection regained")

    def _on_command_long(self, msg: mavlink.MAVLink_message) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg.command, p, msg)

    def _on_command_int(self, msg: mavlink.MAVLink_message) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
        self._command(msg.command, p, msg)

    def _command(self, command: int, p: list[float], msg: mavlink.MAVLink_message) -> None:
        self.commands += 1
        self._after_ack: list[Callable[[], None]] = []
        handler = self._commands.get(command)
        result = M.MAV_RESULT_UNSUPPORTED if handler is None else handler(self, p)
        self.send(
            M.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        for follow in self._after_ack:
            follow()

    def _on_set_mode(self, msg: mavlink.MAVLink_message) -> None:
        mode = self.mode_from_set_mode(msg.base_mode, msg.custom_mode)
        result = M.MAV_RESULT_FAILED if mode is None else self.request_mode(mode)
        self.ack_set_mode(result, msg)

    def mode_from_set_mode(self, base: int, custom: int) -> str | None:
        return self.mode_from_command(base, float(custom), 0.0)

    def ack_set_mode(self, result: int, msg: mavlink.MAVLink_message) -> None:
        pass

    def _on_setpoint(self, msg: mavlink.MAVLink_message) -> None:
        self.setpoints += 1
        mask = msg.type_mask
        use_pos = (mask & IGNORE_POS) != IGNORE_POS
        use_vel = (mask & IGNORE_VEL) != IGNORE_VEL
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            self.setpoints_rejected += 1
            self.text(M.MAV_SEVERITY_WARNING, f"Setpoint rejected: frame {msg.coordinate_frame}")
            return
        if not (use_pos or use_vel):
            self.setpoints_rejected += 1
            self.text(M.MAV_SEVERITY_WARNING, f"Setpoint rejected: type_mask {mask:#x}")
            return
        used = []
        if use_pos:
            used += [msg.x, msg.y, msg.z]
        if use_vel:
            used += [msg.vx, msg.vy, msg.vz]
        if not mask & IGNORE_YAW:
            used.append(msg.yaw)
        if not all(math.isfinite(v) for v in used):
            self.setpoints_rejected += 1
            self.text(M.MAV_SEVERITY_WARNING, "Setpoint rejected: NaN or inf value")
            return
        self.last_setpoint_t = self.fleet.time
        self.setpoint_is_velocity = use_vel and not use_pos
        self.last_setpoint = (
            np.array([msg.x, msg.y, msg.z]) if use_pos else None,
            np.array([msg.vx, msg.vy, msg.vz]) if use_vel else np.zeros(3),
            None if mask & IGNORE_YAW else float(msg.yaw),
        )
        if self.accepts_setpoints():
            self.fly_last_setpoint()

    def fly_last_setpoint(self) -> None:
        """Track the latest setpoint (entering OFFBOARD/GUIDED); hold if there is none."""
        if self.last_setpoint is None:
            self.hold()
            return
        self.guidance = Guidance.EXTERNAL
        self.setpoint_active = True
        pos, vel, yaw = self.last_setpoint
        self.fleet.control_setpoint(self.index, pos, vel, yaw, self.horizontal_speed())

    def _on_param_request_list(self, msg: mavlink.MAVLink_message) -> None:
        for i in range(len(self.params)):
            self.send_param(i)

    def _on_param_request_read(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self.send_param(msg.param_index)
        elif name in self.params:
            self.send_param(self.params.index[name])

    def _on_param_set(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
        if name not in self.params:
            self.text(M.MAV_SEVERITY_WARNING, f"Param set: unknown {name[:16]}")
            return
        i = self.params.index[name]
        value = self.params.decode(i, msg.param_value, msg.param_type)
        if value is None:
            self.text(M.MAV_SEVERITY_WARNING, f"Param {name}: invalid value rejected")
        else:
            self.params.values[i] = value
        self.send_param(i)

    def _on_timesync(self, msg: mavlink.MAVLink_message) -> None:
        if msg.tc1 == 0:
            now_ns = int(self.fleet.time * 1e9)
            self.send(M.MAVLink_timesync_message(now_ns, msg.ts1))

    def _on_request_data_stream(self, msg: mavlink.MAVLink_message) -> None:
        pass

    _handlers: ClassVar[dict[str, Callable[[Vehicle, mavlink.MAVLink_message], None]]] = {
        "HEARTBEAT": _on_heartbeat,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "TIMESYNC": _on_timesync,
        "REQUEST_DATA_STREAM": lambda self, msg: self._on_request_data_stream(msg),
    }

    # ----- commands -------------------------------------------------------------------------
    def _cmd_arm_disarm(self, p: list[float]) -> int:
        if not finite(p[0]):
            return M.MAV_RESULT_DENIED
        return self.cmd_arm(p[0] >= 0.5, p[1] == FORCE_MAGIC)

    def _cmd_takeoff(self, p: list[float]) -> int:
        return self.cmd_takeoff(p)

    def _cmd_land(self, p: list[float]) -> int:
        return self.cmd_land()

    def _cmd_set_mode(self, p: list[float]) -> int:
        mode = self.mode_from_command(as_int(p[0]), p[1], p[2])
        if mode is None:
            return self.unknown_mode_result
        return self.request_mode(mode)

    unknown_mode_result: ClassVar[int] = M.MAV_RESULT_DENIED

    def _cmd_set_message_interval(self, p: list[float]) -> int:
        if not (finite(p[0]) and finite(p[1])):
            return M.MAV_RESULT_DENIED
        msgid, us = int(p[0]), p[1]
        if us < 0:
            interval = math.inf
        elif us == 0:
            interval = None  # back to the default rate
        else:
            interval = us * 1e-6
        ok = self.fleet.set_interval(self.index, msgid, interval)
        return M.MAV_RESULT_ACCEPTED if ok else self.interval_refused(msgid)

    def interval_refused(self, msgid: int) -> int:
        """The answer to SET_MESSAGE_INTERVAL for a message this vehicle does not stream."""
        return M.MAV_RESULT_DENIED

    def _cmd_get_message_interval(self, p: list[float]) -> int:
        msgid = as_int(p[0], -1)
        interval = self.fleet.get_interval(self.index, msgid)
        if interval is None:
            return M.MAV_RESULT_DENIED
        us = -1 if math.isinf(interval) else int(interval * 1e6)
        self._after_ack.append(lambda: self.send(M.MAVLink_message_interval_message(msgid, us)))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> int:
        sender = self.fleet.one_shot(self, as_int(p[0], -1))
        if sender is None:
            return M.MAV_RESULT_DENIED
        self._after_ack.append(sender)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_autopilot_capabilities(self, p: list[float]) -> int:
        self._after_ack.append(self.send_autopilot_version)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_home(self, p: list[float]) -> int:
        self._after_ack.append(self.send_home_position)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_protocol_version(self, p: list[float]) -> int:
        self._after_ack.append(self.send_protocol_version)
        return M.MAV_RESULT_ACCEPTED

    _commands: ClassVar[dict[int, Callable[[Vehicle, list[float]], int]]] = {
        M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        M.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        M.MAV_CMD_NAV_LAND: _cmd_land,
        M.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        M.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_autopilot_capabilities,
        M.MAV_CMD_GET_HOME_POSITION: _cmd_get_home,
        M.MAV_CMD_REQUEST_PROTOCOL_VERSION: _cmd_protocol_version,
    }

    # ----- periodic -------------------------------------------------------------------------
    def update(self, now: float) -> None:
        """Timers and state transitions; called by the fleet at its control rate."""
        on_ground = self.fleet.on_ground(self.index)
        if on_ground:
            if self.ground_since is None:
                self.ground_since = now
        else:
            self.ground_since = None
        if self.guidance == Guidance.TAKEOFF:
            if self.fleet.pos[self.index, 2] >= self.takeoff_alt - 0.05:
                self.on_takeoff_complete()
        elif (
            self.guidance == Guidance.LAND
            and self.ground_since is not None
            and now - self.ground_since >= LAND_DETECT_S
        ):
            self.on_landed(now)
        if self.failsafe_action is not None and now >= self.failsafe_action[0]:
            action = self.failsafe_action[1]
            self.failsafe_action = None
            action()
        if self.armed and self.gcs_unheard(now) and not self.gcs_lost:
            self.gcs_lost = True
            self.on_gcs_lost(now)
        self.check_failsafes(now)

    def gcs_timeout(self) -> float:
        return math.inf

    def gcs_unheard(self, now: float) -> bool:
        """A ground station was heard, but not for longer than the GCS timeout."""
        return self.gcs_seen and now - self.last_gcs_t > self.gcs_timeout()

    def on_gcs_lost(self, now: float) -> None:
        pass

    def landed_for(self, now: float) -> float:
        return 0.0 if self.ground_since is None else now - self.ground_since

    # ----- summary --------------------------------------------------------------------------
    def summary(self) -> dict[str, object]:
        f = self.fleet
        x, y, z = (float(v) for v in f.pos[self.index])
        return {
            "sysid": self.sysid,
            "flavor": self.flavor,
            "mode": self.mode,
            "armed": self.armed,
            "position": [round(x, 3), round(y, 3), round(z, 3)],
            "distance_m": round(float(f.distance[self.index]), 3),
            # The on-board estimate's error (estimate − truth), m: for evaluation only.
            "nav_error_m": [round(float(c), 3) for c in f.nav.error[self.index]],
            "heading_error_deg": round(math.degrees(float(f.nav.heading[self.index])), 3),
            "uav_contacts": int(f.uav_contacts[self.index]),  # true airframe contacts
            "collisions": self.collisions,
            "rx": self.rx,
            "tx": self.encoder.sent,
            "commands": self.commands,
            "setpoints": self.setpoints,
            "setpoints_rejected": self.setpoints_rejected,
            "dropped_unsigned": self.dropped_unsigned,
            "dropped_bad_signature": self.dropped_bad_signature,
            "errors": self.errors,
        }
