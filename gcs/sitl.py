"""``gcs sitl``: start N real autopilots in software-in-the-loop and write their fleet file.

The autopilots are built outside this repository (README, "Real autopilots in SITL"); this
command only starts them, each in its own scratch directory ``instance-i`` under ``--dir``
(its parameters, logs and ``sitl.log``), with a home position matching the scenario's start
box, waits until every one serves MAVLink, writes the fleet file ``gcs run`` reads, and keeps
them running until Ctrl-C or SIGTERM, when it stops them all.

ArduCopter (``--ardupilot PATH_TO_arducopter``), instance i::

    arducopter -w --model quad -I i --sysid i+1 --home LAT,LON,ALT,0 --defaults copter.parm
               [--speedup K]

serves MAVLink on TCP 5760 + 10·i (SERIAL0: the ground station; SERIAL1 at 5762 + 10·i is
free for a companion computer). ``copter.parm`` is found beside the build
(``Tools/autotest/default_params/copter.parm`` of its source tree) unless ``--defaults``
names it. ``-w`` wipes the EEPROM: every start has the defaults.

Homes: the start-box points ``sim_vehicle`` would start its vehicles at (the same seeded
lattice), mapped to latitude and longitude around a fixed geodetic origin of the scenario
frame (flat earth, the origin ``sim_vehicle`` uses), at 488 m above mean sea level. Each
vehicle's LOCAL_POSITION_NED then starts at its home, so the fleet file's ``origin`` is that
point in the scenario frame, and every vehicle's local frame is the scenario frame shifted.

SITL listens on every interface (it has no option to bind only loopback): run it, and the
ground station, inside a network namespace of their own where that matters
(``unshare -n sh -c 'ip link set lo up; ...'``, as the tests do).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import yaml

from sim_vehicle.fleet import HOME_AMSL_M, geodetic
from sim_vehicle.world import World, load_world

ARDUPILOT_BASE_PORT = 5760
ARDUPILOT_PORT_STEP = 10
READY_TIMEOUT_S = 60.0
POLL_S = 0.2

# Tells gcs sitl which instances serve MAVLink now, given those still waiting; it may block
# for up to POLL_S.
Probe = Callable[[list["Instance"]], set[int]]


def start_points(world: World, count: int, seed: int) -> np.ndarray:
    """The start-box points sim_vehicle starts ``count`` vehicles at for ``seed``."""
    rng = np.random.default_rng(seed)
    tight = 2 * world.spec.vehicle.body_radius_m + 0.2
    return world.start_positions(count, rng, spacing=max(1.0, tight))


@dataclass
class Instance:
    index: int
    sysid: int
    url: str  # what gcs run opens
    port: int
    folder: Path
    process: subprocess.Popen | None = None


class SitlError(Exception):
    """SITL cannot be started as asked (a missing binary or defaults file, a port in use)."""


class Sitl(ABC):
    """N SITL instances of one autopilot for one scenario: start, wait, fleet file, stop.

    A subclass says how instance i is started (:meth:`command`, :meth:`_instance`), what
    must be free before it starts (:meth:`_check_free`) and how to tell it serves MAVLink
    (:meth:`_probe`).
    """

    flavor: ClassVar[str]
    option: ClassVar[str]  # the command-line option naming the binary
    max_count: ClassVar[int]

    def __init__(
        self,
        binary: Path,
        world: World,
        count: int,
        folder: Path,
        *,
        seed: int = 0,
        speedup: float = 1.0,
    ) -> None:
        if not binary.is_file():
            raise SitlError(f"{self.option} {binary}: no such file (build it: README)")
        if not 1 <= count <= self.max_count:
            raise SitlError(f"--count {count}: must be 1..{self.max_count}")
        if not speedup > 0:
            raise SitlError(f"--speedup {speedup}: must be > 0")
        self.binary = binary.resolve()
        self.world = world
        self.speedup = speedup
        self.origins = start_points(world, count, seed)
        self.homes = np.stack(geodetic(self.origins), axis=1)  # (count, 2) latitude, longitude
        self.instances = [self._instance(i, folder / f"instance-{i}") for i in range(count)]

    @abstractmethod
    def _instance(self, index: int, folder: Path) -> Instance: ...

    @abstractmethod
    def command(self, instance: Instance) -> list[str]: ...

    @abstractmethod
    def _check_free(self, instance: Instance) -> None:
        """Raise SitlError if what ``instance`` needs (ports, locks) is taken."""

    @abstractmethod
    def _probe(self) -> contextlib.AbstractContextManager[Probe]:
        """A probe for :meth:`wait_ready`, holding whatever it needs while the wait lasts."""

    @abstractmethod
    def describe(self) -> str:
        """One line: how many instances of what, and where the ground station reaches them."""

    def start(self) -> None:
        for instance in self.instances:
            try:
                self._check_free(instance)
            except SitlError:
                self.stop()
                raise
            instance.folder.mkdir(parents=True, exist_ok=True)
            log = (instance.folder / "sitl.log").open("w")
            instance.process = subprocess.Popen(
                self.command(instance), cwd=instance.folder, stdin=subprocess.DEVNULL,
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                preexec_fn=_die_with_parent,
            )  # fmt: skip
            log.close()

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        """Until every instance serves MAVLink; SitlError if one exits or ``timeout`` s pass."""
        deadline = time.monotonic() + timeout
        waiting = list(self.instances)
        with self._probe() as serving:
            while waiting:
                for instance in waiting:
                    if instance.process.poll() is not None:
                        log = (instance.folder / "sitl.log").read_text()[-2000:]
                        raise SitlError(f"SITL instance {instance.index} exited:\n{log}")
                ready = serving(waiting)
                waiting = [w for w in waiting if w.index not in ready]
                if waiting and time.monotonic() > deadline:
                    raise SitlError(
                        f"SITL instance(s) {[w.index for w in waiting]} not serving after "
                        f"{timeout:g} s"
                    )

    def fleet_document(self, scenario: str) -> dict[str, object]:
        doc: dict[str, object] = {
            "scenario": scenario,
            "vehicles": [
                {
                    "url": inst.url,
                    "sysid": inst.sysid,
                    "uwb_node": inst.sysid,
                    "origin": [round(float(c), 4) for c in self.origins[inst.index]],
                }
                for inst in self.instances
            ],
            "takeoff_altitude_m": self.world.spec.vehicle.takeoff_altitude_m,
        }
        if self.speedup != 1.0:
            doc["speedup"] = self.speedup
        return doc

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every instance, SIGKILL one still there after ``timeout`` s; then SIGKILL
        whatever is left of its process group (a child of a start cut short)."""
        for instance in self.instances:
            if instance.process is not None and instance.process.poll() is None:
                instance.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for instance in self.instances:
            p = instance.process
            if p is None:
                continue
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)  # its own session: the group is its id


class ArduPilotSitl(Sitl):
    """N ArduCopter SITL instances for one scenario."""

    flavor = "ardupilot"
    option = "--ardupilot"
    max_count = 250

    def __init__(
        self,
        binary: Path,
        world: World,
        count: int,
        folder: Path,
        *,
        seed: int = 0,
        speedup: float = 1.0,
        defaults: Path | None = None,
    ) -> None:
        super().__init__(binary, world, count, folder, seed=seed, speedup=speedup)
        self.defaults = (defaults or self._defaults_beside(self.binary)).resolve()
        if not self.defaults.is_file():
            raise SitlError(f"defaults file {self.defaults} not found (give --defaults)")

    @staticmethod
    def _defaults_beside(binary: Path) -> Path:
        """``Tools/autotest/default_params/copter.parm`` of the tree ``build/sitl/bin`` is in."""
        return binary.parents[3] / "Tools/autotest/default_params/copter.parm"

    def _instance(self, index: int, folder: Path) -> Instance:
        port = ARDUPILOT_BASE_PORT + ARDUPILOT_PORT_STEP * index
        return Instance(index, index + 1, f"tcp:127.0.0.1:{port}", port, folder)

    def command(self, instance: Instance) -> list[str]:
        lat, lon = self.homes[instance.index]
        home = f"{lat:.8f},{lon:.8f},{HOME_AMSL_M:g},0"
        cmd = [
            str(self.binary), "-w", "--model", "quad", "-I", str(instance.index),
            "--sysid", str(instance.sysid), "--home", home, "--defaults", str(self.defaults),
        ]  # fmt: skip
        if self.speedup != 1.0:
            cmd += ["--speedup", f"{self.speedup:g}"]
        return cmd

    def _check_free(self, instance: Instance) -> None:
        if _port_taken(instance.port):
            raise SitlError(f"TCP port {instance.port} is in use: is SITL already running?")

    @contextlib.contextmanager
    def _probe(self) -> Iterator[Probe]:
        """Ready once its TCP server accepts connections (SITL then serves MAVLink)."""

        def serving(waiting: list[Instance]) -> set[int]:
            ready = {w.index for w in waiting if _port_taken(w.port)}
            if len(ready) < len(waiting):
                time.sleep(POLL_S)
            return ready

        yield serving

    def describe(self) -> str:
        first, last = self.instances[0].port, self.instances[-1].port
        return f"{len(self.instances)} ArduCopter SITL instance(s) on TCP {first}..{last}"


def _port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _die_with_parent() -> None:
    """In each SITL child, before exec: SIGTERM it if gcs sitl dies, even by SIGKILL (Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def add_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--ardupilot", type=Path, metavar="ARDUCOPTER", help="SITL binary")
    parser.add_argument("--count", type=int, required=True, help="number of instances")
    parser.add_argument("--scenario", default="small", help="bundled name or YAML file")
    parser.add_argument("--write-fleet", type=Path, required=True, help="fleet file to write")
    parser.add_argument("--dir", type=Path, help="scratch directories (default: beside the fleet)")
    parser.add_argument("--seed", type=int, default=0, help="start positions, as sim_vehicle's")
    parser.add_argument("--speedup", type=float, default=1.0, help="SITL clock rate")
    parser.add_argument("--defaults", type=Path, help="parameter defaults (default: copter.parm)")
    parser.add_argument(
        "--duration", type=float, help="stop after this many wall seconds (default: Ctrl-C)"
    )


def _create(args: argparse.Namespace, world: World, folder: Path) -> Sitl:
    common = {"seed": args.seed, "speedup": args.speedup}
    return ArduPilotSitl(
        args.ardupilot, world, args.count, folder, defaults=args.defaults, **common
    )


def run(args: argparse.Namespace) -> int:
    world = load_world(args.scenario)
    folder = args.dir or args.write_fleet.resolve().parent / "sitl"
    try:
        fleet = _create(args, world, folder)
    except SitlError as exc:
        print(f"gcs sitl: {exc}", file=sys.stderr)
        return 2
    stop = False

    def on_signal(sig: int, frame: object) -> None:
        nonlocal stop
        stop = True

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        fleet.start()
        fleet.wait_ready()
        scenario = args.scenario
        if Path(scenario).exists():
            scenario = str(Path(scenario).resolve())
        doc = fleet.fleet_document(scenario)
        tmp = args.write_fleet.with_name(f".{args.write_fleet.name}.tmp")
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
        tmp.replace(args.write_fleet)  # atomically: a script may wait for it to appear
        print(
            f"gcs sitl: {fleet.describe()}, scenario {world.spec.name}; fleet file "
            f"{args.write_fleet}; Ctrl-C stops them",
            flush=True,
        )
        end = math.inf if args.duration is None else time.monotonic() + args.duration
        while not stop and time.monotonic() < end:
            dead = [i.index for i in fleet.instances if i.process.poll() is not None]
            if dead:
                print(f"gcs sitl: instance(s) {dead} exited; stopping", file=sys.stderr)
                return 1
            time.sleep(0.2)
    except SitlError as exc:
        print(f"gcs sitl: {exc}", file=sys.stderr)
        return 2
    finally:
        fleet.stop()
        print("gcs sitl: stopped", flush=True)
    return 0
