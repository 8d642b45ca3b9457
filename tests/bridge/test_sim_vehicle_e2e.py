"""End to end: the bridge flies sim_vehicle's simulated PX4 and ArduPilot fleets.

sim_vehicle runs as its own process (``python -m sim_vehicle``) on real UDP sockets, so this
is the GCS's path exactly: discovery, rates, the flavor's arm/takeoff/velocity sequence, a
velocity command, and ``land_all``. Skipped while sim_vehicle is not part of this checkout.
"""

from __future__ import annotations

import asyncio
import importlib.util
import math
import subprocess

import numpy as np
import pytest

from tests.bridge.conftest import run
from tests.util import REPO_ROOT, free_port, module_command, subprocess_env
from vehicle_bridge import Network

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("sim_vehicle.cli") is None, reason="sim_vehicle CLI not merged yet"
)


def start_sim(flavor: str, count: int, url: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        module_command(
            "sim_vehicle",
            "--count",
            count,
            "--flavor",
            flavor,
            "--url",
            url,
            "--scenario",
            "small",
            *extra,
        ),
        cwd=REPO_ROOT,
        env=subprocess_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def stop_sim(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        return proc.communicate(timeout=15)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[0]


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_fly_a_simulated_fleet(flavor: str, tmp_path) -> None:
    port = free_port()
    key = tmp_path / "fleet.key"
    key.write_bytes(bytes(range(7, 39)))
    sim = start_sim(flavor, 3, f"udpout:127.0.0.1:{port}", "--signing-key", str(key))

    async def main():
        events = []
        async with Network(
            [f"udpin:127.0.0.1:{port}"], signing_key=key, tlog_dir=tmp_path, on_event=events.append
        ) as net:
            assert await net.wait_for_vehicles({1, 2, 3}, timeout=30) == set()
            fleet = list(net.vehicles.values())
            assert {v.flavor for v in fleet} == {flavor}
            # Each autopilot's own obstacle message: ArduPilot has no OBSTACLE_DISTANCE (it
            # refuses the interval, as the real one does) and reports DISTANCE_SENSOR sectors.
            await asyncio.gather(
                *(
                    v.request_rates({"LOCAL_POSITION_NED": 10, v.autopilot.obstacle_message: 5})
                    for v in fleet
                )
            )
            await asyncio.gather(*(v.arm() for v in fleet))
            await asyncio.gather(*(v.takeoff(1.5) for v in fleet))
            await asyncio.gather(*(v.start_velocity_control() for v in fleet))
            lead = net.vehicles[1]
            north0 = lead.telemetry.position_ned[0]
            lead.set_velocity_ned(0.5, 0.0, 0.0)
            await asyncio.sleep(2.0)
            moved = lead.telemetry.position_ned[0] - north0
            scan = lead.telemetry.obstacle_distances
            results = await net.land_all(timeout=40)
            stats = net.stats()
        return events, moved, scan, results, stats

    try:
        events, moved, scan, results, stats = run(main(), timeout=150)
    finally:
        output = stop_sim(sim)
    assert results == {1: "landed", 2: "landed", 3: "landed"}, output
    assert moved > 0.3, output  # flew north under the bridge's velocity setpoint
    assert scan is not None and scan.distances_m.shape[0] > 0
    assert scan.source == {"px4": "obstacle_distance", "ardupilot": "distance_sensor"}[flavor]
    finite = scan.distances_m[np.isfinite(scan.distances_m)]
    assert finite.size and np.all(finite >= scan.min_distance_m - 1e-9)
    assert not any(math.isnan(x) for x in scan.bearings_ned)
    (link_stats,) = stats.values()
    assert link_stats["bad_signature"] == 0
    assert not [e for e in events if e.kind == "command_failed"]
    assert list(tmp_path.glob("*.tlog"))
