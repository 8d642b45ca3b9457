"""The live page over a finished run directory: ``gcs report RUN_DIR --web``.

Everything is read once from the run directory: ``trajectory.npz`` (positions and law phases
per tick), ``events.jsonl`` (stations as the engine registered them, hazards as the operator
declared them, the event log), ``tags.jsonl`` (tag estimates), ``network.jsonl`` (each network
solve's stations and their covariances: the page's station ellipses) and ``belief.npz`` (the
GCS's belief map, as learned; a run recorded before these existed replays without them). The
time axis is the engine's (0 at the first law tick), as ``trajectory.npz`` has it; events and
tags, stamped in mission time, are shifted by the ``deployment_start`` event's time.

The page asks for the state at a time over HTTP (``/api/frame?t=``): a request, not a command,
and the WebSocket stays read-only.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import json
import math
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np
from aiohttp import web

from ..rundir import load_jsonl
from .live import encode_codes, event_row, hazard_doc, static_info

TRAIL_S = 15.0  # engine s of trail behind each vehicle
TRACK_S = 60.0  # engine s of tag track
TAG_LOST_S = 3.0
REPLAY_RATE_HZ = 1.0  # WebSocket frames only hold the run's end: the page asks over HTTP


class ReplayError(ValueError):
    """A run directory the replay cannot show."""


def _finite(value: float, digits: int = 2) -> float | None:
    return round(float(value), digits) if math.isfinite(value) else None


def replay_hazards(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The hazards declared in a run, from its events, in declaration order: each accepted
    operator ``hazard`` command (its polygon, engine time). A run logged before those events
    carried the polygon has the engine's ``hazard_declared`` (at the engine's next tick)."""
    operator = [
        hazard_doc(e["polygon"], float(e["engine_t"]))
        for e in events
        if e.get("source") == "operator" and e.get("command") == "hazard" and e.get("ok")
        and e.get("polygon") and e.get("engine_t") is not None
    ]  # fmt: skip
    if operator:
        return operator
    return [
        hazard_doc(e["polygon"], float(e["engine_t"]))
        for e in events
        if e.get("source") == "engine" and e.get("event") == "hazard_declared"
    ]


class ReplaySource:
    def __init__(self, run_dir: Path) -> None:
        from ..scenario import load_scenario

        run_dir = Path(run_dir)
        try:
            info = json.loads((run_dir / "run.json").read_text())
            events = load_jsonl(run_dir / "events.jsonl")
            data = np.load(run_dir / "trajectory.npz")
        except (OSError, ValueError) as exc:
            raise ReplayError(f"{run_dir}: not a complete gcs run directory ({exc})") from None
        self.run_dir = run_dir
        _, self.mission = load_scenario(info["scenario"])
        self.t = data["t"].astype(float)
        if not len(self.t):
            raise ReplayError(f"{run_dir}: trajectory.npz holds no law tick")
        self.position = data["position"].astype(float)
        self.phase = data["phase"]
        self.phase_names = [str(n) for n in data["phase_names"]]
        self.sysids = [int(s) for s in data["sysid"]]
        self.latency = data.get("tick_latency_s")
        self.period_s = 1.0 / (info["setpoint_rate_hz"] * info["speedup"])
        start = next((e["t"] for e in events if e.get("event") == "deployment_start"), None)
        self.offset = float(start) if start is not None else 0.0
        self.events = [event_row(k + 1, e) for k, e in enumerate(events)]
        for row in self.events:
            if row["t"] is not None:
                row["t"] = round(row["t"] - self.offset, 3)
        self.event_t = [row["t"] if row["t"] is not None else -math.inf for row in self.events]
        self.stations = [
            (float(e["engine_t"]), int(e["sysid"]), float(e["position"][0]), e["position"][1])
            for e in events
            if e.get("source") == "engine" and e.get("event") == "station_registered"
        ]
        self.hazards = replay_hazards(events)
        self.tags: dict[int, list[dict[str, Any]]] = {}
        tags_path = run_dir / "tags.jsonl"
        if tags_path.exists():
            for rec in load_jsonl(tags_path):
                if rec.get("x") is not None:
                    rec = dict(rec, t=rec["t"] - self.offset)
                    self.tags.setdefault(int(rec["tag"]), []).append(rec)
        self.tag_t = {tag: [r["t"] for r in recs] for tag, recs in self.tags.items()}
        network_path = run_dir / "network.jsonl"
        self.solves = load_jsonl(network_path) if network_path.exists() else []
        self.solve_t = [float(r["engine_t"]) for r in self.solves]
        belief = run_dir / "belief.npz"
        self.belief = np.load(belief) if belief.exists() else None
        self.belief_t = self.belief["t"] if self.belief is not None else np.zeros(0)
        self.now = float(self.t[-1])  # the WebSocket's frames: the run's end (pages ask by HTTP)

    # ----- Source ----------------------------------------------------------------------------
    def static(self) -> dict[str, Any]:
        doc = static_info(self.mission, self.sysids, "replay")
        doc["replay"] = {"t0": float(self.t[0]), "t1": float(self.t[-1])}
        doc["run_dir"] = self.run_dir.name
        return doc

    def map_version(self) -> int:
        return self._map_index(self.now)

    def map_frame(self) -> dict[str, Any] | None:
        return self.map_at(self.now)

    def frame(self) -> dict[str, Any]:
        return self.frame_at(self.now)

    # ----- at a time -------------------------------------------------------------------------
    def _map_index(self, t: float) -> int:
        return int(np.searchsorted(self.belief_t, t + 1e-9, side="right")) - 1

    def map_at(self, t: float) -> dict[str, Any] | None:
        k = self._map_index(t)
        if self.belief is None or k < 0:
            return None
        codes = self.belief["codes"][k]
        return {
            "t": float(self.belief_t[k]),
            "index": k,
            "cover": round(float(self.belief["cover"][k]), 4),
            "shape": list(codes.shape),
            "codes": encode_codes(codes),
            "sites": self._sites(k),
        }

    def _sites(self, k: int) -> list[dict[str, Any]]:
        """Snapshot ``k``'s sites; the engine's UAV index is the trajectory's sysid order."""
        if "sites" not in self.belief:  # recorded before sites were
            return []
        return [
            {
                "x": x,
                "y": y,
                "status": status,
                "sysid": self.sysids[uav] if uav is not None and uav < len(self.sysids) else None,
            }
            for x, y, status, uav in json.loads(str(self.belief["sites"][k]))
        ]

    def frame_at(self, t: float) -> dict[str, Any]:
        t = min(max(t, float(self.t[0])), float(self.t[-1]))
        k = int(np.searchsorted(self.t, t + 1e-9, side="right")) - 1
        k = max(k, 0)
        t_k = float(self.t[k])
        first = int(np.searchsorted(self.t, t_k - TRAIL_S))
        step = max(1, (k - first) // 15)  # about 15 points of trail
        vehicles = []
        # Heading, not recorded: the direction of travel over the last few ticks.
        moved = self.position[k, :, :2] - self.position[max(k - 3, 0), :, :2]
        for i, sysid in enumerate(self.sysids):
            x, y, z = self.position[k, i]
            dx, dy = moved[i]
            heading = math.atan2(dx, dy) if math.hypot(dx, dy) > 0.05 else None
            trail = self.position[first : k + 1 : step, i, :2]
            trail = trail[np.isfinite(trail).all(axis=1)]
            vehicles.append(
                {
                    "sysid": sysid,
                    "state": None,
                    "phase": self.phase_names[self.phase[k, i]],
                    "mode": None,
                    "x": _finite(x),
                    "y": _finite(y),
                    "z": _finite(z),
                    "heading": None if heading is None else round(heading, 3),
                    "hb": None,
                    "link": None,
                    "trail": np.round(trail, 2).tolist(),
                }
            )
        stations = [
            {"sysid": sysid, "x": round(x, 2), "y": round(y, 2)}
            for ts, sysid, x, y in self.stations
            if ts <= t_k + 1e-6
        ]
        j = bisect.bisect_right(self.solve_t, t_k + 1e-6) - 1
        if j >= 0:  # the latest network solve by then: solved positions and ellipses
            solved = {st["sysid"]: st for st in self.solves[j]["stations"]}
            for doc in stations:
                st = solved.get(doc["sysid"])
                if st is not None:
                    doc |= {"sx": st["x"], "sy": st["y"], "cov": st["cov"], "std": st["std"],
                            "fixed": st["fixed"]}  # fmt: skip
        tags = []
        for tag, recs in sorted(self.tags.items()):
            j = bisect.bisect_right(self.tag_t[tag], t_k) - 1
            if j < 0:
                continue
            r = recs[j]
            age = t_k - r["t"]
            j0 = bisect.bisect_left(self.tag_t[tag], t_k - TRACK_S)
            track = [[p["x"], p["y"]] for p in recs[j0 : j + 1 : max(1, (j - j0) // 60)]]
            tags.append(
                {
                    "tag": tag,
                    "state": "lost" if age > TAG_LOST_S else "located",
                    "x": r["x"],
                    "y": r["y"],
                    "std": r.get("std_m"),
                    "cov": r.get("cov"),
                    "fix_time": r.get("module_time_s"),
                    "age": round(age, 1),
                    "anchors": r.get("anchors"),
                    "los_anchors": r.get("los_anchors"),
                    "track": track,
                }
            )
        e = bisect.bisect_right(self.event_t, t_k)
        late = None
        if self.latency is not None:
            late = round(float((self.latency[: k + 1] > self.period_s).mean()), 4)
        m = self._map_index(t_k)
        cover = float(self.belief["cover"][m]) if self.belief is not None and m >= 0 else None
        return {
            "t": round(t_k, 3),
            "mission_t": round(t_k + self.offset, 3),
            "stage": "replay",
            "cover": None if cover is None else round(cover, 4),
            "cover_time": None,
            "late": late,
            "ticks": k + 1,
            "vehicles": vehicles,
            "stations": stations,
            "tags": tags,
            "hazards": [h for h in self.hazards if h["t"] <= t_k + 1e-6],
            "events": self.events[max(0, e - 200) : e],
            "map_index": m,
        }

    # ----- HTTP --------------------------------------------------------------------------------
    async def handle_frame(self, request: web.Request) -> web.Response:
        """``/api/frame?t=T[&map=K]``: the state at T; its map too unless the page has map K."""
        try:
            t = float(request.query.get("t", "nan"))
        except ValueError:
            t = math.nan
        if not math.isfinite(t):
            return web.json_response({"error": "t must be a number"}, status=400)
        doc: dict[str, Any] = {"frame": self.frame_at(t)}
        have = request.query.get("map")
        if have != str(doc["frame"]["map_index"]):
            doc["map"] = self.map_at(t)
        return web.json_response(doc)


def serve_replay(args: argparse.Namespace) -> int:
    """``gcs report RUN_DIR --web [HOST:PORT] [--screenshot PNG [--at T]]``."""
    try:
        source = ReplaySource(args.run_dir)
    except ReplayError as exc:
        print(f"gcs report: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(_serve(source, args))


async def _serve(source: ReplaySource, args: argparse.Namespace) -> int:
    from .screenshot import BrowserMissingError, shoot
    from .server import WebServer, parse_bind

    shot_only = args.screenshot is not None and args.web is None
    host, port = ("127.0.0.1", 0) if shot_only else parse_bind(args.web or "127.0.0.1:8080")
    server = WebServer(
        source, host, port, token=args.web_token, rate_hz=REPLAY_RATE_HZ,
        api={"/api/frame": source.handle_frame},
    )  # fmt: skip
    try:
        url = await server.start()
    except OSError as exc:
        print(f"gcs report: cannot listen on {host}:{port}: {exc}", file=sys.stderr)
        return 2
    try:
        if args.screenshot is not None:
            try:
                path = await shoot(url, args.screenshot, at=args.at)
            except BrowserMissingError as exc:
                print(f"gcs report: {exc}", file=sys.stderr)
                return 2
            print(f"wrote {path}", flush=True)
            if shot_only:
                return 0
        print(f"gcs report: replay of {source.run_dir} at {url} (Ctrl-C to stop)", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await stop.wait()
        return 0
    finally:
        await server.close()
