"""On-board navigation drift: what a GPS-denied multicopter believes about where it is.

Indoors without GPS a multicopter navigates by optical flow or visual-inertial odometry
(VIO): it integrates its own velocity, so its position error grows with the distance flown,
and its heading (no usable magnetometer near steel and wiring) drifts too. Each vehicle here
carries such an estimate beside the simulator's truth; everything it reports comes from the
estimate, every setpoint acts on it, and the truth is kept for physics and evaluation.

Model, per vehicle i and physics tick (scenario frame, x east, y north):

    Δp̂ = (1 + s_i) R(ψ̃_i) Δp + w,    w ~ N(0, q_d² ‖Δp‖ I₂) + N(0, q_t² Δt I₂)
    ψ̃_i ← ψ̃_i + N(0, q_ψ² Δt)      (while airborne)

with Δp the true horizontal displacement of the tick, s_i ~ N(0, f²) the vehicle's scale-factor
error (drawn once), ψ̃_i its heading error (clockwise, reported yaw = true yaw + ψ̃_i) and
R(ψ) the rotation that turns a true-frame vector into the drifted frame,

    R(ψ) = [[cos ψ, sin ψ], [−sin ψ, cos ψ]]      (x, y) → (x, y), bearing + ψ.

The position error e = p̂ − p therefore grows like f·D (D the distance flown, the "% of
distance travelled" metric of odometry benchmarks) plus q_d·√D plus ψ̃·D from the heading.
A landed vehicle does not move (Δp = 0) and its heading is frozen: it stops drifting.

Acting on the estimate, as an autopilot does: a velocity setpoint v̂ (drifted frame) is
flown as v = R(−ψ̃) v̂ / (1 + s); a position target is reached when p̂ gets there.

Defaults (``sim_vehicle.world.NavDriftSpec``, the scenario's ``vehicle.nav_drift``), all
chosen to match published figures (recalled; see docs/navigation.md):

* f = 0.01 (1 % of distance): Delmerico & Scaramuzza, "A Benchmark Comparison of Monocular
  Visual-Inertial Odometry Algorithms for Flying Robots", ICRA 2018: on EuRoC the pipelines'
  relative translation errors are roughly 0.5–2 % of the distance travelled; PX4's
  optical-flow velocity aiding (docs.px4.io, "Optical Flow") likewise drifts in position
  with distance, with no absolute reference.
* q_d = 0.02 m/√m: the uncorrelated part of the same drift (2 cm after 1 m, 14 cm after 50 m).
* q_ψ = 0.5 °/√min: VIO yaw is unobservable and random-walks (about a degree over a
  few minutes of EuRoC flight in the same benchmark); above a MEMS gyro's angle random walk
  (BMI088: 0.014 °/s/√Hz = 0.11 °/√min), which is the floor.
* q_t = 0 m/√s: a time random walk (the former ``--drift``), off unless asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SECONDS_PER_MINUTE = 60.0


@dataclass(frozen=True)
class DriftParams:
    """The drift's four coefficients (see the module docstring)."""

    distance_fraction: float = 0.01  # f: σ of the per-vehicle scale-factor error
    walk_m_per_sqrt_m: float = 0.02  # q_d
    heading_deg_per_sqrt_min: float = 0.5  # q_ψ
    time_walk_m_per_sqrt_s: float = 0.0  # q_t

    @property
    def off(self) -> bool:
        return not any(
            (
                self.distance_fraction,
                self.walk_m_per_sqrt_m,
                self.heading_deg_per_sqrt_min,
                self.time_walk_m_per_sqrt_s,
            )
        )


def rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """R(angle)·xy for (n, 2) vectors and (n,) angles: bearing + angle (clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[:, 0], xy[:, 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=1)


def rotate_scan(ranges: np.ndarray, heading_error: np.ndarray, increment_rad: float) -> np.ndarray:
    """Scans (n, sectors) taken at true bearings, as reported in the drifted frame.

    Sector k of the report points at drifted bearing k·inc, that is true bearing
    k·inc − ψ̃: each report sector interpolates the two true sectors around it (linearly when
    both saw a wall, else the nearer one, so "nothing in range" is never blended).
    """
    if ranges.size == 0:
        return ranges
    shift = -np.asarray(heading_error, dtype=float) / increment_rad  # in sectors
    base = np.floor(shift).astype(np.int64)
    frac = (shift - base)[:, None]
    k = np.arange(ranges.shape[1])
    i0 = (k[None, :] + base[:, None]) % ranges.shape[1]
    i1 = (i0 + 1) % ranges.shape[1]
    rows = np.arange(len(ranges))[:, None]
    a, b = ranges[rows, i0], ranges[rows, i1]
    far = max(float(ranges.max()), 0.0)
    both = (a < far) & (b < far)
    return np.where(both, a + frac * (b - a), np.where(frac < 0.5, a, b))


class NavDrift:
    """The on-board estimates of n vehicles (horizontal; altitude is from a range finder)."""

    def __init__(self, n: int, params: DriftParams | None, rng: np.random.Generator) -> None:
        self.params = params or DriftParams(0.0, 0.0, 0.0, 0.0)
        self.rng = rng
        p = self.params
        self.scale = rng.normal(0.0, p.distance_fraction, n) if p.distance_fraction else np.zeros(n)
        self.heading = np.zeros(n)  # ψ̃, rad
        self.error = np.zeros((n, 2))  # e = p̂ − p, m; 0 at the (surveyed) start
        self.distance = np.zeros(n)  # horizontal distance flown, m
        self._q_heading = math.radians(p.heading_deg_per_sqrt_min) / math.sqrt(SECONDS_PER_MINUTE)

    @property
    def active(self) -> bool:
        return not self.params.off

    def step(self, old_xy: np.ndarray, new_xy: np.ndarray, airborne: np.ndarray, dt: float) -> None:
        """Integrate one tick's true displacement into the estimates (the model's Δp̂)."""
        if not self.active:
            return
        p = self.params
        d = new_xy - old_xy
        step = np.hypot(d[:, 0], d[:, 1])
        self.distance += step
        est = (1.0 + self.scale)[:, None] * rotate(d, self.heading)
        var = p.walk_m_per_sqrt_m**2 * step + np.where(
            airborne, p.time_walk_m_per_sqrt_s**2 * dt, 0.0
        )
        moving = var > 0
        if moving.any():
            est[moving] += (
                self.rng.normal(size=(int(moving.sum()), 2)) * np.sqrt(var[moving])[:, None]
            )
        self.error += est - d
        if self._q_heading and airborne.any():
            k = int(airborne.sum())
            self.heading[airborne] += self.rng.normal(0.0, self._q_heading * math.sqrt(dt), k)

    def to_truth(self, v_est: np.ndarray, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """A horizontal vector (k, 2) in the drifted frame as flown in truth: R(−ψ̃) v̂/(1+s)."""
        return rotate(v_est, -self.heading[idx]) / (1.0 + self.scale[idx])[:, None]

    def to_estimate(self, v: np.ndarray, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        """A true horizontal vector (k, 2) as the vehicle perceives it: (1+s) R(ψ̃) v."""
        return (1.0 + self.scale[idx])[:, None] * rotate(v, self.heading[idx])
