"""Sans-IO MAVLink engine of one link: bytes in, messages out; messages in, bytes out.

Like h11 it owns no socket, clock or thread. It wraps pymavlink's parser (``parse_buffer`` with
robust parsing, so corrupt bytes become counted ``BAD_DATA`` rather than exceptions), applies
MAVLink 2 signing both ways, and tracks sequence numbers per (system, component) so the link
quality of each vehicle is known.

Link quality, per source (system, component):
    lost += (seq − seq_prev − 1) mod 256   for every frame after the first,
    quality = received / (received + lost) over a decaying window of about ``window`` frames
    (both counts halve when their sum reaches ``window``). A repeated sequence number (gap 255)
    counts as a duplicate, not as 255 losses.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .signing import signing_timestamp

BAD_DATA_ID = mavlink.MAVLINK_MSG_ID_BAD_DATA
_MARKERS = (mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2)
MAVLinkMessage = mavlink.MAVLink_message


class LinkQuality:
    """Received and lost frame counts from sequence gaps of one (system, component)."""

    __slots__ = (
        "_last_seq",
        "duplicates",
        "lost",
        "received",
        "total_lost",
        "total_received",
        "window",
    )

    def __init__(self, window: int = 200) -> None:
        self._last_seq = -1
        self.window = window
        self.received = 0.0
        self.lost = 0.0
        self.total_received = 0
        self.total_lost = 0
        self.duplicates = 0

    def update(self, seq: int) -> None:
        last = self._last_seq
        self._last_seq = seq
        self.total_received += 1
        self.received += 1.0
        if last >= 0:
            gap = (seq - last - 1) & 0xFF
            if gap == 0xFF:
                self.duplicates += 1
            elif gap:
                self.total_lost += gap
                self.lost += gap
        if self.received + self.lost >= self.window:
            self.received *= 0.5
            self.lost *= 0.5

    @property
    def quality(self) -> float:
        """Fraction of frames that arrived, recent window; 1.0 before anything is known."""
        total = self.received + self.lost
        return self.received / total if total else 1.0

    def as_dict(self) -> dict[str, float | int]:
        return {
            "quality": round(self.quality, 4),
            "received": self.total_received,
            "lost": self.total_lost,
            "duplicates": self.duplicates,
        }

    def __repr__(self) -> str:
        return f"LinkQuality({self.as_dict()})"


@dataclass
class CodecCounters:
    """What a link refused: corrupt frames and frames refused for their signature."""

    frames_in: int = 0
    frames_out: int = 0
    corrupt: int = 0
    bad_signature: int = 0
    unknown: int = 0  # frames of messages the dialect does not know
    last_error: str = ""
    errors_by_reason: dict[str, int] = field(default_factory=dict)


class MavlinkCodec:
    """One link's MAVLink 2 parser and packer.

    With ``signing_key`` set, outgoing frames are signed (``link_id`` identifies this link's
    stream) and incoming frames that are unsigned or wrongly signed are refused and counted in
    ``counters.bad_signature``.
    """

    def __init__(
        self,
        system_id: int = 255,
        component_id: int = 190,
        signing_key: bytes | None = None,
        link_id: int = 0,
        wall_time: float | None = None,
    ) -> None:
        mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        mav.robust_parsing = True
        if signing_key is not None:
            mav.signing.secret_key = signing_key
            mav.signing.link_id = link_id & 0xFF
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = signing_timestamp(wall_time)
        self.mav = mav
        self.signing = signing_key is not None
        self.counters = CodecCounters()
        self.quality: dict[int, LinkQuality] = {}

    def receive(self, data: bytes) -> list[MAVLinkMessage]:
        """Feed raw bytes; return the valid messages they complete, in order."""
        mav = self.mav
        parse = mav.parse_char
        quality = self.quality
        good = []
        msg = parse(data)
        while msg is not None:
            header = msg._header
            msg_id = header.msgId
            if msg_id >= 0:
                key = (header.srcSystem << 8) | header.srcComponent
                tracker = quality.get(key)
                if tracker is None:
                    tracker = quality[key] = LinkQuality()
                tracker.update(header.seq)
                good.append(msg)
            elif msg_id == BAD_DATA_ID:  # pymavlink gives BAD_DATA and UNKNOWN_n the id 0,
                self._bad_data(msg)  # HEARTBEAT's, so the header's msgId tells them apart
            else:
                # Unknown id (PX4 sends several the dialect lacks): pymavlink cannot check its
                # CRC, so it may be a false start too, unless a frame or the data's end follows.
                self.counters.unknown += 1
                rest = mav.buf[mav.buf_index :]
                if rest and rest[0] not in _MARKERS:
                    self._rescan(msg.data)
            msg = parse(b"")
        self.counters.frames_in += len(good)
        return good

    def _bad_data(self, msg: MAVLinkMessage) -> None:
        """Count a bad frame; rescan a false start so the real frames it swallowed survive.

        pymavlink skips the whole claimed length when a stray 0xFD/0xFE starts a "frame" whose
        CRC then fails; the bytes after that stray marker go back in front of the buffer.
        """
        reason = str(getattr(msg, "reason", "bad data"))
        counters = self.counters
        if "signature" in reason:
            counters.bad_signature += 1
            reason = "bad signature"
        else:
            counters.corrupt += 1
            reason = reason.split(" in msgID")[0].split(". Got")[0][:60]
        counters.last_error = reason
        counters.errors_by_reason[reason] = counters.errors_by_reason.get(reason, 0) + 1
        if reason != "bad signature":
            self._rescan(msg.data)

    def _rescan(self, data: bytearray) -> None:
        if len(data) < 2 or data[0] not in _MARKERS:
            return
        mav = self.mav
        mav.buf = bytearray(data[1:]) + mav.buf[mav.buf_index :]
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def link_quality(self, system_id: int, component_id: int = 1) -> LinkQuality:
        key = (system_id << 8) | component_id
        tracker = self.quality.get(key)
        if tracker is None:
            tracker = self.quality[key] = LinkQuality()
        return tracker

    def encode(self, msg: MAVLinkMessage) -> bytes:
        """Pack (and sign) a message with this link's sequence number."""
        mav = self.mav
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        self.counters.frames_out += 1
        return frame
