"""A companion simulator for vehicles simulated elsewhere: ArduPilot SITL and PX4 SITL (SIH).

Real SITL simulates the airframe but not the floor: it has no walls to see and no UWB radio.
This program attaches to each vehicle's companion port, follows the position and attitude the
vehicle reports, and supplies what the floor would give it:

* **a 2-D lidar**: OBSTACLE_DISTANCE from a companion component of the vehicle's own system
  (``--compid``, default 196 = MAV_COMP_ID_OBSTACLE_AVOIDANCE; 158 = MAV_COMP_ID_PERIPHERAL
  is the other usual choice), ray cast against the scenario's true obstacles at the vehicle's
  true position, at the scenario's ``sensor.rate_hz``. The autopilot routes it to the ground
  station (ArduPilot forwards a broadcast message to every channel it has heard a system on:
  the ground station must have sent something, e.g. its heartbeat, on SERIAL0 first).
* **the UWB console**: a simulated LinkTrack console (:class:`~sim_vehicle.uwb_console.
  ConsoleEngine`, NLink frames on ``--uwb tcp:PORT`` or ``pty``) with every vehicle's node
  (id = system id) at its true position, an anchor once it rests on the floor disarmed, and
  the scenario's tags walking their paths, as ``sim_vehicle --uwb`` serves for its own
  vehicles.

Truth. ArduPilot SITL sends SIMSTATE (the simulator's own attitude and latitude/longitude in
degE7, not the EKF's estimate); the companion asks for it, GLOBAL_POSITION_INT and ATTITUDE
with SET_MESSAGE_INTERVAL on the companion link (SITL sends only heartbeats on a TCP port
until asked) and uses SIMSTATE whenever it is fresh, else GLOBAL_POSITION_INT (latitude,
longitude) and ATTITUDE (yaw). Latitude and longitude map to the scenario frame with
:func:`sim_vehicle.fleet.scenario_xy`, the inverse of the mapping ``gcs sitl`` places the homes
with. Height (floor contact, the UWB module's z) is GLOBAL_POSITION_INT ``relative_alt``, the
autopilot's estimate: SIMSTATE holds none. Armed state is the autopilot's HEARTBEAT
(component 1) ``base_mode`` safety-armed bit.

Frame of OBSTACLE_DISTANCE: **MAV_FRAME_BODY_FRD**, sector 0 forward (the vehicle's true yaw
from SIMSTATE), sector k at k·increment clockwise. ArduPilot's ``AP_Proximity_MAV::
handle_obstacle_distance_msg`` (libraries/AP_Proximity/AP_Proximity_MAV.cpp) ignores the
message's ``frame`` field and takes every sector angle as body-relative (``j · increment +
angle_offset``, plus PRX1_YAW_CORR, then the body-to-NED rotation for its obstacle database),
so a north-up scan would be misplaced by the vehicle's heading; the ground station's bridge
(``vehicle_bridge.telemetry.decode_obstacle_distance``) decodes BODY_FRD by adding the
vehicle's reported yaw. Ranges in cm; ``max_distance + 1`` means nothing in range; sectors
past the scenario's ``sensor.sectors`` are UINT16_MAX (unused), as ``sim_vehicle`` fills its own.

Two layers, as the rest of ``sim_vehicle``: :class:`CompanionCore` is sans-IO (messages and a
time in, ``(system id, bytes)`` out; the UWB node provider reads its state), and
:class:`CompanionApp` is the asyncio edge (one :mod:`sim_vehicle.links` link per companion
URL, a ``tcp:`` URL connects and reconnects; the console's TCP endpoint; the fleet file).
Times in the core are the vehicles' simulated seconds: wall seconds × the fleet's ``speedup``.

The alternative for ArduPilot SITL without a companion lidar, SITL's own proximity simulation
reading the polygon fence (PRX1_TYPE = 10), is ``--upload-fence``: :mod:`sim_vehicle.sitl_fence`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sim_vehicle.fleet import obstacle_distance_cm, scenario_xy
from sim_vehicle.links import Faults, Link, make_link
from sim_vehicle.protocol import (
    Encoder,
    FieldLayout,
    SigningKeyError,
    load_signing_key,
    mavlink,
)
from sim_vehicle.urls import LinkUrl, UrlError, expand_template, parse_url
from sim_vehicle.uwb_console import BASE_HEIGHT_M, TAG_HEIGHT_M, ConsoleEngine, NodeState, TagWalk
from sim_vehicle.uwb_console import _endpoint as uwb_endpoint
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import ScenarioError, World, bearing_unit, load_world
from uwb_driver.frame import Role

M = mavlink
DEFAULT_COMPID = M.MAV_COMP_ID_OBSTACLE_AVOIDANCE  # 196
AUTOPILOT_COMPID = 1
ARDUPILOT_COMPANION_TEMPLATE = "tcp:127.0.0.1:{5762+10*i}"  # SITL instance i's SERIAL1
# PX4 SITL instance i's onboard payload link (px4-rc.mavlink: `mavlink start -u 14280+i -r 4000
# -f -m onboard -o 14030+i`): forwarding on, so the companion's broadcasts reach the ground
# station's link (14540+i). Its truth: SIH's display link (`-u 19450+i -m custom -o 19410+i`),
# HIL_STATE_QUATERNION at 25 Hz.
PX4_COMPANION_TEMPLATE = "udpin:127.0.0.1:{14030+i}"
PX4_TRUTH_TEMPLATE = "udpin:127.0.0.1:{19410+i}"
HEARTBEAT_PERIOD_S = 1.0
STREAM_INTERVAL_S = 0.1  # asked of the autopilot for each truth message (10 Hz)
REQUEST_RETRY_S = 2.0  # ask again this long after an unanswered SET_MESSAGE_INTERVAL
MAX_REQUESTS = 5  # unanswered requests for one message before giving up (PX4 has no SIMSTATE)
LINK_ALIVE_S = 3.0  # an autopilot heartbeat younger than this: the link is up
POSITION_FRESH_S = 1.0  # a position older than this is not scanned from
ON_FLOOR_M = 0.3  # relative altitude below which a disarmed vehicle rests on the floor
OBSTACLE_DISTANCE = FieldLayout.of(M.MAVLink_obstacle_distance_message)
TRUTH_MESSAGES = (
    M.MAVLINK_MSG_ID_SIMSTATE,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_ATTITUDE,
)


# ----- sans-IO core ---------------------------------------------------------------------------
@dataclass
class VehicleTrack:
    """What the companion knows of one vehicle; times are the core's (simulated) seconds.

    ``xy`` is in the scenario frame (m, x east, y north), ``yaw`` in rad clockwise from north,
    ``height_m`` above the vehicle's home (GLOBAL_POSITION_INT ``relative_alt``).
    """

    sysid: int
    origin: tuple[float, float]
    xy: tuple[float, float] | None = None
    yaw: float = 0.0
    height_m: float = 0.0
    armed: bool = False
    position_source: str | None = None  # "SIMSTATE", "HIL_STATE_QUATERNION", "GLOBAL_POSITION_INT"
    position_time: float = -math.inf
    truth_time: float = -math.inf  # last SIMSTATE or HIL_STATE_QUATERNION
    heartbeat_time: float = -math.inf
    received: dict[int, float] = field(default_factory=dict)  # msgid -> last time
    requests: dict[int, tuple[float, int]] = field(default_factory=dict)  # msgid -> (t, count)
    next_heartbeat: float = 0.0
    next_scan: float = 0.0
    scans_sent: int = 0
    rx: int = 0

    def link_alive(self, t: float) -> bool:
        return t - self.heartbeat_time < LINK_ALIVE_S

    def position_fresh(self, t: float) -> bool:
        return self.xy is not None and t - self.position_time < POSITION_FRESH_S

    def on_floor(self) -> bool:
        return self.height_m <= ON_FLOOR_M


def quaternion_yaw(q: Sequence[float]) -> float:
    """Yaw (rad, clockwise from north) of a body-to-NED quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class CompanionCore:
    """Companion computers for a fleet of vehicles simulated elsewhere (sans-IO).

    Feed every message from the companion links to :meth:`receive` with the current time;
    call :meth:`poll` often (at least at the lidar rate) and send each ``(sysid, frame)`` it
    returns on that vehicle's link. :meth:`uwb_nodes` is a ``NodeProvider`` for a
    :class:`~sim_vehicle.uwb_console.ConsoleEngine`.
    """

    def __init__(
        self,
        world: World,
        vehicles: Sequence[tuple[int, tuple[float, float]]],
        *,
        compid: int = DEFAULT_COMPID,
        key: bytes | None = None,
        lidar: bool = True,
        lidar_rate_hz: float | None = None,
        stream_interval_s: float = STREAM_INTERVAL_S,
    ) -> None:
        if not 1 <= compid <= 255 or compid == AUTOPILOT_COMPID:
            raise ValueError(
                f"companion component id {compid}: must be 2..255 (1 is the autopilot)"
            )
        self.world = world
        self.sensor = world.spec.sensor
        self.compid = compid
        self.lidar = lidar
        rate = self.sensor.rate_hz if lidar_rate_hz is None else lidar_rate_hz
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"lidar rate {rate}: must be a positive rate in Hz")
        self.scan_period_s = 1.0 / rate
        self.stream_interval_s = stream_interval_s
        self.tracks: dict[int, VehicleTrack] = {}
        self.encoders: dict[int, Encoder] = {}
        for k, (sysid, origin) in enumerate(vehicles):
            if sysid in self.tracks:
                raise ValueError(f"system id {sysid} appears twice in the fleet")
            track = VehicleTrack(int(sysid), (float(origin[0]), float(origin[1])))
            # Spread the vehicles' scans and heartbeats over their periods.
            phase = (k * 0.6180339887) % 1.0
            track.next_scan = phase * self.scan_period_s
            track.next_heartbeat = phase * HEARTBEAT_PERIOD_S
            self.tracks[track.sysid] = track
            self.encoders[track.sysid] = Encoder(track.sysid, compid, key, link_id=k)
        self.tags = {t.node_id: TagWalk(t.path, t.speed_m_s, t.loop) for t in world.spec.tags}
        clash = sorted(set(self.tags) & set(self.tracks))
        if clash:
            raise ValueError(f"scenario tag node ids {clash} clash with vehicle system ids")
        self._fan = np.deg2rad(np.arange(self.sensor.sectors) * self.sensor.increment_deg)

    # ----- incoming ---------------------------------------------------------------------------
    def receive(self, msg: mavlink.MAVLink_message, t: float) -> None:
        """Take one message from a companion link at time ``t`` (s).

        Only the autopilots (component 1) of the fleet's systems are listened to: a link also
        carries what the autopilot forwards from the ground station and other components.
        """
        track = self.tracks.get(msg.get_srcSystem())
        if track is None or msg.get_srcComponent() != AUTOPILOT_COMPID:
            return
        msgid = msg.get_msgId()
        track.rx += 1
        track.received[msgid] = t
        track.requests.pop(msgid, None)
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                track.heartbeat_time = t
                track.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        elif msgid == M.MAVLINK_MSG_ID_SIMSTATE:
            if msg.lat != 0 or msg.lng != 0:
                self._place(track, msg.lat, msg.lng, t, "SIMSTATE")
                track.yaw = float(msg.yaw)
                track.truth_time = t
        elif msgid == M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:  # PX4 SIH's truth
            if msg.lat != 0 or msg.lon != 0:
                self._place(track, msg.lat, msg.lon, t, "HIL_STATE_QUATERNION")
                track.yaw = quaternion_yaw(msg.attitude_quaternion)
                track.truth_time = t
        elif msgid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            track.height_m = msg.relative_alt * 1e-3
            # lat = lon = 0: the autopilot has no position yet (EKF warming up).
            if not self._truth_fresh(track, t) and (msg.lat != 0 or msg.lon != 0):
                self._place(track, msg.lat, msg.lon, t, "GLOBAL_POSITION_INT")
        elif msgid == M.MAVLINK_MSG_ID_ATTITUDE and not self._truth_fresh(track, t):
            track.yaw = float(msg.yaw)

    @staticmethod
    def _truth_fresh(track: VehicleTrack, t: float) -> bool:
        return t - track.truth_time < POSITION_FRESH_S

    @staticmethod
    def _place(track: VehicleTrack, lat_e7: int, lon_e7: int, t: float, source: str) -> None:
        xy = scenario_xy(np.array([lat_e7 * 1e-7]), np.array([lon_e7 * 1e-7]))[0]
        track.xy = (float(xy[0]), float(xy[1]))
        track.position_time = t
        track.position_source = source

    # ----- outgoing ---------------------------------------------------------------------------
    def poll(self, t: float) -> list[tuple[int, bytes]]:
        """Everything due at time ``t`` (s): heartbeats, stream requests, lidar scans."""
        out: list[tuple[int, bytes]] = []
        for track in self.tracks.values():
            encoder = self.encoders[track.sysid]
            if t >= track.next_heartbeat:
                track.next_heartbeat = max(track.next_heartbeat + HEARTBEAT_PERIOD_S, t)
                out.append((track.sysid, encoder.pack(self._heartbeat())))
            if track.link_alive(t):
                out.extend((track.sysid, frame) for frame in self._requests(track, t))
        if self.lidar:
            out.extend(self._scans(t))
        return out

    @staticmethod
    def _heartbeat() -> mavlink.MAVLink_message:
        return M.MAVLink_heartbeat_message(
            M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3
        )

    def _requests(self, track: VehicleTrack, t: float) -> list[bytes]:
        """SET_MESSAGE_INTERVAL for each truth message not arriving (the link just came up,
        or the autopilot rebooted), every REQUEST_RETRY_S, at most MAX_REQUESTS times."""
        frames = []
        for msgid in TRUTH_MESSAGES:
            if t - track.received.get(msgid, -math.inf) < LINK_ALIVE_S:
                continue
            last, count = track.requests.get(msgid, (-math.inf, 0))
            if count >= MAX_REQUESTS or t - last < REQUEST_RETRY_S:
                continue
            track.requests[msgid] = (t, count + 1)
            msg = M.MAVLink_command_long_message(
                track.sysid, AUTOPILOT_COMPID, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                msgid, self.stream_interval_s * 1e6, 0, 0, 0, 0, 0,
            )  # fmt: skip
            frames.append(self.encoders[track.sysid].pack(msg))
        return frames

    def _scans(self, t: float) -> list[tuple[int, bytes]]:
        due = [tr for tr in self.tracks.values() if t >= tr.next_scan and tr.position_fresh(t)]
        for tr in self.tracks.values():
            if t >= tr.next_scan:
                tr.next_scan = max(tr.next_scan + self.scan_period_s, t)
        if not due:
            return []
        ranges = self.scan_body(np.array([tr.xy for tr in due]), np.array([tr.yaw for tr in due]))
        rows = obstacle_distance_cm(ranges, self.sensor).tolist()
        sensor = self.sensor
        inc = sensor.increment_deg
        min_cm, max_cm = round(sensor.min_range_m * 100), round(sensor.max_range_m * 100)
        time_usec = int(t * 1e6)
        out = []
        for tr, row in zip(due, rows, strict=True):
            tr.scans_sent += 1
            frame = self.encoders[tr.sysid].pack_fields(
                OBSTACLE_DISTANCE,
                [
                    time_usec, M.MAV_DISTANCE_SENSOR_LASER, row, round(inc), min_cm, max_cm,
                    float(inc), 0.0, M.MAV_FRAME_BODY_FRD,
                ],
            )  # fmt: skip
            out.append((tr.sysid, frame))
        return out

    def scan_body(self, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Ranges (k, sectors) in m from points ``xy`` (k, 2), body frame: sector j at bearing
        ``yaw + j · increment`` from north (exact rays, as :meth:`World.scan` casts them)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        bearings = np.asarray(yaw, dtype=float).reshape(-1, 1) + self._fan[None, :]
        dist = self.world.raycast(xy, bearing_unit(bearings), self.sensor.max_range_m)
        return np.maximum(dist, self.sensor.min_range_m)

    # ----- the UWB console's nodes ------------------------------------------------------------
    def uwb_nodes(self, t: float) -> dict[int, NodeState]:
        """Every vehicle whose position is known (at its last known position, node id = system
        id; an anchor once disarmed on the floor) and the scenario's tags at time ``t``."""
        states: dict[int, NodeState] = {}
        for sysid, tr in self.tracks.items():
            if tr.xy is None:
                continue
            role = Role.ANCHOR if not tr.armed and tr.on_floor() else Role.NODE
            z = max(tr.height_m, 0.0) + BASE_HEIGHT_M
            states[sysid] = NodeState(role, (tr.xy[0], tr.xy[1], z))
        for nid, walk in self.tags.items():
            states[nid] = NodeState(Role.TAG, (*walk.position(t), TAG_HEIGHT_M))
        return states

    def set_signing_clock(self, unix_time_s: float) -> None:
        """Keep the signatures' timestamps near real time (when signing)."""
        for encoder in self.encoders.values():
            encoder.set_clock(unix_time_s)

    def summary(self) -> list[dict[str, object]]:
        return [
            {
                "sysid": tr.sysid,
                "position": None if tr.xy is None else [round(c, 3) for c in tr.xy],
                "yaw_deg": round(math.degrees(tr.yaw) % 360, 1),
                "height_m": round(tr.height_m, 3),
                "armed": tr.armed,
                "source": tr.position_source,
                "scans_sent": tr.scans_sent,
                "rx": tr.rx,
            }
            for tr in self.tracks.values()
        ]


# ----- the fleet file -------------------------------------------------------------------------
class FleetFileError(ValueError):
    """A fleet file the companion cannot use; the message names the file and field."""


@dataclass
class FleetInput:
    """What the companion reads from a fleet file (``gcs sitl --write-fleet``)."""

    path: Path
    document: dict[str, Any]
    world: World
    vehicles: list[tuple[int, tuple[float, float]]]  # (sysid, origin), in file order
    gcs_urls: list[str | None]  # each vehicle's ``url``: its ground-station port
    speedup: float
    key: bytes | None


def _bundled(name: str) -> bool:
    return (resources.files("sim_vehicle") / "scenarios" / f"{name}.yaml").is_file()


def load_fleet(path: Path) -> FleetInput:
    """Read a fleet file; its scenario (a bundled name or a file relative to the fleet file)
    is loaded, and a relative scenario or key path is made absolute for ``--write-fleet``."""
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise FleetFileError(f"{path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise FleetFileError(f"{path}: not YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise FleetFileError(f"{path}: expected a mapping")
    doc = dict(doc)
    scenario = doc.get("scenario")
    if not isinstance(scenario, str):
        raise FleetFileError(f"{path}: field 'scenario': missing")
    if not _bundled(scenario):
        ref = Path(scenario) if Path(scenario).is_absolute() else path.parent / scenario
        doc["scenario"] = scenario = str(ref.resolve())
    world = load_world(scenario)
    entries = doc.get("vehicles")
    if not isinstance(entries, list) or not entries:
        raise FleetFileError(f"{path}: field 'vehicles': a non-empty list is needed")
    vehicles, gcs_urls = [], []
    for k, v in enumerate(entries):
        try:
            sysid = int(v["sysid"])
            x0, y0 = (float(c) for c in v["origin"])
        except (KeyError, TypeError, ValueError):
            raise FleetFileError(
                f"{path}: field 'vehicles.{k}': needs sysid and origin [x, y]"
            ) from None
        vehicles.append((sysid, (x0, y0)))
        gcs_urls.append(v.get("url"))
    speedup = float(doc.get("speedup", 1.0))
    if not speedup > 0:
        raise FleetFileError(f"{path}: field 'speedup': must be > 0")
    key = None
    signing = doc.get("signing")
    if isinstance(signing, dict) and signing.get("key_file"):
        key_path = Path(signing["key_file"])
        if not key_path.is_absolute():
            key_path = (path.parent / key_path).resolve()
        doc["signing"] = {**signing, "key_file": str(key_path)}
        key = load_signing_key(key_path)
    return FleetInput(path, doc, world, vehicles, gcs_urls, speedup, key)


def default_templates(fleet: FleetInput) -> tuple[str, str | None]:
    """The companion and truth ports of the SITL behind the fleet's ground-station URLs."""
    schemes = {str(url).split(":", 1)[0] for url in fleet.gcs_urls}
    if schemes == {"tcp"}:
        return ARDUPILOT_COMPANION_TEMPLATE, None
    if schemes and all(s.startswith("udp") for s in schemes):
        return PX4_COMPANION_TEMPLATE, PX4_TRUTH_TEMPLATE
    raise ValueError(
        f"cannot tell the companion ports from the fleet's URLs (schemes {sorted(schemes)}): "
        "give --url-template"
    )


def companion_urls(template: str, count: int) -> list[LinkUrl]:
    """Vehicle i's companion URL (i in fleet-file order); several may share one link."""
    return [expand_template(template, i) for i in range(count)]


def write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


# ----- the asyncio edge -----------------------------------------------------------------------
class CompanionApp:
    """The core on links and a clock, the UWB console on its endpoint, the fleet file."""

    def __init__(self, fleet: FleetInput, args: argparse.Namespace) -> None:
        self.fleet = fleet
        self.args = args
        self.core = CompanionCore(
            fleet.world, fleet.vehicles, compid=args.compid, key=fleet.key,
            lidar=not args.no_lidar,
        )  # fmt: skip
        template, truth = default_templates(fleet) if not args.url_template else (None, None)
        template = args.url_template or template
        truth = args.truth_url_template or truth
        self.urls = companion_urls(template, len(fleet.vehicles))
        self.links: dict[LinkUrl, Link] = {}
        self.link_of: dict[int, Link] = {}
        for (sysid, _), url in zip(fleet.vehicles, self.urls, strict=True):
            self.link_of[sysid] = self._link(url)
        # Truth-only links: read, never written to.
        self.truth_urls = companion_urls(truth, len(fleet.vehicles)) if truth else []
        for url in self.truth_urls:
            if url in self.links:
                raise ValueError(f"truth link {url} is also a companion link")
            self._link(url)
        self.engine: ConsoleEngine | None = None
        self.endpoint = None
        if args.uwb:
            world = fleet.world
            model = UwbErrorModel.for_world(world, ideal=getattr(args, "ideal", False) or None)
            self.engine = ConsoleEngine(
                world, self.core.uwb_nodes, model,
                tag_rate_hz=args.uwb_rate, base_rate_hz=args.uwb_base_rate, seed=args.seed,
            )  # fmt: skip
            self.endpoint = uwb_endpoint(args.uwb, None)
        self._t0 = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None

    def now(self) -> float:
        """The vehicles' simulated time (s) since start: wall time × the fleet's speed-up."""
        return (self._loop.time() - self._t0) * self.fleet.speedup

    def _link(self, url: LinkUrl) -> Link:
        if url not in self.links:
            link = make_link(url, Faults(), None)
            link.on_message = self._on_message
            self.links[url] = link
        return self.links[url]

    def _on_message(self, link: Link, msgs: list[mavlink.MAVLink_message]) -> None:
        t = self.now()
        for msg in msgs:
            self.core.receive(msg, t)

    def _send(self, out: list[tuple[int, bytes]]) -> None:
        dirty = set()
        for sysid, frame in out:
            link = self.link_of[sysid]
            link.send(frame)
            dirty.add(link)
        for link in dirty:
            link.flush()

    def fleet_document(self) -> dict[str, object]:
        doc = dict(self.fleet.document)
        if self.endpoint is not None:
            doc["uwb"] = {"url": self.endpoint.url, "protocol": "nlink"}
        return doc

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._loop = loop
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        self._t0 = loop.time()
        args = self.args
        try:
            for link in self.links.values():
                await link.open()
            first, last = self.urls[0], self.urls[-1]
            where = str(first) if first == last else f"{first} .. {last}"
            uwb = f", UWB console at {self.endpoint.url}" if self.endpoint is not None else ""
            print(
                f"companion: {len(self.core.tracks)} vehicle(s) on {where}, component "
                f"{args.compid}, lidar {'off' if args.no_lidar else 'on'}{uwb}",
                flush=True,
            )
            if args.write_fleet:
                text = yaml.safe_dump(
                    self.fleet_document(), sort_keys=False, default_flow_style=None
                )
                write_atomically(args.write_fleet, text)
                print(f"companion: fleet file written to {args.write_fleet}", flush=True)
            await self._loop_until(stop)
        finally:
            for link in self.links.values():
                await link.close()
            if self.endpoint is not None:
                self.endpoint.close()
        rows = self.core.summary()
        for row in rows:
            print(f"companion: {row}", flush=True)
        if args.stats_json:
            report = {"vehicles": rows, "uwb_bytes_dropped": getattr(self.endpoint, "dropped", 0)}
            write_atomically(args.stats_json, json.dumps(report, indent=2))
        return 0

    async def _loop_until(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        periods = [self.core.scan_period_s, HEARTBEAT_PERIOD_S]
        if self.engine is not None:
            periods.append(self.engine.tick_s)
        tick = min(min(periods) / self.fleet.speedup, 0.05)  # wall s
        end = math.inf if self.args.duration is None else loop.time() + self.args.duration
        last_clock = -math.inf
        while not stop.is_set() and loop.time() < end:
            if self.fleet.key is not None and loop.time() - last_clock >= 1.0:
                self.core.set_signing_clock(time.time())  # pymavlink only increments it
                last_clock = loop.time()
            t = self.now()
            self._send(self.core.poll(t))
            if self.engine is not None:
                data = self.engine.step(t)
                if data:
                    self.endpoint.write(data)
            await asyncio.sleep(tick)


def _tcp_server(url: str | None) -> LinkUrl | None:
    """The TCP server a fleet-file URL connects to (SITL's SERIAL0), else None."""
    try:
        parsed = parse_url(url) if url else None
    except UrlError:
        return None
    return parsed if parsed is not None and parsed.scheme == "tcp" else None


# ----- command line ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_vehicle.companion",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--fleet", type=Path, required=True, help="fleet file (gcs sitl --write-fleet)")
    p.add_argument(
        "--url-template",
        help="companion link of vehicle i (fleet-file order); default from the fleet's ground "
        f"station URLs: tcp (ArduPilot SITL) {ARDUPILOT_COMPANION_TEMPLATE} (SERIAL1), udp "
        f"(PX4 SITL) {PX4_COMPANION_TEMPLATE} (the onboard payload link)",
    )
    p.add_argument(
        "--truth-url-template",
        help="a link of vehicle i that only carries the simulator's truth; default for PX4 "
        f"SITL {PX4_TRUTH_TEMPLATE} (SIH's HIL_STATE_QUATERNION), none for ArduPilot (its "
        "SIMSTATE comes on the companion link)",
    )
    p.add_argument(
        "--compid", type=int, default=DEFAULT_COMPID, help="companion component id (default 196)"
    )
    p.add_argument("--uwb", metavar="pty|tcp:PORT", help="serve the simulated UWB console here")
    p.add_argument("--uwb-rate", type=float, default=20.0, help="tag report rate, Hz (default 20)")
    p.add_argument(
        "--uwb-base-rate", type=float, default=5.0, help="vehicle node report rate, Hz (default 5)"
    )
    p.add_argument(
        "--ideal",
        action="store_true",
        help="ideal UWB model (the paper's premise: concrete everywhere, the NLOS hint always "
        "right, no LOS bias); default: the scenario's uwb.ideal (docs/error_model.md)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the UWB range errors")
    p.add_argument("--no-lidar", action="store_true", help="send no OBSTACLE_DISTANCE")
    p.add_argument(
        "--write-fleet", type=Path, help="write the fleet file plus its uwb entry here, atomically"
    )
    p.add_argument("--duration", type=float, help="stop after this many wall seconds")
    p.add_argument("--stats-json", type=Path, help="write what was tracked and sent, as JSON")
    fence = p.add_argument_group("ArduPilot SITL's own proximity simulation instead")
    fence.add_argument(
        "--upload-fence",
        action="store_true",
        help="upload the floor outline and obstacles as the polygon fence, set PRX1_TYPE=10, "
        "reboot each autopilot, and exit (sim_vehicle.sitl_fence)",
    )
    fence.add_argument(
        "--no-reboot", action="store_true", help="with --upload-fence: do not reboot"
    )
    fence.add_argument(
        "--timeout", type=float, default=60.0, help="with --upload-fence: wall s per vehicle"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        fleet = load_fleet(args.fleet)
        if args.upload_fence:
            from sim_vehicle.sitl_fence import upload_fleet_fences

            template = args.url_template or ARDUPILOT_COMPANION_TEMPLATE  # the fence: ArduPilot
            urls = companion_urls(template, len(fleet.vehicles))
            knock = [_tcp_server(u) for u in fleet.gcs_urls]
            return asyncio.run(
                upload_fleet_fences(
                    fleet.world, [s for s, _ in fleet.vehicles], urls, compid=args.compid,
                    key=fleet.key, reboot=not args.no_reboot, timeout_s=args.timeout,
                    knock=knock,
                )
            )  # fmt: skip
        app = CompanionApp(fleet, args)
    # OSError: e.g. the UWB console's TCP port is taken
    except (FleetFileError, ScenarioError, UrlError, SigningKeyError, ValueError, OSError) as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(app.run())
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
