"""The live plan view during a real `gcs run`, and its replay afterwards, in a real Chromium.

sim_vehicle (8 PX4 vehicles on `small`, sped up, with its UWB console and walking tag) and
`gcs run --web` run as child processes over MAVLink on 127.0.0.1; a headless Chromium opens
the page as soon as the GCS says where it is and samples what it shows until the run ends.
Then `gcs report RUN_DIR --web` replays the run directory and the page is scrubbed to a time.
"""

from __future__ import annotations

import base64
import concurrent.futures
import itertools
import json
import math
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.e2e.helpers import Gcs, Sim, wait_for
from tests.util import REPO_ROOT, free_port, module_command, subprocess_env
from tests.web.helpers import PageWatch

URL = re.compile(r"(?:live plan view|replay of \S+) at (http://\S+)")
SAMPLE_S = 0.4
RUN_LIMIT_S = 400.0  # wall s: the run takes about 40 here; a slow shared host gets 10 times


def _url(read: Any, proc: subprocess.Popen, what: str) -> str:
    def found() -> str | None:
        assert proc.poll() is None, f"{what} exited early:\n{read()}"
        m = URL.search(read())
        return m.group(1) if m else None

    return wait_for(found, 120, f"{what} to print its page URL")


def _hostile_client(url: str) -> dict[str, Any]:
    """While the GCS flies: the WebSocket without the token, then garbage with it."""
    import asyncio

    import aiohttp

    base, _, query = url.partition("?")
    ws_url = base.rstrip("/") + "/ws"

    async def main() -> dict[str, Any]:
        seen: dict[str, Any] = {}
        async with aiohttp.ClientSession() as http:
            try:
                await http.ws_connect(ws_url)
            except aiohttp.WSServerHandshakeError as exc:
                seen["no_token_status"] = exc.status
            async with http.get(base) as r:
                seen["page_no_token_status"] = r.status
            async with http.ws_connect(f"{ws_url}?{query}") as ws:
                await ws.send_str("{garbage")
                await ws.send_bytes(bytes(range(256)) * 8)
                await ws.send_str('{"command": "land_all"}')
                msg = await asyncio.wait_for(ws.receive(), 10)
                seen["served_after_garbage"] = json.loads(msg.data)["type"]
        return seen

    # Playwright's sync API holds this thread's event loop: the client gets its own thread.
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(lambda: asyncio.run(main())).result(60)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory, browser: Any) -> dict[str, Any]:
    """One deployment watched from the page: what the page showed, sample by sample.

    The GCS binds every address (reached here on 127.0.0.1 only), so it requires the token it
    generates and prints in the page URL."""
    root = tmp_path_factory.mktemp("live")
    sim = Sim(root / "sim", "--seed", 3)
    port = free_port(1)  # SOCK_STREAM
    gcs = Gcs(sim.fleet_path, root / "run", "--exit-when-deployed", "--web", f"0.0.0.0:{port}")
    watch = PageWatch(browser)
    samples: list[dict[str, Any]] = []
    try:
        url = _url(gcs.output, gcs.proc, "gcs run")
        assert "?token=" in url, url
        hostile = _hostile_client(url)
        watch.page.goto(url)
        deadline = time.monotonic() + RUN_LIMIT_S
        errors = None
        while gcs.proc.poll() is None:
            assert time.monotonic() < deadline, f"gcs run still going:\n{gcs.output()}"
            try:
                sample = watch.state() | {"wall": time.monotonic()}
            except Exception:  # the page may be reconnecting as the run ends
                if gcs.proc.poll() is None:
                    raise
                break
            samples.append(sample)
            if errors is None and sample["frame"] is not None and not sample["connected"]:
                # The GCS closed its server: what the page logs from here is its reconnecting.
                errors = list(watch.errors)
                assert "gcs run: stopping" in gcs.output(), "the page lost the GCS mid-run"
            time.sleep(SAMPLE_S)
        if errors is None:
            errors = list(watch.errors)
        # The page keeps the final frame the GCS sent on its way out.
        samples.append(watch.state() | {"wall": time.monotonic()})
        code = gcs.wait(60)
        sim.stop()
    finally:
        gcs.kill()
        sim.kill()
        watch.page.close()
    return {
        "code": code, "output": gcs.output(), "samples": samples, "errors": errors,
        "run_dir": root / "run", "url": url, "hostile": hostile,
    }  # fmt: skip


def _codes(sample: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(sample["map"]["codes"]), dtype=np.uint8)


def test_live_page_follows_the_deployment(live_run: dict[str, Any]) -> None:
    out = live_run["output"]
    summary = json.loads((live_run["run_dir"] / "summary.json").read_text())
    # 1: the objective not met in time, on a host too busy for the law's ticks (as test_deploy)
    assert live_run["code"] in (0, 1), out
    assert live_run["code"] == 0 or "time limit" in summary["exit_reason"], out
    assert "Traceback" not in out, out
    samples = [s for s in live_run["samples"] if s["frame"] is not None]
    assert len(samples) >= 10, f"only {len(samples)} samples with a frame:\n{out}"
    sysids = set(range(1, 9))

    # Every vehicle, in the fleet table and on the canvas.
    for s in samples:
        assert {int(r[0]) for r in s["rows"]} == sysids
        assert {v["sysid"] for v in s["frame"]["vehicles"]} == sysids
    assert any(s["drawn"]["vehicles"] == 8 for s in samples)

    # Positions move between two samples while the law flies them.
    flying = [
        s for s in samples if s["frame"]["t"] is not None and s["frame"]["stage"] != "stopping"
    ]
    moved = 0.0
    for a, b in itertools.pairwise(flying):
        pa = {v["sysid"]: (v["x"], v["y"]) for v in a["frame"]["vehicles"]}
        for v in b["frame"]["vehicles"]:
            if v["x"] is not None and pa[v["sysid"]][0] is not None:
                moved = max(
                    moved, float(np.hypot(v["x"] - pa[v["sysid"]][0], v["y"] - pa[v["sysid"]][1]))
                )
    assert moved > 0.3, "no vehicle moved between two samples"
    phases = {v["phase"] for s in flying for v in s["frame"]["vehicles"]}
    assert "explore" in phases and "station" in phases, phases

    # The cover fraction (of the free floor known so far: the first three stations cover a
    # small known floor) rises again as stations land, shown in the header; the map fills in.
    covers = [s["frame"]["cover"] for s in samples if s["frame"]["cover"] is not None]
    low = int(np.argmin(covers))
    assert max(covers[low:]) > covers[low] + 0.05, covers
    assert covers[-1] == pytest.approx(summary["belief_cover_fraction"], abs=1e-4)
    if live_run["code"] == 0:
        assert covers[-1] > 0.9, covers
    assert any(s["cover"].endswith("%") for s in samples)
    maps = [s for s in samples if s["map"] is not None]
    assert maps, "no belief map reached the page"
    first, last = _codes(maps[0]), _codes(maps[-1])
    assert (last >= 2).sum() > (first >= 2).sum(), "the known part of the map did not grow"
    assert (last == 4).any(), "no 3-LOS covered cell in the last map"

    # Base stations appear as they register: the count climbs past the first three.
    counts = [len(s["frame"]["stations"]) for s in samples]
    assert counts == sorted(counts), counts
    assert 3 in counts and counts[-1] == summary["base_stations"], counts
    if live_run["code"] == 0:
        assert counts[-1] >= 4, counts
    assert any(
        int(s["stations"]) == counts[-1] and s["drawn"]["stations"] == counts[-1] for s in samples
    )

    # The network solve's stations: once a solve includes a flown station, the state carries
    # its solved position, covariance and σ, and the page draws its uncertainty ellipse.
    solved = [
        s for s in samples if any(b.get("cov") and not b["fixed"] for b in s["frame"]["stations"])
    ]
    if counts[-1] > 3:
        assert solved, "no flown station with a network-solve covariance reached the page"
        last = solved[-1]
        flown = [b for b in last["frame"]["stations"] if "std" in b and not b["fixed"]]
        assert all(0 < b["std"] < 0.3 and len(b["cov"]) == 3 for b in flown), flown
        assert all(math.hypot(b["sx"] - b["x"], b["sy"] - b["y"]) < 1.0 for b in flown), flown
        assert last["drawn"]["station_ellipses"] == len(flown) > 0

    # The tag appears once located, with its error ellipse's covariance.
    located = [s for s in samples if "located" in s["tags"]]
    assert located, "the tag never appeared"
    tag = next(t for t in located[-1]["frame"]["tags"] if t["state"] == "located")
    assert tag["tag"] == 200 and tag["cov"] is not None and tag["std"] < 2.0
    assert located[-1]["drawn"]["tags"] >= 1
    assert all(len(s["frame"]["stations"]) >= 3 for s in located)

    # Events reach the log, and nothing went wrong in the page.
    kinds = {kind for s in samples for kind in s["events"]}
    assert {"station_registered", "landed", "under_velocity_control"} <= kinds, kinds
    assert live_run["errors"] == [], live_run["errors"]


def test_live_gcs_refuses_no_token_and_survives_garbage(live_run: dict[str, Any]) -> None:
    hostile = live_run["hostile"]
    assert hostile["no_token_status"] == 403 and hostile["page_no_token_status"] == 403
    assert hostile["served_after_garbage"] in ("static", "map", "frame")
    assert live_run["code"] in (0, 1)  # and the deployment went on to its end
    lines = (live_run["run_dir"] / "events.jsonl").read_text().splitlines()
    kinds = [json.loads(line)["event"] for line in lines]
    assert kinds.count("web_refused") >= 2 and kinds.count("web_input_ignored") == 3


def test_replay_scrubs_to_the_recorded_state(live_run: dict[str, Any], watch: PageWatch) -> None:
    run = live_run["run_dir"]
    trajectory = np.load(run / "trajectory.npz")
    belief = np.load(run / "belief.npz")
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    t = trajectory["t"]
    target = float(t[len(t) // 2])
    k = int(np.searchsorted(t, target + 1e-9, side="right")) - 1
    port = free_port(1)
    log_path = run.parent / "replay.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            module_command("gcs", "report", run, "--web", f"127.0.0.1:{port}"), cwd=REPO_ROOT,
            env=subprocess_env(), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        url = _url(log_path.read_text, proc, "gcs report --web")
        page = watch.page
        page.goto(url)
        page.wait_for_function("window.ff && ff.frames > 0 && typeof ff.seek === 'function'")
        page.locator("#slider").fill(str(target))  # as a user drags the slider
        page.wait_for_function(f"Math.abs(ff.replayT - {target}) < 1e-3", timeout=20_000)
        page.wait_for_function("ff.map !== null")
        shown = watch.state()
        page.locator("#filter").fill("station_registered")  # the event log's filter
        filtered = page.locator("#events li").all_inner_texts()
        page.locator("#play").click()  # play runs the clock on from there, pause stops it
        page.wait_for_function(f"ff.replayT > {target} + 1", timeout=20_000)
        page.locator("#play").click()
        assert page.locator("#play").inner_text() == "play"
    finally:
        proc.terminate()
        proc.wait(30)
    frame = shown["frame"]
    assert frame["t"] == pytest.approx(target, abs=1e-3)
    for i, (sysid, row) in enumerate(zip(trajectory["sysid"], shown["rows"], strict=True)):
        assert int(row[0]) == int(sysid)
        x, y = trajectory["position"][k, i, :2]
        v = frame["vehicles"][i]  # positions at cm in the frame, at dm in the table
        assert (v["x"], v["y"]) == (pytest.approx(x, abs=0.006), pytest.approx(y, abs=0.006))
        assert (float(row[4]), float(row[5])) == (pytest.approx(v["x"], abs=0.051),
                                                   pytest.approx(v["y"], abs=0.051))  # fmt: skip
        assert row[2] == str(trajectory["phase_names"][trajectory["phase"][k, i]])
    registered = [
        e for e in events if e.get("event") == "station_registered" and e["engine_t"] <= t[k] + 1e-6
    ]
    assert int(shown["stations"]) == len(registered) == shown["drawn"]["stations"]
    # The station ellipses of the latest network solve by then (none before the first).
    solves = [json.loads(line) for line in (run / "network.jsonl").read_text().splitlines()]
    assert solves, "no network solve recorded"
    before = [r for r in solves if r["engine_t"] <= t[k] + 1e-6]
    flown = [st for st in before[-1]["stations"] if not st["fixed"]] if before else []
    assert shown["drawn"]["station_ellipses"] == len(flown)
    m = int(np.searchsorted(belief["t"], t[k] + 1e-9, side="right")) - 1
    assert frame["cover"] == pytest.approx(float(belief["cover"][m]), abs=1e-4)
    assert np.array_equal(_codes(shown), belief["codes"][m].ravel())
    sites = json.loads(str(belief["sites"][m]))  # planned and committed: circles, assigned
    assert [(x["x"], x["y"], x["status"]) for x in shown["map"]["sites"]] == [
        (x, y, status) for x, y, status, _ in sites
    ]
    assert shown["drawn"]["sites"] == sum(status != "registered" for _, _, status, _ in sites)
    assert shown["drawn"]["vehicles"] == len(trajectory["sysid"])
    assert len(filtered) == len(registered) and all("station_registered" in x for x in filtered)
    assert watch.errors == [], watch.errors


def test_report_screenshot_of_a_replay(live_run: dict[str, Any], tmp_path: Path) -> None:
    png = tmp_path / "replay.png"
    result = subprocess.run(
        module_command("gcs", "report", live_run["run_dir"], "--screenshot", png, "--at", 10),
        cwd=REPO_ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
