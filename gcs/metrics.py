"""Evaluation against ground truth: is the floor 3-LOS covered, is the chain localisable?

Only evaluation and the simulator look at ground truth; the live law never does.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.spatial import cKDTree

from sim_vehicle.world import World

REQUIRED_VIEWS = 3


def los_counts(world: World, stations: np.ndarray, radius: float) -> np.ndarray:
    """Per free cell of the world's grid, the number of stations within ``radius`` in LOS.

    Returns an (ny, nx) int array, −1 on cells that are not free.
    """
    grid = world.grid()
    free = world.free_mask(grid)
    centres = grid.centers[free]
    counts = np.zeros(len(centres), dtype=int)
    if len(stations):
        tree = cKDTree(centres)
        for s in np.asarray(stations, float):
            near = np.asarray(tree.query_ball_point(s, radius), dtype=np.intp)
            if near.size:
                counts[near] += world.line_of_sight(centres[near], s[None].repeat(near.size, 0))
    out = np.full(grid.shape, -1, dtype=int)
    out[free] = counts
    return out


def localisable_chain(world: World, stations: np.ndarray, radius: float) -> list[int]:
    """For each station in landing order, how many earlier stations it ranges to in LOS."""
    stations = np.asarray(stations, float)
    views = []
    for k in range(len(stations)):
        earlier = stations[:k]
        if k == 0:
            views.append(0)
            continue
        close = np.hypot(*(earlier - stations[k]).T) <= radius
        los = world.line_of_sight(earlier[close], stations[k][None].repeat(close.sum(), 0))
        views.append(int(los.sum()))
    return views


def relay_edges(world: World, stations: np.ndarray, distance: float) -> list[tuple[int, int]]:
    """Station pairs in LOS no farther apart than the relay distance d_r."""
    stations = np.asarray(stations, float)
    if len(stations) < 2:
        return []
    pairs = cKDTree(stations).query_pairs(distance, output_type="ndarray")
    if len(pairs) == 0:
        return []
    ok = world.line_of_sight(stations[pairs[:, 0]], stations[pairs[:, 1]])
    return [(int(a), int(b)) for a, b in pairs[ok]]


def cover_summary(
    world: World, stations: np.ndarray, excluded: shapely.Geometry | None = None
) -> dict[str, object]:
    """los3_fraction and localizable for stations (K, 2) in landing order.

    ``excluded``: cells whose centre lies in it (declared hazards) need no cover and are not
    counted.
    """
    radius = world.spec.uwb.los_range_m
    counts = los_counts(world, stations, radius)
    free = counts >= 0
    if excluded is not None:
        centres = world.grid().centers
        free &= ~shapely.intersects_xy(excluded, centres[..., 0], centres[..., 1])
    views = localisable_chain(world, stations, radius)
    return {
        "los3_fraction": float((counts[free] >= REQUIRED_VIEWS).mean()),
        "localizable": bool(len(stations) >= 3 and all(v >= 3 for v in views[3:])),
        "uncovered_cells": int((counts[free] < REQUIRED_VIEWS).sum()),
        "min_earlier_views": int(min(views[3:])) if len(views) > 3 else None,
    }
