"""Site planning, the deployment engine's half that turns a belief map into stations.

Once the floor is explored, :class:`SitePlanning` runs the greedy localisable-cover planner
(:class:`gcs.landing.StationPlanner`) a few steps a law tick, traces each new site's path field
on a worker thread, gives the sites to exploring UAVs (the assignment that minimises the longest
trip, then the sum of squared trips) and sends the UAVs no plan needs home to landing slots in
the start box. It is a mixin of :class:`gcs.deployment.DeploymentEngine`, as
:class:`gcs.repair.StationRepair` is, on the engine's planner, phases, goals and fields: pure,
no I/O and no clock (``t`` comes in).
"""

from __future__ import annotations

import math
from collections.abc import Generator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .belief import PathGraph
from .landing import REQUIRED_VIEWS, Site, SiteStatus
from .phases import CODE, Phase, in_phases
from .repair import HOME_BOUND

# A plan is spread over ticks: a 78-site plan at once is a half-second tick, and a live fleet flies
# on stale setpoints meanwhile. A step (a pick, VIEW_BATCH candidates ranked, PATHS_PER_STEP
# path fields) costs a few ms on the paper floor, 20 ms at most.
PLAN_STEPS_PER_TICK = 3
PATHS_PER_STEP = 3
_FIELD_WORKER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="site fields")

_ASSIGNABLE = in_phases(Phase.EXPLORE, Phase.RETURN)
_HOLDING_SLOT = in_phases(Phase.RETURN, Phase.HOME_LANDING, Phase.PARKED)  # a slot each


@dataclass
class Plan:
    """New sites, and the path field (distance to the site) of each."""

    sites: list[Site]
    fields: list[np.ndarray]


class SitePlanning:
    """Planning, assignment and spares, a mixin of :class:`gcs.deployment.DeploymentEngine`."""

    def _plan(self, t: float, positions: np.ndarray, reachable: np.ndarray) -> None:
        """Once the floor is explored: greedy sites for the cover still missing, given to UAVs.

        Planning runs again only when something changed (a site given up, the map grown); the
        first plan sends the UAVs it does not need home. A plan advances PLAN_STEPS_PER_TICK
        steps a tick (:meth:`_advance_plan`); its sites are assigned when it is finished.
        """
        if self.exploration_done and self._needs_plan and self._planning is None:
            self._needs_plan = False
            self._plan_step_count = self._plan_ticks = 0
            # A fault before the first plan leaves nothing to repair: that plan is the first.
            self._plan_is_repair = self._fault_replan and self._plans_finished > 0
            self._new_support = False
            self._fault_replan = False
            if self._plan_is_repair:
                # Spares that landed since the fault fly again: the repair may need them.
                for uav in np.nonzero(HOME_BOUND[self.code])[0]:
                    self._relaunch(int(uav))
                self.log(t, "repair_plan", vehicles=len(self._available()))
            self._held = 0 if self._plan_is_repair or self.reserve_released else self._reserve()
            self._planning = self._plan_steps(
                reachable & self._landable,
                reachable & self._cramped,
                max(0, len(self._available()) - self._held),
                t,
            )
        served = (SiteStatus.REGISTERED, SiteStatus.UNLOCATED)
        outstanding = any(s.status not in served for s in self.planner.sites)
        idle = self._planning is None and not self._needs_plan
        if (
            self.plan_complete
            and idle
            and not outstanding
            and self.cover_time is None
            and self.exploration_done
            and self.planner.sites
            and not self._locate_again(t)
            and not self._plan_again_with_new_support(t)
        ):
            short = self.planner.short_of_vehicles_cells
            if short:  # every vehicle is placed and the plan still wanted more: not covered
                if not self.fleet_short:
                    self.fleet_short = True
                    self.log(
                        t, "cover_short_of_vehicles", stations=len(self.planner.sites),
                        cells_short=short,
                    )  # fmt: skip
                return
            self.cover_time = t
            self.log(t, "cover_complete", stations=len(self.planner.sites))

    def _reserve(self) -> int:
        """Spares the plan holds back: ``reserve_spares``, at most the UAVs still assignable."""
        return min(self.params.stations.reserve_spares, len(self._available()))

    def _plan_steps(
        self, allowed: np.ndarray, cramped: np.ndarray, max_sites: int, t: float
    ) -> Generator[None, None, Plan]:
        """The planner's sites, then the path field to each, a step at a time."""
        if not self.plan_complete:
            # Sight lines are judged on one map for the whole deployment: re-judging them
            # later on a slightly refined map could take support from waiting sites.
            self.belief.snapshot_sight()
            self.planner.refresh_views()
            yield
        # Each site's field is traced as soon as it is picked, on a worker thread while the
        # law ticks on (the Dijkstra kernel releases the GIL); it is used if the map has not
        # changed by the field steps, else traced again there.
        early: dict[int, tuple[PathGraph, Future[np.ndarray]]] = {}
        # A repair lands no station it cannot locate: the cover falls short instead.
        repairing = self._repairing or self._plan_is_repair or self._faulted
        planning = self.planner.plan(
            allowed, cramped, max_sites, t, REQUIRED_VIEWS if repairing else 0
        )
        while True:
            try:
                picked = next(planning)
            except StopIteration as finished:
                sites: list[Site] = finished.value
                break
            if picked is not None:
                cells = self.belief.cells_of(picked.position)
                early[picked.index] = (
                    self._graph,
                    _FIELD_WORKER.submit(self._graph.distances_from, cells),
                )
            yield
        fields = []
        for lo in range(0, len(sites), PATHS_PER_STEP):
            if lo:
                yield
            for site in sites[lo : lo + PATHS_PER_STEP]:
                graph, traced = early.get(site.index, (None, None))
                if graph is self._graph:
                    fields.append(traced.result()[0])
                else:
                    fields.append(self._fields_to(site.position)[0])
        return Plan(sites, fields)

    def _advance_plan(self, t: float, positions: np.ndarray) -> None:
        """Up to PLAN_STEPS_PER_TICK more steps; a finished plan's sites go to UAVs."""
        self._plan_ticks += 1
        for _ in range(PLAN_STEPS_PER_TICK):
            try:
                next(self._planning)
            except StopIteration as finished:
                self._planning = None
                self._plans_finished += 1
                self._assign(t, positions, finished.value)
                short = self.planner.short_of_vehicles_cells
                if self._held and short:
                    # The spares held back are needed for the cover: plan again with them.
                    self.log(t, "reserve_released", cells_short=short, spares=self._held)
                    self.reserve_released = True
                    self._needs_plan = True
                    self._held = 0
                if not self.plan_complete:
                    self.plan_complete = True
                    self.log(
                        t, "plan_complete", stations=len(self.planner.sites),
                        plan_steps=self._plan_step_count, plan_ticks=self._plan_ticks,
                    )  # fmt: skip
                    self._send_spares_home(t, positions)
                return
            self._plan_step_count += 1

    def _assign(self, t: float, positions: np.ndarray, plan: Plan) -> None:
        """Give new sites (in plan order) to exploring UAVs: shortest longest trip first.

        A station lands once its supporters have, and every station descends from the first
        three, so the deployment waits for the last arrival: the assignment minimises the
        longest path, then the sum of squared paths. A site no UAV can be given is dropped
        with every site planned after it (they may rely on it) and planning runs again.
        """
        explorers = self._available()
        sites, fields = plan.sites, plan.fields
        if not sites:
            return
        nodes = self._graph.nodes_at(self.belief.cells_of(positions[explorers]))
        flat_nodes = self._graph.cells[np.maximum(nodes, 0)]
        cost = np.array([np.where(nodes >= 0, f.ravel()[flat_nodes], np.inf) for f in fields])
        cost = cost.reshape(len(sites), len(explorers))
        reachable = np.isfinite(cost)
        rows, cols = self._bottleneck_assignment(np.where(reachable, cost, np.inf))
        given = {int(r): int(c) for r, c in zip(rows, cols, strict=True) if reachable[r, c]}
        first_lost = next((k for k in range(len(sites)) if k not in given), len(sites))
        for k, site in enumerate(sites):
            if k >= first_lost:
                self.planner.remove_site(site)
                continue
            uav = int(explorers[given[k]])
            site.uav = uav
            if self._plan_is_repair:
                self.repair_sites.add(site.index)
            self.site_of[uav] = site
            self.goal[uav] = site.position
            self.fields.set(uav, fields[k])
            self._enter(uav, Phase.TRANSIT)
            self.log(
                t,
                "site_assigned",
                uav,
                site=site.index,
                gain_cells=site.gain_cells,
                position=floats(site.position),
                path_m=round(float(cost[k, given[k]]), 1),
            )
        if first_lost < len(sites):
            self.log(t, "sites_dropped", None, count=len(sites) - first_lost)
            self._needs_plan = True

    @staticmethod
    def _bottleneck_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows to columns minimising the largest cost, then Σ cost² (inf = forbidden)."""
        finite = np.unique(cost[np.isfinite(cost)])
        if finite.size == 0:
            return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
        need = min(cost.shape)

        def assigned_within(limit: float) -> int:
            rows, cols = linear_sum_assignment(np.where(cost <= limit, 0.0, 1.0))
            return int(np.sum(cost[rows, cols] <= limit))

        best = min(need, assigned_within(finite[-1]))  # as many as can be served at all
        lo, hi = 0, finite.size - 1
        while lo < hi:  # the smallest limit that still serves that many
            mid = (lo + hi) // 2
            if assigned_within(finite[mid]) >= best:
                hi = mid
            else:
                lo = mid + 1
        limit = finite[lo]
        big = 1e6 * (1.0 + limit**2)
        return linear_sum_assignment(np.where(cost <= limit, cost**2, big))

    def _available(self) -> np.ndarray:
        """UAVs a new site may be given: explorers, and spares still in the air."""
        return np.nonzero(_ASSIGNABLE[self.code])[0]

    def _send_spares_home(self, t: float, positions: np.ndarray) -> None:
        spares = list(np.nonzero(self.code == CODE[Phase.EXPLORE])[0])
        slots = self._home_slots()
        # A slot an earlier call gave a spare stays its: two spares sent to one slot would
        # hover over it, each waiting for the other, until the time limit.
        held = np.concatenate(
            [self.goal[_HOLDING_SLOT[self.code]], positions[self.code == CODE[Phase.PARKED]]]
        )
        held = held[np.isfinite(held).all(axis=1)]
        taken = (
            np.hypot(*(slots[:, None] - held[None]).transpose(2, 0, 1)).min(1)
            < 0.5 * self.params.stations.home_spacing_m
            if len(held) and len(slots)
            else np.zeros(len(slots), dtype=bool)
        )
        free = list(np.flatnonzero(~taken))
        centre = slots.mean(axis=0) if len(slots) else positions.mean(axis=0)
        going: list[tuple[int, int]] = []  # (spare, its slot)
        slotless: list[int] = []
        for uav in sorted(spares, key=lambda u: math.dist(positions[u], centre)):
            if not free:
                slotless.append(uav)
                continue
            d = [math.dist(positions[uav], slots[k]) for k in free]
            going.append((uav, free.pop(int(np.argmin(d)))))
        for uav in slotless:
            # The start box is full: it holds where it is, and lands there once the cover
            # is met. Left exploring, it would hover over an explored floor until the end.
            self.goal[uav] = positions[uav]
            self.fields.drop(uav)
            self._enter(uav, Phase.RETURN)
            self._returning_since[uav] = t
            self.log(t, "spare_return", uav, slot=None, in_place=True)
        if not going:
            return
        fields = self._fields_to(slots[[k for _, k in going]])
        for (uav, k), to_slot in zip(going, fields, strict=True):
            self.goal[uav] = slots[k]
            self.fields.set(uav, to_slot)
            self._enter(uav, Phase.RETURN)
            self._returning_since[uav] = t
            self.log(t, "spare_return", uav, slot=floats(slots[k]))

    def _home_slots(self) -> np.ndarray:
        """A lattice of landing slots in the start box, clear of walls and stations."""
        (x0, y0), (x1, y1) = self.mission.start_box
        s = self.params.stations.home_spacing_m
        m = self.clearance
        xs = np.arange(x0 + m, x1 - m + 1e-9, s)
        ys = np.arange(y0 + m, y1 - m + 1e-9, s)
        pts = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        cells = self.belief.cells_of(pts)
        ok = self._traversable[cells[:, 0], cells[:, 1]]
        stations = np.array([s.position for s in self.planner.sites]).reshape(-1, 2)
        if len(stations):
            ok &= np.hypot(*(pts[:, None] - stations[None]).transpose(2, 0, 1)).min(1) >= 1.0
        return pts[ok]


def floats(values: np.ndarray) -> list[float]:
    """Rounded to the millimetre, for events."""
    return [round(float(v), 3) for v in values]
