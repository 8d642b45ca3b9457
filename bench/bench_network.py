"""Network solve for the base stations (``gcs.positioning.network``) at 80 and 250 stations.

Stations on a lattice over the paper floor's free space; every pair within the UWB range
(40 m) collects about one second of ranges, 20 samples, through the UWB model as static
links, with 15 % of the hints misclassified (both ways) and drift priors (1 % of the
distance from the start box). Timed: the per-pair summary of the samples, a cold solve
(from the reported landing positions) and a warm re-solve after the last 5 % of the stations
landed (from the previous solution), each the best of a few runs; beside them the station
RMSE against the truth and the CRLB, and a reference sort of 1e6 floats from the same run.

The normal matrix is factorised by LAPACK: on a shared machine, run with
``OPENBLAS_NUM_THREADS=1`` (set here when numpy is not yet loaded), since a BLAS pool
oversubscribed by other work makes a 500 × 500 Cholesky 50× slower.
"""

from __future__ import annotations

import os
import sys

if "numpy" not in sys.modules:  # before numpy loads its BLAS
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import time

import numpy as np

from gcs.positioning.network import network_crlb, solve_network
from gcs.positioning.network_sim import (
    drift_sigma,
    drifted_priors,
    lattice_stations,
    station_links,
    station_ranges,
)
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import load_world

SPACING_M = {80: 6.0, 250: 3.6}
SAMPLES = 20
MISCLASSIFIED = 0.15
REPEATS = 3


def _best(fn, repeats: int = REPEATS) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def _case(world, k_total: int, rng: np.random.Generator) -> dict[str, object]:
    stations = lattice_stations(world, SPACING_M[k_total])[:k_total]
    model = UwbErrorModel(los_sigma_m=0.1, max_range_m=world.spec.uwb.max_range_m)
    links = station_links(world, stations, model.max_range_m)
    ranges = station_ranges(links, model, rng, SAMPLES, MISCLASSIFIED)
    fixed = np.arange(k_total) < 3
    sigma = drift_sigma(world, stations, 0.01)
    prior = drifted_priors(stations, sigma, rng)
    prior_sigma = np.where(fixed, np.inf, sigma)
    t_summary, pairs = _best(lambda: ranges.summary(model.los_sigma_m))
    t_cold, cold = _best(lambda: solve_network(pairs, prior, fixed, prior_sigma))
    early = round(0.95 * k_total)
    before = solve_network(
        pairs.select(pairs.j < early), prior[:early], fixed[:early], prior_sigma[:early]
    )
    initial = np.full((k_total, 2), np.nan)
    initial[:early] = before.positions
    t_warm, warm = _best(lambda: solve_network(pairs, prior, fixed, prior_sigma, initial=initial))
    los = ~links.nlos
    bound = network_crlb(
        stations, links.i[los], links.j[los], model.los_sigma_m / np.sqrt(SAMPLES), fixed,
        prior_sigma,
    )  # fmt: skip
    err = np.linalg.norm(cold.positions - stations, axis=1)[~fixed]
    n = k_total
    return {
        f"{n}: pairs / range samples": f"{len(pairs)} / {ranges.ranges_m.size}",
        f"{n}: summary of samples (ms)": 1e3 * t_summary,
        f"{n}: cold solve (ms)": 1e3 * t_cold,
        f"{n}: cold iterations / rejection rounds": f"{cold.iterations} / {cold.rejection_rounds}",
        f"{n}: warm re-solve, last 5 % landed (ms)": 1e3 * t_warm,
        f"{n}: warm iterations": warm.iterations,
        f"{n}: station RMSE (m)": float(np.sqrt(np.mean(err**2))),
        f"{n}: station CRLB (m)": bound.rmse_m(~fixed),
        f"{n}: hinted-LOS pairs rejected": int(cold.rejected.sum()),
    }


def run() -> dict[str, object]:
    data = np.random.default_rng(0).random(1_000_000)
    start = time.perf_counter()
    np.sort(data)
    reference = 1e3 * (time.perf_counter() - start)
    world = load_world("paper")
    rng = np.random.default_rng(1)
    figures: dict[str, object] = {
        "reference sort of 1e6 floats (ms)": reference,
        "BLAS threads (OPENBLAS_NUM_THREADS)": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
    }
    for k_total in (80, 250):
        figures.update(_case(world, k_total, rng))
    return figures
