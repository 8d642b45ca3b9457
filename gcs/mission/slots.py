"""What the mission knows of each vehicle (:class:`Slot`), its clock and its result."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from vehicle_bridge import Vehicle

from ..aiding import VehicleAiding
from ..deployment import FLYING
from ..fleet import VehicleEntry

MAX_LEAD_S = 0.3  # a position report is carried forward by its velocity at most this long
CONTROL_MODES = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
STEERED = set(FLYING)


class MissionError(Exception):
    """The mission cannot start: a bad link, missing vehicles, a failed preflight check."""


class SlotState(Enum):
    ABSENT = "absent"  # in the fleet file, never heard (allow_partial)
    GROUND = "ground"  # on the floor, not launched (first three, before launch)
    LAUNCHING = "launching"
    FLYING = "flying"  # under velocity control
    LANDING = "landing"
    LANDED = "landed"  # confirmed landed and disarmed
    LOST = "lost"  # silent while the law steered it
    FAILED = "failed"  # a command failed; landed or landing


# Not steered by the law, maybe in the air: steered UAVs keep clear of them.
AIRBORNE_STATES = {SlotState.LAUNCHING, SlotState.LANDING, SlotState.LOST, SlotState.FAILED}


@dataclass
class Slot:
    """One fleet-file vehicle as the mission sees it."""

    entry: VehicleEntry
    uav: int | None = None  # engine index
    vehicle: Vehicle | None = None
    state: SlotState = SlotState.ABSENT
    first_three: bool = False
    silent: bool = False
    out_of_control_since: float | None = None
    reengaged: bool = False
    reengage_task: asyncio.Task | None = None
    landing_task: asyncio.Task | None = None
    relaunch_task: asyncio.Task | None = None  # flown again for the engine (a repair)
    last_scan_time: float = -math.inf
    safety_scan_time: float = -math.inf  # the safety filter's last scan
    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # scenario x, y, z
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    aiding: VehicleAiding | None = None  # its odometry fused with its UWB ranges
    landing_sigma_m: float | None = None  # σ per axis of its registered position

    @property
    def sysid(self) -> int:
        return self.entry.sysid

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.entry.origin, dtype=float)

    def update_position(self, speedup: float) -> bool:
        """Refresh the scenario-frame position and velocity from LOCAL_POSITION_NED.

        The horizontal position is carried forward by the velocity over the report's age (at
        most MAX_LEAD_S of vehicle time): at 10 Hz a report is 50 ms old on average, which is
        12 cm at 2.5 m/s, and twice that between two UAVs closing in, eaten off the braking
        curve's margin.
        """
        t = self.vehicle.telemetry if self.vehicle is not None else None
        if t is None or t.position_ned is None:
            return False
        n, e, _ = t.position_ned
        vn, ve, vd = t.velocity_ned
        lead = min(max(time.monotonic() - t.position_time, 0.0) * speedup, MAX_LEAD_S)
        x0, y0 = self.entry.origin
        # Height above the ground it last stood on: an estimator's ground is not its origin.
        self.position = np.array([x0 + e + ve * lead, y0 + n + vn * lead, t.altitude])
        self.velocity = np.array([ve, vn, -vd])
        if self.aiding is not None:  # the odometry drifts: the fused position is used
            self.position[:2] = self.aiding.odometry(
                self.entry.uwb_node, (x0 + e, y0 + n), t.altitude, self.velocity[:2],
                t.position_time * speedup, t.position_time, at_xy=self.position[:2],
            )  # fmt: skip
        return True


class MissionClock:
    """Vehicle (mission) time: ``speedup`` × wall time since ``start()``."""

    def __init__(self, speedup: float) -> None:
        self.speedup = speedup
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def wall(self, vehicle_seconds: float) -> float:
        """Wall seconds for a span of vehicle time."""
        return vehicle_seconds / self.speedup


@dataclass
class RunResult:
    exit_code: int
    reason: str
    summary: dict[str, Any]
