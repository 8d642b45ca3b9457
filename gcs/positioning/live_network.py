"""The base-station network solved live from the UWB console's inter-station ranges (sans-IO).

Frames in, solutions out: no port, clock or thread here (``gcs.network_service`` is the edge
that runs a solve off the asyncio loop). Times are the UWB module's (``NodeFrame.time_s``).

What is collected
-----------------
Every frame reported by a registered base station's node (NodeFrame2 on NLink) lists its
ranges to its neighbours; each range to another registered station is one sample of the pair
(i, j), whichever of the two reported it. Per pair only the newest ``RING_SAMPLES`` samples
are kept, in a fixed-size ring with their NLOS hints (rx − fp > 6 dB): memory is
O(pairs · RING_SAMPLES), whatever the run's length. Both modules sit at the same height on the
floor, so a range between them is already a floor range (no Δz correction).

When it is solved
-----------------
A solve is due (:meth:`LiveNetwork.due`) when there is a free station and a sample not yet
seen by a solve, and either a station registered since the last solve or ``SOLVE_PERIOD_S``
of module time have passed. :meth:`LiveNetwork.request` snapshots the rings into a
:class:`SolveRequest` (copies: the collector goes on filling while a worker solves it);
:func:`solve` is pure and may run on any thread; :meth:`LiveNetwork.accept` takes its answer.

The problem handed to ``solve_network`` (module docstring of ``gcs.positioning.network``):

    pairs     summarise_ranges over every ring sample (trimmed mean d_ij,
              σ_ij² = σ̃²/n_ij + σ_l², σ_l = ``LINK_SIGMA_M`` a held link's own excess),
              less the range offset b̂ calibrated on the surveyed start-box pairs
              (``calibrate_offset``; its σ_b goes into the covariance)
    fixed     the three start-box stations, at their registered (surveyed) positions
    priors    x̄_k = station k's registered landing position, P_k = σ_k² I, σ_k the
              per-axis σ registered with it: the UWB-aided position's covariance
              (``gcs.positioning.aided``; its larger semi-axis), ``LANDING_PRIOR_SIGMA_M``
              when none is given
    initial   the previous solution (a new station's row NaN: it starts from its prior)

so that, over the free stations x and the accepted pairs A,

    x̂ = argmin ½ Σ_{(i,j)∈A} c²ρ(z_ij²/c²) + ½ Σ_k ‖x_k − x̄_k‖² / σ_p²,
    z_ij = (‖x_i − x_j‖ − d_ij) / σ_ij

(Cauchy ρ, consensus rejection, a least-squares refit), with Cov(x̂_k) ≈ [H⁻¹]_kk from the
normal matrix at the refit. Each station is reported with that 2×2 block C_k and
σ_k = √tr C_k; its 95 % ellipse (the page's) has semi-axes √(χ²₂(0.95) λ) = √(5.991 λ) along
the eigenvectors of C_k, λ its eigenvalues.

What the tracker uses
---------------------
:meth:`LiveNetwork.anchor_position`: a station's solved position once a converged solve gives
it a finite σ, else its registered one. Fixed stations keep their surveyed position.

A station a repair flies again (:meth:`LiveNetwork.suspend_station`) has its samples dropped
and none taken while it flies; when it lands it is registered again at its new position
(``add_station``), and until a solve from that registration comes back it is at it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs.positioning.network import (
    NetworkSolution,
    calibrate_offset,
    shift_ranges,
    solve_network,
    summarise_ranges,
)
from uwb_driver.frame import NLOS_RSSI_GAP_DB, NodeFrame

RING_SAMPLES = 64  # newest samples kept per pair: ~6 s at 5 Hz from both ends
SOLVE_PERIOD_S = 5.0  # module s between periodic re-solves while ranges accumulate
LANDING_PRIOR_SIGMA_M = 0.3  # σ of a landing position's prior when none is registered with it
MIN_PRIOR_SIGMA_M = 0.05  # a fused landing position is never trusted beyond this (per axis)
# σ_l: a held LOS link's own excess, which averaging does not remove (DW1000 LOS errors of
# 0.1–0.3 m in cluttered rooms, Barral et al., Sensors 19(16):3464, 2019; APS011 multipath).
LINK_SIGMA_M = 0.1


@dataclass(frozen=True)
class SolveRequest:
    """One solve's inputs, copied out of the collector (safe to hand to another thread)."""

    time_s: float  # module time of the newest frame
    nodes: np.ndarray  # (K,) UWB node of each station, registration order
    registered: np.ndarray  # (K, 2) registered positions, m
    fixed: np.ndarray  # (K,) bool
    prior_sigma_m: np.ndarray  # (K,) inf on fixed stations
    initial: np.ndarray | None  # (K, 2) warm start, NaN rows for new stations
    pairs: np.ndarray  # (P, 2) station indices (i < j) of each ring
    ring_m: np.ndarray  # (P, R) ring samples, m, NaN where not filled yet
    ring_nlos: np.ndarray  # (P, R) their NLOS hints
    sigma_m: float  # LOS σ of one range
    link_sigma_m: float  # σ of a held link's excess (LINK_SIGMA_M)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(i, j, range, NLOS hint) of every filled ring slot, (S,) each."""
        filled = np.isfinite(self.ring_m)
        rows, _ = np.nonzero(filled)
        ij = self.pairs[rows]
        return ij[:, 0], ij[:, 1], self.ring_m[filled], self.ring_nlos[filled]


@dataclass(frozen=True)
class LiveSolution:
    """A solve's answer per station, and what it used."""

    time_s: float
    nodes: np.ndarray  # (K,)
    registered: np.ndarray  # (K, 2)
    fixed: np.ndarray  # (K,)
    positions: np.ndarray  # (K, 2)
    covariance: np.ndarray  # (K, 2, 2), zero on fixed stations
    converged: bool
    pairs: int
    samples: int
    links_used: int
    links_rejected: int
    residual_rms_m: float  # over the pairs in the final fit
    iterations: int
    range_offset_m: float  # b̂, taken off every range (the tracker's too)
    range_offset_sigma_m: float

    @property
    def sigma_m(self) -> np.ndarray:
        """(K,) √tr Cov: each station's RMS position error if the model holds."""
        return np.sqrt(np.trace(self.covariance, axis1=1, axis2=2))

    @property
    def usable(self) -> np.ndarray:
        """(K,) free stations the tracker may move to: a converged solve, a finite σ."""
        return ~self.fixed & np.isfinite(self.sigma_m) & self.converged

    def event(self) -> dict[str, object]:
        """What events.jsonl records of it."""
        return {
            "module_time_s": round(self.time_s, 3),
            "stations": len(self.nodes),
            "free": int((~self.fixed).sum()),
            "pairs": self.pairs,
            "samples": self.samples,
            "links_used": self.links_used,
            "links_rejected": self.links_rejected,
            "residual_rms_m": _round(self.residual_rms_m, 4),
            "iterations": self.iterations,
            "converged": self.converged,
            "range_offset_m": _round(self.range_offset_m, 4),
            "range_offset_sigma_m": _round(self.range_offset_sigma_m, 4),
            "max_sigma_m": _round(float(self.sigma_m.max()), 4) if len(self.nodes) else None,
            "max_shift_m": _round(
                float(np.linalg.norm(self.positions - self.registered, axis=1).max()), 4
            )
            if len(self.nodes)
            else None,
        }


def _round(value: float, digits: int) -> float | None:
    return round(value, digits) if math.isfinite(value) else None


def solve(request: SolveRequest) -> LiveSolution:
    """Summarise the samples per pair and solve the network (pure; any thread)."""
    i, j, ranges_m, nlos_hint = request.samples()
    pairs = summarise_ranges(
        i, j, ranges_m, nlos_hint, request.sigma_m, link_sigma_m=request.link_sigma_m
    )
    offset, offset_sigma = calibrate_offset(pairs, request.registered, request.fixed)
    result: NetworkSolution = solve_network(
        shift_ranges(pairs, offset),
        request.registered,
        request.fixed,
        request.prior_sigma_m,
        initial=request.initial,
        offset_sigma_m=offset_sigma,
    )
    resid = result.residuals_m[result.used]
    return LiveSolution(
        time_s=request.time_s,
        nodes=request.nodes.copy(),
        registered=request.registered.copy(),
        fixed=request.fixed.copy(),
        # a fixed station is its survey: the solve's row for it is the prior anyway
        positions=np.where(request.fixed[:, None], request.registered, result.positions),
        covariance=result.covariance,
        converged=bool(result.converged),
        pairs=len(pairs),
        samples=int(ranges_m.size),
        links_used=int(result.used.sum()),
        links_rejected=int(result.rejected.sum()),
        residual_rms_m=float(np.sqrt(np.mean(resid**2))) if resid.size else math.nan,
        iterations=int(result.iterations),
        range_offset_m=offset,
        range_offset_sigma_m=offset_sigma,
    )


class StationRanges:
    """Inter-station range samples, a fixed-size ring per pair (sans-IO)."""

    def __init__(self, ring: int = RING_SAMPLES) -> None:
        self.ring = ring
        self.index: dict[int, int] = {}  # UWB node -> station index (registration order)
        self.pair_row: dict[tuple[int, int], int] = {}  # (i < j) -> ring row
        self._pairs = np.zeros((0, 2), dtype=np.intp)
        self._range = np.full((0, ring), np.nan)
        self._nlos = np.zeros((0, ring), dtype=bool)
        self._next = np.zeros(0, dtype=np.intp)  # ring slot the next sample overwrites
        self.samples = 0  # every sample taken
        self.frames = 0  # frames from registered stations
        self.off: set[int] = set()  # stations in flight again: none of their ranges taken

    def add_station(self, node: int) -> int:
        """Station index of ``node`` (registered now if new)."""
        return self.index.setdefault(int(node), len(self.index))

    def _row(self, a: int, b: int) -> int:
        key = (a, b) if a < b else (b, a)
        row = self.pair_row.get(key)
        if row is None:
            row = self.pair_row[key] = len(self.pair_row)
            if row >= len(self._next):  # grow by doubling: amortised O(1) per new pair
                cap = max(16, 2 * len(self._next))
                self._pairs = np.resize(self._pairs, (cap, 2))
                self._range = np.vstack(
                    [self._range, np.full((cap - len(self._range), self.ring), np.nan)]
                )
                self._nlos = np.vstack(
                    [self._nlos, np.zeros((cap - len(self._nlos), self.ring), dtype=bool)]
                )
                self._next = np.concatenate(
                    [self._next, np.zeros(cap - len(self._next), dtype=np.intp)]
                )
            self._pairs[row] = key
        return row

    def on_frame(self, frame: NodeFrame) -> int:
        """Take the frame's ranges between registered stations; returns how many."""
        a = self.index.get(frame.id)
        if a is None or a in self.off:
            return 0
        self.frames += 1
        taken = 0
        for node in frame.nodes:
            b = self.index.get(node.id)
            if b is None or b == a or b in self.off or not math.isfinite(node.dis_m):
                continue
            row = self._row(a, b)
            slot = self._next[row]
            self._range[row, slot] = node.dis_m
            self._nlos[row, slot] = node.rx_rssi_dbm - node.fp_rssi_dbm > NLOS_RSSI_GAP_DB
            self._next[row] = (slot + 1) % self.ring
            taken += 1
        self.samples += taken
        return taken

    def suspend(self, k: int) -> None:
        """Station ``k`` moves: forget its samples and take none until :meth:`resume`."""
        self.off.add(k)
        n = len(self.pair_row)
        rows = np.flatnonzero((self._pairs[:n] == k).any(axis=1))
        self._range[rows] = np.nan
        self._next[rows] = 0

    def resume(self, k: int) -> None:
        self.off.discard(k)

    def rings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pairs (P, 2), ranges (P, R), hints (P, R)): copies, a plain memcpy, since this
        runs on the loop; flattening them is the worker's (``SolveRequest.samples``)."""
        n = len(self.pair_row)
        return self._pairs[:n].copy(), self._range[:n].copy(), self._nlos[:n].copy()

    def recent(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per pair, over its newest ``count`` samples: (pairs (P, 2), median range (P,) m,
        share NLOS-hinted (P,), samples (P,)); a pair with none has a NaN median."""
        n = len(self.pair_row)
        count = min(count, self.ring)
        slots = (self._next[:n, None] - 1 - np.arange(count)[None]) % self.ring
        rows = np.arange(n)[:, None]
        ranges, nlos = self._range[rows, slots], self._nlos[rows, slots]
        have = np.isfinite(ranges)
        samples = have.sum(axis=1)
        with np.errstate(invalid="ignore"):
            share = np.where(have, nlos, 0).sum(axis=1) / np.maximum(samples, 1)
        median = np.full(n, np.nan)
        some = samples > 0
        if some.any():
            median[some] = np.nanmedian(ranges[some], axis=1)
        return self._pairs[:n].copy(), median, share, samples

    @property
    def pairs(self) -> int:
        return len(self.pair_row)


class LiveNetwork:
    """The collector, the solve schedule and the latest accepted solution (sans-IO)."""

    def __init__(
        self,
        sigma_m: float,
        *,
        prior_sigma_m: float = LANDING_PRIOR_SIGMA_M,
        period_s: float = SOLVE_PERIOD_S,
        ring: int = RING_SAMPLES,
        link_sigma_m: float = LINK_SIGMA_M,
    ) -> None:
        self.sigma_m = sigma_m
        self.link_sigma_m = link_sigma_m
        self.prior_sigma_m = prior_sigma_m
        self.period_s = period_s
        self.ranges = StationRanges(ring)
        self.registered: list[np.ndarray] = []  # by station index
        self.fixed: list[bool] = []
        self.prior_sigmas: list[float] = []  # σ_k per axis, m (inf for fixed ones)
        self.solution: LiveSolution | None = None
        self.solves = 0
        self.time_s = -math.inf  # newest frame's module time
        self._requested_at = -math.inf
        self._requested_samples = 0
        self._registered_since = False  # a station registered since the last request

    def add_station(
        self, node: int, position: np.ndarray, fixed: bool, prior_sigma_m: float | None = None
    ) -> bool:
        """A station registered at ``position`` (x, y) m; ``fixed`` for a start-box one;
        ``prior_sigma_m`` the σ per axis of that position (None: the network's default).
        Returns False if the node was registered already (nothing changes), unless it was
        suspended (it flew again): then it is registered again here, from new ranges only."""
        k = self.ranges.index.get(int(node))
        sigma = self.prior_sigma_m if prior_sigma_m is None else float(prior_sigma_m)
        if k is not None:
            if k not in self.ranges.off:
                return False
            self.ranges.resume(k)
            self.registered[k] = np.asarray(position, dtype=float)[:2].copy()
            self.fixed[k] = bool(fixed)
            self.prior_sigmas[k] = math.inf if fixed else max(sigma, MIN_PRIOR_SIGMA_M)
            self._registered_since = True
            return True
        self.ranges.add_station(node)
        self.registered.append(np.asarray(position, dtype=float)[:2].copy())
        self.fixed.append(bool(fixed))
        self.prior_sigmas.append(math.inf if fixed else max(sigma, MIN_PRIOR_SIGMA_M))
        self._registered_since = True
        return True

    def suspend_station(self, node: int) -> None:
        """Station ``node`` takes off again (a repair flies it): its ranges no longer hold, so
        they are dropped and none is taken until it registers again (:meth:`add_station`).
        A node that is no station is ignored."""
        k = self.ranges.index.get(int(node))
        if k is not None:
            self.ranges.suspend(k)

    def _current(self, k: int) -> bool:
        """The latest solution answers for station ``k``: solved from its registration now
        (a station registered again since was not), and usable."""
        s = self.solution
        return (
            s is not None
            and k < len(s.nodes)
            and bool(s.usable[k])
            and k not in self.ranges.off
            and np.array_equal(s.registered[k], self.registered[k])
        )

    def on_frame(self, frame: NodeFrame) -> int:
        if math.isfinite(frame.time_s):
            self.time_s = max(self.time_s, frame.time_s)
        return self.ranges.on_frame(frame)

    @property
    def stations(self) -> int:
        return len(self.registered)

    def fresh(self) -> bool:
        """There is a free station and a sample no solve has seen yet."""
        return not all(self.fixed) and self.ranges.samples != self._requested_samples

    def due(self) -> bool:
        """A solve would tell something new, and it is time (see the module docstring)."""
        return self.fresh() and (
            self._registered_since or self.time_s - self._requested_at >= self.period_s
        )

    def request(self) -> SolveRequest:
        """Snapshot the solve's inputs now (and restart the schedule)."""
        self._requested_at = self.time_s
        self._requested_samples = self.ranges.samples
        self._registered_since = False
        k = self.stations
        fixed = np.array(self.fixed, dtype=bool)
        registered = np.array(self.registered).reshape(k, 2)
        initial = None
        if self.solution is not None:
            initial = np.full((k, 2), np.nan)
            done = len(self.solution.nodes)
            initial[:done] = self.solution.positions
            # A station registered again since starts from its new prior, not its old place.
            moved = ~(self.solution.registered == registered[:done]).all(axis=1)
            initial[:done][moved] = np.nan
        pairs, ring_m, ring_nlos = self.ranges.rings()
        return SolveRequest(
            time_s=self.time_s,
            nodes=np.array(list(self.ranges.index), dtype=np.int64),
            registered=registered,
            fixed=fixed,
            prior_sigma_m=np.array(self.prior_sigmas, dtype=float),
            initial=initial,
            pairs=pairs,
            ring_m=ring_m,
            ring_nlos=ring_nlos,
            sigma_m=self.sigma_m,
            link_sigma_m=self.link_sigma_m,
        )

    def accept(self, solution: LiveSolution) -> None:
        """Keep ``solution``: ``anchor_position`` and ``station`` answer from it from now on.
        A solve that did not converge replaces the last one too, and its stations fall back
        to their registered positions: a wrong fit is worse than a landing report."""
        self.solution = solution
        self.solves += 1

    @property
    def range_offset_m(self) -> float:
        """The range offset calibrated by the latest converged solve (0 before one, or while
        no surveyed pair has ranged): what the tracker and the aiding take off their ranges."""
        s = self.solution
        if s is None or not s.converged or not s.range_offset_sigma_m > 0:
            return 0.0
        return s.range_offset_m

    def anchor_position(self, node: int) -> np.ndarray:
        """Where the tag tracker puts station ``node``: solved if usable, else registered."""
        k = self.ranges.index[int(node)]
        if self._current(k):
            return self.solution.positions[k].copy()
        return self.registered[k].copy()

    def anchor(self, node: int) -> tuple[np.ndarray, tuple[float, float, float]] | None:
        """Station ``node``'s anchor position and its covariance (xx, xy, yy) m², for the
        vehicles' UWB aiding: solved with its solve's covariance when usable, else registered
        with its prior σ² I (0 for a fixed one); None for a node that is not a station."""
        k = self.ranges.index.get(int(node))
        if k is None or k in self.ranges.off:  # in flight again: no anchor
            return None
        s = self.solution
        if self._current(k):
            c = s.covariance[k]
            return s.positions[k], (float(c[0, 0]), float(c[0, 1]), float(c[1, 1]))
        var = 0.0 if self.fixed[k] else self.prior_sigmas[k] ** 2
        return self.registered[k], (var, 0.0, var)

    def station(self, node: int) -> dict[str, object] | None:
        """Station ``node``'s solved position, 2×2 covariance (xx, xy, yy) m² and σ m, or
        None before a solve that includes it."""
        k = self.ranges.index.get(int(node))
        s = self.solution
        if k is None or s is None or k >= len(s.nodes):
            return None
        c = s.covariance[k]
        return {
            "position": s.positions[k],
            "cov": (float(c[0, 0]), float(c[0, 1]), float(c[1, 1])),
            "sigma_m": float(s.sigma_m[k]),
            "fixed": bool(s.fixed[k]),
            "used": bool(s.usable[k]),
        }
