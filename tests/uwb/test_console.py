"""Simulated LinkTrack console: frames per role and rate, true ranges, pty and TCP serving."""

from __future__ import annotations

import itertools
import math
import os
import socket
import stat
import subprocess
import time
from collections import Counter

import numpy as np
import pytest

from sim_vehicle.uwb_console import ConsoleEngine, NodeState, TagWalk, UwbConsole
from tests.util import module_command, subprocess_env
from tests.uwb.standin import error_model
from uwb_driver import Role, UwbReader
from uwb_driver.protocols.nlink import NlinkDecoder


def test_engine_sends_nodeframe3_for_tags_and_nodeframe2_for_base_stations(make_engine) -> None:
    # The ideal model: exact LOS ranges and an exact hint, so the framing can be checked.
    engine: ConsoleEngine = make_engine(
        ideal=True, los_sigma_m=0.0, tag_rate_hz=20.0, base_rate_hz=2.0
    )
    decoder = NlinkDecoder()
    frames = []
    duration, tick = 10.0, engine.tick_s
    for k in range(round(duration / tick)):
        frames += decoder.feed(engine.step(k * tick), rx_time=k * tick)
    assert not decoder.errors and decoder.buffered == 0
    counts = Counter((f.kind, f.role) for f in frames)
    n_base = len(engine.nodes.base)
    assert counts[("nodeframe3", Role.TAG)] == pytest.approx(20 * duration, abs=2)
    assert counts[("nodeframe2", Role.ANCHOR)] == pytest.approx(2 * duration * n_base, abs=n_base)
    assert set(counts) == {("nodeframe3", Role.TAG), ("nodeframe2", Role.ANCHOR)}
    # Ranges are the true 3-D distances (σ = 0), in mm; times are simulated ms.
    for f in frames[-40:]:
        t = f.system_time_ms / 1000.0
        truth = engine.nodes(t)
        here = np.array(truth[f.id].position_m)
        assert {n.id for n in f.nodes} == set(truth) - {f.id}
        for n in f.nodes:
            assert n.role == truth[n.id].role
            d = np.linalg.norm(np.array(truth[n.id].position_m) - here)
            los = engine.world.line_of_sight(here[:2], np.array(truth[n.id].position_m[:2]))[0]
            if los:
                assert n.dis_m == pytest.approx(d, abs=1e-3)
                assert not n.nlos_hint
            else:  # biased up; the hint survives NLink's 0.5 dB RSSI steps to within a step
                assert n.dis_m >= d - 1e-3
                assert n.rx_rssi_dbm - n.fp_rssi_dbm >= 6.0 - 0.5
        if f.kind == "nodeframe2":
            assert f.pose.position_m == pytest.approx(tuple(here), abs=1e-3)


def test_out_of_range_and_dropped_links_are_left_out(small_world) -> None:
    far = {1: NodeState(Role.ANCHOR, (1.0, 1.0, 0.1)), 2: NodeState(Role.TAG, (19.0, 19.0, 1.2))}
    engine = ConsoleEngine(small_world, lambda t: far, error_model(max_range_m=5.0))
    frames = [f for k in range(40) for f in engine.frames(k * engine.tick_s)]
    assert frames and all(f.nodes == () for f in frames)


def test_engine_names_a_bad_node_position(small_world) -> None:
    flat = {1: NodeState(Role.ANCHOR, (1.0, 1.0)), 2: NodeState(Role.TAG, (3.0, 3.0))}
    engine = ConsoleEngine(small_world, lambda t: flat, error_model())
    with pytest.raises(ValueError, match=r"finite \(x, y, z\)"):
        engine.step(0.0)


def test_tag_walk_follows_its_path_and_loops_back() -> None:
    walk = TagWalk([(0.0, 0.0), (10.0, 0.0), (10.0, 5.0)], speed_m_s=1.0, loop=True)
    assert walk.position(5.0) == (5.0, 0.0)
    assert walk.position(12.0) == (10.0, 2.0)
    total = 10 + 5 + math.hypot(10, 5)
    assert walk.position(total + 5.0) == pytest.approx((5.0, 0.0))
    once = TagWalk([(0.0, 0.0), (2.0, 0.0)], speed_m_s=1.0, loop=False)
    assert once.position(100.0) == (2.0, 0.0)
    assert TagWalk([(3.0, 4.0)], speed_m_s=0.0, loop=True).position(9.0) == (3.0, 4.0)


def test_engine_refuses_bad_rates(small_world) -> None:
    with pytest.raises(ValueError, match="tag_rate_hz"):
        ConsoleEngine(small_world, lambda t: {}, error_model(), tag_rate_hz=0.0)
    with pytest.raises(ValueError, match="tcp:PORT"):
        UwbConsole(ConsoleEngine(small_world, lambda t: {}, error_model()), "udp:5")


def _frames(reader: UwbReader, count: int, timeout: float = 20.0) -> list:
    deadline = time.monotonic() + timeout
    got = []
    while len(got) < count and time.monotonic() < deadline:
        frame = reader.recv(timeout=0.5)
        if frame is not None:
            got.append(frame)
    assert len(got) == count, f"only {len(got)} frames within {timeout} s"
    return got


def test_console_on_a_pty_feeds_the_reader(make_console) -> None:
    console = make_console("pty")
    assert console.pty_path and stat.S_ISCHR(os.stat(console.pty_path).st_mode)
    with UwbReader(console.serve_url) as reader:
        frames = _frames(reader, 60)
        assert not reader.errors  # whole frames only, every checksum good
    assert {f.kind for f in frames} == {"nodeframe2", "nodeframe3"}
    times = [f.rx_time for f in frames]
    assert times == sorted(times) and times[-1] <= time.monotonic()
    tag_times = [f.system_time_ms for f in frames if f.role == Role.TAG]
    assert all(b - a == 50 for a, b in itertools.pairwise(tag_times))


def test_console_on_tcp_feeds_the_reader(make_console) -> None:
    console = make_console("tcp:0")
    assert console.serve_url.startswith("socket://127.0.0.1:") and console.pty_path is None
    with UwbReader(console.serve_url) as reader:
        frames = _frames(reader, 40)
        assert not reader.errors
    assert {f.role for f in frames} == {Role.TAG, Role.ANCHOR}


def test_speedup_counts_time_in_simulated_seconds(make_console) -> None:
    console = make_console("tcp:0", speedup=10.0)
    with UwbReader(console.serve_url) as reader:
        frames = [f for f in _frames(reader, 120) if f.role == Role.TAG]
    sim = (frames[-1].system_time_ms - frames[0].system_time_ms) / 1000.0
    wall = frames[-1].rx_time - frames[0].rx_time
    assert sim == pytest.approx(0.05 * (len(frames) - 1))
    assert wall < sim / 3  # ≈ sim / 10, with room for a loaded machine


def test_standalone_console_serves_a_scenario(tmp_path) -> None:
    pytest.importorskip("sim_vehicle.uwb_model", reason="the UWB error model is not merged yet")
    from tests.util import free_port

    port = free_port(socket.SOCK_STREAM)
    cmd = module_command("sim_vehicle.uwb_console", "--scenario", "small", "--serve",
                         f"tcp:{port}", "--rate", "25")  # fmt: skip
    proc = subprocess.Popen(cmd, env=subprocess_env(), stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert f"serving nlink at socket://127.0.0.1:{port}" in line
        with UwbReader(line.split()[-1]) as reader:
            frames = _frames(reader, 50)
        assert any(f.role == Role.TAG and f.id == 200 for f in frames)
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) == 0


def test_step_bytes_are_the_frames_encoded_one_by_one(small_world) -> None:
    """step(t) (arrays, batch encoders) writes exactly the scalar encoders' bytes of frames(t),
    for the same seed: with dropouts, nodes that leave and come back, a late joiner and a node
    that changes role, moving nodes (NodeFrame2 velocities) and ticks that fall between reports."""
    from uwb_driver.protocols.nlink import encode_nodeframe2, encode_nodeframe3

    rng = np.random.default_rng(4)
    start = rng.uniform(1.0, 19.0, (12, 2))
    start = start[small_world.is_free(start)]

    def nodes(t: float) -> dict[int, NodeState]:
        k = round(t * 40)
        out = {}
        for i, (x, y) in enumerate(start):
            nid = 3 * i + 1
            if (nid == 4 and 10 < k < 30) or (nid == 7 and k < 25):
                continue  # 4 leaves and comes back, 7 joins late
            role = Role.TAG if i < 2 or (nid == 10 and k > 40) else Role.ANCHOR if i < 6 else 0
            out[nid] = NodeState(role, (x + 0.01 * k * (i % 3), y, 1.0 + 0.1 * i))
        return out

    engines = [
        ConsoleEngine(small_world, nodes, error_model(dropout_probability=0.2), seed=9,
                      tag_rate_hz=25.0, base_rate_hz=4.0)
        for _ in range(2)
    ]  # fmt: skip
    sent, last, moving = 0, {}, 0
    for k in range(80):
        t = k * 0.025
        frames = engines[0].frames(t)
        expected = b"".join(
            encode_nodeframe3(f) if f.kind == "nodeframe3" else encode_nodeframe2(f) for f in frames
        )
        assert engines[1].step(t) == expected, t
        sent += len(frames)
        for f in frames:  # velocity: from the position in the node's previous NodeFrame2
            if f.kind != "nodeframe2":
                continue
            here = np.array(f.pose.position_m)
            vel = (0.0, 0.0, 0.0)
            if f.id in last:
                vel = tuple(((here - last[f.id][1]) / (t - last[f.id][0])).tolist())
            assert f.pose.velocity_m_s == vel
            moving += any(vel)
            last[f.id] = (t, here)
    assert sent > 100 and moving > 10
