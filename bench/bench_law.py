"""The deployment law's tick at N = 78 and N = 1000 on the paper grid, and a headless run.

The tick is one ``DeploymentEngine.step`` without the once-a-second map refresh and planning
(those are timed apart): sensing and coverage (eq. 4–10), traction, repulsion, alignment,
shill terms, the braking filter and the phase changes, for every UAV. Targets: median ≤ 5 ms
at N = 78, ≤ 50 ms at N = 1000, and the headless ``paper`` run ≥ 50× real time (the median
of five seeds, each the whole run from take-off to the last landing). A reference
(a 1e6-element sort) is timed in the same run, so figures can be compared across machines as
ratios.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from gcs.deployment import DeploymentEngine
from gcs.scenario import mission_of
from gcs.simulate import simulate
from sim_vehicle.world import World, load_world

HEADLESS_SEEDS = (1, 2, 3, 4, 5)  # one after another in this process


def _reference_ms() -> float:
    data = np.random.default_rng(0).random(1_000_000)
    times = []
    for _ in range(5):
        t = time.perf_counter()
        np.sort(data)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _exploring_engine(world: World, n: int, seed: int) -> tuple[DeploymentEngine, np.ndarray]:
    """An engine with ``n`` UAVs spread over the floor, mapped from where they are."""
    rng = np.random.default_rng(seed)
    grid = world.grid(1.0)
    free = world.free_mask(grid)
    centres = grid.centers[free]
    centres = centres[world.clearance(centres) > 0.6]
    positions = centres[rng.choice(len(centres), size=n, replace=len(centres) < n)]
    positions = positions + rng.uniform(-0.2, 0.2, positions.shape)
    engine = DeploymentEngine(mission_of(world), positions)
    engine.observe_scans(np.arange(n), positions, world.scan(positions))
    return engine, positions


def _median_tick_ms(engine: DeploymentEngine, positions: np.ndarray, ticks: int) -> float:
    rng = np.random.default_rng(1)
    velocities = rng.normal(0, 1.0, positions.shape)
    t0 = 5.0
    engine.step(t0, positions, velocities, 0.1)  # first tick: start-up and the first refresh
    times = []
    for k in range(ticks):
        t = t0 + 0.1 * (k + 1)
        engine._last_refresh = t  # the tick alone: refresh and planning are timed elsewhere
        start = time.perf_counter()
        engine.step(t, positions, velocities, 0.1)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def run() -> dict[str, object]:
    paper = load_world("paper")
    simulate(load_world("small"), seed=1)  # compile and cache the numba kernels first
    reference = _reference_ms()
    engine, positions = _exploring_engine(paper, 78, seed=1)
    tick_78 = _median_tick_ms(engine, positions, ticks=60)
    engine, positions = _exploring_engine(paper, 1000, seed=2)
    tick_1000 = _median_tick_ms(engine, positions, ticks=15)
    start = time.perf_counter()
    engine._refresh(6.0, positions)
    refresh_1000 = 1e3 * (time.perf_counter() - start)
    runs = []
    for seed in HEADLESS_SEEDS:
        cpu = time.process_time()
        summary = simulate(paper, seed=seed).summary
        runs.append((summary, time.process_time() - cpu))
    factors = sorted(s["realtime_factor"] for s, _ in runs)
    simulated = sum(s["simulated_time_s"] for s, _ in runs)
    return {
        "reference sort of 1e6 floats (ms)": reference,
        "law tick N=78, median (ms)  [target <= 5]": tick_78,
        "law tick N=78 / reference": tick_78 / reference,
        "law tick N=1000, median (ms)  [target <= 50]": tick_1000,
        "law tick N=1000 / reference": tick_1000 / reference,
        "map refresh + allocation N=1000 (ms)": refresh_1000,
        "paper runs, seeds 1-5: simulated time (s)": simulated,
        "paper runs: wall time (s)": sum(s["wall_time_s"] for s, _ in runs),
        "paper runs: realtime factor (wall), median  [target >= 50]": statistics.median(factors),
        "paper runs: realtime factor (wall), min": factors[0],
        "paper runs: realtime factor (CPU)": simulated / sum(cpu for _, cpu in runs),
        "paper runs: completion (s), stations": ", ".join(
            f"{s['completion_time_s']}/{s['base_stations']}" for s, _ in runs
        ),
    }
