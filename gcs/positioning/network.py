"""Cooperative localisation of the base-station network from every inter-station UWB range.

Stations k = 0 … K−1 at unknown x_k ∈ ℝ². The first few (the surveyed start-box stations) are
``fixed``; every other station has a prior, its reported landing position x̄_k with the drift
covariance P_k of its own navigation (σ_k² I, or any 2×2). Over time every pair (i, j) of
stations in range collects n_ij ranges d_ijs and receiver NLOS hints.

Per-pair summary (``summarise_ranges``)
---------------------------------------
Repeated ranges of one pair are reduced to one robust statistic before the solve:

    m_ij = median_s d_ijs,   s_ij = 1.4826 · median_s |d_ijs − m_ij|          (MAD)
    kept = {s : |d_ijs − m_ij| ≤ g · max(s_ij, σ)}
    d_ij = mean_{s∈kept} d_ijs,     σ_ij² = σ̃_ij² / n + σ_l²,   n = |kept|
    σ̃_ij² = max(σ², (ν₀σ² + (n−1)v) / (ν₀ + n − 1))

with v the kept samples' variance: the posterior mean of a scaled-inverse-χ² prior of ν₀ =
``PRIOR_DOF`` degrees of freedom at the datasheet σ, floored at σ. A pair of few samples
keeps σ; one of many takes its own scatter, so the LOS multipath of real modules (a spread
above the Gaussian σ, not in any datasheet figure) widens the covariance where it is. A pair
costs one residual however many samples it has, and a stray sample does not move it. A pair
is hinted LOS when most of its samples are (``rx − fp ≤ 6 dB``). σ_l (``link_sigma_m``) is
the spread of a link's own excess: two modules that stay put keep their channel, and the
first path the receiver locks onto (LOS multipath, APS011) is late by the same few
centimetres packet after packet, so averaging takes the noise off but not that.

Range offset (``calibrate_offset``)
-----------------------------------
Every DW1000-class range carries a small positive LOS bias (unresolved multipath delays the
leading edge; Decawave APS011), which an antenna-delay calibration at a surveyed distance
takes off (APS014). The surveyed (fixed) stations are that calibration in situ: over their
hinted-LOS pairs (F of them), with D_ij the surveyed distances,

    b̂ = Σ w_ij (d_ij − D_ij) / Σ w_ij,   w_ij = 1/σ_ij²,   σ_b² = 1 / Σ w_ij

and b̂ comes off every pair's range before the solve. Its error δb is common to every range,
so it moves the solution along one direction: with the least-squares sensitivity

    s = ∂x̂/∂b = H⁻¹ Σ_A a_ij / σ_ij²

the covariance gains σ_b² s sᵀ (``offset_sigma_m``).

Robust network solve (``solve_network``)
----------------------------------------
Over the free stations, with r_ij(x) = ‖x_i − x_j‖ − d_ij and z_ij = r_ij/σ_ij on the active
set A (hinted-LOS pairs not rejected):

    F(x) = ½ Σ_{(i,j)∈A} c²·ρ(z_ij²/c²) + ½ Σ_k (x_k − x̄_k)ᵀ P_k⁻¹ (x_k − x̄_k)

    ρ(s) = ln(1 + s)               (Cauchy, default, c = 2.3849: 95 % efficient on Gaussians)
    ρ(s) = 2(√(1 + s) − 1)         (soft-L1)
    ρ(s) = s                       (linear: plain least squares)

minimised by IRLS Levenberg–Marquardt: with weights w_ij = ρ'(z_ij²/c²) and unit vectors
u_ij = (x_i − x_j)/‖x_i − x_j‖, the sparse normal matrix and gradient are

    H = Σ_A (w_ij/σ_ij²) a_ij a_ijᵀ + blockdiag(P_k⁻¹),     a_ij = e_i ⊗ u_ij − e_j ⊗ u_ij
    g = Σ_A (w_ij/σ_ij²) a_ij r_ij + P_k⁻¹ (x_k − x̄_k)
    (H + λ·diag H) δ = −g,   x ← x + δ if F decreases (λ ÷ 10), else λ × 10

(2×2 blocks from COO triplets, 16 per pair; a pair touching a fixed station contributes only
to the other's block). H is factorised by a dense Cholesky up to ``DENSE_MAX`` unknowns (at
40 m ranges it is nearly dense anyway, and LAPACK beats a sparse LU there), by SuperLU above.
Stations without a prior get a weak one (``WEAK_PRIOR_M``) so H stays invertible; their
covariance then says they are not located.

One-sided (default): NLOS only lengthens a range, so a pair measured *shorter* than the fit
(z_ij > 0) is no outlier the loss should forgive; it keeps ρ(s) = s. Where a station's hinted
links are nearly half NLOS, a wrong position that fits the biased links must then pay for
every good link it makes too short.

A station pulled into a wrong basin (the range cost is not convex: a biased link can hold a
station metres off while its other links disagree) is found by its own consensus fix
(``_relocate``: the trilateration of the triple of its hinted-LOS pairs, the others at the
current solution, that most pairs agree with, less those it makes too short, refitted on
those; an M-estimator alone breaks down where, as happens, nearly half of a station's
hinted-LOS links are NLOS): where that fix has the lower local cost, the station moves there
and the fit is repeated (``relocate``). Only stations touching a hinted-LOS pair with
|z| > gate are tried.

Misclassified links: the hint only pre-selects. A hinted-LOS pair that is really NLOS carries
a positive bias of tens of centimetres to metres; the redescending Cauchy loss gives it little
weight (its scale graduated: it starts at the residuals' own robust spread, 1.4826·median|z|,
and halves down to c, so a start metres off is not a local minimum of a narrow loss), and then
**consensus rejection** removes it: the active set becomes the hinted-LOS pairs with
|z_ij| ≤ ``gate`` at the current fit, and the fit is repeated until the set no longer
changes; one-sided, only z_ij < −gate (measured longer than the fit) rejects an active pair,
since a range too short says the fit, not the link, is wrong. Then one readmission pass: a
rejected hinted-LOS pair comes back when its innovation agrees with the fit,

    |r_ij| ≤ gate · √(σ_ij² + a_ijᵀ H⁻¹ a_ij)

(it was rejected while others pulled its station off, or it constrains a direction the fit
leaves loose), and a hinted-NLOS pair (``readmit_nlos``) when −1 ≤ z_ij ≤ gate at its own σ:
a LOS link the hint called NLOS comes back (84 % of the time), while an NLOS bias, always
positive (z < 0), must be below one σ of the pair's mean, where it costs little. The
surviving set is refitted with plain least squares (efficient: on LOS links its covariance
approaches the Cramér–Rao bound), with the same consensus, so the covariance

    Cov(x̂) ≈ H⁻¹      (the normal matrix at the solution, over the accepted pairs)

is that of the estimator actually used. It is returned joint (2K × 2K, zero on fixed
stations) and as per-station 2×2 blocks.

Incremental use: pass the previous solution as ``initial`` (rows of new stations NaN: they
start from their prior) and the summary of every range so far; a re-solve after a landing
then takes a few iterations.

Bounds (``network_crlb``, ``tag_crlb``)
----------------------------------------
Fisher information of the network from LOS ranges with σ_ij and the priors:

    J_net = Σ_{LOS (i,j)} a_ij a_ijᵀ / σ_ij² + blockdiag(P_k⁻¹)          (free stations)
    Cov(x̂) ⪰ J_net⁻¹

A tag at p ranging anchors a_1 … a_N (σ_n, unit vectors u_n = (p − a_n)/‖p − a_n‖) whose
positions are uncertain with joint covariance C (e.g. J_net⁻¹): the joint FIM of (p, a) is

    [ UᵀR⁻¹U        −UᵀR⁻¹H       ]      U rows u_nᵀ, R = diag σ_n², H = blockdiag(u_nᵀ)
    [ −HᵀR⁻¹U    C⁻¹ + HᵀR⁻¹H     ]

and its Schur complement (the tag's bound with the anchors marginalised) reduces, by the
matrix inversion lemma, to

    J_tag = Uᵀ (R + Q)⁻¹ U,    Q_nm = u_nᵀ C_nm u_m

so anchor uncertainty acts as correlated extra range noise along each line of sight; with
C = 0 this is ``bounds.fisher_information``.

Everything here is a pure function of numpy arrays: no I/O, no clock, no randomness.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse.linalg import splu

from gcs.positioning.fix import _initial_guess, locate_batch

CAUCHY_C = 2.3849  # 95 % asymptotic efficiency on Gaussian residuals
SOFT_L1_C = 1.0
DEFAULT_GATE = 3.0
TRIM_GATE = 3.0  # per-pair sample trimming, in units of max(MAD, σ)
PRIOR_DOF = 10  # ν₀: a pair's own scatter outweighs the datasheet σ beyond ~10 samples
WEAK_PRIOR_M = 1e3  # σ of the prior of a station without one
MAX_REJECTION_ROUNDS = 30
DENSE_MAX = 2000  # unknowns up to which the normal matrix is dense
COST_RTOL = 1e-8  # converged when an iteration lowers the cost by less than this share
STAGE_ITERATIONS = 15  # iterations of each graduated stage before the last
RELOCATE_PASSES = 3
RELOCATE_NEAREST = 10  # shortest ranges whose triples are hypotheses (120 triples)
NLOS_READMIT_Z = 1.0  # a hinted-NLOS pair comes back only with −1 ≤ z ≤ gate
LOSSES = ("cauchy", "soft_l1", "linear")


# ----- per-pair summary -----------------------------------------------------------------------
@dataclass(frozen=True)
class PairRanges:
    """One robust range per station pair (i < j): (P,) arrays.

    ``range_m`` the trimmed mean, ``sigma_m`` its σ, ``count`` the samples kept, ``spread_m``
    1.4826·MAD of the samples, ``los_hint`` most samples hinted LOS, ``samples`` all received.
    """

    i: np.ndarray
    j: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray
    count: np.ndarray
    spread_m: np.ndarray
    los_hint: np.ndarray
    samples: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    def select(self, mask: np.ndarray) -> PairRanges:
        """The pairs where ``mask`` (P,) is True."""
        m = np.asarray(mask, dtype=bool)
        return PairRanges(*(getattr(self, f)[m] for f in self.__dataclass_fields__))


def _group_medians(values: np.ndarray, start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Median of each group of sorted ``values`` (groups contiguous, ascending within)."""
    lo = values[start + (count - 1) // 2]
    hi = values[start + count // 2]
    return 0.5 * (lo + hi)


def summarise_ranges(
    i: np.ndarray,
    j: np.ndarray,
    ranges_m: np.ndarray,
    nlos_hint: np.ndarray,
    sigma_m: float,
    trim_gate: float = TRIM_GATE,
    link_sigma_m: float = 0.0,
) -> PairRanges:
    """Reduce range samples (S,) between stations ``i`` and ``j`` (S,) to one per pair.

    Samples with a NaN range or i = j are ignored; (i, j) and (j, i) are the same pair. See the
    module docstring for the statistic. ``sigma_m`` is the LOS range σ of one sample,
    ``link_sigma_m`` the σ of a link's own excess that no number of samples averages out.
    """
    if sigma_m <= 0:
        raise ValueError(f"sigma_m must be positive, got {sigma_m}")
    a = np.asarray(i, dtype=np.int64).reshape(-1)
    b = np.asarray(j, dtype=np.int64).reshape(-1)
    d = np.asarray(ranges_m, dtype=float).reshape(-1)
    hint = np.asarray(nlos_hint, dtype=bool).reshape(-1)
    if not (len(a) == len(b) == len(d) == len(hint)):
        raise ValueError("i, j, ranges_m and nlos_hint must have the same length")
    ok = np.isfinite(d) & (a != b)
    lo, hi, d, hint = np.minimum(a, b)[ok], np.maximum(a, b)[ok], d[ok], hint[ok]
    n_nodes = int(hi.max()) + 1 if hi.size else 1
    key = lo * n_nodes + hi
    order = np.lexsort((d, key))
    key, d, hint = key[order], d[order], hint[order]
    first = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1]))) if key.size else key
    total = np.diff(np.append(first, key.size))
    group = np.repeat(np.arange(first.size), total)
    med = _group_medians(d, first, total)
    dev = np.abs(d - med[group])
    dev_sorted = dev[np.lexsort((dev, group))]
    mad = 1.4826 * _group_medians(dev_sorted, first, total)
    keep = dev <= trim_gate * np.maximum(mad, sigma_m)[group]
    kept = np.bincount(group, weights=keep, minlength=first.size)
    mean = np.bincount(group, weights=np.where(keep, d, 0.0), minlength=first.size) / kept
    sq = np.bincount(
        group, weights=np.where(keep, (d - mean[group]) ** 2, 0.0), minlength=first.size
    )
    pooled = (PRIOR_DOF * sigma_m**2 + sq) / (PRIOR_DOF + np.maximum(kept - 1, 0))
    scatter = np.sqrt(np.maximum(pooled, sigma_m**2))
    los = np.bincount(group, weights=~hint, minlength=first.size) * 2 > total
    k = key[first]
    return PairRanges(
        i=(k // n_nodes).astype(np.intp),
        j=(k % n_nodes).astype(np.intp),
        range_m=mean,
        sigma_m=np.sqrt(scatter**2 / kept + link_sigma_m**2),
        count=kept.astype(np.intp),
        spread_m=mad,
        los_hint=los,
        samples=total.astype(np.intp),
    )


def calibrate_offset(
    pairs: PairRanges, positions: np.ndarray, fixed: np.ndarray
) -> tuple[float, float]:
    """(b̂, σ_b): the common range offset from the hinted-LOS pairs between ``fixed`` (surveyed)
    stations at ``positions`` (K, 2), and its σ; (0, 0) when no such pair was measured."""
    fix = np.asarray(fixed, dtype=bool)
    both = fix[pairs.i] & fix[pairs.j] & pairs.los_hint
    if not both.any():
        return 0.0, 0.0
    pos = np.asarray(positions, dtype=float)
    surveyed = np.linalg.norm(pos[pairs.i[both]] - pos[pairs.j[both]], axis=1)
    w = 1.0 / pairs.sigma_m[both] ** 2
    return float(np.sum(w * (pairs.range_m[both] - surveyed)) / w.sum()), float(w.sum() ** -0.5)


def shift_ranges(pairs: PairRanges, offset_m: float) -> PairRanges:
    """The same pairs with ``offset_m`` taken off every range."""
    return dataclasses.replace(pairs, range_m=pairs.range_m - offset_m)


# ----- the normal equations ------------------------------------------------------------------
def _prior_information(
    k_total: int, prior_sigma_m: np.ndarray | float | None, prior_covariance: np.ndarray | None
) -> np.ndarray:
    """(K, 2, 2) inverse prior covariances; a station without a prior gets the weak one."""
    if prior_covariance is not None:
        cov = np.broadcast_to(np.asarray(prior_covariance, dtype=float), (k_total, 2, 2)).copy()
    else:
        s = np.broadcast_to(
            np.asarray(np.inf if prior_sigma_m is None else prior_sigma_m, dtype=float), (k_total,)
        )
        cov = np.zeros((k_total, 2, 2))
        cov[:, 0, 0] = cov[:, 1, 1] = s**2
    none = ~np.isfinite(cov).all(axis=(1, 2))
    cov[none] = np.eye(2) * WEAK_PRIOR_M**2
    return np.linalg.inv(cov)


def _unit_vectors(x: np.ndarray, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    diff = x[i] - x[j]
    dist = np.linalg.norm(diff, axis=1)
    return diff / np.maximum(dist, 1e-9)[:, None], dist


def _assemble(
    index: np.ndarray,
    n_free: int,
    i: np.ndarray,
    j: np.ndarray,
    u: np.ndarray,
    info: np.ndarray,
    prior_info: np.ndarray,
) -> np.ndarray | sp.csc_matrix:
    """Σ info_p a_p a_pᵀ + blockdiag(prior) over the free stations, sparse (2F, 2F).

    ``index`` (K,) maps a station to its block (−1 when fixed); ``info`` (P,) = w/σ².
    """
    uu = info[:, None, None] * u[:, :, None] * u[:, None, :]  # (P, 2, 2)
    bi, bj = index[i], index[j]
    rows, cols, vals = [], [], []
    d2 = np.arange(2)
    rr, cc = np.meshgrid(d2, d2, indexing="ij")
    for b1, b2, sign in ((bi, bi, 1.0), (bj, bj, 1.0), (bi, bj, -1.0), (bj, bi, -1.0)):
        m = (b1 >= 0) & (b2 >= 0)
        rows.append((2 * b1[m, None, None] + rr).reshape(-1))
        cols.append((2 * b2[m, None, None] + cc).reshape(-1))
        vals.append((sign * uu[m]).reshape(-1))
    free = np.flatnonzero(index >= 0)
    rows.append((2 * index[free, None, None] + rr).reshape(-1))
    cols.append((2 * index[free, None, None] + cc).reshape(-1))
    vals.append(prior_info[free].reshape(-1))
    n = 2 * n_free
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    if n <= DENSE_MAX:  # a dense Cholesky beats a sparse LU on a network this size
        return np.bincount(r * n + c, weights=v, minlength=n * n).reshape(n, n)
    return sp.csc_matrix((v, (r, c)), shape=(n, n))


def _solve_spd(h: np.ndarray | sp.csc_matrix, damping: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H + diag(damping))⁻¹ b for the normal matrix, dense (Cholesky) or sparse (LU)."""
    if isinstance(h, np.ndarray):
        a = h.copy()
        a[np.diag_indices_from(a)] += damping
        try:
            return cho_solve(cho_factor(a, check_finite=False), b, check_finite=False)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(a, b, rcond=None)[0]
    return splu((h + sp.diags(damping)).tocsc()).solve(b)


def _inverse(h: np.ndarray | sp.csc_matrix) -> np.ndarray:
    """H⁻¹, dense."""
    n = h.shape[0]
    return _solve_spd(h, np.zeros(n), np.eye(n))


def _gradient(
    index: np.ndarray,
    n_free: int,
    i: np.ndarray,
    j: np.ndarray,
    u: np.ndarray,
    info_r: np.ndarray,
    prior_info: np.ndarray,
    offset: np.ndarray,
) -> np.ndarray:
    """Σ (w r/σ²) a_p + P⁻¹ (x − x̄) over the free stations, (2F,)."""
    g = np.zeros((n_free, 2))
    contrib = info_r[:, None] * u
    bi, bj = index[i], index[j]
    np.add.at(g, bi[bi >= 0], contrib[bi >= 0])
    np.add.at(g, bj[bj >= 0], -contrib[bj >= 0])
    free = np.flatnonzero(index >= 0)
    g[index[free]] += np.einsum("kab,kb->ka", prior_info[free], offset[free])
    return g.reshape(-1)


def _rho_weight(
    z: np.ndarray, loss: str, c: float, one_sided: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(c²·ρ(z²/c²), ρ'(z²/c²)) for the loss; with ``one_sided`` z > 0 (a range shorter than
    the fit, which no NLOS bias explains) is always quadratic."""
    z2 = z**2
    s = z2 / c**2
    if loss == "cauchy":
        rho, w = c**2 * np.log1p(s), 1.0 / (1.0 + s)
    elif loss == "soft_l1":
        root = np.sqrt(1.0 + s)
        rho, w = c**2 * 2.0 * (root - 1.0), 1.0 / root
    else:
        return z2, np.ones_like(z2)
    if one_sided:
        short = z > 0
        rho, w = np.where(short, z2, rho), np.where(short, 1.0, w)
    return rho, w


def _joint_covariance(h: np.ndarray | sp.csc_matrix, index: np.ndarray) -> np.ndarray:
    """H⁻¹ embedded in (2K, 2K), zero on fixed stations."""
    k_total = len(index)
    out = np.zeros((2 * k_total, 2 * k_total))
    if h.shape[0] == 0:
        return out
    inv = _inverse(h)
    inv = 0.5 * (inv + inv.T)
    pos = np.flatnonzero(index >= 0)
    dof = (2 * pos[:, None] + np.arange(2)).reshape(-1)
    out[np.ix_(dof, dof)] = inv
    return out


def _blocks(joint: np.ndarray) -> np.ndarray:
    """Per-station 2×2 diagonal blocks (K, 2, 2) of a joint covariance (2K, 2K)."""
    k_total = joint.shape[0] // 2
    r = joint.reshape(k_total, 2, k_total, 2)
    return r[np.arange(k_total), :, np.arange(k_total), :]


# ----- the solve -------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetworkSolution:
    """Station positions (K, 2), their covariance, and what the solve did.

    ``covariance`` (K, 2, 2) per station and ``joint_covariance`` (2K, 2K), both zero on fixed
    stations; ``used`` (P,) the pairs in the final fit; ``rejected`` (P,) hinted-LOS pairs
    rejected as inconsistent; ``residuals_m`` (P,) ‖x̂_i − x̂_j‖ − d_ij for every pair;
    ``iterations`` LM iterations over every fit (robust, rejection rounds, refit).
    """

    positions: np.ndarray
    covariance: np.ndarray
    joint_covariance: np.ndarray
    used: np.ndarray
    rejected: np.ndarray
    residuals_m: np.ndarray
    iterations: int
    rejection_rounds: int
    relocated: int
    converged: bool
    cost: float

    @property
    def sigma_m(self) -> np.ndarray:
        """(K,) sqrt(tr Cov) of each station: its RMS position error if the model holds."""
        return np.sqrt(np.trace(self.covariance, axis1=1, axis2=2))


class _Problem:
    """The fixed parts of one solve: pairs, priors, the map of free stations."""

    def __init__(self, pairs, prior, prior_info, fixed, one_sided: bool = False) -> None:
        self.one_sided = one_sided
        self.i, self.j = pairs.i, pairs.j
        self.d, self.sigma = pairs.range_m, pairs.sigma_m
        self.prior, self.prior_info, self.fixed = prior, prior_info, fixed
        self.index = np.full(len(prior), -1, dtype=np.intp)
        self.index[~fixed] = np.arange(int((~fixed).sum()))
        self.n_free = int((~fixed).sum())

    def z(self, x: np.ndarray) -> np.ndarray:
        _, dist = _unit_vectors(x, self.i, self.j)
        return (dist - self.d) / self.sigma

    def cost(self, x: np.ndarray, active: np.ndarray, loss: str, c: float) -> float:
        z = self.z(x)[active]
        rho, _ = _rho_weight(z, loss, c, self.one_sided)
        off = (x - self.prior)[~self.fixed]
        quad = np.einsum("ka,kab,kb->", off, self.prior_info[~self.fixed], off)
        return 0.5 * (float(rho.sum()) + float(quad))

    def normal(self, x: np.ndarray, active: np.ndarray, loss: str, c: float):
        i, j = self.i[active], self.j[active]
        u, dist = _unit_vectors(x, i, j)
        sig = self.sigma[active]
        r = dist - self.d[active]
        _, w = _rho_weight(r / sig, loss, c, self.one_sided)
        info = w / sig**2
        h = _assemble(self.index, self.n_free, i, j, u, info, self.prior_info)
        g = _gradient(self.index, self.n_free, i, j, u, info * r, self.prior_info, x - self.prior)
        return h, g

    def fit(
        self,
        x: np.ndarray,
        active: np.ndarray,
        loss: str,
        c: float,
        max_iter: int,
        tol_m: float,
        cost_rtol: float = COST_RTOL,
    ) -> tuple[np.ndarray, int, bool]:
        """IRLS Levenberg–Marquardt from ``x``; returns (x, iterations, converged)."""
        if self.n_free == 0:
            return x, 0, True
        lam = 1e-6
        cost = self.cost(x, active, loss, c)
        free = np.flatnonzero(~self.fixed)
        for it in range(1, max_iter + 1):
            h, g = self.normal(x, active, loss, c)
            diag = np.maximum(h.diagonal(), 1e-12)
            while True:
                step = _solve_spd(h, lam * diag, -g).reshape(-1, 2)
                trial = x.copy()
                trial[free] += step
                new = self.cost(trial, active, loss, c)
                if new <= cost * (1.0 + 1e-12) + 1e-300 or np.abs(step).max() < tol_m:
                    break
                lam *= 10.0
                if lam > 1e10:
                    return x, it, True  # no decrease possible: at the minimum to rounding
            done = np.abs(step).max() < tol_m or cost - new <= cost_rtol * cost
            x, cost = trial, new
            lam = max(lam * 0.1, 1e-12)
            if done:
                return x, it, True
        return x, max_iter, False


def _offset_sensitivity(
    problem: _Problem, x: np.ndarray, active: np.ndarray, h: np.ndarray | sp.csc_matrix
) -> np.ndarray:
    """∂x̂/∂b (2K,), zero on fixed stations: how the least-squares solution moves per metre
    added to every range of the ``active`` pairs (H⁻¹ Σ a_ij/σ_ij²)."""
    i, j = problem.i[active], problem.j[active]
    u, _ = _unit_vectors(x, i, j)
    weight = 1.0 / problem.sigma[active] ** 2
    pull = _gradient(
        problem.index, problem.n_free, i, j, u, weight, problem.prior_info, np.zeros_like(x)
    )
    moved = _solve_spd(h, np.zeros(h.shape[0]), pull)
    out = np.zeros((len(problem.index), 2))
    free = problem.index >= 0
    out[free] = moved.reshape(-1, 2)[problem.index[free]]
    return out.reshape(-1)


def _relocate(
    problem: _Problem, x: np.ndarray, candidate: np.ndarray, c: float, gate: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each free station's consensus single fix from its ``candidate`` pairs, the other ends
    held at ``x``: every triple among its ``RELOCATE_NEAREST`` shortest ranges is trilaterated
    (and its current position kept as a hypothesis), the hypothesis with the most pairs within
    2·gate·σ_ij wins (ties: the smaller sum of z²), and its inliers are refitted by least
    squares (``fix.locate_batch``). The station moves there when its local cost
    Σ c²ρ(z²/c²) + prior term is lower at the fix. Returns (x, moved (K,) bool)."""
    i, j = problem.i[candidate], problem.j[candidate]
    d, sig = problem.d[candidate], problem.sigma[candidate]
    station = np.concatenate([i, j])
    other = np.concatenate([j, i])
    order = np.argsort(station, kind="stable")
    station, other = station[order], other[order]
    dd, ss = np.concatenate([d, d])[order], np.concatenate([sig, sig])[order]
    k_total = len(x)
    degree = np.bincount(station, minlength=k_total)
    width = int(degree.max()) if degree.size and degree.max() > 0 else 0
    moved = np.zeros(k_total, dtype=bool)
    if width < 3:
        return x, moved
    slot = np.arange(station.size) - np.repeat(np.cumsum(degree) - degree, degree)
    anchors = np.zeros((k_total, width, 2))
    ranges = np.full((k_total, width), np.nan)
    sigmas = np.ones((k_total, width))
    anchors[station, slot] = x[other]
    ranges[station, slot] = dd
    sigmas[station, slot] = ss
    # Only stations touching a candidate pair that disagrees with the fit are suspects.
    z = problem.z(x)
    off_pairs = candidate & (np.abs(z) > gate)
    suspect = np.zeros(k_total, dtype=bool)
    suspect[problem.i[off_pairs]] = suspect[problem.j[off_pairs]] = True
    suspect &= ~problem.fixed & (degree >= 3)
    rows_s = np.flatnonzero(suspect)
    if not rows_s.size:
        return x, moved
    anchors, ranges, sigmas = anchors[rows_s], ranges[rows_s], sigmas[rows_s]
    here, prior, prior_info = x[rows_s], problem.prior[rows_s], problem.prior_info[rows_s]
    n_s = len(rows_s)
    valid = np.isfinite(ranges)
    # Hypotheses: trilateration of every triple among the RELOCATE_NEAREST shortest ranges.
    near = np.argsort(np.where(valid, ranges, np.inf), axis=1, kind="stable")
    near = near[:, : min(RELOCATE_NEAREST, width)]
    triples = np.array(list(itertools.combinations(range(near.shape[1]), 3)), dtype=np.intp)
    members = near[:, triples]  # (K, T, 3)
    rows = np.arange(n_s)[:, None, None]
    tri_a, tri_d = anchors[rows, members], ranges[rows, members]
    tri_ok = np.isfinite(tri_d).all(axis=-1)
    n_t = triples.shape[0]
    all3 = np.ones((n_s * n_t, 3), dtype=bool)
    guess = _initial_guess(tri_a.reshape(-1, 3, 2), np.nan_to_num(tri_d).reshape(-1, 3), all3)
    guess = guess.reshape(n_s, n_t, 2)
    hyp = np.concatenate([guess, here[:, None, :]], axis=1)  # the current position competes too
    dist = np.linalg.norm(hyp[:, :, None, :] - anchors[:, None], axis=-1)
    resid = np.abs(dist - np.nan_to_num(ranges)[:, None])
    inlier = valid[:, None] & (resid <= 2.0 * gate * sigmas[:, None])
    signed = dist - np.nan_to_num(ranges)[:, None]
    short = valid[:, None] & (signed > 2.0 * gate * sigmas[:, None]) & problem.one_sided
    spread = np.where(inlier, (resid / sigmas[:, None]) ** 2, 0.0).sum(-1)
    votes = inlier.sum(axis=-1) - short.sum(axis=-1) - spread / (4.0 * gate**2 * width + 1.0)
    votes[:, :n_t] = np.where(tri_ok, votes[:, :n_t], -np.inf)
    best = np.argmax(votes, axis=1)
    found = locate_batch(anchors, ranges, inlier[np.arange(n_s), best], 1.0, robust=False)
    trial = np.where(np.isfinite(found.position), found.position, here)

    def local(p: np.ndarray) -> np.ndarray:
        dist = np.linalg.norm(p[:, None, :] - anchors, axis=-1)
        z = np.where(np.isfinite(ranges), (dist - np.nan_to_num(ranges)) / sigmas, 0.0)
        rho, _ = _rho_weight(z, "cauchy", c, problem.one_sided)
        off = p - prior
        return 0.5 * (rho.sum(axis=1) + np.einsum("ka,kab,kb->k", off, prior_info, off))

    better = local(trial) < local(here) - 1.0
    moved[rows_s[better]] = True
    out = x.copy()
    out[rows_s[better]] = trial[better]
    return out, moved


def _agrees(
    problem: _Problem, x: np.ndarray, active: np.ndarray, how: str, c: float, gate: float
) -> np.ndarray:
    """(P,) pairs consistent with the fit ``x``: an active pair |r| ≤ gate·σ_ij; any other
    |r| ≤ gate·√(σ_ij² + a_ijᵀ C a_ij), its innovation against the fit's covariance C."""
    z = problem.z(x)
    out = np.abs(z) <= gate
    out_of = np.flatnonzero(~active & ~out)
    if out_of.size:
        h, _ = problem.normal(x, active, how, c)
        cov = _joint_covariance(h, problem.index).reshape(len(x), 2, len(x), 2)
        i, j = problem.i[out_of], problem.j[out_of]
        u, _ = _unit_vectors(x, i, j)
        block = cov[i, :, i, :] + cov[j, :, j, :] - cov[i, :, j, :] - cov[j, :, i, :]
        var = problem.sigma[out_of] ** 2 + np.einsum("pa,pab,pb->p", u, block, u)
        r = z[out_of] * problem.sigma[out_of]
        out[out_of] = np.abs(r) <= gate * np.sqrt(var)
    return out


def _fixed_mask(fixed: np.ndarray, k_total: int) -> np.ndarray:
    """(K,) bool from a mask or a list of indices."""
    f = np.asarray(fixed)
    if f.dtype == bool:
        return f.reshape(k_total).copy()
    out = np.zeros(k_total, dtype=bool)
    out[f.astype(np.intp)] = True
    return out


def solve_network(
    pairs: PairRanges,
    prior_positions: np.ndarray,
    fixed: np.ndarray,
    prior_sigma_m: np.ndarray | float | None = None,
    *,
    prior_covariance: np.ndarray | None = None,
    initial: np.ndarray | None = None,
    loss: str = "cauchy",
    scale: float | None = None,
    gate: float | None = DEFAULT_GATE,
    use_hint: bool = True,
    readmit_nlos: bool = True,
    relocate: bool = True,
    one_sided: bool = True,
    refit: bool = True,
    offset_sigma_m: float = 0.0,
    max_iterations: int = 100,
    tol_m: float = 1e-4,
    cost_rtol: float = COST_RTOL,
) -> NetworkSolution:
    """Robust network solve for K stations from per-pair ranges; see the module docstring.

    ``prior_positions`` (K, 2): surveyed positions of ``fixed`` stations (K,) bool, reported
    landing positions of the others, with ``prior_sigma_m`` (K,) or scalar (inf: no prior) or
    ``prior_covariance`` (K, 2, 2). ``initial`` (K, 2) warm start, NaN rows from the prior.
    ``loss`` cauchy | soft_l1 | linear, ``scale`` its c (default 2.3849 for Cauchy, 1 for
    soft-L1). ``gate`` (None: no consensus rejection) on |z|; ``use_hint`` starts from the
    hinted-LOS pairs only; ``readmit_nlos`` then lets hinted-NLOS pairs that agree with the
    consensus in; a fit stops when no station moves ``tol_m`` or the cost falls by less
    than ``cost_rtol`` of itself in an iteration; ``relocate`` moves stations caught in a
    wrong basin to their consensus fix; ``one_sided`` keeps ranges shorter than the fit
    quadratic (NLOS only lengthens); ``refit`` refits the survivors with plain least
    squares; ``offset_sigma_m`` the σ of a range offset common to every pair (a calibration's,
    ``calibrate_offset``), added to the covariance along its sensitivity.
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    prior = np.asarray(prior_positions, dtype=float).reshape(-1, 2)
    k_total = len(prior)
    fix = _fixed_mask(fixed, k_total)
    if not np.isfinite(prior).all():
        raise ValueError("prior_positions must be finite")
    if len(pairs) and (max(pairs.i.max(), pairs.j.max()) >= k_total):
        raise ValueError(f"pairs name stations beyond the {k_total} given")
    c = scale if scale is not None else (CAUCHY_C if loss == "cauchy" else SOFT_L1_C)
    problem = _Problem(
        pairs, prior, _prior_information(k_total, prior_sigma_m, prior_covariance), fix
    )
    x = prior.copy()
    if initial is not None:
        init = np.asarray(initial, dtype=float).reshape(k_total, 2)
        ok = np.isfinite(init).all(axis=1) & ~fix
        x[ok] = init[ok]
    hinted = pairs.los_hint.copy() if use_hint else np.ones(len(pairs), dtype=bool)
    active = hinted.copy()
    iterations, rounds, converged, relocated = 0, 0, True, 0

    def fit(
        x: np.ndarray, active: np.ndarray, how: str, scale: float, final: bool = True
    ) -> np.ndarray:
        nonlocal iterations, converged
        most = max_iterations if final else STAGE_ITERATIONS
        x, it, ok = problem.fit(x, active, how, scale, most, tol_m, cost_rtol)
        iterations += it
        converged &= ok or not final
        return x

    def consensus(
        x: np.ndarray, active: np.ndarray, candidate: np.ndarray, how: str
    ) -> tuple[np.ndarray, np.ndarray]:
        nonlocal rounds
        while gate is not None and rounds < MAX_REJECTION_ROUNDS:
            z = problem.z(x)
            # One-sided: a pair measured shorter than the fit says the fit is wrong; kept.
            agree = candidate & ((z >= -gate) if one_sided else (np.abs(z) <= gate))
            agree &= (z <= gate) | active
            if np.array_equal(agree, active):
                break
            active = agree
            rounds += 1
            x = fit(x, active, how, c)
        return x, active

    if loss == "linear":
        x = fit(x, active, loss, c)
    else:  # graduated: the loss's scale starts at the residuals' and halves down to c
        stage = np.inf
        while True:
            z = np.abs(problem.z(x)[active])
            stage = max(c, min(1.4826 * float(np.median(z)) if z.size else c, stage / 2))
            x = fit(x, active, loss, stage, final=stage <= c)
            if stage <= c:
                break
    if relocate and loss != "linear":  # stations stuck in a wrong basin: robust single fixes
        for _ in range(RELOCATE_PASSES):
            x, moved = _relocate(problem, x, hinted, c, gate or DEFAULT_GATE)
            if not moved.any():
                break
            relocated += int(moved.sum())
            x = fit(x, active, loss, c)
    x, active = consensus(x, active, hinted, loss)
    if gate is not None:  # readmission: innovation gate for hinted LOS, own σ for hinted NLOS
        back = _agrees(problem, x, active, loss if not refit else "linear", c, gate)
        z = problem.z(x)
        strict = (z >= -NLOS_READMIT_Z) & (z <= gate)  # an NLOS bias makes z negative
        active = active | (back & hinted) | (strict & ~hinted & readmit_nlos)
    if refit and loss != "linear":
        x = fit(x, active, "linear", c)
    x, active = consensus(x, active, active.copy(), "linear" if refit else loss)
    final = "linear" if refit else loss
    h, _ = problem.normal(x, active, final, c)
    joint = _joint_covariance(h, problem.index)
    if offset_sigma_m > 0 and problem.n_free:
        along = _offset_sensitivity(problem, x, active, h)
        joint += offset_sigma_m**2 * np.outer(along, along)
    z = problem.z(x)
    return NetworkSolution(
        positions=x,
        covariance=_blocks(joint),
        joint_covariance=joint,
        used=active,
        rejected=hinted & ~active,
        residuals_m=z * pairs.sigma_m,
        iterations=iterations,
        rejection_rounds=rounds,
        relocated=relocated,
        converged=converged,
        cost=problem.cost(x, active, final, c),
    )


# ----- bounds ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetworkBound:
    """Cramér–Rao bound of the station network: joint (2K, 2K) and per station (K, 2, 2)."""

    joint_covariance: np.ndarray
    covariance: np.ndarray
    information: np.ndarray

    @property
    def sigma_m(self) -> np.ndarray:
        """(K,) sqrt(tr) of each station's bound, m."""
        return np.sqrt(np.trace(self.covariance, axis1=1, axis2=2))

    def rmse_m(self, stations: np.ndarray | None = None) -> float:
        """RMS bound over ``stations`` (default: every free station)."""
        s = self.sigma_m if stations is None else self.sigma_m[stations]
        free = s > 0 if stations is None else np.ones(len(s), dtype=bool)
        return float(np.sqrt(np.mean(s[free] ** 2)))


def network_fisher(
    positions: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    sigma_m: np.ndarray | float,
    fixed: np.ndarray,
    prior_sigma_m: np.ndarray | float | None = None,
    prior_covariance: np.ndarray | None = None,
) -> np.ndarray:
    """J_net (2F, 2F) over the free stations in index order, from LOS pairs (i, j) (P,)
    with range σ ``sigma_m`` (P,) or scalar at the true ``positions`` (K, 2), plus the priors.

    A station without a prior gets the weak one (σ = ``WEAK_PRIOR_M``), as in the solve.
    """
    x = np.asarray(positions, dtype=float).reshape(-1, 2)
    k_total = len(x)
    fix = _fixed_mask(fixed, k_total)
    a, b = np.asarray(i, dtype=np.intp), np.asarray(j, dtype=np.intp)
    sig = np.broadcast_to(np.asarray(sigma_m, dtype=float), a.shape)
    index = np.full(k_total, -1, dtype=np.intp)
    index[~fix] = np.arange(int((~fix).sum()))
    u, _ = _unit_vectors(x, a, b)
    prior_info = _prior_information(k_total, prior_sigma_m, prior_covariance)
    info = _assemble(index, int((~fix).sum()), a, b, u, 1.0 / sig**2, prior_info)
    return info if isinstance(info, np.ndarray) else info.toarray()


def network_crlb(
    positions: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    sigma_m: np.ndarray | float,
    fixed: np.ndarray,
    prior_sigma_m: np.ndarray | float | None = None,
    prior_covariance: np.ndarray | None = None,
) -> NetworkBound:
    """Cov(x̂) ⪰ J_net⁻¹ (``network_fisher``), embedded in (2K, 2K) with zeros on fixed
    stations, and its per-station blocks."""
    x = np.asarray(positions, dtype=float).reshape(-1, 2)
    fix = _fixed_mask(fixed, len(x))
    info = network_fisher(x, i, j, sigma_m, fix, prior_sigma_m, prior_covariance)
    index = np.full(len(x), -1, dtype=np.intp)
    index[~fix] = np.arange(int((~fix).sum()))
    joint = _joint_covariance(info, index)
    return NetworkBound(joint, _blocks(joint), info)


def tag_crlb(
    tags: np.ndarray,
    anchors: np.ndarray,
    sigma_m: np.ndarray | float,
    anchor_covariance: np.ndarray | None = None,
    used: np.ndarray | None = None,
) -> np.ndarray:
    """Bound (M, 2, 2) on the tag position at ``tags`` (M, 2) ranged by ``anchors`` (N, 2).

    ``anchor_covariance``: the anchors' joint covariance (2N, 2N) (e.g. ``network_crlb``'s
    ``joint_covariance``, or a solve's), or per anchor (N, 2, 2) when independent; None for
    exactly known anchors. ``sigma_m`` scalar, (N,) or (M, N); ``used`` (M, N) anchors that
    range the tag. J_tag = Uᵀ (R + Q)⁻¹ U (module docstring); a singular J gives inf.
    """
    p = np.asarray(tags, dtype=float).reshape(-1, 2)
    a = np.asarray(anchors, dtype=float).reshape(-1, 2)
    m, n = len(p), len(a)
    use = np.ones((m, n), dtype=bool) if used is None else np.broadcast_to(used, (m, n))
    diff = p[:, None, :] - a[None]
    u = diff / np.maximum(np.linalg.norm(diff, axis=-1, keepdims=True), 1e-9)
    u = np.where(use[..., None], u, 0.0)
    var = np.broadcast_to(np.asarray(sigma_m, dtype=float) ** 2, (m, n))
    s = np.zeros((m, n, n))
    s[:, np.arange(n), np.arange(n)] = np.where(use, var, 1.0)
    if anchor_covariance is not None:
        cov = np.asarray(anchor_covariance, dtype=float)
        if cov.shape == (n, 2, 2):
            full = np.zeros((n, 2, n, 2))
            full[np.arange(n), :, np.arange(n), :] = cov
        elif cov.shape == (2 * n, 2 * n):
            full = cov.reshape(n, 2, n, 2)
        else:
            raise ValueError(f"anchor_covariance must be ({2 * n}, {2 * n}) or ({n}, 2, 2)")
        s = s + np.einsum("mai,aibj,mbj->mab", u, full, u)
    x = np.linalg.solve(s, u)  # (R + Q)⁻¹ U
    info = np.einsum("mai,maj->mij", u, x)
    det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] * info[:, 1, 0]
    trace = info[:, 0, 0] + info[:, 1, 1]
    singular = det <= 1e-9 * np.maximum(trace, 1e-300) ** 2
    out = np.full((m, 2, 2), np.inf)
    ok = ~singular
    out[ok] = np.linalg.inv(info[ok])
    return out
