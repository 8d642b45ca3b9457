"""Simulated inter-station ranging for the network solve, and the station-RMSE comparison.

What ``network`` is tested and measured on (not used by the live GCS):

* ``lattice_stations``: a synthetic deployment, three stations in the start box and a lattice
  on the floor's free space in order of distance from it (a stand-in for landing order).
* ``station_ranges``: ``samples`` ranges per station pair in range through ``UwbErrorModel``,
  as a *static* link: one realisation of the link's excess (material delay, detection or
  detour bias: ``model.sample`` with σ = 0) per pair, then independent N(0, σ²) noise per
  sample (σ_d = ``model.range_sigma_m(d)``, growing with range in the realistic model). The
  hint is the model's own for that static realisation (rx − fp > 6 dB, for all the pair's
  samples, as a static link's first-path gap is stable): with the realistic model it is
  already wrong on a share of pairs, both ways (``misclassified_fraction``, ``hint_errors``
  report it); the ideal model's hint is exact. ``misclassified`` additionally flips each
  pair's hint with that probability (injection at a known rate, for the tests and bench).
* ``drifted_priors``: reported landing positions, truth + N(0, σ_k² I) with σ_k a fraction
  of the straight distance from the start box (optical-flow/VIO drift, ~1 % of distance).
* ``station_rmse_comparison``: issue 11's acceptance figure, the station position RMSE of the
  network solve against the landing chain (``chain.self_localise``) on the same draws.

Randomness only through the generator passed in.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np

from gcs.positioning.chain import self_localise
from gcs.positioning.network import (
    NetworkSolution,
    PairRanges,
    network_crlb,
    solve_network,
    summarise_ranges,
)
from sim_vehicle.uwb_model import LinkGeometry, UwbErrorModel, link_geometry

SURVEYED = 3


def lattice_stations(world, spacing_m: float, clearance_m: float = 0.5) -> np.ndarray:
    """(K, 2): three stations in the start box, then free lattice points by distance to it."""
    (x0, y0), (x1, y1) = world.spec.start_box.min, world.spec.start_box.max
    box = np.array([[x0 + 1.0, y0 + 1.0], [x1 - 1.0, y0 + 1.0], [x0 + 1.0, y1 - 1.0]])
    bx0, by0, bx1, by1 = world.bounds
    gx = np.arange(bx0 + spacing_m / 2, bx1, spacing_m)
    gy = np.arange(by0 + spacing_m / 2, by1, spacing_m)
    pts = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    pts = pts[world.is_free(pts) & (world.clearance(pts) > clearance_m)]
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    far = np.linalg.norm(pts[:, None] - box[None], axis=-1).min(axis=1) > spacing_m / 2
    pts = pts[far]
    pts = pts[np.argsort(np.linalg.norm(pts - centre, axis=1), kind="stable")]
    return np.concatenate([box, pts])


@dataclass(frozen=True)
class StationLinks:
    """Pairs i < j (P,) of stations within the model's range, and their geometry (P,)."""

    i: np.ndarray
    j: np.ndarray
    links: LinkGeometry

    @property
    def nlos(self) -> np.ndarray:
        return self.links.nlos


def station_links(world, stations: np.ndarray, max_range_m: float) -> StationLinks:
    """Every pair of ``stations`` (K, 2) at most ``max_range_m`` apart, with its geometry."""
    s = np.asarray(stations, dtype=float)
    i, j = np.triu_indices(len(s), 1)
    near = np.linalg.norm(s[i] - s[j], axis=1) <= max_range_m
    i, j = i[near], j[near]
    return StationLinks(i, j, link_geometry(world, s[i], s[j]))


@dataclass(frozen=True)
class StationRanges:
    """Range samples (S,) between stations ``i`` and ``j``, hints as received, and per pair
    (P, aligned with ``StationLinks``) the truth and which hints were flipped."""

    i: np.ndarray
    j: np.ndarray
    ranges_m: np.ndarray
    nlos_hint: np.ndarray
    pair_nlos: np.ndarray
    pair_flipped: np.ndarray
    pair_hint: np.ndarray
    pair_valid: np.ndarray

    def summary(self, sigma_m: float) -> PairRanges:
        return summarise_ranges(self.i, self.j, self.ranges_m, self.nlos_hint, sigma_m)

    @property
    def misclassified_fraction(self) -> float:
        """Share of measured pairs whose hint (the model's, then any injected flip) disagrees
        with the truth."""
        wrong = (self.pair_hint != self.pair_nlos)[self.pair_valid]
        return float(np.mean(wrong)) if wrong.size else 0.0

    def hint_errors(self) -> dict[str, float | None]:
        """Realised misclassification over the measured pairs: the share of LOS pairs hinted
        NLOS and of NLOS pairs hinted LOS (None where there are none)."""
        los = self.pair_valid & ~self.pair_nlos
        nlos = self.pair_valid & self.pair_nlos
        return {
            "hint_los_as_nlos": float((self.pair_hint & los).sum() / los.sum())
            if los.any()
            else None,
            "hint_nlos_as_los": float((~self.pair_hint & nlos).sum() / nlos.sum())
            if nlos.any()
            else None,
        }


def station_ranges(
    links: StationLinks,
    model: UwbErrorModel,
    rng: np.random.Generator,
    samples: int,
    misclassified: float = 0.0,
) -> StationRanges:
    """``samples`` ranges of every pair as a static link (module docstring)."""
    static = dataclasses.replace(model, los_sigma_m=0.0, range_sigma_per_m=0.0).sample(
        links.links, rng
    )
    p = len(links.i)
    sigma = model.range_sigma_m(links.links.distance_m)
    noise = rng.normal(0.0, 1.0, (samples, p)) * sigma
    dis = np.maximum(static.dis_m[None] + noise, 0.0)
    flipped = rng.random(p) < misclassified
    hint = static.nlos_hint ^ flipped
    return StationRanges(
        i=np.broadcast_to(links.i, (samples, p)).reshape(-1),
        j=np.broadcast_to(links.j, (samples, p)).reshape(-1),
        ranges_m=dis.reshape(-1),
        nlos_hint=np.broadcast_to(hint, (samples, p)).reshape(-1),
        pair_nlos=links.nlos.copy(),
        pair_flipped=flipped,
        pair_hint=hint,
        pair_valid=np.isfinite(static.dis_m),
    )


def drift_sigma(world, stations: np.ndarray, fraction: float, floor_m: float = 0.1) -> np.ndarray:
    """(K,) σ of each reported landing position: ``fraction`` × distance from the start box."""
    (x0, y0), (x1, y1) = world.spec.start_box.min, world.spec.start_box.max
    s = np.asarray(stations, dtype=float)
    nearest = np.clip(s, [x0, y0], [x1, y1])
    return np.maximum(fraction * np.linalg.norm(s - nearest, axis=1), floor_m)


def drifted_priors(
    stations: np.ndarray, sigma_m: np.ndarray, rng: np.random.Generator, surveyed: int = SURVEYED
) -> np.ndarray:
    """Reported landing positions: truth + N(0, σ_k² I); the surveyed ones exact."""
    s = np.asarray(stations, dtype=float)
    out = s + rng.normal(size=s.shape) * np.asarray(sigma_m)[:, None]
    out[:surveyed] = s[:surveyed]
    return out


def _rmse(errors: np.ndarray) -> float:
    e = errors[np.isfinite(errors)]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _nees(sol: NetworkSolution, truth: np.ndarray, free: np.ndarray) -> np.ndarray:
    e = (sol.positions - truth)[free]
    return np.einsum("ka,kab,kb->k", e, np.linalg.inv(sol.covariance[free]), e)


def station_rmse_comparison(
    world,
    stations: np.ndarray,
    sigma_m: float = 1.0,
    trials: int = 20,
    seed: int = 0,
    samples: int = 20,
    misclassified: float = 0.0,
    drift_fraction: float = 0.01,
    model: UwbErrorModel | None = None,
) -> dict[str, float]:
    """Station position RMSE (non-surveyed stations, m): landing chain vs network solve.

    * ``chain_rmse_m``: ``chain.self_localise`` (one draw per link to earlier stations).
    * ``network_same_draws_rmse_m``: the network solve on exactly the chain's draws (the
      generator's state is replayed), same hints, no drift priors in the cost, started
      from the chain's fixes (a lost station from its reported landing position); and
      ``network_same_draws_from_landing_rmse_m`` started from the reported landing positions
      (drift priors used as the start only); ``network_same_draws_crlb_m`` the bound of one
      draw per LOS pair without priors.
    * ``network_rmse_m``: the network solve on ``samples`` ranges per pair (static links,
      the model's own hints, and ``misclassified`` of them flipped) with the drift priors;
      beside it its CRLB (``network_crlb_m``, from the LOS pairs) and mean NEES (2 when
      consistent).
    """
    truth = np.asarray(stations, dtype=float)
    model = model or UwbErrorModel.for_world(world)
    md = dataclasses.replace(model, los_sigma_m=sigma_m)
    k_total = len(truth)
    fixed = np.arange(k_total) < SURVEYED
    rng = np.random.default_rng(seed)
    replay = copy.deepcopy(rng)
    chain = self_localise(world, truth, md, rng, trials, surveyed=SURVEYED)
    chain_rmse = _rmse(chain.errors[:, SURVEYED:])

    # The chain's draws: model.sample(links[:k, k], rng, (trials,)) for k = 3 … K−1.
    geo = link_geometry(world, truth[:, None], truth[None])
    draws_i, draws_j, draws_d, draws_h = [], [], [], []
    for k in range(SURVEYED, k_total):
        meas = md.sample(geo[:k, k], replay, (trials,))
        draws_i.append(np.arange(k))
        draws_j.append(np.full(k, k))
        draws_d.append(meas.dis_m)
        draws_h.append(meas.nlos_hint)
    di, dj = np.concatenate(draws_i), np.concatenate(draws_j)
    dd, dh = np.concatenate(draws_d, axis=1), np.concatenate(draws_h, axis=1)
    sig_prior = drift_sigma(world, truth, drift_fraction)
    sig_prior[fixed] = np.inf
    same = np.full((trials, k_total, 2), np.nan)
    same_landed = np.full((trials, k_total, 2), np.nan)
    for t in range(trials):
        pairs = summarise_ranges(di, dj, dd[t], dh[t], sigma_m)
        landed = drifted_priors(truth, np.where(fixed, 0.0, sig_prior), rng)
        # No drift prior in the cost (the chain has none); the chain's fixes as the start,
        # or the reported landing positions.
        sol = solve_network(pairs, landed, fixed, np.inf, initial=chain.estimates[t])
        same[t] = sol.positions
        same_landed[t] = solve_network(pairs, landed, fixed, np.inf).positions
    same_err = np.linalg.norm(same - truth, axis=-1)[:, SURVEYED:]
    landed_err = np.linalg.norm(same_landed - truth, axis=-1)[:, SURVEYED:]

    links = station_links(world, truth, md.max_range_m)
    los_i, los_j = links.i[~links.nlos], links.j[~links.nlos]
    bound = network_crlb(truth, los_i, los_j, sigma_m / np.sqrt(samples), fixed, sig_prior)
    single = network_crlb(truth, los_i, los_j, sigma_m, fixed)  # one draw, no priors
    errs, nees, rejected, mis, iters = [], [], [], [], []
    for _ in range(trials):
        rr = station_ranges(links, md, rng, samples, misclassified)
        prior = drifted_priors(truth, np.where(fixed, 0.0, sig_prior), rng)
        sol = solve_network(rr.summary(sigma_m), prior, fixed, sig_prior)
        errs.append(np.linalg.norm(sol.positions - truth, axis=1)[SURVEYED:])
        nees.append(_nees(sol, truth, ~fixed).mean())
        rejected.append(sol.rejected.mean())
        mis.append(rr.misclassified_fraction)
        iters.append(sol.iterations)
    return {
        "sigma_m": sigma_m,
        "stations": k_total,
        "trials": trials,
        "chain_rmse_m": chain_rmse,
        "chain_lost_fraction": chain.lost_fraction,
        "network_same_draws_rmse_m": _rmse(same_err),
        "network_same_draws_from_landing_rmse_m": _rmse(landed_err),
        "network_same_draws_crlb_m": single.rmse_m(~fixed),
        "network_rmse_m": _rmse(np.array(errs)),
        "network_crlb_m": bound.rmse_m(~fixed),
        "network_nees": float(np.mean(nees)),
        "samples_per_pair": samples,
        "pairs": len(links.i),
        "nlos_pair_fraction": float(np.mean(links.nlos)),
        "misclassified_fraction": float(np.mean(mis)),
        "rejected_fraction": float(np.mean(rejected)),
        "drift_prior_sigma_median_m": float(np.median(sig_prior[~fixed])),
        "iterations_mean": float(np.mean(iters)),
    }
