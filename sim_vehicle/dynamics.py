"""Point-mass multirotor kinematics shared by sim_vehicle and ``gcs simulate``.

Each vehicle tracks a commanded velocity with bounded acceleration, horizontally through a
first-order lag of time constant τ (``Limits.velocity_lag_s``; 0 tracks at once):

    e  = (v_cmd,xy − v_xy)·min(1, dt/τ),  v_cmd,z − v_z
    Δv = clip(e, a_max·dt)                  (norm-limited, 3-D)
    v  ← v + Δv,  |v_xy| ≤ v_max,  −v_down ≤ v_z ≤ v_up
    p  ← p + v·dt

Positions are (N, 3) in the scenario frame (x east, y north, z up). The floor is z = 0: a
vehicle that reaches it stops vertically and is on the ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


def limit_norm(v: np.ndarray, limit: float | np.ndarray) -> np.ndarray:
    """Scale rows of ``v`` (…, D) down so their norm is at most ``limit``."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    lim = np.asarray(limit, dtype=float)[..., None] if np.ndim(limit) else limit
    scale = np.where(n > lim, lim / np.maximum(n, 1e-12), 1.0)
    return v * scale


@dataclass(frozen=True)
class Limits:
    v_max: float  # horizontal, m/s
    a_max: float  # m/s²
    v_up: float  # climb, m/s
    v_down: float  # descent, m/s
    # Horizontal velocity tracking's time constant, s. Real autopilots are not instant: from
    # SITL tlogs of FireField's own runs, PX4 SIH's offboard velocity loop fits a first-order
    # lag of 0.7–1.0 s (MPC_XY_VEL_P_ACC 1.8 ⇒ 1/1.8 ≈ 0.56 s, plus its integrator), ArduCopter
    # SITL's GUIDED a 0.2–0.3 s delay plus a 0.3 s lag (docs/vehicle_response.md).
    velocity_lag_s: float = 0.0


def step_velocity_tracking(
    pos: np.ndarray, vel: np.ndarray, v_cmd: np.ndarray, dt: float, limits: Limits
) -> tuple[np.ndarray, np.ndarray]:
    """Advance (N, 3) positions and velocities one step towards ``v_cmd``; returns new arrays."""
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    vel = np.ascontiguousarray(vel, dtype=np.float64)
    v_cmd = np.ascontiguousarray(v_cmd, dtype=np.float64)
    new_pos, new_vel = np.empty_like(pos), np.empty_like(vel)
    _track(
        pos,
        vel,
        v_cmd,
        float(dt),
        float(limits.v_max),
        float(limits.a_max * dt),
        float(limits.v_up),
        float(limits.v_down),
        1.0 if limits.velocity_lag_s <= dt else float(dt / limits.velocity_lag_s),
        new_pos,
        new_vel,
    )
    return new_pos, new_vel


@njit(cache=True)
def _clip(x: float, lo: float, hi: float) -> float:
    """np.clip on one value (NaN passes through)."""
    if not math.isnan(x) and not x > lo:
        x = lo
    if not math.isnan(x) and not x < hi:
        x = hi
    return x


@njit(cache=True)
def _track(pos, vel, v_cmd, dt, v_max, a_step, v_up, v_down, lag_gain, new_pos, new_vel):
    """The whole step per vehicle, operation for operation as the array form in the docstring.

    Norms are √(x² + y² [+ z²]) summed in index order and the scaling is ``lim / max(n, 1e-12)``
    as :func:`limit_norm` does, so the result is bit for bit the vectorised numpy one.
    """
    for i in range(pos.shape[0]):
        tx, ty = v_cmd[i, 0], v_cmd[i, 1]
        n = math.sqrt(tx * tx + ty * ty)
        if n > v_max:
            s = v_max / max(n, 1e-12)
            tx, ty = tx * s, ty * s
        tz = _clip(v_cmd[i, 2], -v_down, v_up)
        dx, dy, dz = (tx - vel[i, 0]) * lag_gain, (ty - vel[i, 1]) * lag_gain, tz - vel[i, 2]
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if n > a_step:
            s = a_step / max(n, 1e-12)
            dx, dy, dz = dx * s, dy * s, dz * s
        vx, vy, vz = vel[i, 0] + dx, vel[i, 1] + dy, vel[i, 2] + dz
        n = math.sqrt(vx * vx + vy * vy)
        if n > v_max:
            s = v_max / max(n, 1e-12)
            vx, vy = vx * s, vy * s
        vz = _clip(vz, -v_down, v_up)
        pz = pos[i, 2] + vz * dt
        if pz <= 0.0:
            pz = 0.0
            if not (vz > 0.0 or math.isnan(vz)):  # np.maximum(vz, 0.0): −0.0 becomes 0.0
                vz = 0.0
        new_pos[i, 0], new_pos[i, 1], new_pos[i, 2] = pos[i, 0] + vx * dt, pos[i, 1] + vy * dt, pz
        new_vel[i, 0], new_vel[i, 1], new_vel[i, 2] = vx, vy, vz
