"""Companion computers: one per vehicle, a 360° lidar on its own MAVLink component.

A companion (an onboard computer on the vehicle's system id, component ``compid``, e.g. 196
MAV_COMP_ID_OBSTACLE_AVOIDANCE or 158 MAV_COMP_ID_PERIPHERAL) sends what its lidar sees as
OBSTACLE_DISTANCE, the message ArduPilot's AP_Proximity_MAV and PX4's collision prevention
take from companions, and which a ground station hears as the vehicle's own system:

    OBSTACLE_DISTANCE, MAV_FRAME_BODY_FRD, 72 sectors of 5°, sector k at 5°·k clockwise from
    the nose, cm, ``max_distance + 1`` where nothing is in range (ray cast against the truth)

at the scenario's ``sensor.rate_hz``, and a 1 Hz HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER,
MAV_AUTOPILOT_INVALID). Each companion has its own encoder: its own sequence numbers (its own
link-quality stream at the receiver) and, with a key, its own signing stream. Sans-IO: frames
go to the fleet's outbox on the vehicle's link.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from sim_vehicle.protocol import Encoder, FieldLayout, mavlink
from sim_vehicle.world import bearing_unit

if TYPE_CHECKING:
    from sim_vehicle.fleet import Fleet

M = mavlink
OBSTACLE_DISTANCE = FieldLayout.of(M.MAVLink_obstacle_distance_message)
HEARTBEAT_PERIOD_S = 1.0
SECTORS = 72
INCREMENT_DEG = 360.0 / SECTORS


class Companions:
    """The companion lidar of every vehicle of a fleet, on component ``compid``."""

    def __init__(self, fleet: Fleet, compid: int, key: bytes | None = None) -> None:
        if not 2 <= compid <= 254:
            raise ValueError(
                f"companion component id {compid}: must be 2..254 (1 is the autopilot)"
            )
        self.fleet = fleet
        self.compid = compid
        self.encoders = [
            Encoder(int(sysid), compid, key, link_id=i % 256)
            for i, sysid in enumerate(fleet.sysids)
        ]
        self.period_s = 1.0 / fleet.spec.sensor.rate_hz
        # Own phases (not the fleet's generator: its sequence stays as without companions).
        rng = np.random.default_rng(compid)
        self.next_scan = rng.uniform(0, self.period_s, fleet.count)
        self.next_heartbeat = rng.uniform(0, HEARTBEAT_PERIOD_S, fleet.count)
        self._sector_bearings = np.radians(np.arange(SECTORS) * INCREMENT_DEG)
        self.sent = 0

    def set_clock(self, unix_time_s: float) -> None:
        for encoder in self.encoders:
            encoder.set_clock(unix_time_s)

    def step(self, now: float) -> None:
        """Send what is due at simulated time ``now``."""
        now += 1e-9
        due = np.flatnonzero(self.next_heartbeat <= now)
        if due.size:
            self.next_heartbeat[due] = np.maximum(self.next_heartbeat[due] + 1.0, now)
            for i in due:
                self._send(
                    i,
                    self.encoders[i].pack(
                        M.MAVLink_heartbeat_message(
                            M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                            M.MAV_STATE_ACTIVE, 3,
                        )
                    ),
                )  # fmt: skip
        due = np.flatnonzero(self.next_scan <= now)
        if due.size:
            step = self.period_s
            nxt = self.next_scan[due] + step
            self.next_scan[due] = np.where(nxt <= now, now + step, nxt)
            self._send_scans(due)

    def body_scan(self, idx: np.ndarray) -> np.ndarray:
        """Ranges (k, 72) in m along the body-frame sectors of vehicles ``idx``."""
        fleet = self.fleet
        yaw = fleet.yaw[idx]
        if np.all(np.abs(yaw) < 1e-9):  # nose north: the fleet's (cached) NED scan is the same
            return fleet.scan(idx)
        world = fleet.world
        bearings = self._sector_bearings[None, :] + yaw[:, None]
        dirs = bearing_unit(bearings)
        ranges = world.raycast(fleet.pos[idx, :2], dirs, fleet.spec.sensor.max_range_m)
        return np.maximum(ranges, fleet.spec.sensor.min_range_m)

    def _send_scans(self, idx: np.ndarray) -> None:
        from sim_vehicle.fleet import obstacle_cm

        sensor = self.fleet.spec.sensor
        min_cm, max_cm = round(sensor.min_range_m * 100), round(sensor.max_range_m * 100)
        rows = obstacle_cm(self.body_scan(idx), sensor.min_range_m, sensor.max_range_m).tolist()
        t = int(self.fleet.time * 1e6)
        for k, i in enumerate(idx):
            frame = self.encoders[i].pack_fields(
                OBSTACLE_DISTANCE,
                [
                    t, M.MAV_DISTANCE_SENSOR_LASER, rows[k], round(INCREMENT_DEG), min_cm,
                    max_cm, INCREMENT_DEG, 0.0, M.MAV_FRAME_BODY_FRD,
                ],
            )  # fmt: skip
            self._send(i, frame)

    def _send(self, i: int, frame: bytes) -> None:
        self.fleet.outbox.append((int(i), frame))
        self.sent += 1
