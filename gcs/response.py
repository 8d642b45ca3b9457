"""Online identification of how late each UAV follows its velocity setpoints.

The safety filter (``gcs.safety``) caps closing speeds at what can be braked away, assuming a
vehicle flies the commanded velocity at once. Real autopilots do not: from SITL tlogs of
FireField's own runs, PX4 SIH's offboard velocity loop follows a first-order lag of 0.7–1.0 s,
ArduCopter SITL's GUIDED a 0.2–0.3 s delay plus a 0.3 s lag (docs/vehicle_response.md). A
vehicle with lag L still flies at its old speed for about L after it is told to brake: L·v
more metres towards the wall. The ground station measures L per vehicle from what it sent and
what the vehicle reported, and the safety filter holds each command that much longer.

Model, per UAV and horizontal axis, at the setpoint period Δ (vehicle time), with ``c`` the
commands sent, ``v`` the reported velocity and ``a`` the acceleration the vehicle can give::

    x(t+Δ) = x(t) + clip(α·(c(t − d) − x(t)), a·Δ),     α = 1 − exp(−Δ/τ)   (α = 1 at τ = 0)
    J(d, τ) = Σ_t λ^(T−t)·|x(t) − v(t)|²                 (forgetting λ per tick)

evaluated on a grid of delays d (whole ticks) and time constants τ, every grid point's model
run side by side (recursive least squares over a grid: one vectorised update per tick). The
lag reported is the largest d + τ whose J is within ``tolerance`` of the best: the fit cannot
tell those apart, and the safety filter must assume the slower one. A UAV's estimate counts
only once its commands moved enough to show its response: weighted variance of ``c`` at least
``min_variance`` over at least ``min_samples`` ticks, and the best model explains most of it
(J_min ≤ ``max_misfit``·variance·Σw).

Pure arrays in and out: no I/O, no clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DELAY_TICKS = np.arange(0, 11)  # 0–1.0 s at 10 Hz
TIME_CONSTANTS_S = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.3, 1.6, 2.0])


@dataclass(frozen=True)
class ResponseFit:
    """One UAV's identified velocity response."""

    delay_s: float
    time_constant_s: float
    lag_s: float  # the conservative d + τ the safety filter assumes
    rms_m_s: float  # residual of the best model
    samples: float  # forgetting-weighted tick count


class ResponseIdentifier:
    """Delay and first-order lag of every UAV's velocity tracking, identified online."""

    def __init__(
        self,
        uavs: int,
        period_s: float,
        accel_m_s2: float,
        *,
        memory_s: float = 30.0,
        min_samples: float = 50.0,
        min_variance: float = 0.04,
        max_misfit: float = 0.5,
        tolerance: float = 0.1,
    ) -> None:
        self.period_s = period_s
        self.accel_step = accel_m_s2 * period_s
        self.forget = float(np.exp(-period_s / memory_s))
        self.min_samples = min_samples
        self.min_variance = min_variance
        self.max_misfit = max_misfit
        self.tolerance = tolerance
        taus = TIME_CONSTANTS_S
        self.alpha = np.where(taus > 0, 1.0 - np.exp(-period_s / np.maximum(taus, 1e-9)), 1.0)
        grid_d, grid_t = np.meshgrid(DELAY_TICKS * period_s, taus, indexing="ij")
        self.grid_lag = (grid_d + grid_t).ravel()
        self.grid_delay, self.grid_tau = grid_d.ravel(), grid_t.ravel()
        depth = int(DELAY_TICKS.max()) + 1
        self.history = np.zeros((uavs, depth, 2))  # commands sent, newest first
        self.model = np.zeros((uavs, len(DELAY_TICKS), len(taus), 2))
        self.cost = np.zeros((uavs, len(DELAY_TICKS), len(taus)))
        self.weight = np.zeros(uavs)  # Σw
        self.sum_c = np.zeros((uavs, 2))  # Σw·c
        self.sum_c2 = np.zeros(uavs)  # Σw·|c|²
        self.seen = np.zeros(uavs, dtype=bool)

    def observe(self, uavs: np.ndarray, measured: np.ndarray, commanded: np.ndarray) -> None:
        """One setpoint tick: ``measured`` (M, 2) velocities now, then ``commanded`` (M, 2) sent.

        ``uavs`` are the steered UAVs of this tick; the others keep their state. Non-finite
        rows are skipped.
        """
        uavs = np.asarray(uavs, dtype=np.intp)
        ok = np.isfinite(measured).all(axis=1) & np.isfinite(commanded).all(axis=1)
        uavs, measured, commanded = uavs[ok], measured[ok], commanded[ok]
        if len(uavs) == 0:
            return
        fresh = ~self.seen[uavs]
        if fresh.any():  # every model starts where the vehicle is, commands as if held
            new = uavs[fresh]
            self.model[new] = measured[fresh][:, None, None, :]
            self.history[new] = measured[fresh][:, None, :]
            self.seen[new] = True
        old = uavs[~fresh]
        if len(old):
            self._update(old, measured[~fresh])
        self.history[uavs, 1:] = self.history[uavs, :-1]
        self.history[uavs, 0] = commanded
        f = self.forget
        self.weight[uavs] = f * self.weight[uavs] + 1.0
        self.sum_c[uavs] = f * self.sum_c[uavs] + commanded
        self.sum_c2[uavs] = f * self.sum_c2[uavs] + np.einsum("ij,ij->i", commanded, commanded)

    def _update(self, uavs: np.ndarray, measured: np.ndarray) -> None:
        # The command sent d ticks before the last one drives every model of delay d.
        driving = self.history[uavs][:, DELAY_TICKS, None, :]  # (M, D, 1, 2)
        x = self.model[uavs]
        step = self.alpha[None, None, :, None] * (driving - x)
        norm = np.sqrt(np.einsum("...k,...k->...", step, step))[..., None]
        step *= np.minimum(1.0, self.accel_step / np.maximum(norm, 1e-12))
        x += step
        self.model[uavs] = x
        miss = x - measured[:, None, None, :]
        self.cost[uavs] = self.forget * self.cost[uavs] + np.einsum("...k,...k->...", miss, miss)

    def lags(self) -> np.ndarray:
        """Identified lag d + τ per UAV, s; NaN where its response is not yet identified."""
        w = np.maximum(self.weight, 1e-12)
        mean = self.sum_c / w[:, None]
        variance = self.sum_c2 / w - np.einsum("ij,ij->i", mean, mean)
        cost = self.cost.reshape(len(w), -1)
        best = cost.min(axis=1)
        identified = (
            (self.weight >= self.min_samples)
            & (variance >= self.min_variance)
            & (best <= self.max_misfit * variance * w)
        )
        close = cost <= (1.0 + self.tolerance) * best[:, None] + 1e-12
        lag = np.where(close, self.grid_lag[None, :], -np.inf).max(axis=1)
        return np.where(identified, lag, np.nan)

    def fit(self, uav: int) -> ResponseFit | None:
        """The identified response of one UAV, or None before it is identified."""
        lag = self.lags()[uav]
        if not np.isfinite(lag):
            return None
        cost = self.cost[uav].ravel()
        k = int(np.argmin(cost))
        w = max(float(self.weight[uav]), 1e-12)
        return ResponseFit(
            delay_s=float(self.grid_delay[k]),
            time_constant_s=float(self.grid_tau[k]),
            lag_s=float(lag),
            rms_m_s=float(np.sqrt(cost[k] / w / 2.0)),
            samples=w,
        )
