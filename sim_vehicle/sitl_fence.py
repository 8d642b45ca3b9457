"""ArduPilot SITL's own proximity sensor on the scenario's floor: the floor as a polygon fence.

ArduPilot SITL simulates a proximity sensor (PRX1_TYPE = 10, ``AP_Proximity_SITL``) that
reads the polygon fence: in each of its 8 body-frame sectors of 45° it reports the distance
to the fence (ArduPilot then sends DISTANCE_SENSOR per sector). This module uploads the
scenario as that fence over the MAVLink mission protocol and switches the sensor on:

1. MISSION_COUNT (mission_type MAV_MISSION_TYPE_FENCE), then one MISSION_ITEM_INT for each
   MISSION_REQUEST_INT / MISSION_REQUEST: the floor outline as an inclusion polygon
   (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 5001), each obstacle as an exclusion polygon
   (MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, 5002); ``param1`` = the polygon's vertex
   count, ``x``/``y`` = latitude/longitude in degE7 (:func:`sim_vehicle.fleet.geodetic`, the
   mapping ``gcs sitl`` places the homes with), frame MAV_FRAME_GLOBAL; until MISSION_ACK.
2. PARAM_SET PRX1_TYPE = 10, until PARAM_VALUE echoes it. FENCE_ENABLE is left alone: the
   proximity sensor reads the stored fence whether or not the fence is enforced, and an
   enforced fence would add breach failsafes the deployment does not want.
3. MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (proximity backends are created at boot only), then
   PARAM_REQUEST_READ PRX1_TYPE until the rebooted autopilot answers 10. SITL keeps its
   parameters and fence over a reboot (it drops ``-w`` when it re-executes itself).

Limits (from ``AP_Proximity_SITL::get_distance_to_fence`` and a real capture): the sensor finds
the fence along each ray by bisection between 0 and 200 m, testing whether the midpoint is
breached, so it finds *a* boundary crossing, not the nearest one: it steps over exclusion
polygons narrower than the bisection's step at their range (the ``small`` scenario's 1.5 m
pillar is usually missed) and reports the outline behind them. Its 8 sectors of 45° are
coarse next to the 72 × 5° companion lidar of :mod:`sim_vehicle.companion_lidar`. The fence loads
only once the EKF has an origin.

:class:`FenceUpload` is sans-IO (messages and wall time in, frames out) for one vehicle;
:func:`upload_fleet_fences` is the asyncio edge for a fleet (``python -m sim_vehicle.companion
--fleet F --upload-fence``), speaking as the companion component on the companion links.
"""

from __future__ import annotations

import asyncio
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

from sim_vehicle.fleet import geodetic
from sim_vehicle.links import Faults, Link, make_link
from sim_vehicle.protocol import Encoder, mavlink
from sim_vehicle.urls import LinkUrl
from sim_vehicle.world import World

M = mavlink
FENCE = M.MAV_MISSION_TYPE_FENCE
PRX_TYPE_SITL = 10
RETRY_S = 1.0  # wall s without an answer before the last request is sent again
REBOOT_SETTLE_S = 2.0  # wall s after the reboot ACK before asking whether it is back
KNOCK_S = 1.0  # wall s between knocks on a waiting SITL's ground-station port


@dataclass(frozen=True)
class FenceVertex:
    """One MISSION_ITEM_INT of the fence: a polygon vertex."""

    command: int  # MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION or _EXCLUSION
    vertex_count: int  # param1: vertices of the polygon this one belongs to
    lat_e7: int
    lon_e7: int


def fence_vertices(world: World) -> list[FenceVertex]:
    """The floor outline (inclusion) then every obstacle (exclusion), vertex by vertex."""
    polygons = [(M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, world.area)]
    polygons += [(M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, ob) for ob in world.obstacles]
    out = []
    for command, poly in polygons:
        ring = list(poly.exterior.coords)[:-1]  # shapely closes the ring; the fence does not
        if len(ring) > 255:
            raise ValueError(f"a fence polygon holds at most 255 vertices, got {len(ring)}")
        lat, lon = geodetic(ring)
        for la, lo in zip(lat.tolist(), lon.tolist(), strict=True):
            out.append(FenceVertex(command, len(ring), round(la * 1e7), round(lo * 1e7)))
    return out


class Stage(enum.Enum):
    WAIT_HEARTBEAT = "waiting for the autopilot's heartbeat"
    UPLOAD = "uploading the fence"
    SET_PARAM = "setting PRX1_TYPE"
    REBOOT = "rebooting"
    WAIT_BACK = "waiting for the autopilot to come back"
    DONE = "done"
    FAILED = "failed"


class FenceUpload:
    """Upload the fence, set PRX1_TYPE = 10 and reboot one autopilot (sans-IO).

    Feed the autopilot's messages to :meth:`receive`; call :meth:`poll` with the wall time and
    send what it returns. :attr:`stage` ends in DONE or FAILED (:attr:`error` says why).
    """

    def __init__(
        self,
        sysid: int,
        vertices: Sequence[FenceVertex],
        encoder: Encoder,
        *,
        reboot: bool = True,
        param: str = "PRX1_TYPE",
        value: float = PRX_TYPE_SITL,
    ) -> None:
        self.sysid = sysid
        self.vertices = list(vertices)
        self.encoder = encoder
        self.reboot = reboot
        self.param = param
        self.value = float(value)
        self.stage = Stage.WAIT_HEARTBEAT
        self.error: str | None = None
        self.items_sent = 0
        self._out: list[bytes] = []
        self._last_sent = -math.inf  # wall time of the last request
        self._requested = False  # an item was asked for since MISSION_COUNT
        self.reboot_acked_at = math.inf  # wall time of the reboot's ACK
        self._now = 0.0

    @property
    def finished(self) -> bool:
        return self.stage in (Stage.DONE, Stage.FAILED)

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        self._out.append(self.encoder.pack(msg))
        self._last_sent = self._now

    def _fail(self, why: str) -> None:
        self.stage = Stage.FAILED
        self.error = why

    # ----- incoming ---------------------------------------------------------------------------
    def receive(self, msg: mavlink.MAVLink_message, now: float) -> None:
        """One message from the link (anything not from this autopilot, or not for this
        component, is ignored)."""
        self._now = now
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != 1:
            return
        target = getattr(msg, "target_component", 0)
        if target not in (0, self.encoder.mav.srcComponent):
            return
        mtype = msg.get_type()
        if mtype == "HEARTBEAT" and self.stage is Stage.WAIT_HEARTBEAT:
            self.stage = Stage.UPLOAD
            self._send_count()
        elif mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self.stage is Stage.UPLOAD:
            if msg.mission_type == FENCE and 0 <= msg.seq < len(self.vertices):
                self._requested = True
                self._send_item(msg.seq)
        elif mtype == "MISSION_ACK" and self.stage is Stage.UPLOAD and msg.mission_type == FENCE:
            if msg.type == M.MAV_MISSION_ACCEPTED:
                self.stage = Stage.SET_PARAM
                self._send_param_set()
            else:
                name = M.enums["MAV_MISSION_RESULT"].get(msg.type)
                self._fail(f"fence upload refused: {name.name if name else msg.type}")
        elif mtype == "PARAM_VALUE" and self._is_param(msg):
            if self.stage is Stage.SET_PARAM:
                if msg.param_value != self.value:
                    self._fail(f"{self.param} stayed {msg.param_value:g} (set {self.value:g})")
                elif self.reboot:
                    self.stage = Stage.REBOOT
                    self._send_reboot()
                else:
                    self.stage = Stage.DONE
            elif self.stage is Stage.WAIT_BACK and msg.param_value == self.value:
                self.stage = Stage.DONE
        elif (
            mtype == "COMMAND_ACK"
            and self.stage is Stage.REBOOT
            and msg.command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        ):
            if msg.result == M.MAV_RESULT_ACCEPTED:
                self.stage = Stage.WAIT_BACK
                self.reboot_acked_at = now
            else:
                self._fail(f"reboot refused (MAV_RESULT {msg.result})")

    def _is_param(self, msg: mavlink.MAVLink_message) -> bool:
        pid = msg.param_id
        if isinstance(pid, bytes):
            pid = pid.decode("ascii", "replace")
        return pid.rstrip("\0") == self.param

    # ----- outgoing ---------------------------------------------------------------------------
    def _send_count(self) -> None:
        self._requested = False
        self._send(M.MAVLink_mission_count_message(self.sysid, 1, len(self.vertices), FENCE))

    def _send_item(self, seq: int) -> None:
        v = self.vertices[seq]
        self.items_sent += 1
        self._send(
            M.MAVLink_mission_item_int_message(
                self.sysid, 1, seq, M.MAV_FRAME_GLOBAL, v.command, 0, 1,
                float(v.vertex_count), 0.0, 0.0, 0.0, v.lat_e7, v.lon_e7, 0.0, FENCE,
            )
        )  # fmt: skip

    def _send_param_set(self) -> None:
        self._send(
            M.MAVLink_param_set_message(
                self.sysid, 1, self.param.encode(), self.value, M.MAV_PARAM_TYPE_INT8
            )
        )

    def _send_reboot(self) -> None:
        self._send(
            M.MAVLink_command_long_message(
                self.sysid, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0
            )
        )

    def poll(self, now: float) -> list[bytes]:
        """Frames to send now: the first request of a stage, or the last one again after
        RETRY_S without an answer (the autopilot re-requests items itself)."""
        self._now = now
        if now - self._last_sent >= RETRY_S:
            if self.stage is Stage.UPLOAD and not self._requested:
                self._send_count()
            elif self.stage is Stage.SET_PARAM:
                self._send_param_set()
            elif self.stage is Stage.REBOOT:
                self._send_reboot()
            elif self.stage is Stage.WAIT_BACK and now - self.reboot_acked_at >= REBOOT_SETTLE_S:
                self._send(
                    M.MAVLink_param_request_read_message(self.sysid, 1, self.param.encode(), -1)
                )
        out, self._out = self._out, []
        return out


async def _knock(url: LinkUrl) -> None:
    """Connect to ``url`` and hang up at once (nothing is sent)."""
    try:
        _, writer = await asyncio.wait_for(asyncio.open_connection(url.host, url.port), 1.0)
    except (OSError, TimeoutError):
        return
    writer.close()


async def upload_fleet_fences(
    world: World,
    sysids: Sequence[int],
    urls: Sequence[LinkUrl],
    *,
    compid: int = M.MAV_COMP_ID_OBSTACLE_AVOIDANCE,
    key: bytes | None = None,
    reboot: bool = True,
    timeout_s: float = 60.0,
    knock: Sequence[LinkUrl | None] | None = None,
) -> int:
    """Upload the fence to every vehicle at once, over its companion URL; exit status 0 when
    every one finished, 1 otherwise (each vehicle's outcome is printed).

    ``knock[i]``, when given, is vehicle i's ground-station TCP port (SITL's SERIAL0). SITL
    blocks at boot until a client connects there, twice (when the port opens and when the
    serial manager opens it again), and serves nothing meanwhile; so while waiting for the
    autopilot's first heartbeat, and for it to come back after the reboot, this connects
    there and hangs up every KNOCK_S, as ``gcs sitl`` does once at start. A ground station
    connected all along makes the knocks unnecessary (they wait in the port's backlog).
    """
    vertices = fence_vertices(world)
    uploads = {
        sysid: FenceUpload(sysid, vertices, Encoder(sysid, compid, key, link_id=k), reboot=reboot)
        for k, sysid in enumerate(sysids)
    }
    loop = asyncio.get_running_loop()
    links: dict[LinkUrl, Link] = {}
    link_of: dict[int, Link] = {}

    def on_message(link: Link, msgs: list[mavlink.MAVLink_message]) -> None:
        now = loop.time()
        for msg in msgs:
            up = uploads.get(msg.get_srcSystem())
            if up is not None and not up.finished:
                up.receive(msg, now)

    for sysid, url in zip(sysids, urls, strict=True):
        if url not in links:
            links[url] = make_link(url, Faults(), None)
            links[url].on_message = on_message
        link_of[sysid] = links[url]
    knock_of = dict(zip(sysids, knock or [None] * len(sysids), strict=True))
    knocked: dict[int, float] = {}
    knocks: set[asyncio.Task[None]] = set()
    deadline = loop.time() + timeout_s
    try:
        for link in links.values():
            await link.open()
        while loop.time() < deadline and not all(u.finished for u in uploads.values()):
            now = loop.time()
            for sysid, up in uploads.items():
                if up.finished:
                    continue
                for frame in up.poll(now):
                    link_of[sysid].send(frame)
                door = knock_of[sysid]
                waiting = up.stage is Stage.WAIT_HEARTBEAT or (
                    up.stage is Stage.WAIT_BACK and now - up.reboot_acked_at >= REBOOT_SETTLE_S
                )
                if door is not None and waiting and now - knocked.get(sysid, -math.inf) >= KNOCK_S:
                    knocked[sysid] = now
                    task = loop.create_task(_knock(door))
                    knocks.add(task)
                    task.add_done_callback(knocks.discard)
            for link in links.values():
                link.flush()
            await asyncio.sleep(0.05)
    finally:
        for link in links.values():
            await link.close()
    status = 0
    for sysid, up in uploads.items():
        if up.stage is Stage.DONE:
            print(
                f"fence: system {sysid}: {len(vertices)} fence vertices, "
                f"{up.param}={up.value:g}{', rebooted' if reboot else ''}",
                flush=True,
            )
        else:
            status = 1
            why = up.error or f"timed out after {timeout_s:g} s {up.stage.value}"
            print(f"fence: system {sysid}: {why}", flush=True)
    return status
