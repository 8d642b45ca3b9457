"""Bad input: random and corrupted bytes, NaN/inf setpoints, walls. Nothing crashes or moves."""

from __future__ import annotations

import copy
import math
import random
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.world import load_world
from tests.sim_vehicle.helpers import PX4_HOLD, VELOCITY_MASK_MAVSDK
from tests.util import free_port

M = mavlink
SPEEDUP = 5


def valid_frames(rng: random.Random) -> list[bytes]:
    """Commands that would act if they arrived intact."""
    mav = M.MAVLink(None, 255, 190)
    msgs = [
        M.MAVLink_command_long_message(1, 1, 400, 0, 1, *[math.nan] * 6),
        M.MAVLink_command_long_message(1, 1, 22, 0, *[math.nan] * 7),
        M.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0),
        M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, 1, 0x9C7, 0, 0, 0, 1.0, 1.0, -1.0, 0, 0, 0, 0, 0
        ),
        M.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 9.0, M.MAV_PARAM_TYPE_REAL32),
    ]
    out = []
    for m in msgs:
        out.append(m.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def corrupt(frame: bytes, rng: random.Random) -> bytes:
    data = bytearray(frame)
    choice = rng.randrange(4)
    if choice == 0:  # flip bits
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif choice == 1:  # truncate
        data = data[: rng.randrange(1, len(data))]
    elif choice == 2:  # lie about the length
        data[1] = rng.randrange(256)
    else:  # splice random bytes in
        pos = rng.randrange(len(data))
        data[pos:pos] = rng.randbytes(rng.randint(1, 20))
    return bytes(data)


def fuzz_packets(count: int, seed: int) -> list[bytes]:
    """Random and corrupted datagrams none of which forms a valid message, even in sequence."""
    rng = random.Random(seed)
    frames = valid_frames(rng)
    reference = M.MAVLink(None)
    reference.robust_parsing = True
    packets = []
    while len(packets) < count:
        if rng.random() < 0.3:
            pkt = rng.randbytes(rng.randint(1, 300))
            if rng.random() < 0.5:
                pkt = bytes([rng.choice([0xFD, 0xFE])]) + pkt
        else:
            pkt = corrupt(rng.choice(frames), rng)
        trial = copy.copy(reference)  # the parser's state is its buffer and counters
        trial.buf = bytearray(reference.buf)
        msgs = trial.parse_buffer(pkt) or []
        if any(m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN") for m in msgs):
            continue  # a corruption that happens to be valid MAVLink: not garbage
        reference = trial
        packets.append(pkt)
    return packets


@pytest.mark.timeout(180)
def test_fuzzed_bytes_neither_crash_nor_move_the_vehicle(start_sim, open_gcs) -> None:
    port = free_port()
    sim = start_sim(
        "--count",
        1,
        "--scenario",
        "small",
        "--url",
        f"udpin:127.0.0.1:{port}",
        "--speedup",
        SPEEDUP,
    )
    packets = fuzz_packets(3000, seed=1234)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for pkt in packets:
            s.sendto(pkt, ("127.0.0.1", port))
    gcs = open_gcs(sim.fleet["vehicles"][0]["url"])
    gcs.start_heartbeats(SPEEDUP)
    hb = gcs.wait_heartbeat(1)
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.custom_mode == PX4_HOLD
    # Still answering, and only to what was valid.
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    param = gcs.send(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert param is None
    assert gcs.recv("PARAM_VALUE", 1).param_value == pytest.approx(1.5)
    stats = sim.stop()
    v = stats["vehicles"][0]
    assert v["commands"] == 2 and v["distance_m"] == 0.0 and v["setpoints"] == 0
    assert v["errors"] == 0
    assert stats["links"][0]["bad_frames"] > 1000  # the garbage was seen, and counted


def px4_offboard(gcs, vn: float, ve: float) -> None:
    assert gcs.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert gcs.command(1, M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    gcs.wait_heartbeat(1, custom_mode=PX4_HOLD, armed=True)
    gcs.stream_setpoints(lambda: gcs.velocity(1, vn, ve, 0.0, VELOCITY_MASK_MAVSDK), 0.1, 50)
    assert gcs.set_mode(1, 6) == M.MAV_RESULT_ACCEPTED


@pytest.mark.timeout(120)
def test_nan_and_inf_setpoints_are_rejected_and_never_flown(start_sim, open_gcs) -> None:
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count",
        1,
        "--scenario",
        "small",
        "--url",
        f"udpout:127.0.0.1:{port}",
        "--speedup",
        SPEEDUP,
    )
    gcs.wait_heartbeat(1)
    gcs.start_heartbeats(SPEEDUP)
    px4_offboard(gcs, 0.0, 0.0)  # hover, NaN in the unused position fields is fine

    def bad() -> None:
        for v in (math.nan, math.inf, -math.inf):
            gcs.send(
                M.MAVLink_set_position_target_local_ned_message(
                    0, 1, 1, 1, VELOCITY_MASK_MAVSDK, 0, 0, 0, v, 1.0, 0.0, 0, 0, 0, 0, 0
                )
            )
        gcs.velocity(1, 0.0, 0.0, 0.0, VELOCITY_MASK_MAVSDK)  # keeps offboard alive

    before = gcs.recv("LOCAL_POSITION_NED", 1)
    gcs.stream_setpoints(bad, 1.0, 20)
    after = gcs.recv("LOCAL_POSITION_NED", 1)
    assert math.hypot(after.x - before.x, after.y - before.y) < 0.05
    assert abs(after.vx) < 0.05 and abs(after.vy) < 0.05
    assert any("NaN or inf" in t for _, t in gcs.statustexts)
    v = sim.stop()["vehicles"][0]
    assert v["setpoints_rejected"] >= 30


@pytest.mark.timeout(120)
def test_walls_stop_the_vehicle_and_count_as_collision(start_sim, open_gcs) -> None:
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count",
        1,
        "--scenario",
        "small",
        "--url",
        f"udpout:127.0.0.1:{port}",
        "--speedup",
        SPEEDUP,
        "--ideal",  # the reported stop is compared with the wall's true place
    )
    gcs.wait_heartbeat(1)
    gcs.start_heartbeats(SPEEDUP)
    px4_offboard(gcs, 2.0, 0.0)  # north, into the room's north wall (y = 20)
    gcs.stream_setpoints(lambda: gcs.velocity(1, 2.0, 0.0, 0.0, VELOCITY_MASK_MAVSDK), 2.0, 20)
    blocked = gcs.recv("LOCAL_POSITION_NED", 1)
    assert abs(blocked.vx) < 0.1, "still moving through the wall"
    assert any("Collision" in t for _, t in gcs.statustexts)
    # It can fly away from the wall again.
    gcs.stream_setpoints(lambda: gcs.velocity(1, -1.0, 0.0, 0.0, VELOCITY_MASK_MAVSDK), 1.0, 20)
    assert gcs.recv("LOCAL_POSITION_NED", 1).x < blocked.x - 0.5
    v = sim.stop()["vehicles"][0]
    assert v["collisions"] == 1
    world = load_world("small")
    assert world.clearance([(v["position"][0], 20 - 0.25 - 0.001)])[0] > 0
    _, y0 = sim.fleet["vehicles"][0]["origin"]
    wall_y = y0 + blocked.x  # local north of the blocked point, in the scenario frame
    assert 20 - 0.25 - 0.1 <= wall_y <= 20 - 0.25 + 1e-6
