"""The deployment law's equations, checked against their definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import law
from gcs.scenario import (
    AlignmentParams,
    BrakingParams,
    CoverageParams,
    RepulsionParams,
    ShillParams,
)

R, M, C0 = 5.0, 60.0, 40.0
PARAMS = CoverageParams(C0=C0, sensing_radius_m=R, sensing_peak_per_s=M)


# ----- G, γ, h ------------------------------------------------------------------------------


def test_sensing_peak_support_and_shape():
    assert law.sensing(0.0, R, M) == pytest.approx(M)  # eq. 3: peak M at the UAV
    assert law.sensing(R, R, M) == 0.0
    assert law.sensing(R + 0.1, R, M) == 0.0
    d = np.linspace(0, R, 50)
    g = law.sensing(d, R, M)
    assert np.all(np.diff(g) <= 0)  # decreasing with distance
    assert g[10] == pytest.approx(M / R**4 * (d[10] ** 2 - R**2) ** 2)


def test_sensing_gradient_matches_finite_difference():
    q = np.array([1.3, -0.7])
    qi = np.array([0.2, 0.4])
    h = 1e-6
    numeric = np.array(
        [
            (
                law.sensing(np.hypot(*(qi + e - q)), R, M)
                - law.sensing(np.hypot(*(qi - e - q)), R, M)
            )
            / (2 * h)
            for e in (np.array([h, 0]), np.array([0, h]))
        ]
    )
    assert law.sensing_gradient(qi - q, R, M) == pytest.approx(numeric, rel=1e-5)


def test_penalty_is_zero_below_zero_and_convex_above():
    x = np.array([-3.0, 0.0, 1.0, 2.0, 40.0])
    assert law.penalty(x).tolist() == [0.0, 0.0, 1.0, 8.0, 64000.0]
    assert law.penalty_derivative(x).tolist() == [0.0, 0.0, 3.0, 12.0, 4800.0]
    xs = np.linspace(0.1, C0, 100)
    assert np.all(np.diff(law.penalty_derivative(xs)) > 0)  # h'' > 0 on (0, C0]


def _footprint(qi: np.ndarray, cells: np.ndarray, visible: np.ndarray) -> law.SensingFootprint:
    return law.SensingFootprint(
        flat_index=np.arange(len(cells))[None, :],
        visible=visible[None, :],
        delta=(qi[None, :] - cells)[None],
    )


def test_coverage_accumulates_only_on_visible_cells():
    cells = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [9.0, 9.0]])
    visible = np.array([True, False, True, True])
    fp = _footprint(np.zeros(2), cells, visible)
    gamma = law.accumulate_coverage(np.zeros(4), fp, PARAMS, 0.5)
    expected = 0.5 * law.sensing(np.hypot(*cells.T), R, M) * visible
    assert gamma == pytest.approx(expected)
    assert gamma[1] == 0.0 and gamma[3] == 0.0  # hidden, and out of range


def test_coverage_velocity_is_the_gradient_of_the_error_rate():
    """u_i/k_c = −∂/∂q_i (dJ/dt): checked by central differences of J after a short step."""
    rng = np.random.default_rng(3)
    xs, ys = np.meshgrid(np.arange(-6, 6, 0.5) + 0.25, np.arange(-6, 6, 0.5) + 0.25)
    cells = np.column_stack([xs.ravel(), ys.ravel()])
    gamma = rng.uniform(0, 50, len(cells))
    visible = rng.random(len(cells)) > 0.2
    cell_area, dt, h = 0.25, 1e-4, 1e-4
    qi = np.array([0.37, -0.41])

    def error_after_step(q: np.ndarray) -> float:
        added = dt * law.sensing(np.hypot(*(q - cells).T), R, M) * visible
        return law.coverage_error(gamma + added, C0, cell_area)

    numeric = np.array(
        [
            (error_after_step(qi + e) - error_after_step(qi - e)) / (2 * h)
            for e in (np.array([h, 0.0]), np.array([0.0, h]))
        ]
    )
    u = law.coverage_velocity(gamma, _footprint(qi, cells, visible), PARAMS, 1.0, cell_area)[0]
    assert -numeric / dt == pytest.approx(u, rel=2e-3)


def test_coverage_velocity_points_towards_uncovered_cells():
    xs, ys = np.meshgrid(np.arange(-6, 6, 0.5) + 0.25, np.arange(-6, 6, 0.5) + 0.25)
    cells = np.column_stack([xs.ravel(), ys.ravel()])
    gamma = np.where(cells[:, 0] < 0, C0, 0.0)  # west covered, east bare
    fp = _footprint(np.zeros(2), cells, np.ones(len(cells), bool))
    k_c = law.coverage_gain(PARAMS, 2.5)
    u = law.coverage_velocity(gamma, fp, PARAMS, k_c, 0.25)[0]
    assert u[0] > 0 and abs(u[1]) < 1e-6 * abs(u[0])
    # k_c is scaled so the edge of an uncovered half-plane asks for v_max (within grid error).
    assert u[0] == pytest.approx(2.5, rel=0.05)


def test_traction_hysteresis():
    v_max = 2.0
    low, high = PARAMS.traction_enter_fraction * v_max, PARAMS.traction_exit_fraction * v_max
    between = 0.5 * (low + high)
    state = law.select_traction(
        np.array([False, False, True, True]),
        np.array([low / 2, between, between, 2 * high]),
        v_max,
        PARAMS,
    )
    assert state.tolist() == [True, False, True, False]


# ----- braking curve, repulsion, alignment ----------------------------------------------------


@given(
    r=st.floats(-5, 50, allow_nan=False),
    a=st.floats(0.1, 10),
    p=st.floats(0.1, 10),
)
def test_braking_curve_matches_its_definition(r, a, p):
    d = float(law.braking_curve(r, a, p))
    if r <= 0:
        assert d == 0.0
    elif r * p < a / p:
        assert d == pytest.approx(r * p)
    else:
        assert d == pytest.approx(math.sqrt(2 * a * r - a * a / (p * p)))
    assert d >= 0


@given(v=st.floats(0.0, 20.0), a=st.floats(0.1, 10), p=st.floats(0.1, 10))
def test_braking_distance_inverts_the_curve(v, a, p):
    assert float(law.braking_curve(law.braking_distance(v, a, p), a, p)) == pytest.approx(
        v, abs=1e-9, rel=1e-9
    )


@given(
    r=st.floats(-5, 50, allow_nan=False),
    a=st.floats(0.1, 10),
    p=st.floats(0.1, 10),
    hold=st.floats(0.0, 2.0),
)
def test_held_braking_curve_holds_then_brakes_within_r(r, a, p, hold):
    v = float(law.held_braking_curve(r, a, p, hold))
    if r <= 0:
        assert v == 0.0
        return
    # Flown for `hold`, then braked along D: it stops exactly within r.
    assert v * hold + law.braking_distance(v, a, p) == pytest.approx(r, rel=1e-9, abs=1e-9)
    assert v <= float(law.braking_curve(r, a, p)) + 1e-12
    if hold == 0.0:
        assert v == float(law.braking_curve(r, a, p))  # the unheld curve, to the bit


def test_setpoint_safety_slows_closing_uavs_and_a_uav_heading_for_a_wall():
    from gcs.safety import SetpointSafety
    from gcs.scenario import load_scenario

    _, mission = load_scenario("small")
    hold = 0.25
    safety = SetpointSafety(mission, 3, hold)
    b = mission.law.braking
    # UAV 2 scanned a wall 2 m east of it (every other sector saw nothing).
    sectors = mission.sensor.sectors
    ranges = np.full((1, sectors), mission.sensor.max_range_m)
    ranges[0, sectors // 4] = 2.0  # bearing 90°: east
    safety.observe(np.array([2]), np.array([[10.0, 10.0]]), ranges)
    positions = np.array([[0.0, 0.0], [2.0, 0.0], [10.0, 10.0]])
    desired = np.array([[2.5, 0.0], [-2.5, 0.0], [2.5, 0.0]])  # 0 and 1 head at each other
    v = safety.filter(np.arange(3), positions, desired, np.ones(3, bool), desired)
    closing = v[0, 0] - v[1, 0]
    cap = float(law.held_braking_curve(2.0 - b.uav_separation_m, b.accel_m_s2, b.gain_per_s, hold))
    assert closing == pytest.approx(cap, abs=1e-6)
    assert v[0, 0] == pytest.approx(-v[1, 0])  # both steered: the cut is shared
    wall = float(
        law.held_braking_curve(2.0 - b.obstacle_clearance_m, b.accel_m_s2, b.gain_per_s, hold)
    )
    assert v[2, 0] == pytest.approx(wall, abs=1e-6)
    # A UAV not steered (landing) is not slowed: the steered one takes the whole cut.
    steered = np.array([True, False])
    v = safety.filter(np.arange(2), positions[:2], desired[:2], steered, desired[:2])
    assert v[1, 0] == -2.5 and v[0, 0] - v[1, 0] == pytest.approx(cap, abs=1e-6)


def test_a_lagging_lead_slows_its_follower_and_a_pair_too_close_separates():
    """PX4 SIH, just after take-off: the lead flew 0.34 m/s of a 0.87 m/s command away from
    its follower, whose cap assumed the command, and the two came within 0.11 m."""
    from gcs.safety import SetpointSafety
    from gcs.scenario import load_scenario

    _, mission = load_scenario("small")
    b = mission.law.braking
    a, p, hold = b.accel_m_s2, b.gain_per_s, 1.25
    safety = SetpointSafety(mission, 2, hold)
    positions = np.array([[8.0, 10.0], [9.5, 10.0]])  # 0 follows 1 east, 1.5 m behind
    desired = np.array([[1.5, 0.0], [0.87, 0.0]])  # the follower (0) gains on the lead (1)
    cap = float(law.held_braking_curve(1.5 - b.uav_separation_m, a, p, hold))
    v = safety.filter(np.arange(2), positions, desired, np.ones(2, bool), desired)
    assert v[0, 0] - v[1, 0] == pytest.approx(cap, abs=1e-6)  # the commands' own cap
    measured = np.array([[0.9, 0.0], [0.34, 0.0]])  # the lead has not picked its command up
    v = safety.filter(np.arange(2), positions, desired, np.ones(2, bool), measured)
    assert v[0, 0] - v[1, 0] == pytest.approx(cap - (0.87 - 0.34), abs=1e-6)
    # A follower already faster than its command counts its excess too.
    fast = np.array([[1.8, 0.0], [0.87, 0.0]])
    v = safety.filter(np.arange(2), positions, desired, np.ones(2, bool), fast)
    assert v[0, 0] - v[1, 0] == pytest.approx(cap - 0.3, abs=1e-6)
    # Closer than the separation, hovering: pushed apart along the line, the cut shared.
    close = np.array([[8.0, 10.0], [8.7, 10.0]])  # inside the separation, outside the floor
    still = np.zeros((2, 2))
    v = safety.filter(np.arange(2), close, still, np.ones(2, bool), still)
    opening = (b.uav_separation_m - 0.7) * p / (1 + p * hold)
    assert v[1, 0] - v[0, 0] == pytest.approx(opening, abs=1e-6)
    assert v[0, 0] == pytest.approx(-v[1, 0]) and v[:, 1] == pytest.approx([0.0, 0.0])
    # Inside the floor (0.5 m: touching), the braking filter sends them apart too: its cap
    # −(floor − r)·p, lowered by the push's opening the hovering pair has not picked up yet.
    close[1, 0] = 8.5
    v = safety.filter(np.arange(2), close, still, np.ones(2, bool), still)
    push = (b.uav_separation_m - 0.5) * p / (1 + p * hold)
    floor = (b.uav_floor_m - 0.5) * p
    assert v[1, 0] - v[0, 0] == pytest.approx(push + floor, abs=1e-6)
    assert v[0, 0] == pytest.approx(-v[1, 0]) and v[:, 1] == pytest.approx([0.0, 0.0])


def test_braking_curve_is_continuous_at_the_crossover():
    a, p = 2.0, 3.0
    r_cross = a / p**2
    below = float(law.braking_curve(r_cross - 1e-9, a, p))
    above = float(law.braking_curve(r_cross + 1e-9, a, p))
    assert below == pytest.approx(above, abs=1e-6)


points = st.lists(
    st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=2, max_size=12, unique=True
)


@settings(max_examples=60)
@given(pts=points, seed=st.integers(0, 1000))
def test_repulsion_and_alignment_are_antisymmetric(pts, seed):
    positions = np.array(pts, dtype=float)
    velocities = np.random.default_rng(seed).normal(0, 2, positions.shape)
    n = len(positions)
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    swapped = pairs[:, ::-1]
    rep = law.pairwise_repulsion(positions, pairs, 1.5, 3.0)
    assert law.pairwise_repulsion(positions, swapped, 1.5, 3.0) == pytest.approx(-rep)
    align = law.pairwise_alignment(positions, velocities, pairs, AlignmentParams())
    assert law.pairwise_alignment(
        positions, velocities, swapped, AlignmentParams()
    ) == pytest.approx(-align)
    # Pairwise terms summed over the fleet cancel: no net push on the swarm.
    total = law.sum_pairwise(n, pairs, rep) + law.sum_pairwise(n, pairs, align)
    assert total.sum(axis=0) == pytest.approx(np.zeros(2), abs=1e-9)


def test_repulsion_is_linear_and_limited_to_its_range():
    positions = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 3.0]])
    pairs = np.array([[0, 1], [0, 2]])
    rep = law.pairwise_repulsion(positions, pairs, r0=1.5, p0=2.0)
    assert rep[0] == pytest.approx([-2.0 * 0.5, 0.0])  # eq. 15: p0 (r0 − r) away from j
    assert rep[1] == pytest.approx([0.0, 0.0])  # beyond r0


def test_alignment_reduces_the_velocity_difference_only_beyond_the_braking_curve():
    params = AlignmentParams(
        slack_m_s=0.2, stop_offset_m=0.5, gain=0.5, braking_gain_per_s=2.0, braking_accel_m_s2=2.0
    )
    positions = np.array([[0.0, 0.0], [2.0, 0.0]])
    pairs = np.array([[0, 1]])
    allowed = max(0.2, float(law.braking_curve(1.5, 2.0, 2.0)))
    slow = law.pairwise_alignment(positions, np.array([[0.5 * allowed, 0], [0, 0]]), pairs, params)
    assert slow == pytest.approx(np.zeros((1, 2)))
    fast = law.pairwise_alignment(positions, np.array([[allowed + 1.0, 0], [0, 0]]), pairs, params)
    assert fast[0] == pytest.approx([-0.5 * 1.0, 0.0])  # −F_s (v_ij − v_max_ij) along v_ij


# ----- saturation and the safety filter -----------------------------------------------------


@given(vx=st.floats(-50, 50), vy=st.floats(-50, 50), cx=st.floats(-3, 3), cy=st.floats(-3, 3))
def test_limit_velocity_saturates_speed_and_acceleration(vx, vy, cx, cy):
    desired = np.array([[vx, vy]])
    current = np.array([[cx, cy]])
    out = law.limit_velocity(desired, current, v_max=2.5, a_max=3.0, dt=0.1)
    assert np.hypot(*(out - current)[0]) <= 0.3 + 1e-9
    assert np.hypot(*out[0]) <= max(2.5, np.hypot(cx, cy)) + 1e-9


def test_braking_filter_caps_closing_speed_of_every_pair():
    rng = np.random.default_rng(7)
    positions = rng.uniform(0, 6, (30, 2))
    desired = rng.normal(0, 2.5, (30, 2))
    params = BrakingParams()
    steered = np.ones(30, dtype=bool)
    out = law.braking_filter(
        positions, desired, steered, np.zeros((30, 8, 2)), np.zeros((30, 8), bool), params, 2.5
    )
    pairs = law.neighbour_pairs(positions, 20.0)
    n = positions[pairs[:, 1]] - positions[pairs[:, 0]]
    r = np.hypot(*n.T)
    closing = np.sum((out[pairs[:, 0]] - out[pairs[:, 1]]) * n / r[:, None], axis=1)
    cap = law.braking_curve(r - params.uav_separation_m, params.accel_m_s2, params.gain_per_s)
    assert np.all(closing <= cap + 0.02)


def test_braking_filter_keeps_a_uav_off_a_wall():
    params = BrakingParams(obstacle_clearance_m=0.5)
    positions = np.array([[0.0, 0.0]])
    wall = np.zeros((1, 8, 2))
    wall[0, 0] = [0.0, 0.6]  # 0.6 m north
    valid = np.zeros((1, 8), bool)
    valid[0, 0] = True
    out = law.braking_filter(
        positions, np.array([[1.0, 2.5]]), np.array([True]), wall, valid, params, 2.5
    )
    assert out[0, 1] <= float(law.braking_curve(0.1, params.accel_m_s2, params.gain_per_s)) + 1e-9
    assert out[0, 0] == pytest.approx(1.0)  # sliding along the wall is untouched


def test_obstacle_points_take_the_nearest_hit_of_each_arc():
    ranges = np.full((1, 72), 8.0)
    ranges[0, 18] = 2.0  # east
    ranges[0, 20] = 1.0  # a little south of east, same arc
    pts, valid = law.nearest_obstacle_points(np.zeros((1, 2)), ranges, 8.0)
    assert valid.sum() == 1
    k = int(np.nonzero(valid[0])[0][0])
    b = math.radians(100)
    assert pts[0, k] == pytest.approx([math.sin(b), math.cos(b)])


def test_repulsion_from_obstacle_points():
    params = RepulsionParams(obstacle_range_m=1.0, obstacle_gain_per_s=2.0)
    points = np.array([[[0.5, 0.0], [5.0, 0.0]]])
    valid = np.array([[True, True]])
    v = law.obstacle_repulsion(np.zeros((1, 2)), points, valid, params)
    assert v[0] == pytest.approx([-1.0, 0.0])


def test_compiled_sensing_matches_the_array_equations():
    """gcs.kernels.sense_and_pull is eq. 6 and eq. 10 of gcs.law, in loops.

    Three UAVs: two pulling ones with overlapping footprints, which split the footprint at
    their Voronoi boundary, and one that only accumulates γ.
    """
    from gcs import kernels
    from gcs.visibility import DiscStencil

    rng = np.random.default_rng(5)
    shape, res = (40, 40), 0.5
    opaque = rng.random(shape) < 0.08
    known_free = ~opaque
    gamma = rng.uniform(0, 50, shape)
    stencil = DiscStencil(R, res)
    cells = np.array([[20, 20], [18, 23], [21, 17]])
    pulls = np.array([True, True, False])
    positions = (cells[:, ::-1] + 0.5) * res + rng.uniform(-0.2, 0.2, (3, 2))
    gamma_after = gamma.copy()
    u = kernels.sense_and_pull(
        gamma_after,
        opaque,
        known_free,
        cells,
        positions,
        pulls,
        stencil.offsets.astype(np.int64),
        stencil.parent.astype(np.int64),
        0.0,
        0.0,
        res,
        R,
        M,
        C0,
        1.0,
        0.1,
        True,
    )
    flat = cells[:, 0:1] * shape[1] + cells[:, 1:2] + stencil.flat_offsets(shape[1])[None]
    through = stencil.visible(opaque, cells)
    visible = through[:, stencil.parent] & known_free.ravel()[flat]
    cell_yx = np.stack(np.divmod(flat, shape[1]), -1)
    centres = (cell_yx[..., ::-1] + 0.5) * res
    offsets = positions[:, None, :] - centres
    fp = law.SensingFootprint(flat, visible, offsets)
    expected_gamma = law.accumulate_coverage(gamma.ravel(), fp, PARAMS, 0.1).reshape(shape)
    # Voronoi shares between the pulling UAVs 0 and 1, by cell distance; ties to UAV 0.
    d0 = ((cell_yx - cells[0]) ** 2).sum(-1)
    d1 = ((cell_yx - cells[1]) ** 2).sum(-1)
    share = np.stack([(d0 <= d1)[0], (d1 < d0)[1], np.zeros_like(d0[2], bool)])
    assert share[0].any() and (~share[0]).any()  # the footprints do overlap
    shared = law.SensingFootprint(flat, visible & share, offsets)
    expected_u = law.coverage_velocity(gamma.ravel(), shared, PARAMS, 1.0, res * res)
    assert u[:2] == pytest.approx(expected_u[:2], rel=1e-9)
    assert np.all(u[2] == 0.0)
    assert gamma_after == pytest.approx(expected_gamma, rel=1e-12)


# ----- the compiled interactions ------------------------------------------------------------

V_MAX, A_MAX, DT = 2.5, 1.5, 0.1
KEEP_RIGHT = (4.0, 0.6)


def _fleet(n: int, spread: float, seed: int) -> dict:
    """A random airborne fleet: UAVs in a square of side ``spread``, each with 8 obstacle
    points around it, about half of them valid; some UAVs unsteered, some without wall terms."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0, spread, (n, 2))
    bearing = rng.uniform(0, 2 * np.pi, (n, 8))
    reach = rng.uniform(0.2, 3.0, (n, 8))
    points = positions[:, None, :] + reach[..., None] * np.stack(
        [np.sin(bearing), np.cos(bearing)], -1
    )
    return dict(
        positions=positions,
        velocities=rng.normal(0, 1.5, (n, 2)),
        goal=rng.normal(0, 1.5, (n, 2)),
        steered=rng.random(n) < 0.8,
        obstacle_points=points,
        obstacle_valid=rng.random((n, 8)) < 0.5,
        wall_terms=rng.random(n) < 0.8,
    )


def _interaction_chain(f: dict, repulsion, alignment, shill, braking) -> np.ndarray:
    """The tick's interactions by the array functions, as DeploymentEngine.step composed them."""
    pos, steered = f["positions"], f["steered"]
    reach = max(law.interaction_reach(repulsion, alignment, braking, V_MAX), KEEP_RIGHT[0])
    pairs = law.neighbour_pairs(pos, reach)
    goal = f["goal"] + law.keep_right(pos, f["goal"], *KEEP_RIGHT, pairs)
    interaction = law.interaction_velocity(
        pos,
        np.where(steered[:, None], f["velocities"], 0.0),
        f["obstacle_points"],
        f["obstacle_valid"] & f["wall_terms"][:, None],
        repulsion,
        alignment,
        shill,
        V_MAX,
        pairs,
    )
    limited = law.limit_velocity(goal + interaction, f["velocities"], V_MAX, A_MAX, DT)
    return law.braking_filter(
        pos,
        np.where(steered[:, None], limited, 0.0),
        steered,
        f["obstacle_points"],
        f["obstacle_valid"],
        braking,
        V_MAX,
        pairs,
    )


def _interaction_step(f: dict, repulsion, alignment, shill, braking) -> np.ndarray:
    return law.interaction_step(
        f["positions"],
        f["velocities"],
        f["goal"],
        f["steered"],
        f["obstacle_points"],
        f["obstacle_valid"],
        f["wall_terms"],
        repulsion,
        alignment,
        shill,
        braking,
        V_MAX,
        A_MAX,
        DT,
        *KEEP_RIGHT,
    )


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 40), spread=st.floats(0.5, 40.0), seed=st.integers(0, 2**32 - 1))
def test_compiled_interactions_match_the_array_equations(n, spread, seed):
    """gcs.kernels' keep_right, interaction_velocity, limit_velocity and braking_filter are the
    array functions of gcs.law, in loops, on the same candidate pairs."""
    from gcs import kernels

    f = _fleet(n, spread, seed)
    pos, vel, goal, steered = f["positions"], f["velocities"], f["goal"], f["steered"]
    pts, valid = f["obstacle_points"], f["obstacle_valid"]
    rep, ali, shill, brk = RepulsionParams(), AlignmentParams(), ShillParams(), BrakingParams()
    pairs = law.neighbour_pairs(pos, 7.5).astype(np.int64)
    distance = kernels.pair_distances(pos, pairs)
    assert distance == pytest.approx(np.hypot(*(pos[pairs[:, 0]] - pos[pairs[:, 1]]).T), rel=1e-12)
    kr = kernels.keep_right(pos, goal, pairs, distance, *KEEP_RIGHT)
    assert kr == pytest.approx(law.keep_right(pos, goal, *KEEP_RIGHT, pairs), rel=1e-9)
    cutoff = 0.5 + law.braking_distance(2 * V_MAX, 2.0, 2.0)
    iv = kernels.interaction_velocity(
        pos, vel, pts, valid, pairs, distance, cutoff, 1.5, 3.0, 0.25, 0.5, 0.3, 2.0, 2.0,
        1.0, 2.0, 1.0, 0.6, 2.0, 2.0,
    )  # fmt: skip
    expected = law.interaction_velocity(pos, vel, pts, valid, rep, ali, shill, V_MAX, pairs)
    assert iv == pytest.approx(expected, rel=1e-9)
    lv = kernels.limit_velocity(goal + iv, vel, V_MAX, A_MAX, DT)
    assert lv == pytest.approx(law.limit_velocity(goal + iv, vel, V_MAX, A_MAX, DT), rel=1e-9)
    reach = 0.9 + law.braking_distance(2 * V_MAX, 2.0, 2.0)
    bf = kernels.braking_filter(
        pos, lv, steered, pts, valid, pairs, distance, reach, 0.9, 0.45, 2.0, 2.0, 0.65,
        np.zeros(len(pos)), 12,
    )  # fmt: skip
    expected = law.braking_filter(pos, lv, steered, pts, valid, brk, V_MAX, pairs)
    assert bf == pytest.approx(expected, rel=1e-9)
    # Fused positions with their σ: every pair's separation and floor widened alike.
    sigma = np.random.default_rng(seed).uniform(0.0, 0.4, len(pos))
    bf = kernels.braking_filter(
        pos, lv, steered, pts, valid, pairs, distance, reach, 0.9, 0.45, 2.0, 2.0, 0.65,
        brk.position_sigmas * sigma, 12,
    )  # fmt: skip
    expected = law.braking_filter(
        pos, lv, steered, pts, valid, brk, V_MAX, pairs, position_sigma_m=sigma
    )
    assert bf == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_uncertain_positions_brake_further_apart() -> None:
    """Two UAVs closing head on: with σ = 0.3 m each (k = 2: 0.85 m more) the filter allows a
    smaller closing speed at the same distance, and sends them apart where exact positions
    would only stop them."""
    b = BrakingParams()
    pos = np.array([[0.0, 0.0], [1.4, 0.0]])
    v = np.array([[1.0, 0.0], [-1.0, 0.0]])
    steered = np.ones(2, dtype=bool)
    pts, valid = np.zeros((2, 1, 2)), np.zeros((2, 1), dtype=bool)
    exact = law.braking_filter(pos, v, steered, pts, valid, b, V_MAX)
    fused = law.braking_filter(pos, v, steered, pts, valid, b, V_MAX, position_sigma_m=[0.3, 0.3])
    closing_exact, closing_fused = exact[0, 0] - exact[1, 0], fused[0, 0] - fused[1, 0]
    assert closing_exact > 0 > closing_fused  # 1.4 m < 0.65 + 0.85: pushed apart
    pad = b.position_sigmas * np.hypot(0.3, 0.3)
    assert closing_fused == pytest.approx((1.4 - b.uav_floor_m - pad) * b.gain_per_s)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 30), spread=st.floats(0.5, 30.0), seed=st.integers(0, 2**32 - 1))
def test_compiled_interaction_step_is_the_array_chain(n, spread, seed):
    """law.interaction_step (compiled) gives what the array functions give in turn."""
    f = _fleet(n, spread, seed)
    params = RepulsionParams(), AlignmentParams(), ShillParams(), BrakingParams()
    out = _interaction_step(f, *params)
    assert out == pytest.approx(_interaction_chain(f, *params), rel=1e-9)
    assert np.all(out[~f["steered"]] == 0.0)


@pytest.mark.parametrize(
    ("n", "spread"),
    [(1, 1.0), (2, 0.6), (2, 1.2), (2, 50.0), (3, 2.0), (12, 3.0), (40, 8.0)],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_interaction_step_with_few_pairs(n, spread, seed):
    """0 and 1 pairs, crowds, all steered or none, every obstacle point valid or none, and
    other gains: the compiled step is still the array chain, and compiles no new signature."""
    from gcs import kernels

    params = (
        RepulsionParams(uav_range_m=2.0, obstacle_range_m=1.5),
        AlignmentParams(slack_m_s=0.1, gain=0.5),
        ShillParams(speed_m_s=1.5),
        BrakingParams(uav_separation_m=0.6),
    )
    f = _fleet(n, spread, seed)
    f["velocities"] *= 3.0  # fast enough for alignment and the braking filter to act
    _interaction_step(f, *params)
    compiled = [kernels.interaction_step, kernels.keep_right, kernels.braking_filter]
    signatures = [len(k.signatures) for k in compiled]
    for steered, valid in [(None, None), (True, True), (False, False), (True, False)]:
        g = dict(f)
        if steered is not None:
            g["steered"] = np.full(n, steered)
            g["obstacle_valid"] = np.full((n, 8), valid)
        out = _interaction_step(g, *params)
        assert out == pytest.approx(_interaction_chain(g, *params), rel=1e-9)
    assert [len(k.signatures) for k in compiled] == signatures


def test_compiled_interactions_on_a_pair_and_a_wall():
    """A hand-checked case: two steered UAVs closing head on, one of them at a wall."""
    f = dict(
        positions=np.array([[0.0, 0.0], [1.2, 0.0]]),
        velocities=np.array([[1.0, 0.0], [-1.0, 0.0]]),
        goal=np.array([[2.0, 0.0], [-2.0, 0.0]]),
        steered=np.array([True, True]),
        obstacle_points=np.zeros((2, 8, 2)),
        obstacle_valid=np.zeros((2, 8), bool),
        wall_terms=np.array([True, True]),
    )
    f["obstacle_points"][0, 0] = [0.0, 0.7]
    f["obstacle_valid"][0, 0] = True
    params = RepulsionParams(), AlignmentParams(), ShillParams(), BrakingParams()
    out = _interaction_step(f, *params)
    assert out == pytest.approx(_interaction_chain(f, *params), rel=1e-9)
    # Closing at no more than the braking curve allows 1.2 m apart (0.9 m separation).
    cap = float(law.braking_curve(1.2 - 0.9, 2.0, 2.0))
    assert out[0, 0] - out[1, 0] <= cap + 1e-3
    assert out[0, 1] < 0.0  # off the wall to the north, and keeping right (south)


@settings(max_examples=25, deadline=None)
@given(
    st.integers(1, 40),
    st.integers(1, 40),
    st.floats(0.0, 0.5),
    st.integers(0, 2**32 - 1),
)
def test_chessboard_distance_is_scipys(h: int, w: int, density: float, seed: int) -> None:
    """The sight-line clearance kernel matches scipy's chessboard distance transform."""
    from scipy import ndimage

    from gcs import kernels

    solid = np.random.default_rng(seed).random((h, w)) < density
    solid[0, 0] = True  # scipy's transform needs a solid cell to measure to
    expected = ndimage.distance_transform_cdt(~solid, metric="chessboard")
    assert np.array_equal(kernels.chessboard_distance(solid), expected)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 4), st.integers(0, 2**32 - 1), st.floats(0.0, 0.6))
def test_obstacle_points_are_the_array_form(n, seed, unknown):
    """The compiled arc minimum against the array form: NaN sectors see nothing, the first
    least range of each arc wins, an arc seeing nothing is not valid."""
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.2, 9.0, (n, 72))
    ranges[rng.random(ranges.shape) < unknown] = np.nan
    ranges[rng.random(ranges.shape) < 0.2] = 8.0  # nothing there
    positions = rng.uniform(0, 50, (n, 2))
    pts, valid = law.nearest_obstacle_points(positions, ranges, 8.0)
    arcs = np.where(np.isnan(ranges), np.inf, ranges).reshape(n, 8, 9)
    best = np.argmin(arcs, axis=2)
    dist = np.take_along_axis(arcs, best[..., None], axis=2)[..., 0]
    bearing = (best + np.arange(8) * 9) * (2 * np.pi / 72)
    expected = positions[:, None, :] + dist[..., None] * np.stack(
        [np.sin(bearing), np.cos(bearing)], axis=-1
    )
    assert np.array_equal(valid, dist < 8.0 - 1e-6)
    assert np.array_equal(pts[valid], expected[valid])


def test_a_uav_that_crept_inside_the_clearance_is_pushed_back_out():
    """Only capping closing speeds would hold it there; PX4 SIH crept on through a wall."""
    from gcs.safety import SetpointSafety
    from gcs.scenario import load_scenario

    _, mission = load_scenario("small")
    b = mission.law.braking
    hold = 1.25
    safety = SetpointSafety(mission, 2, hold)
    sectors = mission.sensor.sectors
    ranges = np.full((2, sectors), mission.sensor.max_range_m)
    ranges[0, sectors // 4] = 0.2  # a wall 0.2 m east of UAV 0: inside the 0.45 m clearance
    ranges[1, sectors // 4] = 1.0  # and 1 m east of UAV 1: outside
    positions = np.array([[5.0, 5.0], [5.0, 15.0]])
    safety.observe(np.arange(2), positions, ranges)
    v = safety.filter(np.arange(2), positions, np.zeros((2, 2)), np.ones(2, bool), np.zeros((2, 2)))
    out = (b.obstacle_clearance_m - 0.2) * b.gain_per_s / (1 + b.gain_per_s * hold)
    assert v[0] == pytest.approx([-out, 0.0], abs=1e-6)  # west, away from it
    assert v[1] == pytest.approx([0.0, 0.0])
    # Told to go on east, it is still sent west; one told west keeps its command.
    told = np.array([[1.0, 0.0], [-1.0, 0.0]])
    v = safety.filter(np.arange(2), positions, told, np.ones(2, bool), told)
    assert v[0, 0] == pytest.approx(-out, abs=1e-6)
    assert v[1, 0] == -1.0


def test_the_floor_outline_is_a_wall_and_a_uav_outside_it_is_sent_back_in():
    """PX4 SIH, a second late, carried a UAV through the east wall of `small`; from outside,
    its lidar saw that wall behind it and the push-out sent it on east, out of the building."""
    from gcs.safety import SetpointSafety, outline_nearest
    from gcs.scenario import load_scenario

    _, mission = load_scenario("small")  # the 20 m square
    b = mission.law.braking
    hold = 1.25
    safety = SetpointSafety(mission, 3, hold)
    sectors = mission.sensor.sectors
    ranges = np.full((3, sectors), mission.sensor.max_range_m)
    ranges[1, 3 * sectors // 4] = 0.3  # UAV 1, outside: the wall it crossed, 0.3 m west
    positions = np.array([[19.0, 10.0], [20.3, 3.0], [10.0, 10.0]])
    safety.observe(np.arange(3), positions, ranges)

    foot, gap, inside = outline_nearest(positions, safety.outline)
    assert inside.tolist() == [True, False, True]
    assert gap == pytest.approx([1.0, 0.3, 10.0])
    assert foot[1] == pytest.approx([20.0, 3.0])

    east = np.array([[1.0, 0.0]] * 3)
    v = safety.filter(np.arange(3), positions, east, np.ones(3, bool), east)
    # No scan sees the east wall from UAV 0: the outline alone caps its closing speed there.
    cap = law.held_braking_curve(
        np.array([1.0 - b.obstacle_clearance_m]), b.accel_m_s2, b.gain_per_s, np.array([hold])
    )[0]
    assert v[0, 0] == pytest.approx(min(1.0, cap), abs=1e-6) and v[0, 0] < 1.0
    # UAV 1 goes back west whatever it was told, faster than the margin's opening speed.
    assert v[1, 0] < -(b.obstacle_clearance_m * b.gain_per_s / (1 + b.gain_per_s * hold)) + 1e-9
    assert v[1, 1] == pytest.approx(0.0, abs=1e-9)
    assert v[2] == pytest.approx([1.0, 0.0])  # far from every wall: unchanged
