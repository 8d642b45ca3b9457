"""Compiled inner loops of the ground station's belief map (numba, cached on disk).

Each kernel is a pure function of arrays, the loop form of an operation whose vectorised numpy
form would allocate (rays × samples) or (scans × cells) temporaries on every call. The callers
in :mod:`gcs.belief` document what they compute; these only say how.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def _least_of_three(ranges: np.ndarray, m: int, rx: float, ry: float, inc: float) -> float:
    """The least range of the sector of bearing atan2(rx, ry) and of both its neighbours (NaN
    if one of them is unknown)."""
    sectors = ranges.shape[1]
    k = round(math.atan2(rx, ry) / inc) % sectors
    r0, r1, r2 = ranges[m, k], ranges[m, (k + 1) % sectors], ranges[m, (k - 1) % sectors]
    if math.isnan(r0) or math.isnan(r1) or math.isnan(r2):
        return math.nan
    return min(r0, r1, r2)


@njit(cache=True)
def mark_scans(
    free: np.ndarray,
    whole: np.ndarray,
    inside: np.ndarray,
    occupied: np.ndarray,
    surface: np.ndarray,
    open_fine: np.ndarray,
    origin_x: float,
    origin_y: float,
    resolution: float,
    fine: int,
    positions: np.ndarray,
    ranges: np.ndarray,
    localized: np.ndarray,
    max_range: float,
    offsets: np.ndarray,
    join_m: float,
    wall_cells: np.ndarray,
    wall_step: int,
    wall_cell: int,
    wall_cap: int,
) -> int:
    """Mark known-free cells, occupied cells and surface samples from scans; count changes.

    A cell ``inside`` the area is free when its centre is nearer than the range of its sector
    and of both neighbouring sectors (minus 5 cm). The hit of each sector marks its cell
    occupied, and neighbouring hits closer than ``join_m`` are joined by a densely sampled
    segment on the fine surface raster. A NaN range (sector unknown) frees nothing and hits
    nothing. A localized scan's free cell is ``whole`` too (open to sight but for surfaces).

    A scan whose ``localized[m]`` is False (coarse proximity sectors) hits nothing: its
    obstacle is somewhere on a wide arc, not at the sector. It frees cells the same way, but
    with no surface drawn the part of a cell beyond the range may hold the wall: a cell is
    ``whole`` only when all of it is in range (its centre half a cell diagonal nearer than
    the range, far enough that the cell's bearings stay within the sector's neighbours; or
    else every one of its fine raster cells), and of a cell freed but not whole only the fine
    raster cells within range are marked ``open_fine`` (the sight raster keeps the rest
    solid).

    ``wall_cells`` (``wall_distance_at_centres``) is kept up to date in place: a new surface
    sample can only bring the cell centres within ``wall_cap`` of it closer to a surface.
    """
    h, w = free.shape
    fh, fw = surface.shape
    sectors = ranges.shape[1]
    inc = 2.0 * math.pi / sectors
    changes = 0
    fine_res = resolution / fine
    samples = math.ceil(join_m / (0.2 * fine_res)) + 1
    whole_margin = resolution * math.sqrt(0.5)  # half a cell diagonal
    fine_margin = fine_res * math.sqrt(0.5)
    # Beyond this a cell's bearings stay within its sector's neighbours (± one sector).
    far_enough = whole_margin / math.sin(0.5 * inc)
    for m in range(positions.shape[0]):
        px, py = positions[m, 0], positions[m, 1]
        cx = math.floor((px - origin_x) / resolution)
        cy = math.floor((py - origin_y) / resolution)
        coarse = not localized[m]
        for s in range(offsets.shape[0]):
            iy = cy + offsets[s, 0]
            ix = cx + offsets[s, 1]
            if iy < 0 or ix < 0 or iy >= h or ix >= w or whole[iy, ix] or not inside[iy, ix]:
                continue  # known already, or outside the area: never of use
            rx = origin_x + (ix + 0.5) * resolution - px
            ry = origin_y + (iy + 0.5) * resolution - py
            dist = math.hypot(rx, ry)
            least = _least_of_three(ranges, m, rx, ry, inc)
            if not dist < least - 0.05:  # False for NaN: an unknown sector vouches for nothing
                continue
            # Far enough, the three sectors span the cell's bearings: its centre decides.
            if not coarse or (dist > far_enough and dist < least - whole_margin):
                whole[iy, ix] = True
                if not free[iy, ix]:
                    free[iy, ix] = True
                changes += 1
                continue
            if not free[iy, ix]:
                free[iy, ix] = True
                changes += 1
            # Else the fine raster cells of this cell that lie within range; all of them: whole.
            closed = 0
            for fy in range(iy * fine, (iy + 1) * fine):
                for fx in range(ix * fine, (ix + 1) * fine):
                    if open_fine[fy, fx]:
                        continue
                    frx = origin_x + (fx + 0.5) * fine_res - px
                    fry = origin_y + (fy + 0.5) * fine_res - py
                    if math.hypot(frx, fry) < _least_of_three(ranges, m, frx, fry, inc) - (
                        fine_margin
                    ):
                        open_fine[fy, fx] = True
                        changes += 1
                    else:
                        closed += 1
            if closed == 0:
                whole[iy, ix] = True
        if not localized[m]:
            continue
        for k in range(sectors):
            r = ranges[m, k]
            if not r < max_range - 1e-6:  # nothing seen, or unknown (NaN)
                continue
            b = k * inc
            hx = px + (r + 0.02) * math.sin(b)
            hy = py + (r + 0.02) * math.cos(b)
            iy = math.floor((hy - origin_y) / resolution)
            ix = math.floor((hx - origin_x) / resolution)
            if 0 <= iy < h and 0 <= ix < w and not occupied[iy, ix]:
                occupied[iy, ix] = True
                changes += 1
            ax, ay = px + r * math.sin(b), py + r * math.cos(b)
            k2 = (k + 1) % sectors
            r2 = ranges[m, k2]
            joined = r2 < max_range - 1e-6  # False for NaN
            bx, by = px + r2 * math.sin(k2 * inc), py + r2 * math.cos(k2 * inc)
            n = samples if joined and math.hypot(bx - ax, by - ay) < join_m else 1
            for j in range(n):
                f = j / (n - 1) if n > 1 else 0.0
                sx = ax + f * (bx - ax)
                sy = ay + f * (by - ay)
                fy = math.floor((sy - origin_y) / fine_res)
                fx = math.floor((sx - origin_x) / fine_res)
                if 0 <= fy < fh and 0 <= fx < fw and not surface[fy, fx]:
                    surface[fy, fx] = True
                    _bring_walls_closer(
                        wall_cells, fy // wall_step, fx // wall_step, wall_cell, wall_cap
                    )
    return changes


@njit(cache=True)
def _cell_index(coordinate: float, origin: float, resolution: float, last: int) -> int:
    f = np.floor((coordinate - origin) / resolution)
    if not (-9.2e18 < f < 9.2e18):  # NaN, ±inf: numpy's cast gives INT_MIN, clipped to 0
        return 0
    return min(max(int(f), 0), last)


@njit(cache=True)
def cells_of(
    points: np.ndarray, origin_y: float, origin_x: float, resolution: float, last_y: int,
    last_x: int,
) -> np.ndarray:  # fmt: skip
    """Cells (N, 2) [iy, ix] of points (N, 2) x, y: floor((p − origin) / resolution), clipped
    into [0, last]."""
    out = np.empty((points.shape[0], 2), dtype=np.int64)
    for m in range(points.shape[0]):
        out[m, 0] = _cell_index(points[m, 1], origin_y, resolution, last_y)
        out[m, 1] = _cell_index(points[m, 0], origin_x, resolution, last_x)
    return out


@njit(cache=True)
def _segment_clear(
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    ax: float,
    ay: float,
    bx: float,
    by: float,
) -> bool:
    """Sphere-trace a→b on a chessboard clearance raster: True where no solid cell is crossed.

    The chessboard distance to the nearest solid cell (in cells) minus one is a stride that
    cannot step over a solid cell; the stride never falls below half a cell.
    """
    h, w = clearance.shape
    dx, dy = bx - ax, by - ay
    length = math.hypot(dx, dy)
    if length == 0.0:
        return True
    # In raster cells from here on: one multiply a step instead of two divides.
    ux, uy = dx / length, dy / length
    fx, fy = (ax - origin_x) / fine_res, (ay - origin_y) / fine_res
    cells = length / fine_res
    t = 0.0
    while t < cells:
        ix = min(max(int(fx + t * ux), 0), w - 1)
        iy = min(max(int(fy + t * uy), 0), h - 1)
        room = clearance[iy, ix]
        if room == 0:
            return False
        t += max(room - 1, 0.5)
    return True


@njit(cache=True)
def sight_lines(
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    a: np.ndarray,
    b: np.ndarray,
) -> np.ndarray:
    """True where the segment a[m]→b[m] is clear (``_segment_clear``)."""
    out = np.ones(a.shape[0], dtype=np.bool_)
    for m in range(a.shape[0]):
        out[m] = _segment_clear(
            clearance, origin_x, origin_y, fine_res, a[m, 0], a[m, 1], b[m, 0], b[m, 1]
        )
    return out


@njit(cache=True)
def farthest_in_sight(
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    a: np.ndarray,
    ahead: np.ndarray,
) -> np.ndarray:
    """Index of the farthest of each row's points ``ahead`` (N, K, 2) with a clear segment
    from a[n] (``_segment_clear``), else 0."""
    out = np.zeros(a.shape[0], dtype=np.int64)
    for n in range(a.shape[0]):
        out[n] = _farthest_clear(
            clearance, origin_x, origin_y, fine_res, a[n, 0], a[n, 1], ahead[n]
        )
    return out


@njit(cache=True)
def _farthest_clear(
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    ax: float,
    ay: float,
    points: np.ndarray,
) -> int:
    """Index of the last of ``points`` (K, 2) with a clear segment from (ax, ay), else 0."""
    for k in range(points.shape[0] - 1, -1, -1):
        if _segment_clear(
            clearance, origin_x, origin_y, fine_res, ax, ay, points[k, 0], points[k, 1]
        ):
            return k
    return 0


@njit(cache=True)
def exact_views(
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    resolution: float,
    demand: np.ndarray,
    cells: np.ndarray,
    positions: np.ndarray,
    offsets: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Demand cells each position would see: within ``radius`` of it and a clear segment.

    ``cells`` (B, 2) are the positions' cells, ``offsets`` (S, 2) the stencil, ``demand``
    the padded (H, W) grid; cells off the grid are skipped. Returns the flat indices seen, in
    stencil order and concatenated, and the start of each position's run (B + 1,).
    """
    h, w = demand.shape
    n, n_off = positions.shape[0], offsets.shape[0]
    r2 = radius * radius
    flat = np.empty(n * n_off, dtype=np.int64)
    starts = np.zeros(n + 1, dtype=np.int64)
    count = 0
    for m in range(n):
        px, py = positions[m, 0], positions[m, 1]
        for s in range(n_off):
            iy = cells[m, 0] + offsets[s, 0]
            ix = cells[m, 1] + offsets[s, 1]
            if iy < 0 or ix < 0 or iy >= h or ix >= w or demand[iy, ix] == 0:
                continue
            ex = origin_x + (ix + 0.5) * resolution
            ey = origin_y + (iy + 0.5) * resolution
            if (ex - px) ** 2 + (ey - py) ** 2 > r2:
                continue
            if _segment_clear(clearance, origin_x, origin_y, fine_res, px, py, ex, ey):
                flat[count] = iy * w + ix
                count += 1
        starts[m + 1] = count
    return flat[:count], starts


@njit(cache=True)
def station_views(
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    resolution: float,
    known_free: np.ndarray,
    cells: np.ndarray,
    positions: np.ndarray,
    offsets: np.ndarray,
    radius: float,
    core_radius: float,
    shift: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Known-free stencil cells each position sees (within ``radius``, a clear segment), and
    those it supports (within ``core_radius``, and still clear with both ends moved ``shift``
    to either side). Returns both as flat indices concatenated, each with its run starts.
    """
    n, n_off = positions.shape[0], offsets.shape[0]
    width = known_free.shape[1]
    seen = np.empty(n * n_off, dtype=np.int64)
    core = np.empty(n * n_off, dtype=np.int64)
    seen_starts = np.zeros(n + 1, dtype=np.int64)
    core_starts = np.zeros(n + 1, dtype=np.int64)
    n_seen = n_core = 0
    for m in range(n):
        px, py = positions[m, 0], positions[m, 1]
        for s in range(n_off):
            iy = cells[m, 0] + offsets[s, 0]
            ix = cells[m, 1] + offsets[s, 1]
            if not known_free[iy, ix]:
                continue
            ex = origin_x + (ix + 0.5) * resolution
            ey = origin_y + (iy + 0.5) * resolution
            dist = math.hypot(ex - px, ey - py)
            if dist > radius:
                continue
            if not _segment_clear(clearance, origin_x, origin_y, fine_res, px, py, ex, ey):
                continue
            seen[n_seen] = iy * width + ix
            n_seen += 1
            if dist > core_radius:
                continue
            d = max(dist, 1e-9)
            sx, sy = -(ey - py) / d * shift, (ex - px) / d * shift  # sideways
            if _segment_clear(
                clearance, origin_x, origin_y, fine_res, px + sx, py + sy, ex + sx, ey + sy
            ) and _segment_clear(
                clearance, origin_x, origin_y, fine_res, px - sx, py - sy, ex - sx, ey - sy
            ):
                core[n_core] = iy * width + ix
                n_core += 1
        seen_starts[m + 1] = n_seen
        core_starts[m + 1] = n_core
    return seen[:n_seen], seen_starts, core[:n_core], core_starts


@njit(cache=True)
def stencil_views(
    opaque: np.ndarray,
    known_free: np.ndarray,
    demand: np.ndarray,
    cells: np.ndarray,
    positions: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
    origin_x: float,
    origin_y: float,
    resolution: float,
    radius: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells seen along the stencil's digital rays, and how many of them are in demand.

    A cell is seen when it is known free, within ``radius`` of the position, and the ray
    back to the viewpoint (``parents``) crosses no opaque cell before it. Cells must lie a
    stencil inside the padded grid. Returns the flat indices seen, concatenated, the start of
    each position's run (B + 1,), and the demand cells seen (B,).
    """
    n, n_off = cells.shape[0], offsets.shape[0]
    width = opaque.shape[1]
    r2 = radius * radius
    flat_seen = np.empty(n * n_off, dtype=np.int64)
    starts = np.zeros(n + 1, dtype=np.int64)
    gains = np.zeros(n, dtype=np.int64)
    through = np.zeros(n_off, dtype=np.bool_)
    count = 0
    for m in range(n):
        px, py = positions[m, 0], positions[m, 1]
        for s in range(n_off):
            iy = cells[m, 0] + offsets[s, 0]
            ix = cells[m, 1] + offsets[s, 1]
            parent_clear = True if s == 0 else through[parents[s]]
            through[s] = True if s == 0 else (parent_clear and not opaque[iy, ix])
            if not (parent_clear and known_free[iy, ix]):
                continue
            dx = origin_x + (ix + 0.5) * resolution - px
            dy = origin_y + (iy + 0.5) * resolution - py
            if dx * dx + dy * dy > r2:
                continue
            flat_seen[count] = iy * width + ix
            count += 1
            if demand[iy, ix] > 0:
                gains[m] += 1
        starts[m + 1] = count
    return flat_seen[:count], starts, gains


@njit(cache=True)
def relax_closing_speeds(
    v: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    n: np.ndarray,
    cap: np.ndarray,
    share_i: np.ndarray,
    share_j: np.ndarray,
    wall_unit: np.ndarray,
    wall_cap: np.ndarray,
    walls: np.ndarray,
    iterations: int,
) -> None:
    """Jacobi relaxation of closing-speed caps, in place on velocities ``v`` (N, 2).

    Pair p closes at (v_i − v_j)·n_p; any excess over cap_p is removed along n_p in the given
    shares. UAV u closes on wall point k at v_u·unit_uk; an excess over its cap is removed along
    the unit vector. Stops when nothing exceeds its cap by more than 1 mm/s.
    """
    pairs = i.shape[0]
    nu, nk = walls.shape
    dv = np.zeros_like(v)
    for _ in range(iterations):
        dv[:] = 0.0
        worst = 0.0
        for p in range(pairs):
            a, b = i[p], j[p]
            closing = (v[a, 0] - v[b, 0]) * n[p, 0] + (v[a, 1] - v[b, 1]) * n[p, 1]
            excess = closing - cap[p]
            if excess > 0.0:
                worst = max(worst, excess)
                dv[a, 0] -= excess * share_i[p] * n[p, 0]
                dv[a, 1] -= excess * share_i[p] * n[p, 1]
                dv[b, 0] += excess * share_j[p] * n[p, 0]
                dv[b, 1] += excess * share_j[p] * n[p, 1]
        for u in range(nu):
            for k in range(nk):
                if not walls[u, k]:
                    continue
                ux, uy = wall_unit[u, k, 0], wall_unit[u, k, 1]
                excess = v[u, 0] * ux + v[u, 1] * uy - wall_cap[u, k]
                if excess > 0.0:
                    worst = max(worst, excess)
                    dv[u, 0] -= excess * ux
                    dv[u, 1] -= excess * uy
        if worst < 1e-3:
            break
        v += dv


@njit(cache=True)
def sense_and_pull(
    gamma: np.ndarray,
    opaque: np.ndarray,
    known_free: np.ndarray,
    cells: np.ndarray,
    positions: np.ndarray,
    pulls: np.ndarray,
    offsets: np.ndarray,
    parents: np.ndarray,
    origin_x: float,
    origin_y: float,
    resolution: float,
    radius: float,
    peak: float,
    c0: float,
    k_c: float,
    dt: float,
    accumulate: bool,
) -> np.ndarray:
    """Coverage velocities (A, 2) of eq. 10, and γ += dt·G·vis (eq. 6) in place.

    The loop form of ``gcs.law.coverage_velocity`` and ``gcs.law.accumulate_coverage`` over a
    sensing stencil: a cell is visible when its centre is known free and the digital ray back
    to the UAV (``parents``, offsets sorted by distance) crosses no opaque cell. Velocities
    read γ before this tick's accumulation. Only UAVs with ``pulls`` get a velocity, each from
    the cells of its footprint in its Voronoi cell among them: no other pulling UAV's cell is
    nearer (a tie goes to the lower index).
    """
    n_uav, n_off = cells.shape[0], offsets.shape[0]
    # Voronoi owner of every footprint cell among the pulling UAVs, over their bounding window.
    lo_y, lo_x, hi_y, hi_x = gamma.shape[0], gamma.shape[1], 0, 0
    for a in range(n_uav):
        if pulls[a]:
            lo_y, lo_x = min(lo_y, cells[a, 0]), min(lo_x, cells[a, 1])
            hi_y, hi_x = max(hi_y, cells[a, 0] + 1), max(hi_x, cells[a, 1] + 1)
    reach = 0
    for s in range(n_off):
        reach = max(reach, abs(offsets[s, 0]), abs(offsets[s, 1]))
    lo_y, lo_x = lo_y - reach, lo_x - reach
    # The least (squared offset, UAV) of each cell as one key d2·A + a: a tie in d2 goes to
    # the lower index.
    owner_key = np.full((max(hi_y + reach - lo_y, 0), max(hi_x + reach - lo_x, 0)), 2**62)
    for a in range(n_uav):
        if not pulls[a]:
            continue
        for s in range(n_off):
            oy = cells[a, 0] + offsets[s, 0] - lo_y
            ox = cells[a, 1] + offsets[s, 1] - lo_x
            key = (offsets[s, 0] ** 2 + offsets[s, 1] ** 2) * n_uav + a
            if key < owner_key[oy, ox]:
                owner_key[oy, ox] = key
    r2 = radius * radius
    g_scale = peak / (r2 * r2)
    cell_area = resolution * resolution
    out = np.zeros((n_uav, 2))
    through = np.zeros(n_off, dtype=np.bool_)
    added_idx = np.empty(n_uav * n_off, dtype=np.int64)
    added_val = np.empty(n_uav * n_off)
    count = 0
    width = gamma.shape[1]
    for a in range(n_uav):
        cy, cx = cells[a, 0], cells[a, 1]
        px, py = positions[a, 0], positions[a, 1]
        vx = 0.0
        vy = 0.0
        for s in range(n_off):
            iy = cy + offsets[s, 0]
            ix = cx + offsets[s, 1]
            parent_clear = True if s == 0 else through[parents[s]]
            through[s] = True if s == 0 else (parent_clear and not opaque[iy, ix])
            if not (parent_clear and known_free[iy, ix]):
                continue
            dx = px - (origin_x + (ix + 0.5) * resolution)
            dy = py - (origin_y + (iy + 0.5) * resolution)
            d2 = dx * dx + dy * dy
            if d2 > r2:
                continue
            if accumulate:
                added_idx[count] = iy * width + ix
                added_val[count] = dt * g_scale * (d2 - r2) * (d2 - r2)
                count += 1
            if not pulls[a]:
                continue
            key = (offsets[s, 0] ** 2 + offsets[s, 1] ** 2) * n_uav + a
            if owner_key[iy - lo_y, ix - lo_x] != key:
                continue
            x = c0 - gamma[iy, ix]
            if x <= 0.0:
                continue
            f = 3.0 * x * x * 4.0 * g_scale * (d2 - r2)  # h'(C0 − γ) · ∂G/∂q_i factor
            vx += f * dx
            vy += f * dy
        out[a, 0] = k_c * cell_area * vx
        out[a, 1] = k_c * cell_area * vy
    flat = gamma.reshape(-1)
    for k in range(count):
        flat[added_idx[k]] += added_val[k]
    return out


@njit(cache=True)
def wall_distance_at_centres(
    surface: np.ndarray, outside: np.ndarray, step: int, cell: int, cap: int
) -> np.ndarray:
    """Chessboard distance, in ``step``-coarsened surface raster cells and at most ``cap``, from
    each grid cell's centre to the nearest solid raster cell.

    A coarse raster cell is solid when any of its step × step surface cells is, or its grid
    cell (``cell`` coarse cells a side) is ``outside``. Two raster passes of the 3 × 3
    chessboard chamfer give the exact (L∞) distance.
    """
    ny, nx = outside.shape
    h, w = ny * cell, nx * cell
    d = np.empty((h, w), dtype=np.int32)
    for y in range(h):
        for x in range(w):
            solid = outside[y // cell, x // cell]
            if not solid:
                for fy in range(y * step, (y + 1) * step):
                    for fx in range(x * step, (x + 1) * step):
                        if surface[fy, fx]:
                            solid = True
            d[y, x] = 0 if solid else cap
    _chessboard_chamfer(d)
    out = np.empty((ny, nx), dtype=np.int32)
    for iy in range(ny):
        for ix in range(nx):
            out[iy, ix] = d[iy * cell + cell // 2, ix * cell + cell // 2]
    return out


@njit(cache=True)
def _bring_walls_closer(wall_cells: np.ndarray, ry: int, rx: int, cell: int, cap: int) -> None:
    """Lower the wall distance of the cell centres within ``cap`` of solid raster cell (ry, rx).

    Chessboard distance to a set is the least L∞ distance to its members, so a new member
    changes it exactly this way.
    """
    ny, nx = wall_cells.shape
    for iy in range(max((ry - cap) // cell, 0), min((ry + cap) // cell + 1, ny)):
        dy = abs(iy * cell + cell // 2 - ry)
        if dy >= cap:
            continue
        for ix in range(max((rx - cap) // cell, 0), min((rx + cap) // cell + 1, nx)):
            d = max(dy, abs(ix * cell + cell // 2 - rx))
            if d < wall_cells[iy, ix]:
                wall_cells[iy, ix] = d


@njit(cache=True)
def chessboard_distance(solid: np.ndarray) -> np.ndarray:
    """Chessboard distance (cells) from every cell of a bool raster to its nearest solid one,
    as ``scipy.ndimage.distance_transform_cdt(~solid, "chessboard")``, in one pass each way."""
    h, w = solid.shape
    d = np.empty((h, w), dtype=np.int32)
    big = h + w
    for y in range(h):
        for x in range(w):
            d[y, x] = 0 if solid[y, x] else big
    _chessboard_chamfer(d)
    return d


@njit(cache=True)
def _chessboard_chamfer(d: np.ndarray) -> None:
    """The two raster passes of the 3 × 3 chessboard chamfer, in place: exact for that metric."""
    h, w = d.shape
    for y in range(h):
        for x in range(w):
            if d[y, x] == 0:
                continue
            best = d[y, x]
            if x > 0 and d[y, x - 1] + 1 < best:
                best = d[y, x - 1] + 1
            if y > 0:
                for dx in (-1, 0, 1):
                    if 0 <= x + dx < w and d[y - 1, x + dx] + 1 < best:
                        best = d[y - 1, x + dx] + 1
            d[y, x] = best
    for y in range(h - 1, -1, -1):
        for x in range(w - 1, -1, -1):
            if d[y, x] == 0:
                continue
            best = d[y, x]
            if x < w - 1 and d[y, x + 1] + 1 < best:
                best = d[y, x + 1] + 1
            if y < h - 1:
                for dx in (-1, 0, 1):
                    if 0 <= x + dx < w and d[y + 1, x + dx] + 1 < best:
                        best = d[y + 1, x + dx] + 1
            d[y, x] = best


@njit(cache=True)
def trace_back(predecessors: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest-path trees' paths to ``ends``, each from its root (predecessor < 0) to its end.

    Returns the nodes of every path concatenated, and where each starts (len(ends) + 1,).
    """
    bounds = np.zeros(ends.shape[0] + 1, dtype=np.int64)
    for k in range(ends.shape[0]):
        length, node = 1, ends[k]
        while predecessors[node] >= 0:
            node = predecessors[node]
            length += 1
        bounds[k + 1] = bounds[k] + length
    nodes = np.empty(bounds[-1], dtype=np.int64)
    for k in range(ends.shape[0]):
        node = ends[k]
        at = bounds[k + 1] - 1
        nodes[at] = node
        while predecessors[node] >= 0:
            node = predecessors[node]
            at -= 1
            nodes[at] = node
    return nodes, bounds


@njit(cache=True)
def descend(
    fields: np.ndarray, layers: np.ndarray, cells: np.ndarray, steps: int, neighbours: np.ndarray
) -> np.ndarray:
    """Steepest descent of ``steps`` cells on field ``layers[n]`` from each of ``cells``."""
    trail = np.empty((cells.shape[0], steps + 1, 2), dtype=np.int64)
    for n in range(cells.shape[0]):
        field = fields[layers[n]]
        y, x = cells[n, 0], cells[n, 1]
        value = field[y, x]
        trail[n, 0, 0], trail[n, 0, 1] = y, x
        for k in range(steps):
            best, by, bx = np.inf, y, x
            for j in range(neighbours.shape[0]):
                ny, nx = y + neighbours[j, 0], x + neighbours[j, 1]
                if field[ny, nx] < best:
                    best, by, bx = field[ny, nx], ny, nx
            if best < value:
                y, x, value = by, bx, best
            trail[n, k + 1, 0], trail[n, k + 1, 1] = y, x
    return trail


@njit(cache=True)
def descent_waypoints(
    fields: np.ndarray,
    layers: np.ndarray,
    cells: np.ndarray,
    positions: np.ndarray,
    steps: int,
    neighbours: np.ndarray,
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
    resolution: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints (N, 2) and path distances (N,) for following fields down (eq. 13).

    Each row descends ``steps`` cells from its cell (``descend``) and aims at the farthest
    cell centre of that trail in sight (``farthest_in_sight``; the first if none is). The
    path distance is the field's value at the row's cell, or, where that is not finite
    (a UAV in a cell off the graph), the waypoint's value plus the straight leg to it.
    """
    trail = descend(fields, layers, cells, steps, neighbours)
    n = positions.shape[0]
    waypoints = np.empty((n, 2))
    path = np.empty(n)
    ahead = np.empty((steps, 2))
    for m in range(n):
        px, py = positions[m, 0], positions[m, 1]
        for k in range(steps):
            ahead[k, 0] = (trail[m, k + 1, 1] + 0.5) * resolution + origin_x
            ahead[k, 1] = (trail[m, k + 1, 0] + 0.5) * resolution + origin_y
        at = 1 + _farthest_clear(clearance, origin_x, origin_y, fine_res, px, py, ahead)
        ay, ax = trail[m, at, 0], trail[m, at, 1]
        wx = (ax + 0.5) * resolution + origin_x
        wy = (ay + 0.5) * resolution + origin_y
        waypoints[m, 0], waypoints[m, 1] = wx, wy
        here = fields[layers[m], cells[m, 0], cells[m, 1]]
        if math.isfinite(here):
            path[m] = here
        else:
            path[m] = np.float64(fields[layers[m], ay, ax]) + math.hypot(wx - px, wy - py)
    return waypoints, path


@njit(cache=True)
def path_waypoints(
    points: np.ndarray,
    arc: np.ndarray,
    length: np.ndarray,
    progress: np.ndarray,
    uavs: np.ndarray,
    positions: np.ndarray,
    steps: int,
    window: int,
    clearance: np.ndarray,
    origin_x: float,
    origin_y: float,
    fine_res: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints (U, 2) and path length still to go (U,) along each UAV's own path.

    Progress (in place) moves to the nearest of the next ``window`` path points (the first
    on a tie); the waypoint is the farthest of the ``steps`` points after it in sight
    (``farthest_in_sight``; the first if none is), the path ending in its last point.
    """
    n = uavs.shape[0]
    waypoints = np.empty((n, 2))
    remaining = np.empty(n)
    ahead = np.empty((steps, 2))
    for m in range(n):
        u = uavs[m]
        px, py = positions[m, 0], positions[m, 1]
        last = length[u] - 1
        here, best = min(progress[u], last), np.inf
        for k in range(window):
            j = min(progress[u] + k, last)
            gap = math.hypot(points[u, j, 0] - px, points[u, j, 1] - py)
            if gap < best:
                here, best = j, gap
        progress[u] = here
        remaining[m] = arc[u, last] - arc[u, here]
        for k in range(steps):
            j = min(here + k + 1, last)
            ahead[k, 0], ahead[k, 1] = points[u, j, 0], points[u, j, 1]
        at = _farthest_clear(clearance, origin_x, origin_y, fine_res, px, py, ahead)
        waypoints[m, 0], waypoints[m, 1] = ahead[at, 0], ahead[at, 1]
    return waypoints, remaining


# ----- UAV interactions (gcs.law, eq. 15–20, keep right, the braking filter) --------------------
#
# Loop forms of the array functions of :mod:`gcs.law`, in the same order of floating-point
# operations, so they agree to the last bit on the same pair list. A pair list is the
# candidates (P, 2) of one wide neighbour query with their ``distance`` (P,) from
# ``pair_distances``; each kernel keeps the pairs nearer than its own cutoff, as
# ``gcs.law.neighbour_pairs`` does with ``candidates``.


@njit(cache=True)
def _floor(x: float, floor: float) -> float:
    """np.maximum(x, floor) for a scalar: NaN stays NaN."""
    return floor if x < floor else x


@njit(cache=True)
def _at_most_one(x: float) -> float:
    """np.minimum(1.0, x) for a scalar: NaN stays NaN."""
    return 1.0 if x > 1.0 else x


@njit(cache=True)
def _braking_curve(r: float, a: float, p: float) -> float:
    """``gcs.law.braking_curve`` D(r, a, p) (eq. 17) for a scalar."""
    if r <= 0:
        return 0.0
    linear = r * p
    if linear < a / p:
        return linear
    return math.sqrt(_floor(2.0 * a * r - a * a / (p * p), 0.0))


@njit(cache=True)
def pair_distances(positions: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """‖q_i − q_j‖ (P,) of every pair (i, j), as np.hypot of the difference."""
    out = np.empty(pairs.shape[0])
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        out[p] = math.hypot(positions[a, 0] - positions[b, 0], positions[a, 1] - positions[b, 1])
    return out


@njit(cache=True)
def keep_right(
    positions: np.ndarray,
    goal: np.ndarray,
    pairs: np.ndarray,
    distance: np.ndarray,
    reach: float,
    speed: float,
) -> np.ndarray:
    """``gcs.law.keep_right``: sidesteps (N, 2) for the candidate ``pairs`` within ``reach``.

    Steps of meeting pairs add up on i first, then on j, in pair order, as ``np.add.at`` does.
    """
    n = positions.shape[0]
    out = np.zeros((n, 2))
    meeting = np.zeros(pairs.shape[0], dtype=np.bool_)
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        if not distance[p] < reach:
            continue
        gx = positions[b, 0] - positions[a, 0]
        gy = positions[b, 1] - positions[a, 1]
        meeting[p] = (
            goal[a, 0] * goal[b, 0] + goal[a, 1] * goal[b, 1] < 0
            and gx * goal[a, 0] + gy * goal[a, 1] > 0
            and -gx * goal[b, 0] + -gy * goal[b, 1] > 0
        )
    for side in range(2):
        for p in range(pairs.shape[0]):
            if meeting[p]:
                a = pairs[p, side]
                norm = _floor(math.hypot(goal[a, 0], goal[a, 1]), 1e-9)
                out[a, 0] += speed * (goal[a, 1] / norm)
                out[a, 1] += speed * (-goal[a, 0] / norm)
    for a in range(n):
        scale = _at_most_one(speed / _floor(math.hypot(out[a, 0], out[a, 1]), 1e-12))
        out[a, 0] *= scale
        out[a, 1] *= scale
    return out


@njit(cache=True)
def interaction_velocity(
    positions: np.ndarray,
    velocities: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    pairs: np.ndarray,
    distance: np.ndarray,
    cutoff: float,
    uav_range: float,
    uav_gain: float,
    slack: float,
    stop_offset: float,
    align_gain: float,
    align_accel: float,
    align_braking_gain: float,
    obstacle_range: float,
    obstacle_gain: float,
    shill_speed: float,
    shill_offset: float,
    shill_accel: float,
    shill_braking_gain: float,
) -> np.ndarray:
    """``gcs.law.interaction_velocity``: repulsion (eq. 15) and alignment (eq. 18–19) over the
    candidate ``pairs`` within ``cutoff``, plus obstacle repulsion and shill alignment.

    Each pairwise sum is Σ over pairs with i = u minus Σ over pairs with j = u, in pair order,
    as ``gcs.law.sum_pairwise`` (``np.bincount``) forms it.
    """
    n, k_max = obstacle_valid.shape
    rep_i = np.zeros((n, 2))
    rep_j = np.zeros((n, 2))
    ali_i = np.zeros((n, 2))
    ali_j = np.zeros((n, 2))
    for p in range(pairs.shape[0]):
        r = distance[p]
        if not r < cutoff:
            continue
        a, b = pairs[p, 0], pairs[p, 1]
        dx = positions[a, 0] - positions[b, 0]
        dy = positions[a, 1] - positions[b, 1]
        magnitude = uav_gain * (uav_range - r) if r < uav_range else 0.0
        rx = magnitude * dx / _floor(r, 1e-9)
        ry = magnitude * dy / _floor(r, 1e-9)
        rep_i[a, 0] += rx
        rep_i[a, 1] += ry
        rep_j[b, 0] += rx
        rep_j[b, 1] += ry
        ux = velocities[a, 0] - velocities[b, 0]
        uy = velocities[a, 1] - velocities[b, 1]
        speed = math.hypot(ux, uy)
        allowed = max(slack, _braking_curve(r - stop_offset, align_accel, align_braking_gain))
        excess = align_gain * (speed - allowed) if speed > allowed else 0.0
        fx = -excess * ux / _floor(speed, 1e-9)
        fy = -excess * uy / _floor(speed, 1e-9)
        ali_i[a, 0] += fx
        ali_i[a, 1] += fy
        ali_j[b, 0] += fx
        ali_j[b, 1] += fy
    out = np.empty((n, 2))
    for u in range(n):
        px, py = positions[u, 0], positions[u, 1]
        obs_x = 0.0
        obs_y = 0.0
        shill_x = 0.0
        shill_y = 0.0
        for k in range(k_max):
            if not obstacle_valid[u, k]:
                continue  # the array form adds zero for it (a finite point)
            dx = px - obstacle_points[u, k, 0]
            dy = py - obstacle_points[u, k, 1]
            r = math.hypot(dx, dy)
            magnitude = obstacle_gain * (obstacle_range - r) if r < obstacle_range else 0.0
            obs_x += magnitude * dx / _floor(r, 1e-9)
            obs_y += magnitude * dy / _floor(r, 1e-9)
            sx = shill_speed * dx / _floor(r, 1e-9) - velocities[u, 0]
            sy = shill_speed * dy / _floor(r, 1e-9) - velocities[u, 1]
            speed = math.hypot(sx, sy)
            allowed = _braking_curve(r - shill_offset, shill_accel, shill_braking_gain)
            excess = speed - allowed if speed > allowed else 0.0
            shill_x += excess * sx / _floor(speed, 1e-9)
            shill_y += excess * sy / _floor(speed, 1e-9)
        for c in range(2):
            v = rep_i[u, c] - rep_j[u, c]
            v += ali_i[u, c] - ali_j[u, c]
            out[u, c] = v
        out[u, 0] += obs_x
        out[u, 1] += obs_y
        out[u, 0] += shill_x
        out[u, 1] += shill_y
    return out


@njit(cache=True)
def limit_velocity(
    desired: np.ndarray, current: np.ndarray, v_max: float, a_max: float, dt: float
) -> np.ndarray:
    """``gcs.law.limit_velocity``: |v| ≤ v_max, then |v − current| ≤ a_max·dt, row by row."""
    out = np.empty_like(desired)
    step_max = a_max * dt
    for u in range(desired.shape[0]):
        scale = _at_most_one(v_max / _floor(math.hypot(desired[u, 0], desired[u, 1]), 1e-12))
        cx = desired[u, 0] * scale - current[u, 0]
        cy = desired[u, 1] * scale - current[u, 1]
        scale = _at_most_one(step_max / _floor(math.hypot(cx, cy), 1e-12))
        out[u, 0] = current[u, 0] + cx * scale
        out[u, 1] = current[u, 1] + cy * scale
    return out


@njit(cache=True)
def braking_filter(
    positions: np.ndarray,
    desired: np.ndarray,
    steered: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    pairs: np.ndarray,
    distance: np.ndarray,
    reach: float,
    separation: float,
    clearance: float,
    accel: float,
    gain: float,
    floor: float,
    pad: np.ndarray,
    iterations: int,
) -> np.ndarray:
    """``gcs.law.braking_filter`` over the candidate ``pairs`` within ``reach``: the caps of
    every pair and wall point, relaxed together by ``relax_closing_speeds``; a pair closer
    than ``floor`` gets the negative cap −(floor − r)·gain: it is sent apart. ``pad`` (N,)
    widens each pair's separation, floor and reach by √(pad_i² + pad_j²)."""
    n, k_max = obstacle_valid.shape
    keep = np.empty(pairs.shape[0], dtype=np.int64)
    count = 0
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        if distance[p] < reach + math.sqrt(pad[a] * pad[a] + pad[b] * pad[b]):
            keep[count] = p
            count += 1
    i = np.empty(count, dtype=np.int64)
    j = np.empty(count, dtype=np.int64)
    unit = np.empty((count, 2))
    cap = np.empty(count)
    share_i = np.empty(count)
    share_j = np.empty(count)
    for q in range(count):
        a, b = pairs[keep[q], 0], pairs[keep[q], 1]
        i[q], j[q] = a, b
        nx = positions[b, 0] - positions[a, 0]
        ny = positions[b, 1] - positions[a, 1]
        r = distance[keep[q]]
        unit[q, 0] = nx / _floor(r, 1e-9)
        unit[q, 1] = ny / _floor(r, 1e-9)
        extra = math.sqrt(pad[a] * pad[a] + pad[b] * pad[b])
        if r >= floor + extra:
            cap[q] = _braking_curve(r - separation - extra, accel, gain)
        else:
            cap[q] = (r - floor - extra) * gain
        both = steered[a] and steered[b]
        share_i[q] = 0.5 if both else (1.0 if steered[a] else 0.0)
        share_j[q] = 0.5 if both else (1.0 if steered[b] else 0.0)
    wall_unit = np.empty((n, k_max, 2))
    wall_cap = np.empty((n, k_max))
    walls = np.empty((n, k_max), dtype=np.bool_)
    for u in range(n):
        for k in range(k_max):
            walls[u, k] = obstacle_valid[u, k] and steered[u]
            if not walls[u, k]:
                continue  # never read
            tx = obstacle_points[u, k, 0] - positions[u, 0]
            ty = obstacle_points[u, k, 1] - positions[u, 1]
            d = math.hypot(tx, ty)
            wall_unit[u, k, 0] = tx / _floor(d, 1e-9)
            wall_unit[u, k, 1] = ty / _floor(d, 1e-9)
            wall_cap[u, k] = _braking_curve(d - clearance, accel, gain)
    v = desired.copy()
    relax_closing_speeds(
        v, i, j, unit, cap, share_i, share_j, wall_unit, wall_cap, walls, iterations
    )
    return v


@njit(cache=True)
def interaction_step(
    positions: np.ndarray,
    velocities: np.ndarray,
    goal: np.ndarray,
    steered: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    wall_terms: np.ndarray,
    pad: np.ndarray,
    pairs: np.ndarray,
    keep_right_params: tuple,
    repulsion: tuple,
    alignment: tuple,
    shill: tuple,
    limits: tuple,
    braking: tuple,
    iterations: int,
) -> np.ndarray:
    """``gcs.law.interaction_step`` in one call: the kernels above in turn, on one pair list.

    Parameter tuples, all floats: ``keep_right_params`` (reach, speed); ``repulsion`` (r0, p0
    between UAVs, r0, p0 from obstacles); ``alignment`` (cutoff, v^f, r0^f, F_s, a^f, p^f);
    ``shill`` (v_shill, r0_shill, a_shill, p_shill); ``limits`` (v_max, a_max, dt);
    ``braking`` (reach, separation, clearance, a, p, floor).
    """
    n, k_max = obstacle_valid.shape
    distance = pair_distances(positions, pairs)
    reach, speed = keep_right_params
    desired = goal + keep_right(positions, goal, pairs, distance, reach, speed)
    seen = np.zeros((n, 2))
    repelled = np.zeros((n, k_max), dtype=np.bool_)
    for u in range(n):
        if steered[u]:
            seen[u, 0], seen[u, 1] = velocities[u, 0], velocities[u, 1]
        if wall_terms[u]:
            repelled[u] = obstacle_valid[u]
    uav_range, uav_gain, obstacle_range, obstacle_gain = repulsion
    cutoff, slack, stop_offset, align_gain, align_accel, align_braking_gain = alignment
    shill_speed, shill_offset, shill_accel, shill_braking_gain = shill
    desired += interaction_velocity(
        positions,
        seen,
        obstacle_points,
        repelled,
        pairs,
        distance,
        cutoff,
        uav_range,
        uav_gain,
        slack,
        stop_offset,
        align_gain,
        align_accel,
        align_braking_gain,
        obstacle_range,
        obstacle_gain,
        shill_speed,
        shill_offset,
        shill_accel,
        shill_braking_gain,
    )
    v_max, a_max, dt = limits
    limited = limit_velocity(desired, velocities, v_max, a_max, dt)
    for u in range(n):
        if not steered[u]:
            limited[u, 0], limited[u, 1] = 0.0, 0.0
    brake_reach, separation, clearance, accel, gain, floor = braking
    return braking_filter(
        positions,
        limited,
        steered,
        obstacle_points,
        obstacle_valid,
        pairs,
        distance,
        brake_reach,
        separation,
        clearance,
        accel,
        gain,
        floor,
        pad,
        iterations,
    )


@njit(cache=True)
def grid_graph(
    passable: np.ndarray, node_of: np.ndarray, cost: np.ndarray, resolution: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """CSR arrays (indptr, indices, lengths) of the 8-connected graph of passable cells.

    Nodes are numbered in row-major order (``node_of``, −1 off the graph); a diagonal move
    needs both cells beside it passable. A move is its length times the mean ``cost`` of its
    two ends. Both directions are stored, each row's columns ascending.
    """
    h, w = passable.shape
    nodes = 0
    for y in range(h):
        for x in range(w):
            if passable[y, x]:
                nodes += 1
    indptr = np.zeros(nodes + 1, dtype=np.int64)
    indices = np.empty(8 * nodes, dtype=np.int64)
    lengths = np.empty(8 * nodes)
    diagonal = math.hypot(1, 1) * resolution
    k = n = 0
    for y in range(h):
        for x in range(w):
            if not passable[y, x]:
                continue
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    ny, nx = y + dy, x + dx
                    if (dy == 0 and dx == 0) or ny < 0 or nx < 0 or ny >= h or nx >= w:
                        continue
                    if not passable[ny, nx]:
                        continue
                    if dy != 0 and dx != 0 and not (passable[ny, x] and passable[y, nx]):
                        continue
                    step = diagonal if dy != 0 and dx != 0 else resolution
                    indices[k] = node_of[ny, nx]
                    lengths[k] = step * (0.5 * (cost[y, x] + cost[ny, nx]))
                    k += 1
            n += 1
            indptr[n] = k
    return indptr, indices[:k], lengths[:k]


@njit(cache=True)
def frontier(
    unknown: np.ndarray, boundary: np.ndarray, traversable: np.ndarray, reach: np.ndarray
) -> np.ndarray:
    """Traversable cells within ``reach`` (offsets) of a ``boundary`` cell that has an unknown
    cell among its 8 neighbours."""
    h, w = unknown.shape
    out = np.zeros((h, w), dtype=np.bool_)
    for y in range(h):
        for x in range(w):
            if not boundary[y, x]:
                continue
            open_ = False
            for ny in range(max(y - 1, 0), min(y + 2, h)):
                for nx in range(max(x - 1, 0), min(x + 2, w)):
                    if unknown[ny, nx]:
                        open_ = True
            if not open_:
                continue
            for k in range(reach.shape[0]):
                ty, tx = y + reach[k, 0], x + reach[k, 1]
                if 0 <= ty < h and 0 <= tx < w and traversable[ty, tx]:
                    out[ty, tx] = True
    return out


@njit(cache=True)
def nearest_true(mask: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """The True cell of ``mask`` nearest (Euclidean) each of ``cells`` (N, 2), itself if True;
    on a tie the first in row-major order; (-1, -1) if ``mask`` has none.

    Rings of growing chessboard radius k are searched until k² exceeds the best squared
    distance found: every cell on ring k is at least k away.
    """
    h, w = mask.shape
    out = np.full((cells.shape[0], 2), -1, dtype=np.int64)
    for n in range(cells.shape[0]):
        cy, cx = cells[n, 0], cells[n, 1]
        if mask[cy, cx]:
            out[n, 0], out[n, 1] = cy, cx
            continue
        best = -1
        for k in range(1, max(h, w)):
            if best >= 0 and k * k > best:
                break
            for y in range(max(cy - k, 0), min(cy + k + 1, h)):
                ring_step = 1 if abs(y - cy) == k else 2 * k
                for x in range(cx - k, cx + k + 1, ring_step):
                    if x < 0 or x >= w or not mask[y, x]:
                        continue
                    d2 = (y - cy) ** 2 + (x - cx) ** 2
                    if (
                        best < 0
                        or d2 < best
                        or (d2 == best and (y < out[n, 0] or (y == out[n, 0] and x < out[n, 1])))
                    ):
                        best = d2
                        out[n, 0], out[n, 1] = y, x
    return out


@njit(cache=True)
def nearest_obstacle_points(
    positions: np.ndarray, ranges: np.ndarray, units: np.ndarray, groups: int, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """The loop form of ``gcs.law.nearest_obstacle_points``: the first least range of each arc
    (NaN counts as nothing seen), its point, and whether it is a hit."""
    n, k = ranges.shape
    per = k // groups
    points = np.empty((n, groups, 2))
    valid = np.empty((n, groups), dtype=np.bool_)
    for m in range(n):
        for g in range(groups):
            best, at = np.inf, g * per
            for j in range(g * per, (g + 1) * per):
                r = ranges[m, j]
                if r < best:  # False for NaN
                    best, at = r, j
            points[m, g, 0] = positions[m, 0] + best * units[at, 0]
            points[m, g, 1] = positions[m, 1] + best * units[at, 1]
            valid[m, g] = best < max_range - 1e-6
    return points, valid


# ----- the planner's candidate ranking (gcs.landing._CandidatePool) -----------------------------
#
# Min-heaps of (value, key) pairs in two arrays, ordered as heapq orders tuples: by value, then
# key. Pops follow that total order whatever the heap's layout, so they match heapq's exactly.


@njit(cache=True)
def _heap_push(values: np.ndarray, keys: np.ndarray, size: int, value: float, key: int) -> int:
    k = size
    while k > 0:
        parent = (k - 1) >> 1
        if values[parent] < value or (values[parent] == value and keys[parent] <= key):
            break
        values[k], keys[k] = values[parent], keys[parent]
        k = parent
    values[k], keys[k] = value, key
    return size + 1


@njit(cache=True)
def _heap_pop(values: np.ndarray, keys: np.ndarray, size: int) -> tuple[float, int, int]:
    value, key = values[0], keys[0]
    size -= 1
    last_value, last_key = values[size], keys[size]
    k = 0
    while True:
        child = 2 * k + 1
        if child >= size:
            break
        right = child + 1
        if right < size and (
            values[right] < values[child]
            or (values[right] == values[child] and keys[right] < keys[child])
        ):
            child = right
        if values[child] > last_value or (values[child] == last_value and keys[child] >= last_key):
            break
        values[k], keys[k] = values[child], keys[child]
        k = child
    values[k], keys[k] = last_value, last_key
    return value, key, size


@njit(cache=True)
def heap_push_many(
    values: np.ndarray, keys: np.ndarray, size: int, new_values: np.ndarray, new_keys: np.ndarray
) -> int:
    """Push the pairs (new_values[k], new_keys[k]); the arrays must have room. Returns the size."""
    for k in range(new_values.shape[0]):
        size = _heap_push(values, keys, size, new_values[k], new_keys[k])
    return size


@njit(cache=True)
def stencil_shortlist(
    values: np.ndarray,
    keys: np.ndarray,
    size: int,
    alive: np.ndarray,
    runs: np.ndarray,
    run_start: np.ndarray,
    run_length: np.ndarray,
    demand: np.ndarray,
    shortlist: int,
) -> tuple[int, np.ndarray, np.ndarray]:
    """Pop the ``shortlist`` candidates of highest current gain off a heap of (−gain, key).

    Heap gains are stale bounds. A popped ``alive`` candidate's gain is recounted (its cells
    ``runs[run_start[key]:][:run_length[key]]`` in ``demand``); it is pushed back if the heap's
    top bound now beats it, else taken. Returns the heap's new size, the gains and the keys.
    """
    top_gain = np.empty(shortlist)
    top_key = np.empty(shortlist, dtype=np.int64)
    taken = 0
    while size > 0 and taken < shortlist:
        _, key, size = _heap_pop(values, keys, size)
        if not alive[key]:
            continue
        gain = float(_count_nonzero_run(demand, runs, run_start[key], run_length[key]))
        if size > 0 and values[0] < -gain:
            size = _heap_push(values, keys, size, -gain, key)  # fell behind: try again
            continue
        top_gain[taken], top_key[taken] = gain, key
        taken += 1
    return size, top_gain[:taken], top_key[:taken]


@njit(cache=True)
def count_nonzero_runs(
    values: np.ndarray, runs: np.ndarray, run_start: np.ndarray, run_length: np.ndarray,
    keys: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """``np.count_nonzero(values[run])`` (K,) for the run of each of ``keys``."""
    out = np.zeros(keys.shape[0], dtype=np.int64)
    for m in range(keys.shape[0]):
        out[m] = _count_nonzero_run(values, runs, run_start[keys[m]], run_length[keys[m]])
    return out


@njit(cache=True)
def _count_nonzero_run(values: np.ndarray, runs: np.ndarray, start: int, length: int) -> int:
    """Cells of ``runs[start:start + length]`` where the flat ``values`` are nonzero (an int
    count: a float sum would chain every add on the last)."""
    count = 0
    for k in range(start, start + length):
        if values[runs[k]]:
            count += 1
    return count


# ----- distance fields (gcs.belief.PathGraph) on the same heaps ---------------------------------


@njit(cache=True, nogil=True)
def _shortest_distances(
    indptr: np.ndarray,
    indices: np.ndarray,
    lengths: np.ndarray,
    sources: np.ndarray,
    limit: float,
    dist: np.ndarray,
) -> None:
    """Dijkstra from ``sources`` (all at 0) into ``dist`` (V,), inf beyond ``limit``.

    A binary heap of (distance, node) with stale entries skipped. Each node's distance is the
    least of its settled neighbours' distance plus the edge, whatever the order of equal
    distances, so it is scipy's ``dijkstra(..., min_only=True, limit=limit)`` to the bit.
    """
    n = indptr.shape[0] - 1
    dist[:] = np.inf
    done = np.zeros(n, dtype=np.bool_)
    capacity = indices.shape[0] + sources.shape[0] + 1
    heap_d = np.empty(capacity)
    heap_v = np.empty(capacity, dtype=np.int64)
    size = 0
    for s in sources:
        if dist[s] != 0.0:
            dist[s] = 0.0
            size = _heap_push(heap_d, heap_v, size, 0.0, s)
    while size > 0:
        du, u, size = _heap_pop(heap_d, heap_v, size)
        if done[u]:
            continue
        done[u] = True
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            if done[v]:
                continue
            nd = du + lengths[e]
            if nd < dist[v] and nd <= limit:
                dist[v] = nd
                size = _heap_push(heap_d, heap_v, size, nd, v)


@njit(cache=True, nogil=True)
def distance_fields(
    indptr: np.ndarray,
    indices: np.ndarray,
    lengths: np.ndarray,
    sources: np.ndarray,
    limit: float,
) -> np.ndarray:
    """One field (K, V) per source node of ``sources`` (K,); a source of −1 gives a field of
    inf. Releases the GIL: the engine traces a plan's fields on a worker thread."""
    out = np.empty((sources.shape[0], indptr.shape[0] - 1))
    for k in range(sources.shape[0]):
        if sources[k] < 0:
            out[k] = np.inf
        else:
            _shortest_distances(indptr, indices, lengths, sources[k : k + 1], limit, out[k])
    return out


@njit(cache=True)
def distance_field(
    indptr: np.ndarray,
    indices: np.ndarray,
    lengths: np.ndarray,
    sources: np.ndarray,
    limit: float,
) -> np.ndarray:
    """The field (V,) from the nearest of ``sources`` (nodes, all at 0)."""
    out = np.empty(indptr.shape[0] - 1)
    _shortest_distances(indptr, indices, lengths, sources, limit, out)
    return out
