"""Simulated vehicles in one sim_vehicle process, flown by a ground station over UDP.

First at the demo's settings (``gcs demo``): 78 vehicles on one UDP link, the UWB console on
TCP with the tag at 20 Hz and every vehicle's node at 2 Hz (a reader drains it), setpoints at
10 Hz per vehicle. Then 250 vehicles without the console, on one shared link and on one link
per vehicle, setpoints at 5 Hz.

The simulator runs as a real child process at speed-up 1. This process plays the ground
station: GCS heartbeats, ARM + TAKEOFF + OFFBOARD for every vehicle, then velocity setpoints
(0x9C7) in changing directions, so the fleet flies and its obstacle scans change. It counts
what arrives: LOCAL_POSITION_NED should come at 10 Hz and OBSTACLE_DISTANCE at 5 Hz per
vehicle.

Figures: the simulator's CPU seconds per simulated second (all its threads, run loop only),
the share of late physics ticks (started more than one tick period after the deadline; the
target is ≤ 1 %), its peak resident memory, and the received message rates.
"""

from __future__ import annotations

import contextlib
import json
import math
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

REPO = Path(__file__).resolve().parent.parent
COUNT = 250
SIM_SECONDS = 40.0
DEMO_SIM_SECONDS = 40.0
MEASURE_FROM_S = 15.0  # wall seconds after start: the fleet is airborne and in offboard
PER_VEHICLE_SIM_SECONDS = 25.0
SETPOINT_HZ = 5.0


class Station:
    """A minimal ground station on one UDP port per link, for many vehicles."""

    def __init__(self, links: int) -> None:
        self.socks = _bind_consecutive(links)
        self.base_port = self.socks[0].getsockname()[1]
        self.selector = selectors.DefaultSelector()
        for k, sock in enumerate(self.socks):
            self.selector.register(sock, selectors.EVENT_READ, k)
        self.peers: dict[int, tuple[str, int]] = {}  # link index -> the simulator's address
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.decoders = [mavlink.MAVLink(None) for _ in self.socks]
        for d in self.decoders:
            d.robust_parsing = True
        self.counts: Counter[str] = Counter()
        self.systems: set[int] = set()

    def link_of(self, sysid: int) -> int:
        return 0 if len(self.socks) == 1 else sysid - 1

    def send(self, msg: mavlink.MAVLink_message, link: int) -> None:
        peer = self.peers.get(link)
        if peer is not None:
            self.socks[link].sendto(msg.pack(self.mav), peer)
            self.mav.seq = (self.mav.seq + 1) % 256

    def broadcast(self, msg: mavlink.MAVLink_message) -> None:
        for link in range(len(self.socks)):
            self.send(msg, link)

    def pump(self, seconds: float, count: bool) -> None:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            for key, _ in self.selector.select(left):
                k = key.data
                while True:
                    try:
                        data, addr = self.socks[k].recvfrom(65536)
                    except BlockingIOError:
                        break
                    self.peers[k] = addr
                    for m in self.decoders[k].parse_buffer(data) or []:
                        if count:
                            self.counts[m.get_type()] += 1
                        self.systems.add(m.get_srcSystem())

    def command(self, sysid: int, cmd: int, *params: float) -> None:
        p = list(params) + [math.nan] * (7 - len(params))
        msg = mavlink.MAVLink_command_long_message(sysid, 1, cmd, 0, *p)
        self.send(msg, self.link_of(sysid))


def _bind_consecutive(count: int) -> list[socket.socket]:
    """``count`` UDP sockets on consecutive loopback ports."""
    rng = np.random.default_rng()
    for _ in range(100):
        base = int(rng.integers(20000, 60000 - count))
        socks: list[socket.socket] = []
        try:
            for port in range(base, base + count):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind(("127.0.0.1", port))
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
                sock.setblocking(False)
        except OSError:
            for sock in socks:
                sock.close()
            continue
        return socks
    raise RuntimeError(f"no {count} consecutive free UDP ports")


def run() -> dict[str, object]:
    figures = {
        f"demo (78, UWB console, 10 Hz): {k}": v
        for k, v in _run_fleet(78, True, DEMO_SIM_SECONDS, uwb=True, setpoint_hz=10.0).items()
    }
    figures.update(_run_fleet(COUNT, True, SIM_SECONDS, uwb=False, setpoint_hz=SETPOINT_HZ))
    per_vehicle = _run_fleet(COUNT, False, PER_VEHICLE_SIM_SECONDS, uwb=False,
                             setpoint_hz=SETPOINT_HZ)  # fmt: skip
    figures.update({f"per-vehicle links: {k}": v for k, v in per_vehicle.items()})
    return figures


class UwbDrain:
    """Reads the simulated UWB console's TCP stream as gcs run's reader would, and counts it."""

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("socket://").rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=10)
        self.bytes = 0
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        with contextlib.suppress(OSError):
            while data := self.sock.recv(1 << 16):
                self.bytes += len(data)

    def close(self) -> None:
        self.sock.close()


def _run_fleet(
    count: int, shared_link: bool, sim_seconds: float, uwb: bool, setpoint_hz: float
) -> dict[str, object]:
    station = Station(1 if shared_link else count)
    if shared_link:
        where = ["--url", f"udpout:127.0.0.1:{station.base_port}"]
    else:  # PX4 SITL style: vehicle i talks to port base + i
        where = ["--url-template", f"udpout:127.0.0.1:{{{station.base_port}+i}}"]
    console = ["--uwb", "tcp:0", "--uwb-rate", "20", "--uwb-base-rate", "2"] if uwb else []
    drain = None
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "stats.json"
        fleet_path = Path(tmp) / "fleet.yaml"
        cmd = [
            sys.executable, "-m", "sim_vehicle", "--count", str(count), "--scenario", "paper",
            *where, *console, "--duration", str(sim_seconds), "--stats-json", str(stats_path),
            "--write-fleet", str(fleet_path),
        ]  # fmt: skip
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL)
        try:
            if uwb:
                deadline = time.monotonic() + 60
                while not fleet_path.exists() and time.monotonic() < deadline:
                    time.sleep(0.05)
                drain = UwbDrain(yaml.safe_load(fleet_path.read_text())["uwb"]["url"])
            figures = _drive(station, proc, count, setpoint_hz)
            proc.wait(timeout=sim_seconds + 60)
        finally:
            if proc.poll() is None:
                proc.kill()
            if drain is not None:
                drain.close()
        report = json.loads(stats_path.read_text())
    s = report["stats"]
    vehicles = report["vehicles"]
    figures.update(
        {
            "links": 1 if shared_link else count,
            "physics ticks": s["ticks"],
            "sim cpu s per simulated s": s["cpu_per_sim_s"],
            "sim late physics ticks, share": s["late_share"],
            "sim max tick lag, ms": 1000 * s["max_lag_s"],
            "sim clock slowed, s": s["clock_slip_s"],
            "sim peak RSS, MB": s["peak_rss_mb"],
            "vehicle modes at the end": dict(Counter(v["mode"] for v in vehicles)),
            "vehicles with a wall contact": sum(v["collisions"] > 0 for v in vehicles),
            "mean distance flown, m": float(np.mean([v["distance_m"] for v in vehicles])),
        }
    )
    if drain is not None:
        figures["UWB console kB per s read"] = drain.bytes / 1000 / sim_seconds
    return figures


def velocity_setpoint(sysid: int, vn: float, ve: float) -> mavlink.MAVLink_message:
    """MAVSDK's velocity-only SET_POSITION_TARGET_LOCAL_NED (type_mask 0x9C7)."""
    fields = [0.0] * 9
    fields[3:5] = vn, ve
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x9C7, *fields, 0.0, 0.0
    )


def _drive(
    station: Station, proc: subprocess.Popen[bytes], count: int, setpoint_hz: float
) -> dict[str, object]:
    rng = np.random.default_rng(1)
    start = time.monotonic()
    while len(station.peers) < len(station.socks):
        if time.monotonic() - start > 60 or proc.poll() is not None:
            raise RuntimeError("sim_vehicle did not start")
        station.pump(0.1, count=False)
    heartbeat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3)
    station.broadcast(heartbeat)
    sysids = range(1, count + 1)
    for i in sysids:
        station.command(i, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        station.command(i, mavlink.MAV_CMD_NAV_TAKEOFF)
    station.pump(4.0, count=False)
    heading = rng.uniform(0, 2 * math.pi, count)
    measured_s = 0.0
    count_from: float | None = None
    last_beat = offboard_sent = 0.0
    period = 1.0 / setpoint_hz
    while proc.poll() is None:
        now = time.monotonic() - start
        if now - last_beat >= 1.0:
            station.broadcast(heartbeat)
            last_beat = now
        heading += rng.normal(0, 0.3, count)
        for k, i in enumerate(sysids):
            vn, ve = 0.6 * math.cos(heading[k]), 0.6 * math.sin(heading[k])
            station.send(velocity_setpoint(i, vn, ve), station.link_of(i))
        if not offboard_sent and now > 6.0:
            for i in sysids:
                station.command(i, mavlink.MAV_CMD_DO_SET_MODE, 1, 6)
            offboard_sent = now
        counting = now >= MEASURE_FROM_S
        if counting and count_from is None:
            count_from = time.monotonic()
        station.pump(period, count=counting)
        if counting:
            measured_s = time.monotonic() - count_from
    c = station.counts
    return {
        "systems seen": len(station.systems),
        "LOCAL_POSITION_NED per vehicle, Hz": c["LOCAL_POSITION_NED"] / count / measured_s,
        "OBSTACLE_DISTANCE per vehicle, Hz": c["OBSTACLE_DISTANCE"] / count / measured_s,
        "HEARTBEAT per vehicle, Hz": c["HEARTBEAT"] / count / measured_s,
        "setpoints sent per vehicle, Hz": setpoint_hz,
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key:<45} {value}")
