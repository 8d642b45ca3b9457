"""NLink batch encoders: byte for byte the scalar encoders' frames, and the same refusals."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb_driver import EncodeError, NodeFrame, Pose, RangeNode, Role
from uwb_driver.protocols.nlink import (
    NlinkDecoder,
    encode_nodeframe2,
    encode_nodeframe2_batch,
    encode_nodeframe3,
    encode_nodeframe3_batch,
)


def _batch(frames: list[NodeFrame]) -> list[bytes]:
    """The batch encoder's bytes for ``frames`` (all of one kind), from arrays; None where the
    scalar encoder takes one is given as what it sends for it."""
    ranges = [n for f in frames for n in f.nodes]
    ms = lambda v: 0 if v is None else v  # noqa: E731

    def ints(values: list) -> np.ndarray:
        return np.array(values, dtype=np.int64)

    common = dict(
        counts=[len(f.nodes) for f in frames],
        role=ints([int(f.role) for f in frames]),
        id=ints([f.id for f in frames]),
        system_time_ms=ints([ms(f.system_time_ms) for f in frames]),
        local_time_ms=ints([ms(f.local_time_ms) for f in frames]),
        voltage_v=[0.0 if f.voltage_v is None else f.voltage_v for f in frames],
        node_role=ints([int(n.role) for n in ranges]),
        node_id=ints([n.id for n in ranges]),
        dis_m=[n.dis_m for n in ranges],
        fp_rssi_dbm=[n.fp_rssi_dbm for n in ranges],
        rx_rssi_dbm=[n.rx_rssi_dbm for n in ranges],
    )
    if not frames or frames[0].kind == "nodeframe3":
        return encode_nodeframe3_batch(**common)
    poses = [f.pose for f in frames]

    def rows(field: str, width: int) -> np.ndarray:  # None: what the scalar encoder sends
        unset = (1.0, 0.0, 0.0, 0.0) if field == "quaternion" else (0.0,) * width
        values = [getattr(p, field) for p in poses]
        return np.array([unset if v is None else v for v in values]).reshape(-1, width)

    return encode_nodeframe2_batch(
        **common,
        node_system_time_ms=ints(
            [ms(n.system_time_ms if n.system_time_ms is not None else f.system_time_ms)
             for f in frames for n in f.nodes]
        ),
        position_m=rows("position_m", 3), precision_m=rows("precision_m", 3),
        velocity_m_s=rows("velocity_m_s", 3), angle_rad=rows("angle_rad", 3),
        quaternion=rows("quaternion", 4), gyro_rad_s=rows("gyro_rad_s", 3),
        acc_m_s2=rows("acc_m_s2", 3),
    )  # fmt: skip


def _scalar(frame: NodeFrame) -> bytes:
    return (encode_nodeframe3 if frame.kind == "nodeframe3" else encode_nodeframe2)(frame)


# Values anywhere in (and a little beyond, for RSSI) what the wire carries, and exact halves of
# a wire step, where rounding must go to even as Python's round does.
def _wire(lo: float, hi: float, scale: float) -> st.SearchStrategy[float]:
    halves = st.integers(math.ceil(2 * lo * scale), math.floor(2 * hi * scale))
    return st.one_of(st.floats(lo, hi), halves.map(lambda k: k / (2 * scale)))


u8 = st.integers(0, 255)
times = st.integers(-(2**40), 2**40)  # wrapped at 2³² by both encoders
roles = st.sampled_from(list(Role))
dis = _wire(-8388.607, 8388.607, 1000.0)
rssi = st.one_of(_wire(-127.5, 0.0, 2.0), st.floats(-1e6, 1e6))  # beyond: clamped
volts = _wire(0.0, 65.535, 1000.0)
f32 = st.floats(-3.4e38, 3.4e38)


@st.composite
def range_nodes(draw: st.DrawFn) -> RangeNode:
    return RangeNode(draw(u8), draw(roles), draw(dis), draw(rssi), draw(rssi), draw(times))


@st.composite
def frames_of(draw: st.DrawFn, kind: str) -> NodeFrame:
    nodes = tuple(draw(st.lists(range_nodes(), max_size=12)))
    pose = None
    if kind == "nodeframe2":
        three = lambda s: tuple(draw(s) for _ in range(3))  # noqa: E731
        pose = Pose(
            three(dis), three(_wire(0.0, 2.55, 100.0)), three(_wire(-838.8607, 838.8607, 1e4)),
            three(_wire(-5.7, 5.7, 18000.0 / math.pi)), tuple(draw(f32) for _ in range(4)),
            three(f32), three(f32),
        )  # fmt: skip
    return NodeFrame(
        "nlink", kind, draw(roles), draw(u8), nodes, draw(times), draw(times), draw(volts), pose
    )


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["nodeframe3", "nodeframe2"]).flatmap(
    lambda kind: st.lists(frames_of(kind), max_size=6)
))  # fmt: skip
def test_batch_bytes_are_the_scalar_encoders_bytes(frames: list[NodeFrame]) -> None:
    assert _batch(frames) == [_scalar(f) for f in frames]


@pytest.mark.parametrize("kind", ["nodeframe3", "nodeframe2"])
def test_empty_and_full_frames_negative_positions_and_clamped_rssi(kind: str) -> None:
    rng = np.random.default_rng(7)
    frames = []
    for k, count in enumerate([0, 255, 1, 0, 255]):
        nodes = tuple(
            RangeNode(int(rng.integers(256)), Role(int(rng.integers(7))),
                      float(rng.uniform(-8388.0, 8388.0)), float(rng.uniform(-300.0, 60.0)),
                      float(rng.uniform(-300.0, 60.0)), int(rng.integers(-(2**35), 2**35)))
            for _ in range(count)
        )  # fmt: skip
        pose = Pose(
            tuple(rng.uniform(-8388.0, -1.0, 3)), tuple(rng.uniform(0, 2.5, 3)),
            tuple(rng.uniform(-800.0, 800.0, 3)), tuple(rng.uniform(-5.0, 5.0, 3)),
            tuple(rng.normal(size=4)), tuple(rng.normal(size=3)), tuple(rng.normal(size=3)),
        )  # fmt: skip
        frames.append(NodeFrame("nlink", kind, Role.TAG, k, nodes, 10**12 + k, -k, 5.0, pose))
    batch = _batch(frames)
    assert batch == [_scalar(f) for f in frames]
    decoded = NlinkDecoder().feed(b"".join(batch))
    assert [len(f.nodes) for f in decoded] == [0, 255, 1, 0, 255]
    rssi = [x for f in decoded for n in f.nodes for x in (n.fp_rssi_dbm, n.rx_rssi_dbm)]
    assert min(rssi) == -127.5 and max(rssi) == 0.0  # clamped at both ends
    assert decoded[1].system_time_ms == (10**12 + 1) % 2**32
    if kind == "nodeframe2":
        assert all(v < 0 for f in decoded for v in f.pose.position_m)


def test_one_value_for_every_frame_broadcasts() -> None:
    one = encode_nodeframe2_batch(
        [1, 0], 1, [3, 4], 100, (1.0, -2.0, 0.5), [2], [9], [3.25], [-80.0], [-75.5],
        voltage_v=5.0, acc_m_s2=(0.0, 0.0, 9.80665),
    )  # fmt: skip
    pose = Pose((1.0, -2.0, 0.5), acc_m_s2=(0.0, 0.0, 9.80665))
    nodes = (RangeNode(9, Role.TAG, 3.25, -80.0, -75.5),)
    expected = [
        encode_nodeframe2(NodeFrame("nlink", "nodeframe2", Role.ANCHOR, 3, nodes, 100, 0, 5.0,
                                    pose)),
        encode_nodeframe2(NodeFrame("nlink", "nodeframe2", Role.ANCHOR, 4, (), 100, 0, 5.0, pose)),
    ]  # fmt: skip
    assert one == expected
    assert encode_nodeframe3_batch([], 2, 1, 0, [], [], [], [], []) == []


# ----- refusals: the scalar encoder's message, with the frame named first ---------------------
def _bad_frames(kind: str, field: str, value: float) -> tuple[list[NodeFrame], int]:
    """Three good frames of three ranges, then frame 1 given ``value`` at ``field``."""
    pose = Pose((1.0, 2.0, 3.0), (0.1, 0.1, 0.1), (0.5, 0.0, 0.0), (0.0, 0.0, 1.0))
    ranges = tuple(RangeNode(10 + j, Role.ANCHOR, 2.0 + j, -80.0, -78.0, 5) for j in range(3))
    head = pose if kind == "nodeframe2" else None
    frames = [
        NodeFrame("nlink", kind, Role.NODE, k, ranges, 1000, 1000, 5.0, head) for k in range(3)
    ]
    f = frames[1]
    if field in ("dis_m", "fp_rssi_dbm", "rx_rssi_dbm"):
        nodes = list(f.nodes)
        nodes[2] = nodes[2]._replace(**{field: value})
        f = NodeFrame(f.protocol, f.kind, f.role, f.id, tuple(nodes), 1000, 1000, 5.0, f.pose)
    elif field == "voltage_v":
        f = NodeFrame(f.protocol, f.kind, f.role, f.id, f.nodes, 1000, 1000, value, f.pose)
    else:
        p = dataclasses.replace(pose, **{field: (0.0, value, 0.0)})
        f = NodeFrame(f.protocol, f.kind, f.role, f.id, f.nodes, 1000, 1000, 5.0, p)
    frames[1] = f
    return frames, 1


BAD = [
    ("nodeframe3", "dis_m", math.nan), ("nodeframe3", "dis_m", 8388.6076),
    ("nodeframe3", "dis_m", -math.inf), ("nodeframe3", "fp_rssi_dbm", math.nan),
    ("nodeframe3", "rx_rssi_dbm", math.inf), ("nodeframe3", "voltage_v", 65.5356),
    ("nodeframe3", "voltage_v", -0.001), ("nodeframe3", "voltage_v", math.nan),
    ("nodeframe2", "dis_m", -9000.0), ("nodeframe2", "rx_rssi_dbm", -math.inf),
    ("nodeframe2", "position_m", math.nan), ("nodeframe2", "position_m", -8388.6086),
    ("nodeframe2", "velocity_m_s", 900.0), ("nodeframe2", "precision_m", 2.56),
    ("nodeframe2", "precision_m", -0.01), ("nodeframe2", "angle_rad", 6.0),
    ("nodeframe2", "angle_rad", math.inf), ("nodeframe2", "voltage_v", 70.0),
]  # fmt: skip


@pytest.mark.parametrize(("kind", "field", "value"), BAD)
def test_batch_refuses_what_the_scalar_encoder_refuses(kind: str, field: str, value: float):
    frames, bad = _bad_frames(kind, field, value)
    with pytest.raises(EncodeError) as scalar:
        _scalar(frames[bad])
    with pytest.raises(EncodeError) as batch:
        _batch(frames)
    named = str(scalar.value).replace("NLink field ", f"NLink field frames[{bad}].")
    assert str(batch.value) == named


def test_batch_refuses_more_than_255_nodes_and_codes_beyond_a_byte() -> None:
    nodes = tuple(RangeNode(1, Role.ANCHOR, 1.0, -80.0, -80.0) for _ in range(256))
    big = NodeFrame("nlink", "nodeframe3", Role.TAG, 1, nodes)
    with pytest.raises(EncodeError, match="at most 255 nodes, got 256"):
        encode_nodeframe3(big)
    with pytest.raises(EncodeError, match=r"at most 255 nodes, got 256 \(frames\[1\]\)"):
        _batch([NodeFrame("nlink", "nodeframe3", Role.TAG, 1, ()), big])
    for frame, name in (
        (NodeFrame("nlink", "nodeframe3", Role.TAG, 300, ()), r"frames\[0\]\.id = 300"),
        (NodeFrame("nlink", "nodeframe3", 256, 1, ()), r"frames\[0\]\.role = 256"),
        (NodeFrame("nlink", "nodeframe3", Role.TAG, 1, (RangeNode(-1, 0, 1.0, 0.0, 0.0),)),
         r"frames\[0\]\.nodes\[0\]\.id = -1"),
    ):  # fmt: skip
        with pytest.raises(struct.error):
            encode_nodeframe3(frame)
        with pytest.raises(EncodeError, match=name):
            _batch([frame])


def test_float32_fields_overflowing_are_refused() -> None:
    pose = Pose((0.0, 0.0, 0.0), gyro_rad_s=(0.0, 1e39, 0.0))
    frame = NodeFrame("nlink", "nodeframe2", Role.NODE, 1, (), 0, 0, 0.0, pose)
    with pytest.raises(OverflowError):
        encode_nodeframe2(frame)
    with pytest.raises(EncodeError, match=r"frames\[0\]\.pose\.gyro_rad_s = 1e\+39"):
        encode_nodeframe2_batch([0], 0, 1, 0, (0.0, 0.0, 0.0), [], [], [], [], [],
                                gyro_rad_s=(0.0, 1e39, 0.0))  # fmt: skip


def test_a_bad_value_given_once_for_every_frame_is_named_at_the_first_frame() -> None:
    args = ([0, 0], 1, [3, 4], 100, (1.0, 2.0, 3.0), [], [], [], [], [])
    with pytest.raises(EncodeError, match=r"frames\[0\]\.pose\.precision_m = 3\.0 is outside"):
        encode_nodeframe2_batch(*args, precision_m=(0.0, 3.0, 0.0))
    with pytest.raises(EncodeError, match=r"frames\[0\]\.voltage_v is nan"):
        encode_nodeframe2_batch(*args, voltage_v=math.nan)
    with pytest.raises(EncodeError, match=r"frames\[1\]\.pose\.position_m = -9000\.0"):
        encode_nodeframe2_batch(*args[:4], [(1.0, 2.0, 3.0), (0.0, -9000.0, 0.0)], *args[5:])
    with pytest.raises(EncodeError, match=r"frames\[1\]\.nodes\[0\]\.rx_rssi_dbm is nan"):
        encode_nodeframe3_batch([1, 1], 2, 7, 0, 1, [3, 4], [1.0, 2.0], -80.0, [-80.0, math.nan])
