"""Where UAVs land to become base stations: a greedy, localisable 3-LOS cover planner.

The goal (docs/deployment.md) is that every free cell sees ≥ 3 base stations within r_uwb in
line of sight, and that, in landing order, every station after the first three sees ≥ 3
earlier ones, so it can be located from them without GPS. Both are judged on the ground
station's belief map, never on ground truth:

* A station *sees* a cell when the cell's centre is within ``r = r_uwb − los_margin`` and the
  segment to it crosses no solid cell of the map's fine surface raster
  (:meth:`BeliefMap.line_of_sight`). ``count(q)`` is the number of stations (landed, landing or
  planned) that see cell q; the cell's *demand* is 1 while ``count < 3``.
* A station *supports* a cell when it sees it robustly: within ``r_core = r − 2·tolerance`` and
  still in sight after both ends shift sideways, so a station landing up to a tolerance off its
  site keeps its supporters.
* A *candidate site* is a traversable lattice cell with ≥ 3 supporters (a station there is
  localisable from stations planned before it), at least ``min_spacing`` from every station.
* The next site is the candidate that sees the most demand (greedy set multi-cover, a
  (1 + ln n) approximation). Candidates are ranked with a cheap one-ray-per-cell stencil
  (:meth:`StationPlanner.views`) whose gains only shrink as stations are added, so the ranking
  is lazy; the best few are then scored exactly and the best exact one is taken.

The planner is bookkeeping on arrays; :mod:`gcs.deployment` decides when it runs and which UAV
flies to each site.
"""

from __future__ import annotations

import itertools
from collections.abc import Generator
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from scipy import ndimage

from . import kernels
from .belief import BeliefMap
from .visibility import DiscStencil

REQUIRED_VIEWS = 3
EXACT_SHORTLIST = 4  # candidates scored exactly per pick, best by the stencil ranking
EXACT_BATCH = 16  # candidates rescored together in the exact ranking
VIEW_BATCH = 96  # candidates ranked by stencil views per plan step (~2 ms on the paper floor)
CLOSE_SPACING_M = 2.0  # closest two sites may be: two UAVs hovering there must not push apart
LOCALISABLE_PREMIUM = 3.0  # a less supported site must gain this many times more to be taken


class SiteStatus(Enum):
    PLANNED = "planned"  # a UAV is flying there
    COMMITTED = "committed"  # the UAV has been told to land there
    REGISTERED = "registered"  # landed, confirmed, a base station
    # Landed, but after a station loss it no longer sees 3 located ones: it covers, it supports
    # no one, and it waits to be located again from the repair's stations (gcs.repair).
    UNLOCATED = "unlocated"


ANY_STATUS = tuple(SiteStatus)


@dataclass(eq=False)
class Site:
    index: int  # plan order, never reused
    position: np.ndarray  # (2,) m; becomes the measured landing position once committed
    status: SiteStatus
    gain_cells: int
    uav: int | None = None
    planned_at: float = 0.0
    support_needed: int = REQUIRED_VIEWS  # earlier stations it must see to land
    flat: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))  # seen
    core: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))  # supported


# A plan out of vehicles with less than this left short of 3-LOS (clear cells) is complete:
# about a person's footprint twice over, below what the belief map resolves reliably.
SHORT_OF_COVER_M2 = 2.0


class StationPlanner:
    """Greedy placement of base stations on the belief map."""

    def __init__(
        self,
        belief: BeliefMap,
        radius_m: float,
        min_spacing_m: float,
        candidate_spacing_m: float,
        support_margin_m: float,
    ) -> None:
        self.belief = belief
        self.radius = radius_m
        self.core_radius = radius_m - support_margin_m
        self.min_spacing = min_spacing_m
        self.stencil = DiscStencil(radius_m, belief.resolution)
        if self.stencil.reach > belief.pad:
            raise ValueError("belief map padding is smaller than the UWB stencil")
        self.lattice_step = max(1, round(candidate_spacing_m / belief.resolution))
        self.sites: list[Site] = []
        # Cells that need no cover: a declared hazard's (DeploymentEngine.declare_hazard).
        self.excluded = np.zeros(belief.shape, dtype=bool)
        # Cells the last plan left short of 3-LOS only for want of vehicles (it stopped at
        # max_sites with a gaining site left): the fleet, not the floor, limits the cover.
        self.short_of_vehicles_cells = 0
        self._numbers = itertools.count()
        self._counts: dict[tuple, np.ndarray] = {}
        self._offset_m = self.stencil.offsets[:, ::-1] * belief.resolution  # (S, 2) as (x, y)
        self._offsets = self.stencil.offsets.astype(np.int64)
        self._parents = self.stencil.parent.astype(np.int64)

    # ----- what a station sees ---------------------------------------------------------------
    def _stencil_cells(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat padded indices (B, S) of the stencil around each position, and their centres."""
        b = self.belief
        cells = b.cells_of(positions)
        width = b.shape[1]
        flat = cells[:, 0:1] * width + cells[:, 1:2] + self.stencil.flat_offsets(width)[None]
        centres = b.cell_centres(cells)[:, None, :] + self._offset_m[None]
        return flat, centres

    def views(
        self, positions: np.ndarray, demand: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Approximate views: one digital ray per cell through the coarse map.

        Returns the flat padded cells each position sees (concatenated runs), the start of
        each position's run (B + 1,), and how many of them are in ``demand`` (B,). Fast enough
        for every candidate at once; used to rank candidates, never to decide cover or support.
        """
        b = self.belief
        positions = np.ascontiguousarray(positions, dtype=float).reshape(-1, 2)
        return kernels.stencil_views(
            b.opaque, b.known_free, demand, b.cells_of(positions), positions,
            self._offsets, self._parents, b.origin[0], b.origin[1], b.resolution, self.radius,
        )  # fmt: skip

    def station_views(self, positions: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Exact views of stations: (cells seen, cells supported) as flat padded indices."""
        b = self.belief
        positions = np.ascontiguousarray(positions, dtype=float).reshape(-1, 2)
        seen, seen_starts, core, core_starts = kernels.station_views(
            b.sight_clearance(), b.origin[0], b.origin[1], b.resolution / b.fine, b.resolution,
            b.known_free, b.cells_of(positions), positions, self._offsets, self.radius,
            self.core_radius, 0.5 * (self.radius - self.core_radius),
        )  # fmt: skip
        return list(
            zip(np.split(seen, seen_starts[1:-1]), np.split(core, core_starts[1:-1]), strict=True)
        )

    def exact_views(
        self, positions: np.ndarray, demand: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Demand cells that stations at ``positions`` (B, 2) would each see exactly, one
        sight line per (station, demand cell within r) pair: flat padded cells (concatenated
        runs) and the start of each position's run (B + 1,)."""
        b = self.belief
        positions = np.ascontiguousarray(positions, dtype=float).reshape(-1, 2)
        return kernels.exact_views(
            b.sight_clearance(), b.origin[0], b.origin[1], b.resolution / b.fine,
            b.resolution, demand, b.cells_of(positions), positions, self._offsets, self.radius,
        )  # fmt: skip

    def warm_up(self, positions: np.ndarray) -> None:
        """Rank and score candidates at ``positions`` (M, 2) on the current map, and keep
        nothing: the first call of each compiled kernel loads or compiles it."""
        demand = self.belief.known_free.astype(np.int8)
        pool = _CandidatePool(self)
        support = np.full(demand.size, REQUIRED_VIEWS, dtype=np.int32)
        for _ in pool.add(self.belief.cells_of(positions), demand, support):
            pass
        pool.best(demand, EXACT_SHORTLIST, support, REQUIRED_VIEWS)

    # ----- bookkeeping -----------------------------------------------------------------------
    def count(self, statuses: tuple[SiteStatus, ...], core: bool = False) -> np.ndarray:
        """Number of stations with one of ``statuses`` that see (or support) each padded cell.

        Cached until a site changes; treat the result as read-only.
        """
        key = (statuses, core)
        if key not in self._counts:
            total = np.zeros(self.belief.shape[0] * self.belief.shape[1], dtype=np.int32)
            for s in self.sites:
                if s.status in statuses:
                    total[s.core if core else s.flat] += 1  # a station sees a cell once
            self._counts[key] = total.reshape(self.belief.shape)
        return self._counts[key]

    def add_site(self, position: np.ndarray, status: SiteStatus, t: float, gain: int = 0) -> Site:
        self._counts.clear()
        site = Site(next(self._numbers), np.asarray(position, float).copy(), status, gain)
        site.planned_at = t
        ((site.flat, site.core),) = self.station_views(site.position)
        self.sites.append(site)
        return site

    def place(self, site: Site, position: np.ndarray, status: SiteStatus) -> None:
        """Move a site to where its UAV really is, with a new status."""
        self._counts.clear()
        site.position = np.asarray(position, float).copy()
        site.status = status
        ((site.flat, site.core),) = self.station_views(site.position)

    def sites_changed(self) -> None:
        """A site's status was set in place: the cached counts are stale."""
        self._counts.clear()

    def remove_site(self, site: Site) -> None:
        self._counts.clear()
        self.sites.remove(site)

    def refresh_views(self) -> None:
        """Recompute what every station sees: the map may have grown since it was placed."""
        self._counts.clear()
        if self.sites:
            views = self.station_views(np.array([s.position for s in self.sites]))
            for s, (flat, core) in zip(self.sites, views, strict=True):
                s.flat, s.core = flat, core

    def demand(self, count: np.ndarray) -> np.ndarray:
        """1 on cells sight can reach that fewer than three stations see (outside any
        hazard), else 0."""
        wanted = self.belief.coverable() & ~self.excluded
        return (wanted & (count < REQUIRED_VIEWS)).astype(np.int8)

    # ----- planning --------------------------------------------------------------------------
    def _lattice(self, allowed: np.ndarray, crowded: np.ndarray, step: int) -> np.ndarray:
        """Allowed cells of a ``step`` lattice, not ``crowded`` by a station."""
        lattice = np.zeros(self.belief.shape, dtype=bool)
        lattice[::step, ::step] = True
        return np.argwhere(lattice & allowed & ~crowded)

    def _crowded(self, spacing: float) -> np.ndarray:
        """Cells within ``spacing`` of a station."""
        crowded = np.zeros(self.belief.shape, dtype=bool)
        for site in self.sites:
            self._stamp_spacing(crowded, site.position, spacing)
        return crowded

    def _stamp_spacing(self, crowded: np.ndarray, position: np.ndarray, spacing: float) -> None:
        b = self.belief
        reach = int(np.ceil(spacing / b.resolution)) + 1
        cy, cx = b.cells_of(position)[0]
        ys = slice(max(cy - reach, 0), cy + reach + 1)
        xs = slice(max(cx - reach, 0), cx + reach + 1)
        centres = b.cell_centres(np.stack(np.mgrid[ys, xs], axis=-1))
        crowded[ys, xs] |= np.hypot(*(centres - position).transpose(2, 0, 1)) < spacing

    def plan(
        self,
        allowed: np.ndarray,
        cramped: np.ndarray,
        max_sites: int,
        t: float,
        min_support: int = 0,
    ) -> Generator[Site | None, None, list[Site]]:
        """Add up to ``max_sites`` greedy sites on ``allowed`` cells, then on ``cramped`` ones.

        A generator that yields the new site after every pick and None after every batch of
        candidates ranked, and returns the new sites, so the caller can spread a large plan
        over several law ticks.

        ``allowed`` cells leave room for UAVs to pass a hovering one; ``cramped`` cells (by a
        wall, behind furniture) are used only for cover nothing else can give.

        Each pick prefers a localisable site (three supporters among the sites planned
        before it, so plan order is a valid landing order). A site with fewer supporters is
        taken only when it would add LOCALISABLE_PREMIUM times the cover of the best site with
        more: rooms seen through a door from fewer than three stations would otherwise soak up
        the fleet in tiny gains. Such sites carry their ``support_needed`` and leave the
        deployment not localisable, but covered. When no lattice site gains at all, the search
        widens to every cell, with stations allowed CLOSE_SPACING_M apart.

        ``min_support``: never step the support requirement below this (a repair asks for
        REQUIRED_VIEWS: a station that cannot be located is no repair).
        """
        new: list[Site] = []
        self.short_of_vehicles_cells = 0
        count = self.count(ANY_STATUS).copy()
        # Support comes from stations told to land, and from this plan's own earlier sites:
        # sites of an older plan still in the air may be given up, and must not be relied on.
        support = self.count((SiteStatus.COMMITTED, SiteStatus.REGISTERED), core=True).copy()
        demand = self.demand(count)
        flat_demand = demand.ravel()
        flat_support = support.ravel()
        close = min(self.min_spacing, CLOSE_SPACING_M)
        for where, step, spacing in (
            (allowed, self.lattice_step, self.min_spacing),
            (allowed, 1, close),
            (cramped, 1, close),
        ):
            crowded = self._crowded(spacing)
            # Only cells within r of a demand cell can gain: late passes chase a few cells.
            gap = ndimage.distance_transform_edt(demand == 0) * self.belief.resolution
            near = where & (gap <= self.radius)
            pool = _CandidatePool(self)
            yield from pool.add(self._lattice(near, crowded, step), demand, flat_support)
            while len(new) < max_sites and flat_demand.any():
                choice = self._pick(pool, demand, flat_support, min_support)
                if choice is None:
                    break
                position, gain, needed = choice
                site = self.add_site(position, SiteStatus.PLANNED, t, gain)
                site.support_needed = needed
                new.append(site)
                np.add.at(count.ravel(), site.flat, 1)
                np.add.at(flat_support, site.core, 1)
                pool.supported(site.core, flat_support)
                flat_demand[site.flat[count.ravel()[site.flat] >= REQUIRED_VIEWS]] = 0
                pool.demand_shrank()
                pool.drop_near(site.position, spacing)
                self._stamp_spacing(crowded, site.position, spacing)
                yield from pool.add(self._lattice(near, crowded, step), demand, flat_support)
                yield site
            if len(new) >= max_sites and flat_demand.any():
                # Cells a scan saw both free and occupied (a wall smeared by a drifting
                # estimate) are no shortfall, nor is a sliver below SHORT_OF_COVER_M2.
                left = np.count_nonzero(flat_demand & ~self.belief.occupied.ravel())
                if left * self.belief.resolution**2 >= SHORT_OF_COVER_M2 and (
                    self._pick(pool, demand, flat_support, min_support) is not None
                ):
                    self.short_of_vehicles_cells = int(left)
                break
            if not flat_demand.any():
                break
        return new

    def _pick(
        self, pool: _CandidatePool, demand: np.ndarray, support: np.ndarray, min_support: int = 0
    ) -> tuple[np.ndarray, int, int] | None:
        """(position, gain, supporters required) of the next site, or None if nothing gains."""
        best: dict[int, tuple[np.ndarray, int]] = {}
        for needed in range(REQUIRED_VIEWS, min_support - 1, -1):
            choice = pool.best(demand, EXACT_SHORTLIST, support, needed)
            if choice is not None:
                best[needed] = choice
        if not best:
            return None
        top_gain = max(gain for _, gain in best.values())
        needed = max(n for n, (_, gain) in best.items() if gain * LOCALISABLE_PREMIUM >= top_gain)
        position, gain = best[needed]
        return position, gain, needed


class _Runs:
    """A run of flat cell indices per key, in one growing buffer (for the compiled kernels).

    Runs are stencils of thousands of cells for thousands of candidates: int32 halves them.
    """

    def __init__(self, keys: int) -> None:
        self.cells = np.empty(1 << 20, dtype=np.int32)
        self.used = 0
        self.start = np.zeros(keys, dtype=np.int64)
        self.length = np.zeros(keys, dtype=np.int64)

    def store(self, keys: np.ndarray, cells: np.ndarray, starts: np.ndarray) -> None:
        """Run k of ``cells`` (``cells[starts[k]:starts[k + 1]]``) becomes that of keys[k]."""
        end = self.used + len(cells)
        if end > len(self.cells):
            grown = np.empty(max(end, 2 * len(self.cells)), dtype=np.int32)
            grown[: self.used] = self.cells[: self.used]
            self.cells = grown
        self.cells[self.used : end] = cells
        self.start[keys] = self.used + starts[:-1]
        self.length[keys] = np.diff(starts)
        self.used = end

    def count_nonzero(self, values: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Cells of each key's run (K,) where the flat ``values`` are nonzero."""
        return kernels.count_nonzero_runs(values, self.cells, self.start, self.length, keys)


class _GainHeap:
    """A max-heap of (gain, key) as a min-heap of (−gain, key) on arrays; it pops in the
    order heapq pops such tuples (:func:`gcs.kernels.stencil_shortlist`)."""

    def __init__(self) -> None:
        self.values = np.empty(1024)
        self.keys = np.empty(1024, dtype=np.int64)
        self.size = 0

    def push(self, gains: np.ndarray, keys: np.ndarray) -> None:
        end = self.size + len(keys)
        if end > len(self.values):
            capacity = max(end, 2 * len(self.values))
            self.values = np.resize(self.values, capacity)
            self.keys = np.resize(self.keys, capacity)
        self.size = kernels.heap_push_many(
            self.values, self.keys, self.size,
            -np.asarray(gains, dtype=float), np.asarray(keys, dtype=np.int64),
        )  # fmt: skip


class _CandidatePool:
    """Candidates with stencil views, ranked lazily by stencil gain (a max-heap of stale gains).

    Stale gains only overestimate (demand only shrinks), so popping until a refreshed gain
    still tops the heap yields the current stencil ranking without rescoring everyone. Heap k
    holds the candidates with at least k supporters (k = 0..3; support only grows), so a pick
    asking for k supporters never pops past a candidate without them. A candidate's exact view
    of demand is traced once: later exact gains count what is still in demand on it.
    """

    def __init__(self, planner: StationPlanner) -> None:
        self.planner = planner
        self.width = planner.belief.shape[1]
        size = planner.belief.shape[0] * self.width
        self.members: dict[int, None] = {}  # candidate cells (flat index), in order of arrival
        self.alive = np.zeros(size, dtype=bool)  # the same, for the kernels
        self.views = _Runs(size)  # stencil views of candidates
        self.exact = _Runs(size)  # exact views of the demand when first scored
        self.traced = np.zeros(size, dtype=bool)  # has an exact view
        self.heaps = [_GainHeap() for _ in range(REQUIRED_VIEWS + 1)]
        # The last heap each cell's candidate is in; REQUIRED_VIEWS where there is none to move.
        self.level = np.full(size, REQUIRED_VIEWS, dtype=np.int8)
        self.exact_bound: dict[int, int] = {}  # last exact gain of candidates scored so far
        self.useless = np.zeros(size, dtype=bool)  # exact gain 0: demand only shrinks, for good
        self._demand_version = 0  # bumped by demand_shrank
        self._scored_at: dict[int, int] = {}  # candidate → demand version of its exact gain

    def add(
        self, cells: np.ndarray, demand: np.ndarray, support: np.ndarray
    ) -> Generator[None, None, None]:
        """Rank the new ``cells`` by their stencil gain, yielding after each batch."""
        keys = cells[:, 0] * self.width + cells[:, 1]
        fresh = ~self.alive[keys] & ~self.useless[keys]
        if not fresh.any():
            return
        cells, keys = cells[fresh], keys[fresh]
        for lo in range(0, len(cells), VIEW_BATCH):
            if lo:
                yield
            batch = keys[lo : lo + VIEW_BATCH]
            centres = self.planner.belief.cell_centres(cells[lo : lo + VIEW_BATCH])
            seen, starts, gains = self.planner.views(centres, demand)
            self.views.store(batch, seen, starts)
            levels = np.minimum(support[batch], REQUIRED_VIEWS)
            self.level[batch] = levels
            self.members.update(dict.fromkeys(batch.tolist()))
            self.alive[batch] = True
            for k, heap in enumerate(self.heaps):
                heap.push(gains[levels >= k], batch[levels >= k])

    def supported(self, cells: np.ndarray, support: np.ndarray) -> None:
        """``support`` rose on flat ``cells``: the candidates there join the heaps they now
        qualify for, their cells seen bounding their gain until it is refreshed."""
        now = np.minimum(support[cells], REQUIRED_VIEWS).astype(np.int8)
        rose = now > self.level[cells]
        keys, new = cells[rose], now[rose]
        old = self.level[keys]
        self.level[keys] = new
        live = self.alive[keys]
        for k in range(1, REQUIRED_VIEWS + 1):
            joins = live & (old < k) & (new >= k)
            self.heaps[k].push(self.views.length[keys[joins]], keys[joins])

    def demand_shrank(self) -> None:
        """A site was added: every exact gain so far is only a bound now."""
        self._demand_version += 1

    def centre(self, key: int) -> np.ndarray:
        return self.planner.belief.cell_centres(np.array([key // self.width, key % self.width]))

    def _drop(self, key: int) -> None:
        self.members.pop(key, None)
        self.alive[key] = False

    def drop_near(self, position: np.ndarray, spacing: float) -> None:
        if not self.members:
            return
        keys = np.fromiter(self.members, dtype=np.intp)
        cells = np.stack([keys // self.width, keys % self.width], axis=1)
        gap = np.hypot(*(self.planner.belief.cell_centres(cells) - position).T)
        for key in keys[gap < spacing].tolist():
            self._drop(key)

    def best(
        self, demand: np.ndarray, shortlist: int, support: np.ndarray, needed: int
    ) -> tuple[np.ndarray, int] | None:
        """Best exact gain among the stencil's top ``shortlist`` candidates that have
        ``needed`` supporters; None when none of them gains."""
        heap = self.heaps[needed]
        heap.size, gains, keys = kernels.stencil_shortlist(
            heap.values, heap.keys, heap.size, self.alive,
            self.views.cells, self.views.start, self.views.length, demand.ravel(), shortlist,
        )  # fmt: skip
        best = self._best_exact(keys.tolist(), demand)
        if best is None:
            # The stencil's favourites gain nothing exactly (it misjudges cells along walls):
            # rank every qualifying candidate by exact gain instead.
            best = self._best_exact([k for k in self.members if support[k] >= needed], demand)
        back = self.alive[keys]  # back into the ranking
        heap.push(gains[back], keys[back])
        return best

    def _best_exact(self, keys: list[int], demand: np.ndarray) -> tuple[np.ndarray, int] | None:
        """The candidate of ``keys`` with the highest exact gain, None if none gains.

        Exact gains only shrink as demand does, so a candidate's last exact gain bounds it:
        candidates are scored in order of their bounds until the best beats the next bound,
        and one that gains nothing is dropped for good.
        """
        unscored = [k for k in keys if k not in self.exact_bound]
        self._score(unscored, demand)
        ranked = sorted((k for k in keys if k in self.members), key=self.exact_bound.__getitem__)
        ranked.reverse()
        # Scored since demand last shrank: exact already (the picks of one step share them).
        fresh = {k for k in ranked if self._scored_at.get(k) == self._demand_version}
        best_key, best_gain = None, 0
        for lo in range(0, len(ranked), EXACT_BATCH):
            if self.exact_bound.get(ranked[lo], 0) <= best_gain:
                break
            batch = [k for k in ranked[lo : lo + EXACT_BATCH] if k in self.members]
            self._score([k for k in batch if k not in fresh], demand)
            for key in batch:
                gain = self.exact_bound.get(key, 0)
                if gain > best_gain:
                    best_key, best_gain = key, gain
        return None if best_key is None else (self.centre(best_key), best_gain)

    def _score(self, keys: list[int], demand: np.ndarray) -> None:
        if not keys:
            return
        cells = np.array(keys, dtype=np.int64)
        new = cells[~self.traced[cells]]
        if len(new):
            # Demand only shrinks: the demand seen now holds all a later gain can count.
            centres = self.planner.belief.cell_centres(
                np.stack([new // self.width, new % self.width], axis=1)
            )
            self.exact.store(new, *self.planner.exact_views(centres, demand))
            self.traced[new] = True
        gains = self.exact.count_nonzero(demand.ravel(), cells)
        for key, gain in zip(keys, gains.tolist(), strict=True):
            self._scored_at[key] = self._demand_version
            if gain > 0:
                self.exact_bound[key] = gain
            else:
                self.exact_bound.pop(key, None)
                self._drop(key)
                self.useless[key] = True
