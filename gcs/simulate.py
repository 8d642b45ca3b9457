"""Headless fire-field simulation: the deployment engine on in-process point-mass multirotors.

The vehicles use sim_vehicle's kinematics (velocity tracking bounded by a_max and v_max) and
sim_vehicle's world for obstacle scans and wall contact, so this is the MAVLink demo minus the
links. The engine sees only scans and positions, never the obstacles.

Sensing: by default the scenario's ray scan (OBSTACLE_DISTANCE, 72 sectors of 5°). With
``proximity_sectors = P`` the vehicles report as ArduPilot's proximity library does over
DISTANCE_SENSOR: the least range in each of P wedges of 360°/P (``sim_vehicle.world.
wedge_minima``), which the engine takes as the live ground station does (``gcs.scans``).

Navigation drift (``sim_vehicle.nav_drift``, the scenario's ``vehicle.nav_drift``, on by
default): each vehicle's position as the engine knows it is its drifting on-board estimate, its
scans are reported in its drifted frame and its velocity commands are flown rotated by its
heading error, exactly as sim_vehicle's vehicles do over MAVLink. Stations are registered
where the engine believes they landed; the cover (``los3_fraction``) is scored on where they
truly are. :func:`ideal_world` turns the drift off.

UWB-aided positions (with drift on): as the live ground station does, each flying vehicle's
position used by the law and the planner is its odometry fused with its own UWB node's ranges
to the landed stations (``gcs.positioning.aided``), measured through sim_vehicle's UWB error
model at the console's NodeFrame2 rate against the truth; a station is registered at its
fused position, and its covariance goes with it as that anchor's uncertainty.

Faults (:class:`Faults`, off by default): base stations retired at a time or once deployed,
and vehicles lost at random times (they land where they are and never answer again). They are
drawn from a random generator of their own, so a run without faults is unchanged.

Hazard zones (the scenario's ``hazards``, ``gcs simulate --hazard``): each is declared to the
engine at its time (``DeploymentEngine.declare_hazard``), as an operator would; the simulator
counts incursions on the truth (a flying vehicle entering a hazard after it had been outside
since the declaration; vehicles caught inside leave, which is no incursion) and scores the
cover on the floor outside the hazards.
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
from sim_vehicle.nav_drift import NavDrift, rotate_scan
from sim_vehicle.world import World, wedge_minima

from . import metrics, repair
from .deployment import AIRBORNE, DeploymentEngine, Phase, in_phases, warm_up
from .hazard import HazardZones
from .positioning.aided import MODULE_HEIGHT_M, AidedPosition, AidingParams
from .positioning.network import calibrate_offset, summarise_ranges
from .scans import sector_map
from .scenario import Mission, mission_of

DT = 0.1  # s: the law and setpoint rate, 10 Hz as over MAVLink
SNAPSHOT_TIMES = (10.0, 20.0, 40.0, 50.0, 60.0)  # the paper's Fig. 2 panels
ALTITUDE_GAIN = 1.5  # 1/s: altitude hold while flying
LANDING_CONFIRM_S = 2.0  # touchdown to disarmed, as PX4's COM_DISARM_LAND default
RANGE_EVERY = 2  # law steps between a vehicle's UWB reports: 5 Hz, sim_vehicle's NodeFrame2
RANGES_PER_REPORT = 12  # nearest stations fused per report (a LinkTrack frame lists all)
PEER_RANGE_M = 6.0  # ranges to other flying vehicles fused within this (their separation)
PEER_COV_FACTOR = 3.0
NLOS_GAP_DB = 6.0  # the receiver's hint: rx − fp > 6 dB
CALIBRATION_SAMPLES = 64  # per start-box pair: the live network's ring (RING_SAMPLES)
AIDING_SIGMA_M = AidingParams().range_sigma_m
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
    base_stations: np.ndarray  # (K, 2) in landing order, where they truly landed
    snapshots: list[Snapshot] = field(default_factory=list)
    trajectories: np.ndarray | None = None  # (T, N, 2) sampled at 1 Hz
    engine: DeploymentEngine | None = None
    registered_stations: np.ndarray | None = None  # (K, 2) where the engine believes they are


def ideal_world(world: World) -> World:
    """The same scenario with ideal navigation (``vehicle.nav_drift: none``)."""
    spec = world.spec
    vehicle = spec.vehicle.model_copy(update={"nav_drift": None})
    return World(spec.model_copy(update={"vehicle": vehicle}), world.label)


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
    drift = spec.vehicle.nav_drift
    # Its own generator (as sim_vehicle's fleet): drift on or off leaves every other draw.
    nav = NavDrift(n, drift.params() if drift else None, np.random.default_rng([seed, 7]))
    increment = math.radians(spec.sensor.increment_deg)
    aiding = _UwbAiding(world, n, seed) if nav.active else None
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
    hazard_due = sorted(((h.at_s, h.vertices()) for h in spec.hazards), key=lambda h: h[0])
    hazards = _HazardLog(n)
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
        while hazard_due and hazard_due[0][0] <= t:
            _, vertices = hazard_due.pop(0)
            hazards.declare(vertices, t, pos, engine)
        airborne = _AIRBORNE[engine.code] & ~confirmed
        known = pos[:, :2] + nav.error  # what the vehicles report: their own estimates
        known_vel = nav.to_estimate(vel[:, :2]) if nav.active else vel[:, :2]
        if aiding is not None:  # the ground station's fusion of odometry and UWB ranges
            aloft = np.flatnonzero(airborne & (pos[:, 2] > 0.05) & ~landing)
            known = aiding.step(t, known, known_vel, pos, aloft, engine, step % RANGE_EVERY == 0)
        if step % scan_every == 1 or scan_every == 1:
            scanning = np.nonzero(airborne & (pos[:, 2] > 0.05))[0]
            ranges = world.scan(pos[scanning, :2])  # from the true pose
            if nav.active:  # reported in each vehicle's drifted frame
                ranges = rotate_scan(ranges, nav.heading[scanning], increment)
            localized = None
            if proximity is not None:
                wedges = wedge_minima(ranges, spec.sensor.increment_deg, proximity_sectors)
                ranges = proximity.apply(wedges, spec.sensor.max_range_m)
                localized = np.full(len(scanning), proximity.localized)
            engine.observe_scans(scanning, known[scanning], ranges, localized)
        sigma = aiding.sigma() if aiding is not None else None
        commands = engine.step(t, known, known_vel, DT, sigma)
        landing[commands.land] = True
        if commands.take_off:  # re-launched for a repair: it flies again
            landing[commands.take_off] = False
            confirmed[commands.take_off] = False
            touchdown_at[commands.take_off] = np.nan
        steer = ~np.isnan(commands.velocity[:, 0]) & ~landing
        v_cmd[:, :2] = np.where(steer[:, None], commands.velocity, 0.0)
        if nav.active:  # a setpoint in the drifted frame, flown in truth
            v_cmd[:, :2] = nav.to_truth(v_cmd[:, :2])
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
        nav.step(old[:, :2], pos[:, :2], flying, DT)
        if flying.any():
            min_clear = min(min_clear, float(clear[flying].min()))
        now_outside = flying & ~inside
        boundary_exits += int(np.count_nonzero(now_outside & ~outside))
        outside = now_outside
        if hazards.zones:
            hazards.track(t, pos, flying)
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
                where = pos[uav, :2] + nav.error[uav]
                if aiding is not None:  # registered at its fused position
                    where = aiding.land(int(uav), where)
                engine.on_landed(int(uav), where, t)
        if pending_snaps and t >= pending_snaps[0] - 1e-9:
            pending_snaps.pop(0)
            snapshots.append(_snapshot(t, pos, engine))
        if step % round(1.0 / DT) == 0:
            trajectory.append(pos[:, :2].copy())
        if progress:
            progress(t, spec.time_limit_s)
        if engine.cover_time is not None and cover_time is None:
            cover_time = engine.cover_time
        pending = retire_pending or loss_times or hazard_due
        if (engine.settled or engine.out_of_vehicles) and not pending:
            break
    snapshots.append(_snapshot(t, pos, engine))
    wall = time.perf_counter() - wall_start
    registered = np.array([s.position for s in engine.stations]).reshape(-1, 2)
    # Scored where the stations truly are (a landed vehicle does not move).
    stations = np.array([pos[s.uav, :2] for s in engine.stations]).reshape(-1, 2)
    # The cover objective is the floor outside the hazards declared.
    cover = metrics.cover_summary(world, stations, hazards.zones.union if hazards.zones else None)
    station_error = np.linalg.norm(registered - stations, axis=1)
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
        "reserve_released": engine.reserve_released,
        "collisions": collisions,
        "boundary_exits": boundary_exits,
        "min_uav_separation_m": round(min_sep, 3) if math.isfinite(min_sep) else None,
        "min_obstacle_clearance_m": round(min_clear, 3) if math.isfinite(min_clear) else None,
        "uncovered_cells": cover["uncovered_cells"],
        "belief_cover_fraction": round(engine.belief_cover_fraction(), 4),
        "relay_edges": len(metrics.relay_edges(world, stations, mission.law.relay_distance_m)),
        "nav_drift": drift is not None,
        # Registered (believed) station positions against the truth, m.
        "registered_station_rmse_m": _rms(station_error),
        "registered_station_max_error_m": _max(station_error),
        "simulated_time_s": round(t, 2),
        "wall_time_s": round(wall, 3),
        "realtime_factor": round(t / wall, 1),
    }
    if faults.active:
        summary.update(_fault_summary(engine, struck, cover, t))
    if spec.hazards:
        summary.update(hazards.summary(world, stations, engine.cover_time))
        summary["hazard_not_covered_reason"] = None if reached else _shortfall(engine, cover, t)
    return SimulationResult(
        summary, stations, snapshots, np.array(trajectory), engine, registered_stations=registered
    )


class _UwbAiding:
    """The headless counterpart of the live ground station's UWB-aided vehicle positions."""

    def __init__(self, world: World, n: int, seed: int) -> None:
        from sim_vehicle.uwb_model import UwbErrorModel

        self.world = world
        self.model = UwbErrorModel(max_range_m=world.spec.uwb.max_range_m)
        self.rng = np.random.default_rng([seed, 11])  # its own: no other draw moves
        self.filters = [AidedPosition() for _ in range(n)]
        self.cov: dict[int, tuple[float, float, float]] = {}  # a station's, by vehicle
        self.ranges = 0
        self.range_offset_m: float | None = None  # calibrated once the start box stands

    def _calibrate(self, where: np.ndarray) -> float:
        """The live network's range offset (``calibrate_offset``): a ring of ranges between
        each pair of the first three (surveyed) stations at ``where`` (3, 2)."""
        i, j = np.triu_indices(len(where), 1)
        i, j = np.repeat(i, CALIBRATION_SAMPLES), np.repeat(j, CALIBRATION_SAMPLES)
        up = np.full((len(i), 1), MODULE_HEIGHT_M)
        m = self.model.measure(
            self.world, np.hstack([where[i], up]), np.hstack([where[j], up]), self.rng
        )
        dis = np.asarray(m.dis_m, dtype=float).reshape(-1)
        nlos = (np.asarray(m.rx_rssi_dbm) - np.asarray(m.fp_rssi_dbm)).reshape(-1) > NLOS_GAP_DB
        pairs = summarise_ranges(i, j, dis, nlos, AIDING_SIGMA_M)
        return calibrate_offset(pairs, where, np.ones(len(where), dtype=bool))[0]

    def step(
        self,
        t: float,
        odometry: np.ndarray,
        velocity: np.ndarray,
        truth: np.ndarray,
        aloft: np.ndarray,
        engine: DeploymentEngine,
        ranging: bool,
    ) -> np.ndarray:
        """Predict every vehicle aloft with its odometry, fuse its ranges when it reports;
        return the positions the engine uses (fused aloft, odometry-based on the ground)."""
        known = odometry.copy()
        for i in range(len(self.filters)):
            f = self.filters[i]
            f.predict(odometry[i], t, velocity[i])
            known[i] = f.position()
        stations = [(s.uav, s.position) for s in engine.stations]
        if not (ranging and aloft.size and stations):
            return known
        uavs = np.array([u for u, _ in stations])
        where = np.array([p for _, p in stations], dtype=float).reshape(-1, 2)
        if self.range_offset_m is None and len(stations) >= 3:
            self.range_offset_m = self._calibrate(where[:3])
        offset = self.range_offset_m or 0.0
        d = np.linalg.norm(known[aloft, None, :] - where[None], axis=2)
        k = min(RANGES_PER_REPORT, len(stations))
        near = np.argsort(d, axis=1)[:, :k]
        rows = np.repeat(aloft, k)
        cols = near.reshape(-1)
        a = np.column_stack([truth[rows, :2], truth[rows, 2] + MODULE_HEIGHT_M])
        b = np.column_stack([truth[uavs[cols], :2], np.full(len(cols), MODULE_HEIGHT_M)])
        m = self.model.measure(self.world, a, b, self.rng)
        dis = np.asarray(m.dis_m, dtype=float).reshape(-1) - offset
        nlos = (np.asarray(m.rx_rssi_dbm) - np.asarray(m.fp_rssi_dbm)).reshape(-1) > NLOS_GAP_DB
        zero = (0.0, 0.0, 0.0)
        for j in np.flatnonzero(np.isfinite(dis)).tolist():
            i, c = int(rows[j]), int(cols[j])
            self.filters[i].update_range(
                dis[j], where[c], self.cov.get(int(uavs[c]), zero), float(truth[i, 2]), nlos[j]
            )
            self.ranges += 1
        self._peers(known, truth, aloft)
        for i in aloft.tolist():
            known[i] = self.filters[i].position()
        return known

    def _peers(self, known: np.ndarray, truth: np.ndarray, aloft: np.ndarray) -> None:
        """Ranges between close flying vehicles, each fused by both ends against the other's
        fused position and covariance: what keeps neighbours' relative positions right."""
        if aloft.size < 2:
            return
        pairs = close_pair_list(known, aloft, PEER_RANGE_M)
        if not pairs.size:
            return
        a = np.column_stack([truth[pairs[:, 0], :2], truth[pairs[:, 0], 2] + MODULE_HEIGHT_M])
        b = np.column_stack([truth[pairs[:, 1], :2], truth[pairs[:, 1], 2] + MODULE_HEIGHT_M])
        m = self.model.measure(self.world, a, b, self.rng)
        dis = np.asarray(m.dis_m, dtype=float).reshape(-1) - (self.range_offset_m or 0.0)
        nlos = (np.asarray(m.rx_rssi_dbm) - np.asarray(m.fp_rssi_dbm)).reshape(-1) > NLOS_GAP_DB
        for j in np.flatnonzero(np.isfinite(dis)).tolist():
            i, k = int(pairs[j, 0]), int(pairs[j, 1])
            fi, fk = self.filters[i], self.filters[k]
            pi, pk = fi.position(), fk.position()  # both ends see the same exchange
            # The two estimates get correlated by such exchanges, which a per-vehicle filter
            # cannot track: the peer's covariance counts PEER_COV_FACTOR times (as covariance
            # intersection's weights would), so the filter does not grow overconfident.
            ci = tuple(c * PEER_COV_FACTOR for c in fi.P)
            ck = tuple(c * PEER_COV_FACTOR for c in fk.P)
            dz = float(truth[i, 2] - truth[k, 2])
            fi.update_range(dis[j], pk, ck, dz, nlos[j])
            fk.update_range(dis[j], pi, ci, dz, nlos[j])
            self.ranges += 2

    def sigma(self) -> np.ndarray:
        """(N,) each vehicle's fused σ (the larger semi-axis), m."""
        return np.array([f.sigma_m for f in self.filters])

    def land(self, uav: int, odometry: np.ndarray) -> np.ndarray:
        """A station registered: its fused position; its covariance kept as the anchor's."""
        f = self.filters[uav]
        pxx, pxy, pyy = f.P
        self.cov[uav] = (pxx, pxy, pyy)
        return f.position(odometry)


def close_pair_list(xy: np.ndarray, idx: np.ndarray, radius: float) -> np.ndarray:
    """Pairs (m, 2) of rows of ``idx`` whose points ``xy`` are within ``radius``, i < j."""
    pts = xy[idx]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    i, j = np.nonzero(np.triu(d < radius, 1))
    return np.column_stack([idx[i], idx[j]])


def _rms(values: np.ndarray) -> float | None:
    return round(float(np.sqrt(np.mean(values**2))), 3) if values.size else None


def _max(values: np.ndarray) -> float | None:
    return round(float(values.max()), 3) if values.size else None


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
    reason = None if restored else _shortfall(engine, cover, t)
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


class _HazardLog:
    """Hazards declared to the engine, and what the vehicles did about them, on the truth."""

    def __init__(self, n: int) -> None:
        self.zones = HazardZones()
        self.escaped = np.ones(n, dtype=bool)  # outside every hazard since it was declared
        self.inside = np.zeros(n, dtype=bool)  # at the last tick
        self.was_caught = np.zeros(n, dtype=bool)  # inside a hazard when it was declared
        self.incursions = 0
        self.caught = 0  # flying vehicles inside a hazard when it was declared
        self.evacuated_after_s: float | None = None  # the last of them out, after declaration
        self.stations_lost: list[int] = []
        # Closest a flying vehicle outside at declaration came to a hazard, m.
        self.min_clearance = math.inf

    def declare(self, vertices: list, t: float, pos: np.ndarray, engine: DeploymentEngine) -> None:
        polygon = self.zones.add(vertices, t)
        caught = shapely.intersects_xy(polygon, pos[:, 0], pos[:, 1])
        self.escaped &= ~caught  # leaving is no incursion
        self.was_caught |= caught
        self.inside |= caught
        self.caught += int(np.count_nonzero(caught & (pos[:, 2] > 0.0)))
        if caught.any():
            self.evacuated_after_s = None
        self.stations_lost += engine.declare_hazard(vertices, t)

    def track(self, t: float, pos: np.ndarray, flying: np.ndarray) -> None:
        inside = self.zones.contains(pos[:, :2])
        entered = flying & inside & ~self.inside & self.escaped
        self.incursions += int(np.count_nonzero(entered))
        evacuating = ~self.escaped & flying
        self.escaped |= ~inside
        if evacuating.any() and not (~self.escaped & flying).any():
            self.evacuated_after_s = round(t - self.zones.declared_at_s[-1], 2)
        self.inside = inside
        out = flying & ~inside & ~self.was_caught  # evacuees leave right by the boundary
        if out.any():
            gap = shapely.distance(self.zones.union, shapely.points(pos[out, :2]))
            self.min_clearance = min(self.min_clearance, float(gap.min()))

    def summary(
        self, world: World, stations: np.ndarray, cover_time: float | None
    ) -> dict[str, object]:
        union = self.zones.union if self.zones else shapely.Polygon()
        grid = world.grid()
        free = world.free_mask(grid)
        centres = grid.centers[free]
        hit = shapely.intersects_xy(union, centres[:, 0], centres[:, 1]) if self.zones else []
        whole = metrics.cover_summary(world, stations)
        last = max(self.zones.declared_at_s, default=None)
        # From the last declaration to the cover complete again (0: it never broke).
        after = None
        if cover_time is not None and last is not None:
            after = round(max(0.0, cover_time - last), 2)
        return {
            "hazards": len(self.zones.polygons),
            "hazard_declared_at_s": min(self.zones.declared_at_s, default=None),
            "hazard_floor_fraction": round(float(np.mean(hit)), 4) if self.zones else 0.0,
            "hazard_incursions": self.incursions,
            "hazard_vehicles_caught": self.caught,
            "hazard_evacuated_after_s": self.evacuated_after_s,
            "hazard_stations_lost": len(self.stations_lost),
            "hazard_cover_after_s": after,
            "hazard_min_clearance_m": (
                round(self.min_clearance, 3) if math.isfinite(self.min_clearance) else None
            ),
            # The whole floor's, hazard cells included (los3_fraction leaves them out).
            "los3_fraction_whole_floor": whole["los3_fraction"],
        }


def _shortfall(engine: DeploymentEngine, cover: dict[str, object], t: float) -> str:
    """Why the cover is not complete and localisable in truth at the end of a run."""
    short = engine.cover_shortfall()
    reason = repair.shortfall_reason(
        short["stations_needed"], short["vehicles_left"], short["cells_unreachable"]
    )
    if reason is None and cover["los3_fraction"] < 1.0:
        reason = f"covered on the belief map, {cover['uncovered_cells']} cells short in truth"
    elif reason is None:
        reason = (
            f"not localisable in truth: a station sees {cover['min_earlier_views']} earlier ones"
        )
    if not engine.settled:
        reason += f"; time limit {t:.0f} s reached"
    return reason


def _snapshot(t: float, pos: np.ndarray, engine: DeploymentEngine) -> Snapshot:
    stations = np.array([s.position for s in engine.stations]).reshape(-1, 2)
    return Snapshot(t, pos[:, :2].copy(), [p.value for p in engine.phase], stations)
