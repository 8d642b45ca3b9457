"""Links, URLs, speed-up, injected faults and the command line, with real sockets."""

from __future__ import annotations

import argparse
import asyncio
import signal
import socket
import subprocess
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_vehicle.cli import build_parser, vehicle_urls
from sim_vehicle.urls import UrlError, expand_template, parse_url
from tests.util import free_port, module_command, subprocess_env

M = mavlink


def args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def test_default_urls_follow_px4_sitl_and_templates_are_safe() -> None:
    urls = vehicle_urls(args("--count", "3"))
    assert [str(u) for u in urls] == [f"udpout:127.0.0.1:{14540 + i}" for i in range(3)]
    assert [str(u.peer()) for u in urls] == [f"udpin:127.0.0.1:{14540 + i}" for i in range(3)]
    shared = vehicle_urls(args("--count", "3", "--url", "udpin:0.0.0.0:14550"))
    assert len(set(shared)) == 1 and str(shared[0].peer()) == "udpout:127.0.0.1:14550"
    assert str(expand_template("tcpin:127.0.0.1:{5760+10*i}", 2)) == "tcpin:127.0.0.1:5780"
    assert str(parse_url("tcp:localhost:5760").peer()) == "tcpin:localhost:5760"
    assert str(parse_url("udp:127.0.0.1:14550").peer()) == "udpout:127.0.0.1:14550"
    for evil in (
        "udpout:h:{__import__('os').system('true')}",
        "udpout:h:{i.real}",
        "udpout:h:{2**100}",
        "udpout:h:{(lambda: 1)()}",
        "udpout:h:{i/0}",
    ):
        with pytest.raises(UrlError, match="template expression"):
            expand_template(evil, 1)
    with pytest.raises(UrlError, match="division by zero"):
        expand_template("udpout:h:{1//i}", 0)
    with pytest.raises(UrlError, match="unknown scheme"):
        parse_url("serial:/dev/ttyUSB0:57600")
    with pytest.raises(UrlError, match="same URL"):
        vehicle_urls(args("--count", "2", "--url-template", "udpout:127.0.0.1:14000"))


def run_cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        module_command("sim_vehicle", *argv),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_bad_arguments_give_clear_errors(tmp_path) -> None:
    (tmp_path / "bad.key").write_text("not a key")
    cases = {
        ("--scenario", "nowhere"): "unknown scenario 'nowhere'",
        ("--count", "300"): "--count 300",
        ("--signing-key", str(tmp_path / "bad.key")): "32 raw bytes or 64 hex",
        ("--url-template", "udpout:127.0.0.1:{open('x')}"): "template expression",
        ("--loss", "1.5"): "loss 1.5",
    }
    for argv, message in cases.items():
        done = run_cli(*argv, "--duration", "1")
        assert done.returncode == 2, (argv, done.stderr)
        assert message in done.stderr, (argv, done.stderr)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        done = run_cli("--url", f"udpin:127.0.0.1:{port}", "--scenario", "small", "--duration", "1")
    assert done.returncode == 2 and "cannot open link" in done.stderr


def free_tcp_pair() -> int:
    for _ in range(50):
        p = free_port(socket.SOCK_STREAM)
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", p + 10))
        except OSError:
            continue
        return p
    raise AssertionError("no free TCP port pair")


@pytest.mark.timeout(120)
def test_tcp_template_gives_one_link_per_vehicle(start_sim, open_gcs) -> None:
    base = free_tcp_pair()
    sim = start_sim(
        "--count",
        2,
        "--flavor",
        "ardupilot",
        "--scenario",
        "small",
        "--url-template",
        f"tcpin:127.0.0.1:{{{base}+10*i}}",
        "--speedup",
        5,
    )
    urls = [v["url"] for v in sim.fleet["vehicles"]]
    assert urls == [f"tcp:127.0.0.1:{base}", f"tcp:127.0.0.1:{base + 10}"]
    for sysid, url in enumerate(urls, start=1):
        gcs = open_gcs(url)
        hb = gcs.wait_heartbeat(sysid)
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert gcs.command(sysid, M.MAV_CMD_REQUEST_MESSAGE, 148) == M.MAV_RESULT_ACCEPTED
        gcs.recv("AUTOPILOT_VERSION", sysid)
        # Only this vehicle is on this link.
        seen = {m.get_srcSystem() for m in gcs.drain(0.5) if m.get_type() == "HEARTBEAT"}
        assert seen <= {sysid}
    sim.stop()


@pytest.mark.timeout(120)
def test_speedup_runs_simulated_time_faster(start_sim, open_gcs) -> None:
    speedup = 8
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
        speedup,
    )
    first = gcs.recv("LOCAL_POSITION_NED", 1)
    # Start from the freshest sample: older ones may wait in the socket buffer.
    for m in gcs.drain(0.3):
        if m.get_type() == "LOCAL_POSITION_NED":
            first = m
    t0 = time.monotonic()
    time.sleep(2.0)
    gcs.conn.recv_match(blocking=False)
    last = first
    for m in gcs.drain(0.3):
        if m.get_type() == "LOCAL_POSITION_NED":
            last = m
    wall = time.monotonic() - t0
    ratio = (last.time_boot_ms - first.time_boot_ms) / 1000 / wall
    # Never much faster than asked (one message period of slack at each end); on a busy
    # machine it may lag, but not by half.
    assert 0.5 * speedup <= ratio <= 1.25 * speedup, ratio
    stats = sim.stop()["stats"]
    assert stats["sim_s"] / stats["wall_s"] == pytest.approx(speedup, rel=0.5)


@pytest.mark.timeout(120)
def test_loss_and_latency_act_on_both_directions(start_sim, open_gcs) -> None:
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count",
        1,
        "--scenario",
        "small",
        "--url",
        f"udpout:127.0.0.1:{port}",
        "--latency",
        250,
        "--loss",
        0.3,
        "--speedup",
        1,
    )
    gcs.recv("HEARTBEAT", 1)
    # Latency: a command's round trip takes at least twice the one-way latency.
    rtts: list[float] = []
    attempts = 0
    while len(rtts) < 2 and attempts < 16:  # each try survives 30 % loss twice: p ≈ 0.49
        attempts += 1
        t0 = time.monotonic()
        try:
            gcs.command(1, M.MAV_CMD_REQUEST_MESSAGE, 148, timeout=2.0, tries=1)
        except AssertionError:
            continue  # lost one way or the other
        rtts.append(time.monotonic() - t0)
    assert rtts and min(rtts) >= 0.5
    # Loss: LOCAL_POSITION_NED is sent at 10 Hz; about 30 % must go missing.
    msgs = [m for m in gcs.drain(4.0) if m.get_type() == "LOCAL_POSITION_NED"]
    assert 15 <= len(msgs) <= 36
    for _ in range(100):  # and about 30 % of what the vehicle is sent
        gcs.heartbeat()
        time.sleep(0.01)
    gcs.drain(1.0)
    received = sim.stop()["vehicles"][0]["rx"] - attempts
    assert 50 <= received <= 90, received


@pytest.mark.timeout(60)
def test_ctrl_c_stops_cleanly_with_a_summary(tmp_path) -> None:
    port = free_port()
    fleet = tmp_path / "fleet.yaml"
    proc = subprocess.Popen(
        module_command(
            "sim_vehicle",
            "--count",
            "3",
            "--scenario",
            "small",
            "--url",
            f"udpout:127.0.0.1:{port}",
            "--write-fleet",
            str(fleet),
        ),
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 30
    while not fleet.exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] in (["1"], ["2"], ["3"])]
    assert [r[0] for r in rows] == ["1", "2", "3"], out
    assert "late" in out and "peak RSS" in out


@pytest.mark.timeout(60)
def test_other_tasks_see_the_true_fleet_state_in_the_same_loop() -> None:
    from sim_vehicle.cli import SimVehicleApp

    port = free_port()
    app = SimVehicleApp(
        args(
            "--count",
            "2",
            "--scenario",
            "small",
            "--url",
            f"udpout:127.0.0.1:{port}",
            "--speedup",
            "20",
            "--duration",
            "2",
        )
    )
    seen = []
    app.simulator.add_periodic(
        0.1, lambda t: seen.append((t, app.fleet.pos.copy(), app.fleet.motors.copy()))
    )
    assert asyncio.run(app.run()) == 0
    assert len(seen) == pytest.approx(20, abs=1)
    t, pos, armed = seen[-1]
    assert t == pytest.approx(2.0, abs=0.05) and pos.shape == (2, 3) and not armed.any()
    assert np.allclose(pos[:, :2], app.fleet.origin)


@pytest.mark.timeout(120)
def test_flap_stops_heartbeats_both_ways_and_they_resume(start_sim, open_gcs) -> None:
    """``--flap 3:1.5``: every 3 simulated seconds the link is down for 1.5 s; nothing comes
    through either way, then the vehicle is heard again."""
    port = free_port()
    gcs = open_gcs(f"udpin:127.0.0.1:{port}")
    sim = start_sim(
        "--count", 1, "--scenario", "small", "--url", f"udpout:127.0.0.1:{port}",
        "--flap", "3:1.5", "--seed", 5,
    )  # fmt: skip
    gcs.recv("HEARTBEAT", 1)
    gcs.start_heartbeats(10.0)  # the vehicle's side: these are dropped while the link is down
    beats: list[float] = []  # wall arrival times
    stamps: list[int] = []  # LOCAL_POSITION_NED time_boot_ms: the simulated clock, 10 Hz
    end = time.monotonic() + 12.0  # the first outage may start as late as 4.5 s
    while time.monotonic() < end:
        m = gcs.conn.recv_match(blocking=True, timeout=0.1)
        if m is None or m.get_srcSystem() != 1:
            continue
        if m.get_type() == "HEARTBEAT":
            beats.append(time.monotonic())
        elif m.get_type() == "LOCAL_POSITION_NED":
            stamps.append(m.time_boot_ms)
    gcs.stop_heartbeats()
    gaps = np.diff(stamps) / 1000.0
    outages = np.flatnonzero(gaps > 1.2)  # 1.5 s down, less a sample period either side
    # At least two outages in 12 s, each ended by a message (a gap has one after it), none
    # longer than the outage: the link comes back.
    assert outages.size >= 2, gaps.round(2).tolist()
    assert gaps.max() < 2.0, gaps.round(2).tolist()
    # Heartbeats (1 Hz) stop too, for well over a second, and come again after.
    beat_gaps = np.diff(beats)
    assert beat_gaps.max() > 1.4 and beats[-1] - beats[int(np.argmax(beat_gaps))] > 1.4, beat_gaps
    link = sim.stop()["links"][0]
    assert link["flapped_tx"] > 0 and link["flapped_rx"] > 0, link  # both ways
    assert link["lost_tx"] == 0 and link["lost_rx"] == 0, link  # no random loss asked for


def test_flap_argument_is_checked() -> None:
    from sim_vehicle.links import Faults

    for bad in ("3", "3:3", "3:0", "x:1", "nan:1", "3:-1"):
        with pytest.raises(ValueError, match="PERIOD_S:DOWN_S"):
            Faults(flap_text=bad)
    faults = Faults(seed=5, flap_text="10:2")
    assert faults.flap is not None and 5.0 <= faults.flap.first_s <= 15.0
    assert not faults.down()  # no clock yet: never down
    t = [0.0]
    faults.clock = lambda: t[0]
    first = faults.flap.first_s
    schedule = [(-0.01, False), (0.0, True), (1.99, True), (2.01, False), (10.5, True)]
    for at, down in [*schedule, (12.5, False)]:
        t[0] = first + at
        assert faults.down() is down, at
    assert Faults(seed=5, flap_text="10:2").flap == faults.flap  # seeded
    assert Faults(seed=6, flap_text="10:2").flap != faults.flap
