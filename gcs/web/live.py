"""What the live page shows during ``gcs run``, read from the supervisor (never changed).

Like :class:`gcs.live.LiveView`, :class:`LiveSource` only reads: the slots (state, position,
heading, heartbeat age, link quality), the engine's last answer (phases, stations, cover) and
belief snapshots (``gcs.layers``), the network solve's station positions and covariances
(``gcs.network_service``), the tag estimates, and ``events.jsonl`` from the run directory,
tailed from where it last stopped.
"""

from __future__ import annotations

import base64
import json
import math
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import layers
from ..hazard import hazard_outline

if TYPE_CHECKING:
    from ..mission import Supervisor

EVENTS_KEPT = 300  # the newest events a client that fell behind can still be sent
TAG_LOST_S = 3.0  # wall s without an estimate: the tag is shown as lost


def _r(value: float | None, digits: int = 2) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)


def event_row(seq: int, record: dict[str, Any]) -> dict[str, Any]:
    """An events.jsonl record, as the page lists it: time, source, kind, sysid, the rest."""
    skip = {"time", "t", "source", "event", "sysid"}
    detail = {k: v for k, v in record.items() if k not in skip}
    text = json.dumps(detail, separators=(",", ":"), default=str)
    return {
        "seq": seq,
        "t": record.get("t"),
        "source": record.get("source"),
        "event": record.get("event"),
        "sysid": record.get("sysid"),
        "detail": text[:200],
    }


def static_info(mission: Any, sysids: list[int], mode: str) -> dict[str, Any]:
    grid = mission.grid
    return {
        "mode": mode,
        "name": mission.name,
        "area": [[float(x), float(y)] for x, y in mission.area],
        "grid": {
            "origin": [float(grid.origin[0]), float(grid.origin[1])],
            "resolution": float(grid.resolution),
            "shape": [int(grid.shape[0]), int(grid.shape[1])],
        },
        "relay_m": float(mission.law.relay_distance_m),
        "code_names": layers.CODE_NAMES,
        "sysids": sysids,
    }


def hazard_doc(polygon: Any, t: float) -> dict[str, Any]:
    """A declared hazard as the page draws it: its outline (m) and declaration time (engine s)."""
    return {"t": _r(t, 3), "polygon": [[_r(x, 3), _r(y, 3)] for x, y in polygon]}


def encode_codes(codes: Any) -> str:
    return base64.b64encode(codes.astype("uint8").tobytes()).decode()


class EventTail:
    """The newest lines of a growing events.jsonl, read on from where the last call stopped."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.seq = 0
        self.rows: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)

    def poll(self) -> None:
        try:
            with self.path.open("rb") as fh:
                fh.seek(self.offset)
                data = fh.read()
        except OSError:
            return
        end = data.rfind(b"\n") + 1  # a line being written waits for the next poll
        self.offset += end
        for line in data[:end].splitlines():
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                self.seq += 1
                self.rows.append(event_row(self.seq, record))

    def since(self, seq: int) -> list[dict[str, Any]]:
        """The rows after ``seq`` (the newest EVENTS_KEPT at most)."""
        if not self.rows or self.rows[-1]["seq"] <= seq:
            return []
        return [r for r in self.rows if r["seq"] > seq]


class LiveSource:
    def __init__(self, supervisor: Supervisor) -> None:
        self.sup = supervisor
        self.events = EventTail(supervisor.run_dir.path / "events.jsonl")
        self.tag_seen: dict[int, tuple[float, float]] = {}  # tag → (estimate time, wall)
        self._hazards: list[dict[str, Any]] = []  # built once per declaration

    def static(self) -> dict[str, Any]:
        return static_info(self.sup.mission, [s.sysid for s in self.sup.slots], "live")

    def map_version(self) -> int:
        return len(self.sup.beliefs)

    def events_since(self, seq: int) -> list[dict[str, Any]]:
        return self.events.since(seq)

    def map_frame(self) -> dict[str, Any] | None:
        if not self.sup.beliefs:
            return None
        snap = self.sup.beliefs[-1]
        uavs = self.sup.uavs
        return {
            "t": _r(snap.t),
            "cover": _r(snap.cover, 4),
            "shape": list(snap.codes.shape),
            "codes": encode_codes(snap.codes),
            "sites": [
                {
                    "x": x,
                    "y": y,
                    "status": status,
                    "sysid": uavs[uav].sysid if uav is not None and uav < len(uavs) else None,
                }
                for x, y, status, uav in snap.sites
            ],
        }

    def frame(self) -> dict[str, Any]:
        sup = self.sup
        out = sup.output
        now = time.monotonic()
        self.events.poll()
        vehicles = []
        for slot in sup.slots:
            v = slot.vehicle
            tel = v.telemetry if v is not None else None
            phase = None
            if out is not None and slot.uav is not None:
                phase = out.phase[slot.uav].value
            yaw = tel.attitude[2] if tel is not None and tel.attitude is not None else None
            x, y, z = (float(c) for c in slot.position)
            hb = None
            if tel is not None and tel.last_heartbeat is not None:
                hb = now - tel.last_heartbeat
            vehicles.append(
                {
                    "sysid": slot.sysid,
                    "state": slot.state.value,
                    "phase": phase,
                    "mode": tel.mode if tel is not None else None,
                    "x": _r(x),
                    "y": _r(y),
                    "z": _r(z),
                    "heading": _r(yaw, 3),  # rad clockwise from north
                    "hb": _r(hb, 1),
                    "link": _r(tel.link_quality.quality, 3) if tel is not None else None,
                    "loss": tel.link_quality.total_lost if tel is not None else None,
                }
            )
        stations = []
        if out is not None:
            stations = [self._station(sup.uavs[uav], p) for uav, p in out.stations]
        tags = []
        for tag, e in sorted(sup.positioning.estimates.items()):
            seen = self.tag_seen.get(tag)
            if seen is None or seen[0] != e.time_s:
                seen = self.tag_seen[tag] = (e.time_s, now)
            tags.append(self._tag(e, now - seen[1]))
        for tag in sorted(set(self.tag_seen) - set(sup.positioning.estimates)):
            tags.append({"tag": tag, "state": "lost", "age": _r(now - self.tag_seen[tag][1], 1)})
        late = 1.0 - sup.slots_on_time / sup.slots_scheduled if sup.slots_scheduled else 0.0
        return {
            "t": _r(sup._engine_time()) if sup.deploy_start is not None else None,
            "mission_t": _r(sup.clock.now()),
            "stage": self._stage(),
            "cover": None if out is None else _r(out.belief_cover, 4),
            "cover_time": None if out is None else _r(out.cover_time),
            "late": _r(late, 4),
            "ticks": sup.ticks,
            "vehicles": vehicles,
            "stations": stations,
            "tags": tags,
            "hazards": self._hazard_docs(),
        }

    def _hazard_docs(self) -> list[dict[str, Any]]:
        """Every hazard the GCS has declared (the operator's, as the setpoint filter holds them
        from the moment they are acknowledged), with its declaration time. A few polygons of a
        few vertices each: they ride in every frame, so the page shows one at the next frame
        and a client that joins later has them all."""
        if self.sup.safety is None:  # before the launch: nothing can have been declared
            return self._hazards
        zones = self.sup.safety.hazards
        for k in range(len(self._hazards), len(zones.polygons)):
            self._hazards.append(
                hazard_doc(hazard_outline(zones.polygons[k]), zones.declared_at_s[k])
            )
        return self._hazards

    def _station(self, slot: Any, position: Any) -> dict[str, Any]:
        """A station where it registered and, once the network solve has it, where the solve
        puts it with its covariance (xx, xy, yy) m² and σ = √tr m: the page's ellipse."""
        doc: dict[str, Any] = {"sysid": slot.sysid, "x": _r(position[0]), "y": _r(position[1])}
        solved = self.sup.network_solver.network.station(slot.entry.uwb_node)
        if solved is not None:
            sx, sy = solved["position"]
            doc |= {
                "sx": _r(sx, 3),
                "sy": _r(sy, 3),
                "cov": [_r(c, 6) for c in solved["cov"]],
                "std": _r(solved["sigma_m"], 4),
                "fixed": solved["fixed"],
            }
        return doc

    @staticmethod
    def _tag(e: Any, age: float) -> dict[str, Any]:
        return {
            "tag": e.tag,
            "state": "lost" if age > TAG_LOST_S else "located",
            "x": _r(e.position[0]),
            "y": _r(e.position[1]),
            "std": _r(e.std_m, 3),
            "cov": None if e.covariance is None else [_r(c, 4) for c in e.covariance],
            "fix_time": _r(e.time_s),
            "age": _r(age, 1),
            "anchors": e.anchors,
            "los_anchors": e.los_anchors,
        }

    def _stage(self) -> str:
        sup = self.sup
        if sup.stop.is_set():
            return "stopping"
        if sup.deploy_start is None:
            return "preparing"
        out = sup.output
        if out is not None and out.settled:
            return "deployed"
        if out is not None and out.cover_time is not None:
            return "covered"
        return "deploying"


async def serve(supervisor: Supervisor, args: Any) -> Any:
    """Start the live page for ``gcs run`` (its ``--web`` flags); None if it cannot bind."""
    from .server import WebServer, parse_bind

    host, port = parse_bind(args.web)

    def note(kind: str, **detail: Any) -> None:
        supervisor.log_event("gcs", kind, None, **detail)

    server = WebServer(
        LiveSource(supervisor), host, port, token=args.web_token, rate_hz=args.web_rate,
        on_event=note,
    )  # fmt: skip
    try:
        url = await server.start()
    except OSError as exc:  # a port in use must not stop a deployment: say so, fly on
        supervisor.say(f"gcs run: live plan view off: cannot listen on {host}:{port}: {exc}")
        return None
    supervisor.say(f"gcs run: live plan view at {url}")
    note("web_serving", url=url.split("?")[0], token=server.token is not None)
    return server
