"""Headless fire-field simulation: the deployment engine on in-process point-mass multirotors.

The vehicles use sim_vehicle's kinematics (velocity tracking bounded by a_max and v_max) and
sim_vehicle's world for obstacle scans and wall contact, so this is the MAVLink demo minus the
links. The engine sees only scans and positions, never the obstacles.

Sensing: by default the scenario's ray scan (OBSTACLE_DISTANCE, 72 sectors of 5°). With
``proximity_sectors = P`` the vehicles report as ArduPilot's proximity library does over
DISTANCE_SENSOR: the least range in each of P wedges of 360°/P (``sim_vehicle.world.
wedge_minima``), which the engine takes as the live ground station does (``gcs.scans``).

Faults (:class:`Faults`, off by default): base stations retired at a time or once deployed,
and vehicles lost at random times (they land where they are and never answer again). They are
drawn from a random generator of their own, so a run without faults is unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import shapely

from sim_vehicle.dynamics import Limits, step_velocity_tracking
from sim_vehicle.kernels import close_pairs
from sim_vehicle.world import World, wedge_minima

from . import metrics, repair
from .deployment import AIRBORNE, DeploymentEngine, Phase, in_phases, warm_up
from .scans import sector_map
from .scenario import Mission, mission_of

DT = 0.1  # s: the law and setpoint rate, 10 Hz as over MAVLink
SNAPSHOT_TIMES = (10.0, 20.0, 40.0, 50.0, 60.0)  # the paper's Fig. 2 panels
ALTITUDE_GAIN = 1.5  # 1/s: altitude hold while flying
LANDING_CONFIRM_S = 2.0  # touchdown to disarmed, as PX4's COM_DISARM_LAND default
_AIRBORNE = in_phases(*AIRBORNE)  # by phase code


@dataclass(frozen=True)
class Faults:
    """Failures injected into a run, seeded by the run's seed."""

    retire_stations: int = 0  # base stations retired at once, chosen at random
    retire_at_s: float | None = None  # simulated time; None: once the cover is complete
    lose_fraction: float = 0.0  # share of the fleet lost at random times
    lose_within_s: float = 60.0  # loss times are uniform on (lose_after_s, this]
    lose_after_s: float = 0.0

    @property
    def active(self) -> bool:
        return self.retire_stations > 0 or self.lose_fraction > 0


@dataclass
class _FaultLog:
    retired: list[int] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)  # when a fault struck


@dataclass
class Snapshot:
    t: float
    positions: np.ndarray  # (N, 2)
    phases: list[str]
    stations: np.ndarray  # (K, 2) registered so far


@dataclass
class SimulationResult:
    summary: dict[str, object]
    base_stations: np.ndarray  # (K, 2) in landing order
    snapshots: list[Snapshot] = field(default_factory=list)
    trajectories: np.ndarray | None = None  # (T, N, 2) sampled at 1 Hz
    engine: DeploymentEngine | None = None


def simulate(
    world: World,
    seed: int = 0,
    uavs: int | None = None,
    mission: Mission | None = None,
    progress: Callable[[float, float], None] | None = None,
    proximity_sectors: int | None = None,
    faults: Faults | None = None,
) -> SimulationResult:
    """Run one deployment to completion (or the scenario's time limit).

    The wall time counts from the engine's creation, once its compiled kernels are loaded.
    ``proximity_sectors``: report obstacles as that many proximity wedges (8: ArduPilot)
    instead of the scenario's ray scan (see the module docstring). ``faults``: stations
    retired and vehicles lost during the run (:class:`Faults`); the summary then says whether
    and how fast the cover came back.
    """
    mission = mission or mission_of(world)
    spec = world.spec
    n = uavs or spec.uavs
    rng = np.random.default_rng(seed)
    start = world.start_positions(n, rng)
    warm_up(mission, start)
    wall_start = time.perf_counter()
    altitude = spec.vehicle.takeoff_altitude_m
    pos = np.column_stack([start, np.full(n, altitude)])
    heading = rng.uniform(0, 2 * math.pi, n)
    vel = np.column_stack(
        [
            spec.initial_speed_m_s * np.cos(heading),
            spec.initial_speed_m_s * np.sin(heading),
            np.zeros(n),
        ]
    )
    limits = Limits(
        spec.vehicle.v_max_m_s,
        spec.vehicle.a_max_m_s2,
        spec.vehicle.climb_rate_m_s,
        spec.vehicle.descent_rate_m_s,
    )
    engine = DeploymentEngine(mission, start)
    body = spec.vehicle.body_radius_m
    scan_every = max(1, round(1.0 / (spec.sensor.rate_hz * DT)))
    proximity = None
    if proximity_sectors is not None:
        if not 1 <= proximity_sectors <= spec.sensor.sectors:
            raise ValueError(
                f"proximity_sectors {proximity_sectors}: must be 1..{spec.sensor.sectors}"
            )
        width = 2 * math.pi / proximity_sectors
        proximity = sector_map(
            np.arange(proximity_sectors) * width,
            np.full(proximity_sectors, width),
            mission.sensor.sectors,
        )
    landing = np.zeros(n, dtype=bool)
    touchdown_at = np.full(n, np.nan)
    confirmed = np.zeros(n, dtype=bool)
    in_wall_contact = np.zeros(n, dtype=bool)
    uav_contacts: set[tuple[int, int]] = set()
    collisions = boundary_exits = 0
    outside = np.zeros(n, dtype=bool)
    min_sep = math.inf
    min_clear = math.inf
    snapshots: list[Snapshot] = []
    pending_snaps = list(SNAPSHOT_TIMES)
    trajectory = []
    step = 0
    t = 0.0
    cover_time = None
    v_cmd = np.zeros((n, 3))
    faults = faults or Faults()
    # Their own generator: drawing faults must not shift the fault-free run's random numbers.
    fault_rng = np.random.default_rng([seed, 14])
    loss_times = sorted(
        fault_rng.uniform(
            faults.lose_after_s, faults.lose_within_s, round(faults.lose_fraction * n)
        ).tolist()
    )
    retire_pending = faults.retire_stations > 0
    struck = _FaultLog()
    while t < spec.time_limit_s:
        step += 1
        t = step * DT
        while loss_times and loss_times[0] <= t:
            loss_times.pop(0)
            # The link is gone for good: the vehicle lands where it is, the engine is told.
            flying_now = np.nonzero(_AIRBORNE[engine.code] & ~confirmed)[0]
            if flying_now.size:
                uav = int(fault_rng.choice(flying_now))
                landing[uav] = True
                engine.on_lost(uav, t)
                struck.lost.append(uav)
                struck.times.append(t)
        # "Deployed": the cover objective met (spares may still be landing, or never park).
        deployed = engine.cover_time is not None
        due = deployed if faults.retire_at_s is None else t >= faults.retire_at_s
        if retire_pending and due:
            retire_pending = False
            serving = [s.uav for s in engine.stations]
            count = min(faults.retire_stations, len(serving))
            chosen = fault_rng.choice(serving, size=count, replace=False).tolist()
            engine.retire_stations(chosen, t, "injected")
            struck.retired += chosen
            struck.times.append(t)
        airborne = _AIRBORNE[engine.code] & ~confirmed
        if step % scan_every == 1 or scan_every == 1:
            scanning = np.nonzero(airborne & (pos[:, 2] > 0.05))[0]
            ranges = world.scan(pos[scanning, :2])
            localized = None
            if proximity is not None:
                wedges = wedge_minima(ranges, spec.sensor.increment_deg, proximity_sectors)
                ranges = proximity.apply(wedges, spec.sensor.max_range_m)
                localized = np.full(len(scanning), proximity.localized)
            engine.observe_scans(scanning, pos[scanning, :2], ranges, localized)
        commands = engine.step(t, pos[:, :2], vel[:, :2], DT)
        landing[commands.land] = True
        if commands.take_off:  # re-launched for a repair: it flies again
            landing[commands.take_off] = False
            confirmed[commands.take_off] = False
            touchdown_at[commands.take_off] = np.nan
        steer = ~np.isnan(commands.velocity[:, 0]) & ~landing
        v_cmd[:, :2] = np.where(steer[:, None], commands.velocity, 0.0)
        v_cmd[:, 2] = np.where(
            steer, ALTITUDE_GAIN * (altitude - pos[:, 2]), np.where(landing, -limits.v_down, 0.0)
        )
        old = pos
        pos, vel = step_velocity_tracking(pos, vel, v_cmd, DT, limits)
        # Walls stop a vehicle: it keeps its last position, as sim_vehicle's do.
        flying = pos[:, 2] > 0.0
        clear, inside = world.clearance_and_inside(pos[:, :2])
        contact = flying & (clear < body)
        collisions += int(np.count_nonzero(contact & ~in_wall_contact))
        in_wall_contact = contact
        if contact.any():
            pos[contact] = old[contact]
            vel[contact] = 0.0
            inside[contact] = shapely.contains_xy(world.area, pos[contact, 0], pos[contact, 1])
        if flying.any():
            min_clear = min(min_clear, float(clear[flying].min()))
        now_outside = flying & ~inside
        boundary_exits += int(np.count_nonzero(now_outside & ~outside))
        outside = now_outside
        idx = np.nonzero(flying)[0]
        if len(idx) > 1:
            least, touching = close_pairs(pos, idx, 2 * body)
            min_sep = min(min_sep, least)
            for a, b in touching.tolist():
                if (a, b) not in uav_contacts:
                    collisions += 1
                    uav_contacts.add((a, b))
        # Touchdown, then the vehicle's disarm delay, then the engine hears of it.
        if landing.any():
            down = landing & (pos[:, 2] <= 0.0) & np.isnan(touchdown_at)
            touchdown_at[down] = t
            ready = landing & ~confirmed & (t - touchdown_at >= LANDING_CONFIRM_S)
            for uav in np.nonzero(ready)[0]:
                confirmed[uav] = True
                engine.on_landed(int(uav), pos[uav, :2].copy(), t)
        if pending_snaps and t >= pending_snaps[0] - 1e-9:
            pending_snaps.pop(0)
            snapshots.append(_snapshot(t, pos, engine))
        if step % round(1.0 / DT) == 0:
            trajectory.append(pos[:, :2].copy())
        if progress:
            progress(t, spec.time_limit_s)
        if engine.cover_time is not None and cover_time is None:
            cover_time = engine.cover_time
        if (engine.settled or engine.out_of_vehicles) and not retire_pending and not loss_times:
            break
    snapshots.append(_snapshot(t, pos, engine))
    wall = time.perf_counter() - wall_start
    stations = np.array([s.position for s in engine.stations]).reshape(-1, 2)
    cover = metrics.cover_summary(world, stations)
    reached = cover["los3_fraction"] == 1.0 and cover["localizable"]
    summary: dict[str, object] = {
        "scenario": spec.name,
        "seed": seed,
        "sensing": (
            "obstacle_distance" if proximity_sectors is None else f"proximity:{proximity_sectors}"
        ),
        "los3_fraction": cover["los3_fraction"],
        "localizable": cover["localizable"],
        "completion_time_s": round(cover_time, 2) if cover_time is not None and reached else None,
        "gcs_cover_time_s": round(cover_time, 2) if cover_time is not None else None,
        "settled_time_s": round(t, 2) if engine.settled else None,
        "base_stations": len(stations),
        "uavs": n,
        "spares_parked": int((engine.phase == Phase.PARKED).sum()),
        "short_of_vehicles": engine.fleet_short,
        "collisions": collisions,
        "boundary_exits": boundary_exits,
        "min_uav_separation_m": round(min_sep, 3) if math.isfinite(min_sep) else None,
        "min_obstacle_clearance_m": round(min_clear, 3) if math.isfinite(min_clear) else None,
        "uncovered_cells": cover["uncovered_cells"],
        "belief_cover_fraction": round(engine.belief_cover_fraction(), 4),
        "relay_edges": len(metrics.relay_edges(world, stations, mission.law.relay_distance_m)),
        "simulated_time_s": round(t, 2),
        "wall_time_s": round(wall, 3),
        "realtime_factor": round(t / wall, 1),
    }
    if faults.active:
        summary.update(_fault_summary(engine, struck, cover, t))
    return SimulationResult(summary, stations, snapshots, np.array(trajectory), engine)


def _fault_summary(
    engine: DeploymentEngine, struck: _FaultLog, cover: dict[str, object], t: float
) -> dict[str, object]:
    """Whether the cover came back after the faults (on ground truth), how fast, and if not,
    why."""
    restored = cover["los3_fraction"] == 1.0 and bool(cover["localizable"])
    last = max(struck.times, default=None)
    since = None
    if restored and last is not None and engine.cover_time is not None:
        since = round(max(0.0, engine.cover_time - last), 2)
    reason = None
    if not restored:
        short = engine.cover_shortfall()
        reason = repair.shortfall_reason(
            short["stations_needed"], short["vehicles_left"], short["cells_unreachable"]
        )
        if reason is None and cover["los3_fraction"] < 1.0:
            reason = f"covered on the belief map, {cover['uncovered_cells']} cells short in truth"
        elif reason is None:
            reason = (
                "not localisable in truth: a station sees "
                f"{cover['min_earlier_views']} earlier ones"
            )
        if not engine.settled:
            reason += f"; time limit {t:.0f} s reached"
    return {
        "cover_restored": restored,
        "time_to_restore_s": since,
        "stations_retired": len(struck.retired),
        "stations_unlocated": sum(e.kind == "station_unlocated" for e in engine.events),
        "stations_unlocalisable": sum(e.kind == "station_unlocalisable" for e in engine.events),
        "vehicles_lost": len(struck.lost),
        "repair_stations": sum(s.index in engine.repair_sites for s in engine.stations),
        "not_restored_reason": reason,
    }


def _snapshot(t: float, pos: np.ndarray, engine: DeploymentEngine) -> Snapshot:
    stations = np.array([s.position for s in engine.stations]).reshape(-1, 2)
    return Snapshot(t, pos[:, :2].copy(), [p.value for p in engine.phase], stations)
