"""The companion attached to sim_vehicle's own ArduPilot vehicles standing in for SITL.

sim_vehicle sends no SIMSTATE, so this covers the fallback (GLOBAL_POSITION_INT, ATTITUDE),
the real asyncio edge (``tcp:`` links that connect and retry, the clock at the fleet's speed-up,
the UWB console's TCP endpoint) and the fleet file the companion writes.
"""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from tests.sim_vehicle.helpers import SimProcess
from tests.util import free_port, module_command, subprocess_env
from uwb_driver import Role, UwbReader


def _consecutive_tcp_ports(count: int) -> int:
    for _ in range(50):
        base = free_port(socket.SOCK_STREAM)
        with socket.socket() as a, socket.socket() as b:
            try:
                a.bind(("127.0.0.1", base))
                b.bind(("127.0.0.1", base + count - 1))
            except OSError:
                continue
        return base
    raise RuntimeError("no free run of TCP ports")


@pytest.mark.timeout(120)
def test_companion_follows_simulated_vehicles_and_serves_their_uwb_nodes(tmp_path: Path) -> None:
    base = _consecutive_tcp_ports(2)
    sim_dir = tmp_path / "sim"
    sim_dir.mkdir()
    sim = SimProcess(
        sim_dir, "--count", "2", "--flavor", "ardupilot", "--scenario", "small",
        "--url-template", f"tcpin:127.0.0.1:{{{base}+i}}", "--speedup", "4",
    )  # fmt: skip
    out = tmp_path / "companion-fleet.yaml"
    stats = tmp_path / "companion.json"
    log = (tmp_path / "companion.log").open("w")
    comp = subprocess.Popen(
        module_command(
            "sim_vehicle.companion", "--fleet", sim.fleet_path,
            "--url-template", f"tcp:127.0.0.1:{{{base}+i}}", "--uwb", "tcp:0",
            "--write-fleet", out, "--duration", "8", "--stats-json", stats,
        ),
        env=subprocess_env(), stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 20
        while not out.exists():
            assert comp.poll() is None, (tmp_path / "companion.log").read_text()
            assert time.monotonic() < deadline, "the companion wrote no fleet file"
            time.sleep(0.1)
        doc = yaml.safe_load(out.read_text())
        fleet = yaml.safe_load(sim.fleet_path.read_text())
        assert doc["vehicles"] == fleet["vehicles"]
        assert doc["speedup"] == 4
        assert doc["uwb"]["protocol"] == "nlink"
        assert doc["uwb"]["url"].startswith("socket://127.0.0.1:")
        origins = {v["sysid"]: v["origin"] for v in fleet["vehicles"]}
        seen: dict[int, object] = {}
        with UwbReader(doc["uwb"]["url"], connect_timeout_s=5) as reader:
            end = time.monotonic() + 6
            while time.monotonic() < end and len(seen) < 2:
                f = reader.recv(timeout=0.5)
                if f is not None and f.kind == "nodeframe2":
                    seen[f.id] = f
        assert sorted(seen) == [1, 2]
        for sysid, f in seen.items():
            assert f.role == Role.ANCHOR  # on the floor, disarmed
            assert f.pose.position_m[:2] == pytest.approx(origins[sysid], abs=0.05)
        assert comp.wait(20) == 0
    finally:
        if comp.poll() is None:
            comp.kill()
            comp.wait()
        log.close()
        sim.proc.kill()
        sim.proc.wait()
    rows = {r["sysid"]: r for r in json.loads(stats.read_text())["vehicles"]}
    for sysid, origin in origins.items():
        row = rows[sysid]
        assert row["source"] == "GLOBAL_POSITION_INT"  # sim_vehicle sends no SIMSTATE
        assert row["position"] == pytest.approx(origin, abs=0.05)
        assert row["scans_sent"] > 0
        assert not row["armed"]
