"""The ground station's belief of the floor, learnt only from what the UAVs report.

The floor is unknown: all the ground station is told is the outline of the area. Each UAV's
OBSTACLE_DISTANCE scan (sectors of 5° clockwise from north, ranges in m) teaches it which cells
are free and which hold an obstacle:

* a cell whose centre lies closer to the sensor than the range reported by its sector *and* by
  both neighbouring sectors is **known free** (the neighbours make it conservative at door jambs
  and corners, where a 5° sector straddles an edge);
* the cell holding a reported hit point is **occupied**.

Coarse scans (ArduPilot's 45° proximity sectors, resampled by ``gcs.scans``) free their wedges
the same way but mark no hits: the sector's obstacle is somewhere on a 45° arc, not at any one
bearing, so the wall's cells stay unknown. With no surface drawn, a cell the range ends in may
hold the wall in its far part: sight crosses such a cell only on its fine cells that were in
range (a cell is open *whole* once all of it was, or a localized scan freed it).

Both flags are sticky: the fire may move obstacles, but a static map is what the paper assumes.
A cell can be both (its centre is free but a wall passes through it): it is a place that needs
cover but that no line of sight passes *through*.

All arrays are padded by ``pad`` cells on every side (outside the area, so blocked), which lets
the visibility stencils run over any cell of the floor without bounds checks.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from scipy.ndimage import binary_dilation, label
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim_vehicle.world import Grid

from . import kernels
from .visibility import DiscStencil

FINE_FACTOR = 10  # surface raster cells per grid cell (0.05 m on the 0.5 m grid)
SURFACE_JOIN_M = 0.6  # join hits of neighbouring sectors closer than this: one surface
SCANNED_CLOSE_M = 1.0  # an unknown boundary scanned from this close is as known as it gets
# An unknown pocket no larger than this, enclosed by known cells, hides nothing a UAV could
# enter (its clearance disc is 0.9 m wide) or a station needs: it draws no explorer. Coarse
# proximity sectors leave such pockets inside pillars they swept past, which explorers then
# circled for the rest of a run.
ENCLOSED_POCKET_M2 = 1.0

_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])


class BeliefMap:
    """Known-free, occupied and coverage grids over the floor, padded by ``pad`` cells."""

    def __init__(
        self,
        grid: Grid,
        area: list[tuple[float, float]],
        pad: int,
        sensor_max_range_m: float,
        sectors: int,
        wall_distance_cap_m: float = 2.0,
    ) -> None:
        """``wall_distance_cap_m``: :meth:`wall_distance` reports at most this (≥ this cap)."""
        self.grid = grid
        self.pad = pad
        ny, nx = grid.shape
        self.shape = (ny + 2 * pad, nx + 2 * pad)
        self.resolution = grid.resolution
        self.origin = (
            grid.origin[0] - pad * grid.resolution,
            grid.origin[1] - pad * grid.resolution,
        )
        self._origin_xy = np.array(self.origin)
        self._cell_frame = (
            float(self.origin[1]), float(self.origin[0]), float(self.resolution),
            int(self.shape[0] - 1), int(self.shape[1] - 1),
        )  # fmt: skip
        centres = self.centres()
        self.inside = shapely.contains_xy(shapely.Polygon(area), centres[..., 0], centres[..., 1])
        self.free = np.zeros(self.shape, dtype=bool)
        self.occupied = np.zeros(self.shape, dtype=bool)
        self.coverage = np.zeros(self.shape)  # γ of eq. 6
        self.sectors = sectors
        self.max_range = sensor_max_range_m
        self.scan_stencil = DiscStencil(sensor_max_range_m, grid.resolution)
        self.scanned_close = np.zeros(self.shape, dtype=bool)  # a scan was taken close by
        self._close_stencil = DiscStencil(SCANNED_CLOSE_M, grid.resolution).offsets
        reach = math.ceil(SCANNED_CLOSE_M / grid.resolution)
        dy, dx = np.mgrid[-reach : reach + 1, -reach : reach + 1]
        within = np.hypot(dy, dx) * grid.resolution <= SCANNED_CLOSE_M  # as an EDT would judge
        self._close_reach = np.stack([dy[within], dx[within]], axis=1).astype(np.int64)
        self.fine = FINE_FACTOR
        self.surface = np.zeros((self.shape[0] * FINE_FACTOR, self.shape[1] * FINE_FACTOR), bool)
        # Coarse scans draw no surfaces: a free cell is open to sight as a whole only when all
        # of it was in range (``whole``), else only its fine cells that were (``open_fine``).
        # Localized scans make every cell they free whole.
        self.whole = np.zeros(self.shape, dtype=bool)
        self.open_fine = np.zeros_like(self.surface)
        self.version = 0  # bumped whenever free/occupied change
        # Wall distance (in raster cells, capped), kept up to date as surfaces are marked.
        self._wall_step = 2  # fine cells per wall-distance raster cell
        self._wall_cell = FINE_FACTOR // self._wall_step  # wall-distance raster cells per cell
        self._wall_cap = math.ceil(wall_distance_cap_m * self._wall_cell / grid.resolution)
        self._wall_cells = kernels.wall_distance_at_centres(
            self.surface, ~self.inside, self._wall_step, self._wall_cell, self._wall_cap
        )  # the outline's, to begin with; scans bring walls closer (mark_scans)
        self._solid: tuple[int, np.ndarray, np.ndarray] | None = None  # per map version

    # ----- geometry --------------------------------------------------------------------------
    def centres(self) -> np.ndarray:
        ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)

    def cells_of(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) padded [iy, ix] of points (N, 2), clipped into the array."""
        # Called thousands of times a run on a few points: one compiled call.
        return kernels.cells_of(
            np.ascontiguousarray(points, dtype=float).reshape(-1, 2), *self._cell_frame
        )

    def cell_centres(self, cells: np.ndarray) -> np.ndarray:
        """(..., 2) x, y of the centres of padded cells (..., 2) [iy, ix]."""
        return (np.asarray(cells)[..., ::-1] + 0.5) * self.resolution + self._origin_xy

    def interior(self, array: np.ndarray) -> np.ndarray:
        """The unpadded view (ny, nx) of a padded array."""
        p = self.pad
        return array[p : array.shape[0] - p, p : array.shape[1] - p]

    # ----- derived grids ---------------------------------------------------------------------
    @property
    def known_free(self) -> np.ndarray:
        """Cells whose centre is known to be free space inside the area."""
        return self.free & self.inside

    @property
    def opaque(self) -> np.ndarray:
        """Cells that no line of sight may pass through: occupied, unknown or outside."""
        return self.occupied | ~self.known_free

    @property
    def unknown(self) -> np.ndarray:
        return self.inside & ~self.free & ~self.occupied

    def traversable(self, clearance_m: float, wall_distance: np.ndarray) -> np.ndarray:
        """Known-free cells whose centre is at least ``clearance_m`` from every sensed surface.

        ``wall_distance`` is :meth:`wall_distance`, computed once by the caller.
        """
        return self.known_free & ~self.occupied & (wall_distance >= clearance_m)

    def wall_distance(self) -> np.ndarray:
        """Distance (m) from each cell centre to the nearest sensed surface or the outline,
        capped at ``wall_distance_cap_m``.

        From the fine surface raster (at 2 fine cells), not from occupied cells: a 1.4 m door
        is 0.7 m from each jamb, which whole cells would round away. Kept up to date as scans
        mark surfaces.
        """
        return self._wall_cells * (self.resolution / self._wall_cell)

    def frontier(self, traversable: np.ndarray) -> np.ndarray:
        """Traversable cells from which a boundary with unknown space can be scanned up close.

        The boundary may lie in a gap too narrow to fly: scanning from within SCANNED_CLOSE_M of
        it is what resolves it. Once a UAV has scanned from that close, whatever is still
        unknown there cannot be seen (inside a wall, a slot) and stops drawing UAVs; a boundary
        with no traversable cell that close can never be reached and draws none.
        """
        boundary = self.known_free & ~self.occupied & ~self.scanned_close  # next to unknown?
        return kernels.frontier(self._open_unknown(), boundary, traversable, self._close_reach)

    def _open_unknown(self) -> np.ndarray:
        """Unknown cells less the small pockets enclosed by known ones (ENCLOSED_POCKET_M2)."""
        unknown = self.unknown
        pockets, count = label(unknown, structure=np.ones((3, 3), dtype=bool))
        if count == 0:
            return unknown
        sizes = np.bincount(pockets.ravel(), minlength=count + 1)
        # A pocket touching the outside (or the grid's edge: border_value) is not enclosed.
        touching = binary_dilation(~self.inside, structure=np.ones((3, 3)), border_value=1)
        open_ids = np.unique(pockets[touching])
        small = sizes * self.resolution**2 <= ENCLOSED_POCKET_M2
        small[0] = False
        small[open_ids] = False
        return unknown & ~small[pockets]

    # ----- saving and restoring (gcs run --resume) --------------------------------------------
    STATE_ARRAYS = (
        "free", "occupied", "coverage", "scanned_close", "surface", "whole", "open_fine",
        "_wall_cells",
    )  # fmt: skip

    def state(self) -> dict[str, np.ndarray]:
        """Copies of every array the map learnt from scans: what :meth:`restore` takes back."""
        return {name: getattr(self, name).copy() for name in self.STATE_ARRAYS}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Take back what :meth:`state` saved (of a map over the same grid and outline).

        Raises ValueError for a missing array or one of another shape or kind.
        """
        for name in self.STATE_ARRAYS:
            if name not in state:
                raise ValueError(f"belief state: no array {name!r}")
            mine, theirs = getattr(self, name), np.asarray(state[name])
            if theirs.shape != mine.shape or theirs.dtype.kind != mine.dtype.kind:
                raise ValueError(
                    f"belief state: {name!r} is {theirs.dtype}{list(theirs.shape)}, "
                    f"this map's is {mine.dtype}{list(mine.shape)} (another scenario or grid?)"
                )
        for name in self.STATE_ARRAYS:  # in place: others may hold these arrays
            getattr(self, name)[...] = state[name]
        self.version += 1  # every derived grid (paths, sight) is built again
        self._solid = None

    # ----- learning from scans ---------------------------------------------------------------
    def integrate_scans(
        self, positions: np.ndarray, ranges: np.ndarray, localized: np.ndarray | None = None
    ) -> None:
        """Learn from scans (M, sectors) in m taken at ``positions`` (M, 2).

        A range ≥ the sensor's maximum means nothing was seen in that sector. Where
        ``localized[m]`` is False (a coarse proximity scan, ``gcs.scans``) the ranges free
        space but mark no hit: the obstacle lies somewhere on the source wedge's arc, so its
        cells stay unknown (opaque, not traversable) rather than become a phantom wall. With
        no surface to stop them, sight lines cross only what was in range: the free cells
        the scan's range ends in are open to sight only on their fine cells within range.
        """
        positions = np.ascontiguousarray(positions, dtype=float).reshape(-1, 2)
        ranges = np.ascontiguousarray(ranges, dtype=float).reshape(len(positions), self.sectors)
        if len(positions) == 0:
            return
        if localized is None:
            localized = np.ones(len(positions), dtype=np.bool_)
        localized = np.ascontiguousarray(localized, dtype=np.bool_).reshape(len(positions))
        changes = kernels.mark_scans(
            self.free,
            self.whole,
            self.inside,
            self.occupied,
            self.surface,
            self.open_fine,
            self.origin[0],
            self.origin[1],
            self.resolution,
            self.fine,
            positions,
            ranges,
            localized,
            self.max_range,
            self.scan_stencil.offsets.astype(np.int64),
            SURFACE_JOIN_M,
            self._wall_cells,
            self._wall_step,
            self._wall_cell,
            self._wall_cap,
        )
        self.note_scan_positions(positions)
        if changes:
            self.version += 1

    def note_scan_positions(self, positions: np.ndarray) -> None:
        """Record that scans were taken here, even those not mapped again (see frontier)."""
        cells = self.cells_of(positions)
        rows = cells[:, 0:1] + self._close_stencil[None, :, 0]
        cols = cells[:, 1:2] + self._close_stencil[None, :, 1]
        # A scan near (or, from a drifted or lost vehicle, beyond) the grid's edge: its
        # stencil must neither raise past the far edge nor wrap around from the near one.
        height, width = self.scanned_close.shape
        inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
        self.scanned_close[rows[inside], cols[inside]] = True

    def solid(self) -> np.ndarray:
        """Fine raster that sight cannot cross: sensed surfaces, unknown space, the outside.

        Unknown space covers the inside of blocks and whatever the UAVs have not looked at.
        A snapshot: :meth:`snapshot_sight` takes a new one (the planner does, before planning),
        so every sight line of a plan is judged on the same map.
        """
        if self._solid is None:
            self.snapshot_sight()
        return self._solid[1]

    def snapshot_sight(self) -> None:
        """Freeze the current map for line-of-sight queries."""
        if self._solid is None or self._solid[0] != self.version:
            blocked = self.unknown | ~self.inside
            # Free cells a coarse scan saw only part of: open only where it saw (open_fine).
            partial = self.free & ~self.whole
            if partial.any():
                blocked = blocked | partial
            coarse = np.repeat(np.repeat(blocked, self.fine, axis=0), self.fine, axis=1)
            if partial.any():
                coarse &= ~self.open_fine
            solid = self.surface | coarse
            # Chessboard distance (fine cells) to solid: a safe step for marching sight lines.
            self._solid = (self.version, solid, kernels.chessboard_distance(solid))

    def sight_clearance(self) -> np.ndarray:
        """Chessboard distance (fine cells) to the solid raster of the sight snapshot."""
        self.solid()
        return self._solid[2]

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """True where the segment a→b (M, 2 each) crosses no solid cell of the fine raster.

        Sphere tracing: from each point the chessboard distance to the nearest solid cell is
        a step that cannot jump over one, so open floor is crossed in a few strides.
        """
        a = np.ascontiguousarray(a, dtype=float).reshape(-1, 2)
        b = np.ascontiguousarray(np.broadcast_to(np.asarray(b, float).reshape(-1, 2), a.shape))
        fine_res = self.resolution / self.fine
        return kernels.sight_lines(
            self.sight_clearance(), self.origin[0], self.origin[1], fine_res, a, b
        )

    def farthest_in_sight(self, a: np.ndarray, ahead: np.ndarray) -> np.ndarray:
        """Index (N,) of the farthest of each row's points ``ahead`` (N, K, 2) in line of sight
        from a[n] (N, 2), 0 if none is."""
        return kernels.farthest_in_sight(
            self.sight_clearance(), self.origin[0], self.origin[1], self.resolution / self.fine,
            np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(ahead, dtype=float),
        )  # fmt: skip

    def descent_waypoints(
        self, fields: np.ndarray, layers: np.ndarray, positions: np.ndarray, steps: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Where to aim (N, 2) to follow distance fields down, and the path distance (N,).

        Each position descends ``steps`` cells of its field ``fields[layers[n]]`` (see
        :func:`descend`) and aims at the farthest cell of that trail in sight, else the first:
        aiming past a corner would press the UAV into the wall. The path distance is the
        field's value where the UAV is, else the waypoint's plus the leg to it.
        """
        positions = np.ascontiguousarray(positions, dtype=float).reshape(-1, 2)
        return kernels.descent_waypoints(
            fields, np.ascontiguousarray(layers, dtype=np.int64),
            self.cells_of(positions).astype(np.int64), positions, steps, _NEIGHBOURS,
            self.sight_clearance(), self.origin[0], self.origin[1], self.resolution / self.fine,
            self.resolution,
        )  # fmt: skip

    def coverable(self) -> np.ndarray:
        """Known-free cells whose centre is outside the solid raster: sight can reach them."""
        solid = self.solid()
        c = self.centres()
        fine_res = self.resolution / self.fine
        ix = np.clip(
            ((c[..., 0] - self.origin[0]) / fine_res).astype(np.intp), 0, solid.shape[1] - 1
        )
        iy = np.clip(
            ((c[..., 1] - self.origin[1]) / fine_res).astype(np.intp), 0, solid.shape[0] - 1
        )
        return self.known_free & ~solid[iy, ix]


class PathGraph:
    """The 8-connected graph of passable cells, for geodesic distances and shortest paths.

    Built once per map refresh and queried several times: distance fields from a set of source
    cells, and geodesic Voronoi allocation of targets to UAVs (eq. 12's nearest point, one per
    UAV). Diagonal moves between two blocked cells are not allowed.
    """

    def __init__(
        self, passable: np.ndarray, resolution: float, cost: np.ndarray | None = None
    ) -> None:
        """``cost`` (optional, ≥ 1 per cell) scales the length of the moves into and out of it."""
        self.shape = passable.shape
        self.passable = passable
        flat = np.flatnonzero(passable)
        self.cells = flat
        node_of = np.full(passable.size, -1, dtype=np.intp)
        node_of[flat] = np.arange(flat.size)
        self.node_of = node_of
        unit_cost = np.ones(self.shape) if cost is None else np.asarray(cost, dtype=float)
        indptr, indices, lengths = kernels.grid_graph(
            np.ascontiguousarray(passable), node_of.reshape(self.shape), unit_cost, resolution
        )
        # Both directions stored, so dijkstra runs directed and does not symmetrise it per call.
        self.graph = csr_matrix((lengths, indices, indptr), shape=(flat.size, flat.size))
        self._csr = (indptr, indices, lengths)  # as the kernels take them

    def nodes_at(self, cells: np.ndarray) -> np.ndarray:
        """Graph node of each cell (N, 2), or of its nearest passable cell: UAVs hugging a wall
        still get a path. −1 where there is none."""
        nearest = kernels.nearest_true(
            self.passable, np.ascontiguousarray(cells, dtype=np.int64).reshape(-1, 2)
        )
        nodes = np.full(len(nearest), -1, dtype=np.intp)
        found = nearest[:, 0] >= 0
        nodes[found] = self.node_of[nearest[found, 0] * self.shape[1] + nearest[found, 1]]
        return nodes

    def distance(self, sources: np.ndarray, limit: float = np.inf) -> np.ndarray:
        """Geodesic distance (m) from the nearest True cell of ``sources``; inf if unreachable
        or farther than ``limit``."""
        src = self.node_of[np.flatnonzero(sources.ravel() & self.passable.ravel())]
        out = np.full(int(np.prod(self.shape)), np.inf)
        if src.size:
            out[self.cells] = kernels.distance_field(*self._csr, src.astype(np.int64), limit)
        return out.reshape(self.shape)

    def distances_from(self, cells: np.ndarray) -> np.ndarray:
        """One geodesic distance field (K, H, W) from each cell (K, 2); inf throughout for a
        cell that is not passable. The kernel releases the GIL: a worker thread can trace
        fields while the law ticks on."""
        cells = np.asarray(cells, dtype=np.intp).reshape(-1, 2)
        nodes = self.node_of[cells[:, 0] * self.shape[1] + cells[:, 1]].astype(np.int64)
        out = np.full((len(cells), int(np.prod(self.shape))), np.inf)
        if len(cells):
            out[:, self.cells] = kernels.distance_fields(*self._csr, nodes, np.inf)
        return out.reshape(len(cells), *self.shape)

    def allocate(
        self, origins: np.ndarray, targets: np.ndarray
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """Each origin's nearest target among those nearer to it than to any other origin.

        ``origins`` (U, 2) padded cells; ``targets`` a bool grid. Returns the chosen target's
        geodesic distance (U,) (inf where the origin's Voronoi cell holds no target) and for
        each origin its path as (L, 2) cells from the origin to the target (empty if none).
        """
        u = len(origins)
        dist_out = np.full(u, np.inf)
        paths: list[np.ndarray] = [np.zeros((0, 2), dtype=np.intp)] * u
        if u == 0 or self.cells.size == 0:
            return dist_out, paths
        start = self.nodes_at(origins)
        valid = start >= 0
        if not valid.any():
            return dist_out, paths
        unique_start = np.unique(start[valid])
        dist, pred, source = dijkstra(
            self.graph,
            directed=True,
            indices=unique_start,
            min_only=True,
            return_predecessors=True,
        )
        target_nodes = self.node_of[np.flatnonzero(targets.ravel() & self.passable.ravel())]
        target_nodes = target_nodes[np.isfinite(dist[target_nodes])]
        if target_nodes.size == 0:
            return dist_out, paths
        owner = source[target_nodes]
        order = np.lexsort((dist[target_nodes], owner))
        owner_sorted = owner[order]
        firsts = np.r_[True, owner_sorted[1:] != owner_sorted[:-1]]
        best_of = dict(
            zip(owner_sorted[firsts].tolist(), target_nodes[order][firsts].tolist(), strict=True)
        )
        w = self.shape[1]
        served = np.array([k for k in np.nonzero(valid)[0] if int(start[k]) in best_of])
        if served.size == 0:
            return dist_out, paths
        ends = np.array([best_of[int(start[k])] for k in served], dtype=np.int64)
        chains, bounds = kernels.trace_back(pred.astype(np.int64), ends)
        flat = self.cells[chains]
        cells = np.stack([flat // w, flat % w], axis=1)
        for k, lo, hi in zip(served.tolist(), bounds[:-1], bounds[1:], strict=True):
            paths[k] = cells[lo:hi]
        dist_out[served] = dist[ends]
        return dist_out, paths


def descend(fields: np.ndarray, layers: np.ndarray, cells: np.ndarray, steps: int) -> np.ndarray:
    """The cells (N, steps + 1, 2) of a ``steps``-cell steepest descent from ``cells`` (N, 2).

    ``fields`` is a stack (F, H, W) of distance fields and ``layers`` (N,) names each row's.
    Each step moves to the lowest of the 8 neighbours if it is lower than the cell (the first
    such neighbour on a tie), else stays. Cells must lie at least ``steps`` cells inside the
    grid (the belief map's padding).
    """
    return kernels.descend(
        fields, np.ascontiguousarray(layers, dtype=np.int64),
        np.ascontiguousarray(cells, dtype=np.int64), steps, _NEIGHBOURS,
    )  # fmt: skip
