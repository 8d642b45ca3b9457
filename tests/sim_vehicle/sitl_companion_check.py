"""Runs inside a private network namespace (``unshare -n``) for test_companion_sitl.py.

``python -m tests.sim_vehicle.sitl_companion_check ARDUCOPTER OUT_DIR MODE`` starts two
ArduCopter SITL instances (``gcs sitl``), then for MODE

* ``lidar``: the companion (UWB console on, fleet file written) and, on each SITL's ground
  station port, a pymavlink ground station that sends heartbeats (ArduPilot forwards a
  broadcast only to channels it has heard from) and records OBSTACLE_DISTANCE of the
  companion component and ATTITUDE; then the UWB console's frames through ``UwbReader``;
* ``fence``: ``--upload-fence`` (fence, PRX1_TYPE = 10, reboot), then DISTANCE_SENSOR of the
  autopilot's SITL proximity sensor on the ground station port;

and writes what it saw to ``OUT_DIR/result.json`` for the test to judge. Every process it
started is stopped on the way out.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import yaml
from pymavlink import mavutil

from tests.util import module_command, subprocess_env, terminate

COMPID = 196
GCS_PORTS = (5760, 5770)


def _wait_file(path: Path, proc: subprocess.Popen, log: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            raise SystemExit(f"{proc.args[:4]} exited early:\n{log.read_text()[-3000:]}")
        if time.monotonic() > deadline:
            raise SystemExit(f"{path} not written after {timeout:g} s:\n{log.read_text()[-3000:]}")
        time.sleep(0.2)


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    with log.open("w") as f:
        return subprocess.Popen(cmd, env=subprocess_env(), stdout=f, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> None:
    terminate(proc, 15)


def _ground_stations() -> list[mavutil.mavfile]:
    return [
        mavutil.mavlink_connection(
            f"tcp:127.0.0.1:{port}", source_system=255, source_component=190, autoreconnect=True
        )
        for port in GCS_PORTS
    ]


def _listen(
    conns: list[mavutil.mavfile], seconds: float, want: set[str], streams: tuple[int, ...] = (30,)
) -> list[dict]:
    """Messages of the types in ``want`` on every connection (system i + 1 on connection i),
    as dicts with their source; heartbeats and SET_MESSAGE_INTERVAL for ``streams`` (default
    ATTITUDE, 5 Hz) go out every second (SITL sends a TCP client nothing unasked)."""
    seen = []
    end = time.monotonic() + seconds
    next_hb = 0.0
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_hb:
            for sysid, c in enumerate(conns, start=1):
                c.mav.heartbeat_send(6, 8, 0, 0, 4)  # GCS, autopilot invalid, active
                for msgid in streams:
                    c.mav.command_long_send(sysid, 1, 511, 0, msgid, 200_000, 0, 0, 0, 0, 0)
            next_hb = now + 1.0
        for c in conns:
            msg = c.recv_match(blocking=False)
            while msg is not None:
                if msg.get_type() in want:
                    d = msg.to_dict()
                    d["src"] = [msg.get_srcSystem(), msg.get_srcComponent()]
                    d["t"] = now
                    seen.append(d)
                msg = c.recv_match(blocking=False)
        time.sleep(0.01)
    return seen


def lidar(out: Path, fleet: Path, result: dict) -> None:
    fleet_out = out / "companion-fleet.yaml"
    comp = _start(
        module_command(
            "sim_vehicle.companion", "--fleet", fleet, "--uwb", "tcp:0", "--write-fleet", fleet_out
        ),
        out / "companion.log",
    )
    try:
        _wait_file(fleet_out, comp, out / "companion.log", 30)
        conns = _ground_stations()
        msgs = _listen(conns, 25.0, {"OBSTACLE_DISTANCE", "ATTITUDE", "HEARTBEAT"})
        result["obstacle_distance"] = [
            m for m in msgs if m["mavpackettype"] == "OBSTACLE_DISTANCE"
        ][-40:]
        result["attitude"] = [m for m in msgs if m["mavpackettype"] == "ATTITUDE"][-20:]
        result["companion_heartbeats"] = sum(
            1 for m in msgs if m["mavpackettype"] == "HEARTBEAT" and m["src"][1] == COMPID
        )
        for c in conns:
            c.close()
        from uwb_driver import UwbReader

        uwb = yaml.safe_load(fleet_out.read_text())["uwb"]
        result["uwb_entry"] = uwb
        frames = []
        with UwbReader(uwb["url"], protocol=uwb["protocol"], connect_timeout_s=5) as reader:
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                f = reader.recv(timeout=0.5)
                if f is not None:
                    frames.append(
                        {
                            "id": f.id,
                            "kind": f.kind,
                            "role": int(f.role),
                            "position": None if f.pose is None else list(f.pose.position_m),
                            "ranges": {n.id: n.dis_m for n in f.nodes},
                        }
                    )
        result["uwb_frames"] = frames
    finally:
        _stop(comp)
        result["companion_log"] = (out / "companion.log").read_text()[-3000:]


def fence(out: Path, fleet: Path, result: dict) -> None:
    # No ground station during the upload: the uploader itself must release each rebooted
    # SITL, which waits for a connection on SERIAL0 before it opens SERIAL1.
    up = subprocess.run(
        module_command("sim_vehicle.companion", "--fleet", fleet, "--upload-fence"),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    result["upload_status"] = up.returncode
    result["upload_output"] = up.stdout + up.stderr
    conns = _ground_stations()
    msgs: list[dict] = []
    end = time.monotonic() + 90.0  # the fence loads once the EKF has its origin (~25 s)
    while time.monotonic() < end:
        msgs += _listen(conns, 5.0, {"DISTANCE_SENSOR", "SIMSTATE"}, streams=(132, 164))
        sectors = {
            (m["src"][0], m["orientation"])
            for m in msgs
            if m["mavpackettype"] == "DISTANCE_SENSOR" and m["orientation"] < 8
        }
        if len(sectors) == 16:
            break
    result["distance_sensor"] = [m for m in msgs if m["mavpackettype"] == "DISTANCE_SENSOR"][-64:]
    result["simstate"] = [m for m in msgs if m["mavpackettype"] == "SIMSTATE"][-20:]
    for c in conns:
        c.close()


def main() -> int:
    binary, out, mode = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    fleet = out / "fleet.yaml"
    sitl = _start(
        module_command(
            "gcs", "sitl", "--ardupilot", binary, "--count", "2", "--scenario", "small",
            "--write-fleet", fleet, "--dir", out / "sitl",
        ),
        out / "sitl.log",
    )  # fmt: skip
    result: dict = {}
    try:
        _wait_file(fleet, sitl, out / "sitl.log", 90)
        result["fleet"] = yaml.safe_load(fleet.read_text())
        {"lidar": lidar, "fence": fence}[mode](out, fleet, result)
    finally:
        _stop(sitl)
        with contextlib.suppress(OSError):
            (out / "result.json").write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
