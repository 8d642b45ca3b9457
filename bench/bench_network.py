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


def _loop_lag_during(work) -> tuple[float, float]:
    """p99 and max lateness (ms) of a 10 ms asyncio timer while ``work`` runs in a worker
    thread, as gcs.network_service runs a solve: the GIL is shared, so it is not zero."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    async def main() -> list[float]:
        loop = asyncio.get_running_loop()
        with ThreadPoolExecutor(1) as pool:
            job = loop.run_in_executor(pool, work)
            late = []
            while not job.done():
                due = loop.time() + 0.01
                await asyncio.sleep(0.01)
                late.append(loop.time() - due)
            await job
        return late

    late = 1e3 * np.array(asyncio.run(main()))
    return float(np.percentile(late, 99)), float(late.max())


def _live_case(world, k_total: int, rng: np.random.Generator) -> dict[str, object]:
    """The live path of ``gcs run`` (``gcs.positioning.live_network``): full rings (64 samples a
    pair, each sample reported by one end in a NodeFrame2-like frame), landing priors of
    σ = 0.3 m. Timed: taking the frames in and the snapshot (both on the asyncio loop), and
    the solve (summary + solve_network, in the worker)."""
    from gcs.positioning.live_network import LANDING_PRIOR_SIGMA_M, RING_SAMPLES, LiveNetwork
    from gcs.positioning.live_network import solve as live_solve
    from uwb_driver.frame import NodeFrame, RangeNode, Role

    stations = lattice_stations(world, SPACING_M[k_total])[:k_total]
    model = UwbErrorModel(los_sigma_m=0.1, max_range_m=world.spec.uwb.max_range_m)
    links = station_links(world, stations, model.max_range_m)
    ranges = station_ranges(links, model, rng, RING_SAMPLES, MISCLASSIFIED)
    p = len(links.i)
    dis = ranges.ranges_m.reshape(RING_SAMPLES, p)
    hint = ranges.nlos_hint.reshape(RING_SAMPLES, p)
    frames = []
    for r in range(RING_SAMPLES):  # sample r of a pair: reported by i when r is even, else j
        reporter, other = (links.i, links.j) if r % 2 == 0 else (links.j, links.i)
        order = np.argsort(reporter, kind="stable")
        cut = np.searchsorted(reporter[order], np.arange(k_total + 1))
        for k in range(k_total):
            rows = order[cut[k] : cut[k + 1]]
            nodes = tuple(
                RangeNode(int(b) + 1, Role.ANCHOR, float(d), -80.0, -70.0 if h else -79.0)
                for b, d, h in zip(other[rows], dis[r, rows], hint[r, rows], strict=True)
            )
            frames.append(NodeFrame("nlink", "nodeframe2", Role.ANCHOR, k + 1, nodes, 200 * r))
    registered = stations + rng.normal(0.0, LANDING_PRIOR_SIGMA_M, stations.shape)
    registered[:3] = stations[:3]
    net = LiveNetwork(model.los_sigma_m)
    for k in range(k_total):
        net.add_station(k + 1, registered[k], fixed=k < 3)
    start = time.perf_counter()
    for frame in frames:
        net.on_frame(frame)
    t_frames = time.perf_counter() - start
    t_request, request = _best(net.request)
    t_solve, solution = _best(lambda: live_solve(request))
    lag = _loop_lag_during(lambda: live_solve(request))
    free = ~solution.fixed
    err = np.linalg.norm(solution.positions - stations, axis=1)[free]
    n = k_total
    return {
        f"{n} live: pairs / ring samples": f"{net.ranges.pairs} / {solution.samples}",
        f"{n} live: frames in, per range (us)": 1e6 * t_frames / net.ranges.samples,
        f"{n} live: snapshot on the loop (ms)": 1e3 * t_request,
        f"{n} live: solve in the worker (ms)": 1e3 * t_solve,
        f"{n} live: loop lag while it solves, p99 / max (ms)": f"{lag[0]:.1f} / {lag[1]:.1f}",
        f"{n} live: station RMSE / predicted (m)": f"{np.sqrt(np.mean(err**2)):.4f} / "
        f"{np.sqrt(np.mean(solution.sigma_m[free] ** 2)):.4f}",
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
    for k_total in (80, 250):
        figures.update(_live_case(world, k_total, rng))
    return figures
