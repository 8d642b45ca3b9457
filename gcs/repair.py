"""Station loss and repair: which stations stay located after some are retired, and why a
repair falls short.

A base station is *located* when it ranges in line of sight to ≥ 3 stations located before it
(the landing rule, docs/deployment.md): the first three are surveyed. When stations are retired
(UWB silence, a fault, a critical battery, a vehicle that moved) the chain is judged again on
what remains: the first three survivors in landing order are the base, and every other survivor
must be reachable from it through stations that each see ≥ 3 already located ones. Survivors
that cannot be reached have lost their localisability: they wait on the ground, unlocated, for
the repair's stations to locate them again; those it cannot are retired and fly as spares.

"Sees" is what the landing rule counts when it lets a station land (``Site.flat``: the cell
within r = r_uwb − los_margin along a clear sight line), judged on the ground station's belief
map, never on ground truth: re-judging the chain applies the landing rule again.
:func:`sight_matrix`, :func:`located_order` and :func:`shortfall_reason` are pure;
:func:`reorder_located` and :func:`shortfall` read the planner; :class:`StationRepair` is the
engine's side of it (retiring stations, re-launching vehicles, locating stations again).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .landing import ANY_STATUS, REQUIRED_VIEWS, Site, SiteStatus, StationPlanner
from .phases import CODE, Phase, in_phases

if TYPE_CHECKING:
    from .deployment import Commands

LOCATED = (SiteStatus.COMMITTED, SiteStatus.REGISTERED)  # told to land, or landed
_GONE = (Phase.STATION, Phase.LOST, Phase.RETIRED)  # vehicles no plan can use
HOME_BOUND = in_phases(Phase.HOME_LANDING, Phase.PARKED)  # spares landing or landed


def sight_matrix(sites: list[Site], cells: np.ndarray) -> np.ndarray:
    """(K, K) bool: ``[i, j]`` when station j sees station i (i's cell in j's view).

    ``cells`` (K,) are the flat padded cells of the stations, in the order of ``sites``.
    """
    k = len(sites)
    sees = np.zeros((k, k), dtype=bool)
    for j, site in enumerate(sites):
        sees[:, j] = np.isin(cells, site.flat)
    np.fill_diagonal(sees, False)
    return sees


def located_order(sees: np.ndarray, required: int = REQUIRED_VIEWS) -> tuple[list[int], list[int]]:
    """A landing order of stations 0..K−1 (given in landing order) in which each station after
    the first three sees ≥ ``required`` earlier ones, and the stations no such order reaches.

    The base is stations 0, 1, 2. Stations are added in rounds, each round every station that
    sees ``required`` located ones, in their old order: the largest located set, since
    locating a station never takes sight from another. ``sees[i, j]``: station j sees i.
    """
    k = len(sees)
    located = np.zeros(k, dtype=bool)
    located[: min(3, k)] = True
    order = list(range(min(3, k)))
    while True:
        seen = sees[:, located].sum(axis=1)
        joining = np.nonzero(~located & (seen >= required))[0]
        if joining.size == 0:
            break
        located[joining] = True
        order += joining.tolist()
    return order, np.nonzero(~located)[0].tolist()


def shortfall_reason(
    stations_needed: int, vehicles_left: int, cells_unreachable: int
) -> str | None:
    """Why cover is not back, in words; None when nothing is missing."""
    parts = []
    if stations_needed > vehicles_left:
        parts.append(
            f"needs {_count(stations_needed, 'more station')}, "
            f"{_count(vehicles_left, 'vehicle')} left"
        )
    if cells_unreachable:
        parts.append(
            f"{_count(cells_unreachable, 'free cell')} short of 3-LOS with no localisable "
            "site to cover them"
        )
    if not parts and stations_needed:
        parts.append(f"{_count(stations_needed, 'more station')} needed, not yet landed")
    return "; ".join(parts) or None


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def reorder_located(
    planner: StationPlanner,
    landing_order: list[int],
    statuses: tuple[SiteStatus, ...] = LOCATED,
) -> tuple[list[int], list[int]]:
    """The UAVs of the stations with ``statuses`` in a valid landing order, and those no order
    reaches (planned sites count as landed where planned)."""
    rank = {uav: k for k, uav in enumerate(landing_order)}
    # Sites not landed yet (planned) come after every landed one, in plan order.
    sites = sorted(
        (s for s in planner.sites if s.status in statuses),
        key=lambda s: rank.get(s.uav, len(rank) + s.index),
    )
    if not sites:
        return [], []
    cells = planner.belief.cells_of(np.array([s.position for s in sites]))
    flat = cells[:, 0] * planner.belief.shape[1] + cells[:, 1]
    kept, lost = located_order(sight_matrix(sites, flat))
    return [sites[k].uav for k in kept], [sites[k].uav for k in lost]


def shortfall(planner: StationPlanner, allowed: np.ndarray, cramped: np.ndarray) -> dict[str, int]:
    """Known-free cells fewer than three registered stations see, the localisable stations a
    full plan would add for them, and the cells that plan still leaves short.

    The plan runs to the end at once and is undone: call it when the run is over.
    """
    served = (SiteStatus.REGISTERED,)
    free = planner.belief.known_free & ~planner.excluded
    missing = free & (planner.count(served) < REQUIRED_VIEWS)
    if not missing.any():
        return {"cells_uncovered": 0, "stations_needed": 0, "cells_unreachable": 0}
    kept = planner.sites
    planner.sites = [s for s in kept if s.status in served]
    planner._counts.clear()
    planning = planner.plan(allowed, cramped, 10**6, 0.0, REQUIRED_VIEWS)
    while True:
        try:
            next(planning)
        except StopIteration as finished:
            needed = len(finished.value)
            break
    still = free & (planner.count(ANY_STATUS) < REQUIRED_VIEWS)
    planner.sites = kept
    planner._counts.clear()
    return {
        "cells_uncovered": int(np.count_nonzero(missing)),
        "stations_needed": needed,
        "cells_unreachable": int(np.count_nonzero(still)),
    }


class StationRepair:
    """The station loss and repair half of :class:`gcs.deployment.DeploymentEngine`, a mixin
    on the engine's planner, phases and landing order."""

    def retire_stations(self, uavs: list[int], t: float, reason: str) -> list[int]:
        """Base stations (by UAV) that stopped serving: UWB silence, a fault, a critical
        battery, a vehicle that moved. Their cells and the chain of located stations are
        judged again on the belief map; stations no longer located wait on the ground,
        unlocated, the spares are re-launched, and the planner repairs the cover with
        localisable sites only. Once the repair has landed, the unlocated stations it locates
        again serve again; the others are retired and fly as spares for a further repair.
        Returns the UAVs left unlocated.
        """
        retiring = [
            u
            for u in uavs
            if self.site_of[u] is not None
            and self.site_of[u].status in (*LOCATED, SiteStatus.UNLOCATED)
        ]
        for uav in retiring:
            self._enter(uav, Phase.RETIRED)
        self._repairing = True
        return self._retire(retiring, t, reason)

    def _retire(self, uavs: list[int], t: float, reason: str) -> list[int]:
        """Remove the stations of ``uavs``; those then no longer located wait, unlocated, for
        the repair to locate them again; re-launch the spares; plan the repair."""
        self._faulted = True
        for uav in uavs:
            self.log(t, "station_retired", uav, site=self.site_of[uav].index, reason=reason)
            self._drop_station(uav)
        if sum(s.status in LOCATED for s in self.planner.sites) < 3:
            # A surveyed station was lost before it landed: another takes its place.
            self._base_short = True
        located, unlocated = reorder_located(self.planner, self.landing_order)
        self.landing_order = located + [u for u in self.landing_order if u in unlocated]
        for uav in unlocated:
            # It still covers (it has not moved), but no one may be located from it.
            self.site_of[uav].status = SiteStatus.UNLOCATED
            self.log(t, "station_unlocated", uav, site=self.site_of[uav].index)
        self.planner.sites_changed()
        # Spares parked or landing at home fly again: the repair plan may need every one.
        for uav in np.nonzero(HOME_BOUND[self.code])[0]:
            self._relaunch(int(uav))
        self._needs_plan = self._fault_replan = True
        self.plan_complete = False
        self.cover_time = None
        return unlocated

    def _drop_station(self, uav: int) -> None:
        self.planner.remove_site(self.site_of[uav])
        self.site_of[uav] = None
        self.stations_retired.append(uav)
        if uav in self.landing_order:
            self.landing_order.remove(uav)

    def _relaunch(self, uav: int) -> None:
        """A landed vehicle takes off again, a spare for the repair plan."""
        self._enter(uav, Phase.EXPLORE)
        self.goal[uav] = np.nan
        self.fields.drop(uav)
        self._take_off_pending.append(uav)

    def _locate_again(self, t: float) -> bool:
        """Once the repair has landed: unlocated stations that now see 3 located ones are
        located again (the landing order runs through the repair's stations to them); the
        rest are retired and their vehicles fly again. True if a repair must follow."""
        waiting = (*LOCATED, SiteStatus.UNLOCATED)
        if not any(s.status is SiteStatus.UNLOCATED for s in self.planner.sites):
            return False
        located, lost = reorder_located(self.planner, self.landing_order, waiting)
        self.landing_order = located
        for uav in located:
            if self.site_of[uav].status is SiteStatus.UNLOCATED:
                self.site_of[uav].status = SiteStatus.REGISTERED
                self.log(t, "station_located_again", uav, site=self.site_of[uav].index)
        for uav in lost:
            self.log(t, "station_unlocalisable", uav, site=self.site_of[uav].index)
            self._drop_station(uav)
            if self.phase[uav] is not Phase.LOST:
                self._relaunch(uav)
        self.planner.sites_changed()
        if lost:
            self._needs_plan = self._fault_replan = True
            self.plan_complete = False
        return bool(lost)

    def cover_shortfall(self) -> dict[str, int]:
        """Cells the registered stations leave short of 3-LOS on the belief map, how many more
        localisable stations would cover them, and the vehicles left (call after the run)."""
        reachable = self._reachable_cache
        gone = np.isin(self.code, [CODE[p] for p in _GONE])
        return {
            **shortfall(self.planner, reachable & self._landable, reachable & self._cramped),
            "vehicles_left": int(np.count_nonzero(~gone)),
        }

    def _replace_base(self, t: float, positions: np.ndarray, commands: Commands) -> None:
        """Fewer than three stations are left to locate the others from (one of the first
        three was lost before it landed): the explorer nearest the start box's centre, inside
        it, lands where it is, a surveyed station too."""
        located = sum(
            s.status in (SiteStatus.COMMITTED, SiteStatus.REGISTERED) for s in self.planner.sites
        )
        (x0, y0), (x1, y1) = self.mission.start_box
        explorers = np.nonzero(self.code == CODE[Phase.EXPLORE])[0]
        x, y = positions[explorers].T
        inside = explorers[(x0 <= x) & (x <= x1) & (y0 <= y) & (y <= y1)]
        inside = inside[~self.hazards.within(positions[inside], self.clearance)]  # not in one
        if located >= 3 or inside.size == 0:
            self._base_short = located < 3  # none in the box yet: try again next tick
            return
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        uav = int(inside[np.argmin(np.hypot(*(positions[inside] - centre).T))])
        site = self.planner.add_site(positions[uav], SiteStatus.COMMITTED, t)
        site.uav = uav
        self.site_of[uav] = site
        self._land(t, uav, commands, first_three=True, replacing=True)
        self._base_short = located + 1 < 3

    def _plan_again_with_new_support(self, t: float) -> bool:
        """After a fault, cover still short when everything has landed: a plan made while its
        supporters were in the air found no localisable site, so plan again from what has
        landed since (once per new landing: it ends when a plan finds nothing)."""
        if not (self._faulted and self._new_support):
            return False
        if not self.planner.demand(self.planner.count(ANY_STATUS)).any():
            return False
        self._needs_plan = self._fault_replan = True
        self.plan_complete = False
        return True
