"""Compiled inner loops of the simulator's ground truth (numba, cached on disk)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Relative slack around a squared-distance comparison: outside it, the comparison of the
# squares decides the same as comparing math.hypot; inside it, hypot itself is asked.
_SLACK = 1e-12


@njit(cache=True)
def _edge_offset(px: float, py: float, ax: float, ay: float, sx: float, sy: float):
    """Vector from the point to its nearest point on the segment a → a + s."""
    ll = sx * sx + sy * sy
    f = 0.0 if ll == 0.0 else max(0.0, min(1.0, ((px - ax) * sx + (py - ay) * sy) / ll))
    return ax + f * sx - px, ay + f * sy - py


@njit(cache=True)
def _within(dx: float, dy: float, reach: float, reach2: float) -> bool:
    """``math.hypot(dx, dy) <= reach``, mostly without the hypot."""
    d2 = dx * dx + dy * dy
    if d2 < reach2 * (1.0 - _SLACK):
        return True
    if d2 > reach2 * (1.0 + _SLACK):
        return False
    return math.hypot(dx, dy) <= reach


@njit(cache=True)
def _near_edges(px, py, edge_a, edge_b, max_range, near):
    """Fill ``near`` with the edges whose nearest point is within ``max_range``; the count."""
    reach2 = max_range * max_range
    count = 0
    for e in range(edge_a.shape[0]):
        ax, ay = edge_a[e, 0], edge_a[e, 1]
        dx, dy = _edge_offset(px, py, ax, ay, edge_b[e, 0] - ax, edge_b[e, 1] - ay)
        if _within(dx, dy, max_range, reach2):
            near[count] = e
            count += 1
    return count


@njit(cache=True)
def _hit(px, py, rx, ry, ax, ay, sx, sy, best):
    """Distance t along the ray to the segment if 0 < t < best (else best)."""
    denom = rx * sy - ry * sx
    if abs(denom) < 1e-12:
        return best
    qx, qy = ax - px, ay - py
    t = (qx * sy - qy * sx) / denom
    u = (qx * ry - qy * rx) / denom
    if 0.0 < t < best and 0.0 <= u <= 1.0:
        return t
    return best


@njit(cache=True)
def cast_rays(
    origins: np.ndarray,
    directions: np.ndarray,
    edge_a: np.ndarray,
    edge_b: np.ndarray,
    max_range: float,
) -> np.ndarray:
    """Exact distance (N, K) along unit rays to the nearest wall segment, capped.

    For each origin, only segments within ``max_range`` of it are tried: a ray meets
    ``p + t·r = a + u·(b − a)`` at t = ((a − p) × s)/(r × s), u = ((a − p) × r)/(r × s).
    """
    n, k = directions.shape[0], directions.shape[1]
    out = np.full((n, k), max_range)
    near = np.empty(edge_a.shape[0], dtype=np.int64)
    for i in range(n):
        px, py = origins[i, 0], origins[i, 1]
        count = _near_edges(px, py, edge_a, edge_b, max_range, near)
        for j in range(k):
            rx, ry = directions[i, j, 0], directions[i, j, 1]
            best = max_range
            for c in range(count):
                e = near[c]
                ax, ay = edge_a[e, 0], edge_a[e, 1]
                best = _hit(px, py, rx, ry, ax, ay, edge_b[e, 0] - ax, edge_b[e, 1] - ay, best)
            out[i, j] = best
    return out


@njit(cache=True)
def cast_sector_rays(
    origins: np.ndarray,
    directions: np.ndarray,
    increment: float,
    edge_a: np.ndarray,
    edge_b: np.ndarray,
    max_range: float,
) -> np.ndarray:
    """:func:`cast_rays` for one fan of K rays, ray j at bearing j·increment, shared by all origins.

    The same numbers, found faster: each nearby segment is tried only on the rays whose bearing
    lies in the angle it subtends (widened by a sector each side), and a ray's distance is the
    least t over the segments tried, whatever their order. A segment seen edge-on, or from
    (almost) on it, is tried on every ray.
    """
    n, k = origins.shape[0], directions.shape[0]
    out = np.full((n, k), max_range)
    near = np.empty(edge_a.shape[0], dtype=np.int64)
    two_pi = 2.0 * math.pi
    for i in range(n):
        px, py = origins[i, 0], origins[i, 1]
        count = _near_edges(px, py, edge_a, edge_b, max_range, near)
        for c in range(count):
            e = near[c]
            ax, ay = edge_a[e, 0], edge_a[e, 1]
            bx, by = edge_b[e, 0], edge_b[e, 1]
            sx, sy = bx - ax, by - ay
            first, last = 0, k - 1  # every ray
            ux, uy, vx, vy = ax - px, ay - py, bx - px, by - py
            la, lb = ux * ux + uy * uy, vx * vx + vy * vy
            if la > 1e-18 and lb > 1e-18:
                start = math.atan2(ux, uy)  # bearing, clockwise from north
                sweep = math.atan2(vx, vy) - start
                if sweep > math.pi:
                    sweep -= two_pi
                elif sweep < -math.pi:
                    sweep += two_pi
                if abs(sweep) < math.pi - 0.05:
                    if sweep < 0.0:
                        start, sweep = start + sweep, -sweep
                    if start < 0.0:
                        start += two_pi
                    first = math.floor(start / increment) - 1
                    last = math.ceil((start + sweep) / increment) + 1
                    if last - first >= k:
                        first, last = 0, k - 1
            for jj in range(first, last + 1):
                j = jj % k
                out[i, j] = _hit(
                    px, py, directions[j, 0], directions[j, 1], ax, ay, sx, sy, out[i, j]
                )
    return out


@njit(cache=True)
def _nearest(px: float, py: float, edge_a: np.ndarray, edge_b: np.ndarray, d2: np.ndarray) -> float:
    """Least ``math.hypot`` from the point to a segment, asked only of the few that can be least.

    The squared distance and the hypot of a segment come from the same offset (dx, dy), so they
    agree to a few ulps: every segment whose hypot could be the least has a squared distance
    within ``_SLACK`` of the least one, and only those are asked for the hypot.
    """
    m = edge_a.shape[0]
    least = np.inf
    for e in range(m):
        ax, ay = edge_a[e, 0], edge_a[e, 1]
        dx, dy = _edge_offset(px, py, ax, ay, edge_b[e, 0] - ax, edge_b[e, 1] - ay)
        d2[e] = dx * dx + dy * dy
        least = min(least, d2[e])
    bound = least * (1.0 + _SLACK) + 1e-300
    best = np.inf
    for e in range(m):
        if d2[e] <= bound:
            ax, ay = edge_a[e, 0], edge_a[e, 1]
            dx, dy = _edge_offset(px, py, ax, ay, edge_b[e, 0] - ax, edge_b[e, 1] - ay)
            best = min(best, math.hypot(dx, dy))
    return best


@njit(cache=True)
def nearest_wall_distance(points: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray) -> np.ndarray:
    """Distance (N,) from each point to the nearest wall segment: the least hypot over them."""
    out = np.empty(points.shape[0])
    d2 = np.empty(edge_a.shape[0])
    for i in range(points.shape[0]):
        out[i] = _nearest(points[i, 0], points[i, 1], edge_a, edge_b, d2)
    return out


@njit(cache=True)
def locate_points(
    points: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray, edge_owner: np.ndarray, tol: float
):
    """Wall distance and side of each point: (distance, in_area, in_obstacle, certain), all (N,).

    ``distance`` is :func:`nearest_wall_distance`. The sides come from crossing numbers: a
    ray towards +x crosses the area outline (owner −1) or an obstacle's outline (owner k ≥ 0)
    an odd number of times from inside it. Edges must come grouped by owner, area first, as
    World builds them. The crossing abscissa is a few ulps off, so the side is ``certain``
    only for a point farther than ``tol`` from every wall; for the others ask shapely.
    """
    n, m = points.shape[0], edge_a.shape[0]
    dist = nearest_wall_distance(points, edge_a, edge_b)
    in_area = np.zeros(n, dtype=np.bool_)
    in_obstacle = np.zeros(n, dtype=np.bool_)
    certain = np.empty(n, dtype=np.bool_)
    for i in range(n):
        px, py = points[i, 0], points[i, 1]
        inside = False
        for e in range(m):
            ax, ay, bx, by = edge_a[e, 0], edge_a[e, 1], edge_b[e, 0], edge_b[e, 1]
            if (ay > py) != (by > py) and px < ax + (py - ay) * (bx - ax) / (by - ay):
                inside = not inside
            if e == m - 1 or edge_owner[e + 1] != edge_owner[e]:  # the ring ends here
                if edge_owner[e] < 0:
                    in_area[i] = inside
                elif inside:
                    in_obstacle[i] = True
                inside = False
        certain[i] = dist[i] > tol
    return dist, in_area, in_obstacle, certain


@njit(cache=True)
def segments_clear(
    a: np.ndarray, b: np.ndarray, edge_a: np.ndarray, edge_b: np.ndarray
) -> np.ndarray:
    """True (M,) where segment a→b properly crosses no wall edge.

    A crossing is |r × s| > 1e-12, 0 < t < 1 and 0 ≤ u ≤ 1 for ``a + t·r = e_a + u·s``, each
    number computed as the vectorised test in ``World._crossings`` does.
    """
    out = np.empty(a.shape[0], dtype=np.bool_)
    for i in range(a.shape[0]):
        x, y = a[i, 0], a[i, 1]
        rx, ry = b[i, 0] - x, b[i, 1] - y
        clear = True
        for e in range(edge_a.shape[0]):
            sx, sy = edge_b[e, 0] - edge_a[e, 0], edge_b[e, 1] - edge_a[e, 1]
            qx, qy = edge_a[e, 0] - x, edge_a[e, 1] - y
            denom = rx * sy - ry * sx
            if abs(denom) > 1e-12:
                t = (qx * sy - qy * sx) / denom
                if t > 0.0 and t < 1.0:
                    u = (qx * ry - qy * rx) / denom
                    if u >= 0.0 and u <= 1.0:
                        clear = False
                        break
        out[i] = clear
    return out


@njit(cache=True)
def close_pairs(xy: np.ndarray, members: np.ndarray, reach: float):
    """Least distance between any two of ``members`` (rows of xy), and the pairs within reach.

    Distances are √(dx² + dy²), as scipy's cKDTree gives them; a pair is within reach when
    dx² + dy² ≤ reach², as cKDTree.query_pairs decides. Pairs (P, 2) hold row numbers of xy,
    smaller first, in ``members`` order.
    """
    m = members.shape[0]
    least = np.inf
    reach2 = reach * reach
    count = 0
    for p in range(m):
        i = members[p]
        for q in range(p + 1, m):
            j = members[q]
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            d2 = dx * dx + dy * dy
            least = min(least, d2)
            if d2 <= reach2:
                count += 1
    pairs = np.empty((count, 2), dtype=np.int64)
    if count:
        c = 0
        for p in range(m):
            i = members[p]
            for q in range(p + 1, m):
                j = members[q]
                dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
                if dx * dx + dy * dy <= reach2:
                    pairs[c, 0], pairs[c, 1] = min(i, j), max(i, j)
                    c += 1
    return math.sqrt(least), pairs


# ----- UWB model: segments through convex pieces of material (uwb_model.MaterialMap) ----------
@njit(cache=True)
def _piece_share(px, py, dx, dy, normal, offset, k):
    """Share of the segment p → p + d inside convex piece k (Cyrus–Beck against its
    half-planes nᵀx ≤ c): the numbers of MaterialMap's numpy clipping, one side at a time,
    stopping as soon as the answer is 0 (a side it lies wholly outside, or an empty interval,
    which further sides only shrink)."""
    t_in, t_out = -np.inf, np.inf
    for s in range(normal.shape[1]):
        nx, ny = normal[k, s, 0], normal[k, s, 1]
        num = offset[k, s] - (px * nx + py * ny)
        den = dx * nx + dy * ny
        if abs(den) <= 1e-12:
            if num < 0.0:
                return 0.0
            continue
        if den < 0.0:
            t_in = max(t_in, num / den)
        else:
            t_out = min(t_out, num / den)
        if max(t_in, 0.0) >= min(t_out, 1.0):
            return 0.0
    lo, hi = max(t_in, 0.0), min(t_out, 1.0)
    return hi - lo if hi > lo else 0.0


@njit(cache=True)
def _bounds(ax, ay, dx, dy, margin):
    """The segment a → a + d's bounding box widened by ``margin``, and margin·|d|, for
    :func:`_apart`."""
    bx, by = ax + dx, ay + dy
    reach = margin * math.sqrt(dx * dx + dy * dy)
    return (
        min(ax, bx) - margin,
        max(ax, bx) + margin,
        min(ay, by) - margin,
        max(ay, by) + margin,
        reach,
    )


@njit(cache=True)
def _apart(ax, ay, dx, dy, x0, x1, y0, y1, reach, box, k):
    """Piece k's bounding box (x0, y0, x1, y1) lies more than the margin from the segment
    a → a + d: beyond the segment's own box (x0…x1, y0…y1, widened by it), or wholly on one
    side of the segment's line (each corner's cross product, |d| × its distance, beyond
    ``reach`` = margin·|d|)."""
    kx0, ky0, kx1, ky1 = box[k, 0], box[k, 1], box[k, 2], box[k, 3]
    if x0 > kx1 or x1 < kx0 or y0 > ky1 or y1 < ky0:
        return True
    c0 = dx * (ky0 - ay) - dy * (kx0 - ax)
    c1 = dx * (ky0 - ay) - dy * (kx1 - ax)
    c2 = dx * (ky1 - ay) - dy * (kx0 - ax)
    c3 = dx * (ky1 - ay) - dy * (kx1 - ax)
    return min(min(c0, c1), min(c2, c3)) > reach or max(max(c0, c1), max(c2, c3)) < -reach


@njit(cache=True)
def inside_fractions(
    a: np.ndarray,
    b: np.ndarray,
    normal: np.ndarray,
    offset: np.ndarray,
    box: np.ndarray,
    margin: float,
) -> np.ndarray:
    """(M, P): the share of each segment a→b inside each convex piece.

    Equals the numpy Cyrus–Beck it replaces: ``num = c − np.einsum("mi,psi->mps", a, n)``,
    ``den = np.einsum("mi,psi->mps", b − a, n)``, sides with |den| ≤ 1e-12 parallel (and the
    segment outside if num < 0 on one), t_in/t_out the max/min of num/den over entering/leaving
    sides, share ``np.clip(min(t_out, 1) − max(t_in, 0), 0, None)``. A piece whose bounding box
    lies more than ``margin`` from the segment's is 0 without clipping (there Cyrus–Beck gives
    0 as well, the margin being far above its rounding).
    """
    m, pieces = a.shape[0], normal.shape[0]
    out = np.zeros((m, pieces))
    for i in range(m):
        ax, ay = a[i, 0], a[i, 1]
        dx, dy = b[i, 0] - ax, b[i, 1] - ay
        x0, x1, y0, y1, reach = _bounds(ax, ay, dx, dy, margin)
        for k in range(pieces):
            if not _apart(ax, ay, dx, dy, x0, x1, y0, y1, reach, box, k):
                out[i, k] = _piece_share(ax, ay, dx, dy, normal, offset, k)
    return out


@njit(cache=True)
def region_fractions(
    a: np.ndarray,
    b: np.ndarray,
    obstacle_normal: np.ndarray,
    obstacle_offset: np.ndarray,
    obstacle_box: np.ndarray,
    owner: np.ndarray,
    regions: int,
    floor_normal: np.ndarray,
    floor_offset: np.ndarray,
    floor_box: np.ndarray,
    margin: float,
) -> np.ndarray:
    """(M, R): ``MaterialMap.fractions`` where every region is one convex piece and so is the
    floor: piece k's :func:`inside_fractions` share in column owner[k] (what the one-hot
    ``@ owner`` gives), and in the last column ``np.clip(1 − floor share, 0, 1)``."""
    m = a.shape[0]
    out = np.zeros((m, regions))
    for i in range(m):
        ax, ay = a[i, 0], a[i, 1]
        dx, dy = b[i, 0] - ax, b[i, 1] - ay
        x0, x1, y0, y1, reach = _bounds(ax, ay, dx, dy, margin)
        for k in range(obstacle_normal.shape[0]):
            if not _apart(ax, ay, dx, dy, x0, x1, y0, y1, reach, obstacle_box, k):
                out[i, owner[k]] = _piece_share(ax, ay, dx, dy, obstacle_normal, obstacle_offset, k)
        inside = 0.0
        if not _apart(ax, ay, dx, dy, x0, x1, y0, y1, reach, floor_box, 0):
            inside = _piece_share(ax, ay, dx, dy, floor_normal, floor_offset, 0)
        out[i, regions - 1] = min(max(1.0 - inside, 0.0), 1.0)
    return out


@njit(cache=True, inline="always")
def _free_state(ax, ay, bx, by, on, oc, ob, fn, fc, fb, margin, above, below):
    """(state, |b − a|) of one segment for :func:`material_free`."""
    dx, dy = bx - ax, by - ay
    length = math.sqrt(dx * dx + dy * dy)
    x0, x1, y0, y1, reach = _bounds(ax, ay, dx, dy, margin)
    total = 0.0
    for k in range(on.shape[0]):
        if not _apart(ax, ay, dx, dy, x0, x1, y0, y1, reach, ob, k):
            total += _piece_share(ax, ay, dx, dy, on, oc, k)
            if total * length > above:
                return 0, length
    inside = 0.0
    for k in range(fn.shape[0]):
        if not _apart(ax, ay, dx, dy, x0, x1, y0, y1, reach, fb, k):
            inside += _piece_share(ax, ay, dx, dy, fn, fc, k)
    v = (total + min(max(1.0 - inside, 0.0), 1.0)) * length
    return (0 if v > above else 1 if v < below else 2), length


@njit(cache=True)
def material_free(
    a: np.ndarray,
    b: np.ndarray,
    obstacle_normal: np.ndarray,
    obstacle_offset: np.ndarray,
    obstacle_box: np.ndarray,
    floor_normal: np.ndarray,
    floor_offset: np.ndarray,
    floor_box: np.ndarray,
    margin: float,
    limit: float,
) -> np.ndarray:
    """(M,) int8: whether segment a→b has no more than ``limit`` metres in material.

    ``MaterialMap.clear``'s test, ``fractions(a, b).sum(axis=1) · |b − a| ≤ limit`` (shares
    from :func:`inside_fractions`; the outside of the floor is 1 − the share inside its pieces,
    clipped to [0, 1]), stopping at the first obstacle piece that settles it. 1: clear, 0: not;
    2 where the total is within 1e-9 (relative) of the limit, where another summation order
    could decide otherwise: the caller sums those as numpy does.
    """
    out = np.empty(a.shape[0], dtype=np.int8)
    above, below = limit * (1.0 + 1e-9), limit * (1.0 - 1e-9)
    for i in range(a.shape[0]):
        out[i], _ = _free_state(
            a[i, 0], a[i, 1], b[i, 0], b[i, 1], obstacle_normal, obstacle_offset, obstacle_box,
            floor_normal, floor_offset, floor_box, margin, above, below,
        )  # fmt: skip
    return out


@njit(cache=True)
def corner_sight(
    points: np.ndarray,
    corners: np.ndarray,
    obstacle_normal: np.ndarray,
    obstacle_offset: np.ndarray,
    obstacle_box: np.ndarray,
    floor_normal: np.ndarray,
    floor_offset: np.ndarray,
    floor_box: np.ndarray,
    margin: float,
    limit: float,
):
    """(U, V) distance from each point to each corner it sees, inf where hidden, and the
    (U, V) int8 :func:`material_free` state of each point→corner segment (2: undecided, its
    distance left inf for the caller). The distance is ``np.linalg.norm(corner − point)``."""
    u_count, v = points.shape[0], corners.shape[0]
    dist = np.full((u_count, v), np.inf)
    state = np.empty((u_count, v), dtype=np.int8)
    above, below = limit * (1.0 + 1e-9), limit * (1.0 - 1e-9)
    for u in range(u_count):
        px, py = points[u, 0], points[u, 1]
        for j in range(v):
            s, length = _free_state(
                px, py, corners[j, 0], corners[j, 1], obstacle_normal, obstacle_offset,
                obstacle_box, floor_normal, floor_offset, floor_box, margin, above, below,
            )  # fmt: skip
            state[u, j] = s
            if s == 1:
                dist[u, j] = length
    return dist, state


@njit(cache=True)
def shortest_detours(from_a: np.ndarray, ia: np.ndarray, via: np.ndarray, ib: np.ndarray):
    """(M,): ``(from_a[ia] + via[ib]).min(axis=1)``."""
    out = np.empty(ia.shape[0])
    for k in range(ia.shape[0]):
        best = np.inf
        ra, rb = ia[k], ib[k]
        for i in range(from_a.shape[1]):
            best = min(best, from_a[ra, i] + via[rb, i])
        out[k] = best
    return out


@njit(cache=True)
def through_corners(paths: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(U, V): ``(paths[None] + reach[:, None]).min(-1)``, the least paths[i, j] + reach[u, j]
    over j (corners the point does not see, reach inf, are skipped: they add inf)."""
    u_count, v = reach.shape[0], paths.shape[0]
    out = np.full((u_count, v), np.inf)
    for u in range(u_count):
        for j in range(v):
            r = reach[u, j]
            if r == np.inf:
                continue
            for i in range(v):
                out[u, i] = min(out[u, i], paths[i, j] + r)
    return out
