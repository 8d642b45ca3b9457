"""Ground-truth geometry, scenario validation, the belief map and line-of-sight checks."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs import kernels
from gcs.belief import BeliefMap
from gcs.scenario import load_scenario
from gcs.visibility import DiscStencil
from sim_vehicle.world import ScenarioError, World, bearing_unit, bundled_scenarios, load_world


@pytest.fixture(scope="module")
def paper() -> World:
    return load_world("paper")


def test_bundled_scenarios_load_and_are_sane():
    assert {"paper", "highrise", "small"} <= set(bundled_scenarios())
    for name in bundled_scenarios():
        world, mission = load_scenario(name)
        assert world.free_mask(world.grid()).sum() > 100
        rng = np.random.default_rng(0)
        starts = world.start_positions(world.spec.uavs, rng)
        assert len(starts) == world.spec.uavs
        assert np.all(world.clearance(starts) > world.spec.vehicle.body_radius_m)
        assert mission.uwb_los_range_m == world.spec.uwb.los_range_m


def test_paper_scenario_is_the_papers_section_4_in_metres(paper):
    spec = paper.spec
    assert paper.area.bounds == (0.0, 0.0, 70.0, 70.0)
    assert (spec.start_box.min, spec.start_box.max) == ((0.0, 55.0), (15.0, 70.0))
    assert spec.uavs == 78 and spec.initial_speed_m_s == 1.0
    _, mission = load_scenario("paper")
    assert mission.law.coverage.C0 == 40 and mission.law.relay_distance_m == 5.0
    assert len(paper.obstacles) >= 8
    assert shapely.union_all(paper.obstacles).geom_type == "MultiPolygon"  # disjoint blocks


def test_line_of_sight_agrees_with_shapely(paper):
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 70, (400, 2))
    b = rng.uniform(0, 70, (400, 2))
    ours = paper.line_of_sight(a, b)
    solid = shapely.union_all(paper.obstacles)
    theirs = ~shapely.intersects(shapely.linestrings(np.stack([a, b], 1)), solid)
    free = paper.is_free(a) & paper.is_free(b)
    assert (ours[free] == theirs[free]).mean() == 1.0


def test_obstacles_crossed_counts_distinct_blocks(paper):
    a = np.array([[1.0, 42.0], [0.5, 35.0]])
    b = np.array([[69.0, 42.0], [0.5, 50.0]])
    crossed = paper.obstacles_crossed(a, b)
    solid = paper.obstacles
    expected = [
        sum(shapely.intersects(shapely.LineString([p, q]), o) for o in solid)
        for p, q in zip(a, b, strict=True)
    ]
    assert crossed.tolist() == expected


def test_raycast_matches_exact_intersections(paper):
    rng = np.random.default_rng(2)
    origins = rng.uniform(1, 69, (60, 2))
    origins = origins[paper.is_free(origins)]
    bearings = np.deg2rad(np.arange(0, 360, 5.0))
    dist = paper.raycast(origins, bearing_unit(bearings), 8.0)
    walls = shapely.union_all([*paper.obstacles, paper.area.exterior])
    for o, row in zip(origins, dist, strict=True):
        for b, d in zip(bearings, row, strict=True):
            ray = shapely.LineString([o, o + 8.0 * bearing_unit(b)])
            hit = ray.intersection(walls)
            exact = 8.0 if hit.is_empty else shapely.distance(shapely.Point(o), hit)
            assert d == pytest.approx(exact, abs=0.1)
            assert d <= exact + 0.03  # a sensor-grade bound: never far beyond the wall


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        ("name: x\narea: [[0,0],[1,0]]\nstart_box: {min: [0,0], max: [1,1]}\nuavs: 3\n", "area"),
        (
            "name: x\narea: [[0,0],[10,0],[10,10],[0,10]]\nstart_box: {min: [0,0], max: [5,5]}\n"
            "uavs: 3\nobstacles: [{rect: [4, 4, 3, 5]}]\n",
            "obstacles.0",
        ),
        (
            "name: x\narea: [[0,0],[10,0],[10,10],[0,10]]\nstart_box: {min: [0,0], max: [5,5]}\n"
            "uavs: 3\nobstacles: [{polygon: [[1,1],[3,3],[3,1],[1,3]]}]\n",
            "obstacles.0",
        ),
        (
            "name: x\narea: [[0,0],[10,0],[10,10],[0,10]]\nstart_box: {min: [8,8], max: [12,12]}\n"
            "uavs: 3\n",
            "start_box",
        ),
        (
            "name: x\narea: [[0,0],[10,0],[10,10],[0,10]]\nstart_box: {min: [0,0], max: [5,5]}\n"
            "uavs: 3\nvehicle: {v_max_m_s: -1}\n",
            "vehicle.v_max_m_s",
        ),
        (
            "name: x\narea: [[0,0],[10,0],[10,10],[0,10]]\nstart_box: {min: [0,0], max: [5,5]}\n"
            "uavs: 3\nlaw: {coverage: {C0: nope}}\n",
            "law.coverage.C0",
        ),
        (
            "name: x\narea: [[0,0],[10,0],[10,10],[0,10]]\nstart_box: {min: [0,0], max: [5,5]}\n"
            "uavs: 3\nspeed: 3\n",
            "speed",
        ),
        ("name: [unclosed\n", "not valid YAML"),
    ],
)
def test_bad_scenario_files_name_the_field(tmp_path, yaml_text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(textwrap.dedent(yaml_text))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert message in str(err.value)
    assert str(path) in str(err.value)


def test_unknown_scenario_lists_the_bundled_ones():
    with pytest.raises(ScenarioError, match=r"bundled are .*paper"):
        load_world("nonexistent")


def test_disc_stencil_hides_cells_behind_a_wall():
    stencil = DiscStencil(4.0, 0.5)
    blocked = np.zeros((40, 40), bool)
    blocked[:, 22] = True  # a wall east of the viewpoint at (20, 20)
    vis = stencil.visible(blocked, np.array([[20, 20]]))[0]
    east_far = [(k, o) for k, o in enumerate(stencil.offsets) if o[1] >= 3]
    west = [(k, o) for k, o in enumerate(stencil.offsets) if o[1] <= -1]
    assert not any(vis[k] for k, _ in east_far)
    assert all(vis[k] for k, _ in west)


@pytest.fixture(scope="module")
def explored_small() -> tuple[World, BeliefMap]:
    """The belief learnt from scans taken all over the small room."""
    world, mission = load_scenario("small")
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    xs, ys = np.meshgrid(np.arange(0.75, 20, 1.5), np.arange(0.75, 20, 1.5))
    spots = np.column_stack([xs.ravel(), ys.ravel()])
    spots = spots[world.clearance(spots) > 0.4]
    belief.integrate_scans(spots, world.scan(spots))
    return world, belief


def test_belief_learns_free_and_occupied_space_from_scans(explored_small):
    world, belief = explored_small
    truth_free = world.free_mask(world.grid())
    known = belief.interior(belief.known_free)
    assert (known & ~truth_free).sum() == 0  # never claims an obstacle cell free
    assert known.sum() >= 0.97 * truth_free.sum()
    occupied = belief.interior(belief.occupied)
    pillar_cells = world.grid().centers[occupied]
    assert len(pillar_cells) > 0
    near = np.abs(world.clearance(pillar_cells)) < 0.8
    assert near.mean() > 0.95  # hits sit on walls and the pillar


def test_belief_line_of_sight_agrees_with_ground_truth(explored_small):
    world, belief = explored_small
    rng = np.random.default_rng(4)
    a = rng.uniform(0.5, 19.5, (3000, 2))
    b = rng.uniform(0.5, 19.5, (3000, 2))
    keep = (world.clearance(a) > 0.3) & (world.clearance(b) > 0.3)
    a, b = a[keep], b[keep]
    truth = world.line_of_sight(a, b)
    ours = belief.line_of_sight(a, b)
    assert not np.any(ours & ~truth)  # the belief never sees through the pillar
    assert (ours == truth).mean() > 0.99


def test_docs_list_every_scenario_parameter():
    from gcs.scenario import parameter_reference
    from tests.util import REPO_ROOT

    docs = (REPO_ROOT / "docs" / "scenarios.md").read_text()
    assert parameter_reference() in docs, "docs/scenarios.md is stale: regenerate its table"


def test_unknown_scan_sectors_teach_nothing():
    """NaN ranges (OBSTACLE_DISTANCE's UINT16_MAX) neither free nor occupy cells."""
    from gcs import law

    world, mission = load_scenario("small")
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    spot = np.array([[3.0, 10.0]])
    ranges = world.scan(spot)
    ranges[0, 10:30] = np.nan
    belief.integrate_scans(spot, ranges)
    known = belief.cell_centres(np.argwhere(belief.known_free | belief.occupied))
    bearing = np.degrees(np.arctan2(*(known - spot[0]).T[::-1][::-1])) % 360
    far = np.hypot(*(known - spot[0]).T) > 1.0
    assert not np.any(far & (bearing > 55) & (bearing < 140))  # sectors 11..28 stay unknown
    points, valid = law.nearest_obstacle_points(spot, ranges, 8.0)
    assert np.all(np.isfinite(points[valid]))


def test_wall_distance_kept_up_to_date_matches_ground_truth():
    """Kept up to date as scans mark surfaces, wall distance is the one computed afresh.

    It is a chessboard distance on a 0.1 m raster, capped: between the true distance to walls
    and pillar over √2 and the true distance, within a raster cell."""
    world, mission = load_scenario("small")
    cap = 1.65
    spots = np.array([[3.0, 3.0], [10.0, 4.0], [16.0, 10.0], [10.0, 16.0], [4.0, 12.0]])
    stepwise = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72, cap)
    for spot in spots:
        stepwise.integrate_scans(spot[None], world.scan(spot[None]))
        stepwise.wall_distance()
    at_once = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72, cap)
    at_once.integrate_scans(spots, world.scan(spots))
    # Scans marked together mark what one scan after another does.
    for layer in ("free", "occupied", "surface"):
        assert np.array_equal(getattr(stepwise, layer), getattr(at_once, layer)), layer
    assert np.array_equal(stepwise.wall_distance(), at_once.wall_distance())
    from_scratch = kernels.wall_distance_at_centres(
        at_once.surface, ~at_once.inside, 2, 5, at_once._wall_cap
    )
    assert np.array_equal(at_once.wall_distance(), from_scratch * 0.1)
    ours = at_once.wall_distance()
    assert ours.max() == pytest.approx(cap, abs=0.1)
    centres = at_once.centres()
    near_spot = np.hypot(*(centres[..., None, :] - spots).transpose(3, 0, 1, 2)).min(-1) < 4.0
    checked = at_once.known_free & near_spot  # walls this close were all scanned
    truth = np.minimum(world.clearance(centres[checked]), cap)
    assert checked.sum() > 200
    assert np.all(ours[checked] <= truth + 0.1 + 1e-9)
    assert np.all(ours[checked] >= truth / np.sqrt(2) - 0.1 - 1e-9)


def test_planner_views_and_exact_views_are_their_array_forms(explored_small):
    """The planner's compiled stencil views and exact views, against the array equations:
    one digital ray per stencil cell (DiscStencil.visible), and one sight line per demand cell."""
    from gcs.landing import StationPlanner

    world, belief = explored_small
    planner = StationPlanner(belief, 6.0, 2.0, 1.0, 0.6)
    rng = np.random.default_rng(8)
    positions = rng.uniform(0.5, 19.5, (60, 2))
    positions = positions[world.clearance(positions) > 0.3]
    demand = (belief.known_free & (rng.random(belief.shape) < 0.6)).astype(np.int8)
    seen, starts, gains = planner.views(positions, demand)
    seen = np.split(seen, starts[1:-1])

    stencil = planner.stencil
    cells = belief.cells_of(positions)
    flat = cells[:, 0:1] * belief.shape[1] + cells[:, 1:2] + stencil.flat_offsets(belief.shape[1])
    through = stencil.visible(belief.opaque, cells)
    expect_seen = through[:, stencil.parent] & belief.known_free.ravel()[flat]
    expect_seen[:, 0] = belief.known_free.ravel()[flat[:, 0]]
    centres = belief.cell_centres(np.stack(np.divmod(flat, belief.shape[1]), -1))
    distance = np.hypot(*(centres - positions[:, None, :]).transpose(2, 0, 1))
    expect_seen &= distance <= 6.0
    for k in range(len(positions)):
        assert np.array_equal(seen[k], flat[k][expect_seen[k]])
    assert np.array_equal(gains, (expect_seen & (demand.ravel()[flat] > 0)).sum(axis=1))

    wanted = (demand.ravel()[flat] > 0) & (distance <= 6.0)
    owner, idx = np.nonzero(wanted)
    clear = belief.line_of_sight(positions[owner], centres[owner, idx])
    exact, starts = planner.exact_views(positions, demand)
    exact = np.split(exact, starts[1:-1])
    for k in range(len(positions)):
        assert np.array_equal(exact[k], flat[k][wanted[k]][clear[owner == k]])
    expect_gains = np.bincount(owner[clear], minlength=len(positions))
    assert expect_gains.min() < expect_gains.max()  # the pillar hides cells from some


def test_path_graph_allocates_each_origin_its_nearest_target_along_a_shortest_path():
    from gcs.belief import PathGraph

    passable = np.ones((20, 30), dtype=bool)
    passable[0:15, 14] = False  # a wall with a gap at the bottom
    graph = PathGraph(passable, 0.5)
    targets = np.zeros_like(passable)
    targets[2, 28] = targets[2, 2] = targets[18, 20] = True
    origins = np.array([[2, 5], [2, 25], [10, 13]])
    dist, paths = graph.allocate(origins, targets)
    ends = [tuple(p[-1]) for p in paths]
    assert ends == [(2, 2), (2, 28), (18, 20)]  # the third is nearest to that one, round the wall
    for origin, path, d in zip(origins, paths, dist, strict=True):
        assert tuple(path[0]) == tuple(origin)
        steps = np.diff(path, axis=0)
        assert np.all(np.abs(steps).max(axis=1) == 1)  # 8-connected, no jumps
        assert passable[path[:, 0], path[:, 1]].all()
        assert np.hypot(*steps.T).sum() * 0.5 == pytest.approx(d)
        field = graph.distance(np.eye(1, passable.size, path[-1, 0] * 30 + path[-1, 1], bool)
                               .reshape(passable.shape))  # fmt: skip
        assert field[origin[0], origin[1]] == pytest.approx(d)  # and it is a shortest one


def test_station_views_are_their_array_form(explored_small):
    """Seen: known free, within r and a clear sight line. Supported: within r_core, and the
    sight line still clear with both ends moved sideways by half the margin, either way."""
    from gcs.landing import StationPlanner

    world, belief = explored_small
    planner = StationPlanner(belief, 6.0, 2.0, 1.0, 0.6)
    rng = np.random.default_rng(9)
    positions = rng.uniform(0.5, 19.5, (40, 2))
    positions = positions[world.clearance(positions) > 0.3]
    views = planner.station_views(positions)
    cells = belief.cells_of(positions)
    width = belief.shape[1]
    flat = cells[:, 0:1] * width + cells[:, 1:2] + planner.stencil.flat_offsets(width)
    shift = 0.5 * 0.6
    lost_to_shift = 0
    for k, p in enumerate(positions):
        ends = belief.cell_centres(np.stack(np.divmod(flat[k], width), -1))
        dist = np.hypot(*(ends - p).T)
        candidate = (dist <= 6.0) & belief.known_free.ravel()[flat[k]]
        clear = candidate & belief.line_of_sight(np.broadcast_to(p, ends.shape), ends)
        side = np.stack([-(ends - p)[:, 1], (ends - p)[:, 0]], 1) / np.maximum(dist, 1e-9)[:, None]
        robust = clear & (dist <= 5.4)
        for sign in (1.0, -1.0):
            moved = p + sign * shift * side
            robust &= belief.line_of_sight(moved, ends + sign * shift * side)
        assert np.array_equal(views[k][0], flat[k][clear])
        assert np.array_equal(views[k][1], flat[k][robust])
        lost_to_shift += int((clear & (dist <= 5.4) & ~robust).sum())
    assert lost_to_shift > 0  # the pillar's edges are seen but not supported


def test_descend_follows_the_steepest_neighbour_until_none_is_lower():
    from gcs.belief import PathGraph, descend

    passable = np.ones((24, 24), dtype=bool)
    passable[4:20, 12] = False
    graph = PathGraph(passable, 0.5)
    sources = np.zeros_like(passable)
    sources[12, 20] = True
    rng = np.random.default_rng(3)
    fields = np.stack([graph.distance(sources), rng.random((24, 24))]).astype(np.float32)
    cells = np.array([[12, 5], [8, 8], [12, 19], [10, 10]])
    layers = np.array([0, 0, 0, 1])
    trail = descend(fields, layers, cells, 6)
    for n in range(len(cells)):
        y, x = cells[n]
        for k in range(6):  # the rule, one step at a time
            around = [(y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
            low = min(around, key=lambda c: fields[layers[n]][c])
            if fields[layers[n]][low] < fields[layers[n]][y, x]:
                y, x = low
            assert tuple(trail[n, k + 1]) == (y, x)
    assert tuple(trail[2, -1]) == (12, 20)  # reaches the source, and stays
    values = fields[0][trail[0, :, 0], trail[0, :, 1]]
    assert np.all(np.diff(values) < 0)  # strictly downhill round the wall


def test_descent_waypoints_aim_down_the_trail_as_far_as_sight_allows(explored_small):
    """The compiled waypoints are the trail (descend), the farthest of it in sight
    (farthest_in_sight) and the field's path distance, as their array forms compose them."""
    from gcs.belief import PathGraph, descend

    world, belief = explored_small
    passable = belief.known_free & ~belief.occupied
    graph = PathGraph(passable, belief.resolution)
    rng = np.random.default_rng(5)
    sources = np.zeros_like(passable)
    sources[tuple(np.argwhere(passable)[rng.integers(0, passable.sum())])] = True
    fields = np.stack([graph.distance(sources), graph.distance(np.roll(sources, 9, axis=1))])
    fields = fields.astype(np.float32)
    positions = rng.uniform(0.3, 19.7, (80, 2))
    positions = positions[world.clearance(positions) > 0.1]
    layers = rng.integers(0, 2, len(positions))
    steps = 16  # 8 m trails: some bend round the pillar
    waypoints, path = belief.descent_waypoints(fields, layers, positions, steps)

    cells = belief.cells_of(positions)
    trail = descend(fields, layers, cells, steps)[:, 1:]
    ahead = trail[
        np.arange(len(positions)), belief.farthest_in_sight(positions, belief.cell_centres(trail))
    ]
    expect = belief.cell_centres(ahead)
    here = fields[layers, cells[:, 0], cells[:, 1]]
    there = fields[layers, ahead[:, 0], ahead[:, 1]]
    expect_path = np.where(np.isfinite(here), here, there + np.hypot(*(expect - positions).T))
    assert np.array_equal(waypoints, expect)
    assert np.array_equal(path, expect_path)
    assert (ahead != trail[:, -1]).any(axis=1).any()  # sight cuts some trails short
    assert not np.isfinite(here).all()  # and some UAVs are in cells off the graph


def test_path_waypoints_track_progress_and_aim_as_far_as_sight_allows(explored_small):
    """Own-path following: progress to the nearest of the next points, then the farthest of
    the points ahead in sight, against the array form of the same rule."""
    from gcs.deployment import ExplorationPaths

    _, belief = explored_small
    rng = np.random.default_rng(2)
    n, steps = 12, 5
    paths = ExplorationPaths(n)
    for uav in range(n):  # L-shaped paths round the pillar (x 12–13.5, y 11–12.5), of all lengths
        shift = np.array([0.0, rng.uniform(-0.3, 0.3)])
        along = np.column_stack([np.arange(9.0, 14.6, 0.5), np.full(12, 10.4)])
        up = np.column_stack([np.full(8, 14.6), np.arange(10.9, 14.6, 0.5)])
        points = np.concatenate([along, up])[: rng.integers(2, 21)]
        paths.set(uav, points + shift)
    paths.progress[:] = rng.integers(4, 10, n)
    uavs = rng.permutation(n)[:9]
    positions = paths.points[uavs, np.minimum(9, paths.length[uavs] - 1)] + rng.normal(
        0, 0.4, (9, 2)
    )

    last = paths.length[uavs] - 1
    window = np.minimum(paths.progress[uavs, None] + np.arange(paths.WINDOW), last[:, None])
    gap = np.hypot(*(paths.points[uavs[:, None], window] - positions[:, None]).transpose(2, 0, 1))
    here = window[np.arange(len(uavs)), np.argmin(gap, axis=1)]
    ahead = paths.points[
        uavs[:, None], np.minimum(here[:, None] + np.arange(1, steps + 1), last[:, None])
    ]
    expect = ahead[np.arange(len(uavs)), belief.farthest_in_sight(positions, ahead)]
    expect_remaining = paths.arc[uavs, last] - paths.arc[uavs, here]

    aim, remaining = paths.waypoints(uavs, positions, steps, belief)
    assert np.array_equal(aim, expect)
    assert np.array_equal(remaining, expect_remaining)
    assert np.array_equal(paths.progress[uavs], here)
    assert (expect != ahead[:, -1]).any()  # the pillar cuts some aims short


def test_path_graph_moves_their_lengths_and_no_corner_cutting():
    from gcs.belief import PathGraph

    passable = np.ones((5, 5), dtype=bool)
    passable[1, 2] = False
    cost = np.ones((5, 5))
    cost[3, 3] = 3.0
    graph = PathGraph(passable, 0.5, cost)
    g = graph.graph.toarray()
    node = graph.node_of.reshape(5, 5)
    assert node[1, 2] == -1 and graph.cells.size == 24
    assert np.array_equal(g, g.T)  # both directions, once each
    assert g[node[2, 2], node[2, 3]] == pytest.approx(0.5)
    assert g[node[3, 1], node[2, 0]] == pytest.approx(0.5 * np.sqrt(2))
    assert g[node[2, 2], node[3, 3]] == pytest.approx(0.5 * np.sqrt(2) * 2.0)  # mean cost 2
    assert g[node[1, 1], node[2, 2]] == 0  # would cut the blocked cell's corner
    assert g[node[1, 1], node[0, 2]] == 0  # so would this
    assert g[node[0, 0], node[2, 2]] == 0  # not neighbours
    # 72 moves on a free 5 × 5 grid, less the blocked cell's 8 and the 4 diagonals by it.
    assert (g > 0).sum() == 2 * (72 - 8 - 4)


def test_frontier_is_where_an_unknown_boundary_can_be_scanned_up_close():
    """Traversable cells within 1 m of a known-free cell next to unknown space, as a Euclidean
    distance transform would say; none once a scan was taken close to that boundary."""
    from scipy import ndimage

    from gcs.belief import SCANNED_CLOSE_M

    world, mission = load_scenario("small")
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    spot = np.array([[4.0, 4.0]])
    belief.integrate_scans(spot, world.scan(spot))
    traversable = belief.known_free & ~belief.occupied
    frontier = belief.frontier(traversable)
    near_unknown = ndimage.binary_dilation(belief.unknown, structure=np.ones((3, 3), bool))
    open_boundary = belief.known_free & ~belief.occupied & near_unknown & ~belief.scanned_close
    gap = ndimage.distance_transform_edt(~open_boundary) * belief.resolution
    assert frontier.sum() > 20
    assert np.array_equal(frontier, traversable & (gap <= SCANNED_CLOSE_M))
    boundary_points = belief.cell_centres(np.argwhere(open_boundary))
    belief.note_scan_positions(boundary_points)  # scanned from up close: resolved
    assert not belief.frontier(traversable).any()


def test_a_small_pocket_of_unknown_enclosed_by_known_cells_draws_no_explorer():
    """Coarse proximity sectors left one unknown cell inside the pillar of `small`; five
    explorers circled it to the time limit. A pocket of at most 1 m² enclosed by known cells
    hides nothing: no frontier. A larger one, or one open to the outside, still draws."""
    from gcs.belief import ENCLOSED_POCKET_M2

    _, mission = load_scenario("small")
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    belief.free[:] = belief.inside  # everything known free ...
    centre = belief.cells_of(np.array([[12.25, 11.75]]))[0]
    belief.free[centre[0], centre[1]] = False  # ... but one 0.25 m² cell in the pillar
    traversable = belief.known_free & ~belief.occupied
    assert belief.unknown.sum() == 1 and ENCLOSED_POCKET_M2 >= 0.25
    assert not belief.frontier(traversable).any()

    r, c = belief.cells_of(np.array([[5.25, 5.25]]))[0]
    belief.free[r - 1 : r + 2, c - 1 : c + 2] = False  # 9 cells, 2.25 m²: still explored
    frontier = belief.frontier(traversable)
    assert frontier.any()
    near = belief.cell_centres(np.argwhere(frontier))
    assert np.hypot(*(near - [5.25, 5.25]).T).max() < 3.0  # only around the large pocket


def test_scans_at_or_beyond_the_grid_edge_mark_only_what_lies_inside():
    """A vehicle that drifted or was pushed off the floor still reports scans: their
    'scanned close' stencil is cut at the edges, never raised past or wrapped around.
    (PX4 SITL once raised IndexError here mid-run.)"""
    _, mission = load_scenario("small")
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    far_corner = belief.cell_centres(np.array(belief.scanned_close.shape) - 1)
    belief.note_scan_positions(np.array([far_corner, far_corner + 5.0]))
    marked = np.argwhere(belief.scanned_close)
    assert len(marked) > 0
    height, width = belief.scanned_close.shape
    # All near the far corner: nothing wrapped to the near edges.
    assert marked[:, 0].min() > height // 2 and marked[:, 1].min() > width // 2
    near = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    near.note_scan_positions(np.array([[-3.0, -3.0]]))
    marked = np.argwhere(near.scanned_close)
    assert marked[:, 0].max() < height // 2 and marked[:, 1].max() < width // 2


def test_farthest_point_in_sight_is_the_last_clear_one(explored_small):
    world, belief = explored_small
    rng = np.random.default_rng(11)
    starts = rng.uniform(0.5, 19.5, (300, 2))
    starts = starts[world.clearance(starts) > 0.3]
    ahead = starts[:, None, :] + np.cumsum(rng.normal(0, 1.5, (len(starts), 4, 2)), axis=1)
    picked = belief.farthest_in_sight(starts, ahead)
    clear = belief.line_of_sight(np.repeat(starts, 4, axis=0), ahead.reshape(-1, 2)).reshape(-1, 4)
    expected = np.where(clear.any(axis=1), 3 - np.argmax(clear[:, ::-1], axis=1), 0)
    assert np.array_equal(picked, expected)
    assert len(set(picked.tolist())) == 4 and (~clear).any(axis=1).sum() > 10


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 30), st.integers(2, 30), st.floats(0.0, 0.3), st.integers(0, 2**32 - 1))
def test_nearest_true_cell_is_as_near_as_scipys(h, w, density, seed):
    from scipy import ndimage

    from gcs import kernels

    rng = np.random.default_rng(seed)
    mask = rng.random((h, w)) < density
    cells = np.argwhere(np.ones((h, w), bool))
    nearest = kernels.nearest_true(mask, cells)
    if not mask.any():
        assert np.all(nearest == -1)
        return
    assert mask[nearest[:, 0], nearest[:, 1]].all()
    distance = ndimage.distance_transform_edt(~mask)
    ours = np.hypot(*(nearest - cells).T)
    assert ours == pytest.approx(distance[cells[:, 0], cells[:, 1]])


@settings(max_examples=80, deadline=None)
@given(
    ops=st.lists(
        st.one_of(
            st.tuples(st.integers(-6, 0), st.integers(0, 9)),  # push (value, key): many ties
            st.just(None),  # pop
        ),
        max_size=200,
    )
)
def test_gain_heap_pops_in_heapqs_tuple_order(ops):
    """The planner's array heap pops exactly the pairs heapq pops, duplicates and ties too."""
    import heapq

    from gcs.landing import _GainHeap

    ours, theirs = _GainHeap(), []
    for op in ops:
        if op is None:
            if theirs:
                expected = heapq.heappop(theirs)
                value, key, ours.size = kernels._heap_pop(ours.values, ours.keys, ours.size)
                assert (value, key) == expected
        else:
            heapq.heappush(theirs, (float(op[0]), op[1]))
            ours.push(np.array([-op[0]]), np.array([op[1]]))
    assert ours.size == len(theirs)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), shortlist=st.integers(1, 6))
def test_stencil_shortlist_is_the_lazy_heapq_ranking(seed, shortlist):
    """Popping stale bounds until a recounted gain still tops the heap, as a heapq loop does."""
    import heapq

    from gcs.landing import _GainHeap, _Runs

    rng = np.random.default_rng(seed)
    n_keys, n_cells = 40, 60
    demand = (rng.random(n_cells) < 0.5).astype(np.int8)
    runs = [rng.choice(n_cells, size=rng.integers(0, 30), replace=False) for _ in range(n_keys)]
    alive = rng.random(n_keys) < 0.8
    store = _Runs(n_keys)
    starts = np.cumsum([0] + [len(r) for r in runs])
    store.store(np.arange(n_keys), np.concatenate(runs).astype(np.int64), starts)
    # Bounds at or above the true gains, with a key or two queued twice.
    keys = np.r_[np.arange(n_keys), rng.integers(0, n_keys, 5)]
    bounds = np.array([len(runs[k]) for k in keys], dtype=float)
    heap = _GainHeap()
    heap.push(bounds, keys)
    reference = [(-b, int(k)) for b, k in zip(bounds, keys, strict=True)]
    heapq.heapify(reference)
    expected = []
    while reference and len(expected) < shortlist:
        key = heapq.heappop(reference)[1]
        if not alive[key]:
            continue
        gain = float(np.count_nonzero(demand[runs[key]]))
        if reference and reference[0][0] < -gain:
            heapq.heappush(reference, (-gain, key))
            continue
        expected.append((gain, key))
    heap.size, gains, got = kernels.stencil_shortlist(
        heap.values, heap.keys, heap.size, alive,
        store.cells, store.start, store.length, demand, shortlist,
    )  # fmt: skip
    assert list(zip(gains.tolist(), got.tolist(), strict=True)) == expected
    assert heap.size == len(reference)
    left = heap.size
    remaining = sorted(zip((-heap.values[:left]).tolist(), heap.keys[:left].tolist(), strict=True))
    assert remaining == sorted((-v, k) for v, k in reference)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    density=st.floats(0.0, 0.4),
    n_sources=st.integers(1, 6),
    limit=st.sampled_from([np.inf, 0.0, 1.3, 4.0]),
)
def test_distance_fields_are_scipys_dijkstra(seed, density, n_sources, limit):
    """The compiled fields (one from many sources, and one per source in parallel) are
    scipy's shortest paths to the bit, on a weighted grid with walls."""
    from scipy.sparse.csgraph import dijkstra

    from gcs.belief import PathGraph

    rng = np.random.default_rng(seed)
    passable = rng.random((18, 23)) >= density
    cost = 1.0 + 2.0 * rng.random(passable.shape)
    graph = PathGraph(passable, 0.5, cost)
    if graph.cells.size == 0:
        return
    nodes = rng.choice(graph.cells.size, size=min(n_sources, graph.cells.size), replace=False)
    sources = np.zeros(passable.size, dtype=bool)
    sources[graph.cells[nodes]] = True
    ours = graph.distance(sources.reshape(passable.shape), limit=limit).ravel()[graph.cells]
    theirs = dijkstra(graph.graph, directed=True, indices=nodes, min_only=True, limit=limit)
    assert np.array_equal(ours, theirs)
    cells = np.stack(np.divmod(graph.cells[nodes], passable.shape[1]), axis=1)
    blocked = np.argwhere(~passable)[:1]  # a cell off the graph: a field of inf
    fields = graph.distances_from(np.concatenate([cells, blocked]))
    for k, node in enumerate(nodes):
        one = dijkstra(graph.graph, directed=True, indices=node)
        assert np.array_equal(fields[k].ravel()[graph.cells], one)
    assert len(blocked) == 0 or np.isinf(fields[-1]).all()


@settings(max_examples=60, deadline=None)
@given(
    points=st.lists(
        st.tuples(
            st.one_of(st.floats(-50, 120), st.sampled_from([np.nan, np.inf, -np.inf, 1e30])),
            st.one_of(st.floats(-50, 120), st.just(np.nan)),
        ),
        max_size=30,
    )
)
def test_cells_of_is_the_clipped_floor(points):
    """Cells of points are floor((p − origin) / resolution) clipped into the grid, as the
    array form gives them, NaN and infinities included (numpy casts those to INT_MIN)."""
    _, mission = load_scenario("small")
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    p = np.array(points, dtype=float).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        expect = np.floor((p[:, ::-1] - belief.origin[::-1]) / belief.resolution).astype(np.intp)
    expect = np.minimum(np.maximum(expect, 0), np.array(belief.shape) - 1)
    assert np.array_equal(belief.cells_of(p), expect)


def test_coarse_scans_free_their_wedges_and_mark_no_walls():
    """ArduPilot's 8 proximity sectors (the least range per 45° wedge): every cell they free is
    in sight of the UAV, and no wall is drawn where the sector's obstacle is not known."""
    from gcs.scans import sector_map
    from sim_vehicle.world import wedge_minima

    world, mission = load_scenario("small")
    spots = np.array([[3.0, 10.0], [10.0, 6.0], [15.0, 15.0]])
    wedges = wedge_minima(world.scan(spots), mission.sensor.increment_deg, 8)
    width = 2 * np.pi / 8
    mapping = sector_map(np.arange(8) * width, np.full(8, width), 72)
    ranges = mapping.apply(wedges, mission.sensor.max_range_m)
    belief = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    belief.integrate_scans(spots, ranges, np.zeros(len(spots), dtype=bool))
    assert not belief.occupied.any() and not belief.surface.any()
    cells = np.argwhere(belief.known_free)
    assert len(cells) > 200
    centres = belief.cell_centres(cells)
    seen = np.zeros(len(cells), dtype=bool)
    for spot in spots:
        seen |= world.line_of_sight(np.broadcast_to(spot, centres.shape), centres)
    assert seen.all()  # nothing freed that no UAV could see
    # With no surfaces drawn, sight still never crosses an obstacle: only what was in range
    # is open (cells the ranges end in, on their fine cells within range).
    rng = np.random.default_rng(5)
    pairs = rng.integers(0, len(centres), (4000, 2))
    a, b = centres[pairs[:, 0]], centres[pairs[:, 1]]
    believed = belief.line_of_sight(a, b)
    assert believed.sum() > 1000
    assert world.line_of_sight(a[believed], b[believed]).all()
    assert (belief.free & ~belief.whole).any() and belief.open_fine.any()
    placed = BeliefMap(mission.grid, mission.area, 32, mission.sensor.max_range_m, 72)
    placed.integrate_scans(spots, ranges)  # the same ranges taken as localized hits ...
    assert placed.occupied.sum() > 50  # ... would draw 45° arcs of wall
