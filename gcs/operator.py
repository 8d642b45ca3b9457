"""The operator's control channel of ``gcs run``: pause, resume, land, abort, spares home,
hazard zones.

A running mission listens on 127.0.0.1 (an ephemeral port) and writes where, with a fresh
token, to ``RUN_DIR/control.json`` (mode 0600: only who can read the run directory can
command the fleet). ``gcs control RUN_DIR COMMAND [SYSID]`` is the client.

Protocol: one JSON object per line each way. A request is
``{"token": T, "command": C}`` plus ``"sysid": N`` for ``land`` and ``"polygon": [[x, y],
…]`` (m, the scenario frame) for ``hazard``; the reply is
``{"ok": true, "command": C, ...}`` or ``{"ok": false, "command": C, "reason": R}``. Commands:

=============  ===========================================================================
``status``     the mission's state: paused or not, engine time, every vehicle's state,
               phase and reported horizontal speed
``pause``      every steered vehicle hovers where it is; the law's clock stops
``resume``     the law takes over again where it stopped
``land``       land vehicle ``sysid`` where it is; the plan goes on without it
``land-all``   land every airborne vehicle where it is; the run goes on (positioning)
``abort``      end the run: every airborne vehicle lands where it is (exit code 3)
``spares-home`` explorers not needed for a site now go to their home slots
``hazard``     declare ``polygon`` a hazard zone, no-go from now on (docs/deployment.md)
=============  ===========================================================================

Every request, accepted or refused, is an ``operator`` event in ``events.jsonl``. A
malformed request (not JSON, too long, a wrong token, an unknown command) is refused with a
reason, never raised: the channel cannot stop the mission.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import secrets
import socket
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

CONTROL_FILE = "control.json"
MAX_REQUEST_BYTES = 4096
COMMANDS = ("status", "pause", "resume", "land", "land-all", "abort", "spares-home", "hazard")

Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


class ControlError(Exception):
    """The client could not reach a running mission's control channel."""


class ControlChannel:
    """The server side: parses requests, checks the token, calls ``handler`` for each."""

    def __init__(self, run_dir: Path, handler: Handler, log: Callable[..., None]) -> None:
        self.run_dir = run_dir
        self.handler = handler
        self.log = log
        self.token = secrets.token_hex(16)
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        self._server = await asyncio.start_server(
            self._serve, "127.0.0.1", 0, limit=MAX_REQUEST_BYTES
        )
        port = self._server.sockets[0].getsockname()[1]
        path = self.run_dir / CONTROL_FILE
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            json.dump({"host": "127.0.0.1", "port": port, "token": self.token}, fh)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        (self.run_dir / CONTROL_FILE).unlink(missing_ok=True)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readline()
                except (asyncio.LimitOverrunError, ValueError):
                    await self._reply(writer, _refused(None, "request too long"))
                    break
                if not line:
                    break
                await self._reply(writer, await self._answer(line))
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()

    async def _answer(self, line: bytes) -> dict[str, Any]:
        try:
            request = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            return self._logged({}, _refused(None, f"malformed request: {exc}"))
        if not isinstance(request, dict):
            return self._logged({}, _refused(None, "malformed request: not a JSON object"))
        command = request.get("command")
        if not secrets.compare_digest(str(request.get("token", "")), self.token):
            return self._logged(request, _refused(command, "wrong or missing token"))
        if command not in COMMANDS:
            return self._logged(
                request, _refused(command, f"unknown command; known: {', '.join(COMMANDS)}")
            )
        if command == "land":
            sysid = request.get("sysid")
            if not isinstance(sysid, int) or isinstance(sysid, bool):
                return self._logged(request, _refused(command, "land needs an integer sysid"))
        if command == "hazard" and (problem := _polygon_problem(request.get("polygon"))):
            return self._logged(request, _refused(command, problem))
        try:
            reply = await self.handler(request)
        except Exception as exc:  # the channel must never take the mission down
            reply = _refused(command, f"failed: {exc!r}")
        return self._logged(request, {"command": command} | reply)

    def _logged(self, request: dict[str, Any], reply: dict[str, Any]) -> dict[str, Any]:
        if reply.get("command") != "status":  # polled often: not worth a log line each
            extra = {}
            if reply.get("command") == "hazard" and reply["ok"]:
                # The declaration as the GCS took it: what a replay of the run shows, and when.
                extra = {"polygon": request["polygon"], "engine_t": reply.get("engine_t")}
            self.log(
                command=reply.get("command"),
                sysid=request.get("sysid"),
                ok=reply["ok"],
                reason=reply.get("reason"),
                **extra,
            )
        return reply

    @staticmethod
    async def _reply(writer: asyncio.StreamWriter, reply: dict[str, Any]) -> None:
        writer.write(json.dumps(reply).encode() + b"\n")
        await writer.drain()


def _polygon_problem(value: Any) -> str | None:
    """Why ``value`` is not at least three [x, y] vertices of finite numbers (None: it is).
    The geometry (area, crossing itself, on the floor) is the mission's to judge."""

    def number(v: Any) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool)

    if not (
        isinstance(value, list)
        and all(isinstance(p, list) and len(p) == 2 and all(map(number, p)) for p in value)
    ):
        return "hazard needs a polygon [[x, y], ...] of numbers, in m"
    if len(value) < 3:
        return f"hazard needs a polygon of at least 3 vertices, not {len(value)}"
    if not all(math.isfinite(c) for p in value for c in p):
        return "hazard polygon coordinates must be finite numbers (no NaN or infinity)"
    return None


def _refused(command: Any, reason: str) -> dict[str, Any]:
    return {"ok": False, "command": command, "reason": reason}


def send_command(
    run_dir: Path,
    command: str,
    sysid: int | None = None,
    timeout: float = 5.0,
    polygon: list[list[float]] | None = None,
) -> dict[str, Any]:
    """The client: one request to the mission running in ``run_dir``, its reply."""
    path = Path(run_dir) / CONTROL_FILE
    try:
        where = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ControlError(f"no running mission's control channel in {run_dir}: {exc}") from None
    request: dict[str, Any] = {"token": where["token"], "command": command}
    if sysid is not None:
        request["sysid"] = sysid
    if polygon is not None:
        request["polygon"] = polygon
    try:
        with socket.create_connection((where["host"], where["port"]), timeout=timeout) as sock:
            sock.sendall(json.dumps(request).encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                data += chunk
    except OSError as exc:
        raise ControlError(f"control channel {where['host']}:{where['port']}: {exc}") from None
    try:
        return json.loads(data)
    except json.JSONDecodeError:
        raise ControlError(f"control channel answered {data[:200]!r}") from None
