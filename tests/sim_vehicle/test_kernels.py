"""The compiled ground truth against the plain forms it replaces: bit for bit, or shapely."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numba import njit
from scipy.spatial import cKDTree

from sim_vehicle import kernels, uwb_model
from sim_vehicle.dynamics import Limits, limit_norm, step_velocity_tracking
from sim_vehicle.uwb_model import CHORD_EPS_M, MaterialMap
from sim_vehicle.world import (
    ObstacleSpec,
    ScenarioSpec,
    StartBoxSpec,
    World,
    bearing_unit,
    load_world,
)


def _reference_step(pos, vel, v_cmd, dt, limits):
    """The vectorised numpy step the compiled one replaced (the module docstring's equations)."""
    target = v_cmd.copy()
    target[:, :2] = limit_norm(target[:, :2], limits.v_max)
    target[:, 2] = np.clip(target[:, 2], -limits.v_down, limits.v_up)
    error = target - vel
    error[:, :2] *= min(1.0, dt / limits.velocity_lag_s) if limits.velocity_lag_s > 0 else 1.0
    new_vel = vel + limit_norm(error, limits.a_max * dt)
    new_vel[:, :2] = limit_norm(new_vel[:, :2], limits.v_max)
    new_vel[:, 2] = np.clip(new_vel[:, 2], -limits.v_down, limits.v_up)
    new_pos = pos + new_vel * dt
    grounded = new_pos[:, 2] <= 0.0
    new_pos[grounded, 2] = 0.0
    new_vel[grounded, 2] = np.maximum(new_vel[grounded, 2], 0.0)
    return new_pos, new_vel


_values = st.one_of(
    st.floats(-20, 20, allow_nan=False),
    st.sampled_from([0.0, -0.0, 1e-13, -1e-13, 2.5, -0.7, 1.0]),
)


@settings(max_examples=300, deadline=None)
@given(
    state=hnp.arrays(np.float64, st.tuples(st.integers(1, 12), st.just(9)), elements=_values),
    dt=st.sampled_from([0.1, 0.02, 0.05, 1.0]),
    lag=st.sampled_from([0.0, 0.02, 0.8]),
)
def test_velocity_tracking_is_bit_for_bit_the_numpy_step(state, dt, lag):
    pos, vel, cmd = state[:, :3].copy(), state[:, 3:6].copy(), state[:, 6:].copy()
    pos[::2, 2] = np.abs(pos[::2, 2]) * 0.01  # some vehicles at or near the floor
    limits = Limits(2.5, 3.0, 1.0, 0.7, velocity_lag_s=lag)
    want_p, want_v = _reference_step(pos, vel, cmd, dt, limits)
    got_p, got_v = step_velocity_tracking(pos, vel, cmd, dt, limits)
    assert got_p.tobytes() == want_p.tobytes()
    assert got_v.tobytes() == want_v.tobytes()


def test_a_lagging_vehicle_reaches_63_percent_of_a_step_after_one_time_constant():
    limits = Limits(2.5, 30.0, 1.0, 0.7, velocity_lag_s=0.8)
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))
    cmd = np.array([[1.0, 0.0, 0.0]])
    for _ in range(40):  # 0.8 s at 50 Hz
        pos, vel = step_velocity_tracking(pos, vel, cmd, 0.02, limits)
    assert vel[0, 0] == pytest.approx(1.0 - (1.0 - 0.02 / 0.8) ** 40)
    assert 0.6 < vel[0, 0] < 0.65
    assert vel[0, 1] == 0.0


def test_velocity_tracking_takes_strided_views_and_leaves_inputs_alone():
    rng = np.random.default_rng(3)
    big = rng.normal(0, 3, (20, 6))
    pos, vel = big[:, :3], big[:, 3:]  # not contiguous
    cmd = rng.normal(0, 4, (20, 3))
    before = big.copy()
    limits = Limits(2.0, 2.0, 1.0, 0.5)
    want = _reference_step(pos, vel, cmd, 0.1, limits)
    got = step_velocity_tracking(pos, vel, cmd, 0.1, limits)
    assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))
    assert np.array_equal(big, before)


# ----- ground-truth geometry ------------------------------------------------------------------
def _odd_world() -> World:
    """Slanted walls, a repeated vertex (a zero-length edge), vertices on shared lines."""
    spec = ScenarioSpec(
        name="odd",
        area=[(0, 0), (30, 0), (30, 10), (30, 10), (22, 24), (0, 24)],
        obstacles=[
            ObstacleSpec(polygon=[(10, 5), (14, 9), (10, 13), (6, 9)]),  # a diamond
            ObstacleSpec(polygon=[(18, 2), (25, 4), (19, 8)]),
            ObstacleSpec(rect=(0, 16, 4, 18)),  # on the west wall
            ObstacleSpec(rect=(14, 16, 18, 18)),  # in line with the one above
        ],
        start_box=StartBoxSpec(min=(1, 1), max=(5, 5)),
        uavs=3,
    )
    return World(spec)


WORLDS = {name: load_world(name) for name in ("small", "paper", "highrise")}
WORLDS["odd"] = _odd_world()


def _awkward_points(world: World, rng: np.random.Generator, count: int) -> np.ndarray:
    """Random points over (and a little beyond) the floor, plus vertices and points on edges."""
    x0, y0, x1, y1 = world.bounds
    pts = [rng.uniform((x0 - 1, y0 - 1), (x1 + 1, y1 + 1), (count, 2)), world.edge_a]
    f = rng.uniform(0, 1, (len(world.edge_a), 1))
    pts.append(world.edge_a + f * (world.edge_b - world.edge_a))
    pts.append(world.edge_a + 0.5 * (world.edge_b - world.edge_a))
    # on the lines through the vertices, where rays and segments meet vertices exactly
    v = world.edge_a[rng.integers(0, len(world.edge_a), count // 4)]
    pts.append(np.column_stack([v[:, 0], rng.uniform(y0, y1, len(v))]))
    pts.append(np.column_stack([rng.uniform(x0, x1, len(v)), v[:, 1]]))
    return np.concatenate(pts)


@njit(cache=True)
def _reference_nearest(points, edge_a, edge_b):
    """The plain form: least hypot over every segment."""
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        px, py = points[i, 0], points[i, 1]
        best = np.inf
        for e in range(edge_a.shape[0]):
            ax, ay = edge_a[e, 0], edge_a[e, 1]
            sx, sy = edge_b[e, 0] - ax, edge_b[e, 1] - ay
            ll = sx * sx + sy * sy
            f = 0.0 if ll == 0.0 else max(0.0, min(1.0, ((px - ax) * sx + (py - ay) * sy) / ll))
            best = min(best, math.hypot(ax + f * sx - px, ay + f * sy - py))
        out[i] = best
    return out


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_clearance_is_the_exact_distance_to_the_walls(name):
    world = WORLDS[name]
    pts = _awkward_points(world, np.random.default_rng(5), 3000)
    got = world.clearance(pts)
    want = _reference_nearest(pts, world.edge_a, world.edge_b)
    assert np.abs(got).tobytes() == want.tobytes()
    walls = shapely.union_all([world.area.exterior, *(o.exterior for o in world.obstacles)])
    exact = shapely.distance(walls, shapely.points(pts))
    np.testing.assert_allclose(np.abs(got), exact, rtol=0, atol=1e-9)
    free = world.is_free(pts)
    assert np.all(got[free] >= 0) and np.all(got[~free] <= 0)
    assert np.array_equal(got, np.where(free, want, -want))  # the sign is shapely's, always
    clear, inside = world.clearance_and_inside(pts)
    assert clear.tobytes() == got.tobytes()
    assert np.array_equal(inside, shapely.contains_xy(world.area, pts[:, 0], pts[:, 1]))


@settings(max_examples=300, deadline=None)
@given(
    x=st.one_of(st.floats(-1, 31), st.sampled_from([0.0, 4.0, 6.0, 10.0, 14.0, 30.0])),
    y=st.one_of(st.floats(-1, 25), st.sampled_from([0.0, 9.0, 10.0, 16.0, 18.0, 24.0])),
    nudge=st.sampled_from([0.0, 1e-12, -1e-12, 1e-8, -1e-8]),
)
def test_side_of_a_point_is_shapelys_even_next_to_a_wall(x, y, nudge):
    world = WORLDS["odd"]
    pts = np.array([[x, y], [x + nudge, y], [x, y + nudge]])
    clear, inside = world.clearance_and_inside(pts)
    assert np.array_equal(clear >= 0, world.is_free(pts) | (clear == 0))
    assert np.array_equal(np.signbit(clear), ~world.is_free(pts))
    assert np.array_equal(inside, shapely.contains_xy(world.area, pts[:, 0], pts[:, 1]))


def _reference_clear(world, a, b):
    with np.errstate(all="ignore"):
        return ~world._crossings(a, b).any(axis=1)


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_line_of_sight_is_the_vectorised_crossing_test(name):
    world = WORLDS[name]
    rng = np.random.default_rng(6)
    pts = _awkward_points(world, rng, 2000)
    a = pts[rng.integers(0, len(pts), 20000)]
    b = pts[rng.integers(0, len(pts), 20000)]
    b[:50] = a[:50]  # zero length
    b[50:100] = world.edge_b[rng.integers(0, len(world.edge_b), 50)]  # ending on a vertex
    ends = rng.integers(0, len(world.edge_a), 100)  # along a wall, and beyond it
    a[100:200], b[100:200] = world.edge_a[ends], world.edge_b[ends]
    a[200:300] = 2 * world.edge_a[ends] - world.edge_b[ends]
    b[200:300] = 2 * world.edge_b[ends] - world.edge_a[ends]
    assert np.array_equal(world.line_of_sight(a, b), _reference_clear(world, a, b))
    assert np.array_equal(world.line_of_sight(a, b[0]), _reference_clear(world, a, b[:1]))


segment_ends = st.tuples(st.floats(-1, 31), st.floats(-1, 25))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=segment_ends, q=segment_ends)
def test_line_of_sight_agrees_with_shapely(p, q):
    """Clear exactly when the segment meets no obstacle or outer wall (away from touching)."""
    world = WORLDS["odd"]
    seg = shapely.LineString([p, q]) if p != q else shapely.Point(p)
    walls = shapely.union_all([world.area.exterior, *(o.exterior for o in world.obstacles)])
    ends = shapely.points([p, q])
    vertices = shapely.points(np.concatenate([world.edge_a, world.edge_b]))
    with np.errstate(all="ignore"):  # a segment a few ulps long
        assume(shapely.distance(walls, ends).min() > 1e-6)  # an end on a wall is a touch
        assume(shapely.distance(seg, vertices).min() > 1e-6)  # grazing a corner is a touch
    ours = world.line_of_sight(np.array([p]), np.array([q]))[0]
    assert ours == (not seg.intersects(walls))


@settings(max_examples=200, deadline=None)
@given(p=segment_ends, q=segment_ends, f=st.floats(0, 1))
def test_line_of_sight_edge_cases_agree_with_the_crossing_test(p, q, f):
    """Segments from a vertex, from a point on a wall and collinear with a wall."""
    world = WORLDS["odd"]
    e = int(f * (len(world.edge_a) - 1))
    on = world.edge_a[e] + f * (world.edge_b[e] - world.edge_a[e])
    a = np.array([p, world.edge_a[e], on, on, world.edge_a[e]])
    b = np.array([q, q, q, world.edge_b[e], 2 * world.edge_b[e] - world.edge_a[e]])
    assert np.array_equal(world.line_of_sight(a, b), _reference_clear(world, a, b))


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_scan_fan_is_bit_for_bit_every_ray_tried(name):
    world = WORLDS[name]
    pts = _awkward_points(world, np.random.default_rng(7), 2000)
    sensor = world.spec.sensor
    bearings = np.deg2rad(np.arange(sensor.sectors) * sensor.increment_deg)
    every = world.raycast(pts, bearing_unit(bearings), sensor.max_range_m)
    assert world.scan(pts).tobytes() == np.maximum(every, sensor.min_range_m).tobytes()
    # and a coarser fan, with a longer reach
    fan = np.ascontiguousarray(bearing_unit(np.deg2rad(np.arange(8) * 45.0)))
    got = kernels.cast_sector_rays(pts, fan, math.pi / 4, world.edge_a, world.edge_b, 25.0)
    assert got.tobytes() == world.raycast(pts, fan, 25.0).tobytes()


def test_raycast_agrees_with_shapely_on_slanted_walls():
    world = WORLDS["odd"]
    rng = np.random.default_rng(8)
    origins = rng.uniform((0, 0), (30, 24), (80, 2))
    origins = origins[world.is_free(origins)]
    bearings = np.deg2rad(np.arange(0, 360, 5.0))
    dist = world.scan(origins)
    walls = shapely.union_all([world.area.exterior, *(o.exterior for o in world.obstacles)])
    for o, row in zip(origins, dist, strict=True):
        rays = shapely.linestrings(
            np.stack([np.broadcast_to(o, (72, 2)), o + 8.0 * bearing_unit(bearings)], 1)
        )
        hits = shapely.intersection(rays, walls)
        exact = np.where(shapely.is_empty(hits), 8.0, shapely.distance(shapely.Point(o), hits))
        np.testing.assert_allclose(row, np.maximum(exact, world.spec.sensor.min_range_m), atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    xy=hnp.arrays(
        np.float64,
        st.tuples(st.integers(2, 40), st.just(2)),
        elements=st.one_of(st.floats(0, 6), st.sampled_from([0.0, 0.3, 0.4, 0.5, 1.0, 1.5])),
    ),
    reach=st.sampled_from([0.5, 0.3, 1.0]),
)
def test_close_pairs_are_what_ckdtree_finds(xy, reach):
    members = np.arange(len(xy))
    least, pairs = kernels.close_pairs(xy, members, reach)
    tree = cKDTree(xy)
    d, _ = tree.query(xy, k=2)
    assert least == float(d[:, 1].min())
    assert {tuple(p) for p in pairs.tolist()} == tree.query_pairs(reach)
    some = members[::2]  # a subset keeps the row numbers of xy
    if len(some) > 1:
        least, pairs = kernels.close_pairs(xy, some, reach)
        sub = cKDTree(xy[some])
        assert least == float(sub.query(xy[some], k=2)[0][:, 1].min())
        assert {tuple(p) for p in pairs.tolist()} == {
            (int(some[a]), int(some[b])) for a, b in sub.query_pairs(reach)
        }


# ----- UWB model: chords through material (uwb_model.MaterialMap) ------------------------------
def _reference_inside_fraction(a, b, planes, chunk: int = 16384) -> np.ndarray:
    """The numpy Cyrus–Beck the kernel replaced: (M, P) share of each segment in each piece."""
    normal, offset = planes
    out = np.zeros((len(a), len(normal)))
    if not len(normal):
        return out
    for i in range(0, len(a), chunk):
        p, d = a[i : i + chunk], b[i : i + chunk] - a[i : i + chunk]
        num = offset[None] - np.einsum("mi,psi->mps", p, normal)
        den = np.einsum("mi,psi->mps", d, normal)
        parallel = np.abs(den) <= 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / np.where(parallel, 1.0, den)
        t_in = np.where(~parallel & (den < 0), t, -np.inf).max(axis=-1)
        t_out = np.where(~parallel & (den > 0), t, np.inf).min(axis=-1)
        outside = (parallel & (num < 0)).any(axis=-1)
        frac = np.clip(np.minimum(t_out, 1.0) - np.maximum(t_in, 0.0), 0.0, None)
        out[i : i + chunk] = np.where(outside, 0.0, frac)
    return out


def _reference_fractions(materials, a, b):
    out = _reference_inside_fraction(a, b, materials._obstacle) @ materials._owner
    inside_floor = _reference_inside_fraction(a, b, materials._floor).sum(axis=1)
    out[:, -1] = np.clip(1.0 - inside_floor, 0.0, 1.0)
    return out


def _reference_material_clear(materials, a, b):
    length = np.linalg.norm(b - a, axis=-1)
    return _reference_fractions(materials, a, b).sum(axis=1) * length <= CHORD_EPS_M


def _material_map(world: World) -> MaterialMap:
    return MaterialMap(world.area, world.obstacles)


def _lshape_world() -> World:
    """A non-convex floor and an L-shaped obstacle overlapping a rectangle: regions of several
    convex pieces (summed by ``@ owner``), a floor of several (summed by numpy)."""
    spec = ScenarioSpec(
        name="lshape",
        area=[(0, 0), (30, 0), (30, 10), (10, 10), (10, 30), (0, 30)],
        obstacles=[
            ObstacleSpec(polygon=[(12, 2), (20, 2), (20, 8), (18, 8), (18, 4), (12, 4)]),
            ObstacleSpec(rect=(16, 3, 24, 6)),  # overlaps the L: its own share is what is left
            ObstacleSpec(rect=(2, 20, 14, 22)),  # half outside the floor
        ],
        start_box=StartBoxSpec(min=(1, 1), max=(5, 5)),
        uavs=3,
    )
    return World(spec)


MATERIAL_WORLDS = {**WORLDS, "lshape": _lshape_world()}
MATERIALS = {name: _material_map(world) for name, world in MATERIAL_WORLDS.items()}


def test_worlds_cover_one_piece_and_many_piece_regions():
    assert MATERIALS["paper"]._one_piece_each and not MATERIALS["lshape"]._one_piece_each


def _assert_same_chords(materials: MaterialMap, a: np.ndarray, b: np.ndarray) -> None:
    got, want = materials.fractions(a, b), _reference_fractions(materials, a, b)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert got.tobytes() == want.tobytes()  # in fact bit for bit
    assert np.array_equal(materials.clear(a, b), _reference_material_clear(materials, a, b))


@pytest.mark.parametrize("name", sorted(MATERIAL_WORLDS))
def test_material_chords_are_the_numpy_clipping(name):
    world, materials = MATERIAL_WORLDS[name], MATERIALS[name]
    rng = np.random.default_rng(8)
    pts = _awkward_points(world, rng, 2000)
    corners = np.concatenate([materials.corners, world.edge_a])
    pts = np.concatenate([pts, corners])
    a = pts[rng.integers(0, len(pts), 20000)]
    b = pts[rng.integers(0, len(pts), 20000)]
    b[:50] = a[:50]  # zero length
    ends = rng.integers(0, len(world.edge_a), 100)  # along a wall, and beyond it
    a[100:200], b[100:200] = world.edge_a[ends], world.edge_b[ends]
    a[200:300] = 2 * world.edge_a[ends] - world.edge_b[ends]
    b[200:300] = 2 * world.edge_b[ends] - world.edge_a[ends]
    b[300:400] = a[300:400] + rng.normal(0, 1e-9, (100, 2))  # a few ulps to a nanometre
    _assert_same_chords(materials, a, b)


@pytest.mark.parametrize("name", sorted(MATERIAL_WORLDS))
def test_corner_reach_is_the_numpy_visibility(name):
    """Each point's straight distance to the corners it sees, and onward through each corner."""
    world, materials = MATERIAL_WORLDS[name], MATERIALS[name]
    v = materials.corners
    pts = _awkward_points(world, np.random.default_rng(9), 150)[:400]
    reach, onward = materials._reach(pts)
    p, q = np.repeat(pts, len(v), axis=0), np.tile(v, (len(pts), 1))
    seen = _reference_material_clear(materials, p, q)
    want = np.where(seen, np.linalg.norm(q - p, axis=1), np.inf).reshape(len(pts), len(v))
    assert reach.tobytes() == want.tobytes()
    want_onward = (materials._corner_paths[None] + want[:, None]).min(-1)
    assert onward.tobytes() == want_onward.tobytes()


def test_corner_reach_cache_keeps_the_latest_points(monkeypatch):
    """A ring of REACH_CACHE_POINTS slots: repeats and evicted points give the same rows."""
    monkeypatch.setattr(uwb_model, "REACH_CACHE_POINTS", 7)
    world = WORLDS["odd"]
    pts = _awkward_points(world, np.random.default_rng(10), 40)[:40]
    want_reach, want_onward = _material_map(world)._reach(pts)
    materials = _material_map(world)
    rng = np.random.default_rng(11)
    for size in [1, 3, 7, 8, 20, 2, 40, 5, 0, 9]:
        pick = rng.integers(0, len(pts), size)  # with repeats
        reach, onward = materials._reach(pts[pick])
        assert reach.tobytes() == want_reach[pick].tobytes()
        assert onward.tobytes() == want_onward[pick].tobytes()
        assert len(materials._reach_slot) <= 7 and len(materials._reach_rows) <= 7


material_ends = st.one_of(
    st.tuples(st.floats(-1, 31), st.floats(-1, 25)),
    st.tuples(st.sampled_from([0.0, 4.0, 6.0, 10.0, 14.0, 18.0, 30.0]), st.floats(-1, 25)),
    st.tuples(st.floats(-1, 31), st.sampled_from([0.0, 2.0, 9.0, 16.0, 18.0, 24.0])),
)


@pytest.mark.parametrize("name", ["odd", "lshape"])
@settings(max_examples=300, deadline=None)
@given(p=material_ends, q=material_ends, f=st.floats(0, 1), nudge=st.sampled_from([0.0, 1e-13]))
def test_material_chords_agree_with_numpy_on_awkward_segments(name, p, q, f, nudge):
    """Free segments, from a vertex, from a point on a wall, along a wall, a few ulps long."""
    world, materials = MATERIAL_WORLDS[name], MATERIALS[name]
    e = int(f * (len(world.edge_a) - 1))
    on = world.edge_a[e] + f * (world.edge_b[e] - world.edge_a[e])
    a = np.array([p, world.edge_a[e], on, on, world.edge_a[e], p])
    b = np.array([q, q, q, world.edge_b[e], 2 * world.edge_b[e] - world.edge_a[e], p])
    b = b + nudge
    _assert_same_chords(materials, a, b)


@pytest.mark.parametrize("name", ["odd", "paper", "lshape"])
def test_material_clear_decides_chords_at_the_limit_as_numpy_sums_them(name):
    """Segments that end CHORD_EPS_M (give or take an ulp or two) past a wall."""
    world, materials = MATERIAL_WORLDS[name], MATERIALS[name]
    mid = 0.5 * (world.edge_a + world.edge_b)
    edge = world.edge_b - world.edge_a
    keep = np.hypot(*edge.T) > 1e-3
    mid, edge = mid[keep], edge[keep]
    n = np.stack([-edge[:, 1], edge[:, 0]], axis=1) / np.hypot(*edge.T)[:, None]
    depth = CHORD_EPS_M * np.array([0.5, 1 - 1e-12, 1 - 1e-15, 1.0, 1 + 1e-15, 1 + 1e-12, 2.0])
    a, b = [], []
    for sign in (1.0, -1.0):
        for d in depth:
            a.append(mid + sign * n)
            b.append(mid - sign * d * n)
    a, b = np.concatenate(a), np.concatenate(b)
    _assert_same_chords(materials, a, b)
    state = kernels.material_free(
        a, b, *materials._obstacle, materials._obstacle_box, *materials._floor,
        materials._floor_box, 1e-6, CHORD_EPS_M,
    )  # fmt: skip
    assert (state == 2).any() and (state == 0).any() and (state == 1).any()
