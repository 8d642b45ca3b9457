"""A simulated Nooploop LinkTrack console: every UWB node's frames on one serial stream.

Each simulated vehicle and each firefighter tag carries a UWB node. The console measures the
ranges between them through a UWB error model (``sim_vehicle.uwb_model.UwbErrorModel``,
against the ground-truth world) and writes the NLink bytes a real LinkTrack console would,
so ``uwb_driver`` reads them unchanged from a pseudo-terminal or ``socket://127.0.0.1:PORT``.

Which frame each node sends:

* **tags** (firefighters, role ``TAG``) send **NodeFrame3** at ``tag_rate_hz`` (10–50 Hz):
  the compact ranges-only frame, 7 bytes per neighbour, because tags are what the ground
  station positions and the link must carry their ranges at a high rate;
* **vehicles and base stations** (roles ``NODE`` and ``ANCHOR``) send **NodeFrame2** at
  ``base_rate_hz`` (lower, 1–10 Hz): ranges plus the pose head (position as the provider gives
  it — for a landed base station that is its surveyed spot — velocity from successive
  positions, level attitude, the IMU at rest).

The console does not own the nodes. It is given ``nodes(t) -> {id: NodeState(role, xyz)}``,
the true positions at simulated time ``t`` in the scenario frame. Frame times
(``system_time``) are the simulated time in ms.

Two layers, as everywhere in FireField: :class:`ConsoleEngine` is sans-IO (``step(t)`` returns
the bytes due at simulated time t; no clock, socket or thread), and :class:`UwbConsole` is the
edge that paces an engine in real time (or ``speedup`` × real time) and serves the bytes on a
pty (``os.openpty``; a symlink may name it) or a TCP port.

Standalone: ``python -m sim_vehicle.uwb_console --scenario small --serve pty --rate 20`` places
static base stations from the scenario and walks its tags along their ``tags`` paths.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
import tty
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from uwb_driver.frame import NodeFrame, Pose, RangeNode, Role
from uwb_driver.protocols.nlink import encode_nodeframe2_batch, encode_nodeframe3_batch

from .uwb_model import HeldLinks, UwbErrorModel

log = logging.getLogger(__name__)

TAG_HEIGHT_M = 1.2  # a tag worn on a firefighter's shoulder
BASE_HEIGHT_M = 0.1  # module on a landed UAV
MODULE_VOLTAGE_V = 5.0
_GRAVITY = (0.0, 0.0, 9.80665)  # specific force of a module at rest, z up


class NodeState(NamedTuple):
    """Where one UWB node is now (scenario frame, m) and what role it plays."""

    role: Role
    position_m: tuple[float, float, float]


NodeProvider = Callable[[float], Mapping[int, NodeState]]


# ----- sans-IO core ---------------------------------------------------------------------------
class _Reports(NamedTuple):
    """The reports due at one step, as arrays: D reporting nodes (ascending id), their ranges
    flat, frame after frame (``counts`` per frame), each naming its neighbour by its row in
    the step's ``ids``/``roles``/``codes`` (every node, ascending id)."""

    time_ms: int
    ids: list[int]
    roles: list[Role | int]
    id_array: np.ndarray  # (N,) ids
    codes: np.ndarray  # (N,) role codes
    due: np.ndarray  # (D,) rows of the reporting nodes
    pos: np.ndarray  # (D, 3)
    vel: np.ndarray  # (D, 3): from successive positions (NodeFrame2), 0 for tags
    tag: np.ndarray  # (D,) bool: a tag (NodeFrame3)
    counts: np.ndarray  # (D,) ranges per frame
    neighbour: np.ndarray  # (R,) rows of the ranged nodes
    dis_m: np.ndarray  # (R,)
    fp_rssi_dbm: np.ndarray  # (R,)
    rx_rssi_dbm: np.ndarray  # (R,)


class ConsoleEngine:
    """The bytes a LinkTrack console emits, as a function of simulated time.

    Each node reports at its role's rate (tags ``tag_rate_hz``, others ``base_rate_hz``), with
    phases spread by id so reports do not bunch on one tick. :meth:`step` emits every report
    due at or before ``t`` (at most one per node: a late caller skips, as a module would not
    queue them) and measures all of that step's links in one vectorised model call.

    Per-node state (next report time, last reported position) is kept in arrays by id, and
    the reports are built as arrays and written by the batch encoders: no object per range.
    Links are measured through :class:`~sim_vehicle.uwb_model.HeldLinks`: a pair that stays
    put keeps its channel (excess, hint) from packet to packet, as on hardware.
    """

    def __init__(
        self,
        world: object,
        nodes: NodeProvider,
        model: UwbErrorModel,
        *,
        tag_rate_hz: float = 20.0,
        base_rate_hz: float = 5.0,
        seed: int = 0,
    ) -> None:
        for name, rate in (("tag_rate_hz", tag_rate_hz), ("base_rate_hz", base_rate_hz)):
            if not (math.isfinite(rate) and rate > 0):
                raise ValueError(f"console {name} must be a positive rate, got {rate}")
        self.world = world
        self.nodes = nodes
        self.model = model
        self.links = HeldLinks(model)
        self.tag_rate_hz = tag_rate_hz
        self.base_rate_hz = base_rate_hz
        self.rng = np.random.default_rng(seed)
        # Every id seen so far (ascending) and, row by row: when it next reports (NaN: never
        # seen, so it gets its phase), when it last sent a NodeFrame2 (NaN: never) and where.
        self._known = np.zeros(0, dtype=np.int64)
        self._next_due = np.zeros(0)
        self._last_t = np.zeros(0)
        self._last_pos = np.zeros((0, 3))

    @property
    def tick_s(self) -> float:
        """The finest reporting period: step at least this often."""
        return 1.0 / max(self.tag_rate_hz, self.base_rate_hz)

    def period_s(self, role: Role | int) -> float:
        return 1.0 / (self.tag_rate_hz if role == Role.TAG else self.base_rate_hz)

    def _rows(self, ids: np.ndarray) -> np.ndarray:
        """Rows of ``ids`` (ascending) in the per-node state, adding the ones not seen yet."""
        known = self._known
        row = np.searchsorted(known, ids)
        found = row < len(known)
        found[found] = known[row[found]] == ids[found]
        if not found.all():
            table = np.union1d(known, ids)
            old = np.searchsorted(table, known)
            for name, fill in (("_next_due", np.nan), ("_last_t", np.nan), ("_last_pos", 0.0)):
                values = getattr(self, name)
                grown = np.full((len(table), *values.shape[1:]), fill)
                grown[old] = values
                setattr(self, name, grown)
            self._known = table
            row = np.searchsorted(table, ids)
        return row

    def _reports(self, t: float) -> _Reports | None:
        """Which nodes report at ``t`` and what they measure (None if nobody is due)."""
        states = self.nodes(t)
        ids = sorted(states)
        pos = np.array([states[n].position_m for n in ids], dtype=float)
        if pos.shape != (len(ids), 3) or not np.isfinite(pos).all():
            raise ValueError(
                f"UWB console: node positions must be finite (x, y, z) in m, got {pos.tolist()}"
            )
        roles = [states[n].role for n in ids]
        codes = np.array(roles, dtype=np.int64)
        is_tag = codes == Role.TAG
        period = np.where(is_tag, 1.0 / self.tag_rate_hz, 1.0 / self.base_rate_hz)
        id_array = np.array(ids, dtype=np.int64)
        row = self._rows(id_array)
        next_due = self._next_due[row]
        first = np.isnan(next_due)  # first sight: golden-ratio phase, so nodes interleave
        next_due[first] = t + (id_array[first] * 0.6180339887 % 1.0) * period[first]
        due_now = next_due <= t + 1e-9
        next_due[due_now] = np.maximum(next_due[due_now] + period[due_now], t + 1e-9)
        self._next_due[row] = next_due
        due = np.flatnonzero(due_now)
        if not due.size:
            return None

        # Every due node ranges every other node, in id order: one model call for the step.
        others = np.arange(len(ids) - 1)
        ib = (others[None, :] + (others[None, :] >= due[:, None])).reshape(-1)
        if ib.size:
            ia = np.repeat(due, len(others))
            m = self.links.measure(
                self.world, id_array[ia], id_array[ib], pos[ia], pos[ib], t, self.rng
            )
            dis, fp, rx = (
                np.asarray(v, dtype=float).reshape(-1)
                for v in (m.dis_m, m.fp_rssi_dbm, m.rx_rssi_dbm)
            )
        else:
            dis = fp = rx = np.zeros(0)
        kept = np.isfinite(dis)  # NaN: out of range or lost, left out of the frame
        counts = kept.reshape(len(due), len(others)).sum(axis=1)

        # NodeFrame2 velocity from the position at this node's previous NodeFrame2.
        tag = is_tag[due]
        vel = np.zeros((len(due), 3))
        base = np.flatnonzero(~tag)
        state = row[due[base]]
        last_t = self._last_t[state]
        here = pos[due[base]]
        moved = t > last_t  # False where never sent (NaN)
        if moved.any():
            dt = t - last_t[moved]
            vel[base[moved]] = (here[moved] - self._last_pos[state[moved]]) / dt[:, None]
        self._last_t[state] = t
        self._last_pos[state] = here
        return _Reports(
            round(t * 1000.0), ids, roles, id_array, codes, due, pos[due], vel, tag, counts,
            ib[kept], dis[kept], fp[kept], rx[kept],
        )  # fmt: skip

    def frames(self, t: float) -> list[NodeFrame]:
        """The reports due at simulated time ``t`` (s), as frames."""
        r = self._reports(t)
        if r is None:
            return []
        time_ms = r.time_ms
        neighbour = r.neighbour.tolist()
        dis, fp, rx = r.dis_m.tolist(), r.fp_rssi_dbm.tolist(), r.rx_rssi_dbm.tolist()
        ids, roles = r.ids, r.roles
        out = []
        end = 0
        for f, (k, count) in enumerate(zip(r.due.tolist(), r.counts.tolist(), strict=True)):
            start, end = end, end + count
            ranges = tuple(
                RangeNode(ids[b], roles[b], dis[j], fp[j], rx[j], time_ms)
                for j, b in enumerate(neighbour[start:end], start)
            )
            if r.tag[f]:
                out.append(
                    NodeFrame("nlink", "nodeframe3", roles[k], ids[k], ranges, time_ms, time_ms,
                              MODULE_VOLTAGE_V)
                )  # fmt: skip
                continue
            pose = Pose(
                tuple(r.pos[f].tolist()), (0.0, 0.0, 0.0), tuple(r.vel[f].tolist()),
                (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), _GRAVITY,
            )  # fmt: skip
            out.append(
                NodeFrame("nlink", "nodeframe2", roles[k], ids[k], ranges, time_ms, time_ms,
                          MODULE_VOLTAGE_V, pose)
            )  # fmt: skip
        return out

    def step(self, t: float) -> bytes:
        """NLink bytes of every report due at simulated time ``t`` (s), in id order."""
        r = self._reports(t)
        if r is None:
            return b""
        frame_ids, codes = r.id_array, r.codes
        of_range = np.repeat(r.tag, r.counts)  # each range: in a tag's frame?
        out = [b""] * len(r.due)
        for tags, encode in ((True, encode_nodeframe3_batch), (False, encode_nodeframe2_batch)):
            frames = np.flatnonzero(r.tag == tags)
            if not frames.size:
                continue
            sel = of_range == tags
            nb = r.neighbour[sel]
            rows = r.due[frames]
            args = (r.counts[frames], codes[rows], frame_ids[rows], r.time_ms)
            ranges = (codes[nb], frame_ids[nb], r.dis_m[sel], r.fp_rssi_dbm[sel],
                      r.rx_rssi_dbm[sel])  # fmt: skip
            common = {"local_time_ms": r.time_ms, "voltage_v": MODULE_VOLTAGE_V}
            if tags:
                data = encode(*args, *ranges, **common)
            else:
                data = encode(*args, r.pos[frames], *ranges, velocity_m_s=r.vel[frames],
                              acc_m_s2=_GRAVITY, **common)  # fmt: skip
            for f, d in zip(frames.tolist(), data, strict=True):
                out[f] = d
        return b"".join(out)


# ----- serving edge ---------------------------------------------------------------------------
class _PtyEndpoint:
    """The console's end of a pseudo-terminal; readers open :attr:`path` (or the symlink)."""

    def __init__(self, link: Path | None) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # bytes pass unchanged until a reader sets its own mode
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self.link = link
        if link is not None:
            with contextlib.suppress(FileNotFoundError):
                link.unlink()
            link.symlink_to(self.path)
        self.url = str(link) if link is not None else self.path
        self.dropped = 0
        self._closed = False

    def write(self, data: bytes) -> None:
        # No reader, or one too slow: the pty buffer fills and, as on a real UART, bytes are
        # lost (the reader's decoder resynchronises). Never block the simulation.
        try:
            sent = os.write(self._master, data)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            sent = 0
        self.dropped += len(data) - sent

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class _TcpEndpoint:
    """A TCP server on 127.0.0.1; every connected client gets the whole stream."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self._server = socket.create_server((host, port), reuse_port=False, backlog=8)
        self._server.setblocking(False)
        self._clients: list[socket.socket] = []
        self.port = self._server.getsockname()[1]
        self.url = f"socket://{host}:{self.port}"
        self.path = None
        self.dropped = 0

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except BlockingIOError:
                return
            client.setblocking(False)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.append(client)

    def write(self, data: bytes) -> None:
        self._accept()
        for client in list(self._clients):
            try:
                sent = client.send(data)
            except BlockingIOError:
                sent = 0
            except OSError:  # the reader went away
                self._clients.remove(client)
                client.close()
                continue
            self.dropped += len(data) - sent

    def close(self) -> None:
        if self._server.fileno() < 0:
            return
        for client in self._clients:
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
            client.close()
        self._clients.clear()
        self._server.close()


def _endpoint(serve: str, link: Path | None) -> _PtyEndpoint | _TcpEndpoint:
    if serve == "pty":
        return _PtyEndpoint(link)
    kind, _, port = serve.partition(":")
    if kind == "tcp" and port.isdigit() and int(port) <= 65535:
        return _TcpEndpoint(int(port))
    raise ValueError(f"console serve must be 'pty' or 'tcp:PORT' (0 for any port), got {serve!r}")


class UwbConsole:
    """Serves a :class:`ConsoleEngine` on a pty or TCP port, paced in (scaled) real time.

    Simulated time advances ``speedup`` × wall time from ``start_time_s``, or, given
    ``sim_clock``, is read from it (to follow a simulator's own clock). ``serve_url`` is what
    ``uwb_driver.UwbReader`` opens. Use ``start()``/``stop()`` (a background thread) or
    ``run()`` (this thread); ``with UwbConsole(...)`` starts and stops it.
    """

    def __init__(
        self,
        engine: ConsoleEngine,
        serve: str = "pty",
        *,
        speedup: float = 1.0,
        start_time_s: float = 0.0,
        sim_clock: Callable[[], float] | None = None,
        link: str | Path | None = None,
    ) -> None:
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"console speedup must be positive, got {speedup}")
        self.engine = engine
        self.speedup = speedup
        self.start_time_s = start_time_s
        self.sim_clock = sim_clock
        self._endpoint = _endpoint(serve, Path(link) if link is not None else None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sim_time_s = start_time_s
        self.bytes_sent = 0

    @property
    def serve_url(self) -> str:
        """The URL or path to hand to ``UwbReader``/``uwb-dump``."""
        return self._endpoint.url

    @property
    def pty_path(self) -> str | None:
        """The pseudo-terminal's device path (None when serving TCP)."""
        return self._endpoint.path

    @property
    def bytes_dropped(self) -> int:
        """Bytes no reader took (none connected, or too slow)."""
        return self._endpoint.dropped

    def run(self, duration_s: float | None = None) -> None:
        """Serve until ``stop()`` or until ``duration_s`` of simulated time have passed."""
        t0 = time.monotonic()
        tick = self.engine.tick_s
        k = 0
        end = None if duration_s is None else self.start_time_s + duration_s
        try:
            while not self._stop.is_set():
                if self.sim_clock is not None:
                    t = self.sim_clock()
                    wait = tick / self.speedup
                else:
                    t = self.start_time_s + k * tick
                    wait = t0 + k * tick / self.speedup - time.monotonic()
                if end is not None and t > end:
                    break
                if wait > 0 and self._stop.wait(wait):
                    break
                self.sim_time_s = t
                data = self.engine.step(t)
                if data:
                    self._endpoint.write(data)
                    self.bytes_sent += len(data)
                k += 1
        finally:
            if self._thread is None:
                self._endpoint.close()

    def start(self) -> UwbConsole:
        if self._thread is not None:
            raise RuntimeError("console already started")
        self._thread = threading.Thread(target=self.run, name="uwb-console", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving and close the pty or port (readers see the device disappear)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._endpoint.close()

    def __enter__(self) -> UwbConsole:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ----- standalone: static base stations and walking tags from a scenario ----------------------
class TagWalk:
    """A tag walking its scenario path at constant speed (closing the loop if ``loop``)."""

    def __init__(self, path: Sequence[tuple[float, float]], speed_m_s: float, loop: bool) -> None:
        pts = np.asarray(path, dtype=float).reshape(-1, 2)
        if loop and len(pts) > 1:
            pts = np.vstack([pts, pts[:1]])
        self.points = pts
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self.cumulative = np.concatenate([[0.0], np.cumsum(seg)])
        self.speed = speed_m_s
        self.loop = loop

    def position(self, t: float) -> tuple[float, float]:
        total = self.cumulative[-1]
        if total <= 0.0 or self.speed <= 0.0:
            return float(self.points[0, 0]), float(self.points[0, 1])
        s = self.speed * max(t, 0.0)
        s = s % total if self.loop else min(s, total)
        x = np.interp(s, self.cumulative, self.points[:, 0])
        y = np.interp(s, self.cumulative, self.points[:, 1])
        return float(x), float(y)


def scenario_base_stations(world: object) -> list[tuple[float, float]]:
    """Static base stations for a standalone console: three in the start box (where the
    first three land), one inside each corner of the floor outline, all on free floor."""
    spec = world.spec  # type: ignore[attr-defined]
    (x0, y0), (x1, y1) = spec.start_box.min, spec.start_box.max
    inset = 0.5
    candidates = [(x0 + inset, y0 + inset), (x1 - inset, y0 + inset), (x0 + inset, y1 - inset)]
    area = np.asarray(spec.area, dtype=float)
    centroid = area.mean(axis=0)
    for corner in area:
        direction = centroid - corner
        candidates.append(tuple(corner + direction / np.linalg.norm(direction) * 1.0))
    chosen: list[tuple[float, float]] = []
    for c in candidates:
        if world.is_free(np.asarray(c)) and all(math.dist(c, p) > 1.0 for p in chosen):  # type: ignore[attr-defined]
            chosen.append((float(c[0]), float(c[1])))
    return chosen


class ScenarioNodes:
    """A :data:`NodeProvider` for a scenario: static base stations (ids 1…) and its tags."""

    def __init__(self, world: object, base_stations: Sequence[tuple[float, float]]) -> None:
        self.base = {
            k + 1: NodeState(Role.ANCHOR, (x, y, BASE_HEIGHT_M))
            for k, (x, y) in enumerate(base_stations)
        }
        self.tags = {
            tag.node_id: TagWalk(tag.path, tag.speed_m_s, tag.loop)
            for tag in world.spec.tags  # type: ignore[attr-defined]
        }
        clash = set(self.base) & set(self.tags)
        if clash:
            raise ValueError(f"tag node ids {sorted(clash)} clash with base-station ids")

    def __call__(self, t: float) -> dict[int, NodeState]:
        states = dict(self.base)
        for nid, walk in self.tags.items():
            states[nid] = NodeState(Role.TAG, (*walk.position(t), TAG_HEIGHT_M))
        return states


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_vehicle.uwb_console",
        description="Serve a simulated LinkTrack console (NLink frames) for a scenario.",
    )
    parser.add_argument("--scenario", default="small", help="bundled name or scenario file")
    parser.add_argument("--serve", default="pty", help="'pty' or 'tcp:PORT' (0: any free port)")
    parser.add_argument("--link", help="also name the pty by this symlink (pty only)")
    parser.add_argument("--rate", type=float, default=20.0, help="tag report rate, Hz")
    parser.add_argument("--base-rate", type=float, default=5.0, help="base-station rate, Hz")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulated s per wall s")
    parser.add_argument("--duration", type=float, help="stop after this much simulated time, s")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--ideal", action="store_true", help="ideal UWB model (docs/error_model.md)"
    )
    args = parser.parse_args(argv)

    from sim_vehicle.uwb_model import UwbErrorModel
    from sim_vehicle.world import ScenarioError, load_world

    try:
        world = load_world(args.scenario)
        model = UwbErrorModel.for_world(world, ideal=args.ideal or None)
        nodes = ScenarioNodes(world, scenario_base_stations(world))
        engine = ConsoleEngine(
            world, nodes, model, tag_rate_hz=args.rate, base_rate_hz=args.base_rate,
            seed=args.seed,
        )  # fmt: skip
        console = UwbConsole(engine, args.serve, speedup=args.speedup, link=args.link)
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"uwb_console: {exc}", file=sys.stderr)
        return 1
    print(
        f"uwb_console: {len(nodes.base)} base stations, {len(nodes.tags)} tags, "
        f"serving nlink at {console.serve_url}",
        flush=True,
    )
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # clean exit: unlink the symlink
    try:
        console.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        console.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
