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
        self.first = np.cumsum(counts) - counts  # each frame's first range

    def name(self, field: str, per_range: bool, row: int) -> str:
        if per_range:
            f = int(np.searchsorted(self.first + self.counts, row, side="right"))
            return f"frames[{f}].nodes[{row - int(self.first[f])}].{field}"
        return f"frames[{row}].{field}"

    def fail(
        self, field: str, per_range: bool, values: np.ndarray, bad: np.ndarray, message: str,
        width: int = 0,
    ) -> EncodeError:  # fmt: skip
        """The error for the first flagged entry. Values and flags may be given once for every
        frame (a scalar or one row): they are broadcast to the field's (rows, width) here."""
        rows = self.ranges if per_range else self.frames
        values = np.broadcast_to(values, (rows, width) if width else (rows,))
        bad = np.broadcast_to(bad, values.shape)
        flat = int(np.argmax(bad.reshape(-1)))
        row = flat // max(1, bad.size // rows)
        value = values.reshape(-1)[flat]
        kind = values.dtype.kind
        value = float(value) if kind == "f" else int(value) if kind in "iub" else value
        name = self.name(field, per_range, row)
        return EncodeError(message.format(name=name, value=value))


# Checks and conversions, each on the values as given (one for every frame, or one per row):
# a value given once is checked once, and numpy broadcasts it as it is stored.
def _q_many(
    values: object, scale: float, lo: int, hi: int, field: str, batch: _Batch,
    per_range: bool = False, width: int = 0,
) -> np.ndarray:  # fmt: skip
    """:func:`_q` of every entry: wire units (as floats holding integers)."""
    values = np.asarray(values, dtype=float)
    raw = np.rint(values * scale)
    ok = (raw >= lo) & (raw <= hi)  # False for NaN and ±inf too
    if not ok.all():
        bad = np.broadcast_to(~ok, raw.shape)
        first = np.broadcast_to(values, raw.shape)[bad].reshape(-1)[0]
        if not math.isfinite(first):
            message = "NLink field {name} is {value}, which the wire format cannot carry"
        else:
            message = (
                f"NLink field {{name}} = {{value}} is outside [{lo / scale:g}, {hi / scale:g}]"
            )
        raise batch.fail(field, per_range, values, bad, message, width)
    return raw


def _i24_many(
    values: object, scale: float, field: str, batch: _Batch, per_range: bool = False,
    width: int = 0,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    raw = _q_many(values, scale, -(1 << 23), (1 << 23) - 1, field, batch, per_range, width)
    raw = raw.astype(np.int64)
    return raw & 0xFFFF, raw >> 16


def _rssi_many(dbm: object, field: str, batch: _Batch) -> np.ndarray:
    """:func:`_rssi` of every range: the byte −2·dBm, rounded and clamped to 0…255."""
    dbm = np.asarray(dbm, dtype=float)
    finite = np.isfinite(dbm)
    if not finite.all():
        message = "NLink field {name} is {value}, which the wire format cannot carry"
        raise batch.fail(field, True, dbm, ~finite, message)
    return np.clip(np.rint(dbm * _RSSI), 0, 255)


def _codes(values: object, field: str, batch: _Batch, per_range: bool = False) -> np.ndarray:
    """Role and id codes: integers 0…255 (what the scalar encoders' struct "B" takes)."""
    arr = np.asarray(values)
    if not arr.size:
        return arr.astype(np.int64)
    if arr.dtype.kind not in "iu":
        message = "NLink field {name} = {value} is not an integer code"
        raise batch.fail(field, per_range, arr, np.ones(arr.shape, bool), message)
    if arr.min() < 0 or arr.max() > 255:
        message = "NLink field {name} = {value} is outside [0, 255]"
        raise batch.fail(field, per_range, arr, (arr < 0) | (arr > 255), message)
    return arr


def _u32_many(values: object, field: str, batch: _Batch, per_range: bool = False) -> np.ndarray:
    """:func:`_u32` of every entry: integer ms, wrapped at 2³²."""
    arr = np.asarray(values)
    if not arr.size:
        return arr.astype(np.int64)
    if arr.dtype.kind not in "iu":
        message = "NLink field {name} = {value} is not integer ms"
        raise batch.fail(field, per_range, arr, np.ones(arr.shape, bool), message)
    return arr.astype(np.int64) % (1 << 32)


def _float32_many(values: object, field: str, batch: _Batch, width: int) -> np.ndarray:
    """float32 of every entry, rounded as struct "f" rounds; a finite value too large for a
    float32 is refused (where struct raises OverflowError)."""
    values = np.asarray(values, dtype=float)
    with np.errstate(over="ignore"):
        out = values.astype(np.float32)
    bad = np.isinf(out) & np.isfinite(values)
    if bad.any():
        message = "NLink field {name} = {value} overflows float32"
        raise batch.fail(field, False, values, bad, message, width)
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
    dis = nodes["dis"]
    dis["lo"], dis["hi"] = _i24_many(dis_m, _MM, "dis_m", batch, True)
    nodes["fp_rssi"] = _rssi_many(fp_rssi_dbm, "fp_rssi_dbm", batch)
    nodes["rx_rssi"] = _rssi_many(rx_rssi_dbm, "rx_rssi_dbm", batch)
    return nodes


def _lay_out(mark: int, head: np.ndarray, nodes: np.ndarray, batch: _Batch) -> list[bytes]:
    """The frames' bytes: head (with the prefix), node records, checksum (the sum, mod 256,
    of every byte before it)."""
    counts = batch.counts
    hs, ns = head.dtype.itemsize, nodes.dtype.itemsize
    head["header"], head["mark"], head["count"] = HEADER, mark, counts
    head["length"] = hs + ns * counts + 1
    head_sum = head.view(np.uint8).reshape(-1, hs).sum(axis=1, dtype=np.int64)
    node_sum = np.zeros(batch.ranges + 1, dtype=np.int64)
    np.cumsum(nodes.view(np.uint8).reshape(-1, ns).sum(axis=1, dtype=np.int64), out=node_sum[1:])
    ends = (batch.first + counts).tolist()
    firsts = batch.first.tolist()
    checksum = ((head_sum + node_sum[ends] - node_sum[firsts]) & 0xFF).tolist()
    head_bytes, node_bytes = head.tobytes(), nodes.tobytes()
    return [
        b"".join((head_bytes[f * hs : (f + 1) * hs], node_bytes[a * ns : e * ns], bytes((c,))))
        for f, (a, e, c) in enumerate(zip(firsts, ends, checksum, strict=True))
    ]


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
    if not batch.frames:
        return []
    head = np.zeros(batch.frames, dtype=HEAD3_DTYPE)
    head["role"] = _codes(role, "role", batch)
    head["id"] = _codes(id, "id", batch)
    head["local_time"] = _u32_many(local_time_ms, "local_time_ms", batch)
    head["system_time"] = _u32_many(system_time_ms, "system_time_ms", batch)
    head["voltage"] = _q_many(voltage_v, _MM, 0, 0xFFFF, "voltage_v", batch)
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
    if not batch.frames:
        return []
    head = np.zeros(batch.frames, dtype=HEAD2_DTYPE)
    head["role"] = _codes(role, "role", batch)
    head["id"] = _codes(id, "id", batch)
    system = _u32_many(system_time_ms, "system_time_ms", batch)
    head["system_time"] = system
    head["local_time"] = _u32_many(local_time_ms, "local_time_ms", batch)
    head["eop"] = _q_many(precision_m, _CM, 0, 255, "pose.precision_m", batch, width=3)
    for key, values, scale, field in (
        ("pos", position_m, _MM, "pose.position_m"),
        ("vel", velocity_m_s, _VEL, "pose.velocity_m_s"),
    ):
        part = head[key]
        part["lo"], part["hi"] = _i24_many(values, scale, field, batch, width=3)
    head["gyro"] = _float32_many(gyro_rad_s, "pose.gyro_rad_s", batch, 3)
    head["acc"] = _float32_many(acc_m_s2, "pose.acc_m_s2", batch, 3)
    head["quaternion"] = _float32_many(quaternion, "pose.quaternion", batch, 4)
    head["angle"] = _q_many(angle_rad, _CENTIDEG, -32768, 32767, "pose.angle_rad", batch, width=3)
    head["voltage"] = _q_many(voltage_v, _MM, 0, 0xFFFF, "voltage_v", batch)
    nodes = _ranges(NODE2_DTYPE, batch, node_role, node_id, dis_m, fp_rssi_dbm, rx_rssi_dbm)
    if node_system_time_ms is None:
        nodes["system_time"] = np.repeat(np.broadcast_to(system, (batch.frames,)), batch.counts)
    else:
        nodes["system_time"] = _u32_many(node_system_time_ms, "system_time_ms", batch, True)
    return _lay_out(MARK_NODEFRAME2, head, nodes, batch)


__all__ = [
    "HEAD2_DTYPE", "HEAD3_DTYPE", "NODE2_DTYPE", "NODE3_DTYPE", "encode_nodeframe2_batch",
    "encode_nodeframe3_batch",
]  # fmt: skip
