"""Scenario loading for the ground station: the world file plus the law's parameters.

The scenario file's ``law`` block is validated here (the simulator treats it as opaque). What the
live ground station may know of a scenario is :class:`Mission`: the floor outline, the start
box, the vehicles' limits, the sensor geometry and the law's parameters, never the obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from sim_vehicle.world import (
    Grid,
    ScenarioError,
    SensorSpec,
    VehicleSpec,
    World,
    format_validation_error,
    load_world,
)


class _Block(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CoverageParams(_Block):
    """Sensing model G (eq. 4), coverage γ (eq. 5–6), penalty h (eq. 8) and eq. 10–14."""

    C0: float = Field(40.0, gt=0, description="Desired effective coverage C0 (peak·s).")
    sensing_radius_m: float = Field(5.0, gt=0, description="Sensing radius R, m.")
    sensing_peak_per_s: float = Field(
        60.0,
        gt=0,
        description=(
            "Peak sensing capacity M (coverage per second at the UAV): one pass at 2.5 m/s "
            "brings a 6 m wide swath to C0 = 40."
        ),
    )
    coverage_gain: float = Field(
        1.0,
        gt=0,
        description=(
            "Dimensionless k_c: 1 makes a UAV on the edge of an uncovered half-plane move at "
            "v_max (k_c = coverage_gain·v_max / (3·C0²·16·M·R/15))."
        ),
    )
    traction_gain_per_s: float = Field(1.0, gt=0, description="k_s of eq. 13, 1/s.")
    traction_enter_fraction: float = Field(
        0.1, gt=0, lt=1, description="Switch to traction when |v_coverage| < this · v_max."
    )
    traction_exit_fraction: float = Field(
        0.3, gt=0, lt=1, description="Back to coverage when |v_coverage| > this · v_max."
    )


class RepulsionParams(_Block):
    """Linear repulsion (eq. 15–16) from UAVs and from detected obstacle points."""

    uav_range_m: float = Field(1.5, gt=0, description="r0 between UAVs, m.")
    uav_gain_per_s: float = Field(3.0, ge=0, description="p0 between UAVs, 1/s.")
    obstacle_range_m: float = Field(1.0, gt=0, description="r0 from obstacle points, m.")
    obstacle_gain_per_s: float = Field(2.0, ge=0, description="p0 from obstacle points, 1/s.")


class AlignmentParams(_Block):
    """Viscous alignment with the braking curve D(r, a, p) (eq. 17–20) between UAVs."""

    slack_m_s: float = Field(0.25, ge=0, description="v^f: velocity slack, m/s.")
    stop_offset_m: float = Field(0.5, ge=0, description="r0^f: stopping point offset, m.")
    gain: float = Field(0.3, ge=0, description="F_s: alignment error reduction (1).")
    braking_gain_per_s: float = Field(2.0, gt=0, description="p^f, 1/s.")
    braking_accel_m_s2: float = Field(2.0, gt=0, description="a^f, m/s².")


class ShillParams(_Block):
    """Walls and obstacles as virtual "shill" agents (Vásárhelyi et al. 2018)."""

    speed_m_s: float = Field(1.0, ge=0, description="v_shill: shill speed away from wall, m/s.")
    stop_offset_m: float = Field(0.6, ge=0, description="r0_shill: stopping offset, m.")
    braking_gain_per_s: float = Field(2.0, gt=0, description="p_shill, 1/s.")
    braking_accel_m_s2: float = Field(2.0, gt=0, description="a_shill, m/s².")


class BrakingParams(_Block):
    """Braking-curve safety filter on the commanded velocity (docs/deployment.md).

    The closing speed of two UAVs, or of a UAV and a detected obstacle point, is capped at
    D(r − separation, a, p) (eq. 17): what can still be braked away before they get closer
    than ``separation``. Closer than ``uav_floor_m`` the cap turns negative,
    −(floor − r)·p: the pair is sent apart. The curve only stops closing, and what the
    commands do not show (a drifting vehicle's scale error flies it 1–2 % faster than told,
    seen only as its fused position creeps) would otherwise close a pair held inside the
    separation until it touches.
    """

    uav_separation_m: float = Field(0.9, gt=0, description="Closest two UAVs may get, m.")
    uav_floor_m: float = Field(
        0.65, gt=0, description="A pair closer than this is sent apart (a last resort), m."
    )
    position_sigmas: float = Field(
        2.0,
        ge=0,
        description="Separation and floor widened by this many σ of a pair's relative "
        "position (fused estimates' σ; 0 with exact positions).",
    )
    obstacle_clearance_m: float = Field(0.45, gt=0, description="Closest to an obstacle, m.")
    accel_m_s2: float = Field(2.0, gt=0, description="a of D: the braking assumed, m/s².")
    gain_per_s: float = Field(2.0, gt=0, description="p of D, 1/s.")


class StationParams(_Block):
    """Where UAVs land as base stations (see docs/deployment.md)."""

    los_margin_m: float = Field(
        0.3, ge=0, description="Plan cover with r_uwb minus this, so landing offsets keep it, m."
    )
    landing_tolerance_m: float = Field(0.3, gt=0, description="Land within this of a site, m.")
    landing_speed_m_s: float = Field(0.3, gt=0, description="…and slower than this, m/s.")
    min_spacing_m: float = Field(3.0, ge=0, description="No two stations closer than this, m.")
    candidate_spacing_m: float = Field(1.0, gt=0, description="Lattice of candidate sites, m.")
    first_triangle_side_m: float = Field(
        9.0, gt=0, description="Side of the triangle the first three stations land on, m."
    )
    home_spacing_m: float = Field(
        2.0, gt=0, description="Spacing of spare landing slots (beyond repulsion range), m."
    )
    site_timeout_s: float = Field(90.0, gt=0, description="Give a site up after this, s.")
    reserve_spares: int = Field(
        0,
        ge=0,
        description="Vehicles the plan holds back as spares for repairs; released to "
        "it when the cover cannot be met without them.",
    )


class LawParams(_Block):
    """Every parameter of the ground station's deployment law, in SI units."""

    coverage: CoverageParams = Field(default_factory=CoverageParams)
    repulsion: RepulsionParams = Field(default_factory=RepulsionParams)
    alignment: AlignmentParams = Field(default_factory=AlignmentParams)
    shill: ShillParams = Field(default_factory=ShillParams)
    braking: BrakingParams = Field(default_factory=BrakingParams)
    stations: StationParams = Field(default_factory=StationParams)
    safety_distance_m: float = Field(
        0.15, ge=0, description="Clearance kept beyond the body radius when planning paths, m."
    )
    relay_distance_m: float = Field(
        5.0, gt=0, description="d_r: base stations in LOS this close are drawn as relay edges, m."
    )
    map_refresh_s: float = Field(1.0, gt=0, description="Period of path-field refresh, s.")


def parse_law(raw: dict, label: str) -> LawParams:
    """Validate a scenario's ``law`` block; errors name the field as ``law.<path>``."""
    try:
        return LawParams.model_validate(raw)
    except ValidationError as exc:
        message = format_validation_error(label, exc).replace("field '", "field 'law.")
        raise ScenarioError(message) from None


@dataclass(frozen=True)
class Mission:
    """What the live ground station knows: no obstacles, only the outline and the parameters."""

    name: str
    area: list[tuple[float, float]]
    start_box: tuple[tuple[float, float], tuple[float, float]]
    grid: Grid
    vehicle: VehicleSpec
    sensor: SensorSpec
    uwb_los_range_m: float
    time_limit_s: float
    law: LawParams


def load_scenario(ref: str | Path) -> tuple[World, Mission]:
    """Load a scenario (bundled name or file): the ground truth and the mission it defines."""
    world = load_world(ref)
    return world, mission_of(world)


def mission_of(world: World) -> Mission:
    spec = world.spec
    return Mission(
        name=spec.name,
        area=list(spec.area),
        start_box=(spec.start_box.min, spec.start_box.max),
        grid=world.grid(),
        vehicle=spec.vehicle,
        sensor=spec.sensor,
        uwb_los_range_m=spec.uwb.los_range_m,
        time_limit_s=spec.time_limit_s,
        law=parse_law(spec.law, world.label),
    )


def parameter_reference() -> str:
    """Markdown table of every scenario-file parameter: path, default and description."""
    import typing

    from pydantic import BaseModel as _Model

    from sim_vehicle.world import ScenarioSpec

    rows: list[tuple[str, str, str]] = []

    def walk(model: type[_Model], prefix: str) -> None:
        for name, info in model.model_fields.items():
            annotation = info.annotation
            path = f"{prefix}{name}"
            if isinstance(annotation, type) and issubclass(annotation, _Model):
                walk(annotation, f"{path}.")
                continue
            if name == "law" and model is ScenarioSpec:
                walk(LawParams, "law.")
                continue
            default = (
                "required"
                if info.is_required()
                else repr(info.get_default(call_default_factory=True))
            )
            rows.append((path, default, (info.description or "").replace("|", r"\|")))
            item = (typing.get_args(annotation) or (None,))[0]
            is_block_list = isinstance(item, type) and issubclass(item, _Model)
            if typing.get_origin(annotation) is list and is_block_list:
                walk(item, f"{path}[].")  # a list of blocks: document the block's fields

    walk(ScenarioSpec, "")
    lines = ["| field | default | meaning (SI units) |", "|---|---|---|"]
    lines += [f"| `{p}` | `{d}` | {m} |" for p, d, m in rows]
    return "\n".join(lines) + "\n"
