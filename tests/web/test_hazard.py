"""Hazard zones on the plan view: declared with `gcs control RUN hazard ...` during a real
`gcs run` (8 PX4 vehicles on `small` over MAVLink, as test_live), shown on the live page, then
in the replay of the run directory before and after the declaration time."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from tests.e2e.helpers import Gcs, Sim
from tests.e2e.test_operator import control
from tests.util import REPO_ROOT, free_port, module_command, subprocess_env
from tests.web.helpers import PageWatch
from tests.web.test_live import _url

# The north-east corner of `small` (20 m × 20 m, the pillar at [12, 13.5] × [11, 12.5]):
# floor the explorers reach after the first seconds, away from the start box on the west wall.
RECT = (14.0, 13.0, 20.0, 20.0)
POLYGON = [[14.0, 13.0], [20.0, 13.0], [20.0, 20.0], [14.0, 20.0]]
DECLARE_AT_S = 6.0  # engine s: the replay then has a few seconds before the declaration

HAZARDS_JS = """() => ({
    hazards: ff.frame && ff.frame.hazards, drawn: ff.drawn, labels: ff.hazardLabels})"""


@pytest.fixture(scope="module")
def hazard_run(tmp_path_factory: pytest.TempPathFactory, browser: Any) -> dict[str, Any]:
    """A deployment watched from the page; a hazard declared once it is under way; then an
    operator abort (every vehicle lands where it is: the run directory is complete)."""
    root = tmp_path_factory.mktemp("hazard")
    sim = Sim(root / "sim", "--seed", 3)
    run = root / "run"
    gcs = Gcs(sim.fleet_path, run, "--web", f"127.0.0.1:{free_port(1)}")
    watch = PageWatch(browser)
    try:
        url = _url(gcs.output, gcs.proc, "gcs run")
        watch.page.goto(url)
        page = watch.page
        page.wait_for_function(
            f"ff.frame && ff.frame.t !== null && ff.frame.t >= {DECLARE_AT_S}", timeout=300_000
        )
        before = page.evaluate(HAZARDS_JS)
        code, reply, took = control(run, "hazard", ",".join(f"{v:g}" for v in RECT))
        page.wait_for_function("ff.frame.hazards.length === 1 && ff.drawn.hazards === 1")
        after = page.evaluate(HAZARDS_JS)
        shown_at = page.evaluate("ff.frame.t")
        time.sleep(2.0)  # a few more frames with the hazard drawn: any error would show
        abort, _, _ = control(run, "abort")
        exit_code = gcs.wait(120)
        sim.stop()
        errors = list(watch.errors)
    finally:
        gcs.kill()
        sim.kill()
        watch.page.close()
    return {
        "run": run, "code": code, "reply": reply, "took": took, "before": before,
        "after": after, "shown_at": shown_at, "abort": abort, "exit_code": exit_code,
        "errors": errors, "output": gcs.output(),
    }  # fmt: skip


def _events(run: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


def test_live_page_draws_the_declared_hazard(hazard_run: dict[str, Any]) -> None:
    out = hazard_run["output"]
    assert hazard_run["code"] == 0 and hazard_run["reply"]["ok"], (hazard_run["reply"], out)
    declared = hazard_run["reply"]["engine_t"]
    assert declared >= DECLARE_AT_S - 0.5
    assert hazard_run["before"]["hazards"] == [] and hazard_run["before"]["drawn"]["hazards"] == 0

    # The frame carries the GCS's declaration (the setpoint filter's, at once), drawn with
    # its label, from the frame after the acknowledgement on.
    after = hazard_run["after"]
    assert after["hazards"] == [{"t": pytest.approx(declared, abs=1e-3), "polygon": POLYGON}]
    assert after["drawn"]["hazards"] == 1
    assert after["labels"] == [f"hazard, t = {declared:.1f} s"]
    assert hazard_run["shown_at"] - declared < 3.0  # engine s: the next frames, not a tick late

    # The declaration is in the event log with its polygon and time: the operator's command,
    # then the engine's at its next tick.
    events = _events(hazard_run["run"])
    ops = [e for e in events if e["source"] == "operator" and e.get("command") == "hazard"]
    assert len(ops) == 1 and ops[0]["ok"], ops
    assert ops[0]["polygon"] == POLYGON and ops[0]["engine_t"] == declared
    engine = [e for e in events if e["event"] == "hazard_declared"]
    assert len(engine) == 1 and engine[0]["engine_t"] >= declared, engine
    assert sorted(map(tuple, engine[0]["polygon"])) == sorted(map(tuple, POLYGON))

    assert hazard_run["abort"] == 0 and hazard_run["exit_code"] == 3, out
    assert "Traceback" not in out, out
    assert hazard_run["errors"] == [], hazard_run["errors"]


def test_replay_shows_the_hazard_from_its_declaration_time(
    hazard_run: dict[str, Any], watch: PageWatch
) -> None:
    run = hazard_run["run"]
    declared = hazard_run["reply"]["engine_t"]
    log_path = run.parent / "replay.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            module_command("gcs", "report", run, "--web", f"127.0.0.1:{free_port(1)}"),
            cwd=REPO_ROOT, env=subprocess_env(), stdin=subprocess.DEVNULL, stdout=log,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
    seen = {}
    try:
        page = watch.page
        page.goto(_url(log_path.read_text, proc, "gcs report --web"))
        page.wait_for_function("window.ff && ff.frames > 0 && typeof ff.seek === 'function'")
        for name, t in (("before", declared - 2.0), ("after", declared + 1.0)):
            page.locator("#slider").fill(str(t))  # as a user drags the slider
            page.wait_for_function(f"ff.replayT <= {t} + 1e-3 && ff.replayT > {t} - 0.5")
            seen[name] = page.evaluate(HAZARDS_JS) | {"t": page.evaluate("ff.replayT")}
        page.evaluate(f"ff.seek({declared - 1.0})")  # back again: gone again
        page.wait_for_function(f"Math.abs(ff.replayT - {declared - 1.0}) < 0.5")
        seen["back"] = page.evaluate(HAZARDS_JS)
    finally:
        proc.terminate()
        proc.wait(30)
    assert seen["before"]["hazards"] == [] and seen["before"]["drawn"]["hazards"] == 0, seen
    assert seen["after"]["hazards"] == [
        {"t": pytest.approx(declared, abs=1e-3), "polygon": POLYGON}
    ], seen
    assert seen["after"]["drawn"]["hazards"] == 1
    assert seen["after"]["labels"] == [f"hazard, t = {declared:.1f} s"]
    assert seen["back"]["hazards"] == [] and seen["back"]["labels"] == []
    assert watch.errors == [], watch.errors


def test_replay_reads_the_operators_declarations_else_the_engines() -> None:
    from gcs.web.replay import replay_hazards

    square = [[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]]
    operator = {"source": "operator", "event": "command", "command": "hazard", "ok": True}
    events = [
        operator | {"ok": False, "reason": "crosses itself"},  # refused: never shown
        operator | {"polygon": square, "engine_t": 40.25},
        {"source": "engine", "event": "hazard_declared", "engine_t": 40.3, "polygon": square},
    ]
    assert replay_hazards(events) == [{"t": 40.25, "polygon": square}]
    # A run logged before the operator's event carried the polygon: the engine's.
    old = [{k: v for k, v in e.items() if k not in ("polygon", "engine_t")} for e in events[:2]]
    assert replay_hazards([*old, events[2]]) == [{"t": 40.3, "polygon": square}]
    assert replay_hazards(old) == []
