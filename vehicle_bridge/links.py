"""The IO edge: sockets, TCP streams and serial ports carrying MAVLink bytes.

Every link owns one :class:`~vehicle_bridge.codec.MavlinkCodec` and optionally one
:class:`~vehicle_bridge.tlog.TlogWriter`. Received bytes go through the codec, every valid
frame is logged and handed to the driver; sent messages are encoded once, logged and written.
Reads are bulk (a whole datagram, or up to 64 KiB of a stream, per call).

Shared links (``udpin``, ``tcpin``) remember each peer's address, so a command for one vehicle
goes only to the address that vehicle's heartbeats come from; the GCS heartbeat goes to all.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import time
from collections.abc import Callable
from typing import Any

from .codec import MavlinkCodec
from .errors import LinkOpenError
from .tlog import TlogWriter
from .urls import LinkSpec

Handler = Callable[[Any, "Link", Any, float], None]
Emit = Callable[..., None]
_READ_SIZE = 1 << 16
_MAX_TCP_BACKLOG = 1 << 20  # bytes queued for a slow TCP peer before frames are dropped
_UDP_BUFFER_BYTES = 4 << 20
# Datagrams read per wake-up: a few dozen at a time, so a backlog of telemetry never holds up
# the setpoint ticks (the loop comes back while the socket stays readable).
_MAX_DRAIN = 32
_MAX_DATAGRAM = 1400  # bytes: corked frames joined up to this, well under any MTU
_FAULT_REPORT_INTERVAL = 1.0


class Link:
    """One connection URL. Subclasses provide :meth:`open`, :meth:`_write` and :meth:`close`."""

    def __init__(
        self,
        spec: LinkSpec,
        codec: MavlinkCodec,
        handle: Handler,
        emit: Emit,
        tlog: TlogWriter | None = None,
    ) -> None:
        self.spec = spec
        self.codec = codec
        self.tlog = tlog
        self.dropped = 0
        self._handle = handle
        self._emit = emit
        self._last_fault: tuple[str, float] = ("", -1e9)
        self._corked: dict[Any, list[bytes]] | None = None

    @property
    def url(self) -> str:
        return self.spec.url

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"

    async def open(self) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()

    def peers(self) -> list[Any]:
        """Addresses the GCS heartbeat goes to (``[None]`` on point-to-point links)."""
        return [None]

    def send(self, msg, address: Any = None) -> None:
        frame = self.codec.encode(msg)
        if self._corked is None:
            self._write(frame, address)
        else:
            self._corked.setdefault(address, []).append(frame)
        if self.tlog is not None:
            self.tlog.write(frame, time.time())

    def cork(self) -> None:
        """Hold what :meth:`send` sends until :meth:`uncork` (e.g. a fleet's setpoint tick)."""
        if self._corked is None:
            self._corked = {}

    def uncork(self) -> None:
        """Write what was held, each peer's frames joined into as few writes as fit a
        datagram: one tick of setpoints for a shared link's vehicles costs a few syscalls
        (on both ends) instead of one per vehicle."""
        corked, self._corked = self._corked, None
        for address, frames in (corked or {}).items():
            for chunk in _chunks(frames):
                self._write(chunk, address)

    def broadcast(self, msg) -> None:
        peers = self.peers()
        if not peers:
            return
        frame = self.codec.encode(msg)
        for address in peers:
            self._write(frame, address)
        if self.tlog is not None:
            self.tlog.write(frame, time.time())

    def _write(self, frame: bytes, address: Any) -> None:
        raise NotImplementedError

    def _received(self, data: bytes, address: Any) -> int:
        """Decode, log and dispatch; returns the number of valid messages."""
        messages = self.codec.receive(data)
        if not messages:
            return 0
        now = time.monotonic()
        tlog = self.tlog
        if tlog is not None:
            wall = time.time()
            for msg in messages:
                tlog.write(msg._msgbuf, wall)
        handle = self._handle
        for msg in messages:
            try:
                handle(msg, self, address, now)
            except Exception as exc:  # a bad message must not take the link down
                self._fault(f"cannot handle {msg.get_type()}: {type(exc).__name__}: {exc}")
        return len(messages)

    def _fault(self, problem: str) -> None:
        """Report a link problem, at most once a second for a repeating one."""
        now = time.monotonic()
        last_problem, last_time = self._last_fault
        if problem != last_problem or now - last_time >= _FAULT_REPORT_INTERVAL:
            self._last_fault = (problem, now)
            self._emit("link_fault", None, url=self.url, problem=problem)


def _chunks(frames: list[bytes]) -> list[bytes]:
    """``frames`` joined into runs of at most _MAX_DATAGRAM bytes (a longer frame alone)."""
    chunks, current, size = [], [], 0
    for frame in frames:
        if current and size + len(frame) > _MAX_DATAGRAM:
            chunks.append(b"".join(current))
            current, size = [], 0
        current.append(frame)
        size += len(frame)
    if current:
        chunks.append(b"".join(current))
    return chunks


class _UdpLink(Link):
    """A non-blocking UDP socket read by the event loop, up to ``_MAX_DRAIN`` datagrams per
    wake-up (the loop comes back while it stays readable, after the other ready callbacks).

    (An asyncio datagram transport reads one datagram per loop iteration: a loop busy with a
    fleet falls behind the telemetry of hundreds of vehicles. Reading all that waits in one go
    would hold up the setpoint ticks behind a backlog.)
    """

    _sock: socket.socket | None = None
    _loop: asyncio.AbstractEventLoop | None = None

    def _open_socket(self, *, listen: bool) -> None:
        try:
            family, _, _, _, address = socket.getaddrinfo(
                *self.spec.address, type=socket.SOCK_DGRAM
            )[0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
        except OSError as exc:
            raise LinkOpenError(self.url, exc.strerror or str(exc)) from exc
        try:
            sock.setblocking(False)
            # Room for a fleet's bursts (a setpoint tick, telemetry of hundreds of vehicles):
            # the default ~200 kB holds a few hundred datagrams; the kernel caps it at [rw]mem_max.
            for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, option, _UDP_BUFFER_BYTES)
            if listen:
                sock.bind(address)
            else:
                sock.connect(address)
        except OSError as exc:
            sock.close()
            raise LinkOpenError(self.url, exc.strerror or str(exc)) from exc
        self._sock = sock
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(sock.fileno(), self._readable)

    def _readable(self) -> None:
        sock = self._sock
        for _ in range(_MAX_DRAIN):
            try:
                data, addr = sock.recvfrom(_READ_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # ICMP errors: "port unreachable" while the peer is away
                self._fault(f"UDP error: {exc}")
                return
            self._datagram(data, addr)
            if self._sock is None:  # closed by a handler
                return

    def _datagram(self, data: bytes, addr: Any) -> None:
        self._received(data, addr)

    def _sendto(self, frame: bytes, address: Any) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            if address is None:
                sock.send(frame)
            else:
                sock.sendto(frame, address)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
            self._fault("UDP send buffer full; frames dropped")
        except OSError as exc:
            self._fault(f"UDP error: {exc}")

    async def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
        await super().close()


class UdpInLink(_UdpLink):
    """``udpin:HOST:PORT``: bind and answer every peer that sends us valid MAVLink."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._peers: dict[Any, None] = {}

    async def open(self) -> None:
        self._open_socket(listen=True)

    def peers(self) -> list[Any]:
        return list(self._peers)

    def _datagram(self, data: bytes, addr: Any) -> None:
        # Only senders of valid (and, when signing, signed) MAVLink become peers.
        if self._received(data, addr) and addr not in self._peers:
            self._peers[addr] = None

    def _write(self, frame: bytes, address: Any) -> None:
        targets = (address,) if address is not None else tuple(self._peers)
        for target in targets:
            self._sendto(frame, target)

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None if self._sock is None else self._sock.getsockname()[:2]


class UdpOutLink(_UdpLink):
    """``udpout:HOST:PORT``: send to a fixed address from an ephemeral port."""

    async def open(self) -> None:
        self._open_socket(listen=False)

    def _write(self, frame: bytes, address: Any) -> None:
        self._sendto(frame, None)


class _StreamWriterMixin:
    def _write_stream(self, writer: asyncio.StreamWriter, frame: bytes) -> None:
        if writer.transport.get_write_buffer_size() > _MAX_TCP_BACKLOG:
            self.dropped += 1  # type: ignore[attr-defined]
            self._fault("TCP peer not reading; frames dropped")  # type: ignore[attr-defined]
            return
        writer.write(frame)


class TcpClientLink(_StreamWriterMixin, Link):
    """``tcp:HOST:PORT``: connect, and reconnect every ``retry_s`` while the peer is away."""

    retry_s = 1.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task | None = None
        self.connected = asyncio.Event()

    async def open(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"link {self.url}")

    async def _run(self) -> None:
        host, port = self.spec.address
        while True:
            try:
                reader, writer = await asyncio.open_connection(host, port)
            except OSError as exc:
                self._fault(f"TCP connect failed: {exc.strerror or exc}")
                await asyncio.sleep(self.retry_s)
                continue
            self._writer = writer
            self.connected.set()
            try:
                while data := await reader.read(_READ_SIZE):
                    self._received(data, None)
                self._fault("TCP peer closed the connection")
            except OSError as exc:
                self._fault(f"TCP error: {exc.strerror or exc}")
            finally:
                self.connected.clear()
                self._writer = None
                writer.close()
            await asyncio.sleep(self.retry_s)

    def _write(self, frame: bytes, address: Any) -> None:
        if self._writer is not None:
            self._write_stream(self._writer, frame)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        await super().close()


class TcpServerLink(_StreamWriterMixin, Link):
    """``tcpin:HOST:PORT``: accept any number of TCP clients."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._server: asyncio.Server | None = None
        self._clients: dict[Any, asyncio.StreamWriter] = {}
        self._client_tasks: set[asyncio.Task] = set()

    async def open(self) -> None:
        try:
            self._server = await asyncio.start_server(self._client, *self.spec.address)
        except OSError as exc:
            raise LinkOpenError(self.url, exc.strerror or str(exc)) from exc

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._server is None or not self._server.sockets:
            return None
        return self._server.sockets[0].getsockname()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._client_tasks.add(task)
        address = writer.get_extra_info("peername")
        self._clients[address] = writer
        try:
            while data := await reader.read(_READ_SIZE):
                self._received(data, address)
        except OSError as exc:
            self._fault(f"TCP client {address}: {exc.strerror or exc}")
        finally:
            self._clients.pop(address, None)
            writer.close()
            if task is not None:
                self._client_tasks.discard(task)

    def peers(self) -> list[Any]:
        return list(self._clients)

    def _write(self, frame: bytes, address: Any) -> None:
        if address is not None:
            writer = self._clients.get(address)
            if writer is not None:
                self._write_stream(writer, frame)
            return
        for writer in self._clients.values():
            self._write_stream(writer, frame)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            for task in list(self._client_tasks):
                task.cancel()
            for writer in self._clients.values():
                writer.close()
            self._clients.clear()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            self._server = None
        await super().close()


class SerialLink(Link):
    """A serial device (or pseudo-terminal) at a baud rate, read when the loop sees data.

    Writes never block the loop: what the port does not take at once waits in a small queue
    flushed when the port is writable; past ``max_backlog`` bytes whole frames are dropped and
    counted (setpoints are resent next tick, commands retried by the command protocol), so a
    frame never goes out cut in half.
    """

    max_backlog = 8192

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._port = None
        self._fd: int | None = None
        self._backlog = bytearray()

    async def open(self) -> None:
        import serial

        try:
            self._port = serial.Serial(self.spec.device, self.spec.baud, timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkOpenError(self.url, str(exc)) from exc
        self._fd = self._port.fileno()
        os.set_blocking(self._fd, False)
        asyncio.get_running_loop().add_reader(self._fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, _READ_SIZE)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fault(f"serial read failed: {exc.strerror or exc}")
            self._stop_io()
            return
        if data:
            self._received(data, None)

    def _write(self, frame: bytes, address: Any) -> None:
        if self._fd is None:
            return
        if self._backlog:
            if len(self._backlog) + len(frame) > self.max_backlog:
                self.dropped += 1
                self._fault("serial port full; frames dropped")
            else:
                self._backlog += frame
            return
        written = self._os_write(frame)
        if written is not None and written < len(frame):
            self._backlog += frame[written:]
            asyncio.get_running_loop().add_writer(self._fd, self._writable)

    def _writable(self) -> None:
        written = self._os_write(bytes(self._backlog))
        if written is None:
            return
        del self._backlog[:written]
        if not self._backlog:
            asyncio.get_running_loop().remove_writer(self._fd)

    def _os_write(self, data: bytes) -> int | None:
        try:
            return os.write(self._fd, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            self._fault(f"serial write failed: {exc.strerror or exc}")
            self._stop_io()
            return None

    def _stop_io(self) -> None:
        if self._fd is not None:
            loop = asyncio.get_running_loop()
            with contextlib.suppress(Exception):
                loop.remove_reader(self._fd)
            with contextlib.suppress(Exception):
                loop.remove_writer(self._fd)
        self._backlog.clear()

    async def close(self) -> None:
        self._stop_io()
        if self._port is not None:
            with contextlib.suppress(Exception):
                self._port.close()
            self._port = None
            self._fd = None
        await super().close()


LINK_CLASSES: dict[str, type[Link]] = {
    "udpin": UdpInLink,
    "udpout": UdpOutLink,
    "tcp": TcpClientLink,
    "tcpin": TcpServerLink,
    "serial": SerialLink,
}
