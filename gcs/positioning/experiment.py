"""The paper's positioning comparison (section 4, Figs. 3–5), Monte Carlo through the UWB model.

A firefighter's tag at a fixed point is located ``trials`` times at every LOS ranging σ, with
two anchor sets, each estimator seeing the same draws of its set's ranges:

* **baseline**, the paper's "common method": the eight perimeter base stations, every range
  received, ordinary least squares (``Selection.ALL``, ``robust=False``), no NLOS rejection —
  what a perimeter system does. Its anchors are 35–73 m from the tag behind blocks metres
  thick, so the baseline's error model takes the paper's premise that they all range: a range
  limit of the floor's diagonal (the scenario's own limit would leave three) and an ideal
  receiver (``sensitivity_dbm = decode_sensitivity_dbm = −inf``) that detects the direct path
  through the blocks. Reported beside it: the robust estimator (soft-L1 + residual check) on
  the same ranges, the common method with the real sensitivity but the premise's range limit
  (first paths go around the blocks, ``baseline_detour_*``), and the **real receiver**
  (``baseline_real_*``, ``baseline_real_robust_*``): the scenario's own model, sensitivity
  −106 dBm and range limit, least squares and the robust estimator on the same draws. Where
  fewer than three ranges arrive there is no fix: its error counts as infinite in the RMSE
  and ``*_no_fix_fraction`` says how often; ``*_rmse_fixed_m`` is over the trials with one.
* **deployed**: the base stations the swarm landed, within the scenario's range limit.
  Headline: every hinted-LOS anchor (``Selection.ALL_LOS``, robust fit, efficient refit); its
  RMSE is compared with the Cramér–Rao bound of the anchors it used (RMS over trials of
  σ·HDOP). Also the paper's rule, the three nearest hinted-LOS anchors, as the nearest
  non-degenerate triple (``fix.nearest_good_triple``, HDOP ≤ 2 at the all-LOS fix), and
  the raw three nearest for comparison.

With the same σ the deployed stations are also self-localised down the landing chain
(``chain``) and the tag located from those estimated positions, since indoors nobody surveys
them. Floor-wide: at the largest σ every free cell of a grid is located ``floor_trials``
times with the deployed set; the per-cell RMSE and CRLB maps and their 95th percentiles are
reported.

**Cooperative** (issue 11): the figures above locate the tag from the deployed stations' true
positions; nobody knows those indoors. At each σ the deployed stations are also located by the
network solve (``network.solve_network``) from their own inter-station ranges: ``network_trials``
times, ``network_samples`` ranges per pair in range through the scenario's UWB model (static
links, the model's own NLOS hints, so the realised misclassification is the model's, reported as
``station_hint_*``) and drifted landing priors (``network_sim.drift_sigma``: 1 % of the straight
distance from the start box, 0.1 m at least), the three start-box stations surveyed. Reported:
``station_network_rmse_m`` over the free stations against its bound J_net⁻¹
(``station_network_crlb_m``, LOS pairs with σ_ij = σ(d_ij)/√n, the priors) and beside the
landing chain's ``station_chain_rmse_m`` (located stations only; ``chain_lost_fraction``); then
the tag fixed (all hinted-LOS anchors, robust) from the *solved* positions,
``deployed_coop_rmse_m``, against the cooperative CRLB ``deployed_coop_crlb_m``: the tag's block
of the inverse Fisher matrix of the joint problem (free stations and tag, the network's ranges,
the priors and the tag's ranges to the anchors its fix used),

    J = [[UᵀR⁻¹U, −UᵀR⁻¹V], [−VᵀR⁻¹U, J_net + VᵀR⁻¹V]],   J_tag = Schur = Uᵀ(R + V J_net⁻¹ Vᵀ)⁻¹U

(V the tag ranges' Jacobian in the anchors, −u_n in anchor n's block; ``network.tag_crlb``
with the network bound's joint covariance), RMS over trials of √tr J_tag⁻¹. Every estimator's
RMSE is also given as a ratio to its bound (``*_crlb_ratio``). The tag trials are spread over
the network solves (trial t on solve t mod ``network_trials``), so the station errors enter the
tag figure as they would, correlated across the anchors of one solve.

Every estimator sees ranges with the antenna-delay calibration applied: the mean LOS error of
the modules (``UwbErrorModel.mean_los_bias_m``, 8 cm with the realistic multipath, 0 in the
ideal model) is taken off every range, as a deployment calibrated in LOS at a surveyed
distance (Decawave APS014) would. The rest of the LOS multipath (its spread and tail) and all
the NLOS excess stay in the ranges.

Ground truth (which ranges were NLOS) is used only to score, never to select:
``*_hint_los_as_nlos`` and ``*_hint_nlos_as_los`` are the realised misclassification rates
of the receiver's hint (shares of the measured LOS and NLOS links).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from gcs.positioning.bounds import crlb, hdop
from gcs.positioning.chain import ChainResult, self_localise
from gcs.positioning.fix import (
    BatchFix,
    Selection,
    locate_batch,
    nearest_good_triple,
    select_anchors,
)
from gcs.positioning.network import network_crlb, solve_network, tag_crlb
from gcs.positioning.network_sim import (
    SURVEYED,
    drift_sigma,
    drifted_priors,
    station_links,
    station_ranges,
)
from sim_vehicle.uwb_model import LinkGeometry, RangeMeasurements, UwbErrorModel, link_geometry

DEFAULT_SIGMAS = (0.2, 0.4, 0.6, 0.8, 1.0)


@dataclass(frozen=True)
class MonteCarlo:
    """Errors (T,) of one estimator at one σ, and the anchors it used (T, K)."""

    errors: np.ndarray
    used: np.ndarray
    crlb: np.ndarray
    nlos_used: np.ndarray
    fix: BatchFix

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.errors**2)))

    @property
    def no_fix_fraction(self) -> float:
        return float(np.mean(~np.isfinite(self.errors)))

    def summary(self, prefix: str) -> dict[str, object]:
        """Figures of this run; a bound that is infinite (collinear anchors) is reported as
        None and counted in ``*_singular_fraction``."""
        rms_bound = float(np.sqrt(np.mean(self.crlb**2)))
        fixed = self.errors[np.isfinite(self.errors)]
        return {
            f"{prefix}_rmse_m": self.rmse,
            f"{prefix}_rmse_fixed_m": float(np.sqrt(np.mean(fixed**2))) if fixed.size else None,
            f"{prefix}_no_fix_fraction": self.no_fix_fraction,
            f"{prefix}_crlb_m": rms_bound if np.isfinite(rms_bound) else None,
            f"{prefix}_singular_fraction": float(np.mean(~np.isfinite(self.crlb))),
            f"{prefix}_p95_m": float(np.percentile(self.errors, 95)),
            f"{prefix}_anchors_used": float(self.used.sum(axis=1).mean()),
            f"{prefix}_nlos_used": float(self.nlos_used.mean()),
            f"{prefix}_hdop": float(np.median(self.fix.hdop)),
        }


def score(
    anchors: np.ndarray,
    tag: np.ndarray,
    meas: RangeMeasurements,
    used: np.ndarray,
    los_count: np.ndarray,
    sigma_m: float,
    robust: bool = True,
    solver_anchors: np.ndarray | None = None,
) -> MonteCarlo:
    """Locate ``tag`` from trials of ranges (T, K) to ``anchors`` (K, 2) with the ``used`` set.

    The solver uses ``solver_anchors`` (T, K, 2) when given (self-localised anchors), else the
    true positions; the bound is always that of the true positions.
    """
    ranges = meas.dis_m
    if solver_anchors is not None:
        ranges = np.where(np.isfinite(solver_anchors[..., 0]), ranges, np.nan)
    fix = locate_batch(
        anchors if solver_anchors is None else solver_anchors,
        ranges,
        used,
        sigma_m,
        los_count=los_count,
        robust=robust,
    )
    errors = np.linalg.norm(fix.position - tag, axis=-1)
    errors = np.where(np.isfinite(errors), errors, np.inf)
    bound = crlb(anchors, tag, sigma_m, fix.used)
    return MonteCarlo(errors, fix.used, bound, (fix.used & meas.nlos).sum(axis=1), fix)


def monte_carlo_fix(
    world,
    anchors: np.ndarray,
    tag: np.ndarray,
    model: UwbErrorModel,
    rule: Selection,
    rng: np.random.Generator,
    trials: int,
    robust: bool = True,
) -> MonteCarlo:
    """Draw ``trials`` range sets from ``anchors`` (K, 2) to ``tag`` and locate it with ``rule``."""
    meas = calibrated(
        model.sample(link_geometry(world, anchors, tag), rng, (trials,)), model.mean_los_bias_m
    )
    used, los_count = select_anchors(meas.dis_m, meas.nlos_hint, rule)
    return score(anchors, tag, meas, used, los_count, model.los_sigma_m, robust)


def calibrated(meas: RangeMeasurements, offset_m: float) -> RangeMeasurements:
    """``meas`` with ``offset_m`` (an antenna-delay calibration) taken off every range."""
    if offset_m == 0.0:
        return meas
    return dataclasses.replace(meas, dis_m=meas.dis_m - offset_m)


def hint_errors(meas: RangeMeasurements) -> dict[str, float | None]:
    """Realised misclassification of the receiver's hint over the measured links: the share
    of LOS links hinted NLOS and of NLOS links hinted LOS (None where there are none)."""
    ok = meas.valid
    los, nlos = ok & ~meas.nlos, ok & meas.nlos
    hint = meas.nlos_hint
    return {
        "hint_los_as_nlos": float((hint & los).sum() / los.sum()) if los.any() else None,
        "hint_nlos_as_los": float((~hint & nlos).sum() / nlos.sum()) if nlos.any() else None,
        "los_links": int(los.sum()),
        "nlos_links": int(nlos.sum()),
    }


def _rms(values: np.ndarray) -> float:
    v = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")


def _ratio(a: float, b: float) -> float | None:
    return a / b if b and math.isfinite(a) and math.isfinite(b) else None


def cooperative(
    world,
    deployed: np.ndarray,
    tag: np.ndarray,
    model: UwbErrorModel,
    dep_links: LinkGeometry,
    rng: np.random.Generator,
    *,
    network_trials: int,
    tag_trials: int,
    samples: int,
    drift_fraction: float,
) -> tuple[dict[str, object], np.ndarray, np.ndarray]:
    """The cooperative figures at ``model``'s σ (module docstring, "Cooperative").

    ``network_trials`` times: every station pair in range ranges ``samples`` times through
    ``model`` (``network_sim.station_ranges``: static links, the model's own hints, calibrated
    as the tag's ranges are), the reported landing positions are drawn with the drift σ
    (``drift_sigma``, ``drift_fraction`` of the distance from the start box), and
    ``solve_network`` locates the stations (the first ``SURVEYED`` fixed). Then ``tag_trials``
    tag range sets are drawn and the tag fixed (all hinted-LOS anchors, as the headline) from
    the solved positions, trial t on network solution t mod ``network_trials``.

    Bounds: the network's J_net⁻¹ (LOS pairs, σ_ij = σ(d_ij)/√samples, drift priors) and the
    tag's cooperative bound, the tag block of the inverse Fisher matrix of the joint problem
    (network + tag, the anchors the fix used), J_tag = Uᵀ(R + Q)⁻¹U (``network.tag_crlb``).
    Returns the figures and the (network_trials, K, 2) solved positions and tag errors (T,).
    """
    truth = np.asarray(deployed, dtype=float)
    k_total = len(truth)
    fixed = np.arange(k_total) < SURVEYED
    sigma = model.los_sigma_m
    cal = model.mean_los_bias_m
    links = station_links(world, truth, model.max_range_m)
    sig_prior = drift_sigma(world, truth, drift_fraction)
    sig_prior[fixed] = np.inf
    positions = np.full((network_trials, k_total, 2), np.nan)
    nees, rejected, wrong, los_nlos, nlos_los, converged = [], [], [], [], [], []
    landed = []  # the realised drift of the reported landing positions
    for t in range(network_trials):
        rr = station_ranges(links, model, rng, samples)
        rr = dataclasses.replace(rr, ranges_m=rr.ranges_m - cal)
        prior = drifted_priors(truth, np.where(fixed, 0.0, sig_prior), rng)
        sol = solve_network(rr.summary(sigma), prior, fixed, sig_prior)
        positions[t] = sol.positions
        landed.append(np.linalg.norm(prior - truth, axis=1)[~fixed])
        e = (sol.positions - truth)[~fixed]
        nees.append(np.einsum("ka,kab,kb->k", e, np.linalg.inv(sol.covariance[~fixed]), e).mean())
        rejected.append(sol.rejected.mean())
        converged.append(sol.converged)
        wrong.append(rr.misclassified_fraction)
        h = rr.hint_errors()
        los_nlos.append(np.nan if h["hint_los_as_nlos"] is None else h["hint_los_as_nlos"])
        nlos_los.append(np.nan if h["hint_nlos_as_los"] is None else h["hint_nlos_as_los"])
    station_err = np.linalg.norm(positions - truth, axis=-1)[:, ~fixed]
    los = ~links.nlos
    pair_sigma = model.range_sigma_m(links.links.distance_m[los]) / math.sqrt(samples)
    net = network_crlb(truth, links.i[los], links.j[los], pair_sigma, fixed, sig_prior)

    meas = calibrated(model.sample(dep_links, rng, (tag_trials,)), cal)
    used, count = select_anchors(meas.dis_m, meas.nlos_hint, Selection.ALL_LOS)
    solver = positions[np.arange(tag_trials) % network_trials]
    fix = score(truth, tag, meas, used, count, sigma, solver_anchors=solver)
    tag_sigma = model.range_sigma_m(dep_links.distance_m)
    coop = tag_crlb(
        np.broadcast_to(tag, (tag_trials, 2)), truth, tag_sigma, net.joint_covariance, fix.used
    )
    coop_sigma = np.sqrt(np.trace(coop, axis1=1, axis2=2))
    finite = np.isfinite(coop_sigma)
    known = tag_crlb(np.broadcast_to(tag, (tag_trials, 2)), truth, tag_sigma, None, fix.used)
    known_sigma = np.sqrt(np.trace(known, axis1=1, axis2=2))
    station_rmse = _rms(station_err)
    station_bound = net.rmse_m(~fixed)
    coop_bound = _rms(coop_sigma[finite])
    row = {
        "station_network_rmse_m": station_rmse,
        "station_network_crlb_m": station_bound,
        "station_network_crlb_ratio": _ratio(station_rmse, station_bound),
        "station_network_max_error_m": float(station_err.max()),
        "station_landing_rmse_m": _rms(np.concatenate(landed)),
        "station_network_nees": float(np.mean(nees)),
        "station_network_rejected_fraction": float(np.mean(rejected)),
        "station_network_converged_fraction": float(np.mean(converged)),
        "station_hint_misclassified": float(np.mean(wrong)),
        "station_hint_los_as_nlos": float(np.nanmean(los_nlos)),
        "station_hint_nlos_as_los": float(np.nanmean(nlos_los)),
        "deployed_coop_rmse_m": fix.rmse,
        "deployed_coop_no_fix_fraction": fix.no_fix_fraction,
        "deployed_coop_crlb_m": coop_bound,
        "deployed_coop_crlb_singular_fraction": float(np.mean(~finite)),
        "deployed_coop_known_anchor_crlb_m": _rms(known_sigma[finite]),
        "deployed_coop_crlb_ratio": _ratio(fix.rmse, coop_bound),
    }
    return row, positions, fix.errors


def premise_range_m(world) -> float:
    """A range limit that lets every point of the floor range every other: its diagonal, m."""
    x0, y0, x1, y1 = world.bounds
    return float(math.ceil(math.hypot(x1 - x0, y1 - y0)))


def link_table(model: UwbErrorModel, anchors: np.ndarray, links: LinkGeometry) -> list[dict]:
    """Per anchor: distance, material crossed, mean bias through it, the detour around it, and
    whether ``model`` (a real sensitivity) would detect the direct path."""
    mean_bias = model.mean_bias_m(links)
    loss = model.penetration_loss_db(links)
    detectable = model.direct_path_detectable(links)
    return [
        {
            "anchor_m": anchors[i].tolist(),
            "distance_m": float(links.distance_m[i]),
            "obstacles": int(links.obstacles_crossed[i]),
            "material_m": float(links.material_m[i]),
            "mean_bias_through_m": float(mean_bias[i]),
            "detour_excess_m": float(links.detour_m[i] - links.distance_m[i]),
            "penetration_loss_db": float(loss[i]),
            "direct_path_detectable": bool(detectable[i]),
        }
        for i in range(len(anchors))
    ]


@dataclass
class Comparison:
    """Everything the report and the figures need."""

    report: dict[str, object]
    world: object
    baseline: np.ndarray
    deployed: np.ndarray
    tag: np.ndarray
    nearest3: np.ndarray
    baseline_errors: dict[float, np.ndarray] = field(default_factory=dict)
    baseline_robust_errors: dict[float, np.ndarray] = field(default_factory=dict)
    deployed_errors: dict[float, np.ndarray] = field(default_factory=dict)
    nearest3_errors: dict[float, np.ndarray] = field(default_factory=dict)
    floor_rmse: np.ndarray | None = None
    floor_crlb: np.ndarray | None = None
    floor_extent: tuple[float, float, float, float] | None = None
    chains: dict[float, ChainResult] = field(default_factory=dict)
    coop_errors: dict[float, np.ndarray] = field(default_factory=dict)


def expected_nearest3(world, anchors: np.ndarray, tag: np.ndarray, model: UwbErrorModel):
    """Indices of the nearest good LOS triple in range (noise-free, for the Fig. 3 layout)."""
    links = link_geometry(world, anchors, tag)
    ranges = np.where(links.distance_m <= model.max_range_m, links.distance_m, np.nan)
    used, _ = nearest_good_triple(anchors, ranges[None], links.nlos[None], tag[None])
    return np.nonzero(used[0])[0]


def floor_map(
    world,
    anchors: np.ndarray,
    model: UwbErrorModel,
    rng: np.random.Generator,
    resolution_m: float,
    trials: int,
    chunk_links: int = 60_000,
    hints: dict | None = None,
):
    """Monte-Carlo RMSE and CRLB (ny, nx) per free cell with the ``all_los`` rule; NaN elsewhere.

    A cell where no fix can be made (fewer than three ranges) is +inf in the RMSE map.
    ``hints``, if given, receives the realised misclassification of the hint (``hint_errors``).
    """
    grid = world.grid(resolution_m)
    free = world.free_mask(grid)
    cells = grid.centers[free]
    k = len(anchors)
    rmse = np.full(len(cells), np.nan)
    bound = np.full(len(cells), np.nan)
    step = max(1, chunk_links // k)
    sigma = model.los_sigma_m
    counts = np.zeros(4, dtype=np.int64)  # LOS, LOS hinted NLOS, NLOS, NLOS hinted LOS
    for i in range(0, len(cells), step):
        c = cells[i : i + step]
        links = link_geometry(world, anchors[None], c[:, None])  # (cells, K), once per chunk
        meas = calibrated(model.sample(links, rng, (trials,)), model.mean_los_bias_m)
        ranges = meas.dis_m.reshape(-1, k)
        ok, hint = meas.valid, meas.nlos_hint
        counts += [
            (ok & ~meas.nlos).sum(),
            (ok & ~meas.nlos & hint).sum(),
            (ok & meas.nlos).sum(),
            (ok & meas.nlos & ~hint).sum(),
        ]
        used, los_count = select_anchors(ranges, meas.nlos_hint.reshape(-1, k), Selection.ALL_LOS)
        fix = locate_batch(anchors, ranges, used, sigma, los_count=los_count)
        truth = np.broadcast_to(c, (trials, len(c), 2)).reshape(-1, 2)
        err = np.linalg.norm(fix.position - truth, axis=-1).reshape(trials, len(c))
        err = np.where(np.isfinite(err), err, np.inf)
        rmse[i : i + step] = np.sqrt(np.mean(err**2, axis=0))
        b = crlb(anchors, truth, sigma, fix.used).reshape(trials, len(c))
        bound[i : i + step] = np.sqrt(np.mean(b**2, axis=0))
    rmse_map = np.full(grid.shape, np.nan)
    crlb_map = np.full(grid.shape, np.nan)
    rmse_map[free] = rmse
    crlb_map[free] = bound
    x0, y0 = grid.origin
    extent = (x0, x0 + grid.shape[1] * grid.resolution, y0, y0 + grid.shape[0] * grid.resolution)
    if hints is not None:
        hints.update(
            hint_los_as_nlos=float(counts[1] / max(counts[0], 1)),
            hint_nlos_as_los=float(counts[3] / max(counts[2], 1)),
            los_links=int(counts[0]),
            nlos_links=int(counts[2]),
        )
    return rmse_map, crlb_map, extent


def compare(
    world,
    deployed: np.ndarray,
    tag: np.ndarray,
    baseline: np.ndarray,
    *,
    sigmas: tuple[float, ...] = DEFAULT_SIGMAS,
    trials: int = 2000,
    seed: int = 0,
    model: UwbErrorModel | None = None,
    floor_resolution_m: float = 1.0,
    floor_trials: int = 10,
    chain_trials: int = 200,
    ideal: bool | None = None,
    network_trials: int = 10,
    network_samples: int = 20,
    drift_fraction: float = 0.01,
) -> Comparison:
    """Run the whole comparison; see the module docstring. ``ideal`` (when ``model`` is not
    given) overrides the scenario's ``uwb.ideal`` switch."""
    model = model or UwbErrorModel.for_world(world, ideal=ideal)
    detour_model = dataclasses.replace(
        model, max_range_m=max(model.max_range_m, premise_range_m(world))
    )
    baseline_model = dataclasses.replace(
        detour_model, sensitivity_dbm=-math.inf, decode_sensitivity_dbm=-math.inf
    )
    tag = np.asarray(tag, dtype=float)
    deployed = np.asarray(deployed, dtype=float)
    baseline = np.asarray(baseline, dtype=float)
    base_links = link_geometry(world, baseline, tag)
    dep_links = link_geometry(world, deployed, tag)
    # One stream per σ and one for the floor map, then one per σ for the real receiver's
    # draws: spawned children are fixed by their index, so the first ones (and with the ideal
    # model every figure the comparison had before the real receiver) do not move.
    # The cooperative part draws from a third set of streams, one per σ, after those.
    streams = np.random.SeedSequence(seed).spawn(3 * len(sigmas) + 1)
    out = Comparison(
        report={},
        world=world,
        baseline=baseline,
        deployed=deployed,
        tag=tag,
        nearest3=expected_nearest3(world, deployed, tag, model),
    )
    rows = []
    coop_s = 0.0
    real_streams = streams[len(sigmas) + 1 : 2 * len(sigmas) + 1]
    coop_streams = streams[2 * len(sigmas) + 1 :]
    for sigma, stream, real_stream, coop_stream in zip(
        sigmas, streams[: len(sigmas)], real_streams, coop_streams, strict=True
    ):
        rng = np.random.default_rng(stream)
        mb = dataclasses.replace(baseline_model, los_sigma_m=sigma)
        md = dataclasses.replace(model, los_sigma_m=sigma)

        cal = model.mean_los_bias_m
        meas_b = calibrated(mb.sample(base_links, rng, (trials,)), cal)
        every, count_b = select_anchors(meas_b.dis_m, meas_b.nlos_hint, Selection.ALL)
        common = score(baseline, tag, meas_b, every, count_b, sigma, robust=False)
        robust = score(baseline, tag, meas_b, every, count_b, sigma, robust=True)
        meas_r = calibrated(
            dataclasses.replace(detour_model, los_sigma_m=sigma).sample(base_links, rng, (trials,)),
            cal,
        )
        every_r, count_r = select_anchors(meas_r.dis_m, meas_r.nlos_hint, Selection.ALL)
        detour = score(baseline, tag, meas_r, every_r, count_r, sigma, robust=False)
        meas_q = calibrated(  # the real receiver, on its own stream
            md.sample(base_links, np.random.default_rng(real_stream), (trials,)), cal
        )
        every_q, count_q = select_anchors(meas_q.dis_m, meas_q.nlos_hint, Selection.ALL)
        real = score(baseline, tag, meas_q, every_q, count_q, sigma, robust=False)
        real_robust = score(baseline, tag, meas_q, every_q, count_q, sigma, robust=True)

        meas_d = calibrated(md.sample(dep_links, rng, (trials,)), cal)
        los, count_d = select_anchors(meas_d.dis_m, meas_d.nlos_hint, Selection.ALL_LOS)
        dep = score(deployed, tag, meas_d, los, count_d, sigma)
        triple, _ = nearest_good_triple(deployed, meas_d.dis_m, meas_d.nlos_hint, dep.fix.position)
        near = score(deployed, tag, meas_d, triple, count_d, sigma)
        raw3, _ = select_anchors(meas_d.dis_m, meas_d.nlos_hint, Selection.NEAREST3)
        near_raw = score(deployed, tag, meas_d, raw3, count_d, sigma)

        chain = self_localise(world, deployed, md, rng, chain_trials)
        meas_s = calibrated(md.sample(dep_links, rng, (chain_trials,)), cal)
        los_s, count_s = select_anchors(meas_s.dis_m, meas_s.nlos_hint, Selection.ALL_LOS)
        selfloc = score(
            deployed, tag, meas_s, los_s, count_s, sigma, solver_anchors=chain.estimates
        )

        out.baseline_errors[sigma] = common.errors
        out.baseline_robust_errors[sigma] = robust.errors
        out.deployed_errors[sigma] = dep.errors
        out.nearest3_errors[sigma] = near.errors
        out.chains[sigma] = chain
        row: dict[str, object] = {"sigma_m": sigma}
        row.update(common.summary("baseline"))
        row.update(robust.summary("baseline_robust"))
        row.update(detour.summary("baseline_detour"))
        row.update(real.summary("baseline_real"))
        row.update(real_robust.summary("baseline_real_robust"))
        row["baseline_real_ranges"] = float(meas_q.valid.sum(axis=1).mean())
        row.update(dep.summary("deployed"))
        row.update(near.summary("deployed_nearest3"))
        row.update(near_raw.summary("deployed_nearest3_raw"))
        row["deployed_selflocalised_rmse_m"] = selfloc.rmse
        row["deployed_crlb_ratio"] = (
            dep.rmse / row["deployed_crlb_m"] if row["deployed_crlb_m"] else None
        )
        row.update({f"deployed_{k}": v for k, v in hint_errors(meas_d).items()})
        row["chain_max_depth"] = int(chain.depth.max())
        row["chain_lost_fraction"] = chain.lost_fraction
        chain_err = chain.errors[:, SURVEYED:]
        row["station_chain_rmse_m"] = _rms(chain_err[np.isfinite(chain_err)])
        tic = time.perf_counter()
        coop_row, _, coop_errors = cooperative(
            world,
            deployed,
            tag,
            md,
            dep_links,
            np.random.default_rng(coop_stream),
            network_trials=network_trials,
            tag_trials=trials,
            samples=network_samples,
            drift_fraction=drift_fraction,
        )
        coop_s += time.perf_counter() - tic
        row.update(coop_row)
        row["deployed_selflocalised_coop_crlb_ratio"] = _ratio(
            selfloc.rmse, coop_row["deployed_coop_crlb_m"]
        )
        out.coop_errors[sigma] = coop_errors
        rows.append(row)

    floor_sigma = max(sigmas)
    rng = np.random.default_rng(streams[len(sigmas)])
    m = dataclasses.replace(model, los_sigma_m=floor_sigma)
    floor_hints: dict = {}
    out.floor_rmse, out.floor_crlb, out.floor_extent = floor_map(
        world, deployed, m, rng, floor_resolution_m, floor_trials, hints=floor_hints
    )
    free = ~np.isnan(out.floor_rmse)  # free cells; +inf where no fix could be made
    fixable = np.isfinite(out.floor_rmse[free])
    base_table = link_table(detour_model, baseline, base_links)
    out.report = {
        "scenario": world.spec.name,
        "seed": seed,
        "trials": trials,
        "tag_m": tag.tolist(),
        "model": {k: v for k, v in dataclasses.asdict(model).items() if k != "los_sigma_m"},
        "ideal": model.is_ideal,
        "range_calibration_m": model.mean_los_bias_m,
        "baseline_premise": (
            "every perimeter anchor ranges the tag (range limit: the floor's diagonal) and its "
            "direct path through the blocks is detected (ideal receiver); baseline_detour_* "
            "keeps the range limit but uses the real sensitivity, so first paths go around"
        ),
        "baseline_max_range_m": baseline_model.max_range_m,
        "deployed_max_range_m": model.max_range_m,
        "baseline_anchors_m": baseline.tolist(),
        "baseline_links": base_table,
        "baseline_direct_paths_detectable": sum(r["direct_path_detectable"] for r in base_table),
        "deployed_anchors_m": deployed.tolist(),
        "deployed_count": len(deployed),
        "deployed_los_in_range": int(
            (~dep_links.nlos & (dep_links.distance_m <= model.max_range_m)).sum()
        ),
        "deployed_nearest3_m": deployed[out.nearest3].tolist(),
        "deployed_nearest3_hdop": float(hdop(deployed[out.nearest3], tag)),
        "rows": rows,
        "deployed_p95_error_m": float(np.percentile(out.floor_rmse[free], 95)),
        "floor": {
            "sigma_m": floor_sigma,
            "resolution_m": floor_resolution_m,
            "trials_per_cell": floor_trials,
            "cells": int(free.sum()),
            "p95_error_m": float(np.percentile(out.floor_rmse[free], 95)),
            "median_error_m": float(np.median(out.floor_rmse[free])),
            "p95_crlb_m": float(np.percentile(out.floor_crlb[free], 95)),
            "cells_above_1m": float(np.mean(out.floor_rmse[free] > 1.0)),
            "cells_without_fix": float(np.mean(~fixable)),
            **floor_hints,
        },
        "chain_growth": {f"{s:g}": out.chains[s].growth() for s in sigmas},
        "cooperative": {
            "network_trials": network_trials,
            "tag_trials": trials,
            "samples_per_pair": network_samples,
            "drift_fraction": drift_fraction,
            "drift_prior_sigma_median_m": float(
                np.median(drift_sigma(world, deployed, drift_fraction)[SURVEYED:])
            ),
            "drift_prior_sigma_max_m": float(
                np.max(drift_sigma(world, deployed, drift_fraction)[SURVEYED:])
            ),
            "surveyed_stations": SURVEYED,
            "time_s": coop_s,
            "note": (
                "station_network_*: the network solve of the deployed stations from their own "
                "inter-station ranges (samples_per_pair per pair through the scenario's UWB "
                "model, its own hints) with drifted landing priors, network_trials solves per "
                "sigma; deployed_coop_*: the tag fixed from those solved positions (tag_trials "
                "draws spread over the solves), against the cooperative CRLB (joint Fisher "
                "matrix of network and tag)"
            ),
        },
    }
    return out
