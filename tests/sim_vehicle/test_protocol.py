"""The simulator's fast packing of telemetry streams equals pymavlink's, byte for byte."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from sim_vehicle.fleet import ATTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, OBSTACLE_DISTANCE
from sim_vehicle.protocol import Decoder, Encoder, mavlink

M = mavlink
KEY = bytes(range(32))
floats = st.floats(-1e6, 1e6, allow_nan=False, width=32) | st.just(0.0)
u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
i16 = st.integers(-(2**15), 2**15 - 1)
u16 = st.integers(0, 2**16 - 1)
u8 = st.integers(0, 255)

CASES = {
    "local": (
        LOCAL_POSITION_NED, M.MAVLink_local_position_ned_message,
        st.tuples(u32, floats, floats, floats, floats, floats, floats),
    ),
    "attitude": (
        ATTITUDE, M.MAVLink_attitude_message,
        st.tuples(u32, floats, floats, floats, floats, floats, floats),
    ),
    "global": (
        GLOBAL_POSITION_INT, M.MAVLink_global_position_int_message,
        st.tuples(u32, i32, i32, i32, i32, i16, i16, i16, u16),
    ),
    "obstacle": (
        OBSTACLE_DISTANCE, M.MAVLink_obstacle_distance_message,
        st.tuples(
            st.integers(0, 2**64 - 1), u8, st.lists(u16, min_size=72, max_size=72), u8, u16, u16,
            floats, floats, u8,
        ),
    ),
}  # fmt: skip


def pair(signed: bool) -> tuple[Encoder, Encoder]:
    key = KEY if signed else None
    a, b = Encoder(7, 1, key, link_id=3), Encoder(7, 1, key, link_id=3)
    for e in (a, b):
        e.set_clock(1.7e9)
    return a, b


@settings(max_examples=60, deadline=None)
@given(
    case=st.sampled_from(sorted(CASES)),
    data=st.data(),
    signed=st.booleans(),
    seq=st.integers(0, 255),
)
def test_pack_fields_is_pymavlink_pack(case, data, signed, seq) -> None:
    layout, msg_class, args = CASES[case]
    values = list(data.draw(args))
    fast, reference = pair(signed)
    fast.mav.seq = reference.mav.seq = seq
    for _ in range(2):  # sequence and signing timestamp move on alike
        frame = fast.pack_fields(layout, values)
        assert frame == reference.pack(msg_class(*values))
    assert fast.mav.seq == reference.mav.seq and fast.sent == reference.sent == 2
    msg = Decoder().feed(frame)[0]  # and an independent parser reads it back
    assert msg.get_type() == msg_class.msgname
    first = msg_class.fieldnames[0]
    assert getattr(msg, first) == values[0]


def test_all_zero_payload_keeps_one_byte() -> None:
    fast, reference = pair(False)
    values = [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    frame = fast.pack_fields(LOCAL_POSITION_NED, values)
    assert frame == reference.pack(M.MAVLink_local_position_ned_message(*values))
    assert frame[1] == 1  # payload length
    assert not math.isnan(Decoder().feed(frame)[0].x)
