"""The live mission: the deployment law flying real (or simulated) vehicles over MAVLink.

:class:`Supervisor` runs the mission in order:

1. open every link (``vehicle_bridge.Network``) and the UWB port;
2. wait for every vehicle's heartbeat (the missing ones are listed; ``allow_partial`` goes on);
3. preflight (``gcs.preflight``): heartbeat, flavor, disarmed, on the ground, position (and
   EKF) valid, an obstacle source, sensors healthy and battery if SYS_STATUS reports them,
   start point inside the floor outline;
4. arm and take off in parallel with a bounded stagger, all but the engine's first three
   (which become stations where they stand), then hand each over to velocity control
   (PX4 OFFBOARD, ArduPilot GUIDED);
5. the deployment loop: every tick (``setpoint_rate_hz`` of vehicle time) the engine gets the
   live positions and fresh OBSTACLE_DISTANCE scans in the scenario frame and answers with
   velocities, which go out as setpoints with an altitude-hold term, and landings;
6. a landing is MAV_CMD_NAV_LAND, confirmed by the vehicle disarmed on the ground; the engine
   then registers it at its measured position, and the positioning service takes it as an
   anchor; the stations' inter-station UWB ranges re-solve the network
   (``gcs.network_service``, in a worker thread), and the tag tracker's anchors move to the
   solved positions;
7. once the cover objective is met the engine sends the spares home and lands them; the
   mission keeps positioning tags until stopped (or ends, with ``exit_when_deployed``).

Frames: vehicle i's LOCAL_POSITION_NED has its origin at the fleet file's ``origin`` (x0, y0):
x = x0 + east, y = y0 + north. Setpoints go back as north = v_y, east = v_x and
down = −k_z·(h − z), the altitude hold of ``gcs simulate``.

The engine is pure but may take from milliseconds to seconds a tick (map refreshes, station
planning), so it runs in its own process (``gcs.engine_process``): the asyncio loop (links,
setpoints, landings, UWB) never waits for it. A tick is *late* when its answer is not back by
the next tick; while the engine is busy the vehicles keep their last command, and after
``setpoint_stale_s`` they hover.

Safety: a vehicle silent for ``heartbeat_lost_s`` is lost to the law (it resumes if it comes
back still under velocity control, else it is landed); a command that fails after its
retries lands the vehicle; a vehicle that leaves velocity control is handed back once, then
landed; a setpoint that is not finite is never sent (the vehicle hovers and is landed). On
every way out — done, failed, Ctrl-C, SIGTERM, an error — every vehicle the bridge took off is
landed (``Network.land_all``) within ``shutdown_s``, and the logs are flushed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.world import World
from uwb_driver import UwbError
from vehicle_bridge import (
    BridgeError,
    BridgeEvent,
    CommandError,
    LinkOpenError,
    Network,
    SetpointError,
    Vehicle,
)

from . import layers, preflight, rundir
from .aiding import VehicleAiding
from .deployment import AIRBORNE, FLYING, Phase
from .engine_process import EngineProcess, EngineStartError, TickInput, TickOutput
from .fleet import FleetFile, UwbEntry, VehicleEntry
from .network_service import NetworkService
from .operator import ControlChannel
from .positioning.live_network import LiveNetwork, LiveSolution
from .response import ResponseIdentifier
from .safety import SetpointSafety
from .scans import engine_scan, resample_scan
from .scenario import Mission
from .tags import TagPositioning, UwbFeed

log = logging.getLogger(__name__)

ALTITUDE_GAIN = 1.5  # 1/s: altitude hold while flying, as gcs simulate
MAX_LEAD_S = 0.3  # a position report is carried forward by its velocity at most this long
CONTROL_MODES = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
LAND_MODES = {"px4": "AUTO.LAND", "ardupilot": "LAND"}
RESPONSE_EVERY = 5  # setpoint ticks between refreshes of the vehicles' measured lags
MODE_GRACE_S = 1.0  # vehicle time out of velocity control before the GCS reacts
LAND_ATTEMPTS = 3  # NAV_LAND transactions (each already retried by the bridge)
HEALTH_PERIOD_S = 5.0  # loop lag and setpoint rate go to events.jsonl this often
IDLE_GRACE_S = 5.0  # no UAV left to fly and no cover yet for this long: the objective failed
PREFLIGHT_REPORT_S = 5.0  # wall s between preflight progress lines
FINAL_SOLVE_S = 30.0  # wall s the shutdown waits for the network's final solve
PHASE_NAMES = [p.value for p in Phase]
PHASE_CODE = {p: k for k, p in enumerate(Phase)}
STEERED = set(FLYING)


class MissionError(Exception):
    """The mission cannot start: a bad link, missing vehicles, a failed preflight check."""


class _StoppedError(Exception):
    """A signal stopped the mission before the deployment started."""


class SlotState(Enum):
    ABSENT = "absent"  # in the fleet file, never heard (allow_partial)
    GROUND = "ground"  # on the floor, not launched (first three, before launch)
    LAUNCHING = "launching"
    FLYING = "flying"  # under velocity control
    LANDING = "landing"
    LANDED = "landed"  # confirmed landed and disarmed
    LOST = "lost"  # silent while the law steered it
    FAILED = "failed"  # a command failed; landed or landing


# Not steered by the law, maybe in the air: steered UAVs keep clear of them.
AIRBORNE_STATES = {SlotState.LAUNCHING, SlotState.LANDING, SlotState.LOST, SlotState.FAILED}


@dataclass
class Slot:
    """One fleet-file vehicle as the mission sees it."""

    entry: VehicleEntry
    uav: int | None = None  # engine index
    vehicle: Vehicle | None = None
    state: SlotState = SlotState.ABSENT
    first_three: bool = False
    silent: bool = False
    out_of_control_since: float | None = None
    reengaged: bool = False
    reengage_task: asyncio.Task | None = None
    landing_task: asyncio.Task | None = None
    last_scan_time: float = -math.inf
    safety_scan_time: float = -math.inf  # the safety filter's last scan
    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # scenario x, y, z
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    aiding: VehicleAiding | None = None  # its odometry fused with its UWB ranges
    landing_sigma_m: float | None = None  # σ per axis of its registered position

    @property
    def sysid(self) -> int:
        return self.entry.sysid

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self.entry.origin, dtype=float)

    def update_position(self, speedup: float) -> bool:
        """Refresh the scenario-frame position and velocity from LOCAL_POSITION_NED.

        The horizontal position is carried forward by the velocity over the report's age (at
        most MAX_LEAD_S of vehicle time): at 10 Hz a report is 50 ms old on average, which is
        12 cm at 2.5 m/s, and twice that between two UAVs closing in, eaten off the braking
        curve's margin.
        """
        t = self.vehicle.telemetry if self.vehicle is not None else None
        if t is None or t.position_ned is None:
            return False
        n, e, _ = t.position_ned
        vn, ve, vd = t.velocity_ned
        lead = min(max(time.monotonic() - t.position_time, 0.0) * speedup, MAX_LEAD_S)
        x0, y0 = self.entry.origin
        # Height above the ground it last stood on: an estimator's ground is not its origin.
        self.position = np.array([x0 + e + ve * lead, y0 + n + vn * lead, t.altitude])
        self.velocity = np.array([ve, vn, -vd])
        if self.aiding is not None:  # the odometry drifts: the fused position is used
            self.position[:2] = self.aiding.odometry(
                self.entry.uwb_node, (x0 + e, y0 + n), t.altitude, self.velocity[:2],
                t.position_time * speedup, t.position_time, at_xy=self.position[:2],
            )  # fmt: skip
        return True


def _percentiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    ms = np.asarray(values) * 1000.0
    return {f"p{q}": round(float(np.percentile(ms, q)), 2) for q in (50, 90, 99)} | {
        "max": round(float(ms.max()), 2)
    }


class MissionClock:
    """Vehicle (mission) time: ``speedup`` × wall time since ``start()``."""

    def __init__(self, speedup: float) -> None:
        self.speedup = speedup
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speedup

    def wall(self, vehicle_seconds: float) -> float:
        """Wall seconds for a span of vehicle time."""
        return vehicle_seconds / self.speedup


@dataclass
class RunResult:
    exit_code: int
    reason: str
    summary: dict[str, Any]


class Supervisor:
    """One live mission; see the module docstring. ``await run()`` returns a RunResult."""

    def __init__(
        self,
        fleet: FleetFile,
        world: World,
        mission: Mission,
        run_dir: rundir.RunDir,
        *,
        allow_partial: bool = False,
        exit_when_deployed: bool = False,
        time_limit_s: float | None = None,
        say: Callable[[str], None] = print,
    ) -> None:
        self.fleet = fleet
        self.world = world  # ground truth: for the final evaluation only
        self.mission = mission
        self.run_dir = run_dir
        self.allow_partial = allow_partial
        self.exit_when_deployed = exit_when_deployed
        self.time_limit_s = time_limit_s if time_limit_s is not None else mission.time_limit_s
        self.say = say
        self.clock = MissionClock(fleet.speedup)
        self.altitude = fleet.takeoff_altitude_m or mission.vehicle.takeoff_altitude_m
        self.aiding = (
            VehicleAiding([v.uwb_node for v in fleet.vehicles], speedup=fleet.speedup)
            if fleet.uwb_aiding
            else None
        )
        self.slots = [Slot(entry, aiding=self.aiding) for entry in fleet.vehicles]
        self.by_sysid = {s.sysid: s for s in self.slots}
        self.uavs: list[Slot] = []  # engine index -> slot
        self.start_positions = np.zeros((0, 2))
        self.net: Network | None = None
        self.engine: EngineProcess | None = None
        self.safety: SetpointSafety | None = None
        self.response: ResponseIdentifier | None = None
        self._logged_lag: np.ndarray = np.zeros(0)
        self._response_ticks = 0
        uwb = fleet.uwb or UwbEntry(url="none", protocol="nlink")  # heights and σ: defaults
        self.positioning = TagPositioning(
            [v.uwb_node for v in fleet.vehicles],
            tag_height_m=uwb.tag_height_m,
            anchor_height_m=uwb.anchor_height_m,
            sigma_m=uwb.range_sigma_m,
        )
        self.network_solver = NetworkService(
            LiveNetwork(uwb.range_sigma_m), self._on_network_solution, self._on_network_error
        )
        self.uwb: UwbFeed | None = None
        self.output: TickOutput | None = None
        self.output_wall = -math.inf
        self.deploy_start: float | None = None  # mission time of the first law tick
        self.engine_t = 0.0
        self.stop = asyncio.Event()
        self.stop_reason = ""
        self.finished = asyncio.Event()
        self.outcome: tuple[int, str] | None = None
        self._pending_landed: list[tuple[int, np.ndarray, float]] = []
        self._pending_lost: list[int] = []
        self._pending_regained: list[int] = []
        self._pending_hazards: list[np.ndarray] = []  # declared by the operator, for the engine
        self._tasks: set[asyncio.Task] = set()
        self.counters = {"commands_sent": 0, "commands_failed": 0, "command_attempts": 0}
        self.scan_sources: dict[str, int] = {}  # scans the engine got, by telemetry source
        self.ticks = 0
        self.slots_scheduled = 0
        self.slots_on_time = 0
        self.max_step_s = 0.0
        self.step_times: list[float] = []  # engine step, s (worker thread)
        self.tick_times: list[float] = []  # due time to commands applied, wall s
        self.statustext_collisions = 0
        self.sys_status: dict[int, Any] = {}
        self.signed_unkeyed: dict[int, int] = {}
        self._traj_t: list[float] = []
        self._traj_pos: list[np.ndarray] = []
        self._traj_phase: list[np.ndarray] = []
        self.beliefs: list[layers.BeliefSnapshot] = []  # the map as learned, for a replay
        self.wall_start = time.monotonic()
        self.cover_reported = False
        self.idle_since: float | None = None
        self._shaped_at = -math.inf
        self.settled_at: float | None = None
        # Operator control (gcs.operator): a pause stops the law's clock, not the run's.
        self.paused_since: float | None = None  # mission time
        self.paused_total = 0.0
        self._resumed = asyncio.Event()
        self._resumed.set()
        self._spares_home_requested = False
        self.control = ControlChannel(run_dir.path, self._on_operator, self._log_operator)

    # ----- logging ---------------------------------------------------------------------------
    def log_event(self, source: str, kind: str, sysid: int | None = None, **detail: Any) -> None:
        self.run_dir.event(
            {
                "time": time.time(),
                "t": round(self.clock.now(), 3),
                "source": source,
                "event": kind,
                "sysid": sysid,
                **detail,
            }
        )

    def _on_bridge_event(self, event: BridgeEvent) -> None:
        kind = event.kind
        if kind == "command_sent":
            self.counters["command_attempts"] += 1
            if event.detail.get("attempt") == 1:
                self.counters["commands_sent"] += 1
        elif kind == "command_failed":
            self.counters["commands_failed"] += 1
        elif kind == "statustext" and "collision" in str(event.detail.get("text", "")).lower():
            self.statustext_collisions += 1
        self.run_dir.event({"t": round(self.clock.now(), 3), "source": "bridge", **event.as_dict()})

    def _install_tap(self, net: Network) -> None:
        """See SYS_STATUS (battery, sensor health) and signed frames the bridge does not keep."""
        handle = net.driver.handle
        sys_status_id = mavlink.MAVLINK_MSG_ID_SYS_STATUS
        keyed = net.signing_key is not None

        def tapped(msg, link, address, now: float) -> None:
            handle(msg, link, address, now)
            header = msg._header
            if header.msgId == sys_status_id and header.srcComponent == 1:
                self.sys_status[header.srcSystem] = msg
            if not keyed and header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED:
                self.signed_unkeyed[header.srcSystem] = (
                    self.signed_unkeyed.get(header.srcSystem, 0) + 1
                )

        net.driver.handle = tapped

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:
            log.error("task %s failed", task.get_name(), exc_info=exc)
            self.log_event("gcs", "fault", None, task=task.get_name(), error=repr(exc))
            if not self.stop.is_set():
                self.stop_reason = f"internal error in {task.get_name()}: {exc!r}"
                self.outcome = (1, self.stop_reason)
                self.stop.set()

    # ----- the mission -----------------------------------------------------------------------
    async def run(self) -> RunResult:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self._on_signal, sig)
        self.run_dir.write_json("run.json", self._run_info())
        exit_code, reason = 1, "not started"
        await self.control.start()
        try:
            await self._until_stopped(self._connect())
            present = await self._until_stopped(self._wait_for_vehicles())
            await self._until_stopped(self._open_uwb())
            await self._until_stopped(self._preflight(present))
            await self._create_engine()
            self._spawn(self._setpoint_loop(), "setpoints")
            if self.fleet.speedup > 1:
                self._spawn(self._heartbeat_loop(), "gcs heartbeat")
            await self._launch()
            if not self.stop.is_set():
                self._spawn(self._law_loop(), "law")
                self._spawn(self._watch_loop(), "watch")
            await self.stop.wait()
            exit_code, reason = self.outcome or (130, self.stop_reason or "stopped")
        except MissionError as exc:
            exit_code, reason = 2, str(exc)
            self.log_event("gcs", "mission_error", None, reason=reason)
        except _StoppedError:
            exit_code, reason = self.outcome or (130, self.stop_reason or "stopped")
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
                loop.add_signal_handler(sig, self._on_signal_during_shutdown)
            summary = await self._shutdown(exit_code, reason)
            await self.control.close()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        return RunResult(summary["exit_code"], summary["exit_reason"], summary)

    async def _until_stopped(self, coro):
        """Await ``coro`` unless a stop (signal) comes first; then raise _StoppedError."""
        task = asyncio.ensure_future(coro)
        stopper = asyncio.ensure_future(self.stop.wait())
        try:
            await asyncio.wait([task, stopper], return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
        if task.done():
            return task.result()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
        raise _StoppedError

    def _on_signal(self, sig: int) -> None:
        name = signal.Signals(sig).name
        self.log_event("gcs", "signal", None, signal=name)
        if self.outcome is None:
            done = self.engine is not None and self.output is not None and self.output.settled
            self.outcome = (0, f"{name}: stopped after deployment") if done else (130, name)
        self.stop_reason = name
        self.stop.set()

    def _on_signal_during_shutdown(self) -> None:
        self.say("gcs run: landing the fleet and flushing logs, please wait")

    def _run_info(self) -> dict[str, Any]:
        return {
            "scenario": self.fleet.scenario,
            "scenario_name": self.mission.name,
            "speedup": self.fleet.speedup,
            "setpoint_rate_hz": self.fleet.setpoint_rate_hz,
            "takeoff_altitude_m": self.altitude,
            "vehicles": [v.model_dump() for v in self.fleet.vehicles],
            "uwb": self.fleet.uwb.model_dump() if self.fleet.uwb is not None else None,
            "started": time.time(),
        }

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

    async def _open_uwb(self) -> None:
        uwb = self.fleet.uwb
        if uwb is None:
            self.say(
                "gcs run: no uwb entry in the fleet file: firefighter positioning is off; "
                "stations are registered from the vehicles' reported positions"
            )
            self.log_event("gcs", "uwb_off", None)
            return

        def on_frame(frame) -> None:
            t = self.clock.now()
            self.network_solver.on_frame(frame)
            if self.aiding is not None:
                self.aiding.on_frame(frame, self.network_solver.network.anchor)
            for estimate in self.positioning.on_frame(frame):
                self.run_dir.tag({"t": round(t, 3), **estimate.as_dict()})

        try:
            self.uwb = await UwbFeed.open(
                uwb.url,
                uwb.protocol,
                on_frame,
                baudrate=uwb.baudrate,
                connect_timeout_s=min(self.fleet.timeouts.connect_s, 10.0),
            )
        except UwbError as exc:
            raise MissionError(f"uwb: {exc}") from None
        self.log_event("gcs", "uwb_open", None, url=uwb.url, protocol=uwb.protocol)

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
        self.safety = SetpointSafety(
            self.mission, len(ready), self.fleet.setpoint_stale_s, self.fleet.response_lag_s
        )
        self.safety.warm_up()
        self.response = ResponseIdentifier(
            len(ready), 1.0 / self.fleet.setpoint_rate_hz, self.mission.vehicle.a_max_m_s2
        )
        self._logged_lag = np.full(len(ready), np.nan)
        self.log_event(
            "gcs", "engine_created", None, uavs=len(ready),
            sysids=[s.sysid for s in ready],
            first_three=[ready[u].sysid for u in self.engine.first_three],
            start_positions=start.round(3).tolist(),
        )  # fmt: skip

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

    # ----- operator control (gcs/operator.py) -------------------------------------------------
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
            polygon = np.array(request["polygon"], dtype=float)
            t = self._engine_time()
            try:  # the setpoint filter keeps off it at once; the engine at its next tick
                self.safety.declare_hazard(polygon, t)
            except ValueError as exc:
                return {"ok": False, "reason": str(exc)}
            self._pending_hazards.append(polygon)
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
        phases = list(self.output.phase) if self.output is not None else []
        return {
            "paused": self.paused_since is not None,
            "engine_t": round(self._engine_time(), 3),
            "vehicles": [
                {
                    "sysid": s.sysid,
                    "state": s.state.value,
                    "phase": phases[s.uav].value
                    if phases is not None and s.uav is not None
                    else None,
                    "speed_m_s": round(float(np.hypot(*s.velocity[:2])), 3),
                }
                for s in self.slots
            ],
        }

    # ----- setpoints -------------------------------------------------------------------------
    def _engine_time(self) -> float:
        """The law's clock: mission time since the first tick, less the time spent paused."""
        if self.deploy_start is None:
            return 0.0
        now = self.clock.now() if self.paused_since is None else self.paused_since
        return now - self.deploy_start - self.paused_total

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
        safe[known] = self.safety.filter(
            np.array([s.uav for s in slots])[known], positions[known], velocity[known],
            is_steered[known], measured[known],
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

    # ----- the deployment loop ---------------------------------------------------------------
    async def _law_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = self.clock.wall(1.0 / self.fleet.setpoint_rate_hz)
        self.deploy_start = self.clock.now()
        self.log_event("gcs", "deployment_start", None)
        start = loop.time()
        k = 0
        previous_t = None
        while True:
            if not self._resumed.is_set():
                if not await self._wait_resumed():
                    return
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
            self.slots_scheduled = k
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
            want_map=not self.beliefs or t - self.beliefs[-1].t >= layers.MAP_PERIOD_S,
        )
        self._pending_landed, self._pending_lost, self._pending_regained = [], [], []
        self._pending_hazards = []
        self._spares_home_requested = False
        return inp

    def _apply(self, out: TickOutput, t: float) -> None:
        previous = self.output
        self.output = out
        self.output_wall = time.monotonic()
        if out.belief is not None:
            self.beliefs.append(out.belief)
        for event in out.events:
            sysid = self.uavs[event.uav].sysid if event.uav is not None else None
            self.log_event(
                "engine", event.kind, sysid, engine_t=round(event.t, 3), uav=event.uav,
                **event.detail,
            )  # fmt: skip
        if previous is None or len(previous.stations) != len(out.stations):
            for uav, position in out.stations:
                slot = self.uavs[uav]
                node = slot.entry.uwb_node
                # The start box's three are surveyed: the network's fixed frame.
                self.network_solver.add_station(
                    node, position, slot.first_three, slot.landing_sigma_m
                )
                self.positioning.set_anchor(node, self.network_solver.network.anchor_position(node))
            self.run_dir.write_json("base_stations.json", self._stations_doc(out))
        for uav in out.land:
            slot = self.uavs[uav]
            if slot.first_three and slot.state is SlotState.GROUND:
                self._register_grounded(slot)
            elif slot.state is SlotState.FLYING:
                self._start_landing(slot, out.phase[uav].value, register=True)
        self._shape_setpoints()

    def _stations_doc(self, out: TickOutput) -> list[dict[str, Any]]:
        """Each station's registered position and, once a solve includes it, its solved
        position, covariance (xx, xy, yy) m² and σ = √tr m."""
        docs = []
        for k, (uav, position) in enumerate(out.stations):
            node = self.uavs[uav].entry.uwb_node
            doc = {
                "order": k,
                "sysid": self.uavs[uav].sysid,
                "uwb_node": node,
                "position": [round(position[0], 3), round(position[1], 3)],
            }
            solved = self.network_solver.network.station(node)
            if solved is not None:
                doc |= {
                    "solved": [round(float(c), 3) for c in solved["position"]],
                    "cov": [round(c, 6) for c in solved["cov"]],
                    "sigma_m": round(solved["sigma_m"], 4),
                    "fixed": solved["fixed"],
                    "anchor_moved": solved["used"],
                }
            docs.append(doc)
        return docs

    # ----- the network solve (gcs.network_service) -------------------------------------------
    def _on_network_solution(self, solution: LiveSolution, seconds: float) -> None:
        """A solve is back (loop thread): move the tracker's anchors, log it."""
        net = self.network_solver.network
        for node in solution.nodes.tolist():
            self.positioning.set_anchor(node, net.anchor_position(node))
        detail = solution.event()
        self.log_event("gcs", "network_solve", None, solve_s=round(seconds, 4), **detail)
        sysid = {s.entry.uwb_node: s.sysid for s in self.uavs}
        self.run_dir.network(
            {
                "engine_t": round(self._engine_time(), 3),
                "module_time_s": detail["module_time_s"],
                "stations": [
                    {
                        "sysid": sysid.get(int(node)),
                        "x": round(float(p[0]), 3),
                        "y": round(float(p[1]), 3),
                        "cov": [round(float(c), 6) for c in (cov[0, 0], cov[0, 1], cov[1, 1])],
                        "std": round(float(std), 4),
                        "fixed": bool(fixed),
                    }
                    for node, p, cov, std, fixed in zip(
                        solution.nodes, solution.positions, solution.covariance,
                        solution.sigma_m, solution.fixed, strict=True,
                    )
                ],
            }
        )  # fmt: skip
        log.info(
            "network solve: %d stations, %d/%d links, residual RMS %s m, %.3f s",
            detail["stations"], detail["links_used"], detail["pairs"], detail["residual_rms_m"],
            seconds,
        )  # fmt: skip

    def _on_network_error(self, exc: BaseException) -> None:
        self.log_event("gcs", "network_solve_failed", None, error=repr(exc))

    def _network_doc(self) -> dict[str, Any]:
        """summary.json's ``network``: the final solve, per station registered vs solved."""
        net = self.network_solver.network
        final = net.solution
        return {
            "solves": net.solves,
            "failures": self.network_solver.failures,
            "solve_ms": _percentiles(self.network_solver.solve_times_s),
            "prior_sigma_m": net.prior_sigma_m,
            "frames": net.ranges.frames,
            "samples": net.ranges.samples,
            "final": final.event() if final is not None else None,
            "stations": self._stations_doc(self.output) if self.output is not None else [],
        }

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
            self.say(f"gcs run: cover objective met at t = {out.cover_time:.1f} s")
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
        active = [p for p in out.phase if p not in (Phase.STATION, Phase.PARKED, Phase.LOST)]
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

    # ----- watching the fleet ----------------------------------------------------------------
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

    # ----- shutdown --------------------------------------------------------------------------
    async def _shutdown(self, exit_code: int, reason: str) -> dict[str, Any]:
        self.say(f"gcs run: stopping ({reason})")
        for task in list(self._tasks):  # land_all below lands whatever these left airborne
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        results: dict[int, str] = {}
        if self.net is not None:
            results = await self.net.land_all(self.clock.wall(self.fleet.timeouts.shutdown_s))
            self.log_event("gcs", "land_all", None, results={str(k): v for k, v in results.items()})
            await self._disarm_grounded()
        await self.network_solver.finish(FINAL_SOLVE_S)
        summary = self._summary(exit_code, reason, results)
        if exit_code == 0 and summary["collisions"]:
            # A deployment that touched a wall or another UAV is no success, cover or not.
            exit_code = 1
            reason = (
                f"{summary['collisions']} collision(s) ({summary['wall_collisions_reported']} "
                f"wall contact(s), {summary['uav_contacts']} UAV contact(s)) in: {reason}"
            )
            summary |= {"exit_code": exit_code, "exit_reason": reason}
            self.outcome = (exit_code, reason)
            self.log_event("gcs", "collisions", None, count=summary["collisions"])
        self.run_dir.write_json("summary.json", summary)
        if self.output is not None:
            self.run_dir.write_json("base_stations.json", self._stations_doc(self.output))
        if self._traj_t:
            self.run_dir.write_trajectory(
                np.array(self._traj_t),
                np.stack(self._traj_pos),
                np.stack(self._traj_phase),
                PHASE_NAMES,
                [s.sysid for s in self.uavs],
                np.array(self.tick_times),
                np.array(self.step_times),
            )
        layers.write(self.run_dir.path / "belief.npz", self.beliefs)
        if self.uwb is not None:
            self.uwb.close()
        self.network_solver.close()
        if self.net is not None:
            await self.net.close()
        if self.engine is not None:
            self.engine.close()
        self.log_event("gcs", "run_end", None, exit_code=exit_code, reason=reason)
        self.run_dir.close()
        return summary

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

    def _response_doc(self, slot: Slot) -> dict[str, float] | None:
        fit = None if self.response is None or slot.uav is None else self.response.fit(slot.uav)
        if fit is None:
            return None
        return {
            "lag_s": round(fit.lag_s, 2),
            "delay_s": round(fit.delay_s, 2),
            "time_constant_s": round(fit.time_constant_s, 2),
            "rms_m_s": round(fit.rms_m_s, 3),
        }

    def _summary(self, exit_code: int, reason: str, land_results: dict[int, str]) -> dict[str, Any]:
        wall = time.monotonic() - self.wall_start
        out = self.output
        stations = (
            np.array([p for _, p in out.stations]).reshape(-1, 2) if out else np.zeros((0, 2))
        )
        cover = rundir.cover_metrics(self.world, stations, self.mission.law.relay_distance_m)
        deployed_at = (
            None
            if out is None or out.cover_time is None or self.deploy_start is None
            else self.deploy_start + out.cover_time
        )
        flight: dict[str, Any] = {
            "uav_contacts": 0,
            "boundary_exits": 0,
            "min_uav_separation_m": None,
            "min_obstacle_clearance_m": None,
        }
        if self._traj_pos:
            flight = rundir.flight_metrics(
                self.world, np.stack(self._traj_pos), self.mission.vehicle.body_radius_m
            )
        cover_time = out.cover_time if out else None
        reached = cover["los3_fraction"] == 1.0 and cover["localizable"]
        t_end = self._engine_time()
        phases = list(out.phase) if out else []
        vehicles = []
        for slot in self.slots:
            v = slot.vehicle
            tel = v.telemetry if v is not None else None
            vehicles.append(
                {
                    "sysid": slot.sysid,
                    "uav": slot.uav,
                    "state": slot.state.value,
                    "phase": phases[slot.uav].value if slot.uav is not None and phases else None,
                    "flavor": v.flavor if v else None,
                    "armed": tel.armed if tel else None,
                    "mode": tel.mode if tel else None,
                    "landed_state": tel.landed_state_name if tel else None,
                    "position": [round(float(c), 3) for c in slot.position],
                    "land_all": land_results.get(slot.sysid),
                    "velocity_response": self._response_doc(slot),
                }
            )
        late = 1.0 - self.slots_on_time / self.slots_scheduled if self.slots_scheduled else 0.0
        summary = {
            "scenario": self.mission.name,
            "seed": None,  # a live run has none; gcs simulate's key, for the same schema
            "sensing": "+".join(sorted(self.scan_sources)) or None,
            "scans_by_source": dict(sorted(self.scan_sources.items())),
            "los3_fraction": cover["los3_fraction"],
            "localizable": cover["localizable"],
            "completion_time_s": round(cover_time, 2)
            if cover_time is not None and reached
            else None,
            "gcs_cover_time_s": round(cover_time, 2) if cover_time is not None else None,
            "settled_time_s": round(self.settled_at, 2) if self.settled_at is not None else None,
            "base_stations": len(stations),
            "uavs": len(self.uavs),
            "spares_parked": int(sum(p is Phase.PARKED for p in phases)),
            "short_of_vehicles": bool(out.short_of_vehicles) if out else False,
            "collisions": self.statustext_collisions + int(flight["uav_contacts"]),
            "wall_collisions_reported": self.statustext_collisions,
            "uav_contacts": flight["uav_contacts"],
            "boundary_exits": flight["boundary_exits"],
            "min_uav_separation_m": flight["min_uav_separation_m"],
            "min_obstacle_clearance_m": flight["min_obstacle_clearance_m"],
            "uncovered_cells": cover["uncovered_cells"],
            "belief_cover_fraction": round(out.belief_cover, 4) if out else None,
            "relay_edges": cover["relay_edges"],
            # gcs simulate's truth-side keys: a live GCS cannot know them (gcs demo scores
            # the registered stations against the simulator afterwards: summary "truth").
            "nav_drift": None,
            "registered_station_rmse_m": None,
            "registered_station_max_error_m": None,
            "simulated_time_s": round(t_end, 2),
            "wall_time_s": round(wall, 3),
            "realtime_factor": round(self.clock.now() / wall, 2) if wall > 0 else None,
            "commands_sent": self.counters["commands_sent"],
            "commands_failed": self.counters["commands_failed"],
            "command_attempts": self.counters["command_attempts"],
            "late_ticks_fraction": round(late, 4),
            "assumed_lag_s": self.fleet.response_lag_s,
            "law_ticks": self.ticks,
            "max_engine_step_s": round(self.max_step_s, 4),
            "engine_step_ms": _percentiles(self.step_times),
            "tick_latency_ms": _percentiles(self.tick_times),
            "tick_period_ms": round(1000 * self.clock.wall(1.0 / self.fleet.setpoint_rate_hz), 2),
            "exit_code": exit_code,
            "exit_reason": reason,
            "vehicles_lost": sum(s.state is SlotState.LOST for s in self.slots),
            "vehicles_failed": sum(s.state is SlotState.FAILED for s in self.slots),
            "vehicles_absent": sum(s.state is SlotState.ABSENT for s in self.slots),
            "vehicles": vehicles,
            "tags": rundir.tag_errors(self.world, self.run_dir.path / "tags.jsonl", deployed_at),
            "positioning": {
                "frames": self.positioning.frames,
                "ranges_applied": self.positioning.ranges_used,
                "tracker_restarts": self.positioning.restarts,
            },
            "network": self._network_doc(),
            "aiding": self.aiding.summary() if self.aiding is not None else None,
            "uwb": self.uwb.stats if self.uwb is not None else None,
            "links": self.net.stats() if self.net is not None else None,
        }
        return summary
