"""`gcs run` flying N simulated vehicles at 10 Hz setpoints: CPU per vehicle, late law ticks.

For N = 78 (the paper) and N = 250, one sim_vehicle process (real time, one UDP link per
vehicle on 127.0.0.1, its UWB console on TCP at the demo's rates: tags at 20 Hz, vehicle nodes
at 2 Hz) and `gcs run` (its own process) run the paper floor with N UAVs. Once the deployment
loop has started and the fleet is airborne, CPU time (user + system) is read from /proc over a
fixed wall-clock window for the GCS process (links, setpoints, supervisor, UWB) and its engine
process (the deployment law); then the GCS is stopped with SIGINT (it lands the fleet) and its
summary gives the late-tick share and the engine step times.

Figures per N: GCS CPU milliseconds per second per vehicle (both processes), the cores of
each process and of the simulator, the late_ticks_fraction, engine step and tick latency
percentiles of the run, failed commands, and how many vehicles were disarmed when the
simulator stopped (SIGINT lands them all), and the simulator's late physics ticks and worst
lag, and how far its clock slowed. The machine has 2 cores shared with other work: a simulator
that falls behind reads its links before every tick and slows its clock rather than run its
vehicles' failsafe timers ahead of the setpoints waiting in its sockets.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent
COUNTS = (78, 250)
SETTLE_S = 8.0  # wall s after the deployment starts before measuring
WINDOW_S = 30.0
TICKS = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def _cpu_s(pid: int) -> tuple[float, float]:
    """User + system CPU of ``pid`` and of its live children (the engine process), s."""
    own = children = 0.0
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = _stat(int(entry.name))
        except OSError:
            continue
        cpu = (int(fields[11]) + int(fields[12])) / TICKS  # utime, stime
        if int(entry.name) == pid:
            own += cpu
        elif int(fields[1]) == pid:  # fields[1]: the parent pid
            children += cpu
    return own, children


def _free_port_run(count: int) -> int:
    """The first of ``count`` consecutive UDP ports free on 127.0.0.1."""
    for base in range(20000, 60000 - count, 997):
        socks = []
        try:
            for k in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no {count} consecutive free UDP ports")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _scenario(count: int, folder: Path) -> Path:
    """The paper floor with ``count`` UAVs; its tag gets an id no vehicle uses."""
    raw = yaml.safe_load((REPO / "sim_vehicle/scenarios/paper.yaml").read_text())
    raw["uavs"] = count
    if count > 200:  # the 15 m × 15 m start box holds about 225: enter through a wider one
        raw["start_box"] = {"min": [0, 50], "max": [19.5, 70]}
    for tag in raw.get("tags", []):
        tag["node_id"] = 255
    path = folder / "scenario.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def _events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.2)


def run_one(count: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix=f"bench_gcs_{count}_") as tmp:
        folder = Path(tmp)
        scenario = _scenario(count, folder)
        base = _free_port_run(count)
        fleet = folder / "fleet.yaml"
        sim_stats = folder / "sim.json"
        sim_log = open(folder / "sim.log", "w")  # noqa: SIM115
        sim = subprocess.Popen(
            [sys.executable, "-m", "sim_vehicle", "--count", str(count), "--scenario",
             str(scenario), "--url-template", f"udpout:127.0.0.1:{{{base}+i}}", "--uwb", "tcp:0",
             "--uwb-rate", "20", "--uwb-base-rate", "2", "--write-fleet", str(fleet),
             "--stats-json", str(sim_stats)],
            cwd=REPO, env=_env(), stdout=sim_log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        gcs = None
        try:
            _wait(fleet.exists, 120, "the fleet file")
            run_dir = folder / "run"
            gcs_log = open(folder / "gcs.log", "w")  # noqa: SIM115
            gcs = subprocess.Popen(
                [sys.executable, "-m", "gcs", "run", "--fleet", str(fleet), "--out",
                 str(run_dir), "--view", "none", "--time-limit", "600"],
                cwd=REPO, env=_env(), stdout=gcs_log, stderr=subprocess.STDOUT,
            )  # fmt: skip
            events = run_dir / "events.jsonl"
            _wait(
                lambda: any(e["event"] == "deployment_start" for e in _events(events)),
                300,
                "the deployment loop",
            )
            time.sleep(SETTLE_S)
            flying = sum(e["event"] == "under_velocity_control" for e in _events(events))
            gcs0, sim0, t0 = _cpu_s(gcs.pid), _cpu_s(sim.pid)[0], time.monotonic()
            time.sleep(WINDOW_S)
            gcs1, sim1, t1 = _cpu_s(gcs.pid), _cpu_s(sim.pid)[0], time.monotonic()
            gcs.send_signal(signal.SIGINT)
            gcs.wait(180)
            summary = json.loads((run_dir / "summary.json").read_text())
        finally:
            if gcs is not None and gcs.poll() is None:
                gcs.kill()
            sim.send_signal(signal.SIGTERM)
            try:
                sim.wait(60)
            except subprocess.TimeoutExpired:
                sim.kill()
            sim_log.close()
        stats = json.loads(sim_stats.read_text())
        wall = t1 - t0
        io_cpu = (gcs1[0] - gcs0[0]) / wall
        engine_cpu = (gcs1[1] - gcs0[1]) / wall
        gcs_cpu = io_cpu + engine_cpu
        landed = sum(not v["armed"] for v in stats["vehicles"])
        return {
            f"n{count}_gcs_cpu_ms_per_s_per_vehicle": round(1000 * gcs_cpu / count, 3),
            f"n{count}_gcs_cpu_cores": round(gcs_cpu, 3),
            f"n{count}_gcs_io_process_cores": round(io_cpu, 3),
            f"n{count}_gcs_engine_process_cores": round(engine_cpu, 3),
            f"n{count}_sim_cpu_cores": round((sim1 - sim0) / wall, 3),
            f"n{count}_vehicles_flying": flying,
            f"n{count}_late_ticks_fraction": summary["late_ticks_fraction"],
            f"n{count}_engine_step_ms_p50": summary["engine_step_ms"]["p50"],
            f"n{count}_engine_step_ms_p99": summary["engine_step_ms"]["p99"],
            f"n{count}_tick_latency_ms_p50": summary["tick_latency_ms"]["p50"],
            f"n{count}_landed_after_sigint": landed,
            f"n{count}_sim_late_tick_share": round(stats["stats"]["late_share"], 4),
            f"n{count}_sim_max_lag_s": round(stats["stats"]["max_lag_s"], 3),
            f"n{count}_sim_clock_slowed_s": round(stats["stats"]["clock_slip_s"], 3),
            f"n{count}_commands_failed": summary["commands_failed"],
        }


def run() -> dict[str, object]:
    figures: dict[str, object] = {}
    for count in COUNTS:
        figures.update(run_one(count))
    return figures


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
