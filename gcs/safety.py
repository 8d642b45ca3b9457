"""The last safety filter before a setpoint leaves the ground station.

The deployment engine runs in its own process and may answer late (a map refresh, a plan
step, a loaded host). Whatever it answered, the setpoints that go out at every setpoint tick
pass through :class:`SetpointSafety` first, on the I/O side, with the positions and obstacle
scans of that moment: the braking filter of the law (``gcs.law.braking_filter``) caps every
closing speed, between UAVs and towards every detected obstacle point, at what can still be
braked away. A command may be flown unchanged until the next one arrives, so the caps are
those of a command held ``hold_s`` (``gcs.law.held_braking_curve``): the worst staleness of
a setpoint the ground station allows, plus each vehicle's own lag in following it
(``gcs.response``: measured in flight, assumed ``lag_s`` until then).

The floor's outline is a wall the GCS knows without sensing it: its nearest point is one more
obstacle point of every UAV, and so is the nearest boundary point of every hazard zone declared
(:meth:`SetpointSafety.declare_hazard`; for a UAV outside it: one inside is being steered
out). A UAV the filter finds outside the outline (a lagging autopilot carried it through: PX4
SIH, docs/vehicle_response.md) is sent straight back in, its scan ignored: seen from outside,
the wall it crossed would push it further out.

No I/O and no clock here: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np
import shapely

from . import law
from .hazard import HazardZones
from .scenario import Mission

OBSTACLE_GROUPS = 8  # nearest obstacle point per 45° arc of each scan, as the law's


def outline_nearest(
    positions: np.ndarray, outline: shapely.Polygon
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nearest point (M, 2) of ``outline``'s boundary to each position, its distance (M,),
    and whether the position lies inside it or on its boundary (M,)."""
    points = shapely.points(positions)
    ring = outline.exterior
    foot = shapely.get_coordinates(
        shapely.line_interpolate_point(ring, shapely.line_locate_point(ring, points))
    )
    gap = np.hypot(*(positions - foot).T)
    return foot, gap, shapely.intersects_xy(outline, positions[:, 0], positions[:, 1])


class SetpointSafety:
    """Obstacle points of the latest scan of each UAV, and the filter over them."""

    def __init__(self, mission: Mission, uavs: int, hold_s: float, lag_s: float = 0.0) -> None:
        self.braking = mission.law.braking
        self.outline = shapely.Polygon(mission.area)
        shapely.prepare(self.outline)
        self.v_max = mission.vehicle.v_max_m_s
        self.max_range_m = mission.sensor.max_range_m
        self.stale_s = hold_s
        self.assumed_lag_s = lag_s
        self.hold_s = np.full(uavs, hold_s + lag_s)  # per UAV
        self.points = np.zeros((uavs, OBSTACLE_GROUPS, 2))
        self.valid = np.zeros((uavs, OBSTACLE_GROUPS), dtype=bool)
        self.hazards = HazardZones()

    def declare_hazard(self, polygon: np.ndarray | list, t: float) -> None:
        """A hazard zone (K, 2) in m, declared at ``t`` (as to the engine): a wall from now on."""
        self.hazards.add(polygon, t)

    def observe(self, uavs: np.ndarray, positions: np.ndarray, ranges: np.ndarray) -> None:
        """Fresh scans (M, sectors) in m, from ``uavs`` at ``positions`` (M, 2)."""
        if len(uavs) == 0:
            return
        points, valid = law.nearest_obstacle_points(
            positions, ranges, self.max_range_m, OBSTACLE_GROUPS
        )
        self.points[uavs] = points
        self.valid[uavs] = valid

    def set_lags(self, lags: np.ndarray) -> None:
        """Each UAV's measured lag (s), NaN where not yet measured (the assumed one holds)."""
        self.hold_s = self.stale_s + np.where(np.isfinite(lags), lags, self.assumed_lag_s)

    def filter(
        self,
        uavs: np.ndarray,
        positions: np.ndarray,
        desired: np.ndarray,
        steered: np.ndarray,
        measured: np.ndarray,
        position_sigma_m: np.ndarray | None = None,
    ) -> np.ndarray:
        """Safe horizontal velocities (M, 2) for UAVs ``uavs`` at ``positions`` (M, 2): out of
        any obstacle's clearance it crept into (``law.push_out_of_margin``), then braked.
        ``position_sigma_m`` (M,): the positions' σ where they are fused estimates (the pairs'
        separation widens by it, as in the engine).

        ``desired`` (M, 2) is the command of the ``steered`` UAVs and the measured velocity of
        the others (airborne, not steered: landing, lost); only steered UAVs are slowed, and
        only they keep clear of walls. ``measured`` (M, 2) are the velocities every UAV
        reported: one that lags its command closes faster than the command says.
        """
        uavs = np.asarray(uavs, dtype=np.intp)
        positions = np.ascontiguousarray(positions, dtype=float)
        steered = np.asarray(steered, dtype=bool)
        points, valid, hold = self.points[uavs], self.valid[uavs], self.hold_s[uavs]
        wall, gap, inside = outline_nearest(positions, self.outline)
        outside = ~inside & steered
        points = np.concatenate([points, wall[:, None, :]], axis=1)
        valid = np.concatenate([valid & ~outside[:, None], inside[:, None]], axis=1)
        if self.hazards:
            foot, in_hazard = self.hazards.nearest(positions)
            points = np.concatenate([points, foot[:, None, :]], axis=1)
            valid = np.concatenate([valid, ~in_hazard[:, None]], axis=1)
        desired = law.push_pairs_apart(
            positions, np.asarray(desired, dtype=float), steered, self.braking, hold
        )
        desired = law.push_out_of_margin(
            positions, desired, steered, points, valid, self.braking, hold
        )
        if outside.any():  # straight back in: at the margin's opening speed, at most v_max
            p = self.braking.gain_per_s
            speed = (self.braking.obstacle_clearance_m + gap[outside]) * p
            speed = np.minimum(speed / (1.0 + p * hold[outside]), self.v_max)
            back = wall[outside] - positions[outside]
            back /= np.maximum(np.hypot(back[:, 0], back[:, 1]), 1e-9)[:, None]
            desired = desired.copy()
            desired[outside] = back * speed[:, None]
        return law.braking_filter(
            positions,
            np.ascontiguousarray(desired),
            steered,
            points,
            valid,
            self.braking,
            self.v_max,
            hold_s=hold,
            measured=np.ascontiguousarray(measured, dtype=float),
            position_sigma_m=position_sigma_m,
        )

    def warm_up(self) -> None:
        """Load the compiled kernels now, not at the first setpoint tick."""
        positions = np.array([[0.0, 0.0], [1.0, 0.0]])
        uavs = np.zeros(2, dtype=np.intp)
        desired = np.array([[1.0, 0.0], [0.0, 0.0]])
        self.filter(uavs, positions, desired, np.ones(2, bool), desired)
        sectors = 8
        law.nearest_obstacle_points(
            positions[:1], np.full((1, sectors), self.max_range_m), self.max_range_m
        )
