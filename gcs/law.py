r"""The deployment law: pure numpy functions of the fleet state and the ground station's belief.

No I/O and no clock: time enters only as the step ``dt``. Every function is vectorised over
UAVs (and over grid cells where a grid is involved). Equation numbers refer to the paper
(``shared/paper/deployment-paper.md``); where the paper is loose or wrong, the sources it rests
on decide, and the docstring says so.

Notation: :math:`q_i` position of UAV *i* (m), :math:`v_i` its velocity (m/s), :math:`q` a grid
cell centre, :math:`d = \lVert q_i - q\rVert`.

Sensing (eq. 4)::

    G(d) = M/R⁴ · (d² − R²)²      for d ≤ R, else 0

Coverage (eq. 5–7), accumulated only on cells the UAV's sensor can see (walls block sight)::

    γ(q, t + dt) = γ(q, t) + dt · Σ_i G(‖q_i − q‖) · vis_i(q)

Penalty (eq. 8), strictly convex on (0, C0], zero with its derivatives for x ≤ 0::

    h(x) = max(0, x)³,   h'(x) = 3·max(0, x)²

Coverage velocity. The paper's eq. 10 as printed omits ∂G/∂q_i; Hussein & Stipanović (2007,
effective coverage) give the gradient form used here::

    u_i = k_c ∫ h'(C0 − γ(q)) · ∂G_i/∂q_i dq,
    ∂G_i/∂q_i = 4M/R⁴ · (d² − R²) · (q_i − q)

which points from q_i towards under-covered cells (the factor d² − R² is ≤ 0). It is the
gradient with respect to q_i of the rate −dJ/dt at which UAV i lowers the error J (eq. 8).

Traction (eq. 11–14) when the coverage velocity vanishes: towards the nearest under-covered
point q_m. Eq. 13's straight line ``−k_s (q_i − q_m)`` walks into walls on an unknown floor, so
the distance is the geodesic one and the direction follows the shortest path on the map::

    v_s = k_s · d_geo(q_i, q_m) · ê_path

Repulsion (eq. 15–16), linear, from UAVs and detected obstacle points::

    v_ij^r = p0 · (r0 − r_ij) · (q_i − q_j)/r_ij     for r_ij < r0

Alignment (eq. 17–20) with the braking curve D of Vásárhelyi et al. 2018::

    D(r, a, p) = 0 (r ≤ 0);  r·p (0 < r·p < a/p);  sqrt(2·a·r − a²/p²) otherwise
    v_ij^fmax  = max(v^f, D(r_ij − r0^f, a^f, p^f))
    v_ij^f     = −F_s · (v_ij − v_ij^fmax) · (v_i − v_j)/v_ij     for v_ij > v_ij^fmax

The paper's eq. 19 lacks the minus sign; with it the term reduces the velocity difference, as
in Vásárhelyi et al. Walls and obstacles act as virtual *shill* agents at the nearest detected
obstacle point in each octant of the UAV's scan, moving at v_shill away from the obstacle::

    v_is = (v_is − D(r_is − r0_s, a_s, p_s)) · (v_s − v_i)/v_is      for v_is > D(...)

The sum is saturated at v_max and the change of velocity per step at a_max·dt.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from . import kernels
from .scenario import (
    AlignmentParams,
    BrakingParams,
    CoverageParams,
    RepulsionParams,
    ShillParams,
)

# ----- sensing and penalty ---------------------------------------------------------------------


def sensing(d: np.ndarray, radius: float, peak: float) -> np.ndarray:
    """G(d) of eq. 4: peak ``M`` at the UAV, zero with zero slope at the sensing radius ``R``."""
    d = np.asarray(d, dtype=float)
    return np.where(d <= radius, peak / radius**4 * (d * d - radius * radius) ** 2, 0.0)


def sensing_gradient(delta: np.ndarray, radius: float, peak: float) -> np.ndarray:
    """∂G/∂q_i for ``delta = q_i − q`` (…, 2): 4M/R⁴ · (d² − R²) · (q_i − q) inside the disc."""
    d2 = np.sum(delta * delta, axis=-1)
    factor = np.where(d2 <= radius * radius, 4.0 * peak / radius**4 * (d2 - radius * radius), 0.0)
    return factor[..., None] * delta


def penalty(x: np.ndarray) -> np.ndarray:
    """h(x) = max(0, x)³."""
    return np.maximum(x, 0.0) ** 3


def penalty_derivative(x: np.ndarray) -> np.ndarray:
    """h'(x) = 3·max(0, x)²."""
    return 3.0 * np.maximum(x, 0.0) ** 2


def coverage_error(gamma: np.ndarray, C0: float, cell_area: float) -> float:
    """J = ∫ h(C0 − γ) dq over the given cells (eq. 8)."""
    return float(np.sum(penalty(C0 - gamma)) * cell_area)


def coverage_gain(params: CoverageParams, v_max: float) -> float:
    """k_c such that a UAV on the edge of an uncovered half-plane asks for ``coverage_gain``·v_max.

    There ∫ h'(C0) |∂G/∂q_i| cosθ dq over the half disc is 3·C0² · 16·M·R/15.
    """
    R, M, C0 = params.sensing_radius_m, params.sensing_peak_per_s, params.C0
    return params.coverage_gain * v_max / (3.0 * C0 * C0 * 16.0 * M * R / 15.0)


def braking_curve(r: np.ndarray, a: float, p: float) -> np.ndarray:
    """D(r, a, p) of eq. 17: the largest speed that can still stop within distance ``r``."""
    r = np.asarray(r, dtype=float)
    linear = r * p
    sqrt_part = np.sqrt(np.maximum(2.0 * a * r - a * a / (p * p), 0.0))
    return np.where(r <= 0, 0.0, np.where(linear < a / p, linear, sqrt_part))


def braking_distance(v: float, a: float, p: float) -> float:
    """Inverse of D: the distance r at which D(r, a, p) = v."""
    return v / p if v < a / p else (v * v / a + a / (p * p)) / 2.0


def held_braking_curve(r: np.ndarray, a: float, p: float, hold_s: float | np.ndarray) -> np.ndarray:
    """The largest speed v that can still stop within ``r`` when it is held ``hold_s`` first.

    A command may be flown unchanged for ``hold_s`` (the worst staleness of a setpoint)
    before braking starts, so v·hold_s + D⁻¹(v) ≤ r::

        v = r·p / (1 + p·hold_s)                               where v < a/p
        v = sqrt(a²·hold_s² + 2·a·r − a²/p²) − a·hold_s        otherwise

    With ``hold_s`` = 0 this is D(r, a, p) (eq. 17); it is continuous at v = a/p.
    """
    r = np.asarray(r, dtype=float)
    h = hold_s
    linear = r * p / (1.0 + p * h)
    sqrt_part = np.sqrt(np.maximum(a * a * h * h + 2.0 * a * r - a * a / (p * p), 0.0)) - a * h
    return np.where(r <= 0, 0.0, np.where(linear < a / p, linear, sqrt_part))


# ----- coverage --------------------------------------------------------------------------------


@dataclass(frozen=True)
class SensingFootprint:
    """Per-UAV sensed cells: flat indices (N, S), visibility (N, S), offsets q_i − q (N, S, 2)."""

    flat_index: np.ndarray
    visible: np.ndarray
    delta: np.ndarray

    def weights(self, params: CoverageParams) -> np.ndarray:
        """G_i(q)·vis_i(q) on every footprint cell (N, S)."""
        d = np.hypot(self.delta[..., 0], self.delta[..., 1])
        g = sensing(d, params.sensing_radius_m, params.sensing_peak_per_s)
        return g * self.visible


def accumulate_coverage(
    gamma: np.ndarray, footprint: SensingFootprint, params: CoverageParams, dt: float
) -> np.ndarray:
    """γ ← γ + dt · Σ_i G_i · vis_i (eq. 6 over one step); returns the new padded grid."""
    added = np.bincount(
        footprint.flat_index.ravel(),
        weights=(footprint.weights(params) * dt).ravel(),
        minlength=gamma.size,
    )
    return gamma + added.reshape(gamma.shape)


def coverage_velocity(
    gamma: np.ndarray,
    footprint: SensingFootprint,
    params: CoverageParams,
    k_c: float,
    cell_area: float,
    share: np.ndarray | None = None,
) -> np.ndarray:
    """u_i = k_c Σ_q h'(C0 − γ(q)) · ∂G_i/∂q_i · vis_i(q) · ΔA  (eq. 10, gradient form).

    ``share`` (N, S) optionally restricts each UAV's sum to its own cells (its Voronoi share).
    """
    mask = footprint.visible if share is None else footprint.visible & share
    weight = penalty_derivative(params.C0 - gamma.ravel()[footprint.flat_index]) * mask
    grad = sensing_gradient(footprint.delta, params.sensing_radius_m, params.sensing_peak_per_s)
    return k_c * cell_area * np.einsum("ns,nsk->nk", weight, grad)


def select_traction(
    traction: np.ndarray, coverage_speed: np.ndarray, v_max: float, params: CoverageParams
) -> np.ndarray:
    """Hysteresis of eq. 14: enter traction below the low threshold, leave above the high one."""
    enter = coverage_speed < params.traction_enter_fraction * v_max
    leave = coverage_speed > params.traction_exit_fraction * v_max
    return np.where(traction, ~leave, enter)


def traction_velocity(
    positions: np.ndarray,
    waypoints: np.ndarray,
    path_distance: np.ndarray,
    k_s: float,
) -> np.ndarray:
    """v_s = k_s · d_geo · ê towards the next path waypoint (eq. 13 with geodesic distance).

    Rows whose ``path_distance`` is not finite (no reachable target) get zero.
    """
    heading = waypoints - positions
    norm = np.hypot(heading[:, 0], heading[:, 1])
    ok = np.isfinite(path_distance) & (norm > 1e-9)
    unit = np.where(ok[:, None], heading / np.maximum(norm, 1e-9)[:, None], 0.0)
    speed = np.where(ok, k_s * np.maximum(path_distance, norm), 0.0)
    return unit * speed[:, None]


# ----- interactions ----------------------------------------------------------------------------


def neighbour_pairs(
    positions: np.ndarray, cutoff: float, candidates: np.ndarray | None = None
) -> np.ndarray:
    """(P, 2) index pairs i < j closer than ``cutoff``, among ``candidates`` pairs if given.

    One k-d tree query for a wide cutoff can serve every narrower one through ``candidates``.
    """
    if candidates is not None:
        gap = positions[candidates[:, 0]] - positions[candidates[:, 1]]
        return candidates[np.hypot(gap[:, 0], gap[:, 1]) < cutoff]
    if len(positions) < 2:
        return np.zeros((0, 2), dtype=np.intp)
    return cKDTree(positions).query_pairs(cutoff, output_type="ndarray")


def pairwise_repulsion(
    positions: np.ndarray, pairs: np.ndarray, r0: float, p0: float
) -> np.ndarray:
    """Per-pair v_ij^r (eq. 15) for pairs (P, 2); v_ji^r is its negative."""
    i, j = pairs[:, 0], pairs[:, 1]
    diff = positions[i] - positions[j]
    r = np.hypot(diff[:, 0], diff[:, 1])
    magnitude = np.where(r < r0, p0 * (r0 - r), 0.0)
    return magnitude[:, None] * diff / np.maximum(r, 1e-9)[:, None]


def pairwise_alignment(
    positions: np.ndarray, velocities: np.ndarray, pairs: np.ndarray, params: AlignmentParams
) -> np.ndarray:
    """Per-pair v_ij^f (eq. 18–19, sign per Vásárhelyi et al.); v_ji^f is its negative."""
    i, j = pairs[:, 0], pairs[:, 1]
    r = np.hypot(*(positions[i] - positions[j]).T)
    dv = velocities[i] - velocities[j]
    speed = np.hypot(dv[:, 0], dv[:, 1])
    allowed = np.maximum(
        params.slack_m_s,
        braking_curve(
            r - params.stop_offset_m, params.braking_accel_m_s2, params.braking_gain_per_s
        ),
    )
    excess = np.where(speed > allowed, params.gain * (speed - allowed), 0.0)
    return -excess[:, None] * dv / np.maximum(speed, 1e-9)[:, None]


def sum_pairwise(n: int, pairs: np.ndarray, per_pair: np.ndarray) -> np.ndarray:
    """Σ_j v_ij for every i, given antisymmetric per-pair terms (eq. 16, 20)."""
    out = np.empty((n, 2))
    for k in range(2):
        out[:, k] = np.bincount(pairs[:, 0], per_pair[:, k], n) - np.bincount(
            pairs[:, 1], per_pair[:, k], n
        )
    return out


def obstacle_repulsion(
    positions: np.ndarray, points: np.ndarray, valid: np.ndarray, params: RepulsionParams
) -> np.ndarray:
    """Σ_k eq. 15 from detected obstacle points (N, K, 2) with mask (N, K)."""
    diff = positions[:, None, :] - points
    r = np.hypot(diff[..., 0], diff[..., 1])
    r0 = params.obstacle_range_m
    magnitude = np.where(valid & (r < r0), params.obstacle_gain_per_s * (r0 - r), 0.0)
    return np.sum(magnitude[..., None] * diff / np.maximum(r, 1e-9)[..., None], axis=1)


def shill_alignment(
    positions: np.ndarray,
    velocities: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray,
    params: ShillParams,
) -> np.ndarray:
    """Σ_s alignment to shill agents at obstacle points (N, K, 2), moving away at v_shill."""
    away = positions[:, None, :] - points
    r = np.hypot(away[..., 0], away[..., 1])
    v_shill = params.speed_m_s * away / np.maximum(r, 1e-9)[..., None]
    dv = v_shill - velocities[:, None, :]
    speed = np.hypot(dv[..., 0], dv[..., 1])
    allowed = braking_curve(
        r - params.stop_offset_m, params.braking_accel_m_s2, params.braking_gain_per_s
    )
    excess = np.where(valid & (speed > allowed), speed - allowed, 0.0)
    return np.sum(excess[..., None] * dv / np.maximum(speed, 1e-9)[..., None], axis=1)


def nearest_obstacle_points(
    scan_positions: np.ndarray, ranges: np.ndarray, max_range: float, groups: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest detected point in each of ``groups`` equal arcs of every scan.

    ``ranges`` (N, K) by sector clockwise from north, NaN where a sector is unknown; returns
    points (N, groups, 2) in the scenario frame and a validity mask (N, groups) (False where
    the arc saw nothing).
    """
    ranges = np.ascontiguousarray(ranges, dtype=float)
    return kernels.nearest_obstacle_points(
        np.ascontiguousarray(scan_positions, dtype=float), ranges,
        _sector_units(ranges.shape[1]), groups, max_range,
    )  # fmt: skip


@functools.cache
def _sector_units(sectors: int) -> np.ndarray:
    """Unit vectors (sectors, 2) of the scan sectors, clockwise from north."""
    bearing = np.arange(sectors) * (2 * np.pi / sectors)
    return np.stack([np.sin(bearing), np.cos(bearing)], axis=-1)


# ----- composition -----------------------------------------------------------------------------


def limit_velocity(
    desired: np.ndarray, current: np.ndarray, v_max: float, a_max: float, dt: float
) -> np.ndarray:
    """Saturate |v| at v_max, then bound the change from ``current`` by a_max·dt."""
    norm = np.hypot(desired[:, 0], desired[:, 1])
    desired = desired * np.minimum(1.0, v_max / np.maximum(norm, 1e-12))[:, None]
    change = desired - current
    step = np.hypot(change[:, 0], change[:, 1])
    change = change * np.minimum(1.0, a_max * dt / np.maximum(step, 1e-12))[:, None]
    return current + change


BRAKING_ITERATIONS = 12


def keep_right(
    positions: np.ndarray,
    goal: np.ndarray,
    reach: float,
    speed: float,
    candidates: np.ndarray | None = None,
) -> np.ndarray:
    """Sidestep to the right of oncoming UAVs (not in the paper).

    Two UAVs heading at each other down a corridor are held apart by repulsion and the
    braking filter and would stop face to face; like people in a corridor, each steps to its
    right. UAV i sidesteps, at ``speed``, for each UAV j within ``reach`` that is ahead of it
    and whose goal points back at it:
    ``(q_j − q_i)·g_i > 0`` and ``g_i·g_j < 0``; the step is g_i turned 90° clockwise.
    """
    out = np.zeros_like(goal)
    pairs = neighbour_pairs(positions, reach, candidates)
    if len(pairs) == 0:
        return out
    i, j = pairs[:, 0], pairs[:, 1]
    gap = positions[j] - positions[i]
    meeting = (
        (np.sum(goal[i] * goal[j], axis=1) < 0)
        & (np.sum(gap * goal[i], axis=1) > 0)
        & (np.sum(-gap * goal[j], axis=1) > 0)
    )
    norm = np.hypot(goal[:, 0], goal[:, 1])
    right = np.stack([goal[:, 1], -goal[:, 0]], axis=1) / np.maximum(norm, 1e-9)[:, None]
    for a in (i[meeting], j[meeting]):
        np.add.at(out, a, speed * right[a])
    size = np.hypot(out[:, 0], out[:, 1])
    return out * np.minimum(1.0, speed / np.maximum(size, 1e-12))[:, None]


def interaction_reach(
    repulsion: RepulsionParams, alignment: AlignmentParams, braking: BrakingParams, v_max: float
) -> float:
    """The farthest any pairwise term of the law reaches: one neighbour query serves all."""
    return max(
        repulsion.uav_range_m,
        alignment.stop_offset_m
        + braking_distance(2 * v_max, alignment.braking_accel_m_s2, alignment.braking_gain_per_s),
        braking.uav_separation_m
        + braking_distance(2 * v_max, braking.accel_m_s2, braking.gain_per_s),
    )


def braking_filter(
    positions: np.ndarray,
    desired: np.ndarray,
    steered: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    params: BrakingParams,
    v_max: float,
    candidates: np.ndarray | None = None,
    hold_s: float | np.ndarray = 0.0,
    measured: np.ndarray | None = None,
    position_sigma_m: np.ndarray | None = None,
) -> np.ndarray:
    """Cap every closing speed at what the braking curve allows (a safety filter).

    For UAVs i, j at distance r with unit vector n from i to j, the closing speed
    s = (v_i − v_j)·n may not exceed D(r − r_sep, a, p) (eq. 17), nor −(r_floor − r)·p where
    r < r_floor (``uav_floor_m``: there the pair is sent apart). The excess is removed along
    n, shared between the two when both are steered, taken by the steered one otherwise.
    Detected obstacle points are static neighbours with clearance r_obs. This is eq. 19's
    rule on the commanded velocity instead of the measured one, radial only and at full gain:
    with a ≤ the vehicle's acceleration it keeps UAVs from touching however the other terms
    add up. With ``hold_s`` > 0 the caps are :func:`held_braking_curve`'s: safe for a command
    flown unchanged that long before the next one can brake it. ``hold_s`` may be one value
    per UAV (N,): a vehicle that follows its commands late holds them longer; a pair takes
    the longer hold of its two.

    With ``measured`` velocities m (N, 2) (the I/O-side filter, ``gcs.safety``), a vehicle that
    has not yet picked up its command (a take-off transition, a late autopilot: PX4 SIH's lead
    vehicle flew 0.34 m/s of a 0.87 m/s command away from its follower) closes faster than its
    command says. The cap of each pair is lowered by the shortfall of both in opening it,

        cap ← cap − max(0, (m_i − v_i)·n) − max(0, (v_j − m_j)·n)

    with v the desired commands.
    """
    v = desired.copy()
    a, p = params.accel_m_s2, params.gain_per_s
    hold = np.broadcast_to(np.asarray(hold_s, dtype=float), (len(positions),))
    longest = float(hold.max()) if len(hold) else 0.0
    pad = _separation_pad(params, position_sigma_m, len(positions))
    reach = params.uav_separation_m + braking_distance(2 * v_max, a, p) + 2 * v_max * longest
    pairs = neighbour_pairs(
        positions, reach + math.sqrt(2.0) * float(pad.max(initial=0.0)), candidates
    )
    # Contiguous whatever the pair count: one compiled signature of the kernel below, so no
    # compile mid-flight when a single pair comes along.
    i, j = np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])
    n = positions[j] - positions[i]
    r = np.hypot(n[:, 0], n[:, 1])
    n /= np.maximum(r, 1e-9)[:, None]
    extra = np.hypot(pad[i], pad[j])  # k σ of the pair's relative position
    near = r < reach + extra  # each pair's own padded reach, as the kernel cuts it
    i, j, n, r, extra = i[near], j[near], n[near], r[near], extra[near]
    hold_ij = np.maximum(hold[i], hold[j])
    cap = held_braking_curve(r - params.uav_separation_m - extra, a, p, hold_ij)
    floor = params.uav_floor_m + extra
    cap = np.where(r < floor, (r - floor) * p, cap)  # sent apart
    if measured is not None:
        lag_i = np.einsum("pk,pk->p", measured[i] - desired[i], n)
        lag_j = np.einsum("pk,pk->p", desired[j] - measured[j], n)
        cap = cap - np.maximum(lag_i, 0.0) - np.maximum(lag_j, 0.0)
    both = steered[i] & steered[j]
    share_i = np.where(both, 0.5, np.where(steered[i], 1.0, 0.0))
    share_j = np.where(both, 0.5, np.where(steered[j], 1.0, 0.0))
    toward = obstacle_points - positions[:, None, :]
    d = np.hypot(toward[..., 0], toward[..., 1])
    unit = toward / np.maximum(d, 1e-9)[..., None]
    wall_cap = held_braking_curve(d - params.obstacle_clearance_m, a, p, hold[:, None])
    walls = obstacle_valid & steered[:, None]
    # Crowds and walls couple the constraints: relax them all together until none is broken.
    kernels.relax_closing_speeds(
        v, i, j, n, np.ascontiguousarray(cap), share_i, share_j, unit, wall_cap, walls,
        BRAKING_ITERATIONS,
    )  # fmt: skip
    return v


def push_pairs_apart(
    positions: np.ndarray,
    desired: np.ndarray,
    steered: np.ndarray,
    params: BrakingParams,
    hold_s: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Desired velocities (N, 2) with every pair closer than r_sep sent apart: for UAVs i, j at
    r < r_sep, n the unit vector from i to j, the pair's closing speed (v_i − v_j)·n is cut
    to the opening speed −(r_sep − r)·p / (1 + p·h) (the held curve's linear part continued
    inside the separation, h the pair's longer hold), shared as :func:`braking_filter` shares
    a cut. The braking filter caps closing speeds at zero there and would hold a pair that got
    too close where it is; a late autopilot does let one in. Only in the I/O-side filter: the
    engine's vehicles follow its commands, and separating them there moved stations off their
    sites (paper seed 5: 71 stations, not localisable, against 66). Apply before
    :func:`braking_filter`.
    """
    pairs = neighbour_pairs(positions, params.uav_separation_m)
    if len(pairs) == 0:
        return desired
    hold = np.broadcast_to(np.asarray(hold_s, dtype=float), (len(positions),))
    p = params.gain_per_s
    v = desired.copy()
    i, j = pairs[:, 0], pairs[:, 1]
    n = positions[j] - positions[i]
    r = np.hypot(n[:, 0], n[:, 1])
    n /= np.maximum(r, 1e-9)[:, None]
    opening = (params.uav_separation_m - r) * p / (1.0 + p * np.maximum(hold[i], hold[j]))
    excess = np.maximum(np.einsum("pk,pk->p", v[i] - v[j], n) + opening, 0.0)
    both = steered[i] & steered[j]
    share_i = np.where(both, 0.5, np.where(steered[i], 1.0, 0.0))
    share_j = np.where(both, 0.5, np.where(steered[j], 1.0, 0.0))
    np.add.at(v, i, -(excess * share_i)[:, None] * n)
    np.add.at(v, j, (excess * share_j)[:, None] * n)
    return v


def push_out_of_margin(
    positions: np.ndarray,
    desired: np.ndarray,
    steered: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    params: BrakingParams,
    hold_s: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Desired velocities (N, 2) of steered UAVs that are inside an obstacle's clearance, sent
    out of it: for each detected point at d < r_obs, with u the unit vector away from it, any
    part of v towards it is dropped and the way out added,

        v ← v + u·max(−v·u, 0) + u·(r_obs − d)·p / (1 + p·h)

    the braking curve's linear part continued inside the margin (the held curve of
    :func:`held_braking_curve` at r = d − r_obs < 0, negated). The braking filter only caps
    closing speeds, so alone it holds a vehicle that crept in where it is; a real autopilot
    does creep in: PX4 SIH's velocity integrator, wound up by a long approach, kept a vehicle
    moving 0.2 m/s towards a wall for three seconds of zero setpoints, and through it
    (docs/vehicle_response.md). Apply before :func:`braking_filter`, which keeps the sum safe.
    """
    hold = np.broadcast_to(np.asarray(hold_s, dtype=float), (len(positions),))
    toward = obstacle_points - positions[:, None, :]
    d = np.hypot(toward[..., 0], toward[..., 1])
    inside = obstacle_valid & steered[:, None] & (d < params.obstacle_clearance_m)
    if not inside.any():
        return desired
    p = params.gain_per_s
    speed = (params.obstacle_clearance_m - d) * p / (1.0 + p * hold[:, None])
    away = -toward / np.maximum(d, 1e-9)[..., None]
    v = desired.copy()
    for k in range(obstacle_points.shape[1]):  # a few arcs: one point each
        rows = np.flatnonzero(inside[:, k])
        u = away[rows, k]
        closing = np.maximum(-np.einsum("ij,ij->i", v[rows], u), 0.0)
        v[rows] += u * (closing + speed[rows, k])[:, None]
    return v


def interaction_velocity(
    positions: np.ndarray,
    velocities: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    repulsion: RepulsionParams,
    alignment: AlignmentParams,
    shill: ShillParams,
    v_max: float,
    candidates: np.ndarray | None = None,
) -> np.ndarray:
    """Repulsion + alignment between all UAVs, plus repulsion and shill terms from obstacles."""
    cutoff = max(
        repulsion.uav_range_m,
        alignment.stop_offset_m
        + braking_distance(2 * v_max, alignment.braking_accel_m_s2, alignment.braking_gain_per_s),
    )
    pairs = neighbour_pairs(positions, cutoff, candidates)
    n = len(positions)
    v = sum_pairwise(
        n,
        pairs,
        pairwise_repulsion(positions, pairs, repulsion.uav_range_m, repulsion.uav_gain_per_s),
    )
    v += sum_pairwise(n, pairs, pairwise_alignment(positions, velocities, pairs, alignment))
    v += obstacle_repulsion(positions, obstacle_points, obstacle_valid, repulsion)
    v += shill_alignment(positions, velocities, obstacle_points, obstacle_valid, shill)
    return v


def interaction_step(
    positions: np.ndarray,
    velocities: np.ndarray,
    goal: np.ndarray,
    steered: np.ndarray,
    obstacle_points: np.ndarray,
    obstacle_valid: np.ndarray,
    wall_terms: np.ndarray,
    repulsion: RepulsionParams,
    alignment: AlignmentParams,
    shill: ShillParams,
    braking: BrakingParams,
    v_max: float,
    a_max: float,
    dt: float,
    keep_right_reach: float,
    keep_right_speed: float,
    position_sigma_m: np.ndarray | None = None,
) -> np.ndarray:
    """Commanded velocities (N, 2) from the goal velocities, by the law's interactions in turn.

    ``position_sigma_m`` (N,): each position's σ (a fused estimate's); the braking filter
    then keeps pairs ``braking.position_sigmas`` σ of their relative position further apart.

    ``keep_right`` is added to ``goal``, then ``interaction_velocity``; ``limit_velocity``
    saturates the sum against the measured ``velocities``; ``braking_filter`` has the last
    word. UAVs not ``steered`` count as still for alignment and are commanded zero; obstacle
    repulsion and shill alignment act only on the ``wall_terms`` UAVs, the braking filter
    keeps every steered UAV clear of walls. One k-d tree query serves every pairwise term; the
    rest runs in the loop forms of :mod:`gcs.kernels`, which follow these functions operation
    by operation.
    """
    positions = np.ascontiguousarray(positions, dtype=float)
    reach, constants = _interaction_constants(
        repulsion, alignment, shill, braking, v_max, a_max, dt, keep_right_reach, keep_right_speed
    )
    pad = _separation_pad(braking, position_sigma_m, len(positions))
    if pad.size:
        reach += math.sqrt(2.0) * float(pad.max())
    return kernels.interaction_step(
        positions,
        np.ascontiguousarray(velocities, dtype=float),
        np.ascontiguousarray(goal, dtype=float),
        np.ascontiguousarray(steered, dtype=bool),
        np.ascontiguousarray(obstacle_points, dtype=float),
        np.ascontiguousarray(obstacle_valid, dtype=bool),
        np.ascontiguousarray(wall_terms, dtype=bool),
        pad,
        np.ascontiguousarray(neighbour_pairs(positions, reach), dtype=np.int64),
        *constants,
        BRAKING_ITERATIONS,
    )


def _separation_pad(
    braking: BrakingParams, position_sigma_m: np.ndarray | None, n: int
) -> np.ndarray:
    """(N,) k·σ_i, k = ``position_sigmas``: a pair's separation widens by √(pad_i² + pad_j²)."""
    if position_sigma_m is None:
        return np.zeros(n)
    sigma = np.nan_to_num(np.asarray(position_sigma_m, dtype=float), nan=0.0)
    return np.ascontiguousarray(braking.position_sigmas * np.maximum(sigma, 0.0))


@functools.lru_cache(maxsize=8)
def _interaction_constants(
    repulsion: RepulsionParams,
    alignment: AlignmentParams,
    shill: ShillParams,
    braking: BrakingParams,
    v_max: float,
    a_max: float,
    dt: float,
    keep_right_reach: float,
    keep_right_speed: float,
) -> tuple[float, tuple[tuple[float, ...], ...]]:
    """The neighbour reach and the kernel's parameter tuples, the same every tick.

    All floats whatever the inputs' types: one compiled signature, so no compile mid-flight
    (see braking_filter).
    """
    brake_reach = braking.uav_separation_m + braking_distance(
        2 * v_max, braking.accel_m_s2, braking.gain_per_s
    )
    cutoff = max(
        repulsion.uav_range_m,
        alignment.stop_offset_m
        + braking_distance(2 * v_max, alignment.braking_accel_m_s2, alignment.braking_gain_per_s),
    )
    reach = max(interaction_reach(repulsion, alignment, braking, v_max), keep_right_reach)
    constants = (
        (float(keep_right_reach), float(keep_right_speed)),
        (
            float(repulsion.uav_range_m),
            float(repulsion.uav_gain_per_s),
            float(repulsion.obstacle_range_m),
            float(repulsion.obstacle_gain_per_s),
        ),
        (
            float(cutoff),
            float(alignment.slack_m_s),
            float(alignment.stop_offset_m),
            float(alignment.gain),
            float(alignment.braking_accel_m_s2),
            float(alignment.braking_gain_per_s),
        ),
        (
            float(shill.speed_m_s),
            float(shill.stop_offset_m),
            float(shill.braking_accel_m_s2),
            float(shill.braking_gain_per_s),
        ),
        (float(v_max), float(a_max), float(dt)),
        (
            float(brake_reach),
            float(braking.uav_separation_m),
            float(braking.obstacle_clearance_m),
            float(braking.accel_m_s2),
            float(braking.gain_per_s),
            float(braking.uav_floor_m),
        ),
    )
    return float(reach), constants
