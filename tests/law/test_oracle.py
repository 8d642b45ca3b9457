"""The station oracle: exact on a floor small enough to brute-force, checked by gcs.metrics."""

from __future__ import annotations

import itertools
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gcs import metrics, oracle
from sim_vehicle.world import load_world
from tests.util import module_command, subprocess_env

# Two bays behind a part wall; 1 m cells and a 5 m LOS range keep the lattice at 13 sites.
TINY = """\
name: tiny
description: Two bays behind a part wall, for the oracle's brute-force check.
area: [[0, 0], [12, 0], [12, 8], [0, 8]]
obstacles:
  - {name: wall, rect: [5.5, 0, 6.5, 4]}
start_box: {min: [0.5, 5.5], max: [3.5, 7.5]}
uavs: 3
grid_resolution_m: 1.0
uwb: {los_range_m: 5.0, max_range_m: 10.0}
law:
  stations: {candidate_spacing_m: 2.0, landing_tolerance_m: 0.1}
  braking: {uav_separation_m: 0.5, obstacle_clearance_m: 0.3}
"""


@pytest.fixture(scope="module")
def tiny_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("oracle") / "tiny.yaml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def tiny(tiny_path):
    world = load_world(tiny_path)
    return world, oracle.build_problem(world, seed=1)


def _views(world, sites: np.ndarray, radius: float) -> np.ndarray:
    """(cells, sites) visibility from gcs.metrics, one site at a time (not the oracle's)."""
    return np.stack(
        [metrics.los_counts(world, s[None], radius) for s in sites], axis=-1
    )  # (ny, nx, M): −1 off the free cells


def test_the_lattice_is_the_planners(tiny):
    world, problem = tiny
    assert problem.lattice_step == 2  # candidate_spacing 2 m on 1 m cells
    assert 8 <= len(problem.candidates) <= 16  # small enough to brute-force
    # On the planner's padded lattice: cell centres two cells apart …
    steps = np.diff(np.unique(problem.candidates[:, 0]))
    assert np.allclose(steps % 2.0, 0.0)
    # … and clear of every wall by the engine's site clearance (0.5 + 0.3 + 0.1 m).
    assert (world.clearance(problem.candidates) >= 0.9 - 1e-9).all()


def test_milp_optimum_is_the_brute_force_minimum(tiny):
    world, problem = tiny
    views = _views(world, problem.candidates, problem.radius)
    free = views[..., 0] >= 0
    sees = views[free].astype(bool)  # (free cells, M), from metrics.los_counts
    need = np.minimum(metrics.REQUIRED_VIEWS, sees.sum(axis=1))
    assert (need == metrics.REQUIRED_VIEWS).all()  # every cell can be 3-covered here
    brute = next(
        k
        for k in range(len(problem.candidates) + 1)
        if any(
            (sees[:, list(s)].sum(axis=1) >= need).all()
            for s in itertools.combinations(range(len(problem.candidates)), k)
        )
    )
    cover, lp = oracle.solve_cover(problem)
    assert cover.optimal and cover.value == brute
    assert lp.value <= cover.value + 1e-6
    # The solution covers every free cell ≥ 3 times by the evaluation's own sight lines.
    counts = metrics.los_counts(world, problem.candidates[cover.chosen], problem.radius)
    assert (counts[counts >= 0] >= metrics.REQUIRED_VIEWS).all()


def test_localisable_bounds_bracket_the_brute_force_optimum(tiny):
    world, problem = tiny
    need = np.minimum(
        metrics.REQUIRED_VIEWS,
        np.asarray(problem.sees.sum(axis=1)).ravel() + problem.root_sees_cell,
    )
    m = len(problem.candidates)

    def localisable_cover(subset: tuple[int, ...]) -> bool:
        chosen = np.array(subset, dtype=np.intp)
        covered = (oracle.cover_counts(problem, chosen, with_roots=True) >= need).all()
        return bool(covered) and oracle.closure(problem, chosen)[0].sum() == len(subset)

    brute = next(
        k + len(problem.roots)
        for k in range(m + 1)
        if any(localisable_cover(s) for s in itertools.combinations(range(m), k))
    )
    loc = oracle.solve_localisable(problem)
    assert loc.covers and loc.cover_exists
    assert loc.lp_bound <= brute + 1e-6
    assert loc.lower_bound <= brute <= loc.upper
    # Scored as gcs simulate scores a deployment: full cover, and localisable in that order.
    summary = metrics.cover_summary(world, loc.stations)
    assert summary["los3_fraction"] == 1.0 and summary["localizable"] is True
    assert np.allclose(loc.stations[:3], problem.roots)


def test_cover_of_the_small_floor_is_verified_and_bounded():
    world = load_world("small")
    problem = oracle.build_problem(world, seed=1)
    cover, lp = oracle.solve_cover(problem, time_limit=60)
    assert cover.feasible and cover.value is not None
    assert lp.value <= cover.value + 1e-6
    assert cover.bound is None or cover.bound <= cover.value + 1e-6
    counts = metrics.los_counts(world, problem.candidates[cover.chosen], problem.radius)
    assert (counts[counts >= 0] >= metrics.REQUIRED_VIEWS).all()


def test_oracle_command_prints_table_and_json(tiny_path, tmp_path):
    out = tmp_path / "oracle.json"
    proc = subprocess.run(
        module_command("gcs", "oracle", "--scenario", tiny_path, "--online", "13", "--json", out),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    assert report["cover"]["proven_optimal"] and report["cover"]["verified_los3_fraction"] == 1.0
    assert report["online_ratio"] == round(13 / report["cover"]["stations"], 3)
    assert report["localisable"]["verified_localizable"] is True
    assert "cover" in proc.stdout and "localisable" in proc.stdout and "FireField" in proc.stdout
