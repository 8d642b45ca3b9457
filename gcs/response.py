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
from numba import njit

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
        _observe(
            np.asarray(uavs, dtype=np.intp),
            np.ascontiguousarray(measured, dtype=float).reshape(-1, 2),
            np.ascontiguousarray(commanded, dtype=float).reshape(-1, 2),
            self.history,
            self.model,
            self.cost,
            self.weight,
            self.sum_c,
            self.sum_c2,
            self.seen,
            self.alpha,
            self.accel_step,
            self.forget,
        )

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


@njit(cache=True)
def _observe(
    uavs, measured, commanded, history, model, cost, weight, sum_c, sum_c2, seen, alpha,
    accel_step, forget,
):  # fmt: skip
    """One tick for UAVs ``uavs``: every grid model steps (the command sent d ticks before the
    last one drives each model of delay d: the docstring's recursion) and its miss against the
    velocity measured now is scored; then the command sent now enters the history."""
    depth, delays, taus = history.shape[1], model.shape[1], model.shape[2]
    for m in range(uavs.shape[0]):
        u = uavs[m]
        vx, vy = measured[m, 0], measured[m, 1]
        cx_now, cy_now = commanded[m, 0], commanded[m, 1]
        if not (
            np.isfinite(vx) and np.isfinite(vy) and np.isfinite(cx_now) and np.isfinite(cy_now)
        ):
            continue
        if not seen[u]:  # every model starts where the vehicle is, commands as if held
            for d in range(delays):
                for k in range(taus):
                    model[u, d, k, 0], model[u, d, k, 1] = vx, vy
            for j in range(depth):
                history[u, j, 0], history[u, j, 1] = vx, vy
            seen[u] = True
        else:
            for d in range(delays):
                cx, cy = history[u, d, 0], history[u, d, 1]
                for k in range(taus):
                    x, y = model[u, d, k, 0], model[u, d, k, 1]
                    sx, sy = alpha[k] * (cx - x), alpha[k] * (cy - y)
                    n = (sx * sx + sy * sy) ** 0.5
                    if n > accel_step:
                        sx, sy = sx * accel_step / n, sy * accel_step / n
                    x, y = x + sx, y + sy
                    model[u, d, k, 0], model[u, d, k, 1] = x, y
                    ex, ey = x - vx, y - vy
                    cost[u, d, k] = forget * cost[u, d, k] + ex * ex + ey * ey
        for j in range(depth - 1, 0, -1):
            history[u, j, 0], history[u, j, 1] = history[u, j - 1, 0], history[u, j - 1, 1]
        history[u, 0, 0], history[u, 0, 1] = cx_now, cy_now
        weight[u] = forget * weight[u] + 1.0
        sum_c[u, 0] = forget * sum_c[u, 0] + cx_now
        sum_c[u, 1] = forget * sum_c[u, 1] + cy_now
        sum_c2[u] = forget * sum_c2[u] + cx_now * cx_now + cy_now * cy_now
