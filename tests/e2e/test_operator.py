"""The operator's control channel of a live ``gcs run`` (gcs/operator.py), driven with the real
``gcs control`` command and a raw socket, against 8 simulated vehicles on 20 % lossy links."""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

from gcs.operator import send_command
from tests.e2e.helpers import SPEEDUP, Gcs, Sim, assert_all_landed, wait_for
from tests.util import REPO_ROOT, module_command, subprocess_env


def control(run: Path, *args: object) -> tuple[int, dict, float]:
    """``gcs control RUN ARGS``: exit code, reply, wall seconds it took."""
    start = time.monotonic()
    done = subprocess.run(
        [*module_command("gcs", "control", run, *args)], cwd=REPO_ROOT, env=subprocess_env(),
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    took = time.monotonic() - start
    assert "Traceback" not in done.stderr, done.stderr
    return done.returncode, json.loads(done.stdout) if done.stdout else {}, took


def raw(run: Path, payload: bytes) -> dict:
    where = json.loads((run / "control.json").read_text())
    with socket.create_connection((where["host"], where["port"]), timeout=10) as sock:
        sock.sendall(payload)
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    return json.loads(data)


def status(run: Path) -> dict:
    code, reply, _ = control(run, "status")
    assert code == 0, reply
    return reply


def flying(reply: dict) -> list[dict]:
    return [v for v in reply["vehicles"] if v["state"] == "flying"]


def test_pause_resume_land_one_and_abort(tmp_path: Path) -> None:
    sim = Sim(tmp_path / "sim", "--seed", 5, "--loss", 0.2)
    run = tmp_path / "run"
    gcs = Gcs(sim.fleet_path, run)
    try:
        wait_for(lambda: (run / "control.json").exists(), 60, "the control channel")
        code, reply, _ = control(run, "pause")
        assert code == 1 and reply["reason"] == "the deployment has not started", reply
        # Status during the launch, before the engine's first answer: every vehicle, no phase.
        gcs.wait_event(lambda e: e["event"] == "engine_created", 300, "the engine")
        early = status(run)
        assert len(early["vehicles"]) == 8, early
        gcs.wait_event(lambda e: e["event"] == "deployment_start", 300, "the deployment")
        wait_for(
            lambda: any(v["speed_m_s"] > 0.5 for v in flying(status(run))), 60, "a vehicle moving"
        )

        # Pause: acknowledged within 1 s (timed here without the CLI's own start-up); every
        # steered vehicle brakes to a hover.
        start = time.monotonic()
        reply = send_command(run, "pause")
        assert time.monotonic() - start < 1.0
        assert reply["ok"], reply
        frozen = reply["engine_t"]
        braking_s = 2.5 / 3.0 / SPEEDUP + 0.5  # v_max / a_max, then a report or two
        wait_for(
            lambda: all(v["speed_m_s"] < 0.3 for v in flying(status(run))),
            braking_s + 1.0,
            "every flying vehicle hovering",
        )
        code, reply, _ = control(run, "pause")
        assert code == 1 and reply["reason"] == "already paused"
        time.sleep(1.0)
        now = status(run)
        assert now["paused"] and now["engine_t"] == frozen  # the law's clock stopped
        assert all(v["speed_m_s"] < 0.3 for v in flying(now)), now

        # Resume: the law's clock goes on from where it stopped.
        code, reply, _ = control(run, "resume")
        assert code == 0 and abs(reply["engine_t"] - frozen) < 0.5, reply
        wait_for(lambda: status(run)["engine_t"] > frozen + 1.0, 10, "the law ticking again")

        # Land one: it leaves velocity control at once and lands where it is.
        target = flying(status(run))[0]["sysid"]
        code, reply, _ = control(run, "land", target)
        assert code == 0 and reply["landing"] == [target], reply
        state = {v["sysid"]: v["state"] for v in status(run)["vehicles"]}[target]
        assert state in ("landing", "landed"), state
        wait_for(
            lambda: {v["sysid"]: v["state"] for v in status(run)["vehicles"]}[target] == "landed",
            40 / SPEEDUP + 20,
            f"sysid {target} landed",
        )
        code, reply, _ = control(run, "land", target)
        assert code == 1 and "no vehicle airborne" in reply["reason"], reply
        code, reply, _ = control(run, "land", 77)
        assert code == 1 and reply["reason"] == "no vehicle with sysid 77"

        # Hostile input is refused with a reason, and the mission goes on.
        assert raw(run, b"\xff\xfe garbage\n")["reason"].startswith("malformed request")
        assert raw(run, b"[1, 2]\n")["reason"] == "malformed request: not a JSON object"
        assert raw(run, b'{"command": "abort", "token": "guess"}\n')["reason"] == (
            "wrong or missing token"
        )
        token = json.loads((run / "control.json").read_text())["token"]
        reply = raw(run, json.dumps({"token": token, "command": "self-destruct"}).encode() + b"\n")
        assert reply["reason"].startswith("unknown command")
        assert raw(run, b"x" * 10_000 + b"\n")["reason"] == "request too long"
        assert gcs.proc.poll() is None

        # Abort: every airborne vehicle lands where it is, and the run ends (exit code 3).
        code, reply, _ = control(run, "abort")
        assert code == 0, reply
        exit_code = gcs.wait(40 / SPEEDUP + 60)
        stats = sim.stop()
    finally:
        gcs.kill()
        sim.kill()
    assert exit_code == 3, gcs.output()
    summary = gcs.summary()
    assert summary["exit_reason"] == "operator abort"
    assert_all_landed(stats, sim.output())
    assert not (run / "control.json").exists()
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    commands = [(e["command"], e["ok"]) for e in events if e["source"] == "operator"]
    for expected in [("pause", False), ("pause", True), ("resume", True), ("land", True),
                     ("land", False), ("abort", False), ("abort", True)]:  # fmt: skip
        assert expected in commands, (expected, commands)
