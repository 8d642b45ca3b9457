"""Batch NLink encoders: many NodeFrame2/NodeFrame3 frames at once, from numpy arrays.

Import them from :mod:`uwb_driver.protocols.nlink` (which loads this module, and numpy, only
when they are asked for). Frame f of a batch is, byte for byte, what the scalar encoder
(:func:`~uwb_driver.protocols.nlink.encode_nodeframe2`/``3``) writes for the same values: the
same layouts as its ``struct`` formats, as packed little-endian structured dtypes (the gaps are
the reserved bytes, left zero), the same rounding (``round`` and ``np.rint`` both round half to
even), the same RSSI clamp and the same checks, raised as :class:`EncodeError` naming the field
with its frame: ``frames[f].voltage_v``, ``frames[f].nodes[k].dis_m``.
"""

from __future__ import annotations

import math

import numpy as np

from uwb_driver.errors import EncodeError
from uwb_driver.protocols.nlink import (
    _CENTIDEG,
    _CM,
    _MM,
    _RSSI,
    _VEL,
    HEADER,
    MARK_NODEFRAME2,
    MARK_NODEFRAME3,
)


# The byte layouts of nlink's _HEAD3/_NODE3/_HEAD2/_NODE2, the heads with the 4-byte prefix.
def _packed(fields: list[tuple[str, object, int]], itemsize: int) -> np.dtype:
    names, formats, offsets = (list(c) for c in zip(*fields, strict=True))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})


_I24 = np.dtype([("lo", "<u2"), ("hi", "i1")])  # struct "Hb": low 16 bits, signed high byte
_PREFIX_FIELDS = [("header", "u1", 0), ("mark", "u1", 1), ("length", "<u2", 2)]
HEAD3_DTYPE = _packed(
    [*_PREFIX_FIELDS, ("role", "u1", 4), ("id", "u1", 5), ("local_time", "<u4", 6),
     ("system_time", "<u4", 10), ("voltage", "<u2", 18), ("count", "u1", 20)],
    21,
)  # fmt: skip
NODE3_DTYPE = _packed(
    [("role", "u1", 0), ("id", "u1", 1), ("dis", _I24, 2), ("fp_rssi", "u1", 5),
     ("rx_rssi", "u1", 6)],
    7,
)  # fmt: skip
HEAD2_DTYPE = _packed(
    [*_PREFIX_FIELDS, ("role", "u1", 4), ("id", "u1", 5), ("system_time", "<u4", 6),
     ("eop", ("u1", (3,)), 10), ("pos", (_I24, (3,)), 13), ("vel", (_I24, (3,)), 22),
     ("gyro", ("<f4", (3,)), 40), ("acc", ("<f4", (3,)), 52), ("angle", ("<i2", (3,)), 76),
     ("quaternion", ("<f4", (4,)), 82), ("local_time", "<u4", 102), ("voltage", "<u2", 116),
     ("count", "u1", 118)],
    119,
)  # fmt: skip
NODE2_DTYPE = _packed(
    [("role", "u1", 0), ("id", "u1", 1), ("dis", _I24, 2), ("fp_rssi", "u1", 5),
     ("rx_rssi", "u1", 6), ("system_time", "<u4", 7)],
    13,
)  # fmt: skip


class _Batch:
    """Where the entries of one batch are, to name a bad one as the scalar encoders do, with
    its frame first: ``frames[f].voltage_v``, ``frames[f].nodes[k].dis_m``."""

    def __init__(self, counts: np.ndarray) -> None:
        self.counts = counts
        self.frames = len(counts)
        self.ranges = int(counts.sum())
        self._frame_of = np.repeat(np.arange(self.frames), counts)
        self._first = np.cumsum(counts) - counts

    def name(self, field: str, per_range: bool, row: int) -> str:
        if per_range:
            f = int(self._frame_of[row])
            return f"frames[{f}].nodes[{row - int(self._first[f])}].{field}"
        return f"frames[{row}].{field}"

    def rows(self, per_range: bool) -> int:
        return self.ranges if per_range else self.frames


def _first_bad(values: np.ndarray, bad: np.ndarray) -> tuple[int, float]:
    """Row and value of the first flagged entry of an (rows, ...) array."""
    flat = int(np.argmax(bad.reshape(-1)))
    return flat // max(1, bad.size // len(bad)), float(values.reshape(-1)[flat])


def _floats(values: object, batch: _Batch, per_range: bool, width: int = 0) -> np.ndarray:
    shape = (batch.rows(per_range), width) if width else (batch.rows(per_range),)
    return np.broadcast_to(np.asarray(values, dtype=float), shape)


def _q_many(
    values: np.ndarray, scale: float, lo: int, hi: int, field: str, batch: _Batch,
    per_range: bool = False,
) -> np.ndarray:  # fmt: skip
    """:func:`_q` of every entry, as int64 wire units."""
    finite = np.isfinite(values)
    raw = np.rint(np.where(finite, values, 0.0) * scale)
    bad = ~finite | (raw < lo) | (raw > hi)
    if bad.any():
        row, value = _first_bad(values, bad)
        name = batch.name(field, per_range, row)
        if not math.isfinite(value):
            raise EncodeError(f"NLink field {name} is {value}, which the wire format cannot carry")
        raise EncodeError(
            f"NLink field {name} = {value} is outside [{lo / scale:g}, {hi / scale:g}]"
        )
    return raw.astype(np.int64)


def _i24_many(
    values: np.ndarray, scale: float, field: str, batch: _Batch, per_range: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    raw = _q_many(values, scale, -(1 << 23), (1 << 23) - 1, field, batch, per_range)
    return raw & 0xFFFF, raw >> 16


def _rssi_many(dbm: np.ndarray, field: str, batch: _Batch) -> np.ndarray:
    """:func:`_rssi` of every range: the byte −2·dBm, rounded and clamped to 0…255."""
    finite = np.isfinite(dbm)
    if not finite.all():
        row, value = _first_bad(dbm, ~finite)
        raise EncodeError(
            f"NLink field {batch.name(field, True, row)} is {value}, "
            "which the wire format cannot carry"
        )
    return np.clip(np.rint(dbm * _RSSI), 0, 255)


def _codes(values: object, field: str, batch: _Batch, per_range: bool = False) -> np.ndarray:
    """Role and id codes: integers 0…255 (what the scalar encoders' struct "B" takes)."""
    arr = np.broadcast_to(np.asarray(values), (batch.rows(per_range),))
    if arr.dtype.kind not in "iu":
        if not arr.size:
            return arr.astype(np.int64)
        raise EncodeError(f"NLink field {batch.name(field, per_range, 0)} must be integer codes")
    bad = (arr < 0) | (arr > 255)
    if bad.any():
        row = int(np.argmax(bad))
        name = batch.name(field, per_range, row)
        raise EncodeError(f"NLink field {name} = {int(arr[row])} is outside [0, 255]")
    return arr


def _u32_many(values: object, field: str, batch: _Batch, per_range: bool = False) -> np.ndarray:
    """:func:`_u32` of every entry: integer ms, wrapped at 2³²."""
    arr = np.broadcast_to(np.asarray(values), (batch.rows(per_range),))
    if arr.dtype.kind not in "iu":
        if not arr.size:
            return arr.astype(np.int64)
        raise EncodeError(f"NLink field {batch.name(field, per_range, 0)} must be integer ms")
    return arr.astype(np.int64) % (1 << 32)


def _float32_many(values: np.ndarray, field: str, batch: _Batch) -> np.ndarray:
    """float32 of every entry, rounded as struct "f" rounds; a finite value too large for a
    float32 is refused (where struct raises OverflowError)."""
    with np.errstate(over="ignore"):
        out = values.astype(np.float32)
    bad = np.isinf(out) & np.isfinite(values)
    if bad.any():
        row, value = _first_bad(values, bad)
        raise EncodeError(
            f"NLink field {batch.name(field, False, row)} = {value} overflows float32"
        )
    return out


def _batch(counts: object) -> _Batch:
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    if counts.size and counts.min() < 0:
        raise ValueError(f"NLink batch: negative node count {int(counts.min())}")
    big = np.flatnonzero(counts > 255)
    if big.size:
        raise EncodeError(
            f"NLink frame holds at most 255 nodes, got {int(counts[big[0]])} (frames[{big[0]}])"
        )
    return _Batch(counts)


def _ranges(
    dtype: np.dtype, batch: _Batch, node_role: object, node_id: object, dis_m: object,
    fp_rssi_dbm: object, rx_rssi_dbm: object,
) -> np.ndarray:  # fmt: skip
    nodes = np.zeros(batch.ranges, dtype=dtype)
    nodes["role"] = _codes(node_role, "role", batch, True)
    nodes["id"] = _codes(node_id, "id", batch, True)
    dis = _floats(dis_m, batch, True)
    nodes["dis"]["lo"], nodes["dis"]["hi"] = _i24_many(dis, _MM, "dis_m", batch, True)
    for key, values, field in (
        ("fp_rssi", fp_rssi_dbm, "fp_rssi_dbm"),
        ("rx_rssi", rx_rssi_dbm, "rx_rssi_dbm"),
    ):
        nodes[key] = _rssi_many(_floats(values, batch, True), field, batch)
    return nodes


def _lay_out(mark: int, head: np.ndarray, nodes: np.ndarray, batch: _Batch) -> list[bytes]:
    """The frames' bytes: prefix, head, node records, checksum (the sum of the bytes before)."""
    if not batch.frames:
        return []
    counts = batch.counts
    hs, ns = head.dtype.itemsize, nodes.dtype.itemsize
    sizes = hs + ns * counts + 1
    ends = np.cumsum(sizes)
    starts = ends - sizes
    head["header"], head["mark"], head["length"], head["count"] = HEADER, mark, sizes, counts
    buf = np.zeros(int(ends[-1]), dtype=np.uint8)
    buf[starts[:, None] + np.arange(hs)] = head.view(np.uint8).reshape(-1, hs)
    if batch.ranges:
        at = np.repeat(starts + hs - ns * (np.cumsum(counts) - counts), counts)
        at += ns * np.arange(batch.ranges)
        buf[at[:, None] + np.arange(ns)] = nodes.view(np.uint8).reshape(-1, ns)
    buf[ends - 1] = np.add.reduceat(buf, starts, dtype=np.uint64) & 0xFF  # last byte still 0
    data = buf.tobytes()
    return [data[s:e] for s, e in zip(starts.tolist(), ends.tolist(), strict=True)]


def encode_nodeframe3_batch(
    counts: object, role: object, id: object, system_time_ms: object, node_role: object,
    node_id: object, dis_m: object, fp_rssi_dbm: object, rx_rssi_dbm: object, *,
    local_time_ms: object = 0, voltage_v: object = 0.0,
) -> list[bytes]:  # fmt: skip
    """NodeFrame3 bytes of F frames at once: frame f's bytes are exactly what
    :func:`encode_nodeframe3` gives for it.

    ``counts`` (F,): how many ranges each frame holds. Per frame, (F,) or one value for all:
    ``role``, ``id`` (codes 0…255), ``system_time_ms``, ``local_time_ms`` (integer ms, wrapped
    at 2³²), ``voltage_v``. The ranges, (sum(counts),) each, frame after frame: ``node_role``,
    ``node_id``, ``dis_m``, ``fp_rssi_dbm``, ``rx_rssi_dbm``. A value the wire cannot carry
    raises :class:`EncodeError` naming the field and its frame (``frames[f].nodes[k].dis_m``);
    RSSI clamps to the byte as the scalar encoder's does. Role and id codes outside 0…255 raise
    :class:`EncodeError` too (the scalar encoder's ``struct`` raises ``struct.error``).
    """
    batch = _batch(counts)
    head = np.zeros(batch.frames, dtype=HEAD3_DTYPE)
    head["role"] = _codes(role, "role", batch)
    head["id"] = _codes(id, "id", batch)
    head["local_time"] = _u32_many(local_time_ms, "local_time_ms", batch)
    head["system_time"] = _u32_many(system_time_ms, "system_time_ms", batch)
    head["voltage"] = _q_many(_floats(voltage_v, batch, False), _MM, 0, 0xFFFF, "voltage_v", batch)
    nodes = _ranges(NODE3_DTYPE, batch, node_role, node_id, dis_m, fp_rssi_dbm, rx_rssi_dbm)
    return _lay_out(MARK_NODEFRAME3, head, nodes, batch)


def encode_nodeframe2_batch(
    counts: object, role: object, id: object, system_time_ms: object, position_m: object,
    node_role: object, node_id: object, dis_m: object, fp_rssi_dbm: object,
    rx_rssi_dbm: object, *, node_system_time_ms: object = None, local_time_ms: object = 0,
    voltage_v: object = 0.0, precision_m: object = 0.0, velocity_m_s: object = 0.0,
    angle_rad: object = 0.0, quaternion: object = (1.0, 0.0, 0.0, 0.0), gyro_rad_s: object = 0.0,
    acc_m_s2: object = 0.0,
) -> list[bytes]:  # fmt: skip
    """NodeFrame2 bytes of F frames at once: frame f's bytes are exactly what
    :func:`encode_nodeframe2` gives for it.

    As :func:`encode_nodeframe3_batch`, plus the pose head, per frame or one value for all:
    ``position_m``, ``precision_m``, ``velocity_m_s``, ``angle_rad``, ``gyro_rad_s``,
    ``acc_m_s2`` (F, 3) and ``quaternion`` (F, 4) (w, x, y, z). Each range's
    ``node_system_time_ms`` defaults to its frame's ``system_time_ms``. A finite gyro, acc or
    quaternion component too large for a float32 raises :class:`EncodeError` (the scalar
    encoder's ``struct`` raises OverflowError).
    """
    batch = _batch(counts)
    head = np.zeros(batch.frames, dtype=HEAD2_DTYPE)
    head["role"] = _codes(role, "role", batch)
    head["id"] = _codes(id, "id", batch)
    system = _u32_many(system_time_ms, "system_time_ms", batch)
    head["system_time"] = system
    head["local_time"] = _u32_many(local_time_ms, "local_time_ms", batch)
    eop = _floats(precision_m, batch, False, 3)
    head["eop"] = _q_many(eop, _CM, 0, 255, "pose.precision_m", batch)
    for key, values, scale, field in (
        ("pos", position_m, _MM, "pose.position_m"),
        ("vel", velocity_m_s, _VEL, "pose.velocity_m_s"),
    ):
        lo, hi = _i24_many(_floats(values, batch, False, 3), scale, field, batch)
        head[key]["lo"], head[key]["hi"] = lo, hi
    for key, values, width, field in (
        ("gyro", gyro_rad_s, 3, "pose.gyro_rad_s"),
        ("acc", acc_m_s2, 3, "pose.acc_m_s2"),
        ("quaternion", quaternion, 4, "pose.quaternion"),
    ):
        head[key] = _float32_many(_floats(values, batch, False, width), field, batch)
    angle = _floats(angle_rad, batch, False, 3)
    head["angle"] = _q_many(angle, _CENTIDEG, -32768, 32767, "pose.angle_rad", batch)
    head["voltage"] = _q_many(_floats(voltage_v, batch, False), _MM, 0, 0xFFFF, "voltage_v", batch)
    nodes = _ranges(NODE2_DTYPE, batch, node_role, node_id, dis_m, fp_rssi_dbm, rx_rssi_dbm)
    if node_system_time_ms is None:
        nodes["system_time"] = np.repeat(system, batch.counts)
    else:
        nodes["system_time"] = _u32_many(node_system_time_ms, "system_time_ms", batch, True)
    return _lay_out(MARK_NODEFRAME2, head, nodes, batch)


__all__ = [
    "HEAD2_DTYPE", "HEAD3_DTYPE", "NODE2_DTYPE", "NODE3_DTYPE", "encode_nodeframe2_batch",
    "encode_nodeframe3_batch",
]  # fmt: skip
