"""Obstacle scans as the engine takes them: ranges on its own sectors, and whether hits count.

The engine's scan (``Mission.sensor.sectors`` sectors, 72 of 5°) has sector j at bearing
θ_j = j·360°/sectors clockwise from north, and the belief map (``gcs.belief``) reads its
range r_j two ways (``kernels.mark_scans``):

* **free**: a cell at bearing ≈ θ_j (rounded to the sector) and distance d is known free if
  d < min(r_{j−1}, r_j, r_{j+1}) − 5 cm;
* **hit**: the point at r_j along θ_j is an obstacle (occupied cell, surface sample).

A source sector k of width w_k centred on b_k says "the nearest obstacle within the wedge
|ψ − b_k| ≤ w_k / 2 is at d_k". When the source is as fine as the engine (w ≤ 2·360°/sectors:
OBSTACLE_DISTANCE from PX4 or a companion lidar, 5° sectors) each engine sector takes the
nearest source sector and hits count: the obstacle is within a sector of θ_j.

A coarse source (ArduPilot's 45° proximity sectors) is resampled so that nothing unobserved is
claimed: engine sector j takes the *minimum* over the source wedges that overlap it,

    r_j = min { d_k : |θ_j − b_k| < (w_k + 360°/sectors) / 2 },  NaN if none overlaps
                                                                   or one of them is NaN,

which is sound for the free rule (every cell it frees lies in a wedge known free up to at
least r_j), and its hits do **not** count (``localized`` False): the obstacle is somewhere on
a 45° arc at r, not at θ_j, and marking all nine 5° sectors would draw a phantom 45° wall —
sticky in the map, blocking sight lines and doorways it merely faced. The wall's cells stay
unknown instead, which the map already treats as opaque and not traversable, and the law and
the safety filter still brake for the range (``law.nearest_obstacle_points`` reads the ranges,
not the hits). With no surface drawn, the belief map opens to sight only what was in range:
a free cell the range ends in is open on its fine (5 cm) cells within range, not as a whole
(``BeliefMap.integrate_scans``). A 72-sector source gives exactly the ranges it gave before,
and the map exactly the cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: A source sector at most this many engine sectors wide localizes its hit.
LOCALIZED_WIDTH_SECTORS = 2.0


@dataclass(frozen=True)
class SectorMap:
    """How one source layout (bearings, widths) lands on ``sectors`` engine sectors."""

    sectors: int
    index: np.ndarray | None  # nearest source sector per engine sector; None: the identity
    overlap: np.ndarray | None  # (sectors, n) bool for coarse sources, else None
    localized: bool  # the source's hits count (its sectors are as fine as the engine's)

    def apply(self, distances: np.ndarray, max_range_m: float) -> np.ndarray:
        """Engine ranges (..., sectors) from source distances (..., n) in m (NaN, inf kept as
        unknown and "nothing seen": inf becomes ``max_range_m``)."""
        d = np.minimum(np.asarray(distances, dtype=float), max_range_m)
        if self.overlap is None:
            return d if self.index is None else d[..., self.index]
        mask = self.overlap
        # NaN propagates through min: an unknown wedge vouches for nothing it touches.
        r = np.where(mask, d[..., None, :], np.inf).min(axis=-1)
        r[..., ~mask.any(axis=1)] = np.nan
        return r


def sector_map(bearings: np.ndarray, widths: np.ndarray | None, sectors: int) -> SectorMap:
    """The map from a source layout to the engine's sectors (see the module docstring).

    ``widths`` None (unknown) is taken as a fine source: nearest sector, hits count.
    """
    b = np.asarray(bearings, dtype=float)
    inc = 2 * math.pi / sectors
    target = np.arange(sectors) * inc
    gap = np.abs(np.mod(target[:, None] - b[None, :] + math.pi, 2 * math.pi) - math.pi)
    w = None if widths is None else np.asarray(widths, dtype=float)
    fine = w is None or (
        len(w) > 0
        and float(w.max()) <= LOCALIZED_WIDTH_SECTORS * inc + 1e-9
        and float(w.sum()) >= 2 * math.pi - 1e-6  # the sectors tile the circle
    )
    if fine:
        index = np.argmin(gap, axis=1)
        identity = len(b) == sectors and bool((index == np.arange(sectors)).all())
        return SectorMap(sectors, None if identity else index, None, True)
    overlap = gap < (w[None, :] + inc) / 2 - 1e-9
    localized = bool(float(w.max()) <= LOCALIZED_WIDTH_SECTORS * inc + 1e-9)
    return SectorMap(sectors, None, overlap, localized)


def engine_scan(scan, sectors: int, max_range_m: float) -> tuple[np.ndarray, bool]:
    """An ``ObstacleDistances`` scan as the engine wants it: ``sectors`` ranges (sector k at
    bearing k·360°/sectors from north, ≥ max_range_m where nothing was seen, NaN unknown) and
    whether its hits are localized (see the module docstring)."""
    bearings = scan.bearings_ned
    widths = getattr(scan, "widths_rad", None)
    key = (id(bearings), id(widths), sectors)
    cached = _SECTOR_MAPS.get(key)
    if cached is None or cached[0] is not bearings or cached[1] is not widths:
        mapping = sector_map(bearings, widths, sectors)
        cached = (bearings, widths, mapping)
        # The bridge shares one read-only bearings array per sensor layout; scans turned by
        # yaw (body frame) each bring their own, not worth keeping.
        shared = isinstance(bearings, np.ndarray) and not bearings.flags.writeable
        if shared and len(_SECTOR_MAPS) < 64:
            _SECTOR_MAPS[key] = cached
    mapping = cached[2]
    return mapping.apply(scan.distances_m, max_range_m), mapping.localized


def resample_scan(scan, sectors: int, max_range_m: float) -> np.ndarray:
    """The ranges of :func:`engine_scan` alone."""
    return engine_scan(scan, sectors, max_range_m)[0]


_SECTOR_MAPS: dict[tuple[int, int, int], tuple[object, object, SectorMap]] = {}
