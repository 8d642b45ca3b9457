"""The fewest base stations for 3-LOS cover of the ground truth, by integer programming.

An offline bound for the online planner (:mod:`gcs.landing`): the planner picks sites greedily
on a belief map that grows as the floor is explored; the oracle knows the floor and solves the
set multi-cover exactly, on the *same candidate lattice*.

Candidates j are the planner's lattice: cells of the engine's padded belief grid whose padded
indices are multiples of ``lattice_step = round(candidate_spacing / resolution)``
(:meth:`StationPlanner._lattice`), kept when, on ground truth, the centre is free, at least the
engine's site clearance (UAV separation + obstacle clearance + landing tolerance) from every
wall, and connected to the start box through cells a UAV may fly (clearance ≥ body radius +
safety distance), as the engine's ``reachable & landable`` mask has it once the floor is known.

Cells i are the free cells of the world grid, as :func:`gcs.metrics.los_counts` scores them:
``V_ij = 1`` when ``|c_i − p_j| ≤ r`` and the segment crosses no wall (``World.line_of_sight``).
With ``n_i = Σ_j V_ij`` and ``b_i = min(3, n_i)`` (a cell fewer than three candidates see is
covered as far as it can be, and counted in ``uncoverable_cells``):

    cover:        min Σ_j x_j   s.t.  Σ_j V_ij x_j ≥ b_i  ∀ i,   x_j ∈ {0, 1}

Its LP relaxation (0 ≤ x_j ≤ 1) bounds the optimum from below; HiGHS (``scipy.optimize.milp``)
reports its own dual bound and gap too.

The localisable variant: the three start-box stations (the engine's ``first_three`` at the
seed's start positions, landed where they stand) are fixed, and every further station must
range, within r and in LOS, to ≥ 3 stations that landed before it. An order exists iff the
3-bootstrap closure of the roots (repeatedly add any chosen station that sees ≥ 3 stations
already added; the result does not depend on the order) holds every chosen station. That is
not linear in x, so the oracle solves a relaxation and checks it:

    localisable:  min Σ_j x_j   s.t.  Σ_j V_ij x_j ≥ b_i − R_i  ∀ i                (cover)
                                      Σ_k A_jk x_k − 3 x_j ≥ −ρ_j  ∀ j               (support)
                                      x_u ≤ Σ_{k ∉ S} x_k          ∀ u ∈ U(S), ∀ cut S

``R_i``, ``ρ_j``: roots that see cell i or candidate j; ``A_jk``: candidates j and k see each
other. (support) says a chosen station sees ≥ 3 chosen ones: necessary, not sufficient (two
groups may support each other with no path from the roots). When the optimum S is not
localisable (closure C ≠ S, unreached U = S ∖ C), the cut says a station of U needs a station
outside S: every subset of S has its closure inside C, so it is valid for every localisable
solution. Each round's optimum is repaired greedily (add candidates that see ≥ 3 of the
closure, those extending it most first, until every station is reached and every cell has its
b_i), then pruned (stations dropped, last first, while cover and order hold); so is a greedy
cover grown from the roots alone, the planner's way on ground truth. The fewest stations of
these are an upper bound, the best dual bound of the rounds a
lower bound; ``exact`` says the two met. Cut rounds stop at CUT_ROUNDS or the time limit. If
no repair reaches full cover, ``covers`` is False; ``cover_exists`` says whether any
localisable cover exists at all: whether the closure of every candidate covers the floor
(a bay more than r from any three reachable sites has none).

The oracle ignores the planner's 3 m minimum spacing and the site-order rules of a live
deployment: it is a bound, not a plan to fly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, sparse
from scipy.optimize import Bounds, LinearConstraint, linprog, milp
from scipy.spatial import cKDTree

from sim_vehicle.world import World

from .deployment import DeploymentEngine
from .metrics import REQUIRED_VIEWS
from .scenario import Mission, mission_of

DEFAULT_TIME_LIMIT_S = 120.0  # per solve; the report says whether it was proven optimal
CUT_ROUNDS = 10  # localisable variant: relaxation re-solves with new cuts, at most
ROW_BATCH_MIN = 500  # row generation adds at least this many violated rows a round (if any)
LP_STALL = 1e-4  # relative: an LP whose value rose less over two rounds stops (a lower bound)
REPAIR_SHORTLIST = 40  # candidates whose closure gain is computed per repair step


@dataclass
class Problem:
    """The set multi-cover on ground truth: candidates, cells and who sees whom."""

    candidates: np.ndarray  # (M, 2) m
    cells: np.ndarray  # (C, 2) free cell centres, m
    sees: sparse.csr_matrix  # (C, M) V_ij
    radius: float
    roots: np.ndarray  # (3, 2) the start-box stations
    root_sees_cell: np.ndarray  # (C,) R_i
    mutual: sparse.csr_matrix  # (M, M) A_jk, zero diagonal
    root_sees_candidate: np.ndarray  # (M,) ρ_j
    lattice_step: int
    build_time_s: float = 0.0

    @property
    def need(self) -> np.ndarray:
        """b_i = min(3, n_i), the cover asked of cell i from candidates alone."""
        return np.minimum(REQUIRED_VIEWS, np.asarray(self.sees.sum(axis=1)).ravel())

    @property
    def uncoverable_cells(self) -> int:
        return int((np.asarray(self.sees.sum(axis=1)).ravel() < REQUIRED_VIEWS).sum())


@dataclass
class Solve:
    """One HiGHS solve: the objective, its proof and how long it took."""

    value: float | None  # objective of the best solution found (stations chosen)
    bound: float | None  # HiGHS's dual bound
    optimal: bool
    time_s: float
    status: str
    chosen: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    x: np.ndarray | None = None  # the solver's values
    rounds: int = 1  # of row generation
    feasible: bool = True  # for every row, not only the generated ones

    @property
    def gap(self) -> float | None:
        """(value − bound) / value, as HiGHS's mip_rel_gap."""
        if self.value is None or self.bound is None or self.value == 0:
            return None
        return max(0.0, (self.value - self.bound) / self.value)


def _pairs_in_sight(
    world: World, points: np.ndarray, targets: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """(target index, point index) of the pairs within ``radius`` in line of sight."""
    tree = cKDTree(points)
    rows, cols = [], []
    for lo in range(0, len(targets), 256):  # bounded memory: ~700 cells per candidate
        batch = targets[lo : lo + 256]
        near = tree.query_ball_point(batch, radius)
        t = np.repeat(np.arange(lo, lo + len(batch)), [len(n) for n in near])
        p = np.fromiter((k for n in near for k in n), dtype=np.intp, count=len(t))
        if len(t) == 0:
            continue
        clear = world.line_of_sight(targets[t], points[p])
        rows.append(t[clear])
        cols.append(p[clear])
    if not rows:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    return np.concatenate(rows), np.concatenate(cols)


def candidate_lattice(world: World, mission: Mission, engine: DeploymentEngine) -> np.ndarray:
    """The planner's lattice sites (M, 2) that ground truth allows (see the module docstring)."""
    belief, planner = engine.belief, engine.planner
    step = planner.lattice_step
    lattice = np.zeros(belief.shape, dtype=bool)
    lattice[::step, ::step] = True  # as StationPlanner._lattice: padded indices
    sites = belief.cell_centres(np.argwhere(lattice & belief.inside))
    # The engine's own clearances: the landable and traversable masks of its refresh.
    site_clearance = engine._site_clearance
    clearance = world.clearance(sites)
    sites = sites[clearance >= site_clearance]
    grid = world.grid()
    centres = grid.centers.reshape(-1, 2)
    flyable = (world.clearance(centres) >= engine.clearance).reshape(grid.shape)
    labels, _ = ndimage.label(flyable, structure=np.ones((3, 3), bool))
    box = np.array(mission.start_box)
    in_box = np.all((centres >= box[0]) & (centres <= box[1]), axis=1).reshape(grid.shape)
    ids = np.unique(labels[in_box & flyable])
    iy, ix = grid.cell_of(sites)
    return sites[np.isin(labels[iy, ix], ids[ids > 0])]


def build_problem(
    world: World, seed: int = 1, uavs: int | None = None, radius: float | None = None
) -> Problem:
    """The cover problem of ``world``; ``seed`` and ``uavs`` place the start-box stations as
    ``gcs simulate`` does; ``radius`` defaults to the evaluation's r_uwb (``los_range_m``)."""
    started = time.perf_counter()
    mission = mission_of(world)
    n = uavs or world.spec.uavs
    start = world.start_positions(n, np.random.default_rng(seed))
    engine = DeploymentEngine(mission, start)
    roots = start[engine.first_three]
    r = world.spec.uwb.los_range_m if radius is None else radius
    candidates = candidate_lattice(world, mission, engine)
    grid = world.grid()
    cells = grid.centers[world.free_mask(grid)]
    m, c = len(candidates), len(cells)
    j, i = _pairs_in_sight(world, cells, candidates, r)
    sees = sparse.csr_matrix((np.ones(len(i), np.int8), (i, j)), shape=(c, m))
    rj, ri = _pairs_in_sight(world, cells, roots, r)
    root_sees_cell = np.bincount(ri, minlength=c)
    a, b = _pairs_in_sight(world, candidates, candidates, r)
    off = a != b
    mutual = sparse.csr_matrix((np.ones(off.sum(), np.int8), (a[off], b[off])), shape=(m, m))
    _, rc = _pairs_in_sight(world, candidates, roots, r)
    root_sees_candidate = np.bincount(rc, minlength=m)
    del rj
    return Problem(
        candidates, cells, sees, r, roots, root_sees_cell, mutual, root_sees_candidate,
        engine.planner.lattice_step, time.perf_counter() - started,
    )  # fmt: skip


def _solve(
    rows: sparse.csr_matrix, lb: np.ndarray, m: int, integral: bool, time_limit: float
) -> Solve:
    """min Σ x s.t. ``rows x ≥ lb``, 0 ≤ x ≤ 1 (binary if ``integral``), by HiGHS: the MILP
    through ``scipy.optimize.milp``, the LP through ``linprog``'s dual simplex (on these
    dense rows several times faster than milp's LP path)."""
    started = time.perf_counter()
    limit = max(1.0, time_limit)
    if not integral:
        res = linprog(
            np.ones(m), A_ub=-rows if rows.shape[0] else None,
            b_ub=-lb if rows.shape[0] else None, bounds=(0, 1), method="highs-ds",
            options={"time_limit": limit},
        )  # fmt: skip
        elapsed = time.perf_counter() - started
        if res.x is None:
            return Solve(None, None, False, elapsed, res.message)
        value = float(res.fun)
        return Solve(value, value, res.status == 0, elapsed, res.message, x=res.x)
    constraints = [LinearConstraint(rows, lb, np.inf)] if rows.shape[0] else []
    res = milp(
        np.ones(m),
        constraints=constraints,
        integrality=np.ones(m),
        bounds=Bounds(0, 1),
        options={"time_limit": limit},
    )
    elapsed = time.perf_counter() - started
    if res.x is None:
        return Solve(None, None, False, elapsed, res.message)
    bound = getattr(res, "mip_dual_bound", None)
    if bound is None or not np.isfinite(bound):
        bound = None
    chosen = np.nonzero(res.x > 0.5)[0]
    return Solve(float(len(chosen)), bound, res.status == 0, elapsed, res.message, chosen, res.x)


def solve_lazy(
    rows: sparse.csr_matrix,
    lb: np.ndarray,
    active: np.ndarray,
    integral: bool,
    time_limit: float,
) -> tuple[Solve, np.ndarray]:
    """min Σ x s.t. ``rows x ≥ lb``, solved on the ``active`` rows and grown by row generation.

    Each round solves on the active rows, then adds the rows the solution violates, until it
    violates none: the solution is then feasible for all rows, and optimal for them when the
    last round's solve was. Fewer rows only lower the optimum, so every round's value (LP) or
    dual bound (MILP) bounds the full problem from below. The floor's cells far outnumber the
    binding ones: the paper floor's 6 M non-zeros at once take HiGHS minutes for the LP alone.

    The LP stops early once its value has stalled (LP_STALL over two rounds): the last rounds
    add a handful of rows each and move the value by < 1e-4; ``feasible`` then says False and
    the value is still a valid lower bound.
    """
    m = rows.shape[1]
    active = active.copy()
    deadline = time.perf_counter() + time_limit
    spent, rounds = 0.0, 0
    history: list[float] = []
    tolerance = 1e-6 if integral else 1e-5  # the LP's own feasibility tolerance is ~1e-7
    while True:
        rounds += 1
        solve = _solve(rows[active], lb[active], m, integral, deadline - time.perf_counter())
        spent += solve.time_s
        if solve.x is None:
            solve.time_s, solve.rounds = spent, rounds
            return solve, active
        history.append(solve.value)
        violated = (rows @ solve.x < lb - tolerance) & ~active
        stalled = (
            not integral
            and len(history) >= 3
            and history[-1] - history[-3] <= LP_STALL * max(1.0, history[-1])
        )
        if not violated.any() or stalled or time.perf_counter() >= deadline:
            solve.time_s, solve.rounds = spent, rounds
            solve.feasible = not violated.any()
            solve.optimal = solve.optimal and solve.feasible
            return solve, active
        # A fractional solution violates thousands of rows at once, most of them implied by
        # the worst: take the worst ones, a quarter of those active at most.
        worst = np.nonzero(violated)[0]
        batch = max(ROW_BATCH_MIN, int(active.sum()) // 4)
        if len(worst) > batch:
            slack = (rows[worst] @ solve.x) - lb[worst]
            worst = worst[np.argsort(slack, kind="stable")[:batch]]
        active[worst] = True


def initial_rows(problem: Problem) -> np.ndarray:
    """Cover rows to start row generation with: a 2 m sub-grid of cells and the hardest ones."""
    seen = np.asarray(problem.sees.sum(axis=1)).ravel()
    cell = np.floor(problem.cells / 2.0).astype(np.int64)
    first = np.unique(cell[:, 0] * 1_000_003 + cell[:, 1], return_index=True)[1]
    active = np.zeros(len(problem.cells), dtype=bool)
    active[first] = True
    active[np.argsort(seen, kind="stable")[: max(1, len(seen) // 50)]] = True
    return active


def solve_cover(problem: Problem, time_limit: float = DEFAULT_TIME_LIMIT_S) -> tuple[Solve, Solve]:
    """The cover MILP and its LP relaxation, each by row generation.

    The MILP starts from the rows the LP ended with (those that bind). Its lower bound is the
    better of HiGHS's dual bound and the LP's value (both bound the full problem); a cover
    that meets ⌈bound⌉ is proven optimal whatever HiGHS's own bound on fewer rows said.
    """
    rows, lb = problem.sees.astype(np.float64).tocsr(), problem.need.astype(float)
    lp, lp_rows = solve_lazy(rows, lb, initial_rows(problem), False, time_limit)
    cover, _ = solve_lazy(rows, lb, lp_rows, True, time_limit)
    if cover.value is not None and not cover.feasible:  # out of time: make it a cover
        filled = _fill(problem, cover.chosen, problem.need)
        cover.chosen = np.array(_prune(problem, filled.tolist(), problem.need, False), np.intp)
        cover.value = float(len(cover.chosen))
        cover.feasible = True
    bounds = [b for b in (cover.bound, lp.value) if b is not None]
    cover.bound = max(bounds) if bounds else None
    if cover.value is not None and cover.bound is not None:
        cover.optimal = cover.optimal or cover.value <= math.ceil(cover.bound - 1e-6)
    return cover, lp


def _fill(problem: Problem, chosen: np.ndarray, need: np.ndarray) -> np.ndarray:
    """Greedily add candidates until every cell has its ``need``: most missing views first."""
    chosen = np.asarray(chosen, dtype=np.intp)
    short = need - cover_counts(problem, chosen)
    while (short > 0).any():
        gain = problem.sees.T @ (short > 0).astype(np.int32)
        gain[chosen] = 0
        if gain.max() <= 0:
            break
        chosen = np.r_[chosen, int(np.argmax(gain))]
        short = need - cover_counts(problem, chosen)
    return chosen


def closure(problem: Problem, chosen: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """The 3-bootstrap closure of the roots within ``chosen`` candidates.

    Returns a mask over candidates (reached) and one landing order: level by level, each
    station sees ≥ 3 roots or stations of earlier levels.
    """
    m = len(problem.candidates)
    member = np.zeros(m, dtype=bool)
    member[chosen] = True
    reached = np.zeros(m, dtype=bool)
    order: list[int] = []
    while True:
        support = problem.mutual @ reached.astype(np.int32) + problem.root_sees_candidate
        new = member & ~reached & (support >= REQUIRED_VIEWS)
        if not new.any():
            return reached, order
        order.extend(np.nonzero(new)[0].tolist())
        reached |= new


@dataclass
class Localisable:
    """The localisable variant's bounds; station counts include the three roots."""

    lower_bound: float | None  # the relaxations' best dual bound, roots included
    relaxation_stations: int | None  # the last relaxation optimum, roots included
    lp_bound: float | None  # LP of the first relaxation (no cuts), roots included
    stations: np.ndarray  # (K, 2) the best repaired solution, in a localisable landing order
    covers: bool  # the stations give every cell its b_i
    cover_exists: bool  # the closure of every candidate does (see the module docstring)
    cut_rounds: int
    repaired: int  # candidates the repair added to that solution's relaxation optimum
    proven: bool  # the last relaxation was solved to optimality
    time_s: float

    @property
    def upper(self) -> int:
        """Stations of the best localisable solution, the three roots included."""
        return len(self.stations)

    @property
    def exact(self) -> bool:
        """The solution meets the lower bound: it is the localisable optimum."""
        return (
            self.covers
            and self.lower_bound is not None
            and self.upper <= math.ceil(self.lower_bound - 1e-6)
        )


def solve_localisable(
    problem: Problem, time_limit: float = DEFAULT_TIME_LIMIT_S, cut_rounds: int = CUT_ROUNDS
) -> Localisable:
    """The localisable variant: relaxation, cuts, repair (see the module docstring).

    Every round's optimum is repaired, the fewest stations kept; the dual bounds only rise as
    cuts are added, the best one is kept.
    """
    started = time.perf_counter()
    deadline = started + time_limit
    m = len(problem.candidates)
    roots = len(problem.roots)
    need = np.minimum(
        REQUIRED_VIEWS, np.asarray(problem.sees.sum(axis=1)).ravel() + problem.root_sees_cell
    )
    base = (
        sparse.vstack(
            [problem.sees, problem.mutual - REQUIRED_VIEWS * sparse.identity(m, format="csr")]
        )
        .tocsr()
        .astype(np.float64)
    )
    base_lb = np.r_[need - problem.root_sees_cell, -problem.root_sees_candidate].astype(float)
    # Support rows start inactive: only chosen stations short of support violate theirs.
    active = np.r_[initial_rows(problem), np.zeros(m, dtype=bool)]
    lp, active = solve_lazy(base, base_lb, active, False, time_limit)
    cuts: list[sparse.csr_matrix] = []
    rounds = 0
    best: tuple[np.ndarray, list[int], int] | None = None
    lower: float | None = None if lp.value is None else lp.value + roots
    relaxed_count: int | None = None
    proven = False
    while True:
        rows = sparse.vstack([base, *cuts]).tocsr() if cuts else base
        lb = np.r_[base_lb, np.zeros(rows.shape[0] - base.shape[0])]
        mask = np.r_[active, np.ones(rows.shape[0] - base.shape[0], dtype=bool)]
        relaxed, grown = solve_lazy(rows, lb, mask, True, deadline - time.perf_counter())
        active = grown[: base.shape[0]]
        if relaxed.value is None:
            break
        relaxed_count, proven = int(relaxed.value) + roots, relaxed.optimal
        if relaxed.bound is not None:
            lower = max(lower or 0.0, relaxed.bound + roots)
        repaired = _repair(problem, relaxed.chosen, need)
        repaired = (repaired[0], _prune(problem, repaired[1], need, True), repaired[2])
        if best is None or _rank(problem, repaired[1], need) < _rank(problem, best[1], need):
            best = repaired
        reached, _ = closure(problem, relaxed.chosen)
        unreached = relaxed.chosen[~reached[relaxed.chosen]]
        if len(unreached) == 0 or rounds >= cut_rounds or time.perf_counter() >= deadline:
            break
        # x_u ≤ Σ_{k ∉ S} x_k, written as Σ_{k ∉ S} x_k − x_u ≥ 0.
        outside = np.ones(m, dtype=bool)
        outside[relaxed.chosen] = False
        cols = np.nonzero(outside)[0]
        for u in unreached:
            data = np.r_[np.ones(len(cols)), -1.0]
            cuts.append(
                sparse.csr_matrix((data, (np.zeros(len(data), int), np.r_[cols, u])), (1, m))
            )
        rounds += 1
    # The planner's way on ground truth (greedy, localisable by construction): often fewer.
    greedy = _prune(problem, _repair(problem, np.zeros(0, dtype=np.intp), need)[1], need, True)
    if best is None or _rank(problem, greedy, need) < _rank(problem, best[1], need):
        best = (np.array(greedy, dtype=np.intp), greedy, len(greedy))
    _, order, added = best
    counts = cover_counts(problem, np.array(order, dtype=np.intp), with_roots=True)
    everything = np.nonzero(closure(problem, np.arange(m))[0])[0]
    exists = bool((cover_counts(problem, everything, with_roots=True) >= need).all())
    return Localisable(
        lower_bound=lower,
        relaxation_stations=relaxed_count,
        lp_bound=None if lp.value is None else lp.value + roots,
        stations=np.vstack([problem.roots, problem.candidates[order]]),
        covers=bool((counts >= need).all()),
        cover_exists=exists,
        cut_rounds=rounds,
        repaired=added,
        proven=proven,
        time_s=time.perf_counter() - started,
    )


def _repair(
    problem: Problem, chosen: np.ndarray, need: np.ndarray
) -> tuple[np.ndarray, list[int], int]:
    """Add candidates until every chosen one is reached from the roots and every cell has its
    ``need`` (roots included); returns the stations, a landing order and how many were added.

    Each step adds a candidate that sees ≥ 3 reached stations (so it is reached itself): while
    some chosen ones are unreached, the one of the REPAIR_SHORTLIST seeing the most unreached
    whose addition reaches the most; then, while cover is short, the one adding most views.
    """
    chosen = np.asarray(chosen, dtype=np.intp)
    added = 0
    while True:
        reached, order = closure(problem, chosen)
        unreached = np.zeros(len(problem.candidates), dtype=bool)
        unreached[chosen] = True
        unreached &= ~reached
        short = need - cover_counts(problem, chosen[reached[chosen]], with_roots=True)
        if not unreached.any() and not (short > 0).any():
            return chosen, order, added
        support = problem.mutual @ reached.astype(np.int32) + problem.root_sees_candidate
        addable = (support >= REQUIRED_VIEWS) & ~reached
        addable[chosen] = False
        if unreached.any() and addable.any():
            pull = problem.mutual @ unreached.astype(np.int32)
            shortlist = np.nonzero(addable)[0]
            shortlist = shortlist[np.argsort(-pull[shortlist], kind="stable")][:REPAIR_SHORTLIST]
            gains = [int(closure(problem, np.r_[chosen, k])[0].sum()) for k in shortlist]
            pick = int(shortlist[int(np.argmax(gains))])
        else:
            helps = problem.sees.T @ (short > 0).astype(np.int32)
            gain = np.where(addable, helps, 0)
            if gain.max(initial=0) <= 0:
                # The sites that would help are not reachable yet: step towards them.
                toward = np.where(addable, problem.mutual @ (helps > 0).astype(np.int32), 0)
                if toward.max(initial=0) <= 0:
                    return chosen[reached[chosen]], order, added  # the report shows cover
                gain = toward
            pick = int(np.argmax(gain))
        chosen = np.r_[chosen, pick]
        added += 1


def _rank(problem: Problem, order: list[int], need: np.ndarray) -> tuple[bool, int]:
    """Sort key of localisable solutions: full cover first, then fewer stations."""
    counts = cover_counts(problem, np.array(order, dtype=np.intp), with_roots=True)
    return (not bool((counts >= need).all()), len(order))


def _prune(problem: Problem, order: list[int], need: np.ndarray, localisable: bool) -> list[int]:
    """Drop stations, last-placed first, while cover (and, if asked, localisability) holds:
    repair and greedy fill leave stations that later ones made redundant."""
    keep = list(order)
    for k in reversed(list(order)):
        trial = np.array([j for j in keep if j != k], dtype=np.intp)
        if not (cover_counts(problem, trial, with_roots=localisable) >= need).all():
            continue
        if not localisable:
            keep = trial.tolist()
            continue
        reached, new_order = closure(problem, trial)
        if int(reached.sum()) == len(trial):
            keep = new_order
    return keep


def cover_counts(problem: Problem, chosen: np.ndarray, with_roots: bool = False) -> np.ndarray:
    """Per free cell, the chosen candidates (and roots) that see it."""
    x = np.zeros(len(problem.candidates), dtype=np.int32)
    x[chosen] = 1
    counts = problem.sees @ x
    return counts + problem.root_sees_cell if with_roots else counts
