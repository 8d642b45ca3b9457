"""The setpoint stream: the law's velocities, made safe, to the vehicles at the tick rate.

Each steered vehicle's command is the law's horizontal velocity (zero once stale or paused)
through the I/O-side safety filter (``gcs.safety``), plus altitude hold. The commands and the
velocities reported before them identify each vehicle's response lag (``gcs.response``),
which the filter then holds for. A command that is not finite is never sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

import numpy as np

from vehicle_bridge import SetpointError

from ..scans import resample_scan
from .slots import AIRBORNE_STATES, STEERED, Slot, SlotState

ALTITUDE_GAIN = 1.5  # 1/s: altitude hold while flying, as gcs simulate
RESPONSE_EVERY = 5  # setpoint ticks between refreshes of the vehicles' measured lags


class SetpointStream:
    """Shape and send every steered vehicle's setpoint.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up.
    """

    async def _setpoint_loop(self) -> None:
        """Compose every flying vehicle's setpoint at the tick rate: the law's horizontal
        velocity (zero if stale), plus altitude hold."""
        period = self.clock.wall(1.0 / self.fleet.setpoint_rate_hz)
        while True:
            if time.monotonic() - self._shaped_at >= 0.9 * period:  # the law tick did not
                self._shape_setpoints()
            await asyncio.sleep(period)

    def _shape_setpoints(self) -> None:
        """Every steered vehicle's setpoint: the law's horizontal velocity (zero once stale),
        through the I/O-side safety filter on the positions and scans of this moment, plus
        altitude hold."""
        self._shaped_at = time.monotonic()
        out = self.output
        fresh = (
            out is not None
            and self.paused_since is None
            and time.monotonic() - self.output_wall <= self.clock.wall(self.fleet.setpoint_stale_s)
        )
        steered: list[Slot] = []
        desired: list[tuple[float, float]] = []
        others: list[Slot] = []
        for slot in self.uavs:
            if slot.state is SlotState.FLYING and slot.vehicle.streaming:
                cmd = (0.0, 0.0)
                if fresh and slot.uav is not None and out.phase[slot.uav] in STEERED:
                    cmd = out.velocity[slot.uav]
                    if not np.isfinite(cmd).all():
                        self._fault_nonfinite(slot, cmd)
                        continue
                steered.append(slot)
                desired.append((float(cmd[0]), float(cmd[1])))
            elif slot.state in AIRBORNE_STATES and (slot.vehicle.telemetry.altitude or 0) > 0.2:
                others.append(slot)  # not steered but in the air: the others keep clear of it
        if not steered:
            return
        slots = steered + others
        for slot in slots:
            slot.update_position(self.clock.speedup)
        self._observe_scans(steered)
        positions = np.array([s.position[:2] for s in slots])
        velocity = np.zeros((len(slots), 2))
        velocity[: len(steered)] = desired
        velocity[len(steered) :] = np.array([s.velocity[:2] for s in others]).reshape(-1, 2)
        measured = np.array([s.velocity[:2] for s in slots]).reshape(-1, 2)
        is_steered = np.arange(len(slots)) < len(steered)
        known = (
            np.isfinite(positions).all(axis=1)
            & np.isfinite(velocity).all(axis=1)
            & np.isfinite(measured).all(axis=1)
        )
        safe = np.zeros_like(velocity)  # no position: hover
        sigma = self._position_sigmas()
        uavs = np.array([s.uav for s in slots])
        safe[known] = self.safety.filter(
            uavs[known], positions[known], velocity[known], is_steered[known], measured[known],
            None if sigma is None else sigma[uavs[known]],
        )  # fmt: skip
        self._identify_response(steered, known[: len(steered)], safe[: len(steered)])
        climb = self.mission.vehicle.climb_rate_m_s
        descend = self.mission.vehicle.descent_rate_m_s
        for slot, (vx, vy) in zip(steered, safe.tolist(), strict=False):
            v = slot.vehicle
            z = v.telemetry.altitude
            vz = 0.0 if z is None else ALTITUDE_GAIN * (self.altitude - z)
            vz = min(max(vz, -descend), climb)
            try:
                v.set_velocity_ned(vy, vx, -vz)
            except SetpointError as exc:
                self._fault_nonfinite(slot, (vx, vy, vz), str(exc))

    def _identify_response(self, steered: list[Slot], known: np.ndarray, sent: np.ndarray) -> None:
        """Feed the commands about to go out and the velocities reported before them to the
        response identifier; the safety filter holds each command for the vehicle's lag."""
        uavs = np.array([s.uav for s in steered], dtype=np.intp)[known]
        measured = np.array([s.velocity[:2] for s in steered]).reshape(-1, 2)[known]
        self.response.observe(uavs, measured, sent[known])
        self._response_ticks += 1
        if self._response_ticks % RESPONSE_EVERY:
            return
        lags = self.response.lags()
        self.safety.set_lags(lags)
        changed = np.isfinite(lags) & ~(np.abs(lags - self._logged_lag) < 0.2)
        for uav in np.flatnonzero(changed):
            self._logged_lag[uav] = lags[uav]
            fit = self.response.fit(int(uav))
            self.log_event(
                "gcs", "velocity_response", self.uavs[uav].sysid, lag_s=round(fit.lag_s, 2),
                delay_s=round(fit.delay_s, 2), time_constant_s=round(fit.time_constant_s, 2),
                rms_m_s=round(fit.rms_m_s, 3),
                hold_s=round(float(self.safety.hold_s[uav]), 2),
            )  # fmt: skip

    def _observe_scans(self, slots: list[Slot]) -> None:
        """Scans newer than the safety filter's last, at the vehicles' positions now."""
        uavs, positions, ranges = [], [], []
        sensor = self.mission.sensor
        for slot in slots:
            scan = slot.vehicle.telemetry.obstacle_distances
            if scan is not None and scan.receive_time > slot.safety_scan_time:
                slot.safety_scan_time = scan.receive_time
                if np.isfinite(slot.position[:2]).all():
                    uavs.append(slot.uav)
                    positions.append(slot.position[:2])
                    ranges.append(resample_scan(scan, sensor.sectors, sensor.max_range_m))
        if uavs:
            self.safety.observe(np.array(uavs), np.array(positions), np.array(ranges))

    def _fault_nonfinite(self, slot: Slot, cmd, error: str = "") -> None:
        """Never send it: hover, tell the law the vehicle is gone, land it."""
        v = slot.vehicle
        with contextlib.suppress(SetpointError):
            v.set_velocity_ned(0.0, 0.0, 0.0)
        self.log_event(
            "gcs", "fault", slot.sysid, problem="non-finite setpoint refused",
            command=[float(c) for c in cmd], error=error,
        )  # fmt: skip
        slot.state = SlotState.FAILED
        self._pending_lost.append(slot.uav)
        self._start_landing(slot, "non-finite setpoint")
