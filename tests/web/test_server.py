"""The web server on real sockets: the token off loopback, hostile input, a browser that never
reads. A stand-in source serves frames; clients are aiohttp's, on 127.0.0.1."""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import os
import socket
from typing import Any

import aiohttp
import pytest

from gcs.web.server import MAX_INPUT_BYTES, WebServer, is_loopback, parse_bind


class StandIn:
    """A source with a frame counter, and a payload as large as a test wants."""

    def __init__(self, payload: int = 10) -> None:
        self.payload = "x" * payload
        self.frames = 0
        self.version = 0

    def static(self) -> dict[str, Any]:
        return {"mode": "live", "name": "stand-in", "area": [[0, 0], [1, 0], [1, 1]]}

    def frame(self) -> dict[str, Any]:
        self.frames += 1
        return {"n": self.frames, "payload": self.payload}

    def map_version(self) -> int:
        return self.version

    def map_frame(self) -> dict[str, Any] | None:
        return {"version": self.version}


async def _serve(source: StandIn, host: str, **kw: Any) -> WebServer:
    server = WebServer(source, host, 0, **kw)
    await server.start()
    return server


async def _first_frames(ws: aiohttp.ClientWebSocketResponse, count: int) -> list[dict]:
    got = []
    while len(got) < count:
        msg = await asyncio.wait_for(ws.receive(), 10)
        assert msg.type is aiohttp.WSMsgType.TEXT, msg
        got.append(json.loads(msg.data))
    return got


def test_parse_bind() -> None:
    assert parse_bind("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_bind(":9000") == ("127.0.0.1", 9000)
    assert parse_bind("0.0.0.0") == ("0.0.0.0", 8080)
    assert parse_bind("[::1]:81") == ("::1", 81)
    for bad in ("host:port", "1.2.3.4:70000"):
        with pytest.raises(ValueError, match="--web"):
            parse_bind(bad)
    assert is_loopback("127.0.0.2") and is_loopback("::1") and not is_loopback("0.0.0.0")


def test_loopback_needs_no_token() -> None:
    async def main() -> None:
        server = await _serve(StandIn(), "127.0.0.1")
        assert server.token is None and "token" not in server.url
        try:
            async with aiohttp.ClientSession() as http:
                async with http.get(server.url) as r:
                    assert r.status == 200 and "FireField" in await r.text()
                async with http.ws_connect(f"http://127.0.0.1:{server.port}/ws") as ws:
                    kinds = [m["type"] for m in await _first_frames(ws, 3)]
                    assert kinds[0] == "static" and "frame" in kinds
        finally:
            await server.close()

    asyncio.run(main())


def test_foreign_origin_and_host_are_refused() -> None:
    """Another site's page opening our WebSocket, or a rebound DNS name for 127.0.0.1."""

    async def main() -> None:
        server = await _serve(StandIn(), "127.0.0.1")
        base = f"http://127.0.0.1:{server.port}"
        try:
            async with aiohttp.ClientSession() as http:
                with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                    await http.ws_connect(base + "/ws", origin="http://evil.example")
                assert refused.value.status == 403
                async with http.get(
                    base + "/", headers={"Host": f"evil.example:{server.port}"}
                ) as r:
                    assert r.status == 403
                async with http.ws_connect(base + "/ws", origin=base) as ws:  # the page's own
                    assert (await _first_frames(ws, 1))[0]["type"] == "static"
                async with http.get(base + "/", headers={"Host": f"localhost:{server.port}"}) as r:
                    assert r.status == 200
        finally:
            await server.close()

    asyncio.run(main())


def test_off_loopback_refuses_page_and_websocket_without_the_token() -> None:
    async def main() -> None:
        server = await _serve(StandIn(), "0.0.0.0")  # every address: reached here on loopback
        token = server.token
        assert token and len(token) >= 16 and f"?token={token}" in server.url
        base = f"http://127.0.0.1:{server.port}"
        try:
            async with aiohttp.ClientSession() as http:
                for path in ("/", "/app.js", "/ws", f"/?token={token}x", "/?token="):
                    async with http.get(base + path) as r:
                        assert r.status == 403, path
                with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                    await http.ws_connect(base + "/ws")
                assert refused.value.status == 403
                with pytest.raises(aiohttp.WSServerHandshakeError):
                    await http.ws_connect(base + "/ws?token=wrong")
                assert server.clients == set()
                async with http.ws_connect(f"{base}/ws?token={token}") as ws:
                    assert (await _first_frames(ws, 1))[0]["type"] == "static"
            # The page with the token sets a cookie; its assets and WebSocket then need no query.
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as http:
                async with http.get(f"{base}/?token={token}") as r:
                    assert r.status == 200
                async with http.get(base + "/app.js") as r:
                    assert r.status == 200 and "WebSocket" in await r.text()
                async with http.ws_connect(base + "/ws") as ws:
                    assert (await _first_frames(ws, 1))[0]["type"] == "static"
            assert server.refused >= 7
        finally:
            await server.close()

    asyncio.run(main())


def test_hostile_input_is_ignored_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    noted: list[tuple[str, dict]] = []

    async def main() -> None:
        server = await _serve(StandIn(), "127.0.0.1", on_event=lambda k, **d: noted.append((k, d)))
        url = f"http://127.0.0.1:{server.port}/ws"
        try:
            async with aiohttp.ClientSession() as http:
                watcher = await http.ws_connect(url)
                async with http.ws_connect(url) as ws:
                    await _first_frames(ws, 2)
                    await ws.send_str("{not json")
                    await ws.send_str(json.dumps({"command": "land", "sysid": 1}))
                    await ws.send_bytes(bytes(range(256)))
                    await ws.send_str(
                        "\x00\udcff".encode("utf-8", "surrogatepass").decode("latin-1")
                    )
                    for _ in range(20):  # a flood: logged a few times, not 20
                        await ws.send_str("spam")
                    await _first_frames(ws, 3)  # still served
                # Too large: that client is closed, the rest go on.
                big = await http.ws_connect(url)
                await big.send_str("y" * (2 * MAX_INPUT_BYTES))
                msg = await asyncio.wait_for(_until_closed(big), 10)
                assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
                await big.close()
                before = server.frames
                frames = await _first_frames(watcher, 3)
                assert all(f["type"] in ("static", "map", "frame") for f in frames)
                await asyncio.sleep(0.5)
                assert server.frames > before
                await watcher.close()
            assert server.ignored_inputs >= 24
        finally:
            await server.close()

    with caplog.at_level(logging.WARNING, logger="gcs.web.server"):
        asyncio.run(main())
    ignored = [d for k, d in noted if k == "web_input_ignored"]
    assert 3 <= len(ignored) <= 10, ignored  # a few per client, never the whole flood
    assert any("land" in d["data"] for d in ignored)
    assert "ignored TEXT input" in caplog.text


async def _until_closed(ws: aiohttp.ClientWebSocketResponse) -> aiohttp.WSMessage:
    while True:
        msg = await ws.receive()
        if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
            return msg


def _stalled_client(port: int) -> socket.socket:
    """A WebSocket client that completes the handshake and then never reads a byte."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)  # byte by byte: not one byte of a frame more
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def test_a_browser_that_never_reads_costs_frames_not_memory_or_time() -> None:
    """Frames of 256 kB at 20 Hz to a client that reads nothing: its socket fills, its sender
    blocks, and newer frames replace the one it holds; the broadcaster keeps its rate and a
    reading client gets fresh frames."""

    async def main() -> None:
        source = StandIn(payload=256_000)
        server = await _serve(source, "127.0.0.1", rate_hz=20.0)
        url = f"http://127.0.0.1:{server.port}/ws"
        try:
            async with aiohttp.ClientSession() as http:
                stalled = await asyncio.to_thread(_stalled_client, server.port)
                reader = await http.ws_connect(url, max_msg_size=0)
                start = asyncio.get_running_loop().time()
                n0 = server.frames
                last = 0
                while asyncio.get_running_loop().time() - start < 3.0:
                    msg = await asyncio.wait_for(reader.receive(), 5)
                    doc = json.loads(msg.data)
                    last = doc.get("n", last)
                rate = (server.frames - n0) / 3.0
                assert rate > 12, f"the broadcaster slowed to {rate:.1f} frames/s"
                assert last >= source.frames - 3, "the reading client fell behind"
                slow = next(c for c in server.clients if c.sent < 100 and c.dropped > 20)
                assert len(slow.latest) <= 3  # one frame of each kind at most, never a queue
                stalled.close()
                await reader.close()
        finally:
            await server.close()

    asyncio.run(main())


def test_no_browser_is_a_clear_failure(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    from gcs.web.screenshot import BrowserMissingError, chromium_path

    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(BrowserMissingError, match="apt-get install -y chromium"):
        chromium_path()


def test_cli_errors_exit_2(tmp_path) -> None:
    from tests.e2e.helpers import run_gcs

    result = run_gcs("report", tmp_path, "--web", "127.0.0.1:0")
    assert result.returncode == 2 and "not a complete gcs run directory" in result.stderr
    result = run_gcs("run", "--fleet", tmp_path / "fleet.yaml", "--web", "here:there")
    assert result.returncode == 2 and "port 'there' is not a number" in result.stderr


def test_events_are_a_delta_per_client_and_none_is_lost() -> None:
    """Events come as each client's own delta: 200 events in bursts, frames dropped or not,
    every client gets each event once, in order."""

    class WithEvents(StandIn):
        def __init__(self) -> None:
            super().__init__()
            self.rows: list[dict[str, Any]] = []

        def events_since(self, seq: int) -> list[dict[str, Any]]:
            return [r for r in self.rows if r["seq"] > seq]

    async def main() -> None:
        source = WithEvents()
        server = await _serve(source, "127.0.0.1", rate_hz=20.0)
        try:
            url = f"http://127.0.0.1:{server.port}/ws"
            async with aiohttp.ClientSession() as http, http.ws_connect(url) as ws:
                seen: list[int] = []
                for burst in range(10):
                    source.rows += [{"seq": len(source.rows) + 1 + k} for k in range(20)]
                    await asyncio.sleep(0.05 * (burst % 3))
                while len(seen) < 200:
                    msg = json.loads((await asyncio.wait_for(ws.receive(), 10)).data)
                    if msg["type"] == "events":
                        seen += [r["seq"] for r in msg["rows"]]
                assert seen == list(range(1, 201))
        finally:
            await server.close()

    asyncio.run(main())
