"""Base stations that moved: their ranges to the others no longer fit where they were solved
(sans-IO).

A landed station can be moved: kicked by a firefighter, pushed by a falling ceiling tile or a
hose. It still reports and ranges, but from somewhere else: its cover is no longer the one
planned, and the tracker would locate tags from a wrong anchor. The inter-station ranges
tell: once a converged network solve has placed station k from its ranges (σ_k at most half
its landing prior's; its *reference* x_k, kept until it is registered anew), each check
compares, for every pair (k, j) of stations, the median of the pair's newest
``RECENT_SAMPLES`` ranges d̃_kj (less the solve's range offset b̂) with the references:

    r_kj = d̃_kj − b̂ − ‖x_k − x_j‖

A LOS-hinted pair (at most half its recent samples NLOS-hinted) is *bad* when |r_kj| >
``MOVED_M``; an NLOS-hinted one only when r_kj < −``MOVED_M`` (a path through a wall is never
shorter than the straight line, but is longer by an unknown excess), and it is left out
otherwise. Station k has moved when at least ``MIN_BAD_LINKS`` of its judged pairs, and at least
``BAD_SHARE`` of them, are bad, in every check for ``PERSIST_S`` of time. One station
moved spoils one pair of each neighbour, so the neighbours do not pass the share; the station
itself spoils all of its own.

``MOVED_M`` = 0.5 m is five times σ_l, a held LOS link's own excess (0.1 m,
``gcs.positioning.live_network.LINK_SIGMA_M``), and about ten times the solved stations' σ
(docs/cooperative.md): a station moved less keeps most of its cover, and locates tags within
the metre FireField is for.
"""

from __future__ import annotations

import math

import numpy as np

from .positioning.live_network import LiveNetwork

MOVED_M = 0.5  # a pair's range off its references by more than this is bad, m
RECENT_SAMPLES = 10  # a pair's newest samples judged: ~1 s at 5 Hz from both ends
MIN_BAD_LINKS = 2
BAD_SHARE = 2 / 3
PERSIST_S = 3.0
NLOS_SHARE = 0.5  # a pair with more of its recent samples NLOS-hinted is judged as NLOS


class StationMoved:
    """Stations' references from the network solve; reports those whose ranges left them."""

    def __init__(
        self,
        threshold_m: float = MOVED_M,
        persist_s: float = PERSIST_S,
        recent: int = RECENT_SAMPLES,
    ) -> None:
        self.threshold_m = threshold_m
        self.persist_s = persist_s
        self.recent = recent
        self.reference: dict[int, np.ndarray] = {}  # node -> where the solve placed it
        self._registered: dict[int, np.ndarray] = {}  # node -> registration it holds for
        self._since: dict[int, float] = {}  # node -> first check that found it moved

    def forget(self, node: int) -> None:
        """``node`` is no station any more (retired, or it flew again): not judged again
        until it is registered anew."""
        self.reference.pop(int(node), None)
        self._since.pop(int(node), None)

    def update_references(self, network: LiveNetwork) -> None:
        """Take each station's reference from the latest converged solve, once per
        registration (a station registered anew gets a new one)."""
        s = network.solution
        if s is None or not s.converged:
            return
        # Placed by its ranges (solved at least twice as well as its landing prior: the solve
        # due at its registration has none of its ranges yet), or surveyed.
        prior = np.sqrt(2.0) * np.array(network.prior_sigmas[: len(s.nodes)])
        placed = (s.usable & (s.sigma_m < 0.5 * prior)) | s.fixed
        for k, node in enumerate(s.nodes.tolist()):
            if k in network.ranges.off or not placed[k]:
                continue
            registered = network.registered[k]
            held = self._registered.get(node)
            if held is not None and np.array_equal(held, registered):
                continue
            if not np.array_equal(s.registered[k], registered):  # solved before it re-landed
                continue
            self.reference[node] = s.positions[k].copy()
            self._registered[node] = registered.copy()
            self._since.pop(node, None)

    def check(self, t: float, network: LiveNetwork) -> list[tuple[int, dict]]:
        """(node, detail) of the stations found moved for ``persist_s`` at ``t``; they are
        forgotten (no longer judged)."""
        index = network.ranges.index
        node_of = {k: node for node, k in index.items()}
        ref = self.reference
        if len(ref) < 2:
            return []
        pairs, median, nlos_share, samples = network.ranges.recent(self.recent)
        if not len(pairs):
            return []
        a = np.array([node_of[k] for k in pairs[:, 0]])
        b = np.array([node_of[k] for k in pairs[:, 1]])
        both = np.array([x in ref and y in ref for x, y in zip(a, b, strict=True)])
        keep = both & (samples > 0) & np.isfinite(median)
        if not keep.any():
            return []
        a, b, median, nlos_share = a[keep], b[keep], median[keep], nlos_share[keep]
        pa = np.array([ref[x] for x in a])
        pb = np.array([ref[y] for y in b])
        residual = median - network.range_offset_m - np.hypot(*(pa - pb).T)
        los = nlos_share <= NLOS_SHARE
        bad = np.where(los, np.abs(residual) > self.threshold_m, residual < -self.threshold_m)
        judged = los | bad
        found: list[tuple[int, dict]] = []
        for node in list(ref):
            mine = ((a == node) | (b == node)) & judged
            n_judged, n_bad = int(mine.sum()), int((mine & bad).sum())
            moved = n_bad >= MIN_BAD_LINKS and n_bad >= BAD_SHARE * n_judged
            if not moved:
                self._since.pop(node, None)
                continue
            since = self._since.setdefault(node, t)
            if t - since >= self.persist_s:
                worst = residual[mine & bad]
                found.append(
                    (
                        node,
                        {
                            "links_bad": n_bad,
                            "links_judged": n_judged,
                            "median_residual_m": round(float(np.median(np.abs(worst))), 3),
                        },
                    )
                )
        for node, _ in found:
            self.forget(node)
        return found


def displacement_hint(detail: dict) -> str:
    """The console's words for a moved station's detail."""
    m = detail.get("median_residual_m", math.nan)
    return (
        f"its ranges to {detail['links_bad']} of {detail['links_judged']} stations are off "
        f"by {m:.2f} m (median): it moved"
    )
