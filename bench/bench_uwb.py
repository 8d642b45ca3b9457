"""UWB driver figures: NLink decode throughput against bare struct.unpack, range-filter rates.

Decode: a stream of NodeFrame2 frames with 20 nodes each, fed in 4 KiB chunks (as a serial
read returns them) to :class:`~uwb_driver.protocols.nlink.NlinkDecoder`, which finds each
frame, checks its length and checksum and builds frame objects. The baseline is a bare loop
that already knows where every frame starts and only ``struct.unpack``s and scales the same
fields into tuples. The ratio (target ≥ 0.3) is measured in the same run.

Filter: updates per second of :class:`~uwb_driver.ekf.RangeFilter` and, for scale, of
filterpy's general ``KalmanFilter`` doing the same predict/update.

Console: CPU ms per simulated second of the simulated LinkTrack console's
:meth:`~sim_vehicle.uwb_console.ConsoleEngine.step` at the demo's settings on the 'paper' floor
(tags' NodeFrame3 at 20 Hz, vehicles' and base stations' NodeFrame2 at 2 Hz, every frame
ranging every other node through ``UwbErrorModel``), 78 and 250 nodes on free floor, three of
them tags, 60 of 78 moving a little at every step. Against the path it replaced, kept here
only: a ``RangeNode`` per range and the scalar encoders, on the numpy Cyrus–Beck
``MaterialMap``. The two are stepped in turn on the same walk and seed, so they share the
machine's load; the ratio is the figure (target ≥ 5), and the bytes must be the same.
"""

from __future__ import annotations

import math
import random
import time
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from sim_vehicle.uwb_console import (
    _GRAVITY,
    BASE_HEIGHT_M,
    MODULE_VOLTAGE_V,
    TAG_HEIGHT_M,
    ConsoleEngine,
    NodeState,
)
from sim_vehicle.uwb_model import CHORD_EPS_M, REACH_CACHE_POINTS, MaterialMap, UwbErrorModel
from sim_vehicle.world import load_world
from uwb_driver import NodeFrame, Pose, RangeFilter, RangeFilterBank, RangeNode, Role
from uwb_driver.protocols.nlink import NlinkDecoder, encode, encode_nodeframe2, encode_nodeframe3

FRAMES = 5000
NODES = 20
CHUNK = 4096
_HEAD2 = "<4xBBI3B" + "Hb" * 6 + "9x3f3f12x3h4f4xI10xHB"


def _best(fn: Callable[[], int], repeats: int = 5) -> float:
    """Best rate (items/s) of ``fn`` over ``repeats`` runs; fn returns the item count."""
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        n = fn()
        best = max(best, n / (time.perf_counter() - start))
    return best


def _stream(kind: str) -> tuple[bytes, list[int]]:
    rng = random.Random(0)
    frames = []
    for k in range(FRAMES):
        nodes = tuple(
            RangeNode(i, Role.ANCHOR, rng.uniform(0.5, 40.0), -80.5, -78.0, 1000 * k)
            for i in range(NODES)
        )
        pose = Pose((1.0, 2.0, 0.5), (0.1, 0.1, 0.2), (0.3, 0.0, 0.0), (0.0, 0.1, 1.5),
                    (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.1), (0.0, 0.0, 9.8))  # fmt: skip
        frames.append(encode(NodeFrame("nlink", kind, Role.TAG, 7, nodes, 1000 * k, k, 5.0, pose)))
    offsets = np.cumsum([0] + [len(f) for f in frames[:-1]]).tolist()
    return b"".join(frames), offsets


def bench_decode() -> dict[str, object]:
    import struct

    stream, offsets = _stream("nodeframe2")
    chunks = [stream[i : i + CHUNK] for i in range(0, len(stream), CHUNK)]

    def ours() -> int:
        decoder = NlinkDecoder()
        n = 0
        for chunk in chunks:
            n += len(decoder.feed(chunk, 0.0))
        assert n == FRAMES and not decoder.errors
        return n

    head = struct.Struct(_HEAD2)
    node = struct.Struct("<BBHbBBI2x")
    deg = 18000.0 / math.pi

    def bare() -> int:
        out = []
        view = memoryview(stream)
        for off in offsets:
            h = head.unpack_from(stream, off)
            pose = (
                (
                    (h[7] * 65536 + h[6]) / 1000.0,
                    (h[9] * 65536 + h[8]) / 1000.0,
                    (h[11] * 65536 + h[10]) / 1000.0,
                ),
                (h[3] / 100.0, h[4] / 100.0, h[5] / 100.0),
                (
                    (h[13] * 65536 + h[12]) / 10000.0,
                    (h[15] * 65536 + h[14]) / 10000.0,
                    (h[17] * 65536 + h[16]) / 10000.0,
                ),
                (h[24] / deg, h[25] / deg, h[26] / deg),
                h[27:31],
                h[18:21],
                h[21:24],
            )
            start = off + 119
            nodes = [
                (i, r, (hi * 65536 + lo) / 1000.0, fp / -2.0, rx / -2.0, st)
                for r, i, lo, hi, fp, rx, st in node.iter_unpack(view[start : start + 13 * h[33]])
            ]
            out.append((h[0], h[1], h[2], h[31], h[32] / 1000.0, pose, nodes))
        return len(out)

    ours_rate, bare_rate = _best(ours), _best(bare)
    stream3, _ = _stream("nodeframe3")
    chunks3 = [stream3[i : i + CHUNK] for i in range(0, len(stream3), CHUNK)]

    def ours3() -> int:
        decoder = NlinkDecoder()
        return sum(len(decoder.feed(c, 0.0)) for c in chunks3)

    return {
        "nodeframe2_20_nodes_decoder_frames_per_s": ours_rate,
        "nodeframe2_20_nodes_bare_struct_frames_per_s": bare_rate,
        "nodeframe2_decoder_vs_bare_struct_ratio (target >= 0.3)": ours_rate / bare_rate,
        "nodeframe2_20_nodes_decoder_MB_per_s": ours_rate * len(stream) / FRAMES / 1e6,
        "nodeframe3_20_nodes_decoder_frames_per_s": _best(ours3),
    }


def bench_filter() -> dict[str, object]:
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(0)
    n = 20000
    z = (10.0 + rng.normal(0.0, 0.1, n)).tolist()
    t = (np.arange(n) * 0.05).tolist()

    def ours() -> int:
        filt = RangeFilter()
        for ti, zi in zip(t, z, strict=True):
            filt.update(ti, zi)
        return n

    def filterpy_kf() -> int:
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.array([[10.0], [0.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[0.01]])
        F = np.array([[1.0, 0.05], [0.0, 1.0]])
        Q = Q_discrete_white_noise(dim=2, dt=0.05, var=16.0)
        m = n // 5
        for zi in z[:m]:
            kf.predict(F=F, Q=Q)
            kf.update(zi)
        return m

    frames = []
    for k in range(500):
        nodes = tuple(
            RangeNode(i, Role.ANCHOR, 5.0 + i + rng.normal(0.0, 0.1), -80.0, -78.0)
            for i in range(1, NODES + 1)
        )
        frames.append(NodeFrame("nlink", "nodeframe3", Role.TAG, 200, nodes, 50 * k))

    def bank() -> int:
        b = RangeFilterBank()
        for f in frames:
            b.update_frame(f)
        return len(frames) * NODES

    ours_rate, fp_rate = _best(ours), _best(filterpy_kf, repeats=3)
    return {
        "range_filter_updates_per_s": ours_rate,
        "filterpy_kalman_filter_updates_per_s": fp_rate,
        "range_filter_vs_filterpy_ratio": ours_rate / fp_rate,
        "filter_bank_ranges_per_s (20-node frames)": _best(bank),
    }


# ----- console: ConsoleEngine.step at the demo's settings, before and after -----------------
CONSOLE_WARMUP_S = 0.5  # simulated s before measuring: first sight, reach cache, numba load
TAG_RATE_HZ = 20.0  # the demo's: tags' NodeFrame3
BASE_RATE_HZ = 2.0  # vehicles' and base stations' NodeFrame2


def _steps(seconds: float) -> tuple[int, int]:
    """Warm-up and measured steps of a run of ``seconds`` (one step per tag period)."""
    return round(CONSOLE_WARMUP_S * TAG_RATE_HZ), round(seconds * TAG_RATE_HZ)


class _NumpyMaterialMap(MaterialMap):
    """MaterialMap as it was before the numba kernels (numpy Cyrus–Beck), for the baseline."""

    def __init__(self, *args: object) -> None:
        super().__init__(*args)
        self._reach_cache: OrderedDict[bytes, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    @staticmethod
    def _inside_fraction(a, b, planes, chunk: int = 16384) -> np.ndarray:
        normal, offset = planes
        out = np.zeros((len(a), len(normal)))
        if not len(normal):
            return out
        for i in range(0, len(a), chunk):
            p, d = a[i : i + chunk], b[i : i + chunk] - a[i : i + chunk]
            num = offset[None] - np.einsum("mi,psi->mps", p, normal)
            den = np.einsum("mi,psi->mps", d, normal)
            parallel = np.abs(den) <= 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                t = num / np.where(parallel, 1.0, den)
            t_in = np.where(~parallel & (den < 0), t, -np.inf).max(axis=-1)
            t_out = np.where(~parallel & (den > 0), t, np.inf).min(axis=-1)
            outside = (parallel & (num < 0)).any(axis=-1)
            frac = np.clip(np.minimum(t_out, 1.0) - np.maximum(t_in, 0.0), 0.0, None)
            out[i : i + chunk] = np.where(outside, 0.0, frac)
        return out

    def clear(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        length = np.linalg.norm(np.asarray(b, float) - np.asarray(a, float), axis=-1)
        return self.fractions(a, b).sum(axis=1) * length.reshape(-1) <= CHORD_EPS_M

    def fractions(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=float).reshape(-1, 2)
        b = np.asarray(b, dtype=float).reshape(-1, 2)
        out = self._inside_fraction(a, b, self._obstacle) @ self._owner
        inside_floor = self._inside_fraction(a, b, self._floor).sum(axis=1)
        out[:, -1] = np.clip(1.0 - inside_floor, 0.0, 1.0)
        return out

    def _reach(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rows = [self._reach_cache.get(p.tobytes()) for p in points]
        missing = [i for i, r in enumerate(rows) if r is None]
        if missing:
            v = self.corners
            new = points[missing]
            p = np.repeat(new, len(v), axis=0)
            q = np.tile(v, (len(new), 1))
            dist = np.where(self.clear(p, q), np.linalg.norm(q - p, axis=1), np.inf)
            reach = dist.reshape(len(new), len(v))
            onward = np.empty_like(reach)
            for k in range(0, len(new), 256):
                onward[k : k + 256] = (self._corner_paths[None] + reach[k : k + 256, None]).min(-1)
            for i, r, o in zip(missing, reach, onward, strict=True):
                rows[i] = (r, o)
                self._reach_cache[points[i].tobytes()] = rows[i]
            while len(self._reach_cache) > REACH_CACHE_POINTS:
                self._reach_cache.popitem(last=False)
        return np.array([r for r, _ in rows]), np.array([o for _, o in rows])


class _PerRangeConsoleEngine(ConsoleEngine):
    """ConsoleEngine as it was: a RangeNode per range, the scalar encoders (the baseline)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self._due: dict[int, float] = {}
        self._last_pos: dict[int, tuple[float, np.ndarray]] = {}

    def frames(self, t: float) -> list[NodeFrame]:
        states = self.nodes(t)
        ids = sorted(states)
        pos = np.array([states[n].position_m for n in ids], dtype=float)
        if pos.shape != (len(ids), 3) or not np.isfinite(pos).all():
            raise ValueError(
                f"UWB console: node positions must be finite (x, y, z) in m, got {pos.tolist()}"
            )
        due = []
        for nid in ids:
            period = self.period_s(states[nid].role)
            next_due = self._due.get(nid)
            if next_due is None:
                next_due = t + (nid * 0.6180339887 % 1.0) * period
            if next_due <= t + 1e-9:
                due.append(nid)
                next_due = max(next_due + period, t + 1e-9)
            self._due[nid] = next_due
        if not due:
            return []
        index = {n: k for k, n in enumerate(ids)}
        pairs = [(index[a], k) for a in due for k in range(len(ids)) if k != index[a]]
        if pairs:
            ia, ib = np.array(pairs).T
            id_array = np.array(ids, dtype=np.int64)
            m = self.links.measure(
                self.world, id_array[ia], id_array[ib], pos[ia], pos[ib], t, self.rng
            )  # the channel model is shared: the bench compares the framing paths
            dis, fp, rx = (
                np.asarray(v, dtype=float) for v in (m.dis_m, m.fp_rssi_dbm, m.rx_rssi_dbm)
            )
        out = []
        cursor = 0
        time_ms = round(t * 1000.0)
        for a in due:
            ka = index[a]
            ranges = []
            for kb in range(len(ids)):
                if kb == ka:
                    continue
                if math.isfinite(dis[cursor]):
                    b = ids[kb]
                    ranges.append(
                        RangeNode(b, states[b].role, float(dis[cursor]), float(fp[cursor]),
                                  float(rx[cursor]), time_ms)
                    )  # fmt: skip
                cursor += 1
            out.append(self._old_frame(t, time_ms, a, states[a], pos[ka], tuple(ranges)))
        return out

    def _old_frame(
        self, t: float, time_ms: int, nid: int, state: NodeState, pos: np.ndarray,
        ranges: tuple[RangeNode, ...],
    ) -> NodeFrame:  # fmt: skip
        if state.role == Role.TAG:
            return NodeFrame(
                "nlink", "nodeframe3", state.role, nid, ranges, time_ms, time_ms, MODULE_VOLTAGE_V
            )
        last = self._last_pos.get(nid)
        self._last_pos[nid] = (t, pos.copy())
        vel = (0.0, 0.0, 0.0)
        if last is not None and t > last[0]:
            vel = tuple(float(v) for v in (pos - last[1]) / (t - last[0]))
        pose = Pose(
            tuple(float(v) for v in pos), (0.0, 0.0, 0.0), vel, (0.0, 0.0, 0.0),
            (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), _GRAVITY,
        )  # fmt: skip
        return NodeFrame(
            "nlink", "nodeframe2", state.role, nid, ranges, time_ms, time_ms, MODULE_VOLTAGE_V, pose
        )

    def step(self, t: float) -> bytes:
        return b"".join(
            encode_nodeframe3(f) if f.kind == "nodeframe3" else encode_nodeframe2(f)
            for f in self.frames(t)
        )


class _Swarm:
    """``count`` UWB nodes on free floor: 3 tags and the vehicles; the first ``moving`` (tags
    included) step up to 3.5 cm at each call (a seeded walk kept on free floor, computed up
    front for ``calls`` calls), the rest are landed base stations."""

    def __init__(self, world: object, count: int, moving: int, calls: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        x0, y0, x1, y1 = world.bounds
        pts = np.zeros((0, 2))
        while len(pts) < count:
            c = rng.uniform((x0, y0), (x1, y1), (4 * count, 2))
            pts = np.vstack([pts, c[world.is_free(c)]])
        xy = pts[:count]
        self.walk = []
        for _ in range(calls):
            moved = xy[:moving] + rng.uniform(-0.035, 0.035, (moving, 2))
            xy = xy.copy()
            xy[:moving] = np.where(world.is_free(moved)[:, None], moved, xy[:moving])
            self.walk.append(xy.tolist())
        self.roles = [
            Role.TAG if k < 3 else Role.NODE if k < moving else Role.ANCHOR for k in range(count)
        ]
        self.heights = [TAG_HEIGHT_M if r == Role.TAG else BASE_HEIGHT_M for r in self.roles]
        self.calls = 0

    def __call__(self, t: float) -> dict[int, NodeState]:
        xy = self.walk[self.calls]
        self.calls += 1
        return {
            k + 1: NodeState(role, (x, y, z))
            for k, (role, (x, y), z) in enumerate(zip(self.roles, xy, self.heights, strict=True))
        }


def bench_console(count: int = 78, seconds: float = 2.0) -> dict[str, object]:
    """CPU ms per simulated second of ``ConsoleEngine.step`` at ``count`` nodes on 'paper', the
    per-range path (before) and the array path, on the same node walk and seed.

    The two engines are stepped in turn, tick by tick, each step timed on its own (process CPU
    time), so a change of load on the shared machine falls on both; the bytes of every step are
    compared.
    """
    warm, steps = _steps(seconds)
    engines = {}
    for name, engine_cls, map_cls in (
        ("per_range", _PerRangeConsoleEngine, _NumpyMaterialMap),
        ("arrays", ConsoleEngine, MaterialMap),
    ):
        world = load_world("paper")  # a world of its own, so each path has its own map
        MaterialMap._cache[world] = map_cls(world.area, world.obstacles)
        model = UwbErrorModel.for_world(world)
        nodes = _Swarm(world, count, round(count * 60 / 78), warm + steps)
        engines[name] = engine_cls(
            world, nodes, model, tag_rate_hz=TAG_RATE_HZ, base_rate_hz=BASE_RATE_HZ, seed=1
        )
    cpu = dict.fromkeys(engines, 0.0)
    same = True
    for k in range(warm + steps):
        t = k / TAG_RATE_HZ
        out = []
        for name, engine in engines.items():
            start = time.process_time()
            out.append(engine.step(t))
            if k >= warm:
                cpu[name] += time.process_time() - start
        same &= out[0] == out[1]
    per_s = {name: c * 1000.0 / seconds for name, c in cpu.items()}
    key = f"console_{count}_nodes"
    return {
        f"{key}_per_range_cpu_ms_per_sim_s": per_s["per_range"],
        f"{key}_arrays_cpu_ms_per_sim_s": per_s["arrays"],
        f"{key}_speedup (target >= 5)": per_s["per_range"] / per_s["arrays"],
        f"{key}_same_bytes": same,
    }


def run() -> dict[str, object]:
    return {
        **bench_decode(), **bench_filter(), **bench_console(78, 2.0), **bench_console(250, 1.0),
    }  # fmt: skip
