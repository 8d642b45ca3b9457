"""Operator control of a running mission (the channel is ``gcs.operator``).

Status, abort, pause and resume (a pause stops the law's clock, not the run's), spares home,
and landing one vehicle or all.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import numpy as np

from ..hazard import check_polygon
from .slots import SlotState


class OperatorControl:
    """Answer the operator's commands.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up.
    """

    def _log_operator(self, **detail: Any) -> None:
        self.log_event("operator", "command", detail.pop("sysid", None), **detail)

    async def _on_operator(self, request: dict[str, Any]) -> dict[str, Any]:
        command = request["command"]
        if command == "status":
            return {"ok": True} | self._status()
        if command == "abort":
            self.say("gcs run: operator abort; landing every airborne vehicle where it is")
            if self.outcome is None:
                self.outcome = (3, "operator abort")
            self.stop_reason = "operator abort"
            self.stop.set()
            return {"ok": True}
        if self.deploy_start is None:
            return {"ok": False, "reason": "the deployment has not started"}
        if command == "pause":
            if self.paused_since is not None:
                return {"ok": False, "reason": "already paused"}
            self.paused_since = self.clock.now()
            self._resumed.clear()
            self._shape_setpoints()  # hover now, not at the next tick
            self.say("gcs run: paused by the operator: every steered vehicle hovers")
            return {"ok": True, "engine_t": round(self._engine_time(), 3)}
        if command == "resume":
            if self.paused_since is None:
                return {"ok": False, "reason": "not paused"}
            self.paused_total += self.clock.now() - self.paused_since
            self.paused_since = None
            self._resumed.set()
            self.say("gcs run: resumed by the operator")
            return {"ok": True, "engine_t": round(self._engine_time(), 3)}
        if command == "spares-home":
            self._spares_home_requested = True
            return {"ok": True}
        if command == "hazard":
            t = self._engine_time()
            try:  # the setpoint filter keeps off it at once; the engine at its next tick
                polygon = check_polygon(request["polygon"], self.mission.area)
                self.safety.declare_hazard(polygon, t)
            except ValueError as exc:
                return {"ok": False, "reason": str(exc)}
            self._pending_hazards.append(polygon)
            self.hazards_declared.append(polygon)
            self.say(f"gcs run: hazard zone declared by the operator at t = {t:.1f} s")
            return {"ok": True, "engine_t": round(t, 3)}
        targets = self.uavs if command == "land-all" else [self.by_sysid.get(request["sysid"])]
        if targets == [None]:
            return {"ok": False, "reason": f"no vehicle with sysid {request['sysid']}"}
        airborne = [s for s in targets if s.state in (SlotState.FLYING, SlotState.LAUNCHING)]
        if not airborne:
            states = ", ".join(f"{s.sysid}: {s.state.value}" for s in targets)
            return {"ok": False, "reason": f"no vehicle airborne under the GCS ({states})"}
        for slot in airborne:
            if slot.uav is not None:
                self._pending_lost.append(slot.uav)  # the plan goes on without it
            self._start_landing(slot, "operator")
        return {"ok": True, "landing": [s.sysid for s in airborne]}

    async def _wait_resumed(self) -> bool:
        """Wait out a pause; False if the time limit (which a pause does not stop) ran out."""
        while not self._resumed.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._resumed.wait(), 0.5)
            if self.clock.now() - self.deploy_start > self.time_limit_s:
                reason = f"time limit {self.time_limit_s:g} s reached while paused"
                self.log_event("gcs", "objective_failed", None, reason=reason)
                self.say(f"gcs run: {reason}; landing the fleet")
                self.outcome = (1, reason)
                self.stop.set()
                return False
        return True

    def _status(self) -> dict[str, Any]:
        phases = list(self.output.phase) if self.output is not None else []  # none yet: launch
        return {
            "paused": self.paused_since is not None,
            "engine_t": round(self._engine_time(), 3),
            "vehicles": [
                {
                    "sysid": s.sysid,
                    "state": s.state.value,
                    "phase": phases[s.uav].value
                    if s.uav is not None and s.uav < len(phases)
                    else None,
                    "speed_m_s": round(float(np.hypot(*s.velocity[:2])), 3),
                }
                for s in self.slots
            ],
        }
