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

PX4 with its built-in SIH simulator, no 3-D simulator (``--px4 PATH_TO_px4``, the ``bin/px4``
of a ``px4_sitl_default`` build), instance i::

    PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx
    PX4_HOME_LAT=LAT PX4_HOME_LON=LON PX4_HOME_ALT=ALT [PX4_SIM_SPEED_FACTOR=K]
    px4 -i i -d BUILD/etc

has system id i + 1 (its init script sets MAV_SYS_ID) and serves its offboard/API MAVLink
link on UDP 14580 + i, sending to 127.0.0.1:14540 + i, where ``gcs run`` listens
(``udpin:127.0.0.1:14540+i``). PX4's init script sends every instance from 9 on to 14549:
those vehicles share that one link (``gcs run`` tells them apart by system id). Each instance
also binds UDP 18570 + i (a QGroundControl link, sending to 14550), 14280 + i, 13030 + i and
19450 + i, and looks for a DDS agent at 127.0.0.1:8888; its lock ``/tmp/px4_lock-i`` and
socket ``/tmp/px4-sock-i`` are machine-wide, so one machine runs one PX4 instance i at a time,
whatever the network namespaces. PX4 has no TCP server: an instance is ready once its
heartbeat arrives on its GCS port (bound only while waiting, released before ``gcs run``
binds it). The parameter and mission files in its directory are removed before it starts, so
every start has the airframe's defaults, as ArduPilot's ``-w``; its flight logs (``log/``)
stay; ``PX4_PARAM_<NAME>=VALUE`` in the environment still sets a parameter at every start
(PX4's init script). SIH simulates GPS, barometer and magnetometer: PX4's estimator flies on
GPS.

Homes: the start-box points ``sim_vehicle`` would start its vehicles at (the same seeded
lattice), mapped to latitude and longitude around a fixed geodetic origin of the scenario
frame (flat earth, the origin ``sim_vehicle`` uses), at 488 m above mean sea level. Each
vehicle's LOCAL_POSITION_NED then starts at its home (PX4: SIH_LOC_LAT0/LON0/H0, which its
init script sets from PX4_HOME_*), so the fleet file's ``origin`` is that point in the
scenario frame, and every vehicle's local frame is the scenario frame shifted.

SITL listens on every interface (neither autopilot has an option to bind only loopback): run
it, and the ground station, inside a network namespace of their own where that matters
(``unshare -n sh -c 'ip link set lo up; ...'``, as the tests do).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import yaml

from sim_vehicle.fleet import HOME_AMSL_M, geodetic
from sim_vehicle.world import World, load_world

ARDUPILOT_BASE_PORT = 5760
ARDUPILOT_PORT_STEP = 10
PX4_GCS_BASE_PORT = 14540  # where instance i's offboard link sends (PX4's px4-rc.mavlink)
PX4_SHARED_FROM = 9  # instances i ≥ 9 all send to 14540 + 9 = 14549
PX4_OWN_PORTS = (14580, 18570, 14280, 13030, 19450)  # + i: what instance i binds
PX4_LOCK = "/tmp/px4_lock-{}"  # PX4 posix: one server per instance number per machine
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
    port: int  # ArduPilot: its TCP server; PX4: the UDP port it sends to (the GCS side)
    folder: Path
    process: subprocess.Popen | None = None
    env: dict[str, str] | None = field(default=None, repr=False)  # None: inherit ours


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
    response_lag_s: ClassVar[float]  # velocity tracking lag to assume until measured, s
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

    def _prepare(self, instance: Instance) -> None:  # noqa: B027 (a hook, empty by default)
        """Make ``instance.folder`` ready for a start (it exists)."""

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
            self._prepare(instance)
            log = (instance.folder / "sitl.log").open("w")
            instance.process = subprocess.Popen(
                self.command(instance), cwd=instance.folder, env=instance.env,
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True, preexec_fn=_die_with_parent,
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
            # Until the GCS has measured each vehicle in flight (gcs.response).
            "response_lag_s": self.response_lag_s,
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
    response_lag_s = 0.5  # GUIDED velocity: 0.1–0.2 s delay + 0.3–0.4 s lag (SITL tlogs)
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


class Px4Sitl(Sitl):
    """N PX4 SITL instances with the SIH simulator (quadrotor X) for one scenario."""

    flavor = "px4"
    option = "--px4"
    response_lag_s = 1.0  # SIH offboard velocity: first-order lag of 0.7–1.3 s (SITL tlogs)
    max_count = 254  # system ids 1..254
    autostart = 10040  # airframe 10040_sihsim_quadx
    model = "sihsim_quadx"
    state_files = ("parameters.bson", "parameters_backup.bson", "dataman")  # removed per start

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
        super().__init__(binary, world, count, folder, seed=seed, speedup=speedup)
        self.etc = self.binary.parent.parent / "etc"  # build/px4_sitl_default/{bin,etc}
        if not (self.etc / "init.d-posix" / "rcS").is_file():
            raise SitlError(
                f"{self.etc}/init.d-posix/rcS not found: --px4 names the bin/px4 of a "
                "px4_sitl_default build"
            )
        for instance in self.instances:
            instance.env = self._environment(instance)

    def _instance(self, index: int, folder: Path) -> Instance:
        port = PX4_GCS_BASE_PORT + min(index, PX4_SHARED_FROM)
        return Instance(index, index + 1, f"udpin:127.0.0.1:{port}", port, folder)

    def _environment(self, instance: Instance) -> dict[str, str]:
        lat, lon = self.homes[instance.index]
        env = dict(os.environ)
        env.pop("PX4_SIM_SPEED_FACTOR", None)  # only ours: the fleet file's speedup says it
        env.update(
            PX4_SYS_AUTOSTART=str(self.autostart),
            PX4_SIMULATOR="sihsim",
            PX4_SIM_MODEL=self.model,
            PX4_HOME_LAT=f"{lat:.8f}",
            PX4_HOME_LON=f"{lon:.8f}",
            PX4_HOME_ALT=f"{HOME_AMSL_M:g}",
        )
        if self.speedup != 1.0:
            # SIH's clock; the init script stretches COM_DL_LOSS_T, COM_OF_LOSS_T with it
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speedup:g}"
        return env

    def command(self, instance: Instance) -> list[str]:
        return [str(self.binary), "-i", str(instance.index), "-d", str(self.etc)]

    def _check_free(self, instance: Instance) -> None:
        if _px4_running(instance.index):
            raise SitlError(
                f"PX4 instance {instance.index} is already running on this machine "
                f"({PX4_LOCK.format(instance.index)} is locked): stop it first"
            )
        for base in PX4_OWN_PORTS:
            if not _udp_free("0.0.0.0", base + instance.index):
                raise SitlError(
                    f"UDP port {base + instance.index} is in use: is PX4 SITL already running?"
                )
        if instance.index <= PX4_SHARED_FROM and not _udp_free("127.0.0.1", instance.port):
            raise SitlError(
                f"UDP port {instance.port} (the ground station's side) is in use: is a "
                "ground station or simulator already running?"
            )

    def _prepare(self, instance: Instance) -> None:
        for name in self.state_files:
            (instance.folder / name).unlink(missing_ok=True)

    @contextlib.contextmanager
    def _probe(self) -> Iterator[Probe]:
        """Ready once a PX4 heartbeat from its system id arrives on its GCS port."""
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        sockets: dict[int, socket.socket] = {}
        parsers: dict[int, mavlink.MAVLink] = {}
        heard: set[tuple[int, int]] = set()  # (port, sysid)
        try:
            for port in sorted({i.port for i in self.instances}):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sockets[port] = s
                s.bind(("127.0.0.1", port))
                s.setblocking(False)
                parsers[port] = mavlink.MAVLink(None)
                parsers[port].robust_parsing = True
        except OSError as exc:
            for s in sockets.values():
                s.close()
            raise SitlError(f"cannot listen on UDP {port} for PX4's heartbeat: {exc}") from None

        def serving(waiting: list[Instance]) -> set[int]:
            ports = {w.port for w in waiting}
            readable, _, _ = select.select([sockets[p] for p in ports], [], [], POLL_S)
            for port, s in sockets.items():
                if s not in readable:
                    continue
                with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
                    while True:
                        data = s.recv(65536)
                        for msg in parsers[port].parse_buffer(data) or []:
                            if (
                                msg.get_type() == "HEARTBEAT"
                                and msg.autopilot == mavlink.MAV_AUTOPILOT_PX4
                            ):
                                heard.add((port, msg.get_srcSystem()))
            return {w.index for w in waiting if (w.port, w.sysid) in heard}

        try:
            yield serving
        finally:
            for s in sockets.values():
                s.close()

    def describe(self) -> str:
        ports = sorted({i.port for i in self.instances})
        where = f"{ports[0]}" if len(ports) == 1 else f"{ports[0]}..{ports[-1]}"
        return f"{len(self.instances)} PX4 SIH SITL instance(s), GCS side UDP {where}"


def _port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _udp_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _px4_running(instance: int) -> bool:
    """Whether a PX4 server holds instance ``instance``'s lock (a POSIX lock, as PX4 takes)."""
    try:
        fd = os.open(PX4_LOCK.format(instance), os.O_RDWR)
    except FileNotFoundError:
        return False
    except OSError:
        return True  # someone else's lock file we cannot open: PX4 would fail on it too
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def _die_with_parent() -> None:
    """In each SITL child, before exec: SIGTERM it if gcs sitl dies, even by SIGKILL (Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def add_arguments(parser: argparse.ArgumentParser) -> None:
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--ardupilot", type=Path, metavar="ARDUCOPTER", help="SITL binary")
    which.add_argument(
        "--px4", type=Path, metavar="PX4", help="bin/px4 of a px4_sitl_default build (SIH)"
    )
    parser.add_argument("--count", type=int, required=True, help="number of instances")
    parser.add_argument("--scenario", default="small", help="bundled name or YAML file")
    parser.add_argument("--write-fleet", type=Path, required=True, help="fleet file to write")
    parser.add_argument("--dir", type=Path, help="scratch directories (default: beside the fleet)")
    parser.add_argument("--seed", type=int, default=0, help="start positions, as sim_vehicle's")
    parser.add_argument("--speedup", type=float, default=1.0, help="SITL clock rate")
    parser.add_argument(
        "--defaults", type=Path, help="ArduPilot parameter defaults (default: copter.parm)"
    )
    parser.add_argument(
        "--duration", type=float, help="stop after this many wall seconds (default: Ctrl-C)"
    )


def _create(args: argparse.Namespace, world: World, folder: Path) -> Sitl:
    common = {"seed": args.seed, "speedup": args.speedup}
    if args.px4 is not None:
        if args.defaults is not None:
            raise SitlError("--defaults is for --ardupilot (PX4 starts from its airframe's)")
        return Px4Sitl(args.px4, world, args.count, folder, **common)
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
