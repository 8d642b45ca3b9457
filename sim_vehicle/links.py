"""The network edge: UDP and TCP links on asyncio, with injected loss and latency.

A link carries the MAVLink bytes of one or more vehicles (told apart by system id) to the
peers at its URL (see :mod:`sim_vehicle.urls`). It decodes what arrives with one
:class:`~sim_vehicle.protocol.Decoder` per peer and hands each message to ``on_message``;
the fleet engine never sees a socket.

Faults (:class:`Faults`) act on every link in both directions: each MAVLink packet is lost
with probability ``loss`` and delayed by ``latency`` simulated seconds (``latency / speedup``
of wall time, so a run behaves the same at any speed-up). A link flap (``flap``,
:class:`Flap`) takes every link down at once, as a ground station's radio dropping out: while
down, every packet either way is dropped. Its outages run on the simulated clock, which the
:class:`~sim_vehicle.app.Simulator` hands to the faults (``Faults.clock``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sim_vehicle.protocol import Decoder, SignatureGate, mavlink
from sim_vehicle.urls import LinkUrl

log = logging.getLogger(__name__)
MAX_DATAGRAM = 1400  # bytes: several packets per datagram, well under any MTU worth caring about
PEER_TIMEOUT_S = 30.0  # a udpin peer silent this long (wall time) is no longer sent to
MAX_TCP_BACKLOG = 1 << 20  # bytes queued for a slow TCP peer before its data is dropped
# A ground station commanding 250 vehicles sends bursts of hundreds of datagrams between two
# reads; the default receive buffer (about 200 kB of kernel accounting) overflows.
UDP_BUFFER_BYTES = 4 << 20
MAX_DRAIN = 10_000  # datagrams read in one poll: bounded, so a flood cannot hold the loop


@dataclass(frozen=True)
class Flap:
    """Outages of ``down_s`` every ``period_s`` simulated seconds, from ``first_s`` on."""

    period_s: float
    down_s: float
    first_s: float  # simulated time the first outage starts

    @classmethod
    def parse(cls, text: str, rng: np.random.Generator) -> Flap:
        """``PERIOD_S:DOWN_S``; the first outage starts at a random time (from ``rng``) of
        0.5 to 1.5 periods, so seeds differ in where the outages fall in a mission."""
        period_text, sep, down_text = text.partition(":")
        try:
            period, down = float(period_text), float(down_text)
        except ValueError:
            sep = ""
        if not sep or not (math.isfinite(period) and 0.0 < down < period):
            raise ValueError(f"flap {text!r}: expected PERIOD_S:DOWN_S with 0 < DOWN_S < PERIOD_S")
        return cls(period, down, float(rng.uniform(0.5, 1.5)) * period)

    def down(self, t: float) -> bool:
        """Whether the links are down at simulated time ``t``."""
        since = t - self.first_s
        return since >= 0.0 and since % self.period_s < self.down_s


@dataclass
class Faults:
    """Loss probability, latency (simulated s) and link flaps applied to every packet, seeded.

    ``flap``: ``PERIOD_S:DOWN_S`` (:meth:`Flap.parse`), timed by ``clock`` (simulated s; the
    simulator sets it; without one no outage happens).
    """

    loss: float = 0.0
    latency: float = 0.0
    speedup: float = 1.0
    seed: int = 0
    flap_text: str | None = None
    rng: np.random.Generator = field(init=False)
    flap: Flap | None = field(init=False, default=None)
    clock: Callable[[], float] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss {self.loss}: must be in [0, 1)")
        if self.latency < 0:
            raise ValueError(f"latency {self.latency}: must be >= 0")
        self.rng = np.random.default_rng(self.seed + 7919)
        if self.flap_text is not None:  # its own generator: loss draws stay as they were
            self.flap = Flap.parse(self.flap_text, np.random.default_rng([self.seed, 7927]))

    @property
    def wall_delay(self) -> float:
        return self.latency / self.speedup

    def lose(self) -> bool:
        return self.loss > 0 and self.rng.random() < self.loss

    def down(self) -> bool:
        """The links are down (a flap's outage) now."""
        return self.flap is not None and self.clock is not None and self.flap.down(self.clock())


MessageHandler = Callable[["Link", list[mavlink.MAVLink_message]], None]


class Link:
    """Common part of all links: members, framing, faults, counters."""

    def __init__(self, url: LinkUrl, faults: Faults, gate: SignatureGate | None) -> None:
        self.url = url
        self.faults = faults
        self.gate = gate
        self.members: dict[int, int] = {}  # sysid -> vehicle index
        self.on_message: MessageHandler = lambda link, msgs: None
        self._pending: list[bytes] = []
        self.tx_packets = 0
        self.rx_packets = 0
        self.lost_tx = 0
        self.lost_rx = 0
        self.flapped_tx = 0  # dropped while a flap had the link down
        self.flapped_rx = 0
        self.bad_frames = 0

    # ----- outgoing -------------------------------------------------------------------------
    def send(self, packet: bytes) -> None:
        """Queue one packet; :meth:`flush` sends what is queued."""
        if self.faults.down():
            self.flapped_tx += 1
            return
        if self.faults.lose():
            self.lost_tx += 1
            return
        self._pending.append(packet)

    def flush(self) -> None:
        if not self._pending:
            return
        packets, self._pending = self._pending, []
        self.tx_packets += len(packets)
        delay = self.faults.wall_delay
        for chunk in self._chunks(packets):
            if delay > 0:
                asyncio.get_running_loop().call_later(delay, self._write, chunk)
            else:
                self._write(chunk)

    def _chunks(self, packets: list[bytes]) -> list[bytes]:
        chunks, current, size = [], [], 0
        for p in packets:
            if current and size + len(p) > MAX_DATAGRAM:
                chunks.append(b"".join(current))
                current, size = [], 0
            current.append(p)
            size += len(p)
        if current:
            chunks.append(b"".join(current))
        return chunks

    def _write(self, data: bytes) -> None:
        raise NotImplementedError

    # ----- incoming -------------------------------------------------------------------------
    def _received(self, decoder: Decoder, data: bytes) -> None:
        before = decoder.bad_frames
        msgs = decoder.feed(data)
        self.bad_frames += decoder.bad_frames - before
        if msgs and self.faults.down():  # read and dropped, as a dead radio hears nothing
            self.flapped_rx += len(msgs)
            return
        kept = []
        for m in msgs:
            if self.faults.lose():
                self.lost_rx += 1
            else:
                kept.append(m)
        self.rx_packets += len(kept)
        if not kept:
            return
        delay = self.faults.wall_delay
        if delay > 0:
            asyncio.get_running_loop().call_later(delay, self.on_message, self, kept)
        else:
            self.on_message(self, kept)

    async def open(self) -> None:
        raise NotImplementedError

    def poll(self) -> int:
        """Read what is waiting now (UDP); stream links are read by their asyncio task."""
        return 0

    async def close(self) -> None:
        pass

    @property
    def peer_count(self) -> int:
        return 0


class UdpLink(Link):
    """udpout: send to host:port. udpin/udp: bind host:port, answer every recent sender.

    The socket is read by :meth:`poll`, which drains every datagram waiting in it: on the
    event loop's read-ready callback and, from the simulator, before every physics tick. (An
    asyncio datagram transport reads one datagram per loop iteration; a busy simulator then
    reads a fraction of what a ground station sends and its vehicles see setpoints late.)
    """

    def __init__(self, url: LinkUrl, faults: Faults, gate: SignatureGate | None) -> None:
        super().__init__(url, faults, gate)
        self.sock: socket.socket | None = None
        self.peers: dict[tuple[str, int], tuple[float, Decoder]] = {}
        self.dropped_tx = 0  # datagrams the kernel would not take (send buffer full)
        self._loop: asyncio.AbstractEventLoop | None = None

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        target = (self.url.host, self.url.port)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
                with contextlib.suppress(OSError):  # capped by net.core.[rw]mem_max
                    sock.setsockopt(socket.SOL_SOCKET, option, UDP_BUFFER_BYTES)
            if self.url.listens:
                sock.bind(target)
            else:
                sock.connect(target)
                self.peers[target] = (float("inf"), Decoder())
        except OSError:
            sock.close()
            raise
        self.sock = sock
        self._loop.add_reader(sock.fileno(), self.poll)

    def poll(self) -> int:
        """Read every datagram waiting (at most MAX_DRAIN); returns how many were read."""
        sock = self.sock
        if sock is None:
            return 0
        now = self._loop.time()
        count = 0
        while count < MAX_DRAIN:
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ICMP "port unreachable": the ground station is not up yet
                log.debug("udp %s: %s", self.url, exc)
                break
            count += 1
            self._datagram(data, addr, now)
        return count

    def _datagram(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        entry = self.peers.get(addr)
        if entry is None:
            if not self.url.listens:
                return
            entry = (now, Decoder())
        self.peers[addr] = (now if self.url.listens else entry[0], entry[1])
        self._received(entry[1], data)

    def _write(self, data: bytes) -> None:
        sock = self.sock
        if sock is None:
            return
        if not self.url.listens:
            self._send(sock, data, None)
            return
        now = self._loop.time()
        for addr, (seen, _) in list(self.peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del self.peers[addr]
            else:
                self._send(sock, data, addr)

    def _send(self, sock: socket.socket, data: bytes, addr: tuple[str, int] | None) -> None:
        try:
            if addr is None:
                sock.send(data)
            else:
                sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.dropped_tx += 1  # as a radio drops what it cannot send, never block
        except OSError as exc:  # ICMP "port unreachable" while the peer is not listening
            log.debug("udp %s: %s", self.url, exc)

    async def close(self) -> None:
        if self.sock is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None

    @property
    def peer_count(self) -> int:
        return len(self.peers)


class TcpLink(Link):
    """tcpin: listen and serve every connected peer. tcp: connect, and reconnect when lost."""

    RETRY_S = 1.0

    def __init__(self, url: LinkUrl, faults: Faults, gate: SignatureGate | None) -> None:
        super().__init__(url, faults, gate)
        self.server: asyncio.base_events.Server | None = None
        self.writers: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._closing = False

    async def open(self) -> None:
        if self.url.listens:
            self.server = await asyncio.start_server(self._serve, self.url.host, self.url.port)
        else:
            self._spawn(self._connect_forever())

    def _spawn(self, coro: object) -> None:
        task = asyncio.get_running_loop().create_task(coro)  # type: ignore[arg-type]
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.writers.add(writer)
        decoder = Decoder()
        try:
            while not self._closing:
                data = await reader.read(65536)
                if not data:
                    break
                self._received(decoder, data)
        except (ConnectionError, OSError) as exc:
            log.debug("tcp %s peer: %s", self.url, exc)
        finally:
            self.writers.discard(writer)
            writer.close()

    async def _connect_forever(self) -> None:
        while not self._closing:
            try:
                reader, writer = await asyncio.open_connection(self.url.host, self.url.port)
            except OSError:
                await asyncio.sleep(self.RETRY_S)
                continue
            await self._serve(reader, writer)
            await asyncio.sleep(self.RETRY_S)

    def _write(self, data: bytes) -> None:
        for w in list(self.writers):
            if w.is_closing():
                continue
            if w.transport.get_write_buffer_size() > MAX_TCP_BACKLOG:
                continue  # a peer that does not read loses data, not the simulator
            w.write(data)

    async def close(self) -> None:
        self._closing = True
        if self.server is not None:
            self.server.close()
        for w in list(self.writers):
            w.close()
        for t in list(self._tasks):
            t.cancel()

    @property
    def peer_count(self) -> int:
        return len(self.writers)


def make_link(url: LinkUrl, faults: Faults, gate: SignatureGate | None) -> Link:
    return UdpLink(url, faults, gate) if url.is_udp else TcpLink(url, faults, gate)
