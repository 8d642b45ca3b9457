"""The deployment engine: the law, the belief map and the station planner, tick by tick.

The same engine flies ``gcs simulate`` (point-mass physics in process) and ``gcs run`` (real or
simulated vehicles over MAVLink). It is fed observations (positions, velocities and obstacle
scans in the scenario frame, landings confirmed by the vehicles) and answers with commands
(horizontal velocity setpoints, and which UAVs to land). It keeps no clock: time comes in with
every call.

Each UAV goes through these phases (docs/deployment.md)::

    EXPLORE ──► TRANSIT ──► WAIT ──► LANDING ──► STATION
       │  (site assigned)   (at site)  (3 earlier stations committed)
       └──────────────► RETURN ──► HOME_LANDING ──► PARKED   (spare, once the plan is complete)

A station retired (:meth:`DeploymentEngine.retire_stations`) is RETIRED; stations that lost
their localisability with it wait unlocated, the spares take off and EXPLORE again, and the
planner repairs the cover with localisable sites only; unlocated stations the repair cannot
locate again take off too, for another repair (:mod:`gcs.repair`).
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from . import kernels, law
from .belief import BeliefMap, PathGraph
from .hazard import HazardZones, hazard_outline
from .landing import REQUIRED_VIEWS, Site, SiteStatus, StationPlanner
from .phases import AIRBORNE, CODE, FLYING, GOAL_SEEKING, Phase, in_phases
from .repair import LOCATED, StationRepair
from .scenario import Mission
from .site_plan import Plan, SitePlanning, floats
from .visibility import DiscStencil

LOOKAHEAD_M = 2.0  # how far along its path a UAV aims
FINAL_APPROACH_M = 1.0  # inside this, fly straight at the target: the grid is too coarse
MAP_AGAIN_AFTER_M = 0.75  # a UAV's scan is mapped again once it has moved this far
ALLOCATION_ROUNDS = 4  # rounds of sharing exploration targets out among UAVs in traction
WALL_COST, WALL_COST_RANGE_M = 3.0, 1.5  # moves next to a wall cost up to 4× their length
IDLE_REACH_M = 15.0  # UAVs without a target of their own go no farther for work than this
KEEP_RIGHT_REACH_M, KEEP_RIGHT_SPEED = 4.0, 0.6  # oncoming UAVs this close: sidestep, m/s
STUCK_AFTER_S = 5.0  # a UAV this long without getting closer to its goal gets a new path
# A spare sent home that has not got closer for this long once the cover is met (new paths
# tried meanwhile: hovering at a pillar's corner, its path and the wall's push in balance)
# lands where it is: it is only a spare, and the run ends once every vehicle is down.
SPARE_STALL_S = 3 * STUCK_AFTER_S
# A lost vehicle is still in the air for a while (hovering, or a failsafe landing from takeoff
# altitude): the others brake for it, at the position it is reported at, this long.
LOST_OBSTACLE_S = 10.0


_AIRBORNE, _FLYING = in_phases(*AIRBORNE), in_phases(*FLYING)
_GOAL_SEEKING = in_phases(*GOAL_SEEKING)
_HEADING_FOR_GOAL = in_phases(Phase.TRANSIT, Phase.RETURN)
_DONE = in_phases(Phase.STATION, Phase.PARKED, Phase.LOST, Phase.RETIRED)


class FieldStack:
    """Distance fields in one (layers, H, W) array, so one gather serves every UAV.

    Layer 0 is the exploration field (to the nearest exploration target); each UAV heading for
    a site or a home slot holds a layer of its own while it does.
    """

    def __init__(self, shape: tuple[int, int], uavs: int) -> None:
        self.stack = np.full((1, *shape), np.inf, dtype=np.float32)
        self.layer = np.zeros(uavs, dtype=np.intp)  # 0: none of its own
        self._free: list[int] = []

    @property
    def explore(self) -> np.ndarray:
        return self.stack[0]

    @explore.setter
    def explore(self, field_: np.ndarray) -> None:
        self.stack[0] = field_

    def has(self, uav: int) -> bool:
        return bool(self.layer[uav])

    def set(self, uav: int, field_: np.ndarray) -> None:
        if not self.layer[uav]:
            if not self._free:
                grown = len(self.stack)
                self.stack = np.concatenate([self.stack, np.full_like(self.stack, np.inf)])
                self._free = list(range(grown, len(self.stack)))
            self.layer[uav] = self._free.pop()
        self.stack[self.layer[uav]] = field_

    def drop(self, uav: int) -> None:
        if self.layer[uav]:
            self._free.append(int(self.layer[uav]))
            self.layer[uav] = 0


class ExplorationPaths:
    """Each explorer's path to its own target, padded into one array for vectorised following."""

    WINDOW = 12  # path points searched ahead of the last progress mark

    def __init__(self, uavs: int) -> None:
        self.points = np.zeros((uavs, 1, 2))
        self.arc = np.zeros((uavs, 1))  # cumulative length along the path, m
        self.length = np.zeros(uavs, dtype=np.intp)
        self.progress = np.zeros(uavs, dtype=np.intp)

    def clear(self, uavs: np.ndarray) -> None:
        self.length[uavs] = 0

    def set(self, uav: int, points: np.ndarray) -> None:
        if len(points) > self.points.shape[1]:
            grow = len(points) - self.points.shape[1]
            self.points = np.pad(self.points, ((0, 0), (0, grow), (0, 0)), mode="edge")
            self.arc = np.pad(self.arc, ((0, 0), (0, grow)), mode="edge")
        self.points[uav, : len(points)] = points
        self.points[uav, len(points) :] = points[-1]
        steps = np.hypot(*np.diff(points, axis=0).T)
        self.arc[uav, : len(points)] = np.concatenate([[0.0], np.cumsum(steps)])
        self.arc[uav, len(points) :] = self.arc[uav, len(points) - 1]
        self.length[uav] = len(points)
        self.progress[uav] = 0

    def waypoints(
        self, uavs: np.ndarray, positions: np.ndarray, steps: int, belief: BeliefMap
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance each UAV's progress to its nearest path point, and aim ahead.

        Returns the farthest of the next ``steps`` path points in sight (U, 2), else the next
        one (aiming past a corner would press the UAV into the wall: the braking filter stops
        it there, and the corner never gets turned), and the path length still to go (U,).
        """
        return kernels.path_waypoints(
            self.points, self.arc, self.length, self.progress,
            np.ascontiguousarray(uavs, dtype=np.int64),
            np.ascontiguousarray(positions, dtype=float), steps, self.WINDOW,
            belief.sight_clearance(), belief.origin[0], belief.origin[1],
            belief.resolution / belief.fine,
        )  # fmt: skip


@dataclass
class Commands:
    """What the engine asks of the fleet after one tick."""

    velocity: np.ndarray  # (N, 2) m/s in the scenario frame; NaN where the engine does not steer
    land: list[int] = field(default_factory=list)  # UAV indices to land now
    take_off: list[int] = field(default_factory=list)  # landed UAVs to fly again (a repair)


@dataclass
class Event:
    t: float
    kind: str
    uav: int | None
    detail: dict


class DeploymentEngine(SitePlanning, StationRepair):
    """Runs the deployment for UAVs 0..N−1 that start at ``positions`` (N, 2)."""

    def __init__(self, mission: Mission, positions: np.ndarray) -> None:
        self.mission = mission
        p = mission.law
        self.params = p
        self.n = len(positions)
        self.v_max = mission.vehicle.v_max_m_s
        self.a_max = mission.vehicle.a_max_m_s2
        self.radius_uwb = mission.uwb_los_range_m - p.stations.los_margin_m
        res = mission.grid.resolution
        pad = math.ceil(max(self.radius_uwb, mission.sensor.max_range_m) / res) + 2
        self.sensing_stencil = DiscStencil(p.coverage.sensing_radius_m, res)
        self._sense_offsets = self.sensing_stencil.offsets.astype(np.int64)
        self._sense_parents = self.sensing_stencil.parent.astype(np.int64)
        self.k_c = law.coverage_gain(p.coverage, self.v_max)
        self.clearance = mission.vehicle.body_radius_m + p.safety_distance_m
        # A site must leave room for a UAV to pass a hovering one: a station waiting in a
        # corridor would block it. Half the passing width: the UAV separation plus one wall
        # clearance, and the landing tolerance.
        self._site_clearance = (
            p.braking.uav_separation_m
            + p.braking.obstacle_clearance_m
            + p.stations.landing_tolerance_m
        )
        # Close to a wall a site must still be reachable within the tolerance of the wall cap.
        self._tight_clearance = p.braking.obstacle_clearance_m + p.stations.landing_tolerance_m
        self.belief = BeliefMap(
            mission.grid,
            mission.area,
            pad,
            mission.sensor.max_range_m,
            mission.sensor.sectors,
            # Farther from walls than any of these, wall distance makes no difference.
            wall_distance_cap_m=max(
                self.clearance, self._site_clearance, self._tight_clearance, WALL_COST_RANGE_M
            ),
        )
        self.planner = StationPlanner(
            self.belief,
            self.radius_uwb,
            p.stations.min_spacing_m,
            p.stations.candidate_spacing_m,
            2 * p.stations.landing_tolerance_m,
        )
        self._landable = np.zeros(self.belief.shape, dtype=bool)
        self._cramped = np.zeros(self.belief.shape, dtype=bool)
        self.phase = np.array([Phase.EXPLORE] * self.n, dtype=object)
        self.code = np.zeros(self.n, dtype=np.int8)  # CODE[phase], for vectorised masks
        self.traction = np.zeros(self.n, dtype=bool)
        self.site_of: list[Site | None] = [None] * self.n
        self.goal = np.full((self.n, 2), np.nan)  # site or home slot, m
        self.fields = FieldStack(self.belief.shape, self.n)
        self.paths = ExplorationPaths(self.n)
        self.obstacle_points = np.zeros((self.n, 8, 2))
        self._mapped_at = np.full((self.n, 2), np.nan)
        self.obstacle_valid = np.zeros((self.n, 8), dtype=bool)
        self.landing_order: list[int] = []
        self.events: list[Event] = []
        self.exploration_done = False
        self.exploration_starved = False  # no UAV left flying before the floor was explored
        self.plan_complete = False
        self.cover_time: float | None = None
        self.fleet_short = False  # the plan ran out of vehicles before the cover
        self.reserve_released = False  # the plan needed the held-back spares (reserve_spares)
        self._held = 0  # spares the plan under way holds back
        self._traversable = np.zeros(self.belief.shape, dtype=bool)
        self._graph: PathGraph | None = None
        self._last_refresh = -math.inf
        self._refresh_version = -1
        self._first_three = self._choose_first_three(np.asarray(positions, float))
        self._started = False
        self._needs_plan = True  # planning runs once the floor is explored, and on changes
        self._planning: Generator[None, None, Plan] | None = None  # the plan under way
        self._plan_step_count = self._plan_ticks = 0  # of the plan under way
        self._reachable_cache = np.zeros(self.belief.shape, dtype=bool)
        self._progress: dict[int, tuple[float, float]] = {}  # UAV → (best distance, since)
        self._returning_since: dict[int, float] = {}  # spare → when it was sent home
        self._return_progress: dict[int, tuple[float, float]] = {}  # spare → (best d, since)
        self._regained_spare = False  # a UAV came back to EXPLORE (see on_regained)
        self._spares_home_requested = False  # see request_spares_home
        self._take_off_pending: list[int] = []  # landed UAVs to re-launch at the next tick
        self._repairing = False  # plans after a retirement: localisable sites only
        self.stations_retired: list[int] = []  # UAVs whose stations were retired, any reason
        self.repair_sites: set[int] = set()  # sites of plans a fault called for
        self._fault_replan = self._plan_is_repair = False
        self._plans_finished = 0
        # After any fault every plan is localisable-only: a fleet short of vehicles would
        # otherwise step the support down and land stations that cannot be located.
        self._faulted = False
        self._base_short = False  # fewer than three surveyed stations: see _replace_base
        self._new_support = False  # a station registered since the last plan started
        self._lost_since: dict[int, float] = {}  # UAV → when it was lost
        # Hazard zones (declare_hazard): cells in one need no cover (the planner's excluded),
        # cells within the path clearance of one are no path and no site.
        self.hazards = HazardZones()
        self._hazard_blocked = np.zeros(self.belief.shape, dtype=bool)
        self._refield_pending = False  # goal fields to trace again on the new graph
        self._open_floor = np.zeros(self.belief.shape, dtype=bool)  # traversable, hazards aside
        self._exit_field: tuple[PathGraph | None, np.ndarray] | None = None  # out of hazards

    # ----- setup -----------------------------------------------------------------------------
    def _choose_first_three(self, positions: np.ndarray) -> list[int]:
        """The UAVs nearest the corners of a triangle centred in the start box."""
        (x0, y0), (x1, y1) = self.mission.start_box
        side = min(self.params.stations.first_triangle_side_m, 0.8 * min(x1 - x0, y1 - y0))
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        radius = side / math.sqrt(3)
        chosen: list[int] = []
        for angle in (0.0, 2 * math.pi / 3, 4 * math.pi / 3):
            corner = centre + radius * np.array([math.sin(angle), math.cos(angle)])
            d = np.hypot(*(positions - corner).T)
            d[chosen] = np.inf
            chosen.append(int(np.argmin(d)))
        return chosen

    def _enter(self, uav: int, phase: Phase) -> None:
        self.phase[uav] = phase
        self.code[uav] = CODE[phase]

    def log(self, t: float, kind: str, uav: int | None = None, **detail: object) -> None:
        self.events.append(Event(t, kind, uav, dict(detail)))

    # ----- observations ----------------------------------------------------------------------
    def observe_scans(
        self,
        uavs: np.ndarray,
        positions: np.ndarray,
        ranges: np.ndarray,
        localized: np.ndarray | None = None,
    ) -> None:
        """Fresh scans (M, sectors) in m from ``uavs`` at ``positions``.

        ``localized`` (M,) says whose hits count (``gcs.scans``: False for coarse proximity
        sectors, which free their wedge but do not place its obstacle); None: all of them.
        """
        if len(uavs) == 0:
            return
        uavs = np.asarray(uavs, dtype=np.intp)
        positions = np.asarray(positions, float)
        ranges = np.asarray(ranges, float)
        # Map only scans taken a fresh place: a hovering UAV keeps seeing the same floor.
        moved = ~(np.hypot(*(positions - self._mapped_at[uavs]).T) < MAP_AGAIN_AFTER_M)
        if moved.any():
            self.belief.integrate_scans(
                positions[moved], ranges[moved], None if localized is None else localized[moved]
            )
            self._mapped_at[uavs[moved]] = positions[moved]
        if (~moved).any():
            self.belief.note_scan_positions(positions[~moved])
        pts, valid = law.nearest_obstacle_points(positions, ranges, self.mission.sensor.max_range_m)
        self.obstacle_points[uavs] = pts
        self.obstacle_valid[uavs] = valid

    def on_landed(self, uav: int, position: np.ndarray, t: float) -> None:
        """A landing confirmed by the vehicle (touched down and disarmed) at ``position``."""
        phase = self.phase[uav]
        if phase is Phase.LANDING:
            site = self.site_of[uav]
            # One that lost its earlier stations on the way down is not located by landing.
            landed = SiteStatus.UNLOCATED if site.status is SiteStatus.UNLOCATED else None
            self.planner.place(site, position, landed or SiteStatus.REGISTERED)
            self._enter(uav, Phase.STATION)
            self.log(t, "station_registered", uav, site=site.index, position=floats(position))
            self._new_support = True
        elif phase is Phase.HOME_LANDING:
            self._enter(uav, Phase.PARKED)
            self.log(t, "spare_parked", uav, position=floats(position))

    @property
    def first_three(self) -> list[int]:
        """The UAVs that become the first stations where they start (the surveyed start box)."""
        return list(self._first_three)

    def on_regained(self, uav: int, t: float) -> None:
        """A lost vehicle answers again: it explores again (the caller lands it if it must).

        Once the plan is complete no one explores: at the next tick it is a spare sent home,
        as the plan's completion sent the others (else it would hover to the time limit).
        """
        if self.phase[uav] is Phase.LOST:
            self._enter(uav, Phase.EXPLORE)
            self.log(t, "uav_regained", uav)
            self._regained_spare = True

    def request_spares_home(self) -> None:
        """At the next tick, send every explorer (a UAV with no site) to its home slot."""
        self._spares_home_requested = True

    def on_lost(self, uav: int, t: float) -> None:
        """The vehicle stopped answering: the law goes on without it, its site is re-planned."""
        site = self.site_of[uav]
        if site is not None and site.status is SiteStatus.PLANNED:
            self._release_site(uav)
            self._fault_replan = True
        self._enter(uav, Phase.LOST)
        self._lost_since[uav] = t
        self._faulted = True
        self.log(t, "uav_lost", uav)
        if site is not None and site.status is SiteStatus.COMMITTED:
            # Told to land but never confirmed: no station, and later ones may rely on it.
            self._retire([uav], t, "lost before landing confirmed")

    def declare_hazard(self, polygon: np.ndarray | list, t: float) -> list[int]:
        """A hazard zone, the polygon (K, 2) in m, declared at ``t``: no-go from now on.

        Its cells need no cover and hold no site; cells within the path clearance of it are
        no path (a plan under way is dropped and made again, every goal field traced again);
        its boundary is an obstacle point of every vehicle outside it, and vehicles inside
        leave by the shortest way (:meth:`step`). Sites planned in it are given up, spares
        bound for a home slot in it are sent home again, and stations in it are lost: retired
        (reason "hazard"), so the repair covers the rest. Returns the UAVs of those stations.
        """
        polygon = self.hazards.add(polygon, t)
        # A fault: the plans from now on land only stations they can locate (as a repair's),
        # since the sites given up may have been the support of stations planned after them.
        self._faulted = True
        centres = self.belief.centres()
        self.planner.excluded = self.hazards.mask(centres)
        self._hazard_blocked = self.hazards.mask(centres, self.clearance)
        # No explorer is drawn into it to sense it (eq. 10 pulls towards γ < C0).
        c0 = self.params.coverage.C0
        self.belief.coverage[self.planner.excluded] = np.maximum(
            self.belief.coverage[self.planner.excluded], c0
        )
        if self._planning is not None:  # its candidates and fields predate the hazard
            self._planning.close()
            self._planning = None
            for site in [s for s in self.planner.sites if s.status is SiteStatus.PLANNED]:
                if site.uav is None:
                    self.planner.remove_site(site)
            self._needs_plan = True
        for uav in range(self.n):
            site = self.site_of[uav]
            if site is not None and site.status is SiteStatus.PLANNED:
                if self.hazards.within(site.position, self.clearance)[0]:
                    self.log(t, "site_in_hazard", uav, site=site.index)
                    self._release_site(uav)
                    self._enter(uav, Phase.EXPLORE)
                    self._regained_spare = True  # sent home if no plan needs it
            elif (
                self.phase[uav] is Phase.RETURN
                and self.hazards.within(self.goal[uav], self.clearance)[0]
            ):
                self.goal[uav] = np.nan
                self.fields.drop(uav)
                self._enter(uav, Phase.EXPLORE)
                self._regained_spare = True  # a slot out of the hazard at the next tick
        lost = [
            uav
            for uav, site in enumerate(self.site_of)
            if site is not None
            and site.status in (*LOCATED, SiteStatus.UNLOCATED)
            and self.hazards.contains(site.position)[0]
        ]
        self.log(
            t, "hazard_declared", polygon=[floats(p) for p in hazard_outline(polygon)],
            area_m2=round(float(polygon.area), 2), stations_lost=len(lost),
        )  # fmt: skip
        if lost:
            self.retire_stations(lost, t, "hazard")
        # The next tick refreshes: a graph without the hazard, and goal fields on it.
        self._refresh_version = -1
        self._last_refresh = -math.inf
        self._refield_pending = True
        self._exit_field = None  # the way out of the zones as they are now
        return lost

    def _exit_velocity(self, positions: np.ndarray) -> np.ndarray:
        """At v_max along the shortest path out of the hazards: down the distance field to the
        floor outside them, on the map as it would be without them (a wall may stand between
        a vehicle and the nearest boundary point). Where that field does not reach (a vehicle
        off the traversable floor), straight at the nearest point out."""
        if self._exit_field is None or self._exit_field[0] is not self._graph:
            open_graph = PathGraph(self._open_floor, self.belief.resolution)
            outside = self._open_floor & ~self._hazard_blocked
            self._exit_field = (self._graph, open_graph.distance(outside)[None].astype(np.float32))
        steps = max(1, round(LOOKAHEAD_M / self.belief.resolution))
        aim, path = self.belief.descent_waypoints(
            self._exit_field[1], np.zeros(len(positions), np.intp), positions, steps
        )
        straight = self.hazards.exits(positions, self.params.braking.obstacle_clearance_m)
        stuck = ~np.isfinite(path) | (np.hypot(*(aim - positions).T) < 1e-6)
        aim[stuck] = straight[stuck]
        way = aim - positions
        norm = np.maximum(np.hypot(way[:, 0], way[:, 1]), 1e-9)
        return way * (self.v_max / norm)[:, None]

    def _refield(self) -> None:
        """Every goal field traced again on the current graph (a hazard changed it)."""
        uavs = [uav for uav in range(self.n) if self.fields.has(uav)]
        if uavs:
            for uav, to_goal in zip(uavs, self._fields_to(self.goal[uavs]), strict=True):
                self.fields.set(uav, to_goal)

    # ----- the tick --------------------------------------------------------------------------
    def step(
        self,
        t: float,
        positions: np.ndarray,
        velocities: np.ndarray,
        dt: float,
        position_sigma_m: np.ndarray | None = None,
    ) -> Commands:
        """One tick of the law at time ``t`` for horizontal ``positions`` and ``velocities``;
        ``position_sigma_m`` (N,) each position's σ where it is an estimate (None: exact), by
        which the braking filter keeps pairs further apart."""
        positions = np.asarray(positions, float)
        velocities = np.asarray(velocities, float)
        commands = Commands(np.full((self.n, 2), np.nan))
        if self._take_off_pending:
            commands.take_off, self._take_off_pending = self._take_off_pending, []
        if not self._started:
            self._start(t, positions, commands)
        if self._base_short:
            self._replace_base(t, positions, commands)
        if t - self._last_refresh >= self.params.map_refresh_s:
            self._refresh(t, positions)
        elif self._planning is not None:  # not on top of a refresh: keep every tick short
            self._advance_plan(t, positions)
        if self._regained_spare and self.plan_complete and self._planning is None:
            self._regained_spare = False
            self._send_spares_home(t, positions)
        if self._spares_home_requested:  # the operator's call: exploration stops here
            self._spares_home_requested = False
            self._send_spares_home(t, positions)
        airborne = np.nonzero(_AIRBORNE[self.code])[0]
        if airborne.size == 0:
            return commands
        goal = np.zeros((len(airborne), 2))
        exploring = self.code[airborne] == CODE[Phase.EXPLORE]
        if exploring.any() or not self.exploration_done:
            # γ (eq. 6) stops mattering once the floor is explored.
            coverage = self._sense(airborne, exploring, positions, dt, not self.exploration_done)
            if exploring.any():
                goal[exploring] = self._explore_goal(
                    airborne[exploring], positions, coverage[exploring]
                )
        seeking = _GOAL_SEEKING[self.code[airborne]]
        if seeking.any():
            goal[seeking] = self._goal_velocity(airborne[seeking], positions)
        flying = _FLYING[self.code[airborne]]
        if self.hazards:
            # Caught inside at its declaration: out by the shortest way, whatever the phase.
            evacuating = flying & self.hazards.contains(positions[airborne])
            if evacuating.any():
                goal[evacuating] = self._exit_velocity(positions[airborne[evacuating]])
        # On the final approach to a site by a wall, wall repulsion would hold a UAV off it;
        # the braking filter alone keeps it clear of the wall there.
        arriving = seeking & (
            np.hypot(*(positions[airborne] - self.goal[airborne]).T) < FINAL_APPROACH_M
        )
        p = self.params
        # Vehicles lost lately may still be in the air: neighbours that do not give way.
        ghosts = self._recently_lost(t)
        near = np.concatenate([airborne, ghosts])
        unsteered = np.zeros(len(ghosts), dtype=bool)
        own = np.concatenate([np.ones(len(airborne), bool), unsteered])
        points, valid = self.obstacle_points[near], self.obstacle_valid[near] & own[:, None]
        if self.hazards:
            # The nearest hazard boundary point is one more obstacle point: the braking filter
            # keeps a vehicle outside from closing on it (not one inside: it is leaving).
            foot, inside = self.hazards.nearest(positions[near])
            points = np.concatenate([points, foot[:, None]], axis=1)
            valid = np.concatenate([valid, (own & ~inside)[:, None]], axis=1)
        # Half the acceleration for the goal, half kept for the braking filter's corrections;
        # the braking filter comes last, so nothing added after it can bring two UAVs closer
        # than they can brake.
        v = law.interaction_step(
            positions[near],
            velocities[near],
            np.concatenate([goal, np.zeros((len(ghosts), 2))]),
            np.concatenate([flying, unsteered]),
            points,
            valid,
            np.concatenate([~arriving, unsteered]),
            p.repulsion,
            p.alignment,
            p.shill,
            p.braking,
            self.v_max,
            0.5 * self.a_max,
            dt,
            KEEP_RIGHT_REACH_M,
            KEEP_RIGHT_SPEED,
            None if position_sigma_m is None else np.asarray(position_sigma_m, float)[near],
        )[: len(airborne)]
        commands.velocity[airborne[flying]] = v[flying]
        commands.velocity[airborne[~flying]] = 0.0
        self._transitions(t, positions, velocities, commands)
        return commands

    def _recently_lost(self, t: float) -> np.ndarray:
        """UAVs lost less than LOST_OBSTACLE_S ago (and not regained)."""
        recent = [
            u
            for u, since in self._lost_since.items()
            if t - since < LOST_OBSTACLE_S and self.phase[u] is Phase.LOST
        ]
        return np.array(recent, dtype=np.intp)

    def _start(self, t: float, positions: np.ndarray, commands: Commands) -> None:
        """The first three UAVs become stations where they are: the surveyed start box."""
        self._started = True
        for uav in self._first_three:
            site = self.planner.add_site(positions[uav], SiteStatus.COMMITTED, t)
            site.uav = uav
            self.site_of[uav] = site
            self._land(t, uav, commands, first_three=True)

    def _sense(
        self,
        airborne: np.ndarray,
        exploring: np.ndarray,
        positions: np.ndarray,
        dt: float,
        accumulate: bool,
    ) -> np.ndarray:
        """Coverage velocity of eq. 10 for the explorers (rows of ``airborne``, zero for the
        others), and γ accumulated by every airborne UAV's sensor (eq. 6) when asked.

        Each explorer's integral runs over its Voronoi share of the footprint (Cortés et al.
        2004), so neighbours do not chase the same under-covered cells. The loops are
        ``gcs.kernels.sense_and_pull``; ``gcs.law.coverage_velocity`` and
        ``accumulate_coverage`` are the same equations in array form.
        """
        b = self.belief
        c = self.params.coverage
        cells = b.cells_of(positions[airborne])
        return kernels.sense_and_pull(
            b.coverage,
            b.opaque,
            b.known_free,
            cells.astype(np.int64),
            np.ascontiguousarray(positions[airborne]),
            exploring,
            self._sense_offsets,
            self._sense_parents,
            b.origin[0],
            b.origin[1],
            b.resolution,
            c.sensing_radius_m,
            c.sensing_peak_per_s,
            c.C0,
            self.k_c,
            dt,
            accumulate,
        )

    def _explore_goal(
        self, uavs: np.ndarray, positions: np.ndarray, coverage: np.ndarray
    ) -> np.ndarray:
        """Coverage velocity (eq. 10), or traction (eq. 13) once it vanishes (eq. 14)."""
        u = coverage.copy()
        speed = np.hypot(u[:, 0], u[:, 1])
        self.traction[uavs] = law.select_traction(
            self.traction[uavs], speed, self.v_max, self.params.coverage
        )
        pulled = self.traction[uavs]
        if pulled.any():
            u[pulled] = self._traction(uavs[pulled], positions)
        return u

    def _traction(self, uavs: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Along each UAV's own exploration path, else down the field to the nearest target."""
        out = np.zeros((len(uavs), 2))
        k_s = self.params.coverage.traction_gain_per_s
        has_path = self.paths.length[uavs] > 0
        if has_path.any():
            own = uavs[has_path]
            steps = max(1, round(LOOKAHEAD_M / self.belief.resolution))
            aim, remaining = self.paths.waypoints(own, positions[own], steps, self.belief)
            out[has_path] = law.traction_velocity(positions[own], aim, remaining, k_s)
        if (~has_path).any():
            # UAVs with no target of their own help with work nearby; the far frontier is
            # left to those allocated to it, so the idle fleet does not pile up there.
            loose = uavs[~has_path]
            cells = self.belief.cells_of(positions[loose])
            near = self.fields.explore[cells[:, 0], cells[:, 1]] <= IDLE_REACH_M
            rows = np.nonzero(~has_path)[0][near]
            out[rows] = self._follow(np.zeros(near.sum(), np.intp), positions[loose[near]])
        return out

    def _goal_velocity(self, uavs: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Traction towards each UAV's site or home slot, straight in for the last metre."""
        offset = self.goal[uavs] - positions[uavs]
        out = self.params.coverage.traction_gain_per_s * offset
        far = (np.hypot(offset[:, 0], offset[:, 1]) >= FINAL_APPROACH_M) & (
            self.fields.layer[uavs] > 0
        )
        if far.any():
            out[far] = self._follow(self.fields.layer[uavs[far]], positions[uavs[far]])
        return out

    def _follow(self, layers: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """eq. 13 on distance fields: aim a few cells down each one's steepest descent."""
        steps = max(1, round(LOOKAHEAD_M / self.belief.resolution))
        waypoints, path = self.belief.descent_waypoints(self.fields.stack, layers, positions, steps)
        return law.traction_velocity(
            positions, waypoints, path, self.params.coverage.traction_gain_per_s
        )

    # ----- phase changes ---------------------------------------------------------------------
    def _land(self, t: float, uav: int, commands: Commands, **detail: object) -> None:
        self._enter(uav, Phase.LANDING if self.site_of[uav] is not None else Phase.HOME_LANDING)
        if self.phase[uav] is Phase.LANDING:
            self.landing_order.append(uav)
        self.fields.drop(uav)
        commands.land.append(uav)
        commands.velocity[uav] = 0.0
        kind = "land_station" if self.phase[uav] is Phase.LANDING else "land_spare"
        self.log(t, kind, uav, **detail)

    def _release_site(self, uav: int) -> None:
        site = self.site_of[uav]
        self.planner.remove_site(site)
        self._needs_plan = True
        self.site_of[uav] = None
        self.goal[uav] = np.nan
        self.fields.drop(uav)
        self.plan_complete = False

    def _transitions(
        self, t: float, positions: np.ndarray, velocities: np.ndarray, commands: Commands
    ) -> None:
        st = self.params.stations
        idx = np.nonzero(_GOAL_SEEKING[self.code])[0]
        if idx.size == 0:
            return
        near = np.hypot(*(positions[idx] - self.goal[idx]).T) <= st.landing_tolerance_m
        slow = np.hypot(*velocities[idx].T) <= st.landing_speed_m_s
        stale = (
            t
            - np.array(
                [-np.inf if s is None else s.planned_at for s in (self.site_of[u] for u in idx)]
            )
            > st.site_timeout_s
        )
        # A site's supporters were all planned before it: once no earlier site is still only
        # planned, the supporters it will ever have are down.
        first_planned = min(
            (s.index for s in self.planner.sites if s.status is SiteStatus.PLANNED), default=0
        )
        acting = near | stale  # the others fly on as they are
        idx, near, slow, stale = idx[acting], near[acting], slow[acting], stale[acting]
        goal_cells = self.belief.cells_of(self.goal[idx])  # a waiting UAV's goal is its site
        committed = None  # support counts, fetched again whenever a site changes
        for uav, at_goal, still, old, cell in zip(idx, near, slow, stale, goal_cells, strict=True):
            phase = self.phase[uav]
            if phase is Phase.RETURN:
                # Spares hover at home until the cover is met: a site given up needs a UAV. In
                # a repair they land: hovering in the start box they wall off the sites a lost
                # surveyed station leaves there, and every repair plan flies them again.
                if self.cover_time is None and not self._repairing:
                    continue
                met = -math.inf if self.cover_time is None else self.cover_time
                since = max(met, self._returning_since.get(uav, t))
                if at_goal and still:
                    self._land(t, uav, commands)
                elif (
                    self._return_stalled(uav, t, positions[uav], since)
                    or t - since > st.site_timeout_s
                ):
                    # Its slot is out of reach (blocked, or it is stuck): it lands where it is.
                    self._land(t, uav, commands, in_place=True)
                continue
            site = self.site_of[uav]
            if phase is Phase.TRANSIT and at_goal:
                self._enter(uav, Phase.WAIT)
            if self.phase[uav] is Phase.WAIT and at_goal and still:
                if committed is None:
                    committed = self.planner.count((SiteStatus.COMMITTED, SiteStatus.REGISTERED))
                if committed[cell[0], cell[1]] >= site.support_needed:
                    self.planner.place(site, positions[uav], SiteStatus.COMMITTED)
                    self._land(t, uav, commands, site=site.index)
                    committed = None
                elif site.index <= first_planned:
                    # Every station planned before it is down, yet it sees too few of them:
                    # give the site up; the planner covers its cells from what has landed.
                    self.log(t, "site_unsupported", uav, site=site.index)
                    self._release_site(uav)
                    self._enter(uav, Phase.EXPLORE)
                    committed = None
            elif old:
                self.log(t, "site_abandoned", uav, site=site.index)
                self._release_site(uav)
                committed = None
                self._enter(uav, Phase.EXPLORE)

    # ----- periodic refresh: paths, exploration, planning ------------------------------------
    def _refresh(self, t: float, positions: np.ndarray) -> None:
        self._last_refresh = t
        b = self.belief
        if b.version != self._refresh_version or self._graph is None:
            self._refresh_version = b.version
            distance = b.wall_distance()
            self._open_floor = b.traversable(self.clearance, distance)
            traversable = self._open_floor & ~self._hazard_blocked
            self._landable = traversable & (distance >= self._site_clearance)
            self._cramped = traversable & (distance >= self._tight_clearance)
            # Late scans mostly refine walls already known: rebuild only what they change.
            if self._graph is None or not np.array_equal(traversable, self._traversable):
                self._traversable = traversable
                # Paths keep off walls where there is room: hugging them would crowd UAVs
                # against the braking filter's wall clearance.
                cost = 1.0 + WALL_COST * np.clip(1.0 - distance / WALL_COST_RANGE_M, 0.0, 1.0)
                self._graph = PathGraph(traversable, b.resolution, cost)
        if self._refield_pending:
            self._refield_pending = False
            self._refield()
        self._unstick(t, positions)
        if self.exploration_done and not (self.code == CODE[Phase.EXPLORE]).any():
            self._plan(t, positions, self._reachable_cache)
            return
        flying = np.nonzero(_FLYING[self.code])[0]
        if not self.exploration_done and flying.size == 0:
            # Nobody left to explore with: the floor is unexplored, whatever the map shows.
            if not self.exploration_starved:
                self.exploration_starved = True
                lost = int(np.count_nonzero(self.code == CODE[Phase.LOST]))
                self.log(t, "exploration_starved", lost=lost)
            return
        self.exploration_starved = False
        reachable = self._reachable(positions[flying])
        targets = reachable & (
            (b.coverage < self.params.coverage.C0) | b.frontier(self._traversable)
        )
        was_done = self.exploration_done
        # An empty map is no explored floor: the sensors have seen nothing yet.
        self.exploration_done = not targets.any() and bool(b.known_free.any())
        if self.exploration_done and not was_done:
            self.log(t, "exploration_complete")
        self._allocate_exploration(t, positions, targets)
        self._reachable_cache = reachable
        self._plan(t, positions, reachable)

    def _return_stalled(self, uav: int, t: float, position: np.ndarray, start: float) -> bool:
        """A spare going home that has come no closer for SPARE_STALL_S since ``start`` (the
        cover met, or it was sent home in a repair)."""
        d = math.dist(position, self.goal[uav])
        best, since = self._return_progress.get(uav, (math.inf, t))
        if d < best - 0.5 or self._returning_since.get(uav, t) > since:
            self._return_progress[uav] = (d, t)  # closer, or sent home again since
            return False
        return t - max(since, start) > SPARE_STALL_S

    def _unstick(self, t: float, positions: np.ndarray) -> None:
        """New paths for UAVs whose distance to their goal has not shrunk for a while.

        Goal fields are computed once, on the map of the moment; a wall found later can make
        one lead nowhere, which shows as no progress.
        """
        for uav in np.nonzero(_HEADING_FOR_GOAL[self.code])[0]:
            d = math.dist(positions[uav], self.goal[uav])
            best, since = self._progress.get(uav, (math.inf, t))
            if d < best - 0.5:
                self._progress[uav] = (d, t)
            elif t - since > STUCK_AFTER_S:
                self.fields.set(uav, self._fields_to(self.goal[uav])[0])
                self._progress[uav] = (d, t)
                self.log(t, "path_replanned", uav)

    def _reachable(self, positions: np.ndarray) -> np.ndarray:
        """Traversable cells connected to at least one flying UAV."""
        labels, _ = ndimage.label(self._traversable, structure=np.ones((3, 3), bool))
        if len(positions) == 0:
            return np.zeros_like(self._traversable)
        cells = self.belief.cells_of(positions)
        nodes = self._graph.nodes_at(cells)
        snapped = self._graph.cells[nodes[nodes >= 0]]
        ids = np.unique(labels.ravel()[snapped])
        return np.isin(labels, ids[ids > 0])

    def _allocate_exploration(self, t: float, positions: np.ndarray, targets: np.ndarray) -> None:
        """Eq. 12's unique nearest point, one per UAV in traction.

        Targets near a UAV still sweeping in coverage mode are left to it. The rest are shared
        out in rounds: each unassigned UAV in traction takes the nearest target of its geodesic
        Voronoi cell (among the unassigned), and every taken target claims the cells within R
        of it. A crowd thus fans out along the frontier instead of queueing for one point.
        """
        explorers = np.nonzero(self.code == CODE[Phase.EXPLORE])[0]
        # Only UAVs within IDLE_REACH_M of a target follow this field (down it, so no farther).
        self.fields.explore = self._graph.distance(
            targets, limit=IDLE_REACH_M + self.belief.resolution
        )
        self.paths.clear(explorers)
        pulled = explorers[self.traction[explorers]]
        sweeping = explorers[~self.traction[explorers]]
        open_targets = targets & ~self._claimed(positions[sweeping])
        for _round in range(ALLOCATION_ROUNDS):
            if len(pulled) == 0 or not open_targets.any():
                break
            _, paths = self._graph.allocate(self.belief.cells_of(positions[pulled]), open_targets)
            assigned = np.array([len(p) > 0 for p in paths], dtype=bool)
            ends = []
            for uav, path in zip(pulled, paths, strict=True):
                if len(path):
                    self.paths.set(uav, self.belief.cell_centres(path))
                    ends.append(path[-1])
            if not ends:
                break  # no Voronoi cell holds a target: the rest follow the field
            open_targets &= ~self._claimed(self.belief.cell_centres(np.array(ends)))
            pulled = pulled[~assigned]

    def _claimed(self, points: np.ndarray) -> np.ndarray:
        """Cells within the sensing radius R of any of ``points`` (M, 2)."""
        claimed = np.zeros(self.belief.shape, dtype=bool)
        if len(points):
            cells = self.belief.cells_of(points)
            off = self.sensing_stencil.offsets
            iy = np.clip(cells[:, None, 0] + off[None, :, 0], 0, self.belief.shape[0] - 1)
            ix = np.clip(cells[:, None, 1] + off[None, :, 1], 0, self.belief.shape[1] - 1)
            claimed[iy, ix] = True
        return claimed

    def _fields_to(self, positions: np.ndarray) -> np.ndarray:
        """Path distance fields (K, H, W), one to each of ``positions`` (K, 2)."""
        return self._graph.distances_from(self.belief.cells_of(positions))

    # ----- reporting -------------------------------------------------------------------------
    @property
    def stations(self) -> list[Site]:
        """Registered base stations in landing order."""
        order = {uav: k for k, uav in enumerate(self.landing_order)}
        done = [s for s in self.planner.sites if s.status is SiteStatus.REGISTERED]
        return sorted(done, key=lambda s: order[s.uav])

    @property
    def committed_stations(self) -> list[tuple[int, tuple[float, float]]]:
        """(UAV, site position) of stations told to land and not yet confirmed, in landing
        order."""
        return [
            (u, (float(site.position[0]), float(site.position[1])))
            for u in self.landing_order
            if (site := self.site_of[u]) is not None and site.status is SiteStatus.COMMITTED
        ]

    def belief_cover_fraction(self) -> float:
        """Share of clear cells (known free, never seen occupied) the registered stations see
        ≥ 3 times (belief only): what the plan view shows as covered."""
        count = self.planner.count((SiteStatus.REGISTERED,))
        free = self.belief.known_free & ~self.belief.occupied & ~self.planner.excluded
        return float((count[free] >= REQUIRED_VIEWS).mean()) if free.any() else 0.0

    @property
    def settled(self) -> bool:
        """Cover complete and every UAV is a station, parked or lost."""
        done = _DONE[self.code]
        return self.cover_time is not None and bool(done.all())

    @property
    def out_of_vehicles(self) -> bool:
        """Every UAV is a station, parked or lost, and the plan wanted more for the cover."""
        return self.fleet_short and self.cover_time is None and bool(_DONE[self.code].all())


def warm_up(mission: Mission, start: np.ndarray) -> None:
    """Two ticks of a throwaway engine, with a scan, a sight line, site gains and a path.

    The first call of each compiled kernel in a fresh process loads it (about 0.3 s in all),
    or compiles it on a fresh machine; either would make live ticks late, and would count in
    a headless run's wall time. This pays for every kernel the engine uses, beforehand.
    """
    engine = DeploymentEngine(mission, start)
    n, sensor = len(start), mission.sensor
    engine.observe_scans(np.arange(n), start, np.full((n, sensor.sectors), sensor.max_range_m))
    dt = 0.1  # a 10 Hz tick; any will do
    for t in (0.0, dt):
        engine.step(t, start, np.zeros_like(start), dt)
    engine.belief.line_of_sight(start[:1], start[-1:])
    engine.paths.set(0, start[:2])
    engine.paths.waypoints(np.array([0]), start[:1], 2, engine.belief)
    engine.planner.warm_up(start[:2])
    corridor = PathGraph(np.ones((3, 3), dtype=bool), engine.belief.resolution)
    corridor.allocate(np.array([[0, 0]]), np.eye(3, dtype=bool)[::-1])
    corridor.distance(np.eye(3, dtype=bool))
    corridor.distances_from(np.array([[0, 0], [2, 2]]))
