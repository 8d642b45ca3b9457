"""Hazard zones: parts of the floor declared no-go while a deployment runs (issue 14).

A hazard is a polygon in the scenario frame (m), declared at a time: a fire front, a collapse,
a room the incident commander closes. Once declared its cells need no cover, hold no station,
and are no path; its boundary is a wall to the braking filter (docs/deployment.md). This module
is the geometry, pure and without a clock: :class:`HazardZones` is what the engine (and later
the live supervisor's operator command) holds, :func:`parse_rectangle` reads the
``gcs simulate --hazard`` option.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

# Evacuating vehicles aim this far beyond the braking filter's clearance from the boundary, so
# they leave the margin where the hazard point holds them still.
EXIT_MARGIN_M = 0.2


@dataclass
class HazardZones:
    """The hazards declared so far, as one union for the queries."""

    polygons: list[shapely.Polygon] = field(default_factory=list)
    declared_at_s: list[float] = field(default_factory=list)
    union: shapely.Geometry = field(default_factory=shapely.Polygon)
    _exit_ring: tuple | None = field(default=None, repr=False)  # (key, grown ring), cached

    def __bool__(self) -> bool:
        return bool(self.polygons)

    def add(self, vertices: np.ndarray | list, t: float) -> shapely.Polygon:
        """Declare the polygon ``vertices`` (K, 2) in m at time ``t``; returns it."""
        polygon = shapely.make_valid(shapely.Polygon(np.asarray(vertices, dtype=float)))
        if polygon.is_empty or polygon.area <= 0.0:
            raise ValueError("a hazard polygon needs a positive area")
        self.polygons.append(polygon)
        self.declared_at_s.append(float(t))
        self.union = shapely.union_all(self.polygons)
        shapely.prepare(self.union)
        return polygon

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(M,) True where points (M, 2) lie in a hazard (or on its boundary)."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        if not self:
            return np.zeros(len(points), dtype=bool)
        return shapely.intersects_xy(self.union, points[:, 0], points[:, 1])

    def within(self, points: np.ndarray, margin_m: float) -> np.ndarray:
        """(M,) True where points (M, 2) lie in a hazard or closer than ``margin_m`` to one."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        if not self:
            return np.zeros(len(points), dtype=bool)
        return shapely.distance(self.union, shapely.points(points)) < margin_m

    def mask(self, centres: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Grid (H, W) of the cell ``centres`` (H, W, 2) in a hazard, or within ``margin_m``
        of one (0: in it)."""
        flat = centres.reshape(-1, 2)
        hit = self.contains(flat) if margin_m <= 0.0 else self.within(flat, margin_m)
        return hit.reshape(centres.shape[:-1])

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest hazard boundary point (M, 2) to each of ``points`` (M, 2), and whether
        the point lies inside a hazard (M,): the obstacle point the braking filter keeps
        outside vehicles away from."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        return _nearest_on(self.union.boundary, points), self.contains(points)

    def exits(self, points: np.ndarray, clearance_m: float) -> np.ndarray:
        """Where each of ``points`` (M, 2) inside a hazard leaves it by the shortest way: the
        nearest point of the hazard grown by ``clearance_m`` + EXIT_MARGIN_M."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        grown = clearance_m + EXIT_MARGIN_M
        if self._exit_ring is None or self._exit_ring[0] != (len(self.polygons), grown):
            ring = shapely.buffer(self.union, grown).boundary
            self._exit_ring = ((len(self.polygons), grown), ring)
        return _nearest_on(self._exit_ring[1], points)


def _nearest_on(lines: shapely.Geometry, points: np.ndarray) -> np.ndarray:
    """The nearest point (M, 2) of ``lines`` to each of ``points`` (M, 2)."""
    if len(points) == 0:
        return np.zeros((0, 2))
    joins = shapely.shortest_line(lines, shapely.points(points))
    return shapely.get_coordinates(joins).reshape(-1, 2, 2)[:, 0]


def check_polygon(vertices: Any, floor: Sequence | None = None) -> np.ndarray:
    """An operator's hazard polygon, checked: its vertices (K, 2) in m. ValueError says what
    is wrong: not K ≥ 3 finite [x, y] pairs, no area, crossing itself (which side would be the
    hazard is a guess) or, given the ``floor`` outline, wholly off the floor (it would close
    nothing: most likely a typing error)."""
    try:
        points = np.asarray(vertices, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("a hazard polygon is a list [[x, y], ...] of numbers, in m") from None
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError("a hazard polygon is a list [[x, y], ...] of numbers, in m")
    if len(points) < 3:
        raise ValueError(f"a hazard polygon needs at least 3 vertices, not {len(points)}")
    if not np.isfinite(points).all():
        raise ValueError("a hazard polygon's coordinates must be finite numbers")
    polygon = shapely.Polygon(points)
    if shapely.make_valid(polygon).area <= 0.0:  # a bow tie's signed area may be 0: not this
        raise ValueError("a hazard polygon needs a positive area (its vertices are collinear)")
    if not polygon.is_valid:
        why = shapely.is_valid_reason(polygon)
        raise ValueError(f"a hazard polygon must not cross itself ({why})")
    if floor is not None and polygon.intersection(shapely.Polygon(floor)).area <= 0.0:
        raise ValueError("the hazard polygon lies wholly outside the floor")
    return points


def hazard_outline(polygon: shapely.Geometry) -> np.ndarray:
    """The exterior vertices (K, 2) of a hazard polygon (its largest part, if several)."""
    parts = [g for g in getattr(polygon, "geoms", [polygon]) if g.geom_type == "Polygon"]
    return np.asarray(max(parts, key=lambda g: g.area).exterior.coords)[:-1]


def rectangle(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    """The vertices of the axis-aligned rectangle [x0, x1] × [y0, y1]."""
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def parse_rectangle(text: str) -> tuple[list[tuple[float, float]], float]:
    """``"x0,y0,x1,y1@T"`` (m, s) → (the rectangle's vertices, its declaration time)."""
    corners, sep, at = text.partition("@")
    try:
        x0, y0, x1, y1 = (float(v) for v in corners.split(","))
        t = float(at)
    except ValueError:
        example = "30,10,45,25@40 (x0,y0,x1,y1@seconds)"
        raise ValueError(f"'{text}' is not a hazard like {example}") from None
    if not sep or not (x1 > x0 and y1 > y0) or t < 0:
        raise ValueError(f"'{text}': needs x1 > x0, y1 > y0 and a time ≥ 0 after '@'")
    return rectangle(x0, y0, x1, y1), t
