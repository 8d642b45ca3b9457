"""UWB-aided vehicle positions: a vehicle's drifting odometry fused with its ranges to stations.

Sans-IO and pure: odometry and ranges in, a position and its covariance out; no clock, socket
or thread. One :class:`AidedPosition` per flying vehicle, fed by the ground station with the
vehicle's reported position (LOCAL_POSITION_NED, drifting like optical flow or VIO: see
``sim_vehicle.nav_drift``) and with the ranges its own UWB node measures to the landed stations.

The filter (an error-state Kalman filter on the odometry's offset, in the style of filterpy's
``KalmanFilter``: ``x``, ``P``, ``Q``, ``R``, ``H``, ``K``, ``y``, ``S``)
--------------------------------------------------------------------------------------------------
State: the offset b = p − o between the vehicle's true horizontal position p and its reported
odometry o (scenario frame, m), with covariance P (2×2). The fused position is

    p̂ = o + b,   Cov(p̂) = P.

Predict, on each odometry report o_k (velocity v_k) after o_{k−1}, Δt apart. Odometry drift
grows with the distance flown (and slowly with time), so b random-walks per metre:

    b_k = b_{k−1},   P_k = P_{k−1} + Q_k,   Q_k = (q_d² ‖o_k − o_{k−1}‖ + q_t² Δt) I₂

q_d is deliberately larger than the simulator's white walk (0.02 m/√m): the real error is
correlated (a scale factor and a heading error make it grow ∝ D, not √D), and a random walk
that covers f·D up to D ≈ 60 m at f = 1 % needs q_d² ≥ f²·60 m, q_d ≥ 0.08 m/√m.

Update, with a range r from the vehicle's node to station a (position x_a, covariance C_a)
at height difference Δz (vehicle altitude; both modules sit 0.1 m above their ground):

    ρ = √(r² − Δz²)                          (horizontal range)
    u = (p̂ − x_a)/‖p̂ − x_a‖,  H = uᵀ        (1×2)
    y = ρ − ‖p̂ − x_a‖                        (innovation)
    R = σ_r² (r/ρ)² + uᵀ C_a u + (‖v‖ τ)²    (range noise through the slant conversion, the
                                              station's own uncertainty along the line of
                                              sight, and the reports' timing skew τ)
    S = H P Hᵀ + R,  K = P Hᵀ / S
    b ← b + K y,   P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ   (Joseph form: stays symmetric PSD)

Robust gating (NLOS ranges are biased long, by tens of cm to metres):

* a range hinted NLOS by its receiver (rx − fp > 6 dB) is not used;
* a hinted-LOS range is used only if −g_short √S ≤ y ≤ g_long √S, one-sided: a range longer
  than predicted is what a misclassified NLOS link looks like, so g_long (2.5) is tighter than
  g_short (4); the χ²₁ 99.9 % two-sided gate would be 3.29;
* a filter that gates out ``reinflate_after`` hinted-LOS ranges in a row is the wrong one (its
  offset is off by more than it believes): P is inflated by (``reinflate_m``)² I, so the
  ranges can pull it back.

Cost: plain float arithmetic on 2×2 matrices, a few µs a range (``python -m bench gcs``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MODULE_HEIGHT_M = 0.1  # both UWB modules above their own ground (sim_vehicle's BASE_HEIGHT_M)


@dataclass(frozen=True)
class AidingParams:
    """The filter's noise model and gates (see the module docstring)."""

    range_sigma_m: float = 0.1  # σ_r: LOS two-way ranging (facts: ~0.1 m calibrated)
    walk_m_per_sqrt_m: float = 0.1  # q_d: offset random walk per √m of odometry
    walk_m_per_sqrt_s: float = 0.005  # q_t: and per √s (hovering estimators still creep)
    timing_s: float = 0.05  # τ: odometry vs range report skew (a report is ~50 ms old)
    initial_sigma_m: float = 0.05  # the start spot is surveyed (the fleet file's origin)
    gate_long: float = 2.5  # innovations y ≤ g_long √S (NLOS lengthens)
    gate_short: float = 4.0  # and y ≥ −g_short √S
    reinflate_after: int = 25  # consecutive gated hinted-LOS ranges before P is inflated
    reinflate_m: float = 0.5
    # Longer ranges are not fused: in a building a long link is the likeliest to be NLOS the
    # hint missed (paper seed 9, drift on: 19–33 m hinted-LOS ranges moved a vehicle 1.2 m
    # off before it landed). Chosen on paper seeds 4, 6, 9, 15 with drift: the cover's r_uwb
    # (15 m) dropped too much (registered RMSE up, 2 contacts), no limit kept the pulls.
    max_range_m: float = 25.0


USED, NLOS, GATED, DEGENERATE, FAR = "used", "nlos", "gated", "degenerate", "far"


class AidedPosition:
    """One vehicle's odometry offset filter (sans-IO; see the module docstring)."""

    def __init__(self, params: AidingParams | None = None) -> None:
        self.params = params or AidingParams()
        s2 = self.params.initial_sigma_m**2
        self.b = [0.0, 0.0]  # offset p − o, m
        self.P = [s2, 0.0, s2]  # (xx, xy, yy), m²
        self.odometry: tuple[float, float] | None = None
        self.speed_m_s = 0.0
        self.time_s: float | None = None
        self.gated_in_row = 0
        self.counts = {USED: 0, NLOS: 0, GATED: 0, DEGENERATE: 0, FAR: 0}

    # ----- predict -----------------------------------------------------------------------------
    def predict(
        self, odometry_xy: np.ndarray, time_s: float, velocity_xy: np.ndarray | None = None
    ) -> None:
        """A new odometry report o_k (x, y) m at ``time_s`` s: P grows with the step's length."""
        x, y = float(odometry_xy[0]), float(odometry_xy[1])
        if velocity_xy is not None:
            self.speed_m_s = math.hypot(float(velocity_xy[0]), float(velocity_xy[1]))
        if self.odometry is not None:
            p = self.params
            step = math.hypot(x - self.odometry[0], y - self.odometry[1])
            dt = max(time_s - self.time_s, 0.0) if self.time_s is not None else 0.0
            q = p.walk_m_per_sqrt_m**2 * step + p.walk_m_per_sqrt_s**2 * dt
            self.P[0] += q
            self.P[2] += q
        self.odometry = (x, y)
        self.time_s = time_s

    # ----- update ------------------------------------------------------------------------------
    def update_range(
        self,
        range_m: float,
        anchor_xy: np.ndarray,
        anchor_cov: tuple[float, float, float] = (0.0, 0.0, 0.0),
        dz_m: float = 0.0,
        nlos_hint: bool = False,
        odometry_xy: np.ndarray | None = None,
    ) -> str:
        """Fuse one range to a station; returns what became of it (used, nlos, gated, ...).

        ``odometry_xy``: the odometry at the range's own time, when the caller knows it better
        than the latest report (the live hub carries the report to the frame's receive time);
        the offset b is the same at both (it changes only through updates)."""
        if self.odometry is None:
            return DEGENERATE
        o = self.odometry if odometry_xy is None else (float(odometry_xy[0]), float(odometry_xy[1]))
        if nlos_hint:
            self.counts[NLOS] += 1
            return NLOS
        par = self.params
        if range_m > par.max_range_m:
            self.counts[FAR] += 1
            return FAR
        rho2 = range_m * range_m - dz_m * dz_m
        px = o[0] + self.b[0] - float(anchor_xy[0])
        py = o[1] + self.b[1] - float(anchor_xy[1])
        dist = math.hypot(px, py)
        if rho2 <= 0.25 or dist < 0.5:  # overhead: the horizontal range says nothing
            self.counts[DEGENERATE] += 1
            return DEGENERATE
        rho = math.sqrt(rho2)
        ux, uy = px / dist, py / dist
        pxx, pxy, pyy = self.P
        cxx, cxy, cyy = anchor_cov
        slant = range_m / rho
        r = (
            (par.range_sigma_m * slant) ** 2
            + ux * ux * cxx + 2 * ux * uy * cxy + uy * uy * cyy
            + (self.speed_m_s * par.timing_s) ** 2
        )  # fmt: skip
        phx, phy = pxx * ux + pxy * uy, pxy * ux + pyy * uy  # P Hᵀ
        s = ux * phx + uy * phy + r
        innovation = rho - dist
        root = math.sqrt(s)
        if not -par.gate_short * root <= innovation <= par.gate_long * root:
            self.counts[GATED] += 1
            self.gated_in_row += 1
            if self.gated_in_row >= par.reinflate_after:
                self.gated_in_row = 0
                self.P[0] += par.reinflate_m**2
                self.P[2] += par.reinflate_m**2
            return GATED
        self.gated_in_row = 0
        kx, ky = phx / s, phy / s
        self.b[0] += kx * innovation
        self.b[1] += ky * innovation
        # Joseph form with A = I − K H: P ← A P Aᵀ + K R Kᵀ.
        a11, a12, a21, a22 = 1 - kx * ux, -kx * uy, -ky * ux, 1 - ky * uy
        m11, m12 = a11 * pxx + a12 * pxy, a11 * pxy + a12 * pyy
        m21, m22 = a21 * pxx + a22 * pxy, a21 * pxy + a22 * pyy
        self.P = [
            m11 * a11 + m12 * a12 + kx * kx * r,
            m11 * a21 + m12 * a22 + kx * ky * r,
            m21 * a21 + m22 * a22 + ky * ky * r,
        ]
        self.counts[USED] += 1
        return USED

    # ----- answers -----------------------------------------------------------------------------
    @property
    def offset(self) -> np.ndarray:
        return np.array(self.b)

    def position(self, odometry_xy: np.ndarray | None = None) -> np.ndarray:
        """The fused position p̂ = o + b of the latest (or the given) odometry."""
        o = self.odometry if odometry_xy is None else odometry_xy
        if o is None:
            return np.full(2, np.nan)
        return np.array([float(o[0]) + self.b[0], float(o[1]) + self.b[1]])

    @property
    def covariance(self) -> np.ndarray:
        pxx, pxy, pyy = self.P
        return np.array([[pxx, pxy], [pxy, pyy]])

    @property
    def sigma_m(self) -> float:
        """The larger semi-axis σ of the 2×2 covariance, m (a per-axis prior for the solve)."""
        pxx, pxy, pyy = self.P
        half = (pxx + pyy) / 2
        return math.sqrt(half + math.sqrt(((pxx - pyy) / 2) ** 2 + pxy * pxy))
