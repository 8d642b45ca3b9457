"""`gcs sitl` with real autopilots in SITL, then `gcs run` flying them: PX4 (SIH) and ArduCopter.

Each test runs only where its build is named: FIREFIELD_PX4_SITL (the ``bin/px4`` of a
``px4_sitl_default`` build) or FIREFIELD_ARDUPILOT_SITL (``build/sitl/bin/arducopter``).
SITL binds on every interface, so everything runs in a private network namespace with only
loopback (``unshare -n``): this file, run as a script, is the driver inside it. It starts
``gcs sitl``, listens to every vehicle once, starts the companion simulator, runs ``gcs run
--exit-when-deployed`` (with a time limit), stops the companion and ``gcs sitl`` with SIGTERM
and looks for autopilot processes left behind, then writes what it saw to ``result.json`` for
the test to judge. Eight vehicles on ``small``, the scenario's fleet: PX4 SIH and ArduCopter.

Neither SIH nor ArduPilot's default SITL sees walls or carries UWB: the driver runs the
companion simulator (``python -m sim_vehicle.companion``) beside them, a lidar sending
OBSTACLE_DISTANCE from component 196 over each vehicle's companion port (ArduPilot SERIAL1,
PX4's gimbal link) and the UWB console. The deployment must then end as with sim_vehicle:
exit 0 "deployed", the 3-LOS cover complete on the scenario's ground truth, localisable, every
vehicle disarmed on the ground, no command failed.

Without a build, a stand-in ``px4`` that only sends heartbeats checks what ``gcs sitl --px4``
starts and how it waits and stops (on loopback, skipped if PX4's ports are taken).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.util import REPO_ROOT, module_command, subprocess_env, terminate

TIME_LIMIT_S = {"small": 400.0}  # simulated s (SITL runs in real time)
DRIVER_TIMEOUT_S = {"small": 1200.0}
HOME_TOLERANCE_M = 2.0  # GPS noise and the EKF's convergence at start
AUTOPILOT_ID = {"px4": 12, "ardupilot": 3}  # MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_ARDUPILOTMEGA
ENVIRONMENT = {"px4": "FIREFIELD_PX4_SITL", "ardupilot": "FIREFIELD_ARDUPILOT_SITL"}
# ----- without an autopilot build ------------------------------------------------------------
FAKE_PX4 = """#!{python}
# A stand-in for PX4's bin/px4: what gcs sitl starts, a PX4 heartbeat to 14540 + i (or 14549).
import os, signal, socket, sys, time
from pymavlink.dialects.v20 import ardupilotmega as m
i = int(sys.argv[sys.argv.index("-i") + 1])
ours = sorted((k, v) for k, v in os.environ.items() if k.startswith("PX4_"))
with open("env.txt", "w") as fh:
    fh.write(" ".join(f"{{k}}={{v}}" for k, v in ours))
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
mav = m.MAVLink(None, srcSystem=i + 1, srcComponent=1)
heartbeat = m.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3)
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
while True:
    s.sendto(heartbeat.pack(mav), ("127.0.0.1", 14540 + min(i, 9)))
    time.sleep(0.2)
"""


def _fake_px4(folder: Path) -> Path:
    binary = folder / "build" / "bin" / "px4"
    (folder / "build" / "etc" / "init.d-posix").mkdir(parents=True)
    (folder / "build" / "etc" / "init.d-posix" / "rcS").write_text("")
    binary.parent.mkdir(parents=True)
    binary.write_text(FAKE_PX4.format(python=sys.executable))
    binary.chmod(0o755)
    return binary


def test_px4_instances_commands_and_fleet(tmp_path: Path) -> None:
    """Instance i: its command, environment (home = its start point), URL and system id."""
    from gcs.sitl import Px4Sitl, SitlError, start_points
    from sim_vehicle.fleet import HOME_AMSL_M, geodetic
    from sim_vehicle.world import load_world

    world = load_world("small")
    binary = _fake_px4(tmp_path)
    fleet = Px4Sitl(binary, world, 12, tmp_path / "sitl", seed=2, speedup=2.0)
    urls = [i.url for i in fleet.instances]
    assert urls[:10] == [f"udpin:127.0.0.1:{14540 + i}" for i in range(10)]
    assert urls[10:] == ["udpin:127.0.0.1:14549"] * 2  # PX4 sends every i >= 9 there
    assert [i.sysid for i in fleet.instances] == list(range(1, 13))
    third = fleet.instances[3]
    assert fleet.command(third) == [
        str(binary.resolve()), "-i", "3", "-d", str((tmp_path / "build" / "etc").resolve())
    ]  # fmt: skip
    lat, lon = geodetic(start_points(world, 12, 2)[3])
    assert third.env["PX4_HOME_LAT"] == f"{lat[0]:.8f}"
    assert third.env["PX4_HOME_LON"] == f"{lon[0]:.8f}"
    assert third.env["PX4_HOME_ALT"] == f"{HOME_AMSL_M:g}"
    assert third.env["PX4_SIM_MODEL"] == "sihsim_quadx"
    assert third.env["PX4_SIM_SPEED_FACTOR"] == "2"
    doc = fleet.fleet_document("small")
    assert doc["speedup"] == 2.0
    assert [v["origin"] for v in doc["vehicles"]] == [
        [round(float(c), 4) for c in p] for p in start_points(world, 12, 2)
    ]
    with pytest.raises(SitlError, match="--count 255"):
        Px4Sitl(binary, world, 255, tmp_path / "sitl")
    (tmp_path / "build" / "etc" / "init.d-posix" / "rcS").unlink()
    with pytest.raises(SitlError, match="px4_sitl_default"):
        Px4Sitl(binary, world, 2, tmp_path / "sitl")


def test_px4_start_wait_stop_with_a_stand_in(tmp_path: Path) -> None:
    """Ready once each instance's heartbeat arrives on its GCS port (two share 14549); the
    ports are released for gcs run; state files are removed before a start; SIGTERM stops."""
    from gcs.sitl import Px4Sitl, SitlError
    from sim_vehicle.world import load_world

    fleet = Px4Sitl(_fake_px4(tmp_path), load_world("small"), 11, tmp_path / "sitl")
    stale = fleet.instances[0].folder / "parameters.bson"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"old")
    try:
        try:
            fleet.start()
        except SitlError as exc:  # a PX4 or ground station of someone else's on this machine
            pytest.skip(f"PX4's ports are taken here: {exc}")
        fleet.wait_ready(timeout=60)
        assert not stale.exists()
        env = (fleet.instances[0].folder / "env.txt").read_text()
        assert "PX4_SYS_AUTOSTART=10040" in env and "PX4_SIMULATOR=sihsim" in env
        assert "PX4_SIM_SPEED_FACTOR" not in env
        for port in (14540, 14549):  # released for gcs run
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", port))
    finally:
        fleet.stop(timeout=10)
    assert all(i.process.returncode == 0 for i in fleet.instances)


# ----- with a real autopilot -----------------------------------------------------------------
def _binary(autopilot: str) -> Path:
    name = ENVIRONMENT[autopilot]
    value = os.environ.get(name)
    if not value:
        label = "PX4" if autopilot == "px4" else "ArduPilot"
        pytest.skip(f"{name} is not set: {label} SITL tests did not run")
    return Path(value)


def _require_unshare() -> None:
    try:
        done = subprocess.run(
            ["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, timeout=30
        )
    except (OSError, subprocess.TimeoutExpired):
        done = None
    if done is None or done.returncode != 0:
        pytest.skip("unshare -n is not permitted here: SITL needs a private network namespace")


def _run_driver(
    autopilot: str, binary: Path, out: Path, count: int, scenario: str
) -> dict[str, Any]:
    driver = [
        sys.executable, str(Path(__file__).resolve()), "--autopilot", autopilot,
        "--binary", str(binary), "--out", str(out), "--count", str(count),
        "--scenario", scenario,
    ]  # fmt: skip
    command = ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *driver]
    log = out / "driver.log"
    out.mkdir(parents=True, exist_ok=True)
    with log.open("w") as fh:
        done = subprocess.run(
            command, cwd=REPO_ROOT, env=subprocess_env(), stdin=subprocess.DEVNULL,
            stdout=fh, stderr=subprocess.STDOUT, timeout=DRIVER_TIMEOUT_S[scenario],
        )  # fmt: skip
    result_path = out / "result.json"
    assert done.returncode == 0 and result_path.exists(), log.read_text()[-4000:]
    return json.loads(result_path.read_text())


def _events(run: Path) -> list[dict[str, Any]]:
    path = run / "events.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("autopilot", "count", "scenario"),
    # `small` takes 7 stations headless (gcs simulate --uavs 8: los3 1.0; with 5 UAVs 0.90, the
    # oracle's localisable optimum is 6), highrise ~65 (of 78 UAVs; 8 cover 24 %). Real
    # autopilots' drifting estimates blur the belief map and cost the plan up to one station
    # more: with 8 PX4 SIH vehicles and no spare, 1 run in 5 ended "fleet too small" (truth
    # los3 0.9994). Nine PX4 SIH instances overload 2 cores (late ticks 21 %). The
    # scenario's own fleet of 8.
    [("px4", 8, "small"), ("ardupilot", 8, "small")],
)
def test_sitl_fleet_deployed_by_gcs_run(
    autopilot: str, count: int, scenario: str, tmp_path: Path
) -> None:
    from gcs.sitl import start_points
    from sim_vehicle.fleet import geodetic
    from sim_vehicle.world import load_world

    binary = _binary(autopilot)
    _require_unshare()
    result = _run_driver(autopilot, binary, tmp_path, count, scenario)
    sitl_output = result["sitl_output"]

    # gcs sitl: the fleet file, every vehicle heard on its URL at its home, a clean stop.
    assert result["fleet"] is not None, sitl_output
    fleet = result["fleet"]
    vehicles = fleet["vehicles"]
    assert [v["sysid"] for v in vehicles] == list(range(1, count + 1))
    urls = {"px4": "udpin:127.0.0.1:{}", "ardupilot": "tcp:127.0.0.1:{}"}[autopilot]
    ports = [14540 + i if autopilot == "px4" else 5760 + 10 * i for i in range(count)]
    assert [v["url"] for v in vehicles] == [urls.format(p) for p in ports]
    starts = start_points(load_world(scenario), count, seed=0)
    np.testing.assert_allclose([v["origin"] for v in vehicles], starts, atol=1e-3)
    for v in vehicles:
        heard = result["probe"].get(str(v["sysid"]))
        assert heard is not None, f"nothing from sysid {v['sysid']} on {v['url']}"
        assert heard["autopilot"] == AUTOPILOT_ID[autopilot], heard
        lat, lon = (float(c[0]) for c in geodetic(v["origin"]))
        north = math.radians(heard["lat"] - lat) * 6_371_000.0
        east = math.radians(heard["lon"] - lon) * 6_371_000.0 * math.cos(math.radians(lat))
        assert math.hypot(north, east) < HOME_TOLERANCE_M, (v, heard)
    assert result["sitl_exit_code"] == 0, sitl_output
    assert "gcs sitl: stopped" in sitl_output, sitl_output
    assert result["leftover_processes"] == [], result["leftover_processes"]
    assert result["companion_fleet"] is not None, result["companion_output"][-4000:]

    # gcs run: the whole deployment, on the companion's walls and UWB.
    run = tmp_path / "run"
    output = result["run_output"]
    assert "Traceback" not in output, output[-4000:]
    assert result["run_exit_code"] == 0, output[-4000:]
    assert "gcs run: deployed" in output, output[-4000:]
    events = _events(run)
    summary = json.loads((run / "summary.json").read_text())
    sources = {tuple(e["obstacle_sources"]) for e in events if e["event"] == "preflight"}
    assert sources == {("companion:196",)}, sources
    created = next(e for e in events if e["event"] == "engine_created")
    launched = set(created["sysids"]) - set(created["first_three"])
    under_control = {e["sysid"] for e in events if e["event"] == "under_velocity_control"}
    assert under_control == launched, output[-4000:]
    assert summary["los3_fraction"] == 1.0, summary
    assert summary["localizable"] is True, summary
    assert summary["collisions"] == 0, summary
    assert summary["commands_failed"] == 0, [e for e in events if e["event"] == "command_failed"]
    for v in summary["vehicles"]:
        assert v["armed"] is False, v
        assert v["landed_state"] == "on_ground", v


# ----- the driver, inside the network namespace ----------------------------------------------
def _die_with_parent() -> None:
    """SIGTERM this child if the driver dies (the test timed out): gcs sitl stops its SITL."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _probe(fleet: dict[str, Any], timeout: float = 90.0) -> dict[str, dict[str, Any]]:
    """Each vehicle's heartbeat (its autopilot) and first GLOBAL_POSITION_INT with a fix."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    heard: dict[str, dict[str, Any]] = {}
    for vehicle in fleet["vehicles"]:
        url = vehicle["url"]
        conn = mavutil.mavlink_connection(url, source_system=250, autoreconnect=False)
        try:
            deadline = time.monotonic() + timeout
            entry: dict[str, Any] = {}
            while time.monotonic() < deadline and "lat" not in entry:
                msg = conn.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], timeout=1)
                if msg is None or msg.get_srcSystem() != vehicle["sysid"]:
                    continue
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    if not entry and msg.autopilot == AUTOPILOT_ID["ardupilot"]:
                        # ArduPilot streams to a GCS only what it asks for
                        conn.mav.request_data_stream_send(
                            vehicle["sysid"], 1, mavutil.mavlink.MAV_DATA_STREAM_POSITION, 2, 1
                        )
                    entry["autopilot"] = msg.autopilot
                elif msg.get_type() == "GLOBAL_POSITION_INT" and msg.lat != 0 and entry:
                    entry |= {"lat": msg.lat * 1e-7, "lon": msg.lon * 1e-7}
            if entry:
                heard[str(vehicle["sysid"])] = entry
        finally:
            conn.close()
    return heard


def _leftovers(binary: Path, folder: Path) -> list[int]:
    """Processes of ``binary`` (PX4's px4-* commands link to it) whose cwd is in ``folder``."""
    found = []
    target = binary.resolve()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            if Path(os.readlink(entry / "exe")) == target and Path(
                os.readlink(entry / "cwd")
            ).is_relative_to(folder):
                found.append(int(entry.name))
    return found


def _driver(args: argparse.Namespace) -> int:
    out: Path = args.out
    fleet_path = out / "fleet.yaml"
    companion_fleet = out / "fleet-companion.yaml"
    sitl_dir = out / "sitl"
    result: dict[str, Any] = {
        "fleet": None, "probe": {}, "companion_fleet": None, "companion_output": "",
        "run_exit_code": None, "run_output": "",
    }  # fmt: skip
    env = subprocess_env()
    sitl_log = (out / "sitl.log").open("w")
    sitl = subprocess.Popen(
        module_command(
            "gcs", "sitl", f"--{args.autopilot}", args.binary, "--count", args.count,
            "--scenario", args.scenario, "--write-fleet", fleet_path, "--dir", sitl_dir,
        ),
        cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL, stdout=sitl_log,
        stderr=subprocess.STDOUT, preexec_fn=_die_with_parent,
    )  # fmt: skip
    companion = None
    companion_log = (out / "companion.log").open("w")
    try:
        deadline = time.monotonic() + 120
        while not fleet_path.exists() and sitl.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        if fleet_path.exists():
            result["fleet"] = yaml.safe_load(fleet_path.read_text())
            result["probe"] = _probe(result["fleet"])
            companion = subprocess.Popen(
                module_command(
                    "sim_vehicle.companion", "--fleet", fleet_path, "--uwb", "tcp:0",
                    "--write-fleet", companion_fleet, "--stats-json", out / "companion.json",
                ),
                cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL, stdout=companion_log,
                stderr=subprocess.STDOUT, preexec_fn=_die_with_parent,
            )  # fmt: skip
            deadline = time.monotonic() + 60
            while (
                not companion_fleet.exists()
                and companion.poll() is None
                and time.monotonic() < deadline
            ):
                time.sleep(0.2)
        if companion_fleet.exists():
            result["companion_fleet"] = yaml.safe_load(companion_fleet.read_text())
            run = subprocess.run(
                module_command(
                    "gcs", "run", "--fleet", companion_fleet, "--exit-when-deployed",
                    "--time-limit", TIME_LIMIT_S[args.scenario], "--out", out / "run",
                    "--view", "lines",
                ),
                cwd=REPO_ROOT, env=env, stdin=subprocess.DEVNULL, capture_output=True,
                text=True, timeout=DRIVER_TIMEOUT_S[args.scenario] - 180,
            )  # fmt: skip
            result["run_exit_code"] = run.returncode
            result["run_output"] = run.stdout + run.stderr
    finally:
        if companion is not None:
            terminate(companion)
        companion_log.close()
        result["companion_output"] = (out / "companion.log").read_text()
        if sitl.poll() is None:
            sitl.send_signal(signal.SIGTERM)
        try:
            result["sitl_exit_code"] = sitl.wait(60)
        except subprocess.TimeoutExpired:
            sitl.kill()
            result["sitl_exit_code"] = sitl.wait()
        sitl_log.close()
        result["sitl_output"] = (out / "sitl.log").read_text()
        left = _leftovers(args.binary, sitl_dir.resolve())
        result["leftover_processes"] = left
        for pid in left:  # ours (their cwd is our scratch directory): do not leave them running
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        (out / "result.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="gcs sitl and gcs run, in a network namespace")
    parser.add_argument("--autopilot", choices=sorted(ENVIRONMENT), required=True)
    parser.add_argument("--binary", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--count", type=int, required=True)
    parser.add_argument("--scenario", required=True)
    sys.exit(_driver(parser.parse_args()))
