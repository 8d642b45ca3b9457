"""Watching the links: heartbeats both ways, loop health, vehicles out of control and base
stations whose UWB module fell silent.

A vehicle silent for ``heartbeat_lost_s`` is lost to the law and resumes if heard again under
velocity control; one that left velocity control is handed back once, then landed. A station
retired once the deployment was over starts the law loop again for the repair.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vehicle_bridge import BridgeError, SetpointError

from .slots import CONTROL_MODES, STEERED, Slot, SlotState

LAND_MODES = {"px4": "AUTO.LAND", "ardupilot": "LAND"}
MODE_GRACE_S = 1.0  # vehicle time out of velocity control before the GCS reacts
HEALTH_PERIOD_S = 5.0  # loop lag and setpoint rate go to events.jsonl this often


class FleetWatch:
    """Heartbeat loss and regain, and vehicles that left velocity control.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up.
    """

    async def _heartbeat_loop(self) -> None:
        """With a sped-up fleet, GCS heartbeats at 1 Hz of vehicle time (the bridge beats at
        1 Hz of wall time), so the vehicles' link-loss failsafes see the usual rate."""
        msg = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
        )
        period = self.clock.wall(1.0)
        while True:
            await asyncio.sleep(period)
            for link in self.net.links:
                link.broadcast(msg)

    async def _watch_loop(self) -> None:
        """Heartbeat loss and regain, and vehicles that left velocity control."""
        period = self.clock.wall(0.1)
        lost_after = self.clock.wall(self.fleet.timeouts.heartbeat_lost_s)
        health_every = self.clock.wall(HEALTH_PERIOD_S)
        window_start, max_lag, ticks0 = time.monotonic(), 0.0, self.net.streamer.ticks
        while True:
            due = time.monotonic() + period
            await asyncio.sleep(period)
            now = time.monotonic()
            max_lag = max(max_lag, now - due)
            if now - window_start >= health_every:  # is the loop keeping time?
                ticks = self.net.streamer.ticks
                self.log_event(
                    "gcs", "loop_health", None,
                    max_loop_lag_s=round(max_lag, 4),
                    setpoint_ticks_per_s=round((ticks - ticks0) / (now - window_start), 2),
                    streaming=len(self.net.streamer),
                )  # fmt: skip
                window_start, max_lag, ticks0 = now, 0.0, ticks
            self._check_stations()
            if self._pending_retired and self._law_task.done() and self.outcome is None:
                # Deployed, positioning tags: the engine must fly the repair.
                self.say("gcs run: a station was retired after deployment; flying the repair")
                self._law_task = self._spawn(self._law_loop(), "law")
            phase = self.output.phase if self.output is not None else None
            for slot in self.uavs:
                v = slot.vehicle
                last = v.telemetry.last_heartbeat
                silent = last is not None and now - last > lost_after
                if silent and not slot.silent:
                    slot.silent = True
                    self._on_silent(slot, phase)
                elif not silent and slot.silent:
                    slot.silent = False
                    self._on_heard_again(slot)
                if slot.state is SlotState.FLYING and not slot.silent:
                    self._check_mode(slot, now)

    def _on_silent(self, slot: Slot, phase) -> None:
        self.log_event("gcs", "vehicle_silent", slot.sysid, state=slot.state.value)
        if slot.state is SlotState.FLYING and (phase is None or phase[slot.uav] in STEERED):
            slot.state = SlotState.LOST
            self._pending_lost.append(slot.uav)
            with contextlib.suppress(SetpointError):  # if it still hears us, it hovers
                slot.vehicle.set_velocity_ned(0.0, 0.0, 0.0)

    def _on_heard_again(self, slot: Slot) -> None:
        v = slot.vehicle
        t = v.telemetry
        self.log_event("gcs", "vehicle_heard_again", slot.sysid, state=slot.state.value)
        if slot.state is not SlotState.LOST:
            return
        airborne = (t.altitude or 0.0) > 0.2 and t.armed
        if airborne and t.mode == CONTROL_MODES.get(v.flavor) and v.streaming:
            self._resume(slot)
        elif airborne and t.mode != LAND_MODES.get(v.flavor):
            # e.g. PX4's offboard-loss Hold: take it back once, then it resumes or lands.
            slot.reengage_task = self._spawn(self._reengage(slot), f"reengage {slot.sysid}")
        else:
            self.log_event("gcs", "vehicle_not_resumable", slot.sysid, mode=t.mode, armed=t.armed)
            if airborne:
                self._start_landing(slot, "came back landing")

    def _resume(self, slot: Slot) -> None:
        slot.state = SlotState.FLYING
        slot.out_of_control_since = None
        self._pending_regained.append(slot.uav)
        self.log_event("gcs", "vehicle_resumes", slot.sysid)

    def _check_mode(self, slot: Slot, now: float) -> None:
        v = slot.vehicle
        mode = v.telemetry.mode
        if slot.reengage_task is not None and not slot.reengage_task.done():
            return
        if mode == CONTROL_MODES[v.flavor] and v.streaming:
            slot.out_of_control_since = None
            return
        if slot.out_of_control_since is None:
            slot.out_of_control_since = now
            return
        if now - slot.out_of_control_since < self.clock.wall(MODE_GRACE_S):
            return
        slot.out_of_control_since = None
        self.log_event("gcs", "left_velocity_control", slot.sysid, mode=mode)
        if mode == LAND_MODES[v.flavor] or not v.telemetry.armed or slot.reengaged:
            slot.state = SlotState.FAILED
            self._pending_lost.append(slot.uav)
            self._start_landing(slot, f"left velocity control ({mode})")
            return
        slot.reengaged = True
        slot.reengage_task = self._spawn(self._reengage(slot), f"reengage {slot.sysid}")

    async def _reengage(self, slot: Slot) -> None:
        """Hand a vehicle that dropped out of velocity control back to it, or land it."""
        was_lost = slot.state is SlotState.LOST
        try:
            await slot.vehicle.start_velocity_control()
            self.log_event("gcs", "velocity_control_resumed", slot.sysid)
            if was_lost:
                self._resume(slot)
        except BridgeError as exc:
            self.log_event("gcs", "reengage_failed", slot.sysid, error=str(exc))
            slot.state = SlotState.FAILED
            if not was_lost:
                self._pending_lost.append(slot.uav)
            self._start_landing(slot, "could not resume velocity control")
