"""The fleet file ``gcs run`` reads: which vehicles, where their links are, and how to fly them.

YAML, validated with pydantic; every error names the field (``vehicles.2.url: ...``). The
format is in docs/architecture.md; ``sim_vehicle --write-fleet`` writes one::

    scenario: paper                 # bundled name, or a scenario file (relative to this file)
    vehicles:
      - {url: "udpin:127.0.0.1:14540", sysid: 1, uwb_node: 1, origin: [3.2, 60.1]}
    uwb: {url: "socket://127.0.0.1:7000", protocol: nlink}  # + station_silent_s: 5
    # optional
    signing: {key_file: fleet.key}  # 32 raw bytes or 64 hex characters, relative to this file
    setpoint_rate_hz: 10            # the law's tick and the fleet-wide setpoint rate
    takeoff_altitude_m: 1.5         # default: the scenario's
    timeouts: {connect_s: 30, heartbeat_lost_s: 3}
    log_dir: runs                   # where timestamped run directories go
    speedup: 1                      # simulated vehicles only: their clock runs K× wall time

Times in ``timeouts`` (except ``connect_s``, which waits for processes and links) count the
vehicles' clock: with ``speedup`` K the ground station waits 1/K of them in wall time, runs
the law K times as often and sends heartbeats and setpoints K times as fast, so a simulated
fleet sees the same protocol timing as a real one at speed-up 1.
"""

from __future__ import annotations

import math
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from uwb_driver import protocol_names
from vehicle_bridge import LinkUrlError, parse_url


class FleetFileError(ValueError):
    """A fleet file that cannot be used; the message names the file and every bad field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(value: float, what: str) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {value}")
    return value


class VehicleEntry(_Strict):
    """One vehicle: its link, MAVLink system id, UWB node id and local-frame origin."""

    url: str = Field(description="MAVLink connection URL (pymavlink syntax), e.g. udpin:HOST:PORT")
    sysid: int = Field(ge=1, le=254, description="MAVLink system id (255 is the GCS)")
    uwb_node: int = Field(ge=0, le=255, description="UWB node id of the vehicle's module")
    origin: tuple[float, float] = Field(
        description="Scenario-frame (x east, y north) m of the vehicle's local NED origin"
    )

    @field_validator("url")
    @classmethod
    def _url(cls, url: str) -> str:
        try:
            parse_url(url)
        except LinkUrlError as exc:
            raise ValueError(exc.problem) from None
        return url

    @field_validator("origin")
    @classmethod
    def _origin(cls, origin: tuple[float, float]) -> tuple[float, float]:
        return (_finite(origin[0], "origin x"), _finite(origin[1], "origin y"))


class UwbEntry(_Strict):
    """The UWB console (or module) the positioning service reads."""

    url: str = Field(description="Serial device, pty path or socket://HOST:PORT")
    protocol: str = Field(description="uwb_driver protocol name: nlink or dwm1001")
    baudrate: int | None = Field(None, gt=0, description="Default: the protocol's")
    tag_height_m: float = Field(1.2, ge=0, description="Tag above the floor (shoulder), m")
    anchor_height_m: float = Field(0.1, ge=0, description="Module of a landed UAV, m")
    range_sigma_m: float = Field(0.1, gt=0, description="LOS range σ for tracking, m")
    station_silent_s: float = Field(
        5.0,
        gt=0,
        le=600,
        description="A base station whose module sends nothing this long while the others "
        "report is retired and the cover repaired, s (vehicle time)",
    )

    @field_validator("protocol")
    @classmethod
    def _protocol(cls, name: str) -> str:
        known = protocol_names()
        if name not in known:
            raise ValueError(f"unknown protocol {name!r} (known: {', '.join(sorted(known))})")
        return name

    @field_validator("url")
    @classmethod
    def _url(cls, url: str) -> str:
        if not url.strip():
            raise ValueError("empty URL")
        if url.startswith("socket://"):
            host, _, port = url[len("socket://") :].partition("?")[0].rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError("expected socket://HOST:PORT with a port in 1..65535")
        return url


class SigningEntry(_Strict):
    key_file: Path = Field(description="MAVLink 2 signing key: 32 raw bytes or 64 hex chars")


class EkfOrigin(_Strict):
    """Geodetic origin for GPS-less ArduPilot EKFs (SET_GPS_GLOBAL_ORIGIN before arming)."""

    latitude_deg: float = Field(ge=-90, le=90)
    longitude_deg: float = Field(ge=-180, le=180)
    altitude_m: float


class Timeouts(_Strict):
    """Bounded waits, s. All but connect_s count the vehicles' clock (see module docstring)."""

    connect_s: float = Field(30.0, gt=0, description="Wait for every vehicle's heartbeat")
    heartbeat_lost_s: float = Field(3.0, gt=0, description="Silence that marks a vehicle lost")
    preflight_s: float = Field(
        120.0, gt=0, description="Wait for the preflight checks (SITL's EKF takes ~40 s)"
    )
    launch_s: float = Field(60.0, gt=0, description="Arm, take off and hand over control")
    landing_s: float = Field(40.0, gt=0, description="NAV_LAND to confirmed disarmed")
    shutdown_s: float = Field(40.0, gt=0, description="Land everything on exit")
    setpoint_stale_s: float | None = Field(
        None,
        gt=0,
        description="Hover if the law has not answered for this long (default 2.5 setpoint "
        "periods): the braking curve assumes a fresh command every tick",
    )


class FleetFile(_Strict):
    """A whole fleet file."""

    scenario: str = Field(description="Bundled scenario name or a scenario file path")
    vehicles: list[VehicleEntry] = Field(min_length=1)
    uwb: UwbEntry | None = Field(
        None, description="The UWB console; without it the fleet deploys, positioning is off"
    )
    signing: SigningEntry | None = None
    setpoint_rate_hz: float = Field(10.0, ge=4.0, le=50.0, description="Law and setpoint rate")
    takeoff_altitude_m: float | None = Field(None, gt=0, description="Default: the scenario's")
    timeouts: Timeouts = Field(default_factory=Timeouts)
    log_dir: Path = Field(Path("runs"), description="Parent of the timestamped run directories")
    speedup: float = Field(1.0, gt=0, le=100, description="Simulated vehicles' clock rate")
    launch_stagger_s: float = Field(
        0.2, ge=0, description="Delay between successive launches (bounded by max_stagger_s)"
    )
    max_stagger_s: float = Field(5.0, ge=0, description="Longest launch stagger in all, s")
    min_battery_percent: float = Field(30.0, ge=0, le=100, description="Preflight: if reported")
    station_min_battery_percent: float = Field(
        15.0,
        ge=0,
        le=100,
        description="A base station reporting this much charge or less is retired and "
        "replaced while it still works, % (PX4's BAT_LOW_THR default)",
    )
    response_lag_s: float = Field(
        0.0,
        ge=0,
        le=5,
        description="How late vehicles follow velocity setpoints until measured in flight, s "
        "(the safety filter holds commands that much longer; gcs sitl: PX4 1.0, ArduPilot 0.5)",
    )
    ekf_origin: EkfOrigin | None = None
    uwb_aiding: bool = Field(
        False,
        description="The vehicles' own navigation drifts (optical flow, VIO): the GCS fuses "
        "each one's odometry with its UWB ranges (gcs/aiding.py, docs/navigation.md)",
    )

    @model_validator(mode="after")
    def _unique(self) -> FleetFile:
        for key in ("sysid", "uwb_node"):
            seen: dict[int, int] = {}
            for k, vehicle in enumerate(self.vehicles):
                value = getattr(vehicle, key)
                if value in seen:
                    raise ValueError(
                        f"vehicles.{k}.{key} {value} repeats vehicles.{seen[value]}.{key}"
                    )
                seen[value] = k
        return self

    @property
    def setpoint_stale_s(self) -> float:
        """After this long without a law answer the vehicles hover, s (vehicle time)."""
        return self.timeouts.setpoint_stale_s or 2.5 / self.setpoint_rate_hz

    @model_validator(mode="after")
    def _stale_after_a_missed_tick(self) -> FleetFile:
        least = 2.0 / self.setpoint_rate_hz
        if self.timeouts.setpoint_stale_s is not None and self.timeouts.setpoint_stale_s < least:
            raise ValueError(
                f"timeouts.setpoint_stale_s {self.timeouts.setpoint_stale_s} s is shorter than "
                f"two setpoint periods ({least:.3g} s at {self.setpoint_rate_hz:g} Hz): "
                "vehicles would hover on every late tick"
            )
        return self


def format_errors(label: str, exc: ValidationError) -> str:
    """One line per problem, each naming the dotted field path."""
    lines = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"{label}: field '{where}': {msg}" if where else f"{label}: {msg}")
    return "\n".join(lines)


def load_fleet(path: str | Path) -> FleetFile:
    """Read and validate a fleet file; relative paths in it are taken from its directory."""
    path = Path(path)
    label = str(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise FleetFileError(f"{label}: cannot read fleet file: {exc.strerror or exc}") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise FleetFileError(f"{label}: not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise FleetFileError(f"{label}: expected a mapping at the top level, got {type(raw)}")
    try:
        fleet = FleetFile.model_validate(raw)
    except ValidationError as exc:
        raise FleetFileError(format_errors(label, exc)) from None
    base = path.resolve().parent
    updates: dict[str, object] = {"log_dir": base / fleet.log_dir}
    scenario = Path(fleet.scenario)
    if (base / scenario).is_file():
        updates["scenario"] = str((base / scenario).resolve())
    if fleet.signing is not None:
        updates["signing"] = SigningEntry(key_file=base / fleet.signing.key_file)
    return fleet.model_copy(update=updates)
