"""The companion and the fence upload against real ArduCopter SITL (two instances).

Needs FIREFIELD_ARDUPILOT_SITL=/path/to/arducopter. SITL listens on every interface, so each
test runs SITL and everything that talks to it inside a private network namespace with only
loopback (``unshare -n``); see ``sitl_companion_check.py`` for what runs in there.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim_vehicle.world import ScenarioSpec, World, bearing_unit, load_world
from tests.util import REPO_ROOT, subprocess_env

pytestmark = pytest.mark.slow


def _sitl_binary() -> str:
    binary = os.environ.get("FIREFIELD_ARDUPILOT_SITL")
    if not binary:
        pytest.skip("FIREFIELD_ARDUPILOT_SITL is not set (path to an ArduCopter SITL build)")
    if not Path(binary).is_file():
        pytest.fail(f"FIREFIELD_ARDUPILOT_SITL={binary}: no such file")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("unshare or ip not found: cannot isolate SITL's network")
    probe = subprocess.run(
        ["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, timeout=10
    )
    if probe.returncode != 0:
        pytest.skip("unshare -n is not permitted here: cannot isolate SITL's network")
    return binary


def run_check(tmp_path: Path, mode: str) -> dict:
    binary = _sitl_binary()
    inner = (
        'ip link set lo up && exec "$0" -m tests.sim_vehicle.sitl_companion_check "$1" "$2" "$3"'
    )
    proc = subprocess.run(
        ["unshare", "-n", "sh", "-c", inner, sys.executable, binary, str(tmp_path), mode],
        cwd=REPO_ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    result_path = tmp_path / "result.json"
    assert result_path.exists(), f"no result ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    result = json.loads(result_path.read_text())
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{result}"
    return result


def _yaw(result: dict, sysid: int, message: str = "attitude") -> float:
    yaws = [a["yaw"] for a in result[message] if a["src"] == [sysid, 1]]
    assert yaws, f"no {message.upper()} from system {sysid}"
    return yaws[-1]


def _expected(world, origin, bearings_rad: np.ndarray) -> np.ndarray:
    xy = np.asarray(origin, dtype=float)[None]
    return world.raycast(xy, bearing_unit(bearings_rad)[None], 200.0)[0]


def test_obstacle_distance_from_the_companion_reaches_the_ground_station(tmp_path: Path) -> None:
    result = run_check(tmp_path, "lidar")
    world = load_world("small")
    sensor = world.spec.sensor
    origins = {v["sysid"]: v["origin"] for v in result["fleet"]["vehicles"]}
    scans = result["obstacle_distance"]
    assert {tuple(m["src"]) for m in scans} == {(1, 196), (2, 196)}, result["companion_log"]
    assert result["companion_heartbeats"] > 0
    for sysid, origin in origins.items():
        msg = [m for m in scans if m["src"][0] == sysid][-1]
        assert msg["frame"] == 12  # MAV_FRAME_BODY_FRD
        assert msg["increment_f"] == 5.0 and msg["angle_offset"] == 0.0
        assert msg["max_distance"] == round(sensor.max_range_m * 100)
        # As the ground station decodes it: sector k at the vehicle's yaw + 5k° from north.
        bearings = _yaw(result, sysid) + np.radians(5.0 * np.arange(72))
        expected = np.minimum(_expected(world, origin, bearings), sensor.max_range_m)
        got = np.asarray(msg["distances"], dtype=float) / 100
        got[got > sensor.max_range_m] = sensor.max_range_m  # max + 1: nothing within range
        error = np.abs(got - expected)
        # The home is the origin to ~1 cm; grazing rays may differ more (yaw to ~0.5°).
        assert np.median(error) < 0.03, (sysid, got.tolist(), expected.tolist())
        assert np.quantile(error, 0.9) < 0.1
        west = int(np.argmin(np.abs(np.cos(bearings - 1.5 * math.pi) - 1)))
        assert got[west] == pytest.approx(origin[0], abs=0.05)  # the west wall
    frames = [f for f in result["uwb_frames"] if f["kind"] == "nodeframe2"]
    assert result["uwb_entry"]["protocol"] == "nlink"
    for sysid, origin in origins.items():
        mine = [f for f in frames if f["id"] == sysid]
        assert mine, f"no NodeFrame2 for node {sysid}"
        assert mine[-1]["role"] == 1  # ANCHOR: on the floor, disarmed
        assert mine[-1]["position"][:2] == pytest.approx(origin, abs=0.05)
    assert any(f["kind"] == "nodeframe3" and f["id"] == 200 for f in result["uwb_frames"])


def test_sitl_proximity_reads_the_uploaded_fence(tmp_path: Path) -> None:
    result = run_check(tmp_path, "fence")
    assert result["upload_status"] == 0, result["upload_output"]
    world = load_world("small")
    outline_only = World(ScenarioSpec.model_validate({**world.spec.model_dump(), "obstacles": []}))
    origins = {v["sysid"]: v["origin"] for v in result["fleet"]["vehicles"]}
    for sysid, origin in origins.items():
        sectors = {}
        for m in result["distance_sensor"]:
            if m["src"] == [sysid, 1] and m["orientation"] < 8:
                sectors[m["orientation"]] = m["current_distance"] / 100
        assert sorted(sectors) == list(range(8)), f"system {sysid}: {sectors}"
        # SITL's sensor turns its sectors by the simulator's true yaw (SIMSTATE), not the EKF's.
        bearings = _yaw(result, sysid, "simstate") + np.radians(45.0 * np.arange(8))
        nearest = _expected(world, origin, bearings)
        # The bisection may step over the pillar and report the outline behind it.
        behind = _expected(outline_only, origin, bearings)
        for k in range(8):
            # Bisection to 0.1 m, keeping the near end: up to 0.1 m short, never long.
            ok = [-0.15 < sectors[k] - truth < 0.05 for truth in (nearest[k], behind[k])]
            assert any(ok), (sysid, k, sectors[k], nearest[k], behind[k])
