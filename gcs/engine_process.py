"""The deployment engine in a process of its own, one tick at a time.

The engine (``gcs.deployment.DeploymentEngine``) is pure but may take from milliseconds to
seconds a tick (map refreshes, station planning), and many of its numpy and scipy calls hold
the GIL. :class:`EngineProcess` runs it in a child process, so the ground station's asyncio
loop (links, setpoints, landings, UWB) never waits for it: a tick goes in as a
:class:`TickInput` (positions, fresh scans, landings, losses, stations retired) and comes back
as a :class:`TickOutput` (velocities, landings, take-offs, new events, phases, stations).
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import layers
from .deployment import DeploymentEngine, warm_up
from .engine_seed import EngineSeed, EngineState, engine_state, seed_engine
from .scenario import Mission

# The engine process yields the CPU to the links (and, here, to sims), but not so far that a
# busy neighbour at the default priority starves it (nice 10 left it a tenth of a core).
ENGINE_NICENESS = 5
# The engine compiles its kernels on a machine's first run: about a minute here, several on a
# machine a few times slower and busy. The vehicles wait on the floor meanwhile.
ENGINE_START_S = 900.0


class EngineStartError(RuntimeError):
    """The engine process died or did not answer within ENGINE_START_S."""


@dataclass
class TickInput:
    t: float
    dt: float
    positions: np.ndarray  # (N, 2)
    velocities: np.ndarray  # (N, 2)
    scan_uavs: np.ndarray
    scan_positions: np.ndarray
    scan_ranges: np.ndarray
    landed: list[tuple[int, np.ndarray, float]]
    lost: list[int]
    regained: list[int]
    #: (M,) whether each scan's hits are localized (``gcs.scans``); None: all are.
    scan_localized: np.ndarray | None = None
    spares_home: bool = False  # the operator asked: explorers not needed go home now
    want_map: bool = False  # answer with a belief snapshot (gcs.layers)
    # Hazard zones (K, 2) in m the operator declared since the last tick, declared at ``t``.
    hazards: list[np.ndarray] = field(default_factory=list)
    # (N,) σ of each position where it is a fused estimate (UWB aiding); None: exact.
    position_sigma_m: np.ndarray | None = None
    # Base stations (uav, reason) that stopped serving since the last tick (UWB silence).
    retired: list[tuple[int, str]] = field(default_factory=list)
    want_state: bool = False  # answer with the engine's state, for a checkpoint


@dataclass
class TickOutput:
    velocity: np.ndarray
    land: list[int]
    events: list[Any]
    phase: np.ndarray  # Phase objects
    cover_time: float | None
    settled: bool
    stations: list[tuple[int, tuple[float, float]]]  # (uav, position) in landing order
    belief_cover: float
    step_s: float
    exploration_starved: bool = False
    belief: layers.BeliefSnapshot | None = None
    short_of_vehicles: bool = False  # every vehicle placed, the plan wanted more
    take_off: list[int] = field(default_factory=list)  # landed UAVs to fly again (a repair)
    state: EngineState | None = None  # asked for by want_state (gcs.mission.resume)
    #: (uav, position) told to land as stations, not yet registered, in landing order
    committed: list[tuple[int, tuple[float, float]]] = field(default_factory=list)
    landing_order: list[int] = field(default_factory=list)  # stations, committed or not


class EngineWorker:
    """Owns the engine; every call on it happens here, in order (in the engine process)."""

    def __init__(self, engine: DeploymentEngine) -> None:
        self.engine = engine
        self._events_seen = 0

    def tick(self, inp: TickInput) -> TickOutput:
        start = time.perf_counter()
        e = self.engine
        for uav, position, t in inp.landed:
            e.on_landed(uav, position, t)
        for uav in inp.lost:
            e.on_lost(uav, inp.t)
        for uav in inp.regained:
            e.on_regained(uav, inp.t)
        if inp.spares_home:
            e.request_spares_home()
        for polygon in inp.hazards:
            e.declare_hazard(polygon, inp.t)
        for reason in dict.fromkeys(r for _, r in inp.retired):
            e.retire_stations([u for u, r in inp.retired if r == reason], inp.t, reason)
        if len(inp.scan_uavs):
            e.observe_scans(inp.scan_uavs, inp.scan_positions, inp.scan_ranges, inp.scan_localized)
        cmds = e.step(inp.t, inp.positions, inp.velocities, inp.dt, inp.position_sigma_m)
        events = e.events[self._events_seen :]
        self._events_seen = len(e.events)
        stations = [(s.uav, (float(s.position[0]), float(s.position[1]))) for s in e.stations]
        return TickOutput(
            cmds.velocity,
            list(cmds.land),
            events,
            e.phase.copy(),
            e.cover_time,
            e.settled,
            stations,
            e.belief_cover_fraction(),
            time.perf_counter() - start,
            e.exploration_starved,
            layers.snapshot(e, inp.t) if inp.want_map else None,
            e.fleet_short,
            list(cmds.take_off),
            engine_state(e) if inp.want_state else None,
            e.committed_stations,
            list(e.landing_order),
        )


_WORKER: EngineWorker | None = None


def _engine_process_init(
    mission: Mission,
    start: np.ndarray,
    parent: int,
    seed: EngineSeed | None = None,
    seed_t: float = 0.0,
) -> None:
    """In the engine process: build the engine (seeded for a resumed run), and die with the
    ground station."""
    global _WORKER
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the ground station's to handle
    with contextlib.suppress(OSError):  # links and setpoints first: a late law tick only hovers
        os.nice(ENGINE_NICENESS)
    with contextlib.suppress(Exception):  # Linux: SIGKILL when the parent dies
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG

    def watch_parent() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch_parent, daemon=True, name="parent watch").start()
    warm_up(mission, start)
    engine = DeploymentEngine(mission, start)
    if seed is not None:
        seed_engine(engine, seed, seed_t)
    _WORKER = EngineWorker(engine)


def _engine_first_three() -> list[int]:
    return _WORKER.engine.first_three


def _engine_tick(inp: TickInput) -> TickOutput:
    return _WORKER.tick(inp)


class EngineProcess:
    """The deployment engine in its own process, one tick at a time.

    The engine's long numpy and scipy calls (map refreshes, station planning) can take
    seconds for a large fleet and many of them hold the GIL: on a thread they would stall the
    event loop, and with it the setpoint stream (PX4 drops out of OFFBOARD after 1 s without
    one). In a process they cannot; a tick's inputs and answer are small (positions, fresh
    scans, commands, new events).
    """

    def __init__(
        self,
        mission: Mission,
        start: np.ndarray,
        seed: EngineSeed | None = None,
        seed_t: float = 0.0,
    ) -> None:
        """``seed`` (at engine time ``seed_t``): a resumed run's engine (gcs.engine_seed)."""
        self._pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_engine_process_init,
            initargs=(mission, np.asarray(start, dtype=float), os.getpid(), seed, seed_t),
        )
        started = self._pool.submit(_engine_first_three)
        try:
            self.first_three = started.result(timeout=ENGINE_START_S)
        except Exception as exc:  # a dead engine process, or one that never got going
            self._pool.shutdown(wait=False, cancel_futures=True)
            what = "did not start" if isinstance(exc, TimeoutError) else "failed to start"
            raise EngineStartError(
                f"the deployment engine {what} within {ENGINE_START_S:g} s: {exc!r}"
            ) from None

    async def tick(self, inp: TickInput) -> TickOutput:
        return await asyncio.wrap_future(self._pool.submit(_engine_tick, inp))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
