"""The I/O side of every setpoint tick in ``gcs run``: the safety filter and the response
identifier, at N = 78 and N = 250 UAVs spread over the paper floor.

Both run in the GCS's own process at the setpoint rate (10 Hz), beside the links, so their
cost is a share of a core: target ≤ 2 % together at N = 250. A reference (a 1e6-element sort)
is timed in the same run, for comparisons across machines as ratios.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from bench.bench_law import _reference_ms
from gcs.response import ResponseIdentifier
from gcs.safety import SetpointSafety
from gcs.scenario import Mission, mission_of
from sim_vehicle.world import World, load_world

RATE_HZ = 10.0


def _median_ms(step, ticks: int) -> float:
    times = []
    for k in range(ticks):
        t = time.perf_counter()
        step(k)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _tick_costs(world: World, mission: Mission, n: int, rng: np.random.Generator) -> tuple:
    """Median ms of one safety-filter tick and of one identifier tick for ``n`` UAVs."""
    grid = world.grid(1.0)
    centres = grid.centers[world.free_mask(grid)]
    centres = centres[world.clearance(centres) > 0.6]
    positions = centres[rng.choice(len(centres), n, replace=False)]
    uavs = np.arange(n)
    safety = SetpointSafety(mission, n, hold_s=0.25, lag_s=0.5)
    safety.warm_up()
    safety.observe(uavs, positions, world.scan(positions))
    ident = ResponseIdentifier(n, 1.0 / RATE_HZ, mission.vehicle.a_max_m_s2)
    steered = np.ones(n, dtype=bool)

    def filter_tick(k: int) -> None:
        safety.filter(uavs, positions, rng.normal(0, 1.5, (n, 2)), steered)

    def identify_tick(k: int) -> None:
        ident.observe(uavs, rng.normal(0, 1, (n, 2)), rng.normal(0, 1, (n, 2)))
        if k % 5 == 0:  # as gcs run refreshes the lags
            safety.set_lags(ident.lags())

    identify_tick(0)  # compile
    return _median_ms(filter_tick, 50), _median_ms(identify_tick, 200)


def run() -> dict[str, object]:
    world = load_world("paper")
    mission = mission_of(world)
    reference = _reference_ms()
    figures: dict[str, object] = {"reference sort of 1e6 floats (ms)": reference}
    rng = np.random.default_rng(4)
    for n in (78, 250):
        filter_ms, identify_ms = _tick_costs(world, mission, n, rng)
        figures[f"safety filter N={n}, median (ms)"] = filter_ms
        figures[f"response identifier N={n}, median (ms)"] = identify_ms
        figures[f"both at {RATE_HZ:g} Hz N={n}: share of a core  [target <= 0.02]"] = (
            (filter_ms + identify_ms) * RATE_HZ / 1e3
        )
        figures[f"both N={n} / reference"] = (filter_ms + identify_ms) / reference
    return figures
