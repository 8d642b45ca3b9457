"""The deployment loop: the engine's ticks, on the law's clock.

Every tick gathers the live positions, fresh scans, the vehicles landed, lost and regained
and the stations retired since the last, awaits the engine's answer (``gcs.engine_process``),
applies it (events, new stations, take-offs, landings, setpoints), records the trajectory and
decides whether the deployment is over: deployed, out of time, or out of vehicles.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np

from .. import layers
from ..deployment import AIRBORNE, Phase
from ..engine_process import TickInput, TickOutput
from ..scans import engine_scan
from .documents import stations_doc
from .slots import Slot, SlotState

IDLE_GRACE_S = 5.0  # no UAV left to fly and no cover yet for this long: the objective failed
PHASE_CODE = {p: k for k, p in enumerate(Phase)}


class LawLoop:
    """Tick the engine and act on its answers.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up.
    """

    def _engine_time(self) -> float:
        """The law's clock: mission time since the first tick, less the time spent paused."""
        if self.deploy_start is None:
            return 0.0
        now = self.clock.now() if self.paused_since is None else self.paused_since
        return now - self.deploy_start - self.paused_total

    async def _law_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.clock.wall(1.0 / self.fleet.setpoint_rate_hz)
        if self.deploy_start is None:
            self.deploy_start = self.clock.now()
            self.log_event("gcs", "deployment_start", None)
        else:  # a repair once deployed: the law's clock goes on from where it was
            self.idle_since = None
            t = round(self._engine_time(), 3)
            self.log_event("gcs", "deployment_resumed", None, engine_t=t)
        start = loop.time()
        k = 0
        counted = self.slots_scheduled  # slots of earlier runs of this loop (a repair, a pause)
        previous_t = None
        while True:
            if not self._resumed.is_set():
                if not await self._wait_resumed():
                    return
                counted = self.slots_scheduled
                start, k, previous_t = loop.time(), 0, None
            due = start + k * period
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            t = self._engine_time()
            dt = 1.0 / self.fleet.setpoint_rate_hz if previous_t is None else t - previous_t
            previous_t = t
            inp = self._gather(t, dt)
            out = await self.engine.tick(inp)
            self._apply(out, t)
            finished = loop.time()
            self.ticks += 1
            self.max_step_s = max(self.max_step_s, out.step_s)
            self.step_times.append(out.step_s)
            self.tick_times.append(finished - due)
            if finished <= due + period:
                self.slots_on_time += 1
            k = max(k + 1, math.floor((finished - start) / period) + 1)
            self.slots_scheduled = counted + k
            self._record(t)
            if self._check_end(t, out):
                return

    def _gather(self, t: float, dt: float) -> TickInput:
        n = len(self.uavs)
        positions = np.zeros((n, 2))
        velocities = np.zeros((n, 2))
        scan_uavs, scan_pos, scan_ranges, scan_localized = [], [], [], []
        phase = self.output.phase if self.output is not None else None
        sensor = self.mission.sensor
        for slot in self.uavs:
            slot.update_position(self.clock.speedup)
            i = slot.uav
            positions[i] = slot.position[:2]
            velocities[i] = slot.velocity[:2] if slot.state is SlotState.FLYING else 0.0
            scan = slot.vehicle.telemetry.obstacle_distances
            if (
                scan is not None
                and scan.receive_time > slot.last_scan_time
                and slot.state is SlotState.FLYING
                and (phase is None or phase[i] in AIRBORNE)
                and slot.position[2] > 0.05
            ):
                slot.last_scan_time = scan.receive_time
                scan_uavs.append(i)
                scan_pos.append(slot.position[:2])
                ranges, localized = engine_scan(scan, sensor.sectors, sensor.max_range_m)
                scan_ranges.append(ranges)
                scan_localized.append(localized)
                source = getattr(scan, "source", "obstacle_distance")
                self.scan_sources[source] = self.scan_sources.get(source, 0) + 1
        bad = ~np.isfinite(positions).all(axis=1)
        if bad.any():  # no position yet: the start point
            positions[bad] = self.start_positions[bad]
        inp = TickInput(
            t,
            dt,
            positions,
            velocities,
            np.array(scan_uavs, dtype=np.intp),
            np.array(scan_pos).reshape(-1, 2),
            np.array(scan_ranges).reshape(-1, sensor.sectors),
            self._pending_landed,
            self._pending_lost,
            self._pending_regained,
            None if all(scan_localized) else np.array(scan_localized, dtype=bool),
            spares_home=self._spares_home_requested,
            hazards=self._pending_hazards,
            position_sigma_m=self._position_sigmas(),
            want_map=not self.beliefs or t - self.beliefs[-1].t >= layers.MAP_PERIOD_S,
            retired=self._pending_retired,
            want_state=self._checkpoint_due(),
        )
        self._pending_landed, self._pending_lost, self._pending_regained = [], [], []
        self._pending_hazards, self._pending_retired = [], []
        self._spares_home_requested = False
        return inp

    def _position_sigmas(self) -> np.ndarray | None:
        """(N,) each vehicle's fused σ where the GCS fuses UWB with odometry, else None."""
        if self.aiding is None:
            return None
        sigma = np.zeros(len(self.uavs))
        for slot in self.uavs:
            fused = self.aiding.filters.get(slot.entry.uwb_node)
            if fused is not None and slot.uav is not None:
                sigma[slot.uav] = fused.sigma_m
        return sigma

    def _apply(self, out: TickOutput, t: float) -> None:
        previous = self.output
        self.output = out
        self.output_wall = time.monotonic()
        if out.belief is not None:
            self.beliefs.append(out.belief)
        for event in out.events:
            sysid = self.uavs[event.uav].sysid if event.uav is not None else None
            self.reserve_released |= event.kind == "reserve_released"
            self.log_event(
                "engine", event.kind, sysid, engine_t=round(event.t, 3), uav=event.uav,
                **event.detail,
            )  # fmt: skip
        # Stations come and go (a retirement may leave as many as there were).
        changed = previous is None or [u for u, _ in previous.stations] != [
            u for u, _ in out.stations
        ]
        if changed:
            for uav, position in out.stations:
                slot = self.uavs[uav]
                node = slot.entry.uwb_node
                # The start box's three are surveyed: the network's fixed frame.
                self.network_solver.add_station(
                    node, position, slot.first_three, slot.landing_sigma_m
                )
                self.positioning.set_anchor(node, *self.network_solver.network.anchor(node))
                self.silence.watch(node, self.clock.now())
                self.station_faults.watch(slot.sysid)
            self.run_dir.write_json(
                "base_stations.json", stations_doc(out, self.uavs, self.network_solver.network)
            )
        for uav in out.take_off:  # landed, flown again for a repair
            self._relaunch(self.uavs[uav])
        for uav in out.land:
            slot = self.uavs[uav]
            if slot.first_three and slot.state is SlotState.GROUND:
                self._register_grounded(slot)
            elif slot.state is SlotState.FLYING:
                self._start_landing(slot, out.phase[uav].value, register=True)
            elif self._relaunching(slot):  # not up yet: it lands once it is
                reason = out.phase[uav].value
                self._spawn(self._land_after_relaunch(slot, reason), f"land {slot.sysid} later")
        self._shape_setpoints()
        self._checkpoint(out, changed)  # gcs.mission.resume: what a restart takes over

    def _record(self, t: float) -> None:
        pos = np.array([s.position for s in self.uavs], dtype=np.float32)
        codes = np.array([PHASE_CODE[p] for p in self.output.phase], dtype=np.int8)
        self._traj_t.append(t)
        self._traj_pos.append(pos)
        self._traj_phase.append(codes)

    def _check_end(self, t: float, out: TickOutput) -> bool:
        """End the law loop (and, with exit_when_deployed, the mission) when it is over."""
        if out.cover_time is not None and not self.cover_reported:
            self.cover_reported = True
            again = " again (repaired)" if self.stations_retired else ""
            self.say(f"gcs run: cover objective met{again} at t = {out.cover_time:.1f} s")
        elif out.cover_time is None:  # a retirement took it away: say so when it is back
            self.cover_reported = False
        if out.settled and self.settled_at is None:
            self.settled_at = t
        reason = None
        if out.settled and all(self._done_flying(s) for s in self.uavs):
            self.log_event("gcs", "deployed", None, engine_t=round(t, 3))
            if self.exit_when_deployed:
                self.outcome = (0, "deployed: cover objective met and every vehicle landed")
                self.stop.set()
            else:
                self.say("gcs run: deployed; positioning tags until Ctrl-C")
            return True
        if t > self.time_limit_s:  # whatever else holds, the time limit ends the run
            reason = (
                f"time limit {self.time_limit_s:g} s reached before the cover objective"
                if out.cover_time is None
                else f"time limit {self.time_limit_s:g} s reached before every vehicle landed"
            )
        idle = (Phase.STATION, Phase.PARKED, Phase.LOST, Phase.RETIRED)
        active = [p for p in out.phase if p not in idle]
        if active or self._pending_landed or out.cover_time is not None:
            self.idle_since = None
        elif self.idle_since is None:
            self.idle_since = t
        elif t - self.idle_since > IDLE_GRACE_S:  # the engine has had its refreshes: it's over
            lost = int(sum(p is Phase.LOST for p in out.phase))
            if out.exploration_starved:
                reason = f"too many vehicles lost: {lost} lost before the floor was explored"
            elif out.short_of_vehicles:
                reason = (
                    f"fleet too small for the floor: all {len(out.stations)} stations landed "
                    f"({lost} vehicles lost) and the plan needs more for 3-LOS cover "
                    "(`gcs oracle --scenario S` bounds how many)"
                )
            else:
                reason = f"no vehicle left to deploy ({lost} lost) before the cover objective"
        if reason is not None:
            self.log_event("gcs", "objective_failed", None, reason=reason)
            self.say(f"gcs run: {reason}; landing the fleet")
            self.outcome = (1, reason)
            for slot in self.uavs:
                if slot.state in (SlotState.FLYING, SlotState.LOST, SlotState.LAUNCHING):
                    self._start_landing(slot, "objective failed")
            if self.exit_when_deployed or t > self.time_limit_s:
                self.stop.set()  # shutdown lands whatever is still in the air
            return True
        return False

    def _done_flying(self, slot: Slot) -> bool:
        if slot.state in (SlotState.LANDED, SlotState.GROUND, SlotState.ABSENT):
            return True
        if slot.state in (SlotState.LOST, SlotState.FAILED):
            return slot.landing_task is None or slot.landing_task.done()
        return False
