"""Resuming a deployment after the ground station died (``gcs run --resume RUN_DIR``).

Checkpoint. While the law runs, the supervisor keeps what a resumed run needs in the run
directory, each file written atomically (a temporary file, then ``os.replace``), so a
``kill -9`` leaves the last complete one:

* ``checkpoint.json`` (every CHECKPOINT_PERIOD_S of wall time, and at once when the stations
  change): the vehicles in engine order, the first three, the registered stations in landing
  order with their positions and σ, those told to land and not yet confirmed, the stations
  retired, each vehicle's phase, whether the
  floor was explored and the cover met, whether the engine had seen a fault and taken back
  its reserve, the hazard zones the operator declared (declared again by the resumed run),
  the clocks (mission and engine time) and counters;
* ``checkpoint.npz`` (every CHECKPOINT_PERIOD_S): the trajectory so far, the belief map
  snapshots so far (``gcs.layers``) and the engine's learnt belief map
  (:meth:`gcs.belief.BeliefMap.state`, arrays ``belief_*``).

At a clean end the checkpoint is marked ``ended``: there is nothing left to resume.

Resume. :func:`read_checkpoint` checks the directory (a run directory, a checkpoint that
parses and fits, a run that did not end) and raises :class:`ResumeError` naming the problem;
``gcs run`` exits 2 with it. The resumed run appends to the same ``events.jsonl``,
``tags.jsonl`` and ``network.jsonl``; its clocks go on from the checkpoint's, plus the time
the ground station was down; its trajectory and belief snapshots follow the first run's.
:meth:`RunResume._resume_fleet` (instead of preflight and launch) connects to every vehicle
of the checkpoint and sorts each by what it is doing now:

* a registered station stays one, at its registered position (not re-measured);
* a vehicle told to land as a station before the crash (its site committed) that is down
  now is registered at its measured position, as the landing's confirmation would have;
* an airborne vehicle is taken back under velocity control (OFFBOARD, GUIDED), as a vehicle
  that dropped out of it is; one that cannot be is landed, and is lost to the law;
* an airborne vehicle already in its land mode (a failsafe landing, or a station's landing)
  is let land first (bounded by ``timeouts.landing_s``), then sorted as on the floor;
* a vehicle on the floor that is no station (it failsafe-landed while the ground station was
  down, or was a spare) is a ground spare: while the cover is not met the engine flies it
  again at once (its first plan needs every vehicle), once it is met it stays parked.

A new engine is seeded with all that (``gcs.engine_seed``) and the deployment goes on. Every
vehicle found airborne counts as commanded by this ground station: every way out lands it.
A ``resumed`` event says what was recovered.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from vehicle_bridge import BridgeError, CommandError

from .. import layers, preflight
from ..engine_process import EngineProcess, EngineStartError, TickOutput
from ..engine_seed import EngineSeed
from ..fleet import format_errors
from .slots import CONTROL_MODES, MissionError, Slot, SlotState
from .watch import LAND_MODES

CHECKPOINT_JSON = "checkpoint.json"
CHECKPOINT_NPZ = "checkpoint.npz"
CHECKPOINT_FORMAT = 1
CHECKPOINT_PERIOD_S = 2.0  # wall s between checkpoints: the most a kill -9 loses
TELEMETRY_WAIT_S = 10.0  # wall s for every vehicle's position and landed state on resume
REACQUIRE_ATTEMPTS = 2
TRAJECTORY_KEYS = ("traj_t", "traj_position", "traj_phase", "tick_latency_s", "engine_step_s")


class ResumeError(ValueError):
    """A run directory that cannot be resumed; the message says why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StationDoc(_Strict):
    sysid: int
    position: tuple[float, float]
    sigma_m: float | None = None


class CheckpointDoc(_Strict):
    """``checkpoint.json``."""

    format: int
    written: float  # Unix s
    pid: int
    pids: list[int]  # every ground station process of this run, in order
    wall_start: float  # Unix s the run started
    mission_t: float
    engine_t: float
    deploy_start: float | None  # mission s of the first law tick
    speedup: float
    scenario: str
    sysids: list[int]  # engine order
    first_three: list[int]  # sysids
    start_positions: list[tuple[float, float]]
    stations: list[StationDoc]  # registered, landing order
    committed: list[StationDoc] = []  # told to land as stations, not yet confirmed
    landing_order: list[int] = []  # sysids of both, as the engine told them to land
    retired: list[int]  # sysids
    phases: list[str]
    exploration_done: bool
    cover_complete: bool
    faulted: bool = False  # the engine had seen a fault (plans only localisable)
    reserve_released: bool = False
    hazards: list[list[tuple[float, float]]] = []  # polygons the operator declared, m
    counters: dict[str, int]
    ticks: int
    slots_scheduled: int
    slots_on_time: int
    relaunches: int
    max_step_s: float
    statustext_collisions: int
    scan_sources: dict[str, int]
    ended: dict[str, Any] | None = None  # {exit_code, reason} once the run ended


@dataclass
class Checkpoint:
    """A checkpoint as read back: the document and the arrays of ``checkpoint.npz``."""

    path: Path  # the run directory
    doc: CheckpointDoc
    trajectory: dict[str, np.ndarray] | None = None
    belief: dict[str, np.ndarray] | None = None  # BeliefMap.state()
    snapshots: list[layers.BeliefSnapshot] = field(default_factory=list)

    @property
    def age_s(self) -> float:
        """Wall s since the checkpoint was written (at least the time the GCS was down)."""
        return max(0.0, time.time() - self.doc.written)


def read_checkpoint(run_dir: Path) -> Checkpoint:
    """The checkpoint of ``run_dir``; ResumeError says what is wrong with it."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ResumeError(f"{run_dir}: no such directory")
    if not (run_dir / "run.json").is_file() or not (run_dir / "events.jsonl").is_file():
        raise ResumeError(f"{run_dir}: not a run directory of gcs run (no run.json, events.jsonl)")
    path = run_dir / CHECKPOINT_JSON
    if not path.is_file():
        raise ResumeError(
            f"{path}: no checkpoint: the run stopped before its deployment started "
            "(nothing to resume: start a new run)"
        )
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResumeError(f"{path}: corrupt checkpoint: {exc}") from None
    if not isinstance(raw, dict):
        raise ResumeError(f"{path}: corrupt checkpoint: not a JSON object")
    if raw.get("format") != CHECKPOINT_FORMAT:
        raise ResumeError(
            f"{path}: checkpoint format {raw.get('format')!r}, this gcs reads {CHECKPOINT_FORMAT}"
        )
    try:
        doc = CheckpointDoc.model_validate(raw)
    except ValidationError as exc:
        raise ResumeError(f"corrupt checkpoint:\n{format_errors(str(path), exc)}") from None
    n = len(doc.sysids)
    if len(set(doc.sysids)) != n or len(doc.phases) != n or len(doc.start_positions) != n:
        raise ResumeError(f"{path}: corrupt checkpoint: sysids, phases, start_positions differ")
    known = set(doc.sysids)
    named = [*doc.first_three, *(s.sysid for s in doc.stations), *doc.retired]
    if len(doc.first_three) != 3 or not set(named) <= known:
        raise ResumeError(f"{path}: corrupt checkpoint: stations name vehicles not in sysids")
    if doc.ended is not None:
        raise ResumeError(
            f"{run_dir}: the run ended (exit {doc.ended.get('exit_code')}: "
            f"{doc.ended.get('reason')}); nothing to resume"
        )
    checkpoint = Checkpoint(run_dir, doc)
    npz = run_dir / CHECKPOINT_NPZ
    if npz.is_file():
        _read_arrays(npz, checkpoint)
    return checkpoint


def _read_arrays(npz: Path, checkpoint: Checkpoint) -> None:
    n = len(checkpoint.doc.sysids)
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:  # zipfile, OSError, ValueError: whatever a broken file raises
        raise ResumeError(f"{npz}: corrupt checkpoint: {exc}") from None
    if all(k in arrays for k in TRAJECTORY_KEYS):
        traj = {k: arrays[k] for k in TRAJECTORY_KEYS}
        t = len(traj["traj_t"])
        shapes_ok = (
            traj["traj_position"].shape == (t, n, 3)
            and traj["traj_phase"].shape == (t, n)
            and len(traj["tick_latency_s"]) == t
            and len(traj["engine_step_s"]) == t
        )
        if not shapes_ok:
            raise ResumeError(f"{npz}: corrupt checkpoint: trajectory arrays do not fit")
        checkpoint.trajectory = traj
    belief = {k.removeprefix("belief_"): v for k, v in arrays.items() if k.startswith("belief_")}
    checkpoint.belief = belief or None
    if "snap_t" in arrays:
        try:
            checkpoint.snapshots = [
                layers.BeliefSnapshot(
                    float(t), codes, float(cover), [tuple(s) for s in json.loads(str(sites))]
                )
                for t, codes, cover, sites in zip(
                    arrays["snap_t"],
                    arrays["snap_codes"],
                    arrays["snap_cover"],
                    arrays["snap_sites"],
                    strict=True,
                )
            ]
        except (KeyError, ValueError) as exc:
            raise ResumeError(f"{npz}: corrupt checkpoint: belief snapshots: {exc}") from None


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` to ``path`` atomically (in a worker thread: compression takes a while)."""
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


class RunResume:
    """Checkpoints while the law runs, and the resumed run's recovery of the fleet.

    A part of :class:`~gcs.mission.supervisor.Supervisor`: it works on the supervisor's
    state, which ``Supervisor.__init__`` sets up (``resume``: the Checkpoint to resume).
    """

    # ----- the resumed run's state, before anything connects ---------------------------------
    def _take_over_checkpoint(self, checkpoint: Checkpoint) -> None:
        """Clocks, trajectory, belief snapshots and counters go on from the checkpoint."""
        doc = checkpoint.doc
        down = checkpoint.age_s * self.clock.speedup  # vehicle s since the checkpoint
        # The mission clock goes on from the checkpoint's, the time down included.
        self.clock._t0 = time.monotonic() - (doc.mission_t + down) / self.clock.speedup
        self.deploy_start = doc.deploy_start
        if self.deploy_start is None:  # the law never ticked: it starts now
            self.deploy_start = doc.mission_t + down
        self.wall_start = time.monotonic() - (time.time() - doc.wall_start)
        traj = checkpoint.trajectory
        if traj is not None:
            self._traj_t = [float(t) for t in traj["traj_t"]]
            self._traj_pos = list(traj["traj_position"].astype(np.float32))
            self._traj_phase = list(traj["traj_phase"].astype(np.int8))
            self.tick_times = [float(x) for x in traj["tick_latency_s"]]
            self.step_times = [float(x) for x in traj["engine_step_s"]]
        self.beliefs = list(checkpoint.snapshots)
        self.counters = {k: doc.counters.get(k, 0) for k in self.counters}
        self.ticks = doc.ticks
        self.slots_scheduled, self.slots_on_time = doc.slots_scheduled, doc.slots_on_time
        self.relaunches = doc.relaunches
        self.max_step_s = doc.max_step_s
        self.statustext_collisions = doc.statustext_collisions
        self.scan_sources = dict(doc.scan_sources)
        self._pids = [*doc.pids, os.getpid()]
        self._checkpoint_hazards = [list(p) for p in doc.hazards]

    # ----- checkpoints -----------------------------------------------------------------------
    def _checkpoint_due(self) -> bool:
        """Ask the engine for its state at this tick? (every CHECKPOINT_PERIOD_S)"""
        return time.monotonic() - self._checkpoint_wall >= CHECKPOINT_PERIOD_S

    def _checkpoint(self, out: TickOutput, stations_changed: bool) -> None:
        """After a tick: the JSON when the stations changed or a state came, the arrays with
        every engine state (one write at a time, in a worker thread)."""
        if out.state is not None:
            self._engine_state = out.state
            self._checkpoint_wall = time.monotonic()
        if out.state is None and not stations_changed:
            return
        self._write_checkpoint_json()
        if out.state is not None and (self._npz_task is None or self._npz_task.done()):
            arrays = self._checkpoint_arrays()
            loop = asyncio.get_running_loop()
            path = self.run_dir.path / CHECKPOINT_NPZ
            self._npz_task = loop.run_in_executor(None, _write_npz, path, arrays)

    def _checkpoint_doc(self, ended: dict[str, Any] | None = None) -> dict[str, Any]:
        out = self.output
        state = self._engine_state
        stations = []
        for uav, position in out.stations if out is not None else []:
            slot = self.uavs[uav]
            stations.append(
                {"sysid": slot.sysid, "position": list(position), "sigma_m": slot.landing_sigma_m}
            )
        committed = [
            {"sysid": self.uavs[uav].sysid, "position": list(position)}
            for uav, position in (out.committed if out is not None else [])
        ]
        phases = [p.value for p in out.phase] if out is not None else ["explore"] * len(self.uavs)
        return {
            "format": CHECKPOINT_FORMAT,
            "written": time.time(),
            "pid": os.getpid(),
            "pids": self._pids,
            "wall_start": time.time() - (time.monotonic() - self.wall_start),
            "mission_t": self.clock.now(),
            "engine_t": self._engine_time(),
            "deploy_start": self.deploy_start,
            "speedup": self.clock.speedup,
            "scenario": self.mission.name,
            "sysids": [s.sysid for s in self.uavs],
            "first_three": [s.sysid for s in self.uavs if s.first_three],
            "start_positions": np.asarray(self.start_positions).round(3).tolist(),
            "stations": stations,
            "committed": committed,
            "landing_order": [self.uavs[u].sysid for u in out.landing_order] if out else [],
            "retired": [self.uavs[u].sysid for u in self.stations_retired],
            "phases": phases,
            "exploration_done": bool(state.exploration_done) if state is not None else False,
            "cover_complete": out is not None and out.cover_time is not None,
            "faulted": bool(state.faulted) if state is not None else False,
            "reserve_released": bool(self.reserve_released),
            "hazards": [np.asarray(p).round(3).tolist() for p in self.hazards_declared],
            "counters": dict(self.counters),
            "ticks": self.ticks,
            "slots_scheduled": self.slots_scheduled,
            "slots_on_time": self.slots_on_time,
            "relaunches": self.relaunches,
            "max_step_s": self.max_step_s,
            "statustext_collisions": self.statustext_collisions,
            "scan_sources": dict(self.scan_sources),
            "ended": ended,
        }

    def _write_checkpoint_json(self, ended: dict[str, Any] | None = None) -> None:
        if self.engine is None or len(self.uavs) == 0:
            return  # nothing a resumed run could take over
        self.run_dir.write_json(CHECKPOINT_JSON, self._checkpoint_doc(ended))

    def _checkpoint_arrays(self) -> dict[str, np.ndarray]:
        """Everything for checkpoint.npz, copied now (the lists grow as the law runs)."""
        n = len(self.uavs)
        arrays: dict[str, np.ndarray] = {
            "traj_t": np.array(self._traj_t, dtype=float),
            "traj_position": np.array(self._traj_pos, dtype=np.float32).reshape(-1, n, 3),
            "traj_phase": np.array(self._traj_phase, dtype=np.int8).reshape(-1, n),
            "tick_latency_s": np.array(self.tick_times, dtype=float),
            "engine_step_s": np.array(self.step_times, dtype=float),
        }
        if self._engine_state is not None:
            for name, value in self._engine_state.belief.items():
                arrays[f"belief_{name}"] = value
        if self.beliefs:
            arrays |= {
                "snap_t": np.array([s.t for s in self.beliefs]),
                "snap_codes": np.stack([s.codes for s in self.beliefs]),
                "snap_cover": np.array([s.cover for s in self.beliefs]),
                "snap_sites": np.array([json.dumps(s.sites) for s in self.beliefs]),
            }
        return arrays

    async def _finish_checkpoint(self, exit_code: int, reason: str) -> None:
        """At the end: the last arrays, and the JSON marked ended (nothing left to resume)."""
        if self._npz_task is not None:
            with contextlib.suppress(Exception):  # the final write below replaces it anyway
                await self._npz_task
        if self.engine is None or len(self.uavs) == 0:
            return
        _write_npz(self.run_dir.path / CHECKPOINT_NPZ, self._checkpoint_arrays())
        self._write_checkpoint_json({"exit_code": exit_code, "reason": reason})

    # ----- the resumed run: recover the fleet ------------------------------------------------
    async def _resume_fleet(self, present: list[Slot]) -> None:
        """Sort the checkpoint's vehicles by what they do now, take the airborne ones back,
        and start an engine seeded with the stations, the belief map and the rest."""
        checkpoint = self.resume
        doc = checkpoint.doc
        by_sysid = {s.sysid: s for s in present}
        missing = [s for s in doc.sysids if s not in by_sysid]
        if missing:
            raise MissionError(
                f"--resume: vehicle(s) {missing} of the run are not answering; a resumed run "
                "needs every vehicle it deployed"
            )
        self.uavs = [by_sysid[s] for s in doc.sysids]
        for k, slot in enumerate(self.uavs):
            slot.uav = k
            slot.first_three = slot.sysid in doc.first_three
        self.start_positions = np.array(doc.start_positions, dtype=float).reshape(-1, 2)
        await self._await_telemetry()
        registered = {st.sysid for st in doc.stations}
        committed = {st.sysid for st in doc.committed}
        retired = set(doc.retired)
        seed = EngineSeed(
            first_three=[self.by_sysid[s].uav for s in doc.first_three],
            stations=[(self.by_sysid[st.sysid].uav, st.position) for st in doc.stations],
            belief=checkpoint.belief,
            retired=[self.by_sysid[s].uav for s in doc.retired],
            exploration_done=doc.exploration_done,
            cover_complete=doc.cover_complete,
            faulted=doc.faulted,
            reserve_released=doc.reserve_released,
        )
        self.reserve_released = doc.reserve_released
        self.stations_retired = list(seed.retired)
        reacquiring: list[Slot] = []
        settling: list[Slot] = []  # landing, or landed and not yet disarmed
        found: dict[str, list[int]] = {
            "airborne": [], "landing": [], "retired": [], "first_three_on_ground": [],
        }  # fmt: skip
        for slot in self.uavs:
            v = slot.vehicle
            tel = v.telemetry
            slot.update_position(self.clock.speedup)
            airborne = tel.armed and (
                (tel.altitude or 0.0) > 0.2
                or tel.landed_state_name in ("takeoff", "in_air", "landing")
            )
            if tel.armed:
                # Ours now: every way out lands it; and one armed on the floor is landed
                # (NAV_LAND, the autopilot disarms), never disarmed by command, in case it
                # is still descending its last centimetres.
                v.commanded_airborne = True
            if slot.sysid in registered:
                slot.state = SlotState.LANDED
                slot.landing_sigma_m = next(
                    st.sigma_m for st in doc.stations if st.sysid == slot.sysid
                )
            elif slot.sysid in retired:
                slot.state = SlotState.LANDED
                found["retired"].append(slot.sysid)
            elif airborne and tel.mode == LAND_MODES.get(v.flavor):
                # Landing (a station told to, or a failsafe): let it, and see where it ends.
                slot.state = SlotState.LANDED
                self._start_landing(slot, "landing while the GCS was down")
                settling.append(slot)
                found["landing"].append(slot.sysid)
            elif airborne:
                slot.state = SlotState.LAUNCHING
                reacquiring.append(slot)
                found["airborne"].append(slot.sysid)
            elif slot.first_three and not doc.stations:
                slot.state = SlotState.GROUND  # the engine lands it where it stands
                found["first_three_on_ground"].append(slot.sysid)
            else:
                slot.state = SlotState.LANDED
                if tel.armed:  # landed, not yet disarmed: disarm it
                    self._start_landing(slot, "landed while the GCS was down")
                settling.append(slot)
        started = time.monotonic()
        # Take the airborne ones back while the rest settle and the engine starts: they
        # hover meanwhile, on the zero setpoint the hand-over streams.
        tasks = [
            self._spawn(self._reacquire(slot), f"reacquire {slot.sysid}") for slot in reacquiring
        ]
        landings = [s.landing_task for s in settling if s.landing_task is not None]
        if landings:
            await asyncio.wait(landings, timeout=self.clock.wall(self.fleet.timeouts.landing_s))
        landed_stations, spares = [], []
        for slot in settling:
            slot.update_position(self.clock.speedup)
            down = slot.state is SlotState.LANDED and not slot.vehicle.telemetry.armed
            if down and slot.sysid in committed:
                # Told to land as a station before the kill, down now: a station where it is,
                # as the landing's confirmation would have registered it.
                seed.stations.append((slot.uav, tuple(float(c) for c in slot.position[:2])))
                landed_stations.append(slot.sysid)
            else:
                self._ground_spare(seed, slot)
                spares.append(slot.sysid)
        # Each station saw three landed before it: the engine's landing order, kept.
        rank = {sysid: k for k, sysid in enumerate(doc.landing_order)}
        seed.stations.sort(key=lambda st: rank.get(self.uavs[st[0]].sysid, len(rank)))
        await self._create_seeded_engine(seed)
        results = await asyncio.gather(*tasks) if tasks else []
        taken = [s.sysid for s, ok in zip(reacquiring, results, strict=True) if ok]
        self.log_event(
            "gcs", "resumed", None, pid=os.getpid(), pids=self._pids,
            checkpoint_age_s=round(checkpoint.age_s, 3),
            stations=[self.uavs[u].sysid for u, _ in seed.stations],
            stations_landed_while_down=landed_stations,
            airborne_reacquired=taken,
            reacquire_failed=[s for s in found["airborne"] if s not in taken],
            landing=found["landing"], ground_spares=spares,
            relaunch=[self.uavs[u].sysid for u in seed.relaunch],
            parked=[self.uavs[u].sysid for u in seed.parked],
            retired=found["retired"],
            first_three_on_ground=found["first_three_on_ground"],
            belief_restored=checkpoint.belief is not None,
            trajectory_ticks=len(self._traj_t), cover_complete=doc.cover_complete,
            recover_s=round(time.monotonic() - started, 3), engine_t=round(self._engine_time(), 3),
        )  # fmt: skip
        self.say(
            f"gcs run: resumed {checkpoint.path}: {len(seed.stations)} station(s), "
            f"{len(taken)} of {len(reacquiring)} airborne vehicle(s) back under velocity "
            f"control, {len(spares)} on the floor as spares"
        )

    def _ground_spare(self, seed: EngineSeed, slot: Slot) -> None:
        """A landed vehicle that is no station: flown again while the cover is short."""
        (seed.parked if seed.cover_complete else seed.relaunch).append(slot.uav)

    async def _await_telemetry(self) -> None:
        """Ask for the telemetry streams (as preflight does), and wait a little for every
        vehicle's position, landed state and mode: what sorting them needs."""

        async def ask(slot: Slot) -> None:
            rates = preflight.stream_rates(slot.vehicle.autopilot, self.mission.sensor.rate_hz)
            try:
                await slot.vehicle.request_rates(rates)
            except (BridgeError, ValueError) as exc:
                self.log_event("gcs", "rates_not_set", slot.sysid, error=str(exc))

        await asyncio.gather(*(ask(s) for s in self.uavs))

        def known(slot: Slot) -> bool:
            t = slot.vehicle.telemetry
            return t.position_ned is not None and t.mode is not None and t.altitude is not None

        deadline = time.monotonic() + TELEMETRY_WAIT_S
        while not all(known(s) for s in self.uavs) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        lacking = [s.sysid for s in self.uavs if not known(s)]
        if lacking:
            raise MissionError(f"--resume: no position or mode from vehicle(s) {lacking}")

    async def _reacquire(self, slot: Slot) -> bool:
        """Back under velocity control, or landed (and lost to the law)."""
        v = slot.vehicle
        budget = self.clock.wall(self.fleet.timeouts.launch_s)
        try:
            await asyncio.wait_for(self._reacquire_steps(slot), budget)
        except (BridgeError, TimeoutError, ValueError) as exc:
            self.log_event("gcs", "reacquire_failed", slot.sysid, error=str(exc) or repr(exc))
            slot.state = SlotState.FAILED
            self._pending_lost.append(slot.uav)
            self._start_landing(slot, "not taken back under velocity control after the restart")
            return False
        slot.state = SlotState.FLYING
        slot.reengaged = False
        self.log_event(
            "gcs", "under_velocity_control", slot.sysid, mode=v.telemetry.mode, reacquired=True
        )
        return True

    async def _reacquire_steps(self, slot: Slot) -> None:
        v = slot.vehicle
        for attempt in range(1, REACQUIRE_ATTEMPTS + 1):
            try:
                if v.telemetry.mode != CONTROL_MODES[v.flavor] or not v.streaming:
                    await v.start_velocity_control()
                return
            except (CommandError, BridgeError) as exc:
                self.log_event(
                    "gcs", "reacquire_retry", slot.sysid, attempt=attempt, error=str(exc)
                )
                if attempt == REACQUIRE_ATTEMPTS:
                    raise

    async def _create_seeded_engine(self, seed: EngineSeed) -> None:
        self.say("gcs run: starting the deployment engine with the recovered state")
        loop = asyncio.get_running_loop()
        t = self._engine_time()
        start = self.start_positions
        try:
            self.engine = await loop.run_in_executor(
                None, EngineProcess, self.mission, start, seed, t
            )
        except EngineStartError as exc:
            raise MissionError(str(exc)) from None
        self._make_filters(len(self.uavs))
        for polygon in self._checkpoint_hazards:  # as the operator declared them
            polygon = np.asarray(polygon, dtype=float)
            self.safety.declare_hazard(polygon, t)
            self._pending_hazards.append(polygon)
            self.hazards_declared.append(polygon)
        self.log_event(
            "gcs", "engine_created", None, uavs=len(self.uavs),
            sysids=[s.sysid for s in self.uavs],
            first_three=[self.uavs[u].sysid for u in seed.first_three],
            start_positions=np.asarray(start).round(3).tolist(), seeded=True,
        )  # fmt: skip


def check_fits(checkpoint: Checkpoint, scenario_name: str, fleet_sysids: set[int]) -> None:
    """The fleet file must be the run's: same scenario, every vehicle of the checkpoint."""
    doc = checkpoint.doc
    if doc.scenario != scenario_name:
        raise ResumeError(
            f"{checkpoint.path}: the run flew scenario {doc.scenario!r}, the fleet file's is "
            f"{scenario_name!r}"
        )
    absent = sorted(set(doc.sysids) - fleet_sysids)
    if absent:
        raise ResumeError(
            f"{checkpoint.path}: vehicle(s) {absent} of the run are not in the fleet file"
        )
