"""The sans-IO codec: bytes from an independent pymavlink sender in, messages out."""

from __future__ import annotations

import os
import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from vehicle_bridge import LinkQuality, MavlinkCodec, SigningKeyError
from vehicle_bridge.signing import load_key, signing_timestamp

KEY = bytes(range(32))


def sender(sysid: int = 1, key: bytes | None = None) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp()
    return mav


def frame(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def heartbeat() -> mavlink.MAVLink_message:
    return mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)


def test_frames_in_one_buffer_all_decode() -> None:
    mav = sender()
    data = b"".join(
        frame(mav, mavlink.MAVLink_local_position_ned_message(i, i, 2.0, -1.0, 0, 0, 0))
        for i in range(20)
    )
    codec = MavlinkCodec()
    messages = codec.receive(data)
    assert [m.x for m in messages] == [float(i) for i in range(20)]
    assert codec.counters.frames_in == 20


def test_frames_split_across_reads_decode() -> None:
    mav = sender()
    data = frame(mav, heartbeat()) + frame(mav, heartbeat())
    codec = MavlinkCodec()
    got = []
    for i in range(len(data)):
        got += codec.receive(data[i : i + 1])
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"]


@pytest.mark.parametrize("seed", range(4))
def test_corrupt_bytes_are_counted_and_every_good_frame_survives(seed: int) -> None:
    rng = random.Random(seed)
    mav = sender()
    frames = [
        frame(mav, mavlink.MAVLink_local_position_ned_message(i, i, 0, 0, 0, 0, 0))
        for i in range(300)
    ]
    stream = bytearray()
    for f in frames[:250]:  # junk (stray 0xFD/0xFE included) between the first 250 frames
        stream += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 30)))
        stream += f
    broken = bytearray(frame(mav, heartbeat()))
    broken[-1] ^= 0xFF  # and one frame with a bad CRC
    stream += broken
    stream += b"".join(frames[250:])
    codec = MavlinkCodec()
    messages = codec.receive(bytes(stream))
    assert [m.time_boot_ms for m in messages] == list(range(300))
    assert codec.counters.corrupt > 0


def test_random_garbage_never_raises() -> None:
    codec = MavlinkCodec()
    rng = random.Random(3)
    for _ in range(200):
        codec.receive(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    assert codec.counters.corrupt > 0
    assert codec.receive(frame(sender(), heartbeat()) * 2)[-1].get_type() == "HEARTBEAT"


def test_link_quality_from_sequence_gaps_per_source() -> None:
    a, b = sender(1), sender(2)
    codec = MavlinkCodec()
    for i in range(100):
        if i % 10 == 9:
            a.seq = (a.seq + 1) % 256  # every tenth frame of system 1 is lost
        codec.receive(frame(a, heartbeat()) + frame(b, heartbeat()))
    q1, q2 = codec.link_quality(1), codec.link_quality(2)
    assert q1.total_received == 100 and q1.total_lost == 10
    assert q1.quality == pytest.approx(100 / 110, abs=0.02)
    assert q2.total_lost == 0 and q2.quality == 1.0


def test_link_quality_wraps_and_ignores_duplicates() -> None:
    q = LinkQuality()
    for seq in [250, 251, 252, 253, 254, 255, 0, 1, 1, 5]:
        q.update(seq)
    assert q.total_lost == 3  # 2, 3, 4
    assert q.duplicates == 1


def test_signed_frames_accepted_and_outgoing_signed() -> None:
    codec = MavlinkCodec(signing_key=KEY)
    vehicle = sender(1, KEY)
    assert [m.get_type() for m in codec.receive(frame(vehicle, heartbeat()))] == ["HEARTBEAT"]
    outgoing = codec.encode(heartbeat())
    assert outgoing[2] & mavlink.MAVLINK_IFLAG_SIGNED
    checker = mavlink.MAVLink(None)
    checker.signing.secret_key = KEY
    (msg,) = checker.parse_buffer(outgoing)
    assert msg._signed


@pytest.mark.parametrize("vehicle_key", [None, bytes(32)], ids=["unsigned", "wrong-key"])
def test_unsigned_or_wrongly_signed_frames_refused_and_counted(vehicle_key) -> None:
    codec = MavlinkCodec(signing_key=KEY)
    vehicle = sender(1, vehicle_key)
    assert codec.receive(frame(vehicle, heartbeat()) + frame(vehicle, heartbeat())) == []
    assert codec.counters.bad_signature == 2
    assert codec.counters.corrupt == 0


def test_replayed_signed_frame_refused() -> None:
    codec = MavlinkCodec(signing_key=KEY)
    data = frame(sender(1, KEY), heartbeat())
    assert len(codec.receive(data)) == 1
    assert codec.receive(data) == []
    assert codec.counters.bad_signature == 1


def test_key_files(tmp_path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex().upper() + "\n")
    assert load_key(raw) == KEY == load_key(hexed)
    short = tmp_path / "short.key"
    short.write_bytes(os.urandom(16))
    with pytest.raises(SigningKeyError, match="holds 16 bytes"):
        load_key(short)
    with pytest.raises(SigningKeyError, match=r"missing\.key"):
        load_key(tmp_path / "missing.key")
    bad_hex = tmp_path / "bad.key"
    bad_hex.write_text("zz" * 32)
    with pytest.raises(SigningKeyError, match="64 hex characters"):
        load_key(bad_hex)


def unknown_frame(seq: int, msgid: int = 436, payload: bytes = b"\x05\x00\x00\x00\x01") -> bytes:
    """A well-formed MAVLink 2 frame of a message this dialect lacks (PX4's CURRENT_MODE)."""
    import struct

    from pymavlink.generator.mavcrc import x25crc

    head = struct.pack(
        "<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, 1, 1, msgid & 0xFFFF, msgid >> 16
    )
    crc = x25crc(head[1:] + payload)
    crc.accumulate(bytes([7]))  # its CRC extra, unknown to the receiver
    return head + payload + crc.crc.to_bytes(2, "little")


def test_frames_of_unknown_messages_between_known_ones_are_not_corrupt() -> None:
    """PX4 sends messages the ardupilotmega dialect lacks (ids 380, 410, 436, …): each is
    counted unknown, not corrupt, and the frames around it all arrive."""
    mav = sender()
    beat = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    data = b""
    for _ in range(20):
        data += frame(mav, beat) + unknown_frame(mav.seq)
        mav.seq = (mav.seq + 1) % 256
    codec = MavlinkCodec()
    got = codec.receive(data)
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 20
    assert codec.counters.unknown == 20
    assert codec.counters.corrupt == 0, codec.counters.errors_by_reason
