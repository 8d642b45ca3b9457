"""Helpers shared by the test suite."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def module_command(module: str, *args: str) -> list[str]:
    """argv that runs ``python -m module args`` with this interpreter."""
    return [sys.executable, "-m", module, *map(str, args)]


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment for child processes: imports resolve to this checkout."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(REPO_ROOT), env.get("PYTHONPATH")] if p)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def _ephemeral_low() -> int:
    """The first port the OS hands out to sockets that bind none (Linux's default if unknown)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


_PORTS = random.Random()  # seeded per process: xdist workers pick apart


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that is free right now, below the ephemeral range.

    A port the OS picked (bind to 0) can be handed out again, to any process's outgoing
    socket, before the test binds it; a port below that range never is.
    """
    low, high = 20000, _ephemeral_low() - 64  # room for a run of consecutive ports
    for _ in range(200 if high > low else 0):
        port = _PORTS.randrange(low, high)
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def terminate(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    """SIGTERM ``proc`` if it still runs, wait ``timeout`` s, else kill it; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
