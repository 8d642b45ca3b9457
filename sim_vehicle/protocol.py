"""Sans-IO MAVLink 2 framing, packing and signing for the simulated vehicles.

No socket, clock or thread in here: a :class:`Decoder` turns received bytes into messages, an
:class:`Encoder` turns messages into bytes for one vehicle (its own sequence number and
signature), and a :class:`SignatureGate` decides whether a received frame carries a valid
MAVLink 2 signature. Messages are those of ``pymavlink.dialects.v20.ardupilotmega``.

Signing (MAVLink 2): a signed frame ends with ``link_id (1) | timestamp (6) | signature (6)``
where ``signature = SHA-256(secret_key ‖ frame up to and including the timestamp)[:6]`` and
the timestamp counts 10 µs since 2015-01-01 00:00 UTC. A stream (link_id, sysid, compid) must
never repeat or go back in time; a new stream may start at most one minute behind our clock.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc

log = logging.getLogger(__name__)

MAVLINK2_MAGIC = 0xFD
SIGNED_FLAG = 0x01
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
_NEW_STREAM_WINDOW = 60 * 100_000  # one minute in 10 µs units
_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_SIGNATURE_HEAD = struct.Struct("<BQ")  # link id, timestamp (its low 6 bytes are sent)


def signing_timestamp(unix_time_s: float) -> int:
    """MAVLink signing timestamp (10 µs units since 2015) for a Unix time."""
    return int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000)


class SigningKeyError(ValueError):
    """A signing key file that cannot be used."""


def load_signing_key(path: str | Path) -> bytes:
    """Read a 32-byte key: either 32 raw bytes or 64 hex characters (whitespace ignored)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key file '{p}': {exc.strerror}") from None
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    raise SigningKeyError(
        f"signing key file '{p}': expected 32 raw bytes or 64 hex characters, got {len(data)} bytes"
    )


class Encoder:
    """Packs messages from one (system, component), with its own sequence and signature."""

    def __init__(self, sysid: int, compid: int, key: bytes | None = None, link_id: int = 0) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = link_id
            self.mav.signing.sign_outgoing = True
        self.sent = 0

    def set_clock(self, unix_time_s: float) -> None:
        """Keep the signing timestamp near real time (pymavlink only increments it)."""
        s = self.mav.signing
        s.timestamp = max(s.timestamp, signing_timestamp(unix_time_s))

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sent += 1
        return data

    def pack_fields(self, layout: FieldLayout, args: list[object]) -> bytes:
        """The frame ``pack`` gives ``msg_class(*args)`` of ``layout``'s type, byte for byte,
        without building the message object (telemetry streams of a whole fleet: a fraction
        of pymavlink's cost per message)."""
        mav = self.mav
        payload = layout.unpacker.pack(*layout.wire(args)).rstrip(b"\0")  # MAVLink 2 trims
        if not payload:
            payload = b"\0"
        signing = mav.signing
        flags = mavlink.MAVLINK_IFLAG_SIGNED if signing.sign_outgoing else 0
        msgid = layout.msgid
        frame = _HEADER_V2.pack(
            MAVLINK2_MAGIC, len(payload), flags, 0, mav.seq, mav.srcSystem, mav.srcComponent,
            msgid & 0xFFFF, msgid >> 16,
        ) + payload  # fmt: skip
        crc = x25crc(frame[1:])
        crc.accumulate(layout.crc_extra_byte)
        frame += crc.crc.to_bytes(2, "little")
        if signing.sign_outgoing:
            frame += _SIGNATURE_HEAD.pack(signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        mav.seq = (mav.seq + 1) % 256
        self.sent += 1
        return frame


@dataclass(frozen=True)
class FieldLayout:
    """How pymavlink packs one message type, for :meth:`Encoder.pack_fields`: its struct, and
    where each constructor argument goes in the wire order (MAVLink sorts fields by size)."""

    msgid: int
    unpacker: struct.Struct
    crc_extra_byte: bytes
    wire_order: tuple[int, ...]  # constructor argument index of each wire field
    arrays: frozenset[int]  # wire positions of array fields (flattened in place)

    @classmethod
    def of(cls, msg_class: type[mavlink.MAVLink_message]) -> FieldLayout:
        names = msg_class.fieldnames
        order = tuple(names.index(f) for f in msg_class.ordered_fieldnames)
        arrays = frozenset(k for k, n in enumerate(msg_class.array_lengths) if n)
        return cls(msg_class.id, msg_class.unpacker, bytes([msg_class.crc_extra]), order, arrays)

    def wire(self, args: list[object]) -> list[object]:
        """Constructor-order field values (as the message class takes them) in wire order."""
        if not self.arrays:
            return [args[k] for k in self.wire_order]
        out: list[object] = []
        for pos, k in enumerate(self.wire_order):
            if pos in self.arrays:
                out.extend(args[k])  # type: ignore[arg-type]
            else:
                out.append(args[k])
        return out


class Decoder:
    """Turns a byte stream from one peer into messages; garbage is counted, never raised."""

    def __init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True
        self.bad_frames = 0

    def feed(self, data: bytes) -> list[mavlink.MAVLink_message]:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink can raise on pathological input
            log.debug("decoder reset after %r", exc)
            self.bad_frames += 1
            self._mav = mavlink.MAVLink(None)
            self._mav.robust_parsing = True
            return []
        good = []
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):  # UNKNOWN_<id>: no CRC check
                self.bad_frames += 1
            else:
                good.append(m)
        return good


@dataclass
class SignatureGate:
    """Checks MAVLink 2 signatures of received messages against one shared key."""

    key: bytes
    timestamp: int = 0
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def set_clock(self, unix_time_s: float) -> None:
        self.timestamp = max(self.timestamp, signing_timestamp(unix_time_s))

    def verify(self, msg: mavlink.MAVLink_message) -> bool:
        frame = bytes(msg.get_msgbuf())
        if len(frame) < 10 + 2 + 13 or frame[0] != MAVLINK2_MAGIC or not frame[2] & SIGNED_FLAG:
            return False
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self.streams.get(stream)
        if last is not None and ts <= last:
            return False  # replayed or reordered
        if last is None and ts + _NEW_STREAM_WINDOW < self.timestamp:
            return False  # a new stream far in the past
        expected = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return False
        self.streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return True
