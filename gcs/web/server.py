"""The plan-view web server: the page, its assets and one WebSocket, on the GCS's asyncio loop.

A :class:`Source` (live: :class:`gcs.web.live.LiveSource`; replay:
:class:`gcs.web.replay.ReplaySource`) says what to show; the server only carries it. Each
period (``rate_hz``, 5 Hz) the broadcaster serialises one frame, once, and hands it to every
client as its *latest* frame: a client's sender sends the newest frame it has when it is
free, and frames it had no time for are dropped. A slow browser therefore costs one string per
client and never slows the loop, the law or the links.

The page is read-only: nothing a client sends is acted upon. WebSocket input is ignored and
logged (the first few per client), oversized frames close that client only. Off-loopback the
server requires a token, in the query string (``?token=``) of the first page load, which sets
a cookie the assets and the WebSocket then carry.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
import secrets
import time
from collections.abc import Callable
from importlib import resources
from typing import Any, Protocol

from aiohttp import WSMsgType, web

log = logging.getLogger(__name__)

DEFAULT_PORT = 8080
DEFAULT_RATE_HZ = 5.0
MAX_CLIENTS = 16  # each costs a send per frame: bound the GCS's share
MAX_INPUT_BYTES = 4096  # a read-only page sends nothing; anything larger closes the client
LOGGED_INPUTS = 5  # per client: a hostile client must not flood the event log
COOKIE = "ff_token"
FINAL_FRAME_S = 1.0  # at most this long on the way out for viewers to get the final state
STATS_PERIOD_S = 5.0  # wall s between web_stats events (the benchmark reads them)
ASSETS = {"index.html": "text/html", "app.js": "text/javascript", "style.css": "text/css"}


class Source(Protocol):
    def static(self) -> dict[str, Any]: ...

    def frame(self) -> dict[str, Any]: ...

    def map_version(self) -> int: ...

    def map_frame(self) -> dict[str, Any] | None: ...

    # Optional: ``events_since(seq)`` → the event rows after ``seq``, which each client gets
    # as a delta of its own (see _Client.send_forever).


def parse_bind(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``HOST`` → (host, port); ValueError names the problem."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, str(DEFAULT_PORT)
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--web {text!r}: port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--web {text!r}: port {number} out of range")
    return host, number


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def token_for(host: str, token: str | None) -> str | None:
    """The token to require: the one given, or off loopback a fresh one; on loopback none."""
    if token:
        return token
    return None if is_loopback(host) else secrets.token_urlsafe(16)


class _Client:
    """One browser: its latest frames (one of each kind) and the task that sends them."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.latest: dict[str, str] = {}  # kind → text; a newer one replaces an unsent one
        self.ready = asyncio.Event()
        self.sent = 0
        self.dropped = 0
        self.inputs = 0
        self.events_seq = 0  # the last event row this client was sent

    def offer(self, kind: str, text: str) -> None:
        if kind in self.latest:
            self.dropped += 1
        self.latest[kind] = text
        self.ready.set()

    async def send_forever(self, events_since: Callable[[int], list] | None) -> None:
        while True:
            await self.ready.wait()
            self.ready.clear()
            while self.latest:
                kind = next(iter(self.latest))  # static, then map, then frame: insertion order
                text = self.latest.pop(kind)
                await self.ws.send_str(text)
                self.sent += 1
            # Events are a delta per client, sent when it is ready for more: a client that
            # drops frames still gets every event the source keeps (its last few hundred).
            rows = events_since(self.events_seq) if events_since is not None else None
            if rows:
                self.events_seq = rows[-1]["seq"]
                await self.ws.send_str(json.dumps({"type": "events", "rows": rows}))


class WebServer:
    """Serves ``source`` at http://host:port/ until :meth:`close`."""

    def __init__(
        self,
        source: Source,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        token: str | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
        on_event: Callable[..., None] | None = None,
        api: dict[str, Callable[[web.Request], Any]] | None = None,
    ) -> None:
        self.source = source
        self.host = host
        self.port = port
        self.token = token_for(host, token)
        self.rate_hz = rate_hz
        self._on_event = on_event
        self.clients: set[_Client] = set()
        self.frames = 0
        self.refused = 0
        self.ignored_inputs = 0
        self.cpu_s = 0.0  # the broadcaster's own CPU: building and serialising frames
        self._runner: web.AppRunner | None = None
        self._broadcaster: asyncio.Task | None = None
        self._static_text = ""
        self._map_seen: dict[_Client, int] = {}  # the map version each client has
        app = web.Application(middlewares=[self._guard], client_max_size=MAX_INPUT_BYTES)
        app.router.add_get("/", self._page)
        app.router.add_get("/ws", self._websocket)
        for name in ASSETS:
            app.router.add_get(f"/{name}", self._asset)
        for path, handler in (api or {}).items():
            app.router.add_get(path, handler)
        self.app = app

    # ----- life ----------------------------------------------------------------------------
    async def start(self) -> str:
        """Bind and start broadcasting; returns the URL to open (with the token, if any)."""
        self._static_text = json.dumps({"type": "static", **self.source.static()})
        self._runner = web.AppRunner(self.app, access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        if self.port == 0:  # an OS-chosen port: say which
            self.port = site._server.sockets[0].getsockname()[1]
        self._broadcaster = asyncio.create_task(self._broadcast(), name="web broadcast")
        return self.url

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        if host in ("0.0.0.0", "[::]"):
            host = "127.0.0.1"  # a URL to open on this machine; any of its addresses will do
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    async def close(self) -> None:
        """Stop; the viewers first get the final state (within FINAL_FRAME_S)."""
        if self._broadcaster is not None:
            self._broadcaster.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._broadcaster
        if self.clients:
            self._publish()
            deadline = time.monotonic() + FINAL_FRAME_S
            while any(c.latest for c in self.clients) and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
        for client in list(self.clients):
            with contextlib.suppress(Exception):
                await client.ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    def _publish(self) -> None:
        """One frame, serialised once, offered to every client (and the map if it changed)."""
        cpu0 = time.thread_time()  # the loop's thread: this never yields
        map_seen = self._map_seen
        try:
            frame = json.dumps({"type": "frame", **self.source.frame()})
            version = self.source.map_version()
            map_text = None
            for client in list(self.clients):
                if map_seen.get(client) != version:
                    if map_text is None:
                        doc = self.source.map_frame()
                        map_text = "" if doc is None else json.dumps({"type": "map", **doc})
                    if map_text:
                        client.offer("map", map_text)
                    map_seen[client] = version
                client.offer("frame", frame)
            self.frames += 1
        except Exception:  # a view must never take the mission down: log, go on
            log.exception("web frame failed")
        for gone in set(map_seen) - self.clients:
            del map_seen[gone]
        self.cpu_s += time.thread_time() - cpu0

    async def _broadcast(self) -> None:
        period = 1.0 / self.rate_hz
        next_stats = time.monotonic() + STATS_PERIOD_S
        while True:
            started = time.monotonic()
            if self.clients:
                self._publish()
            if started >= next_stats and self.clients:  # idle, it says nothing: no news
                next_stats = started + STATS_PERIOD_S
                self.on_event("web_stats", **self.stats())
            await asyncio.sleep(max(0.0, period - (time.monotonic() - started)))

    def on_event(self, kind: str, **detail: Any) -> None:
        """Tell the owner (the GCS's event log); a failing callback never stops the server."""
        if self._on_event is None:
            return
        try:
            self._on_event(kind, **detail)
        except Exception:
            log.exception("web: event %s not recorded", kind)

    def stats(self) -> dict[str, Any]:
        return {
            "clients": len(self.clients),
            "frames": self.frames,
            "cpu_s": round(self.cpu_s, 4),
            "sent": sum(c.sent for c in self.clients),
            "dropped": sum(c.dropped for c in self.clients),
            "refused": self.refused,
            "ignored_inputs": self.ignored_inputs,
        }

    # ----- HTTP ----------------------------------------------------------------------------
    def _authorised(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.query.get("token") or request.cookies.get(COOKIE) or ""
        return hmac.compare_digest(given.encode(), self.token.encode())

    def _same_origin(self, request: web.Request) -> bool:
        """Another site's page in the user's browser may open our WebSocket (browsers let it),
        or reach a loopback server by a rebound DNS name: both carry a foreign Host/Origin."""
        host = request.host.rsplit(":", 1)[0].strip("[]") if request.host else ""
        if self.token is None and not is_loopback(host):
            return False
        origin = request.headers.get("Origin")
        if origin is None or origin == "null":
            return origin is None  # no Origin: not a browser's cross-site request
        return origin.split("://", 1)[-1] == request.host

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        if not self._same_origin(request):
            self.refused += 1
            self.on_event("web_refused", path=request.path, peer=request.remote, why="origin")
            return web.Response(status=403, text="FireField: foreign origin or host\n")
        if not self._authorised(request):
            self.refused += 1
            self.on_event("web_refused", path=request.path, peer=request.remote)
            return web.Response(status=403, text="FireField: a token is required (?token=...)\n")
        response = await handler(request)
        response.headers["Cache-Control"] = "no-store"
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response

    async def _page(self, request: web.Request) -> web.Response:
        response = self._asset_response("index.html")
        if self.token is not None:
            response.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict")
        return response

    async def _asset(self, request: web.Request) -> web.Response:
        return self._asset_response(request.path.lstrip("/"))

    @staticmethod
    def _asset_response(name: str) -> web.Response:
        body = resources.files("gcs.web").joinpath("static", name).read_bytes()
        return web.Response(body=body, content_type=ASSETS[name], charset="utf-8")

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if len(self.clients) >= MAX_CLIENTS:
            return web.Response(status=503, text="too many viewers\n")
        # No per-message deflate: the GCS's CPU is worth more than a LAN's bandwidth.
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_INPUT_BYTES, compress=False)
        await ws.prepare(request)
        client = _Client(ws)
        client.offer("static", self._static_text)
        self.clients.add(client)
        events_since = getattr(self.source, "events_since", None)
        sender = asyncio.create_task(client.send_forever(events_since), name="web send")
        try:
            async for msg in ws:  # read-only: whatever comes is noted and dropped
                if msg.type in (WSMsgType.TEXT, WSMsgType.BINARY):
                    self._ignore(client, request, msg)
                elif msg.type is WSMsgType.ERROR:
                    self._ignore(client, request, msg)
                    break
        except Exception as exc:  # a broken client is that client's problem only
            log.info("web client %s: %r", request.remote, exc)
        finally:
            self.clients.discard(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
        return ws

    def _ignore(self, client: _Client, request: web.Request, msg: Any) -> None:
        client.inputs += 1
        self.ignored_inputs += 1
        if client.inputs <= LOGGED_INPUTS:
            data = msg.data
            what = repr(data[:80]) if isinstance(data, str | bytes) else repr(data)[:80]
            log.warning("web: ignored %s input from %s: %s", msg.type.name, request.remote, what)
            self.on_event(
                "web_input_ignored", peer=request.remote, frame_type=msg.type.name, data=what
            )
