"""Positioning throughput: one-shot fixes (scipy and batched), tracking-EKF range updates, and
the UWB model: geometry of links (chords through material, detours around it) for new end
points, for a console step of standing nodes, for a floor-map chunk; drawing trials from it.

The UWB-aided vehicle position (``gcs.positioning.aided``): its cost per fused range (one
odometry predict and one gated range update), beside the tag EKF's and the bare numpy update's.

Ratios are measured in the same run: the batched solver against scipy's ``least_squares`` on
the same problems, and the EKF (filterpy predict + scalar update with gating) against the
bare numpy arithmetic of one scalar update, which bounds what the bookkeeping costs.
"""

from __future__ import annotations

import time

import numpy as np

from gcs.positioning.aided import AidedPosition
from gcs.positioning.fix import locate, locate_batch
from gcs.positioning.tracking import TagTracker
from sim_vehicle.uwb_model import UwbErrorModel, link_geometry
from sim_vehicle.world import load_world


def _problems(n: int, anchors: int, rng: np.random.Generator):
    a = rng.uniform(0, 40, size=(n, anchors, 2))
    p = rng.uniform(5, 35, size=(n, 2))
    d = np.linalg.norm(a - p[:, None], axis=-1) + rng.normal(0, 0.2, (n, anchors))
    d[:, 0] += rng.exponential(1.0, n)
    return a, d, np.ones((n, anchors), bool)


def _rate(count: int, fn) -> float:
    start = time.perf_counter()
    fn()
    return count / (time.perf_counter() - start)


def run() -> dict[str, object]:
    rng = np.random.default_rng(0)
    n_anchors = 8
    a, d, used = _problems(300, n_anchors, rng)
    scipy_rate = _rate(len(a), lambda: [locate(a[i], d[i], used[i], 0.2) for i in range(len(a))])
    ab, db, ub = _problems(20_000, n_anchors, rng)
    batch_rate = _rate(len(ab), lambda: locate_batch(ab, db, ub, 0.2))

    anchors = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 30.0], [0.0, 30.0]])
    truth = np.array([12.0, 17.0])
    n_updates = 20_000
    ranges = np.linalg.norm(anchors - truth, axis=1)[np.arange(n_updates) % 4]
    ranges = ranges + rng.normal(0, 0.1, n_updates)
    tracker = TagTracker(truth, sigma_m=0.1)

    def ekf() -> None:
        for k in range(n_updates):
            tracker.predict(0.01)
            tracker.update_range(anchors[k % 4], ranges[k])

    ekf_rate = _rate(n_updates, ekf)

    def bare() -> None:
        x, p = np.array([*truth, 0.0, 0.0]), np.eye(4)
        f = np.eye(4)
        f[0, 2] = f[1, 3] = 0.01
        for k in range(n_updates):
            x = f @ x
            p = f @ p @ f.T
            diff = x[:2] - anchors[k % 4]
            dist = np.hypot(*diff)
            h = np.array([diff[0] / dist, diff[1] / dist, 0.0, 0.0])
            ph = p @ h
            s = h @ ph + 0.01
            kk = ph / s
            x = x + kk * (ranges[k] - dist)
            p = p - np.outer(kk, ph)

    bare_rate = _rate(n_updates, bare)

    aided = AidedPosition()
    odometry = truth + np.array([0.3, -0.2])  # a drifted report

    def fuse() -> None:
        for k in range(n_updates):
            aided.predict(odometry, k * 0.01)
            aided.update_range(slant[k], anchors[k % 4], (0.0025, 0.0, 0.0025), 1.5)

    slant = np.hypot(ranges, 1.5)  # the same links seen from 1.5 m up
    aided_rate = _rate(n_updates, fuse)

    world = load_world("paper")
    model = UwbErrorModel()
    free = rng.uniform(0, 70, size=(20_000, 2))
    free = free[world.is_free(free)]
    # Worst case: every segment has new end points, so each needs its corner visibility.
    seg_a, seg_b = free[:4000], free[4000:8000]
    measure_rate = _rate(len(seg_a), lambda: model.measure(world, seg_a, seg_b, rng))
    # A console step: 80 standing nodes, every pair (visibility cached after the first step).
    nodes = free[8000:8080]
    ia, ib = np.nonzero(~np.eye(len(nodes), dtype=bool))
    model.measure(world, nodes[ia], nodes[ib], rng)
    steps = 20
    step_rate = _rate(steps, lambda: [model.measure(world, nodes[ia], nodes[ib], rng)
                                      for _ in range(steps)])  # fmt: skip
    # The experiment's pattern: geometry once per (anchor, cell), then many trials from it.
    anchors, cells = free[8100:8170], free[9000:11000]
    floor_rate = _rate(
        len(anchors) * len(cells), lambda: link_geometry(world, anchors[None], cells[:, None])
    )
    links = link_geometry(world, anchors[None], cells[:, None])
    trials = 10
    sample_rate = _rate(trials * links.distance_m.size, lambda: model.sample(links, rng, (trials,)))
    return {
        "anchors_per_fix": n_anchors,
        "scipy_fixes_per_s": scipy_rate,
        "batch_fixes_per_s": batch_rate,
        "batch_vs_scipy_speedup": batch_rate / scipy_rate,
        "ekf_updates_per_s": ekf_rate,
        "bare_numpy_updates_per_s": bare_rate,
        "ekf_vs_bare_numpy_ratio": ekf_rate / bare_rate,
        "aided_position_ranges_per_s (predict + gated update)": aided_rate,
        "aided_position_us_per_range": 1e6 / aided_rate,
        "aided_vs_tag_ekf_speedup": aided_rate / ekf_rate,
        "aided_vs_bare_numpy_speedup": aided_rate / bare_rate,
        "measure_ranges_per_s (paper, all end points new)": measure_rate,
        "console_steps_per_s (80 nodes, 6320 links)": step_rate,
        "floor_map_links_per_s (70 anchors x 2000 cells)": floor_rate,
        "sample_ranges_per_s (geometry reused)": sample_rate,
        "sample_vs_new_measure_speedup": sample_rate / measure_rate,
    }
