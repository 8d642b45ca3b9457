"""Per-vehicle telemetry state and the decoders that fill it (sans-IO: message + time in).

Frames and units: positions and velocities are in the vehicle's local NED frame (m, m/s) as
LOCAL_POSITION_NED gives them; attitude is (roll, pitch, yaw) in rad; times are the receiver's
monotonic clock in s.

Obstacle ranges reach ``Telemetry.obstacle_distances`` (:class:`ObstacleDistances`) from
whichever source the vehicle has; ``source`` names it:

* ``"obstacle_distance"``: OBSTACLE_DISTANCE from the autopilot (PX4 collision prevention);
* ``"companion:<compid>"``: OBSTACLE_DISTANCE from another component of the same system (a
  companion computer's lidar, e.g. 196 or 158; the driver routes it here);
* ``"distance_sensor"``: ArduPilot's proximity library, which never sends OBSTACLE_DISTANCE
  but one DISTANCE_SENSOR per 45° sector (``GCS_MAVLINK::send_proximity``).

OBSTACLE_DISTANCE (MAVLink common): ``distances[k]`` in cm covers the sector of width
``increment`` centred on

    bearing_k = angle_offset + k · increment      (degrees; increment_f overrides increment
                                                   when non-zero, and may be negative: CCW)

measured clockwise from north in MAV_FRAME_LOCAL_NED / MAV_FRAME_GLOBAL (north aligned), or
from the nose in MAV_FRAME_BODY_FRD (the bridge then adds the vehicle's yaw, so
``bearings_ned`` is always from north). Values decode as: UINT16_MAX → NaN (unknown / sector
unused), above ``max_distance`` (max + 1 by convention) → +inf (no obstacle in range), below
``min_distance`` → NaN (not a valid reading), else cm / 100 → m.

DISTANCE_SENSOR from ArduPilot's proximity library (AP_Proximity, GCS_Common.cpp
``send_proximity``): sector i of the middle layer goes out as ``id = 10 + i``
(PROXIMITY_SENSOR_ID_START) with ``orientation = i`` (MAV_SENSOR_ROTATION_NONE … YAW_315,
body frame, 45°·i clockwise from the nose), ``horizontal_fov = 0`` (so the width is the
sector's, 45°: AP_Proximity_Boundary_3D puts body yaw ψ in sector ⌊(ψ + 22.5°) / 45°⌋), and
``current_distance`` the sector's nearest obstacle, or ``max_distance`` exactly when the face
holds no valid distance (nothing detected, or no update for PROXIMITY_FACE_RESET_MS = 1 s:
``get_layer_distances`` fills ``dist_max``). A sector never valid is not sent at all. The
upward distance goes out as ``id = 19``, ``orientation = 24`` (PITCH_90); a downward
rangefinder is its own DISTANCE_SENSOR with ``orientation = 25`` (PITCH_270). Readings decode
as: ``current ≥ max_distance`` → +inf (nothing in range), ``current < min_distance`` or
``signal_quality == 1`` (invalid signal) → NaN, else cm / 100 → m. ``current = 0`` with
``min = 0`` is a valid 0 m (touching), as OBSTACLE_DISTANCE's own definition has it.

The bridge keeps the latest reading per orientation (``Telemetry.distance_sensors``) and
assembles the horizontal ones (orientation 0..7) into an 8-sector scan, body frame turned to
NED with the yaw at each reading's arrival, ``widths_rad`` 45° (or ``horizontal_fov`` when a
sender gives one). A reading older than SECTOR_STALE_S (1 s, ArduPilot's own face timeout) is
unknown (NaN). A scan is assembled once every sector still fresh has been updated since the
last one: ArduPilot sends all its sectors in one burst per DISTANCE_SENSOR period, so that is
one scan per burst, on its last message; a sector that stops coming goes stale within 1 s and
holds nothing up.

One scan per vehicle: a new scan replaces ``obstacle_distances`` unless the one held is finer
(narrower sectors) and younger than PREFER_FINER_S: with a companion lidar feeding ArduPilot,
both its 72-sector OBSTACLE_DISTANCE and ArduPilot's 8 proximity sectors of the same data
arrive, and the fine one is the better map. ``obstacle_sources`` holds the latest per source.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .codec import LinkQuality

# ArduPilot autotest's wait_ekf_happy without absolute position (GPS-denied), the same bits in
# EKF_STATUS_REPORT (ArduPilot) and ESTIMATOR_STATUS (PX4): these must all be set ...
POSITION_REQUIRED_FLAGS = (
    mavlink.ESTIMATOR_ATTITUDE
    | mavlink.ESTIMATOR_VELOCITY_HORIZ
    | mavlink.ESTIMATOR_VELOCITY_VERT
    | mavlink.ESTIMATOR_POS_HORIZ_REL
    | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL
)
# ... and none of these. PX4 (1.15 on, ekf_helper.cpp: const_pos_mode |= vehicle_at_rest) sets
# CONST_POS_MODE in ESTIMATOR_STATUS whenever the vehicle rests, whatever it fuses: there it
# says nothing about the position, and only ArduPilot's EKF_STATUS_REPORT counts it.
POSITION_ERROR_FLAGS = mavlink.ESTIMATOR_CONST_POS_MODE | mavlink.ESTIMATOR_ACCEL_ERROR
PX4_POSITION_ERROR_FLAGS = mavlink.ESTIMATOR_ACCEL_ERROR

UNKNOWN_DISTANCE = 0xFFFF
_SECTOR_COUNT = 72
#: ArduPilot's proximity sectors: DISTANCE_SENSOR ids 10.. (PROXIMITY_SENSOR_ID_START), one per
#: 45° of the middle layer, orientation 0..7 (MAV_SENSOR_ROTATION_NONE .. YAW_315).
PROXIMITY_SECTORS = 8
PROXIMITY_SENSOR_ID_START = 10
PROXIMITY_SECTOR_WIDTH = 2.0 * math.pi / PROXIMITY_SECTORS
#: A proximity sector not updated for this long is unknown (PROXIMITY_FACE_RESET_MS in
#: AP_Proximity_Boundary_3D.h: ArduPilot itself drops a face after 1 s without an update).
SECTOR_STALE_S = 1.0
#: A finer scan (narrower sectors) keeps its place this long against a coarser one.
PREFER_FINER_S = 1.0
#: DISTANCE_SENSOR signal_quality 1 means "invalid signal" (0 is unknown).
_INVALID_SIGNAL = 1
LANDED_STATE_NAMES = {
    mavlink.MAV_LANDED_STATE_UNDEFINED: "undefined",
    mavlink.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    mavlink.MAV_LANDED_STATE_IN_AIR: "in_air",
    mavlink.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    mavlink.MAV_LANDED_STATE_LANDING: "landing",
}


def position_valid_from_flags(flags: int, errors: int = POSITION_ERROR_FLAGS) -> bool:
    """Whether estimator flags report a usable horizontal position (see the constants above)."""
    return (flags & POSITION_REQUIRED_FLAGS) == POSITION_REQUIRED_FLAGS and not (flags & errors)


@dataclass(frozen=True, slots=True)
class ObstacleDistances:
    """One obstacle scan decoded to metres per sector (see the module docstring).

    Sector k says: the nearest obstacle within ``widths_rad[k]`` centred on ``bearings_ned[k]``
    is at ``distances_m[k]`` (inf: none within ``max_distance_m``; NaN: not known).
    """

    distances_m: np.ndarray  # per sector; NaN unknown, inf no obstacle in range
    bearings_ned: np.ndarray  # sector centre, rad clockwise from north
    bearings_frame: np.ndarray  # sector centre, rad, in the message's own frame
    frame: int  # MAV_FRAME of the message (MAV_FRAME_BODY_FRD for proximity sectors)
    min_distance_m: float
    max_distance_m: float
    sensor_time_usec: int
    receive_time: float
    #: "obstacle_distance", "companion:<compid>" or "distance_sensor".
    source: str = "obstacle_distance"
    #: Angular width of each sector, rad; None: unknown (taken as the bearings' spacing).
    widths_rad: np.ndarray | None = None

    @property
    def sector_width_rad(self) -> float:
        """The widest sector, rad (NaN when the widths are unknown)."""
        widths = self.widths_rad
        return math.nan if widths is None or len(widths) == 0 else float(np.max(widths))


@dataclass(frozen=True, slots=True)
class RangeReading:
    """One DISTANCE_SENSOR reading: ``distance_m`` NaN invalid, inf nothing in range."""

    distance_m: float
    orientation: int  # MAV_SENSOR_ORIENTATION
    sensor_id: int
    bearing_frame: float  # rad clockwise from the nose (orientation 0..7), else NaN
    bearing_ned: float  # rad clockwise from north (yaw added on arrival), else NaN
    width_rad: float  # horizontal width the reading covers
    min_distance_m: float
    max_distance_m: float
    time_boot_ms: int
    receive_time: float


@dataclass(frozen=True, slots=True)
class StatusText:
    time: float
    severity: int
    text: str


_bearing_cache: dict[tuple[float, float, int], np.ndarray] = {}
_width_cache: dict[tuple[float, int], np.ndarray] = {}


def _sector_bearings(offset_deg: float, increment_deg: float, count: int) -> np.ndarray:
    key = (offset_deg, increment_deg, count)
    bearings = _bearing_cache.get(key)
    if bearings is None:
        bearings = np.radians(offset_deg + increment_deg * np.arange(count))
        bearings.flags.writeable = False
        if len(_bearing_cache) < 64:
            _bearing_cache[key] = bearings
    return bearings


def _sector_widths(width_deg: float, count: int) -> np.ndarray:
    key = (width_deg, count)
    widths = _width_cache.get(key)
    if widths is None:
        widths = np.full(count, math.radians(width_deg))
        widths.flags.writeable = False
        if len(_width_cache) < 64:
            _width_cache[key] = widths
    return widths


def decode_obstacle_distance(
    msg, yaw: float, now: float, source: str = "obstacle_distance"
) -> ObstacleDistances:
    """Decode OBSTACLE_DISTANCE; ``yaw`` (rad) turns a body-frame scan into bearings from north."""
    # increment_f wins when non-zero, and a negative one runs counter-clockwise (common.xml).
    increment = float(msg.increment_f) if msg.increment_f != 0 else float(msg.increment)
    width = abs(increment)
    count = _SECTOR_COUNT if width <= 0 else min(_SECTOR_COUNT, math.ceil(360.0 / width - 1e-9))
    raw = np.asarray(msg.distances[:count], dtype=np.float64)
    distances = raw * 0.01
    distances[raw > msg.max_distance] = np.inf
    distances[(raw < msg.min_distance) | (raw == UNKNOWN_DISTANCE)] = np.nan
    bearings = _sector_bearings(float(msg.angle_offset), increment, count)
    if msg.frame == mavlink.MAV_FRAME_BODY_FRD:
        bearings_ned = np.mod(bearings + yaw, 2.0 * math.pi)
    else:
        bearings_ned = bearings
    return ObstacleDistances(
        distances_m=distances,
        bearings_ned=bearings_ned,
        bearings_frame=bearings,
        frame=int(msg.frame),
        min_distance_m=msg.min_distance * 0.01,
        max_distance_m=msg.max_distance * 0.01,
        sensor_time_usec=int(msg.time_usec),
        receive_time=now,
        source=source,
        widths_rad=_sector_widths(width, count) if width > 0 else None,
    )


def decode_distance_sensor(msg, yaw: float, now: float) -> RangeReading:
    """Decode DISTANCE_SENSOR (see the module docstring for ArduPilot's proximity sectors)."""
    current = msg.current_distance
    if current >= msg.max_distance:
        distance = math.inf  # ArduPilot sends exactly max_distance for "no valid distance"
    elif current < msg.min_distance or getattr(msg, "signal_quality", 0) == _INVALID_SIGNAL:
        distance = math.nan
    else:
        distance = current * 0.01
    orientation = int(msg.orientation)
    if orientation < PROXIMITY_SECTORS:
        bearing = orientation * PROXIMITY_SECTOR_WIDTH
        bearing_ned = (bearing + yaw) % (2.0 * math.pi)
    else:
        bearing = bearing_ned = math.nan
    fov = float(getattr(msg, "horizontal_fov", 0.0) or 0.0)
    return RangeReading(
        distance_m=distance,
        orientation=orientation,
        sensor_id=int(msg.id),
        bearing_frame=bearing,
        bearing_ned=bearing_ned,
        width_rad=fov if fov > 0 and math.isfinite(fov) else PROXIMITY_SECTOR_WIDTH,
        min_distance_m=msg.min_distance * 0.01,
        max_distance_m=msg.max_distance * 0.01,
        time_boot_ms=int(msg.time_boot_ms),
        receive_time=now,
    )


_PROXIMITY_BEARINGS = np.arange(PROXIMITY_SECTORS) * PROXIMITY_SECTOR_WIDTH
_PROXIMITY_BEARINGS.flags.writeable = False
_ALL_SECTORS = (1 << PROXIMITY_SECTORS) - 1


class ProximityScan:
    """The latest DISTANCE_SENSOR reading of each horizontal orientation, as 8-sector scans.

    :meth:`update` returns a scan once every sector that is still fresh (≤ ``stale_s`` old)
    has been updated since the previous scan, else None.
    """

    __slots__ = ("_updated", "readings", "stale_s")

    def __init__(self, stale_s: float = SECTOR_STALE_S) -> None:
        self.readings: list[RangeReading | None] = [None] * PROXIMITY_SECTORS
        self.stale_s = stale_s
        self._updated = 0  # bit k: sector k updated since the last scan

    def update(self, reading: RangeReading, now: float) -> ObstacleDistances | None:
        k = reading.orientation
        self.readings[k] = reading
        self._updated |= 1 << k
        fresh = 0
        for j, r in enumerate(self.readings):
            if r is not None and now - r.receive_time <= self.stale_s:
                fresh |= 1 << j
        if fresh & ~self._updated & _ALL_SECTORS:
            return None
        self._updated = 0
        return self.scan(now)

    def scan(self, now: float) -> ObstacleDistances:
        """The sectors as they stand: stale or never received ones NaN (bearing: yaw 0)."""
        distances = np.full(PROXIMITY_SECTORS, np.nan)
        bearings = _PROXIMITY_BEARINGS.copy()
        widths = np.full(PROXIMITY_SECTORS, PROXIMITY_SECTOR_WIDTH)
        lo, hi, stamp = math.inf, 0.0, 0
        yaw_offset = 0.0
        for k, r in enumerate(self.readings):
            if r is None:
                continue
            yaw_offset = r.bearing_ned - r.bearing_frame  # the latest reading's yaw, for gaps
            bearings[k] = r.bearing_ned
            widths[k] = r.width_rad
            lo, hi = min(lo, r.min_distance_m), max(hi, r.max_distance_m)
            stamp = max(stamp, r.time_boot_ms)
            if now - r.receive_time <= self.stale_s:
                distances[k] = r.distance_m
        for k, r in enumerate(self.readings):
            if r is None:  # never heard of: where it would point now
                bearings[k] = (_PROXIMITY_BEARINGS[k] + yaw_offset) % (2.0 * math.pi)
        return ObstacleDistances(
            distances_m=distances,
            bearings_ned=bearings,
            bearings_frame=_PROXIMITY_BEARINGS,
            frame=mavlink.MAV_FRAME_BODY_FRD,
            min_distance_m=0.0 if lo == math.inf else lo,
            max_distance_m=hi,
            sensor_time_usec=stamp * 1000,
            receive_time=now,
            source="distance_sensor",
            widths_rad=widths,
        )


class Telemetry:
    """Latest known state of one vehicle. ``None`` means not received yet."""

    __slots__ = (
        "_proximity",
        "armed",
        "attitude",
        "attitude_time",
        "autopilot",
        "base_mode",
        "custom_mode",
        "distance_sensors",
        "ekf_origin",
        "estimator_flags",
        "ground_down",
        "landed_state",
        "last_heartbeat",
        "link_quality",
        "mode",
        "obstacle_distances",
        "obstacle_sources",
        "params",
        "position_ned",
        "position_time",
        "position_valid",
        "statustexts",
        "system_status",
        "vehicle_type",
        "velocity_ned",
    )

    def __init__(self, link_quality: LinkQuality, statustext_history: int = 100) -> None:
        self.position_ned: tuple[float, float, float] | None = None
        self.velocity_ned: tuple[float, float, float] | None = None
        self.position_time: float | None = None
        #: Local down (m) where the vehicle last stood: an estimator's ground is not its origin
        #: (PX4 SIH's baro-aided height wanders ±0.5 m at rest).
        self.ground_down: float | None = None
        self.attitude: tuple[float, float, float] | None = None
        self.attitude_time: float | None = None
        self.armed = False
        self.mode = "unknown"
        self.base_mode = -1  # -1: no heartbeat yet
        self.custom_mode = -1
        self.system_status = 0
        self.autopilot = mavlink.MAV_AUTOPILOT_INVALID
        self.vehicle_type = 0
        self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self.position_valid = False
        self.estimator_flags: int | None = None
        #: (latitude deg, longitude deg, altitude m AMSL) of the local frame's origin.
        self.ekf_origin: tuple[float, float, float] | None = None
        #: The vehicle's one obstacle scan, from whichever source (see the module docstring).
        self.obstacle_distances: ObstacleDistances | None = None
        #: The latest scan of each source ("obstacle_distance", "companion:196", ...).
        self.obstacle_sources: dict[str, ObstacleDistances] = {}
        #: The latest DISTANCE_SENSOR reading per orientation (0..7 proximity sectors,
        #: 24 upward, 25 downward rangefinder).
        self.distance_sensors: dict[int, RangeReading] = {}
        self._proximity = ProximityScan()
        self.last_heartbeat: float | None = None
        self.statustexts: deque[StatusText] = deque(maxlen=statustext_history)
        self.link_quality = link_quality
        self.params: dict[str, float] = {}

    @property
    def landed_state_name(self) -> str:
        return LANDED_STATE_NAMES.get(self.landed_state, str(self.landed_state))

    @property
    def obstacle_time(self) -> float | None:
        scan = self.obstacle_distances
        return None if scan is None else scan.receive_time

    @property
    def range_down_m(self) -> float | None:
        """The downward rangefinder's latest distance, m (DISTANCE_SENSOR PITCH_270)."""
        r = self.distance_sensors.get(mavlink.MAV_SENSOR_ROTATION_PITCH_270)
        return None if r is None else r.distance_m

    def offer_scan(self, scan: ObstacleDistances) -> None:
        """Take a new scan from one source; it becomes *the* scan unless a finer one is fresh."""
        self.obstacle_sources[scan.source] = scan
        held = self.obstacle_distances
        if (
            held is not None
            and held.source != scan.source
            and held.sector_width_rad < scan.sector_width_rad - 1e-9
            and scan.receive_time - held.receive_time <= PREFER_FINER_S
        ):
            return
        self.obstacle_distances = scan

    @property
    def altitude(self) -> float | None:
        """Height above the ground it last stood on, m (above the local origin until then)."""
        if self.position_ned is None:
            return None
        return (self.ground_down or 0.0) - self.position_ned[2]

    def as_dict(self) -> dict[str, object]:
        """A JSON-friendly snapshot (for logs and status displays)."""
        scan = self.obstacle_distances
        return {
            "position_ned": self.position_ned,
            "velocity_ned": self.velocity_ned,
            "attitude": self.attitude,
            "armed": self.armed,
            "mode": self.mode,
            "landed_state": self.landed_state_name,
            "position_valid": self.position_valid,
            "estimator_flags": self.estimator_flags,
            "obstacle_time": None if scan is None else scan.receive_time,
            "obstacle_source": None if scan is None else scan.source,
            "last_heartbeat": self.last_heartbeat,
            "link_quality": self.link_quality.as_dict(),
        }


# Decoders: (telemetry, message, now) -> None. The driver dispatches to them by message id.


def on_local_position_ned(t: Telemetry, msg, now: float) -> None:
    t.position_ned = (msg.x, msg.y, msg.z)
    if not t.armed:  # a disarmed multicopter stands on the ground
        t.ground_down = msg.z
    t.velocity_ned = (msg.vx, msg.vy, msg.vz)
    t.position_time = now


def on_attitude(t: Telemetry, msg, now: float) -> None:
    t.attitude = (msg.roll, msg.pitch, msg.yaw)
    t.attitude_time = now


def on_extended_sys_state(t: Telemetry, msg, now: float) -> None:
    t.landed_state = msg.landed_state


def on_estimator_flags(t: Telemetry, msg, now: float) -> None:
    flags = msg.flags
    if flags != t.estimator_flags:
        t.estimator_flags = flags
        px4 = msg.get_msgId() == mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS
        t.position_valid = position_valid_from_flags(
            flags, PX4_POSITION_ERROR_FLAGS if px4 else POSITION_ERROR_FLAGS
        )


def on_obstacle_distance(t: Telemetry, msg, now: float) -> None:
    yaw = t.attitude[2] if t.attitude is not None else 0.0
    t.offer_scan(decode_obstacle_distance(msg, yaw, now))


def on_companion_obstacle_distance(t: Telemetry, msg, now: float) -> None:
    """OBSTACLE_DISTANCE from another component of the vehicle's system (a companion)."""
    yaw = t.attitude[2] if t.attitude is not None else 0.0
    source = f"companion:{msg._header.srcComponent}"
    t.offer_scan(decode_obstacle_distance(msg, yaw, now, source))


def on_distance_sensor(t: Telemetry, msg, now: float) -> None:
    yaw = t.attitude[2] if t.attitude is not None else 0.0
    reading = decode_distance_sensor(msg, yaw, now)
    t.distance_sensors[reading.orientation] = reading
    if reading.orientation < PROXIMITY_SECTORS:
        scan = t._proximity.update(reading, now)
        if scan is not None:
            t.offer_scan(scan)


def on_gps_global_origin(t: Telemetry, msg, now: float) -> None:
    t.ekf_origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)


def on_param_value(t: Telemetry, msg, now: float) -> None:
    t.params[msg.param_id] = msg.param_value


TELEMETRY_DECODERS = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: on_local_position_ned,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: on_attitude,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: on_extended_sys_state,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: on_estimator_flags,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: on_estimator_flags,
    mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: on_obstacle_distance,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: on_distance_sensor,
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE: on_param_value,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: on_gps_global_origin,
}

#: Messages taken from components other than the autopilot (of a system already known).
COMPONENT_DECODERS = {
    mavlink.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: on_companion_obstacle_distance,
}
