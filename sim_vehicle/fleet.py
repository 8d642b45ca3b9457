"""The fleet engine: every vehicle's truth in numpy arrays, one vectorised tick for all.

Sans-IO, as h11 is: :meth:`Fleet.receive` takes a decoded message, :meth:`Fleet.step`
advances simulated time by one physics tick, and both leave packed bytes in
:attr:`Fleet.outbox` as ``(vehicle index, bytes)`` for the caller to send. No socket, clock or
thread in here.

Physics per tick, for all N vehicles at once (scenario frame, x east, y north, z up):

    v_cmd = v_ff + K·(p_target − p)      (position-controlled axes; K_xy = 1 /s, K_z = 1.5 /s)
    |v_cmd,xy| ≤ v_limit,  −v_down ≤ v_cmd,z ≤ v_up
    p, v ← step_velocity_tracking(p, v, v_cmd, dt)       (a_max, v_max of the scenario)

A vehicle on the floor that is not commanded to climb does not slide. A step that would put
the airframe (radius r) within r of a wall, or carry it across one, is refused: the vehicle
stays, its horizontal velocity drops to zero, and the contact is reported once per episode.

Navigation (``sim_vehicle.nav_drift``, when the scenario sets ``vehicle.nav_drift``):
each vehicle reports, and is controlled on, its drifting on-board estimate p̂ = p + e (and
yaw ψ + ψ̃). Horizontal targets are held in that estimate frame, so the position loop is

    v̂_cmd = v̂_ff + K_xy·(p̂_target − p̂),   v_cmd = R(−ψ̃) v̂_cmd / (1 + s)

and a vehicle told to go to x ends where it thinks x is. Altitude is the range finder's: true.

The true state for other tasks in the same loop (a simulated UWB console, evaluation) is
:attr:`pos`, :attr:`motors` (armed), :meth:`on_ground_mask` and :attr:`sysids`;
:meth:`estimated_xy` is what the vehicles believe.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from sim_vehicle.dynamics import Limits, limit_norm, step_velocity_tracking
from sim_vehicle.kernels import close_pairs
from sim_vehicle.nav_drift import DriftParams, NavDrift, rotate_scan
from sim_vehicle.protocol import FieldLayout, mavlink
from sim_vehicle.vehicle import Vehicle
from sim_vehicle.world import ScenarioError, SensorSpec, World, wedge_minima

if TYPE_CHECKING:
    from sim_vehicle.companion_lidar import Companions

M = mavlink
KP_XY = 1.0  # 1/s
KP_Z = 1.5  # 1/s
GROUND_EPS = 0.01  # m
CLIMB_THRESHOLD = 0.05  # m/s: commanded climb that lifts a vehicle off the floor
EARTH_RADIUS_M = 6_371_000.0
# A fixed geodetic origin for the scenario frame (PX4 SITL's default home, Zurich).
ORIGIN_LAT_DEG = 47.397742
ORIGIN_LON_DEG = 8.545594
HOME_AMSL_M = 488.0
CONTROL_HZ = 10.0
PROTOCOL_VERSION_ID = 300  # not in pymavlink's constants
# The streams sent for every vehicle many times a second, packed without message objects.
LOCAL_POSITION_NED = FieldLayout.of(M.MAVLink_local_position_ned_message)
ATTITUDE = FieldLayout.of(M.MAVLink_attitude_message)
GLOBAL_POSITION_INT = FieldLayout.of(M.MAVLink_global_position_int_message)
OBSTACLE_DISTANCE = FieldLayout.of(M.MAVLink_obstacle_distance_message)
DISTANCE_SENSOR = FieldLayout.of(M.MAVLink_distance_sensor_message)
# ArduPilot's proximity sectors over DISTANCE_SENSOR (AP_Proximity, GCS_MAVLINK::send_proximity):
# ids PROXIMITY_SENSOR_ID_START + i for the 8 sectors of 45° (orientation i: YAW_45·i, body
# frame), and id 10 + 8 + 1 with orientation PITCH_90 for the upward distance.
PROXIMITY_SECTORS = 8
PROXIMITY_SENSOR_ID_START = 10
PROXIMITY_UP_ID = PROXIMITY_SENSOR_ID_START + PROXIMITY_SECTORS + 1
NO_QUATERNION = [0.0, 0.0, 0.0, 0.0]
UINT16_MAX = 65535


def obstacle_cm(ranges: np.ndarray, min_range_m: float, max_range_m: float) -> np.ndarray:
    """Ray-cast ranges (m) as OBSTACLE_DISTANCE centimetres: clipped to [min, max], and
    ``max_distance + 1`` where nothing is in range (the message's convention)."""
    min_cm, max_cm = round(min_range_m * 100), round(max_range_m * 100)
    cm = np.clip(np.round(ranges * 100), min_cm, max_cm).astype(np.int64)
    cm[ranges >= max_range_m - 1e-3] = max_cm + 1
    return cm


def obstacle_distance_cm(ranges_m: np.ndarray, sensor: SensorSpec) -> np.ndarray:
    """OBSTACLE_DISTANCE ``distances`` (k, 72) in cm of ranges (k, sectors) in m: as
    :func:`obstacle_cm`, and UINT16_MAX (unused) in the sectors past ``sensor.sectors``."""
    ranges_m = np.asarray(ranges_m, dtype=float).reshape(-1, sensor.sectors)
    out = np.full((len(ranges_m), 72), UINT16_MAX, dtype=np.int64)
    out[:, : sensor.sectors] = obstacle_cm(ranges_m, sensor.min_range_m, sensor.max_range_m)
    return out


def geodetic(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (deg) of scenario-frame points (k, 2) (x east, y north), on a
    flat earth around the scenario frame's geodetic origin (ORIGIN_LAT_DEG, ORIGIN_LON_DEG)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    lat = ORIGIN_LAT_DEG + np.degrees(xy[:, 1] / EARTH_RADIUS_M)
    lon = ORIGIN_LON_DEG + np.degrees(
        xy[:, 0] / (EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG)))
    )
    return lat, lon


def scenario_xy(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """The inverse of :func:`geodetic`: scenario-frame points (k, 2) of latitudes, longitudes."""
    lat = np.asarray(lat_deg, dtype=float).reshape(-1)
    lon = np.asarray(lon_deg, dtype=float).reshape(-1)
    y = np.radians(lat - ORIGIN_LAT_DEG) * EARTH_RADIUS_M
    x = np.radians(lon - ORIGIN_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG))
    return np.stack([x, y], axis=1)


class Fleet:
    """All vehicles of one process, their true state and their MAVLink state machines."""

    def __init__(
        self,
        world: World,
        vehicle_class: type[Vehicle],
        count: int,
        seed: int = 0,
        key: bytes | None = None,
        physics_hz: float = 50.0,
        drift_sigma: float = 0.0,
        ideal: bool = False,
        companion_compid: int | None = None,
        obstacle_sensor: bool = True,
        velocity_lag_s: float = 0.0,
    ) -> None:
        if not 1 <= count <= 254:
            raise ValueError(f"count {count}: one MAVLink network holds 1..254 vehicles")
        self.world = world
        self.spec = world.spec
        self.rng = np.random.default_rng(seed)
        self.origin = self._start_positions(count)
        self.count = count
        self.dt = 1.0 / physics_hz
        self.time = 0.0
        self.ticks = 0
        self._control_every = max(1, round(physics_hz / CONTROL_HZ))
        v = self.spec.vehicle
        self.limits = Limits(
            v.v_max_m_s, v.a_max_m_s2, v.climb_rate_m_s, v.descent_rate_m_s, velocity_lag_s
        )
        n = count
        self.pos = np.zeros((n, 3))
        self.pos[:, :2] = self.origin
        self.vel = np.zeros((n, 3))
        self.acc = np.zeros((n, 3))
        self.yaw = np.zeros(n)
        self.yaw_target = np.zeros(n)
        self.motors = np.zeros(n, dtype=bool)
        self.pos_ctrl_xy = np.ones(n, dtype=bool)
        self.pos_ctrl_z = np.zeros(n, dtype=bool)
        self.tgt_pos = self.pos.copy()
        self.tgt_vel = np.zeros((n, 3))
        self.v_xy_limit = np.full(n, v.v_max_m_s)
        self.v_up_limit = np.full(n, v.climb_rate_m_s)
        self.v_down_limit = np.full(n, v.descent_rate_m_s)
        self.in_contact = np.zeros(n, dtype=bool)
        # True airframe contacts between airborne vehicles (evaluation: with drift the GCS's
        # own separation figures are on estimates): episodes per vehicle, and the least gap.
        self.uav_contacts = np.zeros(n, dtype=np.int64)
        self.min_uav_separation_m = math.inf
        self._touching: set[tuple[int, int]] = set()
        self.distance = np.zeros(n)
        # The drift's own generator: turning it on or off leaves every other draw unchanged.
        spec_drift = None if ideal else self.spec.vehicle.nav_drift
        params = spec_drift.params() if spec_drift is not None else DriftParams(0, 0, 0, 0)
        if drift_sigma > 0:  # --drift: an extra time random walk while airborne, m/√s
            params = DriftParams(
                params.distance_fraction,
                params.walk_m_per_sqrt_m,
                params.heading_deg_per_sqrt_min,
                drift_sigma,
            )
        self.nav = NavDrift(n, params, np.random.default_rng([seed, 7]))
        self.ekf_ready_at = np.zeros(n)
        self.home_amsl_m = HOME_AMSL_M
        self.outbox: list[tuple[int, bytes]] = []
        self.sysids = np.arange(1, n + 1)
        self.vehicles: list[Vehicle] = []
        for i in range(n):
            vehicle = vehicle_class(self, i, i + 1, key)
            self.ekf_ready_at[i] = getattr(vehicle, "ekf_ready_at", 0.0)
            self.vehicles.append(vehicle)
        self._init_streams(vehicle_class, obstacle_sensor)
        self._scan_cache = np.full((n, self.spec.sensor.sectors), np.nan)
        self._scan_pos = np.full((n, 2), np.nan)
        self.companions: Companions | None = None
        if companion_compid is not None:
            from sim_vehicle.companion_lidar import Companions

            self.companions = Companions(self, companion_compid, key)

    def _start_positions(self, count: int) -> np.ndarray:
        """Seeded start points in the start box, 1 m apart when there is room, else closer."""
        tight = 2 * self.spec.vehicle.body_radius_m + 0.2
        try:
            return self.world.start_positions(count, self.rng, spacing=max(1.0, tight))
        except ScenarioError:
            return self.world.start_positions(count, self.rng, spacing=tight)

    # ----- telemetry streams ------------------------------------------------------------------
    def _init_streams(self, vehicle_class: type[Vehicle], obstacle_sensor: bool) -> None:
        rates = dict(vehicle_class.streams)
        rates[vehicle_class.obstacle_stream] = self.spec.sensor.rate_hz
        if not obstacle_sensor:  # ArduPilot without PRX1_TYPE, PX4 without collision prevention
            del rates[vehicle_class.obstacle_stream]
        self.stream_ids = sorted(rates)
        self._stream_row = {msgid: k for k, msgid in enumerate(self.stream_ids)}
        default = np.array(
            [1.0 / r if r > 0 else math.inf for r in map(rates.get, self.stream_ids)]
        )
        self.default_interval = np.repeat(default[:, None], self.count, axis=1)
        self.interval = self.default_interval.copy()
        # Random phases spread each stream's sends over its period.
        phase = self.rng.uniform(0, 1, self.interval.shape) * np.minimum(self.interval, 1.0)
        self.next_due = np.where(np.isfinite(self.interval), phase, math.inf)
        self._builders: dict[int, Callable[[np.ndarray], None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._each(Vehicle.send_heartbeat),
            M.MAVLINK_MSG_ID_SYS_STATUS: self._each(Vehicle.send_sys_status),
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._each(Vehicle.send_extended_sys_state),
            M.MAVLINK_MSG_ID_HOME_POSITION: self._each(Vehicle.send_home_position),
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position,
            M.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._send_global_position,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._send_gps_raw,
            M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE: self._send_obstacle_distance,
            M.MAVLINK_MSG_ID_DISTANCE_SENSOR: self._send_distance_sensor,
            M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._send_ekf_status,
        }

    def _each(self, method: Callable[[Vehicle], None]) -> Callable[[np.ndarray], None]:
        def build(idx: np.ndarray) -> None:
            for i in idx:
                method(self.vehicles[i])

        return build

    def set_interval(self, i: int, msgid: int, interval: float | None) -> bool:
        """Set vehicle i's interval (s) for a stream; None restores the default, inf stops it."""
        row = self._stream_row.get(msgid)
        if row is None:
            return False
        self.interval[row, i] = self.default_interval[row, i] if interval is None else interval
        self.next_due[row, i] = self.time if math.isfinite(self.interval[row, i]) else math.inf
        return True

    def get_interval(self, i: int, msgid: int) -> float | None:
        row = self._stream_row.get(msgid)
        return None if row is None else float(self.interval[row, i])

    def one_shot(self, vehicle: Vehicle, msgid: int) -> Callable[[], None] | None:
        """A sender of one message for REQUEST_MESSAGE, or None if it is not provided."""
        if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return vehicle.send_autopilot_version
        if msgid == PROTOCOL_VERSION_ID:
            return vehicle.send_protocol_version
        if msgid not in self._stream_row:
            return None
        build = self._builders[msgid]
        idx = np.array([vehicle.index])
        return lambda: build(idx)

    def _emit_telemetry(self) -> None:
        now = self.time + 1e-9
        due_rows = np.flatnonzero((self.next_due <= now).any(axis=1))
        for row in due_rows:
            due = np.flatnonzero(self.next_due[row] <= now)
            step = self.interval[row, due]
            nxt = self.next_due[row, due] + step
            self.next_due[row, due] = np.where(nxt <= now, now + step, nxt)
            self._builders[self.stream_ids[row]](due)

    # ----- frames -----------------------------------------------------------------------------
    def estimated_xy(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """The vehicles' own horizontal position estimates p̂ (k, 2), scenario frame."""
        return self.pos[idx, :2] + self.nav.error[idx]

    def estimated_yaw(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        return self.yaw[idx] + self.nav.heading[idx]

    def local_ned(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Estimated position and velocity (k, 3) in each vehicle's local NED frame."""
        p = self.pos[idx].copy()
        p[:, :2] = self.estimated_xy(idx)
        v = self.vel[idx].copy()
        v[:, :2] = self.nav.to_estimate(v[:, :2], idx)
        o = self.origin[idx]
        pos = np.stack([p[:, 1] - o[:, 1], p[:, 0] - o[:, 0], -p[:, 2]], axis=1)
        vel = np.stack([v[:, 1], v[:, 0], -v[:, 2]], axis=1)
        return pos, vel

    def geodetic(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude (deg) of scenario-frame points (k, 2), flat-earth."""
        return geodetic(xy)

    def on_ground(self, i: int) -> bool:
        return bool(self.pos[i, 2] <= GROUND_EPS)

    def on_ground_mask(self) -> np.ndarray:
        return self.pos[:, 2] <= GROUND_EPS

    def kick(self, i: int, by_m: float) -> np.ndarray:
        """Push vehicle ``i`` (on the floor) ``by_m`` along it, to the first free spot clear of
        walls by its body radius, tried in 16 directions from a seeded one; returns where.
        Where it is if there is none."""
        start = self.rng.uniform(0.0, 2.0 * math.pi)
        angles = start + np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
        spots = self.pos[i, :2] + by_m * np.column_stack([np.cos(angles), np.sin(angles)])
        ok = self.world.is_free(spots) & (
            self.world.clearance(spots) > self.spec.vehicle.body_radius_m
        )
        if ok.any():
            to = spots[np.argmax(ok)]
            self.pos[i, :2] = to
            self.tgt_pos[i, :2] = to
            self.vel[i] = 0.0
        return self.pos[i, :2].copy()

    def position_valid_mask(self, idx: np.ndarray) -> np.ndarray:
        return self.ekf_ready_at[idx] <= self.time

    # ----- control targets set by the vehicles ------------------------------------------------
    def _reset_limits(self, i: int) -> None:
        v = self.spec.vehicle
        self.v_xy_limit[i] = v.v_max_m_s
        self.v_up_limit[i] = v.climb_rate_m_s
        self.v_down_limit[i] = v.descent_rate_m_s

    def control_ground(self, i: int) -> None:
        """Stay where it is on the floor (motors idle or off)."""
        self._reset_limits(i)
        self.pos_ctrl_xy[i] = True
        self.pos_ctrl_z[i] = False
        self._hold_here(i)
        self.tgt_vel[i] = 0.0

    def _hold_here(self, i: int) -> None:
        """Target the vehicle's own estimate (x, y in the estimate frame) and true height."""
        self.tgt_pos[i, :2] = self.pos[i, :2] + self.nav.error[i]
        self.tgt_pos[i, 2] = self.pos[i, 2]

    def control_hold(self, i: int) -> None:
        self._reset_limits(i)
        self.pos_ctrl_xy[i] = self.pos_ctrl_z[i] = True
        self._hold_here(i)
        self.tgt_vel[i] = 0.0
        self.yaw_target[i] = self.yaw[i] + self.nav.heading[i]

    def control_takeoff(self, i: int, altitude: float, climb: float) -> None:
        self.control_hold(i)
        self.tgt_pos[i, 2] = altitude
        self.v_up_limit[i] = min(climb, self.limits.v_up)

    def control_land(self, i: int, descent: float) -> None:
        self.control_hold(i)
        self.pos_ctrl_z[i] = False
        self.tgt_vel[i, 2] = -min(descent, self.limits.v_down)
        self.v_down_limit[i] = min(descent, self.limits.v_down)

    def control_setpoint(
        self,
        i: int,
        pos_ned: np.ndarray | None,
        vel_ned: np.ndarray,
        yaw: float | None,
        v_max: float,
    ) -> None:
        """Track a local-NED setpoint: a position (with velocity feed-forward) or a velocity."""
        self._reset_limits(i)
        self.v_xy_limit[i] = min(v_max, self.limits.v_max)
        self.tgt_vel[i] = (vel_ned[1], vel_ned[0], -vel_ned[2])
        if pos_ned is None:
            self.pos_ctrl_xy[i] = self.pos_ctrl_z[i] = False
        else:
            x0, y0 = self.origin[i]
            # In the estimate frame: the estimate, not the truth, must arrive.
            self.tgt_pos[i] = (x0 + pos_ned[1], y0 + pos_ned[0], -pos_ned[2])
            self.pos_ctrl_xy[i] = self.pos_ctrl_z[i] = True
        if yaw is not None:
            self.yaw_target[i] = yaw

    # ----- incoming ---------------------------------------------------------------------------
    def receive(self, members: dict[int, int], msg: mavlink.MAVLink_message) -> None:
        """Hand a message from a link to the vehicles on it it is addressed to.

        ``members`` maps system id to vehicle index for the vehicles on that link. A message
        with a target system goes to that vehicle only (or to all when it is 0); one aimed at
        another component than the autopilot (1) or broadcast (0) is ignored.
        """
        target = getattr(msg, "target_system", 0)
        if getattr(msg, "target_component", 0) not in (0, 1):
            return
        if target == 0:
            for i in members.values():
                self.vehicles[i].handle(msg)
        else:
            i = members.get(target)
            if i is not None:
                self.vehicles[i].handle(msg)

    def recipients(self, members: dict[int, int], msg: mavlink.MAVLink_message) -> list[int]:
        """Vehicles a message would reach (used to attribute dropped messages)."""
        target = getattr(msg, "target_system", 0)
        if target == 0:
            return list(members.values())
        i = members.get(target)
        return [] if i is None else [i]

    # ----- the tick ---------------------------------------------------------------------------
    def step(self) -> None:
        """Advance every vehicle by one physics tick, run timers, emit due telemetry."""
        dt = self.dt
        p, v = self.pos, self.vel
        cmd = self.tgt_vel.copy()
        err = self.tgt_pos - p
        err[:, :2] -= self.nav.error  # horizontal control acts on the estimate p̂
        cmd[:, :2] += np.where(self.pos_ctrl_xy[:, None], KP_XY * err[:, :2], 0.0)
        cmd[:, 2] += np.where(self.pos_ctrl_z, KP_Z * err[:, 2], 0.0)
        cmd[:, :2] = limit_norm(cmd[:, :2], self.v_xy_limit)
        if self.nav.active:  # the drifted frame's velocity, flown in truth
            cmd[:, :2] = self.nav.to_truth(cmd[:, :2])
        cmd[:, 2] = np.clip(cmd[:, 2], -self.v_down_limit, self.v_up_limit)
        grounded = p[:, 2] <= GROUND_EPS
        resting = grounded & ((cmd[:, 2] <= CLIMB_THRESHOLD) | ~self.motors)
        cmd[resting] = 0.0
        falling = ~self.motors & ~grounded  # disarmed in the air (forced): it drops
        cmd[falling] = (0.0, 0.0, -self.limits.v_down)
        new_p, new_v = step_velocity_tracking(p, v, cmd, dt, self.limits)
        new_p[resting, :2] = p[resting, :2]
        new_v[resting, :2] = 0.0
        self._walls(p, new_p, new_v)
        self.acc = (new_v - v) / dt
        self.distance += np.linalg.norm(new_p - p, axis=1)
        self.nav.step(p[:, :2], new_p[:, :2], ~grounded, dt)
        dyaw = (self.yaw_target - self.estimated_yaw() + math.pi) % (2 * math.pi) - math.pi
        self.yaw += np.clip(dyaw, -math.pi / 2 * dt, math.pi / 2 * dt)
        self.pos, self.vel = new_p, new_v
        self.time = (self.ticks + 1) * dt
        self.ticks += 1
        if self.ticks % self._control_every == 0:
            self._uav_contacts()
            now = self.time
            for vehicle in self.vehicles:
                vehicle.update(now)
        self._emit_telemetry()
        if self.companions is not None:
            self.companions.step(self.time)

    def _uav_contacts(self) -> None:
        """Count each new true contact of two airborne airframes (at the control rate)."""
        aloft = np.flatnonzero(self.pos[:, 2] > GROUND_EPS)
        if aloft.size < 2:
            self._touching.clear()
            return
        least, pairs = close_pairs(self.pos, aloft, 2 * self.spec.vehicle.body_radius_m)
        self.min_uav_separation_m = min(self.min_uav_separation_m, float(least))
        now = {(int(a), int(b)) for a, b in pairs.tolist()}
        for a, b in now - self._touching:
            self.uav_contacts[[a, b]] += 1
        self._touching = now

    def _walls(self, old: np.ndarray, new: np.ndarray, new_v: np.ndarray) -> None:
        """Refuse steps into walls; report each new contact."""
        r = self.spec.vehicle.body_radius_m
        step = np.abs(new[:, :2] - old[:, :2]).sum(axis=1)
        moved = np.flatnonzero(step > 0)
        if moved.size == 0:
            return
        near = self.world.clearance_bound(new[moved, :2]) < r + step[moved] + 0.05
        cand = moved[near]
        hit = np.zeros(self.count, dtype=bool)
        if cand.size:
            blocked = self.world.clearance(new[cand, :2]) < r
            blocked |= ~self.world.line_of_sight(old[cand, :2], new[cand, :2])
            hit[cand[blocked]] = True
        new[hit, :2] = old[hit, :2]
        new_v[hit, :2] = 0.0
        for i in np.flatnonzero(hit & ~self.in_contact):
            vehicle = self.vehicles[i]
            vehicle.collisions += 1
            x, y = old[i, :2]
            vehicle.events.append(f"{self.time:.2f}s collision at ({x:.2f}, {y:.2f})")
            vehicle.text(M.MAV_SEVERITY_CRITICAL, "Collision: wall contact, stopped")
        self.in_contact |= hit
        # A contact ends once the airframe is clearly off the wall (hysteresis of 2 cm).
        touching = np.flatnonzero(self.in_contact & ~hit)
        if touching.size:
            away = self.world.clearance(new[touching, :2]) >= r + 0.02
            self.in_contact[touching[away]] = False

    # ----- telemetry builders -----------------------------------------------------------------
    def _boot_ms(self) -> int:
        return int(self.time * 1000) & 0xFFFFFFFF

    def _send_local_position(self, idx: np.ndarray) -> None:
        idx = idx[self.position_valid_mask(idx)]
        if idx.size == 0:
            return
        pos, vel = self.local_ned(idx)
        t = self._boot_ms()
        for k, i in enumerate(idx):
            n, e, d = pos[k].tolist()
            vn, ve, vd = vel[k].tolist()
            self.vehicles[i].send_fields(LOCAL_POSITION_NED, [t, n, e, d, vn, ve, vd])

    def _send_attitude(self, idx: np.ndarray) -> None:
        a = self.acc[idx]
        yaw = self.yaw[idx]
        a_n, a_e = a[:, 1], a[:, 0]  # roll and pitch from the true motion
        fwd = a_n * np.cos(yaw) + a_e * np.sin(yaw)
        right = -a_n * np.sin(yaw) + a_e * np.cos(yaw)
        pitch = -np.arctan2(fwd, 9.81)
        roll = np.arctan2(right, 9.81)
        yaw_est = self.estimated_yaw(idx)
        yaw_wrapped = (yaw_est + math.pi) % (2 * math.pi) - math.pi
        t = self._boot_ms()
        for k, i in enumerate(idx):
            self.vehicles[i].send_fields(
                ATTITUDE,
                [t, float(roll[k]), float(pitch[k]), float(yaw_wrapped[k]), 0.0, 0.0, 0.0],
            )

    def _send_global_position(self, idx: np.ndarray) -> None:
        idx = idx[self.position_valid_mask(idx)]
        if idx.size == 0:
            return
        p = self.pos[idx]
        lat, lon = self.geodetic(self.estimated_xy(idx))
        _, vel = self.local_ned(idx)
        hdg = (np.degrees(self.estimated_yaw(idx)) % 360 * 100).astype(int)
        t = self._boot_ms()
        for k, i in enumerate(idx):
            z = float(p[k, 2])
            vn, ve, vd = (round(c * 100) for c in vel[k].tolist())
            self.vehicles[i].send_fields(
                GLOBAL_POSITION_INT,
                [
                    t,
                    int(lat[k] * 1e7),
                    int(lon[k] * 1e7),
                    int((self.home_amsl_m + z) * 1000),
                    int(z * 1000),
                    vn,
                    ve,
                    vd,
                    int(hdg[k]),
                ],
            )

    def _send_gps_raw(self, idx: np.ndarray) -> None:
        valid = self.position_valid_mask(idx)
        lat, lon = self.geodetic(self.estimated_xy(idx))
        t = int(self.time * 1e6)
        for k, i in enumerate(idx):
            fix = 3 if valid[k] else 0
            self.vehicles[i].send(
                M.MAVLink_gps_raw_int_message(
                    t,
                    fix,
                    int(lat[k] * 1e7),
                    int(lon[k] * 1e7),
                    int((self.home_amsl_m + self.pos[i, 2]) * 1000),
                    80,
                    120,
                    int(np.hypot(*self.vel[i, :2]) * 100),
                    0,
                    12 if valid[k] else 0,
                )
            )

    def scan(self, idx: np.ndarray) -> np.ndarray:
        """Ranges (k, sectors) in m for vehicles ``idx``; reuses scans of vehicles not moved."""
        xy = self.pos[idx, :2]
        stale = ~(np.abs(xy - self._scan_pos[idx]) < 0.005).all(axis=1)
        if stale.any():
            todo = idx[stale]
            self._scan_cache[todo] = self.world.scan(self.pos[todo, :2])
            self._scan_pos[todo] = self.pos[todo, :2]
        return self._scan_cache[idx]

    def _send_obstacle_distance(self, idx: np.ndarray) -> None:
        sensor = self.spec.sensor
        ranges = self.scan(idx)  # from the true pose, along true bearings
        if self.nav.active:  # reported in the drifted frame: bearings off by ψ̃
            ranges = rotate_scan(ranges, self.nav.heading[idx], math.radians(sensor.increment_deg))
        min_cm, max_cm = round(sensor.min_range_m * 100), round(sensor.max_range_m * 100)
        distances = obstacle_distance_cm(ranges, sensor)
        inc = sensor.increment_deg
        t = int(self.time * 1e6)
        rows = distances.tolist()
        for k, i in enumerate(idx):
            self.vehicles[i].send_fields(
                OBSTACLE_DISTANCE,
                [
                    t, M.MAV_DISTANCE_SENSOR_LASER, rows[k], round(inc), min_cm, max_cm,
                    float(inc), 0.0, M.MAV_FRAME_LOCAL_NED,
                ],
            )  # fmt: skip

    def _send_distance_sensor(self, idx: np.ndarray) -> None:
        """ArduPilot's proximity report: 8 DISTANCE_SENSOR sectors and the upward one.

        Sector i is the least range of the ray scan over the body-frame wedge of 45° centred
        on 45°·i from the nose (``wedge_minima``), in cm; ``max_distance`` exactly where nothing
        is in range (ArduPilot fills an invalid face with ``distance_max``). The scenario has
        no ceiling: the upward distance is always ``max_distance``.
        """
        sensor = self.spec.sensor
        min_cm, max_cm = round(sensor.min_range_m * 100), round(sensor.max_range_m * 100)
        wedges = wedge_minima(
            self.scan(idx), sensor.increment_deg, PROXIMITY_SECTORS, self.yaw[idx]
        )
        cm = np.clip(np.round(wedges * 100), min_cm, max_cm).astype(np.int64)
        cm[~(wedges < sensor.max_range_m - 1e-3)] = max_cm  # nothing in range (or no ray)
        t = self._boot_ms()
        laser = M.MAV_DISTANCE_SENSOR_LASER
        rows = cm.tolist()
        for k, i in enumerate(idx):
            send = self.vehicles[i].send_fields
            for sector, current in enumerate(rows[k]):
                send(
                    DISTANCE_SENSOR,
                    [
                        t, min_cm, max_cm, current, laser, PROXIMITY_SENSOR_ID_START + sector,
                        sector, 0, 0.0, 0.0, NO_QUATERNION, 0,
                    ],
                )  # fmt: skip
            send(
                DISTANCE_SENSOR,
                [
                    t, min_cm, max_cm, max_cm, laser, PROXIMITY_UP_ID,
                    M.MAV_SENSOR_ROTATION_PITCH_90, 0, 0.0, 0.0, NO_QUATERNION, 0,
                ],
            )  # fmt: skip

    def _send_ekf_status(self, idx: np.ndarray) -> None:
        for i in idx:
            vehicle = self.vehicles[i]
            ready = self.ekf_ready_at[i] <= self.time
            flags = getattr(vehicle, "EKF_READY" if ready else "EKF_WARMING", 0)
            var = 0.05 if ready else 1.0
            vehicle.send(M.MAVLink_ekf_status_report_message(flags, var, var, var, var, 0.0, 0.0))

    # ----- summary ----------------------------------------------------------------------------
    def summary(self) -> list[dict[str, object]]:
        return [v.summary() for v in self.vehicles]
