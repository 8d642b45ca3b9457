"""The live plan view's cost to the GCS: 2 browsers at 5 Hz against none, in the same run.

Part 1, a real run (78 vehicles, the paper floor, as ``bench_gcs``): sim_vehicle and
``gcs run --web`` in real time; once the deployment loop has run ``SETTLE_S``, the GCS's I/O
process (where the web server lives; the engine's belief snapshots are taken with or without
it) is measured over three windows of ``WINDOW_S``: no browser, 2 headless Chromium pages, no
browser again. The cost of serving is the middle window less the mean of the two around it
(the fleet's own load drifts as it deploys). Late law ticks are counted per window from
``trajectory.npz``. A page's JavaScript runs in Chromium's processes, on the same 2 cores: it
is reported apart, as the cores it took.

Part 2, the frame alone: :class:`gcs.web.live.LiveSource` over a stand-in supervisor of 78
and 250 vehicles (with a full event log and a tag), its frame built and serialised as the
broadcaster does, CPU per frame and the share of a core at 5 Hz. A real 250-vehicle run with
browsers is more than this 2-core machine holds beside its other work; part 2 stands in.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from bench.bench_gcs import REPO, _cpu_s, _env, _events, _free_port_run, _scenario, _wait

COUNT = 78
SETTLE_S = 8.0
WINDOW_S = 20.0
RATE_HZ = 5.0


def _browser_cpu_s(*not_these: int) -> float:
    """User + system CPU of this process's children and theirs (Playwright's driver and its
    Chromium), less the subtrees of ``not_these`` (the simulator, the GCS), s."""

    ticks = os.sysconf("SC_CLK_TCK")
    parents: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = Path(f"/proc/{entry.name}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(entry.name)] = int(fields[1])
            cpu[int(entry.name)] = (int(fields[11]) + int(fields[12])) / ticks
    total = 0.0
    frontier = {p for p, parent in parents.items() if parent == os.getpid()} - set(not_these)
    while frontier:
        total += sum(cpu.get(p, 0.0) for p in frontier)
        frontier = {p for p, parent in parents.items() if parent in frontier}
    return total


def _late_share(run_dir: Path, windows: list[tuple[float, float]]) -> list[float | None]:
    """Late ticks in each (unix start, unix end) window, from trajectory.npz."""
    events = _events(run_dir / "events.jsonl")
    start = next(e["time"] for e in events if e["event"] == "deployment_start")
    info = json.loads((run_dir / "run.json").read_text())
    data = np.load(run_dir / "trajectory.npz")
    period = 1.0 / (info["setpoint_rate_hz"] * info["speedup"])
    t = data["t"] / info["speedup"] + start  # engine s → unix s
    late = data["tick_latency_s"] > period
    out = []
    for a, b in windows:
        inside = (t >= a) & (t < b)
        out.append(round(float(late[inside].mean()), 4) if inside.any() else None)
    return out


def real_run(screenshot: Path | None = None) -> dict[str, object]:
    """``screenshot``: also save the first page, mid-deployment, as a PNG there."""
    from playwright.sync_api import sync_playwright

    from gcs.web.screenshot import CHROMIUM_ARGS, chromium_path

    with tempfile.TemporaryDirectory(prefix="bench_web_") as tmp:
        folder = Path(tmp)
        scenario = _scenario(COUNT, folder)
        base = _free_port_run(COUNT + 1)
        port = base + COUNT  # TCP: the UDP run's next port is free for TCP too, most likely
        fleet = folder / "fleet.yaml"
        sim_log = open(folder / "sim.log", "w")  # noqa: SIM115
        sim = subprocess.Popen(
            [sys.executable, "-m", "sim_vehicle", "--count", str(COUNT), "--scenario",
             str(scenario), "--url-template", f"udpout:127.0.0.1:{{{base}+i}}", "--uwb", "tcp:0",
             "--uwb-rate", "20", "--uwb-base-rate", "2", "--write-fleet", str(fleet),
             "--stats-json", str(folder / "sim.json")],
            cwd=REPO, env=_env(), stdout=sim_log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        gcs = None
        run_dir = folder / "run"
        try:
            _wait(fleet.exists, 120, "the fleet file")
            gcs_log = open(folder / "gcs.log", "w")  # noqa: SIM115
            gcs = subprocess.Popen(
                [sys.executable, "-m", "gcs", "run", "--fleet", str(fleet), "--out",
                 str(run_dir), "--view", "none", "--time-limit", "600",
                 "--web", f"127.0.0.1:{port}", "--web-rate", str(RATE_HZ)],
                cwd=REPO, env=_env(), stdout=gcs_log, stderr=subprocess.STDOUT,
            )  # fmt: skip
            events = run_dir / "events.jsonl"
            _wait(
                lambda: any(e["event"] == "deployment_start" for e in _events(events)),
                300,
                "the deployment loop",
            )
            assert any(e["event"] == "web_serving" for e in _events(events)), "no web server"
            time.sleep(SETTLE_S)
            marks, io = [], []

            def mark() -> None:
                marks.append(time.time())
                io.append(_cpu_s(gcs.pid)[0])

            mark()
            time.sleep(WINDOW_S)
            mark()
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
                size = {"width": 1600, "height": 1000}
                pages = [browser.new_context(viewport=size).new_page() for _ in range(2)]
                for page in pages:
                    page.goto(f"http://127.0.0.1:{port}/")
                for page in pages:
                    page.wait_for_function("window.ff && ff.frames > 0", timeout=30_000)
                frames0 = [page.evaluate("ff.frames") for page in pages]
                chrome0 = _browser_cpu_s(gcs.pid, sim.pid)
                mark()
                time.sleep(WINDOW_S)
                mark()
                if screenshot is not None:  # after the window: it costs the browser, not us
                    pages[0].screenshot(path=str(screenshot))
                chrome1 = _browser_cpu_s(gcs.pid, sim.pid)
                frames1 = [page.evaluate("ff.frames") for page in pages]
                browser.close()
            mark()
            time.sleep(WINDOW_S)
            mark()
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
        # windows: [0,1] none, [2,3] browsers, [4,5] none
        cores = [(io[k + 1] - io[k]) / (marks[k + 1] - marks[k]) for k in (0, 2, 4)]
        late = _late_share(run_dir, [(marks[k], marks[k + 1]) for k in (0, 2, 4)])
        wall = marks[3] - marks[2]
        stats = [e for e in _events(run_dir / "events.jsonl") if e["event"] == "web_stats"]
        inside = [e for e in stats if marks[2] <= e["time"] <= marks[3]]
        direct = None
        if len(inside) >= 2:
            a, b = inside[0], inside[-1]
            direct = round(100 * (b["cpu_s"] - a["cpu_s"]) / (b["time"] - a["time"]), 3)
        return {
            f"n{COUNT}_broadcaster_cpu_percent_of_a_core_2_browsers": direct,
            f"n{COUNT}_gcs_io_cores_no_browser_before": round(cores[0], 4),
            f"n{COUNT}_gcs_io_cores_2_browsers": round(cores[1], 4),
            f"n{COUNT}_gcs_io_cores_no_browser_after": round(cores[2], 4),
            f"n{COUNT}_web_cost_percent_of_a_core": round(
                100 * (cores[1] - (cores[0] + cores[2]) / 2), 2
            ),
            f"n{COUNT}_late_ticks_no_browser_before": late[0],
            f"n{COUNT}_late_ticks_2_browsers": late[1],
            f"n{COUNT}_late_ticks_no_browser_after": late[2],
            f"n{COUNT}_late_ticks_fraction_run": summary["late_ticks_fraction"],
            f"n{COUNT}_frames_per_s_per_page": round(
                float(np.mean([b - a for a, b in zip(frames0, frames1, strict=True)])) / wall, 2
            ),
            f"n{COUNT}_chromium_cores_2_pages": round((chrome1 - chrome0) / wall, 3),
        }


def frame_cost(count: int, frames: int = 50) -> dict[str, object]:
    """CPU of one frame (built and serialised) over a stand-in supervisor of ``count``."""
    from gcs import layers
    from gcs.deployment import Phase
    from gcs.mission import SlotState
    from gcs.scenario import load_scenario
    from gcs.tags import TagEstimate
    from gcs.web.live import LiveSource

    _, mission = load_scenario("paper")
    rng = np.random.default_rng(1)
    now = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench_web_frame_") as tmp:
        events = Path(tmp) / "events.jsonl"
        with events.open("w") as fh:
            for k in range(2000):
                fh.write(json.dumps({"time": 0, "t": k * 0.1, "source": "bridge",
                                     "event": "command_acked", "sysid": k % count,
                                     "command": 176, "result": "ACCEPTED"}) + "\n")  # fmt: skip
        slots = []
        for k in range(count):
            tel = SimpleNamespace(
                attitude=(0.0, 0.0, float(rng.uniform(-3, 3))), mode="OFFBOARD",
                last_heartbeat=now, link_quality=SimpleNamespace(quality=0.99, total_lost=3),
            )  # fmt: skip
            slots.append(
                SimpleNamespace(
                    sysid=k + 1,
                    uav=k,
                    state=SlotState.FLYING,
                    position=np.array([*rng.uniform(0, 70, 2), 1.5]),
                    vehicle=SimpleNamespace(telemetry=tel),
                )
            )
        tag = TagEstimate(200, 1.0, (55.0, 48.0), (0.1, 0.0), 0.3, None, None, 8, 6,
                          (0.05, 0.01, 0.07))  # fmt: skip
        codes = np.zeros(mission.grid.shape, dtype=np.uint8)
        sup = SimpleNamespace(
            mission=mission, slots=slots, uavs=slots,
            run_dir=SimpleNamespace(path=Path(tmp)),
            output=SimpleNamespace(
                phase=np.array([Phase.EXPLORE] * count, dtype=object),
                stations=[(k, (float(k), 1.0)) for k in range(count // 3)],
                belief_cover=0.5, cover_time=None, settled=False,
            ),
            positioning=SimpleNamespace(estimates={200: tag}),
            beliefs=[layers.BeliefSnapshot(1.0, codes, 0.5, [])],
            deploy_start=0.0, _engine_time=lambda: 12.0, clock=SimpleNamespace(now=lambda: 12.0),
            stop=SimpleNamespace(is_set=lambda: False), slots_on_time=99, slots_scheduled=100,
            ticks=100,
        )  # fmt: skip
        source = LiveSource(sup)
        json.dumps(source.frame())  # the event log's first read
        start = time.process_time()
        size = 0
        for _ in range(frames):
            size = len(json.dumps({"type": "frame", **source.frame()}))
        per_frame = (time.process_time() - start) / frames
        start = time.process_time()
        for _ in range(5):
            map_size = len(json.dumps(source.map_frame()))
        per_map = (time.process_time() - start) / 5
    return {
        f"n{count}_frame_ms": round(1000 * per_frame, 3),
        f"n{count}_frame_kB": round(size / 1000, 1),
        f"n{count}_map_frame_ms": round(1000 * per_map, 3),
        f"n{count}_map_frame_kB": round(map_size / 1000, 1),
        # one frame serialised per period for all clients, plus one map a second
        f"n{count}_frames_percent_of_a_core_at_5hz": round(
            100 * (RATE_HZ * per_frame + per_map), 2
        ),
    }


def run() -> dict[str, object]:
    figures: dict[str, object] = {}
    for count in (COUNT, 250):
        figures.update(frame_cost(count))
    figures.update(real_run())
    return figures


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
