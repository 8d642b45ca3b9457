"""End-to-end helpers: sim_vehicle and `gcs run` as real child processes on real sockets.

Waits are on events (a file appearing, a line in events.jsonl, a process exiting) with
generous timeouts, never fixed sleeps: the machine is shared.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import termios
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from tests.util import REPO_ROOT, free_port, module_command, subprocess_env

SPEEDUP = 3.0  # simulated seconds per wall second in these tests
PERIODIC_EVENTS = {"loop_health"}  # written while the GCS lives, whether it gets on or not


STORY_EVENTS = {
    "deployment_start", "exploration_complete", "plan_complete", "cover_complete", "deployed",
    "uav_lost", "uav_regained", "vehicle_resumes", "vehicle_not_resumable", "site_assigned",
    "station_registered", "velocity_response", "launch_retry", "spare_parked",
    "left_velocity_control", "run_end",
}  # fmt: skip


def wait_for(
    predicate: Callable[[], Any],
    timeout: float,
    what: str,
    poll: float = 0.1,
    progress: Callable[[], Any] | None = None,
) -> Any:
    """Poll ``predicate`` until it is true. With ``progress``, ``timeout`` counts from the last
    change of ``progress()``: a slow host that is still getting on with the work is waited
    for, one that has stalled fails after ``timeout``."""
    deadline = time.monotonic() + timeout
    seen = progress() if progress is not None else None
    while True:
        value = predicate()
        if value:
            return value
        if progress is not None and (now := progress()) != seen:
            seen, deadline = now, time.monotonic() + timeout
        if time.monotonic() > deadline:
            stalled = " with no progress" if progress is not None else ""
            raise AssertionError(f"timed out after {timeout:g} s{stalled} waiting for {what}")
        time.sleep(poll)


class Sim:
    """``python -m sim_vehicle`` with the UWB console, a fleet file and a stats file."""

    def __init__(self, folder: Path, *args: object, count: int = 8, url: str | None = None):
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.fleet_path = folder / "fleet.yaml"
        self.stats_path = folder / "sim_stats.json"
        self.log_path = folder / "sim_vehicle.log"
        self.port = free_port()
        where = (
            ["--url", url or f"udpout:127.0.0.1:{self.port}"]
            if "--url-template" not in [str(a) for a in args]
            else []
        )
        cmd = module_command(
            "sim_vehicle", "--count", count, "--scenario", "small", "--speedup", SPEEDUP,
            "--uwb", "tcp:0", *where, *args,
            "--write-fleet", self.fleet_path, "--stats-json", self.stats_path,
        )  # fmt: skip
        self._log = self.log_path.open("w")
        self.proc = subprocess.Popen(
            cmd, cwd=REPO_ROOT, env=subprocess_env(), stdin=subprocess.DEVNULL,
            stdout=self._log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        wait_for(
            lambda: self.fleet_path.exists() or self.proc.poll() is not None,
            90,
            "the fleet file",
        )
        assert self.proc.poll() is None, f"sim_vehicle exited early:\n{self.output()}"
        self.fleet = yaml.safe_load(self.fleet_path.read_text())

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def write_fleet(self, path: Path, **changes: Any) -> Path:
        doc = dict(self.fleet) | changes
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        return path

    def stop(self) -> dict[str, Any]:
        """SIGTERM; the stats file (its per-vehicle summary is the vehicles' own truth)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return json.loads(self.stats_path.read_text())

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._log.closed:
            self._log.close()


class Gcs:
    """``python -m gcs run --fleet F --out DIR ...`` with its output captured.

    With ``terminal`` its stdout is a pseudo-terminal (120 × 40), so it shows the live view;
    a thread copies what it draws into the log.
    """

    def __init__(
        self, fleet: Path, out: Path, *args: str, terminal: bool = False, resume: bool = False
    ) -> None:
        """With ``resume``: ``gcs run --resume OUT`` (its events are read from the start of
        OUT's events.jsonl, the earlier run's too; its output goes to OUT.resumed.log)."""
        self.out = out
        self._events: list[dict[str, Any]] = []
        self._events_offset = 0
        self.log_path = out.parent / f"{out.name}{'.resumed' if resume else ''}.log"
        self._log = self.log_path.open("w")
        view = "live" if terminal else "lines"
        where = ("--resume", out) if resume else ("--out", out)
        command = module_command("gcs", "run", "--fleet", fleet, *where, "--view", view)
        stdout = self._log
        if terminal:
            master, slave = os.openpty()
            fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
            stdout = slave
        self.proc = subprocess.Popen(
            [*command, *args], cwd=REPO_ROOT, env=subprocess_env(TERM="xterm-256color"),
            stdin=subprocess.DEVNULL, stdout=stdout, stderr=subprocess.STDOUT,
        )  # fmt: skip
        if terminal:
            os.close(slave)
            self._copier = threading.Thread(target=self._copy, args=(master,), daemon=True)
            self._copier.start()

    def _copy(self, master: int) -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            self._log.write(data.decode("utf-8", "replace"))
            self._log.flush()
        os.close(master)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def wait(self, timeout: float) -> int:
        """Wait for the exit; ``timeout`` counts from the run's last progress (an event)."""
        try:
            wait_for(lambda: self.proc.poll() is not None, timeout, "gcs run to finish",
                     poll=0.2, progress=self.progress)  # fmt: skip
        except AssertionError as exc:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(60)
            raise AssertionError(f"{exc}:\n{self.output()}") from None
        code = self.proc.wait()
        if hasattr(self, "_copier"):
            self._copier.join(10)
        self._log.close()
        return code

    def events(self) -> list[dict[str, Any]]:
        """Every event written so far (read on from where the last call stopped)."""
        path = self.out / "events.jsonl"
        if not path.exists():
            return list(self._events)
        with path.open("rb") as fh:
            fh.seek(self._events_offset)
            data = fh.read()
        end = data.rfind(b"\n") + 1  # a line being written waits for the next call
        for line in data[:end].splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                self._events.append(json.loads(line))
        self._events_offset += end
        return list(self._events)

    def progress(self) -> int:
        """How far the run has got: its events, less the periodic health reports."""
        return sum(e.get("event") not in PERIODIC_EVENTS for e in self.events())

    def wait_event(self, predicate: Callable[[dict], bool], timeout: float, what: str) -> dict:
        """The first event matching ``predicate``; ``timeout`` counts from the last progress."""

        def found():
            assert self.proc.poll() is None, f"gcs run exited early:\n{self.output()}"
            return next((e for e in self.events() if predicate(e)), None)

        return wait_for(found, timeout, what, poll=0.2, progress=self.progress)

    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "summary.json").read_text())

    def story(self, lines: int = 40) -> str:
        """What a failed run did, for the assertion's message: CI keeps no run directory."""
        events = self.events()
        kinds = Counter(e["event"] for e in events)
        told = [
            e for e in events
            if e["event"] in STORY_EVENTS or "fail" in e["event"] or "error" in e["event"]
        ]  # fmt: skip
        text = [f"events: {dict(kinds.most_common())}"]
        text += [json.dumps(e)[:300] for e in told[-60:]]
        text += ["--- gcs output (tail) ---", *self.output().splitlines()[-lines:]]
        return "\n".join(text)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._log.closed:
            self._log.close()


def run_gcs(*args: object, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """`gcs ARGS` to completion (for errors that end it quickly)."""
    return subprocess.run(
        module_command("gcs", *args), cwd=REPO_ROOT, env=subprocess_env(),
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def flying_events(gcs: Gcs) -> set[int]:
    return {e["sysid"] for e in gcs.events() if e.get("event") == "under_velocity_control"}


def assert_all_landed(stats: dict[str, Any], sim_output: str) -> None:
    """Every vehicle disarmed on the floor, by the simulator's own truth."""
    for v in stats["vehicles"]:
        assert v["armed"] is False, f"vehicle {v['sysid']} still armed:\n{sim_output[-3000:]}"
        assert v["position"][2] <= 0.02, f"vehicle {v['sysid']} airborne at {v['position']}"


class UdpRelay:
    """One vehicle's UDP link through a separate process: kill it to silence that vehicle.

    The vehicle sends to ``listen_port``; the relay forwards to the GCS at ``gcs_port`` and the
    GCS's answers back to the vehicle.
    """

    SCRIPT = r"""
import select, signal, socket, sys
listen, target = int(sys.argv[1]), int(sys.argv[2])
a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); a.bind(("127.0.0.1", listen))
b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); b.bind(("127.0.0.1", 0))
peer = None
muted = [False]  # SIGUSR1 toggles dropping what the vehicle sends
signal.signal(signal.SIGUSR1, lambda *_: muted.__setitem__(0, not muted[0]))
print("ready", flush=True)
while True:
    try:
        ready = select.select([a, b], [], [])[0]
    except InterruptedError:
        continue
    for s in ready:
        data, addr = s.recvfrom(65536)
        if s is a:
            peer = addr
            if not muted[0]:
                b.sendto(data, ("127.0.0.1", target))
        elif peer is not None:
            a.sendto(data, peer)
"""

    def __init__(self, listen_port: int, gcs_port: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", self.SCRIPT, str(listen_port), str(gcs_port)],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        ready, _, _ = select.select([self.proc.stdout], [], [], 30)
        assert ready and self.proc.stdout.readline().strip() == "ready"

    def toggle_mute(self) -> None:
        """Start or stop dropping what the vehicle sends (the GCS still reaches it)."""
        self.proc.send_signal(signal.SIGUSR1)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()


class Listener:
    """An independent pymavlink peer on a UDP port: the vehicles' state from their heartbeats
    and EXTENDED_SYS_STATE (sends nothing, so the vehicles see no ground station)."""

    def __init__(self, port: int) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
        self.armed: dict[int, bool] = {}
        self.landed_state: dict[int, int] = {}

    def poll(self, duration: float = 0.5) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        end = time.monotonic() + duration
        while time.monotonic() < end:
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            sysid = msg.get_srcSystem()
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.armed[sysid] = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "EXTENDED_SYS_STATE":
                self.landed_state[sysid] = msg.landed_state

    def all_down(self, sysids: set[int]) -> bool:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self.poll()
        return all(
            self.armed.get(s) is False
            and self.landed_state.get(s) == mavlink.MAV_LANDED_STATE_ON_GROUND
            for s in sysids
        )

    def close(self) -> None:
        self.conn.close()


def udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True
