"""Tracking EKF for a firefighter's tag: 2-D constant velocity, one scalar update per range.

State x = [p_x, p_y, v_x, v_y] (m, m/s). Prediction over dt with continuous white acceleration noise
of spectral density q (m²/s³), through filterpy's ``KalmanFilter.predict``:

    F = [[I, dt·I], [0, I]],   Q = q·[[dt³/3·I, dt²/2·I], [dt²/2·I, dt·I]]
    x ← F x,   P ← F P Fᵀ + Q

Each range d to anchor a is a scalar measurement, as the Crazyflie LPS kalman core applies
them (bitcraze crazyflie-firmware, ``kalman_core/mm_distance.c``):

    h(x) = ‖p − a‖,   H = [(p − a)ᵀ/‖p − a‖, 0, 0]
    ν = d − h(x),     S = H P Hᵀ + R,   R = σ² + uᵀ C_a u
    K = P Hᵀ / S,     x ← x + K ν,      P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ   (Joseph form)

with u = (p − a)/‖p − a‖ and C_a the anchor's 2×2 position covariance (the network solve's):
its uncertainty along the line of sight counts as range noise. Each range is taken as
independent of the last, though the anchor's error repeats from one to the next (a
Schmidt–Kalman filter would carry it as a consider state), so the filter still grows more
confident than the anchors allow over many updates; the inflation keeps a few ranges to a
poorly located anchor from outweighing the others.

Gating: a range is applied only if its normalised innovation ν²/S is below the χ²(1) quantile
``gate_chi2`` (default 9, i.e. 3σ), and only if the receiver does not flag it NLOS
(rx − fp > 6 dB). As in the firmware's TDoA outlier filter (``outlierFilterTdoa.c``), a filter
that has rejected ``reopen_after`` ranges in a row is assumed lost and lets the next range
through: the filter opens, its position variance is raised to at least ``reopen_std_m``², and
it applies every range until ``reopen_after`` in a row pass the gate again, so it re-converges
instead of gating everything forever.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter


@dataclass(frozen=True)
class RangeUpdate:
    """What happened to one range: applied, and its normalised innovation ν²/S."""

    applied: bool
    nis: float


class TagTracker:
    """Constant-velocity EKF over ranges to known anchors (see the module docstring)."""

    def __init__(
        self,
        position: np.ndarray,
        sigma_m: float = 0.1,
        accel_noise: float = 1.0,
        position_std_m: float = 1.0,
        velocity_std_m_s: float = 1.0,
        gate_chi2: float = 9.0,
        reopen_after: int = 20,
        reopen_std_m: float = 10.0,
    ) -> None:
        if sigma_m <= 0 or accel_noise < 0 or gate_chi2 <= 0:
            raise ValueError("sigma_m and gate_chi2 must be positive, accel_noise non-negative")
        self.kf = KalmanFilter(dim_x=4, dim_z=1)
        self.kf.x = np.array([*np.asarray(position, dtype=float)[:2], 0.0, 0.0])
        self.kf.P = np.diag([position_std_m**2] * 2 + [velocity_std_m_s**2] * 2)
        self.sigma_m = sigma_m
        self.accel_noise = accel_noise
        self.gate_chi2 = gate_chi2
        self.reopen_after = reopen_after
        self.reopen_std_m = reopen_std_m
        self.is_open = False
        self._dt = float("nan")
        self._f = self._q = np.eye(4)
        self.rejected_in_a_row = 0
        self.passed_in_a_row = 0
        self.applied = 0
        self.rejected = 0

    @property
    def position(self) -> np.ndarray:
        return self.kf.x[:2].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x[2:].copy()

    @property
    def covariance(self) -> np.ndarray:
        return self.kf.P.copy()

    def predict(self, dt: float) -> None:
        """Advance the state by ``dt`` seconds."""
        if not (dt >= 0 and np.isfinite(dt)):
            raise ValueError(f"dt must be finite and non-negative, got {dt}")
        if dt == 0:
            return
        if dt != self._dt:  # ranges usually arrive at a fixed rate: build F and Q once
            f = np.eye(4)
            f[0, 2] = f[1, 3] = dt
            eye = np.eye(2)
            q = self.accel_noise * np.block(
                [[dt**3 / 3 * eye, dt**2 / 2 * eye], [dt**2 / 2 * eye, dt * eye]]
            )
            self._dt, self._f, self._q = dt, f, q
        f, q = self._f, self._q
        self.kf.predict(F=f, Q=q)

    def update_range(
        self,
        anchor: np.ndarray,
        range_m: float,
        nlos_hint: bool = False,
        anchor_cov: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> RangeUpdate:
        """Apply one range to ``anchor`` (2,) unless it is NaN, NLOS-hinted or gated out;
        ``anchor_cov`` the anchor's position covariance (xx, xy, yy), m²."""
        if not np.isfinite(range_m) or nlos_hint:
            self.rejected += 1
            return RangeUpdate(False, float("nan"))
        diff = self.kf.x[:2] - np.asarray(anchor, dtype=float)[:2]
        predicted = float(np.hypot(*diff))
        h = np.zeros((1, 4))
        h[0, :2] = diff / predicted if predicted > 1e-9 else (1.0, 0.0)
        ux, uy = h[0, 0], h[0, 1]
        cxx, cxy, cyy = anchor_cov
        r = self.sigma_m**2 + ux * ux * cxx + 2.0 * ux * uy * cxy + uy * uy * cyy
        innovation = range_m - predicted
        s = float((h @ self.kf.P @ h.T)[0, 0]) + r
        nis = innovation**2 / s
        if self.is_open:
            self.passed_in_a_row = self.passed_in_a_row + 1 if nis <= self.gate_chi2 else 0
            self.is_open = self.passed_in_a_row < self.reopen_after
        elif nis > self.gate_chi2:
            self.rejected_in_a_row += 1
            self.rejected += 1
            if self.rejected_in_a_row >= self.reopen_after:
                self._open()
            return RangeUpdate(False, nis)
        self.rejected_in_a_row = 0
        k = self.kf.P @ h.T / s
        self.kf.x = self.kf.x + k[:, 0] * innovation
        i_kh = np.eye(4) - k @ h
        self.kf.P = i_kh @ self.kf.P @ i_kh.T + r * (k @ k.T)
        self.applied += 1
        return RangeUpdate(True, nis)

    def _open(self) -> None:
        """Assume the filter is lost: inflate the position variance and accept every range."""
        self.is_open = True
        self.passed_in_a_row = 0
        self.rejected_in_a_row = 0
        for i in (0, 1):
            self.kf.P[i, i] = max(self.kf.P[i, i], self.reopen_std_m**2)
