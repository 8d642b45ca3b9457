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
7. a station whose UWB module falls silent for ``uwb.station_silent_s`` while the others
   report (``gcs.station_silence``), or whose vehicle reports a critical battery or a fault
   (``gcs.station_faults``), is retired: the engine repairs the cover, and the landed
   spares it flies again are armed, taken off and handed to velocity control as at launch;
8. once the cover objective is met the engine sends the spares home and lands them; the
   mission keeps positioning tags until stopped (or ends, with ``exit_when_deployed``); a
   station retired then starts the law loop again, on the same clock, for the repair.

A resumed run (``resume``: ``gcs run --resume``, :mod:`gcs.mission.resume`) replaces steps
3 and 4: it sorts the vehicles of the run's checkpoint by what they do now, takes the airborne
ones back under velocity control, and starts an engine seeded with the registered stations
and the learnt map; from step 5 on it is the same mission, checkpointing as it goes.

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

Code layout: the supervisor is one object over one mission state (the slots, the engine's
last answer, the notices pending for the next tick, the stop and its outcome), and every
responsibility reads and changes that state and calls the others (a landing is started from
the launch, the setpoint stream, the law loop, the watch and the operator). As components
each would hold that whole state (or the supervisor itself), so the responsibilities are mixin
classes of :class:`Supervisor`, each in its module, over the state its ``__init__`` sets up:
``lifecycle`` (links, preflight, launch, re-launch, landing), ``uwb`` (tags, network solve,
silent stations), ``operator_control``, ``setpoints`` (setpoint stream, safety filter,
response), ``law_loop`` (the engine's ticks, the end conditions) and ``watch`` (heartbeats,
velocity control, the silence check and a repair once deployed). What needs no shared state
is plain: ``slots`` (slots, clock, result) and ``documents`` (the run's JSON documents).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.world import World
from vehicle_bridge import BridgeEvent, Network

from .. import layers, rundir
from ..aiding import VehicleAiding
from ..deployment import Phase
from ..engine_process import EngineProcess, TickOutput
from ..fleet import FleetFile, UwbEntry
from ..network_service import NetworkService
from ..operator import ControlChannel
from ..positioning.live_network import LiveNetwork
from ..response import ResponseIdentifier
from ..safety import SetpointSafety
from ..scenario import Mission
from ..station_faults import StationFaults
from ..station_moved import StationMoved
from ..station_silence import StationSilence
from ..tags import TagPositioning, UwbFeed
from .documents import run_info, run_summary, stations_doc
from .law_loop import LawLoop
from .lifecycle import VehicleLifecycle
from .operator_control import OperatorControl
from .resume import Checkpoint, RunResume
from .setpoints import SetpointStream
from .slots import MissionClock, MissionError, RunResult, Slot
from .uwb import UwbPositioning
from .watch import FleetWatch

log = logging.getLogger(__name__)

FINAL_SOLVE_S = 30.0  # wall s the shutdown waits for the network's final solve
PHASE_NAMES = [p.value for p in Phase]


class _StoppedError(Exception):
    """A signal stopped the mission before the deployment started."""


class Supervisor(
    VehicleLifecycle,
    UwbPositioning,
    OperatorControl,
    SetpointStream,
    LawLoop,
    FleetWatch,
    RunResume,
):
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
        resume: Checkpoint | None = None,
    ) -> None:
        """``resume``: the checkpoint of a run to go on with (``gcs.mission.resume``)."""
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
            floor=mission.area,
        )
        self.network_solver = NetworkService(
            LiveNetwork(uwb.range_sigma_m), self._on_network_solution, self._on_network_error
        )
        self.uwb: UwbFeed | None = None
        self.silence = StationSilence(uwb.station_silent_s)  # stations whose module went quiet
        self.station_faults = StationFaults(fleet.station_min_battery_percent)
        self.station_moved = StationMoved()  # stations whose ranges left their solved places
        self._moved_checked = -math.inf  # mission time of the last check
        self.stations_retired: list[int] = []  # engine indices, in order
        self.reserve_released = False  # the plan took back the spares it held (engine event)
        self.relaunches = 0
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
        self.hazards_declared: list[np.ndarray] = []  # every one so far (for a resume)
        self._checkpoint_hazards: list[list] = []  # a resumed run's, declared again
        self._pending_retired: list[tuple[int, str]] = []  # (uav, reason), for the engine
        self._law_task: asyncio.Task | None = None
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
        # Checkpoints and resuming (gcs.mission.resume).
        self.resume = resume
        self._pids = [os.getpid()]
        self._engine_state = None  # the engine's last EngineState, for checkpoint.npz
        self._checkpoint_wall = -math.inf
        self._npz_task: asyncio.Future | None = None
        if resume is not None:
            self._take_over_checkpoint(resume)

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
        self._write_run_info()
        self.log_event("gcs", "run_start", None, pid=os.getpid(), resume=self.resume is not None)
        exit_code, reason = 1, "not started"
        await self.control.start()
        try:
            await self._until_stopped(self._connect())
            present = await self._until_stopped(self._wait_for_vehicles())
            await self._until_stopped(self._open_uwb())
            if self.resume is not None:
                await self._until_stopped(self._resume_fleet(present))
            else:
                await self._until_stopped(self._preflight(present))
                await self._create_engine()
            self._write_checkpoint_json()  # from now on a restart can take over
            self._spawn(self._setpoint_loop(), "setpoints")
            if self.fleet.speedup > 1:
                self._spawn(self._heartbeat_loop(), "gcs heartbeat")
            if self.resume is None:
                await self._launch()
            if not self.stop.is_set():
                self._law_task = self._spawn(self._law_loop(), "law")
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

    def _write_run_info(self) -> None:
        """run.json; a resumed run keeps the first run's and lists itself under ``resumed``."""
        info = run_info(self.fleet, self.mission, self.altitude)
        path = self.run_dir.path / "run.json"
        if self.resume is not None and path.is_file():
            with contextlib.suppress(ValueError, OSError):
                first = json.loads(path.read_text())
                resumed = [
                    *first.get("resumed", []),
                    {"started": info["started"], "pid": os.getpid()},
                ]
                info = first | {"resumed": resumed}
        self.run_dir.write_json("run.json", info)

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
        summary = run_summary(self, exit_code, reason, results)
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
            self.run_dir.write_json(
                "base_stations.json",
                stations_doc(self.output, self.uavs, self.network_solver.network),
            )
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
        await self._finish_checkpoint(exit_code, reason)
        if self.uwb is not None:
            self.uwb.close()
        self.network_solver.close()
        if self.net is not None:
            await self.net.close()
        if self.engine is not None:
            self.engine.close()
        # The last line: with the lines written before it, so lost lines can be told.
        self.log_event(
            "gcs", "run_end", None, exit_code=exit_code, reason=reason,
            lines_written=self.run_dir.lines_written(),
        )  # fmt: skip
        self.run_dir.close()
        return summary
