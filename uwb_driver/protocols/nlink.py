"""Nooploop LinkTrack NLink frames: NodeFrame2 (0x04) and NodeFrame3 (0x05), sans-IO.

Wire format (little-endian; layouts as in Nooploop's ``nlink_unpack``)::

    0x55 | mark u8 | length u16 (whole frame) | payload … | checksum u8

The checksum is the sum of every earlier byte, mod 256. ``int24`` fields are sign-extended;
distances and positions are mm, velocities 0.1 mm/s, RSSI bytes −2·dBm, eop (estimated
precision) cm, angles 0.01°, voltage mV.

NodeFrame3, 21 + 7·N + 1 bytes::

    4 role u8 | 5 id u8 | 6 local_time u32 | 10 system_time u32 (ms) | 14 reserved[4]
    18 voltage u16 | 20 N u8 | 21 N × (role u8, id u8, dis int24, fp_rssi u8, rx_rssi u8)

NodeFrame2, 119 + 13·N + 1 bytes::

    4 role u8 | 5 id u8 | 6 system_time u32 | 10 eop u8[3] | 13 pos int24[3] | 22 vel int24[3]
    31 reserved[9] | 40 gyro f32[3] | 52 acc f32[3] | 64 reserved[12] | 76 angle i16[3]
    82 quaternion f32[4] (w, x, y, z) | 98 reserved[4] | 102 local_time u32 | 106 reserved[10]
    116 voltage u16 | 118 N u8
    119 N × (role u8, id u8, dis int24, fp_rssi u8, rx_rssi u8, system_time u32, reserved[2])

``nlink_unpack`` passes gyro and acc floats through unscaled; the LinkTrack manual gives them
in rad/s and m/s², which is what :class:`~uwb_driver.frame.Pose` holds. Angles are converted to
rad. Other LinkTrack frames (AnchorFrame0, TagFrame0, NodeFrame0/1/4–6) are not decoded: their
function marks count as ``unknown_mark`` and the decoder resynchronises past them.

Resynchronisation: after garbage, an unknown mark, a length that does not fit the mark's
layout (checked against the node count as soon as that byte has arrived, so a corrupt length
never stalls the stream), or a bad checksum, the decoder drops bytes up to the next 0x55 after
the rejected one and goes on. Error kinds: ``garbage`` (one per run of bytes before a 0x55),
``unknown_mark``, ``bad_length``, ``bad_checksum``.

Encoding: :func:`encode_nodeframe2`/:func:`encode_nodeframe3` write one frame;
``encode_nodeframe2_batch``/``encode_nodeframe3_batch`` write many at once from numpy arrays
(the same bytes; they live in ``_nlink_batch`` and load numpy only when first asked for).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from uwb_driver.codec import Decoder, Protocol
from uwb_driver.errors import EncodeError
from uwb_driver.frame import NodeFrame, Pose, RangeNode, Role, role_of

HEADER = 0x55
MARK_NODEFRAME2 = 0x04
MARK_NODEFRAME3 = 0x05
DEFAULT_BAUDRATE = 921600

_HEAD3 = struct.Struct("<4xBBII4xHB")
_NODE3 = struct.Struct("<BBHbBB")
_HEAD2 = struct.Struct("<4xBBI3B" + "Hb" * 6 + "9x3f3f12x3h4f4xI10xHB")
_NODE2 = struct.Struct("<BBHbBBI2x")
_PREFIX = struct.Struct("<BBH")

# Wire units per SI unit: the decoder divides by these (exactly as nlink_unpack does).
_MM = 1000.0
_VEL = 10000.0
_CM = 100.0
_RSSI = -2.0
_CENTIDEG = 18000.0 / math.pi
_ROLE = tuple(role_of(code) for code in range(256))
_new_node = tuple.__new__


@dataclass(frozen=True)
class _Layout:
    """Where a frame type keeps its node count, and how big its parts are."""

    kind: str
    head_size: int  # bytes before the first node record; the count is the head's last byte
    node_size: int
    decode: Callable[[bytes, int, float], NodeFrame]

    def fits(self, length: int) -> bool:
        body = length - self.head_size - 1
        return 0 <= body <= 255 * self.node_size and body % self.node_size == 0


def _int24(lo: int, hi: int) -> int:
    return hi * 65536 + lo


def _decode3(frame: bytes, count: int, rx_time: float) -> NodeFrame:
    role, nid, local_time, system_time, voltage, _ = _HEAD3.unpack_from(frame)
    nodes = tuple(
        [
            _new_node(
                RangeNode,
                (i, _ROLE[r], (hi * 65536 + lo) / _MM, fp / _RSSI, rx / _RSSI, None, None),
            )
            for r, i, lo, hi, fp, rx in _NODE3.iter_unpack(frame[21 : 21 + 7 * count])
        ]
    )
    return NodeFrame(
        "nlink", "nodeframe3", _ROLE[role], nid, nodes, system_time, local_time,
        voltage / _MM, None, rx_time,
    )  # fmt: skip


def _decode2(frame: bytes, count: int, rx_time: float) -> NodeFrame:
    h = _HEAD2.unpack_from(frame)
    pose = Pose(
        (_int24(h[6], h[7]) / _MM, _int24(h[8], h[9]) / _MM, _int24(h[10], h[11]) / _MM),
        (h[3] / _CM, h[4] / _CM, h[5] / _CM),
        (_int24(h[12], h[13]) / _VEL, _int24(h[14], h[15]) / _VEL, _int24(h[16], h[17]) / _VEL),
        (h[24] / _CENTIDEG, h[25] / _CENTIDEG, h[26] / _CENTIDEG),
        h[27:31],
        h[18:21],
        h[21:24],
    )
    nodes = tuple(
        [
            _new_node(
                RangeNode,
                (i, _ROLE[r], (hi * 65536 + lo) / _MM, fp / _RSSI, rx / _RSSI, st, None),
            )
            for r, i, lo, hi, fp, rx, st in _NODE2.iter_unpack(frame[119 : 119 + 13 * count])
        ]
    )
    return NodeFrame(
        "nlink", "nodeframe2", _ROLE[h[0]], h[1], nodes, h[2], h[31], h[32] / _MM, pose, rx_time
    )


_LAYOUTS: dict[int, _Layout] = {
    MARK_NODEFRAME3: _Layout("nodeframe3", 21, 7, _decode3),
    MARK_NODEFRAME2: _Layout("nodeframe2", 119, 13, _decode2),
}


class NlinkDecoder(Decoder):
    """Incremental NLink decoder: ``feed(bytes, rx_time) -> [NodeFrame, …]``; never raises."""

    protocol = "nlink"

    def feed(
        self, data: bytes | bytearray | memoryview, rx_time: float = math.nan
    ) -> list[NodeFrame]:
        buf = self._buf
        buf += data
        size = len(buf)
        out: list[NodeFrame] = []
        errors = self.errors
        pos = 0  # first byte not yet consumed
        while pos < size:
            start = buf.find(HEADER, pos)
            if start < 0:
                errors["garbage"] += 1
                self.skipped_bytes += size - pos
                pos = size
                break
            if start > pos:
                errors["garbage"] += 1
                self.skipped_bytes += start - pos
                pos = start
            avail = size - start
            if avail < 4:
                break
            layout = _LAYOUTS.get(buf[start + 1])
            if layout is None:
                errors["unknown_mark"] += 1
                self.skipped_bytes += 1
                pos = start + 1
                continue
            length = buf[start + 2] | buf[start + 3] << 8
            head = layout.head_size
            if not layout.fits(length) or (
                avail >= head and length != head + layout.node_size * buf[start + head - 1] + 1
            ):
                errors["bad_length"] += 1
                self.skipped_bytes += 1
                pos = start + 1
                continue
            if avail < length:
                break
            end = start + length
            frame = bytes(buf[start:end])
            if (sum(frame) - 2 * frame[-1]) & 0xFF:  # sum of earlier bytes != last byte
                errors["bad_checksum"] += 1
                self.skipped_bytes += 1
                pos = start + 1
                continue
            out.append(layout.decode(frame, frame[head - 1], rx_time))
            pos = end
        del buf[:pos]
        self.frames_decoded += len(out)
        return out


# ----- encoding -------------------------------------------------------------------------------
def _q(value: float, scale: float, lo: int, hi: int, field: str) -> int:
    """``value`` in wire units (``scale`` per SI unit), checked to fit [lo, hi]."""
    if not math.isfinite(value):
        raise EncodeError(f"NLink field {field} is {value}, which the wire format cannot carry")
    raw = round(value * scale)
    if not lo <= raw <= hi:
        raise EncodeError(
            f"NLink field {field} = {value} is outside [{lo / scale:g}, {hi / scale:g}]"
        )
    return raw


def _i24(value: float, scale: float, field: str) -> tuple[int, int]:
    raw = _q(value, scale, -(1 << 23), (1 << 23) - 1, field)
    return raw & 0xFFFF, raw >> 16


def _rssi(dbm: float, field: str) -> int:
    # The byte holds −2·dBm, so it spans −127.5 … 0 dBm; clamp like a saturating radio.
    if not math.isfinite(dbm):
        raise EncodeError(f"NLink field {field} is {dbm}, which the wire format cannot carry")
    return min(255, max(0, round(dbm * _RSSI)))


def _finish(mark: int, body: bytes) -> bytes:
    frame = bytearray(_PREFIX.pack(HEADER, mark, len(body) + 5))
    frame += body
    frame.append(sum(frame) & 0xFF)
    return bytes(frame)


def _u32(value: int | None) -> int:
    return 0 if value is None else value % (1 << 32)


def encode_nodeframe3(frame: NodeFrame) -> bytes:
    """NodeFrame3 bytes for ``frame`` (times wrap at 2³² ms like the module's counters)."""
    if len(frame.nodes) > 255:
        raise EncodeError(f"NLink frame holds at most 255 nodes, got {len(frame.nodes)}")
    voltage = 0.0 if frame.voltage_v is None else frame.voltage_v
    parts = [
        _HEAD3.pack(
            int(frame.role), frame.id, _u32(frame.local_time_ms), _u32(frame.system_time_ms),
            _q(voltage, _MM, 0, 0xFFFF, "voltage_v"), len(frame.nodes),
        )[4:]
    ]  # fmt: skip
    for k, n in enumerate(frame.nodes):
        lo, hi = _i24(n.dis_m, _MM, f"nodes[{k}].dis_m")
        parts.append(
            _NODE3.pack(
                int(n.role), n.id, lo, hi,
                _rssi(n.fp_rssi_dbm, f"nodes[{k}].fp_rssi_dbm"),
                _rssi(n.rx_rssi_dbm, f"nodes[{k}].rx_rssi_dbm"),
            )
        )  # fmt: skip
    return _finish(MARK_NODEFRAME3, b"".join(parts))


def encode_nodeframe2(frame: NodeFrame) -> bytes:
    """NodeFrame2 bytes for ``frame``; a missing pose is sent as zeros (identity attitude)."""
    if len(frame.nodes) > 255:
        raise EncodeError(f"NLink frame holds at most 255 nodes, got {len(frame.nodes)}")
    pose = frame.pose or Pose((0.0, 0.0, 0.0))
    zero3 = (0.0, 0.0, 0.0)
    eop = [_q(v, _CM, 0, 255, "pose.precision_m") for v in pose.precision_m or zero3]
    pos = [x for v in pose.position_m for x in _i24(v, _MM, "pose.position_m")]
    vel = [x for v in pose.velocity_m_s or zero3 for x in _i24(v, _VEL, "pose.velocity_m_s")]
    angle = [_q(v, _CENTIDEG, -32768, 32767, "pose.angle_rad") for v in pose.angle_rad or zero3]
    voltage = 0.0 if frame.voltage_v is None else frame.voltage_v
    head = _HEAD2.pack(
        int(frame.role), frame.id, _u32(frame.system_time_ms), *eop, *pos, *vel,
        *(pose.gyro_rad_s or zero3), *(pose.acc_m_s2 or zero3), *angle,
        *(pose.quaternion or (1.0, 0.0, 0.0, 0.0)), _u32(frame.local_time_ms),
        _q(voltage, _MM, 0, 0xFFFF, "voltage_v"), len(frame.nodes),
    )  # fmt: skip
    parts = [head[4:]]
    for k, n in enumerate(frame.nodes):
        lo, hi = _i24(n.dis_m, _MM, f"nodes[{k}].dis_m")
        parts.append(
            _NODE2.pack(
                int(n.role), n.id, lo, hi,
                _rssi(n.fp_rssi_dbm, f"nodes[{k}].fp_rssi_dbm"),
                _rssi(n.rx_rssi_dbm, f"nodes[{k}].rx_rssi_dbm"),
                _u32(n.system_time_ms if n.system_time_ms is not None else frame.system_time_ms),
            )
        )  # fmt: skip
    return _finish(MARK_NODEFRAME2, b"".join(parts))


_ENCODERS = {"nodeframe2": encode_nodeframe2, "nodeframe3": encode_nodeframe3}


def encode(frame: NodeFrame) -> bytes:
    """Bytes of ``frame`` as the NLink frame its ``kind`` names."""
    encoder = _ENCODERS.get(frame.kind)
    if encoder is None:
        raise EncodeError(
            f"NLink cannot encode frame kind {frame.kind!r}; use one of {list(_ENCODERS)}"
        )
    return encoder(frame)


_BATCH = ("encode_nodeframe2_batch", "encode_nodeframe3_batch", "HEAD2_DTYPE", "HEAD3_DTYPE",
          "NODE2_DTYPE", "NODE3_DTYPE")  # fmt: skip


def __getattr__(name: str) -> object:
    """The batch encoders (numpy), from ``_nlink_batch``: imported only when asked for, so that
    decoding needs no numpy."""
    if name in _BATCH:
        from uwb_driver.protocols import _nlink_batch

        return getattr(_nlink_batch, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


PROTOCOL = Protocol(
    name="nlink",
    description="Nooploop LinkTrack NLink binary frames (NodeFrame2, NodeFrame3)",
    default_baudrate=DEFAULT_BAUDRATE,
    decoder=NlinkDecoder,
    encode=encode,
)

__all__ = [
    "DEFAULT_BAUDRATE", "MARK_NODEFRAME2", "MARK_NODEFRAME3", "PROTOCOL", "NlinkDecoder",
    "Role", "encode", "encode_nodeframe2", "encode_nodeframe3",
]  # fmt: skip
