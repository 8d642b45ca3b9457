"""A vehicle's life in the mission: heard, preflighted, launched, landed, disarmed.

Open the links and wait for the vehicles, check them before flight, create the engine over
the vehicles that passed, arm and take off all but the first three, take off again a landed
vehicle the engine flies for a repair, land a vehicle (and, for a station, register it with
the engine), and disarm those armed on the floor at the end.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vehicle_bridge import BridgeError, CommandError, LinkOpenError, Network, Vehicle

from .. import preflight
from ..engine_process import EngineProcess, EngineStartError
from ..response import ResponseIdentifier
from ..safety import SetpointSafety
from .slots import CONTROL_MODES, MissionError, Slot, SlotState

LAND_ATTEMPTS = 3  # NAV_LAND transactions (each already retried by the bridge)
PREFLIGHT_REPORT_S = 5.0  # wall s between preflight progress lines


class VehicleLifecycle:
    """Connect, preflight, launch and land the fleet's vehicles.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up.
    """

    # ----- links and vehicles ----------------------------------------------------------------
    async def _connect(self) -> None:
        fleet = self.fleet
        k = fleet.speedup
        key = fleet.signing.key_file if fleet.signing else None
        try:
            self.net = Network(
                [v.url for v in fleet.vehicles],
                signing_key=key,
                tlog_dir=self.run_dir.tlog_dir,
                on_event=self._on_bridge_event,
                setpoint_rate_hz=fleet.setpoint_rate_hz * k,
                heartbeat_lost_s=fleet.timeouts.heartbeat_lost_s / k,
            )
        except BridgeError as exc:
            raise MissionError(str(exc)) from None
        self._install_tap(self.net)
        try:
            await self.net.start()
        except LinkOpenError as exc:
            self.net = None
            raise MissionError(str(exc)) from None
        self.log_event("gcs", "links_open", None, urls=[s.url for s in self.net.specs])

    async def _wait_for_vehicles(self) -> list[Slot]:
        net = self.net
        wanted = {s.sysid for s in self.slots}
        self.say(f"gcs run: waiting for {len(wanted)} vehicle(s)")
        missing = await net.wait_for_vehicles(wanted, self.fleet.timeouts.connect_s)
        for slot in self.slots:
            slot.vehicle = net.vehicles.get(slot.sysid)
            if slot.vehicle is not None:
                slot.state = SlotState.GROUND
        if missing:
            lines = [
                f"  sysid {s.sysid} at {s.entry.url}" for s in self.slots if s.sysid in missing
            ]
            problem = self._signing_problem()
            message = (
                f"{len(missing)} of {len(wanted)} vehicle(s) not heard within "
                f"{self.fleet.timeouts.connect_s:g} s:\n" + "\n".join(lines)
            )
            if problem:
                message += f"\n{problem}"
            self.log_event("gcs", "vehicles_missing", None, sysids=sorted(missing))
            if not self.allow_partial or problem:
                raise MissionError(message)
            self.say(f"gcs run: going on without them (--allow-partial)\n{message}")
        self._check_signing()
        return [s for s in self.slots if s.vehicle is not None]

    def _signing_problem(self) -> str:
        refused = sum(link.codec.counters.bad_signature for link in self.net.links)
        if refused:
            return (
                f"{refused} frame(s) were refused for a missing or wrong signature: the "
                "vehicles' signing key differs from the fleet file's (or they do not sign)"
            )
        return ""

    def _check_signing(self) -> None:
        if self.signed_unkeyed:
            raise MissionError(
                f"vehicle(s) {sorted(self.signed_unkeyed)} sign their MAVLink frames but the "
                "fleet file has no signing key: they would refuse every command "
                "(add signing: {key_file: ...})"
            )

    # ----- preflight -------------------------------------------------------------------------
    def _preflight_problems(self, slot: Slot) -> list[str]:
        start = slot.position[:2] if slot.update_position(self.clock.speedup) else None
        return preflight.vehicle_problems(
            slot.vehicle,
            self.sys_status.get(slot.sysid),
            start,
            self.mission.area,
            heartbeat_lost_s=self.clock.wall(self.fleet.timeouts.heartbeat_lost_s),
            position_stale_s=self.clock.wall(2.0),
            min_battery_percent=self.fleet.min_battery_percent,
            flown_flavors=set(CONTROL_MODES),
        )

    async def _preflight(self, present: list[Slot]) -> None:
        if len(present) < 3:
            raise MissionError(f"only {len(present)} vehicle(s): the first three stations need 3")

        async def ask(slot: Slot) -> None:
            rates = preflight.stream_rates(slot.vehicle.autopilot, self.mission.sensor.rate_hz)
            try:
                await slot.vehicle.request_rates(rates)
            except (BridgeError, ValueError) as exc:  # the defaults may do: note and go on
                self.log_event("gcs", "rates_not_set", slot.sysid, error=str(exc))

        await asyncio.gather(*(ask(s) for s in present))
        asking: dict[int, asyncio.Task] = {}
        start = time.monotonic()
        deadline = start + self.clock.wall(self.fleet.timeouts.preflight_s)
        next_report = start + PREFLIGHT_REPORT_S
        while True:
            problems = {s.sysid: self._preflight_problems(s) for s in present}
            failing = {k: p for k, p in problems.items() if p}
            now = time.monotonic()
            if not failing or now >= deadline or self.stop.is_set():
                break
            if now >= next_report:  # e.g. SITL's EKF warming up for ~40 s: say what for
                next_report = now + PREFLIGHT_REPORT_S
                self.say(preflight.progress_line(failing, now - start, deadline - now))
                # A lossy link may have dropped a rate request (REQUEST_DATA_STREAM has no
                # ACK): ask again those still waiting, without holding up this loop.
                for slot in present:
                    if slot.sysid in failing and (
                        slot.sysid not in asking or asking[slot.sysid].done()
                    ):
                        asking[slot.sysid] = self._spawn(ask(slot), f"rates {slot.sysid}")
            await asyncio.sleep(0.1)
        for task in asking.values():
            task.cancel()
        for slot in present:
            self.log_event(
                "gcs", "preflight", slot.sysid, ok=not problems[slot.sysid],
                problems=problems[slot.sysid], flavor=slot.vehicle.flavor,
                obstacle_sources=sorted(slot.vehicle.telemetry.obstacle_sources),
            )  # fmt: skip
        heard: dict[str, list[int]] = {}
        for slot in present:
            for source in sorted(slot.vehicle.telemetry.obstacle_sources):
                heard.setdefault(source, []).append(slot.sysid)
        if heard:
            self.say(
                "gcs run: obstacle ranges from "
                + "; ".join(
                    f"{src} (sysid {preflight.id_ranges(ids)})" for src, ids in heard.items()
                )
            )
        if failing:
            lines = "\n".join(f"  sysid {k}: {'; '.join(p)}" for k, p in failing.items())
            message = f"preflight failed for {len(failing)} vehicle(s):\n{lines}"
            if not self.allow_partial or len(present) - len(failing) < 3:
                raise MissionError(message)
            self.say(f"gcs run: going on without them (--allow-partial)\n{message}")
            for slot in present:
                if slot.sysid in failing:
                    slot.state = SlotState.ABSENT
                    slot.vehicle = None

    async def _create_engine(self) -> None:
        ready = [s for s in self.slots if s.vehicle is not None and s.state is SlotState.GROUND]
        for k, slot in enumerate(ready):
            slot.uav = k
            slot.update_position(self.clock.speedup)
        self.uavs = ready
        start = np.array([s.position[:2] for s in ready])
        self.start_positions = start
        self.say(
            "gcs run: starting the deployment engine (on a machine's first run it compiles its "
            "kernels: a minute or more)"
        )
        loop = asyncio.get_running_loop()  # starting a process takes a second: off the loop
        try:
            self.engine = await loop.run_in_executor(None, EngineProcess, self.mission, start)
        except EngineStartError as exc:
            raise MissionError(str(exc)) from None
        for uav in self.engine.first_three:
            ready[uav].first_three = True
        self._make_filters(len(ready))
        self.log_event(
            "gcs", "engine_created", None, uavs=len(ready),
            sysids=[s.sysid for s in ready],
            first_three=[ready[u].sysid for u in self.engine.first_three],
            start_positions=start.round(3).tolist(),
        )  # fmt: skip

    def _make_filters(self, n: int) -> None:
        """The setpoint safety filter and the response identifier, for ``n`` vehicles."""
        self.safety = SetpointSafety(
            self.mission, n, self.fleet.setpoint_stale_s, self.fleet.response_lag_s
        )
        self.safety.warm_up()
        self.response = ResponseIdentifier(
            n, 1.0 / self.fleet.setpoint_rate_hz, self.mission.vehicle.a_max_m_s2
        )
        self._logged_lag = np.full(n, np.nan)

    # ----- launch ----------------------------------------------------------------------------
    async def _launch(self) -> None:
        launching = [s for s in self.uavs if not s.first_three]
        n = len(launching)
        stagger = self.fleet.launch_stagger_s
        if n > 1:
            stagger = min(stagger, self.fleet.max_stagger_s / (n - 1))
        self.say(f"gcs run: launching {n} vehicle(s), first three stay as stations")
        budget = self.clock.wall(self.fleet.timeouts.launch_s)
        tasks = [
            self._spawn(self._launch_one(slot, self.clock.wall(k * stagger), budget), "launch")
            for k, slot in enumerate(launching)
        ]
        stopper = asyncio.ensure_future(self.stop.wait())
        pending = set(tasks)
        while pending and not stopper.done():
            _, pending = await asyncio.wait({*pending, stopper}, return_when="FIRST_COMPLETED")
            pending.discard(stopper)
        stopper.cancel()
        flying = sum(s.state is SlotState.FLYING for s in launching)
        self.log_event("gcs", "launch_complete", None, flying=flying, launched=n)

    async def _launch_one(self, slot: Slot, delay: float, budget: float) -> None:
        await asyncio.sleep(delay)
        if self.stop.is_set():
            return
        slot.state = SlotState.LAUNCHING
        try:
            await asyncio.wait_for(self._launch_steps(slot), budget)
        except (BridgeError, TimeoutError, ValueError) as exc:
            self.log_event("gcs", "launch_failed", slot.sysid, error=str(exc) or repr(exc))
            self._pending_lost.append(slot.uav)
            slot.state = SlotState.FAILED
            self._start_landing(slot, "launch failed")
            return
        slot.state = SlotState.FLYING
        self.log_event(
            "gcs", "under_velocity_control", slot.sysid, mode=slot.vehicle.telemetry.mode
        )

    def _relaunch(self, slot: Slot) -> None:
        """The engine flies a landed vehicle again, a spare for a repair (a parked spare, one
        landing at home, or a station no longer localisable): take it off as at launch."""
        node = slot.entry.uwb_node
        self.silence.forget(node)
        self.station_faults.forget(slot.sysid)
        self.station_moved.forget(node)
        self.positioning.remove_anchor(node)  # a station that flies again is no anchor
        self.network_solver.network.suspend_station(node)  # nor are its ranges any more
        slot.relaunch_task = self._spawn(self._relaunch_one(slot), f"relaunch {slot.sysid}")

    def _relaunching(self, slot: Slot) -> bool:
        return slot.relaunch_task is not None and not slot.relaunch_task.done()

    async def _land_after_relaunch(self, slot: Slot, reason: str) -> None:
        """The engine lands a vehicle its take-off order has not got up yet (a plan done in
        a tick, e.g. on a restored map, sends the spare it just re-launched home again): land
        it once it is up, or, if it never left the floor, confirm it where it stands."""
        await asyncio.wait({slot.relaunch_task})
        if slot.state is SlotState.FLYING:
            self._start_landing(slot, reason, register=True)
        elif slot.state is SlotState.LANDED and not slot.vehicle.telemetry.armed:
            slot.update_position(self.clock.speedup)
            position = slot.position[:2].copy()
            self._pending_landed.append((slot.uav, position, self._engine_time()))
            self.log_event("gcs", "landed", slot.sysid, position=position.round(3).tolist())

    async def _relaunch_one(self, slot: Slot) -> None:
        if slot.landing_task is not None and not slot.landing_task.done():
            await asyncio.wait({slot.landing_task})  # on the floor first, then up again
        if slot.state is not SlotState.LANDED:  # a landing that failed, a lost vehicle
            self.log_event("gcs", "relaunch_failed", slot.sysid, state=slot.state.value)
            if slot.state not in (SlotState.LOST, SlotState.FAILED):  # the engine knows those
                self._pending_lost.append(slot.uav)
            return
        self.relaunches += 1
        slot.reengaged = False  # a new flight: one hand-back allowed again
        self.log_event("gcs", "relaunch", slot.sysid, reason="repair")
        self.say(f"gcs run: sysid {slot.sysid} takes off again for the repair")
        await self._launch_one(slot, 0.0, self.clock.wall(self.fleet.timeouts.launch_s))

    async def _launch_steps(self, slot: Slot) -> None:
        """Arm, take off, hand over; each step skipped if already done, the lot tried twice."""
        v = slot.vehicle
        t = v.telemetry
        origin = self.fleet.ekf_origin
        for attempt in (1, 2):
            try:
                if v.flavor == "ardupilot" and origin is not None and t.ekf_origin is None:
                    await v.set_ekf_origin(
                        origin.latitude_deg, origin.longitude_deg, origin.altitude_m
                    )
                if not t.armed:
                    await v.arm()
                if (t.altitude or 0.0) < 0.9 * self.altitude:
                    if t.landed_state_name in ("takeoff", "in_air") or (t.altitude or 0) > 0.2:
                        await v.wait_until(
                            lambda: (t.altitude or 0.0) >= 0.9 * self.altitude,
                            self.clock.wall(30.0),
                            "takeoff altitude",
                        )
                    else:
                        await v.takeoff(self.altitude)
                if t.mode != CONTROL_MODES[v.flavor] or not v.streaming:
                    await v.start_velocity_control()
                return
            except CommandError as exc:
                self.log_event("gcs", "launch_retry", slot.sysid, attempt=attempt, error=str(exc))
                if attempt == 2 or exc.result not in ("TIMEOUT", "TEMPORARILY_REJECTED", "FAILED"):
                    raise
            except BridgeError as exc:
                self.log_event("gcs", "launch_retry", slot.sysid, attempt=attempt, error=str(exc))
                if attempt == 2:
                    raise

    # ----- landing ---------------------------------------------------------------------------
    def _start_landing(self, slot: Slot, reason: str, register: bool = False) -> None:
        """Land ``slot`` (once); with ``register`` the engine hears of the confirmed landing."""
        if slot.landing_task is not None and not slot.landing_task.done():
            return
        slot.landing_task = self._spawn(self._land(slot, reason, register), f"land {slot.sysid}")

    def _landed(self, v: Vehicle) -> bool:
        t = v.telemetry
        return not t.armed and t.landed_state_name in ("on_ground", "undefined")

    async def _land(self, slot: Slot, reason: str, register: bool) -> None:
        v = slot.vehicle
        if slot.state is not SlotState.FAILED:
            slot.state = SlotState.LANDING
        self.log_event("gcs", "landing", slot.sysid, reason=reason)
        timeout = self.clock.wall(self.fleet.timeouts.landing_s)
        for attempt in range(1, LAND_ATTEMPTS + 1):
            if self._landed(v):
                break
            try:
                if v.telemetry.armed and not v.commanded_airborne:  # armed, never took off
                    await v.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0)
                elif v.telemetry.armed:
                    await v.land()
                await v.wait_until(lambda: self._landed(v), timeout, "landed and disarmed")
                break
            except BridgeError as exc:
                self.log_event("gcs", "land_retry", slot.sysid, attempt=attempt, error=str(exc))
                if attempt == LAND_ATTEMPTS:
                    self.log_event("gcs", "land_failed", slot.sysid, error=str(exc))
                    return
        slot.update_position(self.clock.speedup)
        if slot.state is not SlotState.FAILED:
            slot.state = SlotState.LANDED
        position = slot.position[:2].copy()  # fused: odometry and UWB
        if self.aiding is not None:
            slot.landing_sigma_m = self.aiding.prior_sigma_m(slot.entry.uwb_node)
        self.log_event(
            "gcs", "landed", slot.sysid, position=position.round(3).tolist(),
            sigma_m=None if slot.landing_sigma_m is None else round(slot.landing_sigma_m, 4),
        )  # fmt: skip
        if register:
            self._pending_landed.append((slot.uav, position, self._engine_time()))

    def _register_grounded(self, slot: Slot) -> None:
        """A first-three vehicle: it never took off, it is a station where it stands."""
        slot.update_position(self.clock.speedup)
        slot.state = SlotState.LANDED
        position = slot.position[:2].copy()
        self._pending_landed.append((slot.uav, position, self._engine_time()))
        self.log_event("gcs", "station_in_place", slot.sysid, position=position.round(3).tolist())

    async def _disarm_grounded(self) -> None:
        """Vehicles armed on the floor that never took off (a launch cut short): disarm."""
        pending = []
        for slot in self.slots:
            v = slot.vehicle
            if v is not None and v.telemetry.armed and not v.commanded_airborne:
                pending.append(
                    v.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0)
                )
        for result in await asyncio.gather(*pending, return_exceptions=True):
            if isinstance(result, Exception):
                self.log_event("gcs", "disarm_failed", None, error=str(result))
