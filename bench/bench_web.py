"""The live plan view's cost to the GCS: 2 browsers at 5 Hz against none, in the same run.

Part 1, a real run (78 vehicles, the paper floor, as ``bench_gcs``): sim_vehicle and
``gcs run --web`` in real time; once the deployment loop has run ``SETTLE_S``, the GCS's I/O
process (where the web server lives; the engine's belief snapshots are taken with or without
it) is measured over five windows of ``WINDOW_S``: nobody watching, 2 WebSocket readers that
render nothing (the serving alone), nobody, 2 headless Chromium pages, nobody. The cost of
serving is a window less the mean of the two around it (the fleet's own load drifts as it
deploys); the broadcaster also counts its own CPU (``web_stats`` events). Late law ticks are
counted per window from ``trajectory.npz``. A page's JavaScript runs in Chromium's processes,
on the same 2 cores (niced, as a tablet's would not be here at all): reported apart.

Part 2, the frame alone: :class:`gcs.web.live.LiveSource` over a stand-in supervisor of 78
and 250 vehicles (with a full event log and a tag), its frame built and serialised as the
broadcaster does, CPU per frame and the share of a core at 5 Hz. A real 250-vehicle run with
browsers is more than this 2-core machine holds beside its other work; part 2 stands in.
"""

from __future__ import annotations

import contextlib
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
BROWSER_NICENESS = 15
READERS = """
import asyncio, sys, aiohttp
async def main(port, seconds):
    async with aiohttp.ClientSession() as http:
        url = f"http://127.0.0.1:{port}/ws"
        a, b = await http.ws_connect(url), await http.ws_connect(url)
        print("connected", flush=True)
        loop = asyncio.get_running_loop()
        end, frames = loop.time() + seconds, 0
        async def read(ws):
            nonlocal frames
            while loop.time() < end:
                try:
                    msg = await asyncio.wait_for(ws.receive(), max(end - loop.time(), 0.01))
                except TimeoutError:
                    break
                frames += '"type": "frame"' in msg.data[:20]
        await asyncio.gather(read(a), read(b))
        print(frames, flush=True)
asyncio.run(main(int(sys.argv[1]), float(sys.argv[2])))
"""


def _browser_pids(*not_these: int) -> set[int]:
    """This process's descendants (Playwright's driver and Chromium) outside ``not_these``."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = Path(f"/proc/{entry.name}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(entry.name)] = int(fields[1])
    found: set[int] = set()
    frontier = {p for p, parent in parents.items() if parent == os.getpid()} - set(not_these)
    while frontier:
        found |= frontier
        frontier = {p for p, parent in parents.items() if parent in frontier}
    return found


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
            # 2 WebSocket readers that render nothing (nice 19): the GCS's serving alone.
            readers = subprocess.Popen(
                [sys.executable, "-c", READERS, str(port), str(WINDOW_S)],
                stdout=subprocess.PIPE, text=True, preexec_fn=lambda: os.nice(19),
            )  # fmt: skip
            assert readers.stdout.readline().strip() == "connected"
            mark()
            reader_frames = int(readers.stdout.readline())
            mark()
            readers.wait(30)
            mark()
            time.sleep(WINDOW_S)  # none again
            mark()
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
                size = {"width": 1600, "height": 1000}
                pages = [browser.new_context(viewport=size).new_page() for _ in range(2)]
                for page in pages:
                    page.goto(f"http://127.0.0.1:{port}/")
                for page in pages:
                    page.wait_for_function("window.ff && ff.frames > 0", timeout=30_000)
                # The browser stands in for a laptop or tablet on the command post's network:
                # here it shares the GCS's 2 cores, so it yields them (nice 15).
                for pid in _browser_pids(gcs.pid, sim.pid):
                    with contextlib.suppress(OSError):
                        os.setpriority(os.PRIO_PROCESS, pid, BROWSER_NICENESS)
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
        # windows: none, 2 readers, none, 2 browsers, none
        names = ["none_1", "readers", "none_2", "browsers", "none_3"]
        spans = [(marks[2 * k], marks[2 * k + 1]) for k in range(5)]
        cores = [(io[2 * k + 1] - io[2 * k]) / (b - a) for k, (a, b) in enumerate(spans)]
        late = _late_share(run_dir, spans)
        wall = spans[3][1] - spans[3][0]
        stats = [e for e in _events(run_dir / "events.jsonl") if e["event"] == "web_stats"]

        def direct(a: float, b: float) -> float | None:
            inside = [e for e in stats if a <= e["time"] <= b]
            if len(inside) < 2:
                return None
            first, last = inside[0], inside[-1]
            return round(100 * (last["cpu_s"] - first["cpu_s"]) / (last["time"] - first["time"]), 3)

        def cost(k: int) -> float:  # the window less the mean of the two around it
            return round(100 * (cores[k] - (cores[k - 1] + cores[k + 1]) / 2), 2)

        return {
            f"n{COUNT}_broadcaster_cpu_percent_of_a_core_2_readers": direct(*spans[1]),
            f"n{COUNT}_broadcaster_cpu_percent_of_a_core_2_browsers": direct(*spans[3]),
            **{
                f"n{COUNT}_gcs_io_cores_{n}": round(c, 4) for n, c in zip(names, cores, strict=True)
            },
            f"n{COUNT}_serving_2_readers_percent_of_a_core": cost(1),
            f"n{COUNT}_serving_2_browsers_percent_of_a_core": cost(3),
            **{f"n{COUNT}_late_ticks_{n}": x for n, x in zip(names, late, strict=True)},
            f"n{COUNT}_frames_per_s_per_reader": round(reader_frames / 2 / WINDOW_S, 2),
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
                    entry=SimpleNamespace(uwb_node=k + 1),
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
            ticks=100, safety=None,  # no hazard declared
            network_solver=SimpleNamespace(network=SimpleNamespace(station=lambda node: None)),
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
