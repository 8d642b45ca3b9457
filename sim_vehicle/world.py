"""The simulated world: scenario files and their ground-truth geometry.

A scenario is one YAML file holding the floor (area polygon), its obstacles, where the UAVs
enter, what the vehicles, obstacle sensor and UWB radios can do, and an opaque ``law`` block
that only the ground station reads and validates. Every length is in metres, every speed in
m/s, every angle in degrees where the file holds one.

Frames: the scenario frame is x east, y north (metres, 2-D floor plane) with z up. A bearing
is measured clockwise from north, as MAVLink's OBSTACLE_DISTANCE in MAV_FRAME_LOCAL_NED does.

The ground truth here is for the simulator and for evaluation only: the ground station learns
the floor from what the vehicles report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from scipy import ndimage
from shapely.validation import explain_validity

from . import kernels
from .materials import DEFAULT_MATERIAL, canonical
from .nav_drift import DriftParams

Point = tuple[float, float]


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file, field and problem."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ObstacleSpec(_Strict):
    """One obstacle: a polygon, or an axis-aligned rectangle ``[x_min, y_min, x_max, y_max]``."""

    name: str | None = Field(None, description="Label shown in figures and error messages.")
    polygon: list[Point] | None = Field(None, description="Vertices in m, either winding.")
    rect: tuple[float, float, float, float] | None = Field(
        None, description="Rectangle [x_min, y_min, x_max, y_max] in m."
    )
    material: str | None = Field(
        None,
        description="What it is made of (sim_vehicle.materials: concrete, masonry, drywall, "
        "glass, wood, metal); the scenario's 'material' when omitted. Sets UWB loss and delay.",
    )

    @model_validator(mode="after")
    def _one_shape(self) -> ObstacleSpec:
        if self.material is not None:
            try:
                canonical(self.material)
            except ValueError as exc:
                label = f"obstacle '{self.name}'" if self.name else "obstacle"
                raise ValueError(f"{label}: {exc}") from None
        if (self.polygon is None) == (self.rect is None):
            raise ValueError("give exactly one of 'polygon' or 'rect'")
        if self.rect is not None:
            x0, y0, x1, y1 = self.rect
            if not (x1 > x0 and y1 > y0):
                raise ValueError(f"rect {list(self.rect)} needs x_max > x_min and y_max > y_min")
        elif len(self.polygon) < 3:
            raise ValueError(f"polygon needs at least 3 vertices, got {len(self.polygon)}")
        return self

    def vertices(self) -> list[Point]:
        if self.rect is not None:
            x0, y0, x1, y1 = self.rect
            return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        return list(self.polygon)


class HazardSpec(_Strict):
    """A hazard zone (fire, collapse) declared no-go at a time: the ground station is told of it
    then (``DeploymentEngine.declare_hazard``), never before; docs/deployment.md."""

    name: str | None = Field(None, description="Label, for the reader.")
    at_s: float = Field(ge=0, description="Simulated time the hazard is declared, s.")
    polygon: list[Point] | None = Field(None, description="Vertices in m, either winding.")
    rect: tuple[float, float, float, float] | None = Field(
        None, description="Rectangle [x_min, y_min, x_max, y_max] in m."
    )

    @model_validator(mode="after")
    def _one_shape(self) -> HazardSpec:
        if (self.polygon is None) == (self.rect is None):
            raise ValueError("give exactly one of 'polygon' or 'rect'")
        if self.rect is not None:
            x0, y0, x1, y1 = self.rect
            if not (x1 > x0 and y1 > y0):
                raise ValueError(f"rect {list(self.rect)} needs x_max > x_min and y_max > y_min")
        elif len(self.polygon) < 3:
            raise ValueError(f"polygon needs at least 3 vertices, got {len(self.polygon)}")
        return self

    def vertices(self) -> list[Point]:
        if self.rect is not None:
            x0, y0, x1, y1 = self.rect
            return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        return list(self.polygon)


class StartBoxSpec(_Strict):
    """Axis-aligned box where the UAVs enter; the first three base stations land in it."""

    min: Point = Field(description="Lower-left corner (x, y) in m.")
    max: Point = Field(description="Upper-right corner (x, y) in m.")

    @model_validator(mode="after")
    def _ordered(self) -> StartBoxSpec:
        if not (self.max[0] > self.min[0] and self.max[1] > self.min[1]):
            raise ValueError(f"max {list(self.max)} must exceed min {list(self.min)} in x and y")
        return self


class NavDriftSpec(_Strict):
    """The on-board navigation drift (``sim_vehicle.nav_drift``; docs/navigation.md)."""

    distance_fraction: float = Field(
        0.01, ge=0, le=0.2, description="σ of each vehicle's scale-factor error (1 = 100 %)."
    )
    walk_m_per_sqrt_m: float = Field(
        0.02, ge=0, le=1.0, description="Position random walk per √m flown, m/√m."
    )
    heading_deg_per_sqrt_min: float = Field(
        0.5, ge=0, le=30.0, description="Heading random walk while airborne, °/√min."
    )
    time_walk_m_per_sqrt_s: float = Field(
        0.0, ge=0, le=1.0, description="Position random walk per √s airborne, m/√s."
    )

    def params(self) -> DriftParams:
        return DriftParams(
            self.distance_fraction,
            self.walk_m_per_sqrt_m,
            self.heading_deg_per_sqrt_min,
            self.time_walk_m_per_sqrt_s,
        )


class VehicleSpec(_Strict):
    """What each multirotor can physically do."""

    v_max_m_s: float = Field(2.5, gt=0, description="Horizontal speed limit, m/s.")
    a_max_m_s2: float = Field(3.0, gt=0, description="Acceleration limit, m/s².")
    body_radius_m: float = Field(0.25, gt=0, description="Radius of the airframe, m.")
    takeoff_altitude_m: float = Field(1.5, gt=0, description="Flight altitude above floor, m.")
    climb_rate_m_s: float = Field(1.0, gt=0, description="Takeoff climb rate, m/s.")
    descent_rate_m_s: float = Field(0.7, gt=0, description="Landing descent rate, m/s.")
    nav_drift: NavDriftSpec | None = Field(
        None,
        description="On-board navigation drift (a mapping, {} for the defaults); none: ideal "
        "navigation. Off unless the scenario sets it: with it the GCS does not yet deploy "
        "safely on every seed (docs/navigation.md).",
    )

    @field_validator("nav_drift", mode="before")
    @classmethod
    def _none_is_ideal(cls, value: object) -> object:
        if value is None or (isinstance(value, str) and value.lower() in ("none", "off")):
            return None
        if isinstance(value, str | bool | int | float):
            raise ValueError(
                f"{value!r}: expected 'none' or a mapping of distance_fraction, "
                "walk_m_per_sqrt_m, heading_deg_per_sqrt_min, time_walk_m_per_sqrt_s"
            )
        return value


class SensorSpec(_Strict):
    """The 2-D range sensor reported as MAVLink OBSTACLE_DISTANCE (72 sectors of 5°)."""

    sectors: int = Field(72, ge=8, le=72, description="Number of sectors (MAVLink holds 72).")
    min_range_m: float = Field(0.1, ge=0, description="Closest range reported, m.")
    max_range_m: float = Field(8.0, gt=0, description="Farthest range reported, m.")
    rate_hz: float = Field(5.0, gt=0, description="OBSTACLE_DISTANCE rate, Hz.")

    @property
    def increment_deg(self) -> float:
        return 360.0 / self.sectors


class UwbSpec(_Strict):
    """UWB radios carried by every UAV and firefighter."""

    los_range_m: float = Field(
        15.0, gt=0, description="r_uwb: range within which a LOS base station counts for cover, m."
    )
    max_range_m: float = Field(40.0, gt=0, description="No range is measured beyond this, m.")
    ideal: bool = Field(
        False,
        description="Ideal UWB (the paper's premise): every obstacle concrete, the NLOS hint "
        "always right, no LOS bias; docs/error_model.md. --ideal sets it from the command line.",
    )


class TagSpec(_Strict):
    """A firefighter's UWB tag walking a scripted path (a single point means standing still)."""

    node_id: int = Field(ge=0, le=255, description="UWB node id of the tag.")
    path: list[Point] = Field(min_length=1, description="Waypoints in m, walked in order.")
    speed_m_s: float = Field(1.0, ge=0, description="Walking speed, m/s.")
    loop: bool = Field(True, description="Walk the path back to the start and repeat.")


class ScenarioSpec(_Strict):
    """A whole scenario file."""

    name: str = Field(description="Short name.")
    description: str = Field("", description="What the scenario represents.")
    area: list[Point] = Field(min_length=3, description="Floor outline in m; its edges are walls.")
    obstacles: list[ObstacleSpec] = Field(default_factory=list, description="Walls and blocks.")
    material: str = Field(
        DEFAULT_MATERIAL,
        description="Material of every obstacle that names none (sim_vehicle.materials).",
    )
    exterior_material: str | None = Field(
        None, description="Material outside the floor outline (facade); 'material' if omitted."
    )
    start_box: StartBoxSpec
    uavs: int = Field(ge=3, le=1000, description="Number of UAVs entering.")
    initial_speed_m_s: float = Field(1.0, ge=0, description="|v0| at entry, random direction.")
    grid_resolution_m: float = Field(0.5, gt=0, le=5, description="Cell size of every grid, m.")
    time_limit_s: float = Field(300.0, gt=0, description="Simulated time before giving up, s.")
    vehicle: VehicleSpec = Field(default_factory=VehicleSpec)
    sensor: SensorSpec = Field(default_factory=SensorSpec)
    uwb: UwbSpec = Field(default_factory=UwbSpec)
    tags: list[TagSpec] = Field(default_factory=list, description="Firefighter tags.")
    hazards: list[HazardSpec] = Field(
        default_factory=list,
        description="Hazard zones declared during the run (simulation only: the ground station "
        "learns of each at its time).",
    )
    law: dict[str, Any] = Field(
        default_factory=dict, description="Ground-station law parameters; validated by gcs."
    )

    @model_validator(mode="after")
    def _known_material(self) -> ScenarioSpec:
        for field, value in (
            ("material", self.material),
            ("exterior_material", self.exterior_material),
        ):
            try:
                canonical(value or self.material)
            except ValueError as exc:
                raise ValueError(f"scenario {field}: {exc}") from None
        return self

    def obstacle_materials(self) -> list[str]:
        """The canonical material name of each obstacle (the scenario default where unnamed)."""
        return [canonical(ob.material or self.material) for ob in self.obstacles]


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped with FireField."""
    folder = resources.files("sim_vehicle") / "scenarios"
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def read_scenario_file(ref: str | Path) -> tuple[dict[str, Any], str]:
    """Raw YAML mapping of a bundled name or a file path, and a label for error messages."""
    path = Path(ref)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file '{path}' does not exist")
        text, label = path.read_text(), str(path)
    else:
        names = bundled_scenarios()
        if str(ref) not in names:
            raise ScenarioError(f"unknown scenario '{ref}': bundled are {', '.join(names)}")
        text = (resources.files("sim_vehicle") / "scenarios" / f"{ref}.yaml").read_text()
        label = f"scenario '{ref}'"
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{label}: not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise ScenarioError(f"{label}: expected a mapping at the top level")
    return raw, label


def format_validation_error(label: str, exc: ValidationError) -> str:
    """One line per problem, each naming the dotted field path."""
    lines = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        lines.append(f"{label}: field '{where}': {err['msg']}")
    return "\n".join(lines)


def load_world(ref: str | Path) -> World:
    """Load and validate a scenario by bundled name or file path."""
    raw, label = read_scenario_file(ref)
    try:
        spec = ScenarioSpec.model_validate(raw)
    except ValidationError as exc:
        raise ScenarioError(format_validation_error(label, exc)) from None
    return World(spec, label)


@dataclass(frozen=True)
class Grid:
    """A regular grid over the floor; cell (iy, ix) has its centre at origin + (ix+½, iy+½)·res."""

    origin: tuple[float, float]
    resolution: float
    shape: tuple[int, int]  # (ny, nx)

    @classmethod
    def covering(cls, bounds: tuple[float, float, float, float], resolution: float) -> Grid:
        x0, y0, x1, y1 = bounds
        nx = max(1, math.ceil((x1 - x0) / resolution - 1e-9))
        ny = max(1, math.ceil((y1 - y0) / resolution - 1e-9))
        return cls((x0, y0), resolution, (ny, nx))

    @cached_property
    def centers(self) -> np.ndarray:
        """(ny, nx, 2) cell centres in m."""
        ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)

    def cell_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(iy, ix) of the cells holding ``points`` (..., 2), clipped into the grid."""
        p = np.asarray(points, dtype=float)
        ix = np.floor((p[..., 0] - self.origin[0]) / self.resolution).astype(np.intp)
        iy = np.floor((p[..., 1] - self.origin[1]) / self.resolution).astype(np.intp)
        return np.clip(iy, 0, self.shape[0] - 1), np.clip(ix, 0, self.shape[1] - 1)

    def inside(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        x = (p[..., 0] - self.origin[0]) / self.resolution
        y = (p[..., 1] - self.origin[1]) / self.resolution
        return (x >= 0) & (y >= 0) & (x < self.shape[1]) & (y < self.shape[0])


def bearing_unit(bearing_rad: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 2) in the scenario frame for bearings clockwise from north."""
    b = np.asarray(bearing_rad, dtype=float)
    return np.stack([np.sin(b), np.cos(b)], axis=-1)


def wedge_minima(
    ranges: np.ndarray, increment_deg: float, wedges: int = 8, yaw_rad: np.ndarray | float = 0.0
) -> np.ndarray:
    """A proximity sensor's sectors from ray scans: the least range in each of ``wedges``
    sectors of 360°/wedges, as ArduPilot's proximity library reports them (AP_Proximity_
    Boundary_3D: body yaw ψ falls in sector ⌊wrap₃₆₀(ψ + w/2) / w⌋, w = 360°/wedges).

    ``ranges`` (N, K): ray k at bearing k·increment clockwise from north; ``yaw_rad`` (N,) or
    scalar turns the wedges with the body (wedge 0 centred on the nose). Returns (N, wedges);
    a wedge no ray falls in is NaN.
    """
    r = np.asarray(ranges, dtype=float)
    r = r.reshape(-1, r.shape[-1])
    width = 360.0 / wedges
    body = np.arange(r.shape[1]) * increment_deg - np.degrees(np.asarray(yaw_rad, float))[..., None]
    sector = (np.mod(body + width / 2, 360.0) // width).astype(np.intp) % wedges
    sector = np.broadcast_to(sector, r.shape)
    out = np.empty((r.shape[0], wedges))
    for k in range(wedges):
        inside = sector == k
        out[:, k] = np.where(inside, r, np.inf).min(axis=1)
        out[~inside.any(axis=1), k] = np.nan
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


class World:
    """Ground-truth geometry of one scenario, compiled to numpy arrays for fast queries."""

    def __init__(self, spec: ScenarioSpec, label: str = "scenario") -> None:
        self.spec = spec
        self.label = label
        self.area = shapely.Polygon(spec.area)
        if not self.area.is_valid:
            raise ScenarioError(f"{label}: field 'area': {explain_validity(self.area)}")
        self.obstacles: list[shapely.Polygon] = []
        for i, ob in enumerate(spec.obstacles):
            poly = shapely.Polygon(ob.vertices())
            if not poly.is_valid:
                raise ScenarioError(f"{label}: field 'obstacles.{i}': {explain_validity(poly)}")
            if not poly.intersects(self.area):
                raise ScenarioError(f"{label}: field 'obstacles.{i}': lies outside the area")
            self.obstacles.append(poly)
        # Ground truth for the UWB model (sim_vehicle.uwb_model.MaterialMap): what each
        # obstacle is made of, and the outside of the floor outline (its exterior wall).
        self.obstacle_materials: list[str] = spec.obstacle_materials()
        self.exterior_material: str = canonical(spec.exterior_material or spec.material)
        self.free_space = self.area.difference(shapely.union_all(self.obstacles))
        self._check_start_box()
        # Wall segments: area boundary first (owner -1), then each obstacle's edges.
        segs, owners = [], []
        for owner, poly in [(-1, self.area), *enumerate(self.obstacles)]:
            ring = np.asarray(poly.exterior.coords)
            segs.append(np.stack([ring[:-1], ring[1:]], axis=1))
            owners.append(np.full(len(ring) - 1, owner))
        seg = np.concatenate(segs)
        self.edge_a, self.edge_b = seg[:, 0].copy(), seg[:, 1].copy()
        self.edge_owner = np.concatenate(owners).astype(np.int64)
        # Farther than this from every wall, a crossing number decides a point's side exactly.
        self._side_tolerance = 1e-9 * (1.0 + float(np.abs(seg).max()))
        self._build_distance_field()

    # ----- validation ----------------------------------------------------------------------
    def _check_start_box(self) -> None:
        box = self.start_box
        if not self.area.contains(box):
            raise ScenarioError(f"{self.label}: field 'start_box': not inside the area")
        free = box.intersection(self.free_space).area
        need = self.spec.uavs * (2 * self.spec.vehicle.body_radius_m + 0.5) ** 2
        if free < need:
            raise ScenarioError(
                f"{self.label}: field 'start_box': {free:.1f} m² free, "
                f"too small for {self.spec.uavs} UAVs (needs about {need:.1f} m²)"
            )

    # ----- basic properties ----------------------------------------------------------------
    @property
    def start_box(self) -> shapely.Polygon:
        (x0, y0), (x1, y1) = self.spec.start_box.min, self.spec.start_box.max
        return shapely.box(x0, y0, x1, y1)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(self.area.bounds)

    def grid(self, resolution: float | None = None) -> Grid:
        return Grid.covering(self.bounds, resolution or self.spec.grid_resolution_m)

    def free_mask(self, grid: Grid) -> np.ndarray:
        """Cells whose centre lies in free space (inside the area, outside every obstacle)."""
        c = grid.centers
        return shapely.contains_xy(self.free_space, c[..., 0], c[..., 1])

    def is_free(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=float)
        return shapely.contains_xy(self.free_space, p[..., 0], p[..., 1])

    # ----- exact segment queries -----------------------------------------------------------
    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point (N, 2) to the nearest wall; negative inside an obstacle."""
        return self.clearance_and_inside(points)[0]

    def clearance_and_inside(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`clearance` of each point (N, 2), and whether it lies inside the area outline.

        Inside means as ``shapely.contains_xy`` has it (a point on the outline is not), and the
        clearance is negative where :meth:`is_free` is false. Both come from one compiled pass;
        the few points within rounding of a wall are settled by shapely.
        """
        p = np.ascontiguousarray(points, dtype=float).reshape(-1, 2)
        d, in_area, in_obstacle, certain = kernels.locate_points(
            p, self.edge_a, self.edge_b, self.edge_owner, self._side_tolerance
        )
        free = in_area & ~in_obstacle
        if not certain.all():
            unsure = np.nonzero(~certain)[0]
            free[unsure] = self.is_free(p[unsure])
            in_area[unsure] = shapely.contains_xy(self.area, p[unsure, 0], p[unsure, 1])
        return np.where(free, d, -d), in_area

    def _crossings(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(M, E) bool: segment a→b properly crosses wall edge e."""
        r = (b - a)[:, None, :]
        s = (self.edge_b - self.edge_a)[None]
        qp = self.edge_a[None] - a[:, None, :]
        denom = _cross(r, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross(qp, s) / denom
            u = _cross(qp, r) / denom
        return (np.abs(denom) > 1e-12) & (t > 0) & (t < 1) & (u >= 0) & (u <= 1)

    def line_of_sight(self, a: np.ndarray, b: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """True where the segment a→b (M, 2 each) crosses no wall or obstacle.

        The test of :meth:`_crossings`, compiled (``chunk`` is no longer needed and ignored).
        """
        a = np.ascontiguousarray(a, dtype=float).reshape(-1, 2)
        b = np.asarray(b, dtype=float).reshape(-1, 2)
        if b.shape != a.shape:  # one end shared by every segment
            b = np.broadcast_to(b, a.shape)
        b = np.ascontiguousarray(b)  # (a broadcast view would be read-only: a second signature)
        return kernels.segments_clear(a, b, self.edge_a, self.edge_b)

    def obstacles_crossed(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Number of distinct obstacles (and outer walls, counted once) each segment passes."""
        a = np.asarray(a, dtype=float).reshape(-1, 2)
        b = np.broadcast_to(np.asarray(b, dtype=float).reshape(-1, 2), a.shape)
        hits = self._crossings(a, b)
        owners = self.edge_owner + 1  # area boundary becomes owner 0
        per_owner = np.zeros((len(a), owners.max() + 1), dtype=bool)
        rows, cols = np.nonzero(hits)
        per_owner[rows, owners[cols]] = True
        return per_owner.sum(axis=1)

    # ----- fast ray casting ----------------------------------------------------------------
    def _build_distance_field(self) -> None:
        x0, y0, x1, y1 = self.bounds
        res = max(0.05, max(x1 - x0, y1 - y0) / 2000.0)
        grid = Grid.covering((x0 - res, y0 - res, x1 + res, y1 + res), res)
        free = self.free_mask(grid)
        # Distance from each free cell centre to the nearest blocked centre, made conservative.
        edt = ndimage.distance_transform_edt(free) * res - res * math.sqrt(0.5)
        self._sdf = np.where(free, np.maximum(edt, 0.0), 0.0).astype(np.float32)
        self._sdf_grid = grid

    def clearance_bound(self, points: np.ndarray) -> np.ndarray:
        """A cheap lower bound on :meth:`clearance` (0 in obstacles), from the distance field.

        One table look-up per point: use it to skip exact queries for points far from walls.
        """
        iy, ix = self._sdf_grid.cell_of(np.asarray(points, dtype=float).reshape(-1, 2))
        return np.maximum(self._sdf[iy, ix] - self._sdf_grid.resolution, 0.0)

    def raycast(self, origins: np.ndarray, directions: np.ndarray, max_range: float) -> np.ndarray:
        """Exact distance along each ray to the first wall, capped at ``max_range``.

        ``origins`` (N, 2) and unit ``directions`` (N, K, 2) or (K, 2).
        """
        o = np.ascontiguousarray(origins, dtype=float).reshape(-1, 2)
        dirs = np.asarray(directions, dtype=float)
        d = np.ascontiguousarray(np.broadcast_to(dirs, (o.shape[0], *dirs.shape[-2:])))
        return kernels.cast_rays(o, d, self.edge_a, self.edge_b, float(max_range))

    def scan(self, positions: np.ndarray) -> np.ndarray:
        """OBSTACLE_DISTANCE-style scans (N, sectors) in m; max_range + res means nothing seen.

        Sector k points at bearing k·increment clockwise from north (MAV_FRAME_LOCAL_NED).
        """
        sensor = self.spec.sensor
        o = np.ascontiguousarray(positions, dtype=float).reshape(-1, 2)
        dist = kernels.cast_sector_rays(
            o,
            self._sector_directions,
            math.radians(sensor.increment_deg),
            self.edge_a,
            self.edge_b,
            float(sensor.max_range_m),
        )
        return np.maximum(dist, sensor.min_range_m)

    @cached_property
    def _sector_directions(self) -> np.ndarray:
        """(sectors, 2) unit vectors of the scan's sectors, sector k at k·increment."""
        sensor = self.spec.sensor
        bearings = np.deg2rad(np.arange(sensor.sectors) * sensor.increment_deg)
        return np.ascontiguousarray(bearing_unit(bearings))

    # ----- placements ----------------------------------------------------------------------
    def start_positions(
        self, count: int, rng: np.random.Generator, spacing: float = 1.0
    ) -> np.ndarray:
        """``count`` seeded points in the start box, ≥ ``spacing`` apart and clear of walls.

        A jittered hexagonal lattice: random sequential placement jams at about half the
        packing density, a lattice fills the box evenly however many UAVs it must hold.
        """
        (x0, y0), (x1, y1) = self.spec.start_box.min, self.spec.start_box.max
        margin = self.spec.vehicle.body_radius_m + 0.2
        pitch = spacing * 1.15
        rows = np.arange(y0 + margin, y1 - margin + 1e-9, pitch * math.sqrt(0.75))
        pts = [
            (x, y)
            for j, y in enumerate(rows)
            for x in np.arange(x0 + margin + (j % 2) * pitch / 2, x1 - margin + 1e-9, pitch)
        ]
        lattice = np.asarray(pts).reshape(-1, 2)
        lattice = lattice[self.clearance(lattice) >= margin]
        if len(lattice) < count:
            raise ScenarioError(
                f"{self.label}: field 'start_box': room for {len(lattice)} UAVs "
                f"{spacing} m apart, {count} requested"
            )
        chosen = lattice[rng.choice(len(lattice), size=count, replace=False)]
        angle = rng.uniform(0, 2 * math.pi, count)
        radius = rng.uniform(0, (pitch - spacing) / 2, count)
        jittered = chosen + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        clear = self.clearance(jittered) >= margin
        return np.where(clear[:, None], jittered, chosen)
