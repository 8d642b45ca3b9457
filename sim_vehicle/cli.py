"""``sim_vehicle``: N simulated PX4 or ArduPilot multicopters in one process.

Default links follow PX4 SITL: vehicle i (0-based) sends to udp 127.0.0.1:14540+i, so MAVSDK's
``udpin://0.0.0.0:14540`` finds vehicle 0. ``--url`` puts every vehicle on one link (told
apart by system id); ``--url-template`` gives one link per vehicle, e.g.
``tcpin:127.0.0.1:{5760+10*i}`` as ArduPilot SITL does. URLs use pymavlink/MAVProxy syntax.

``--loss P`` drops packets at random both ways; ``--flap PERIOD_S:DOWN_S`` takes every link
down for DOWN_S every PERIOD_S simulated seconds (every packet dropped both ways; the first
outage at a time drawn from ``--seed``, 0.5-1.5 periods in).

The signing key file holds 32 bytes, raw or as 64 hex characters. With it every vehicle
signs what it sends and drops (and counts) unsigned or wrongly signed messages.

``--write-fleet`` writes the fleet file ``gcs run`` reads once every link is open, atomically,
so a script can wait for it to appear. Ctrl-C or SIGTERM stops cleanly and prints a
per-vehicle summary.

``--uwb pty|tcp:PORT`` serves a simulated LinkTrack console (NLink frames) in the same
process: every vehicle's UWB node (id = system id) at its true position, reporting as an
anchor once landed and disarmed, and the scenario's tags walking their paths, all on the
simulated clock (``--speedup`` included). The fleet file then names it in its ``uwb`` entry.
``--uwb-silence SYSID@S`` switches one vehicle's module off at simulated time S (it sends
nothing and answers no one's ranging); ``station@S`` does so to the first vehicle that lands
after flying (a flown base station), S after it came to rest; ``SYSID@usr1`` and
``station@usr1`` when the process gets SIGUSR1 (``sim_vehicle.faults``). ``--battery-fault``,
with the same forms, fails one vehicle's battery (``sim_vehicle.battery``): its autopilot
reports it critical from then on. ``--kick-station`` pushes one landed vehicle 1.5 m along
the floor (``Fleet.kick``); it reports and ranges from there.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path

import numpy as np
import yaml

from sim_vehicle.app import Simulator
from sim_vehicle.autopilots import FLAVORS
from sim_vehicle.faults import FaultTrigger
from sim_vehicle.fleet import Fleet
from sim_vehicle.links import Faults, Link, make_link
from sim_vehicle.protocol import SignatureGate, SigningKeyError, load_signing_key
from sim_vehicle.urls import LinkUrl, UrlError, expand_template, parse_url
from sim_vehicle.uwb_console import BASE_HEIGHT_M, TAG_HEIGHT_M, ConsoleEngine, NodeState, TagWalk
from sim_vehicle.uwb_console import _endpoint as uwb_endpoint
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import ScenarioError, World, load_world
from uwb_driver.frame import Role

PX4_SITL_TEMPLATE = "udpout:127.0.0.1:{14540+i}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sim_vehicle", description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--count", type=int, default=1, help="number of vehicles, 1..254 (default 1)")
    p.add_argument("--flavor", choices=sorted(FLAVORS), default="px4", help="autopilot to mimic")
    p.add_argument("--scenario", default="paper", help="bundled scenario name or YAML file")
    p.add_argument("--seed", type=int, default=0, help="seed for start positions and faults")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--url", help="one link for all vehicles, e.g. udpout:127.0.0.1:14550")
    where.add_argument(
        "--url-template",
        help="one link per vehicle; {expr} over the index i, e.g. tcpin:127.0.0.1:{5760+10*i}",
    )
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--loss", type=float, default=0.0, help="packet loss probability, both ways")
    p.add_argument("--latency", type=float, default=0.0, help="one-way latency, ms (simulated)")
    p.add_argument(
        "--flap",
        metavar="PERIOD_S:DOWN_S",
        help="fault: every link goes down for DOWN_S every PERIOD_S simulated seconds (every "
        "packet dropped both ways); the first outage at a seeded time of 0.5-1.5 periods",
    )
    p.add_argument("--signing-key", type=Path, help="MAVLink 2 signing key: 32 raw bytes or hex")
    p.add_argument("--write-fleet", type=Path, help="write the fleet file for `gcs run` here")
    p.add_argument("--physics-hz", type=float, default=50.0, help="physics rate (default 50)")
    p.add_argument(
        "--companion-lidar",
        metavar="COMPID",
        type=int,
        help="a companion computer on component COMPID (e.g. 196 or 158) of every vehicle "
        "sends its lidar's OBSTACLE_DISTANCE (72 sectors, body frame), either flavor",
    )
    p.add_argument(
        "--drift",
        type=float,
        default=0.0,
        help="extra odometry random walk, m/sqrt(s) while flying, on top of the scenario's "
        "vehicle.nav_drift (0: none)",
    )
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--stats-json", type=Path, help="write run statistics and summary as JSON")
    p.add_argument(
        "--uwb", metavar="pty|tcp:PORT", help="serve a simulated UWB console (NLink) on a pty/TCP"
    )
    p.add_argument(
        "--no-obstacle-sensor",
        action="store_true",
        help="the autopilot reports no obstacle ranges (ArduPilot without PRX1_TYPE, PX4 "
        "without collision prevention); --companion-lidar may still supply them",
    )
    p.add_argument(
        "--velocity-lag",
        type=float,
        default=0.0,
        metavar="S",
        help="horizontal velocity tracking's first-order time constant, s (default 0: instant; "
        "PX4 SIH fits 0.7-1.0, ArduCopter SITL about 0.55 with its delay)",
    )
    p.add_argument("--uwb-rate", type=float, default=20.0, help="tag report rate, Hz (default 20)")
    p.add_argument(
        "--uwb-base-rate", type=float, default=5.0, help="vehicle node report rate, Hz (default 5)"
    )
    p.add_argument(
        "--uwb-silence",
        metavar="SYSID@S|station@S|SYSID@usr1|station@usr1",
        type=FaultTrigger.parse,
        help="fault: one vehicle's UWB module falls silent, at simulated time S, or S after "
        "the first vehicle that flew comes to rest on the floor (station@S); @usr1: on SIGUSR1",
    )
    p.add_argument(
        "--battery-fault",
        metavar="SYSID@S|station@S|SYSID@usr1|station@usr1",
        type=FaultTrigger.parse,
        help="fault: one vehicle's battery fails (a damaged cell: 4 %% left, one cell's "
        "voltage gone) and its autopilot reports it critical; whom and when as --uwb-silence",
    )
    p.add_argument(
        "--kick-station",
        metavar="SYSID@S|station@S|SYSID@usr1|station@usr1",
        type=FaultTrigger.parse,
        help="fault: one landed vehicle is kicked 1.5 m along the floor (to the first free "
        "spot around it) and goes on reporting from there; whom and when as --uwb-silence",
    )
    p.add_argument(
        "--ideal",
        action="store_true",
        help="no error sources: navigation without drift (vehicle.nav_drift: none) and the "
        "ideal UWB model (the paper's premise: concrete everywhere, the NLOS hint always right, "
        "no LOS bias); default: the scenario's (docs/error_model.md, docs/navigation.md)",
    )
    return p


def vehicle_urls(args: argparse.Namespace) -> list[LinkUrl]:
    if args.url:
        url = parse_url(args.url)
        return [url] * args.count
    template = args.url_template or PX4_SITL_TEMPLATE
    urls = [expand_template(template, i) for i in range(args.count)]
    if len(set(urls)) != len(urls):
        raise UrlError(f"template '{template}' gives the same URL to several vehicles")
    return urls


def fleet_document(
    args: argparse.Namespace, world: World, fleet: Fleet, urls: list[LinkUrl]
) -> dict[str, object]:
    """The fleet file (docs/architecture.md): what `gcs run` needs to reach every vehicle."""
    scenario = args.scenario
    if Path(scenario).exists():
        scenario = str(Path(scenario).resolve())
    doc: dict[str, object] = {
        "scenario": scenario,
        "vehicles": [
            {
                "url": str(urls[i].peer()),
                "sysid": int(fleet.sysids[i]),
                "uwb_node": int(fleet.sysids[i]),
                "origin": [round(float(x), 4) for x in fleet.origin[i]],
            }
            for i in range(fleet.count)
        ],
        "takeoff_altitude_m": world.spec.vehicle.takeoff_altitude_m,
    }
    drifting = (world.spec.vehicle.nav_drift is not None and not args.ideal) or args.drift > 0
    if drifting:  # its navigation drifts: the GCS fuses odometry with UWB ranges
        doc["uwb_aiding"] = True
    if args.signing_key:
        doc["signing"] = {"key_file": str(args.signing_key.resolve())}
    return doc


KICK_M = 1.5  # how far --kick-station pushes a landed vehicle


class FleetUwbNodes:
    """The console's nodes: every vehicle (node id = system id) and the scenario's tags.

    A vehicle reports as an anchor once it rests on the floor with its motors off, as a plain
    node otherwise; its module sits ``BASE_HEIGHT_M`` above the airframe's position. A module
    switched off (``--uwb-silence``, a :class:`FaultTrigger`) is left out: it neither
    reports nor is ranged.
    """

    def __init__(self, fleet: Fleet, world: World, silence: FaultTrigger | None = None) -> None:
        self.fleet = fleet
        self.silence = silence
        self.tags = {t.node_id: TagWalk(t.path, t.speed_m_s, t.loop) for t in world.spec.tags}
        clash = sorted(set(self.tags) & {int(s) for s in fleet.sysids})
        if clash:
            raise ValueError(f"scenario tag node ids {clash} clash with vehicle system ids")

    def __call__(self, t: float) -> dict[int, NodeState]:
        fleet = self.fleet
        pos = fleet.pos.copy()
        anchored = fleet.on_ground_mask() & ~fleet.motors
        off = None
        if self.silence is not None:
            was = self.silence.hit
            off = self.silence.fired(t, fleet, anchored)
            if off is not None and was is None:
                print(f"sim_vehicle: UWB module of sysid {off} off at t = {t:.1f} s", flush=True)
        states = {
            int(sysid): NodeState(
                Role.ANCHOR if anchored[i] else Role.NODE,
                (float(pos[i, 0]), float(pos[i, 1]), float(pos[i, 2]) + BASE_HEIGHT_M),
            )
            for i, sysid in enumerate(fleet.sysids)
            if int(sysid) != off
        }
        for nid, walk in self.tags.items():
            states[nid] = NodeState(Role.TAG, (*walk.position(t), TAG_HEIGHT_M))
        return states


def write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)


class SimVehicleApp:
    """The CLI's objects, built from arguments.

    To extend it (a simulated UWB console fed with the true positions, say): register a
    periodic task with ``simulator.add_periodic(period_s, callback)`` (the callback reads
    ``fleet.pos``, ``fleet.motors``, ``fleet.on_ground_mask()``, ``fleet.sysids``), add an
    ``async`` opener to ``openers`` (run before the fleet file is written, e.g. to start a
    server) and entries to ``fleet_extras`` (e.g. ``{"uwb": {...}}``) for the fleet file.
    """

    def __init__(self, args: argparse.Namespace) -> None:
        if not 1 <= args.count <= 254:
            raise ValueError(f"--count {args.count}: must be 1..254 (255 is the GCS)")
        if not 0.0 <= args.velocity_lag <= 10.0:  # also refuses NaN
            raise ValueError(f"--velocity-lag {args.velocity_lag}: must be 0..10 s")
        silence = args.uwb_silence
        if silence is not None and not args.uwb:
            raise ValueError("--uwb-silence needs the UWB console (--uwb)")
        for option, fault in (
            ("--uwb-silence", silence),
            ("--battery-fault", args.battery_fault),
            ("--kick-station", args.kick_station),
        ):
            if fault is not None and not fault.station and fault.sysid > args.count:
                raise ValueError(f"{option}: no vehicle with sysid {fault.sysid}")
        self.args = args
        self.world = load_world(args.scenario)
        self.key = load_signing_key(args.signing_key) if args.signing_key else None
        self.fleet = Fleet(
            self.world,
            FLAVORS[args.flavor],
            args.count,
            seed=args.seed,
            key=self.key,
            physics_hz=args.physics_hz,
            drift_sigma=args.drift,
            ideal=args.ideal,
            companion_compid=args.companion_lidar,
            obstacle_sensor=not args.no_obstacle_sensor,
            velocity_lag_s=args.velocity_lag,
        )
        self.urls = vehicle_urls(args)
        faults = Faults(args.loss, args.latency / 1000.0, args.speedup, args.seed, args.flap)
        links: dict[LinkUrl, Link] = {}
        for url in self.urls:
            if url not in links:
                gate = SignatureGate(self.key) if self.key else None
                links[url] = make_link(url, faults, gate)
        self.simulator = Simulator(self.fleet, [links[u] for u in self.urls], args.speedup)
        self.openers: list[Callable[[], Awaitable[None]]] = []
        self.closers: list[Callable[[], None]] = []
        self.fleet_extras: dict[str, object] = {}
        if args.speedup != 1.0:
            self.fleet_extras["speedup"] = args.speedup
        if args.uwb:
            self._add_uwb_console(args)
        if args.battery_fault is not None:
            self._add_battery_fault(args.battery_fault)
        if args.kick_station is not None:
            self._add_kick(args.kick_station)
        self._warm_up()

    def _add_battery_fault(self, fault: FaultTrigger) -> None:
        """Fail the battery of the vehicle ``fault`` hits."""

        def strike(i: int, sysid: int, t: float) -> None:
            self.fleet.vehicles[i].fail_battery()
            print(f"sim_vehicle: battery of sysid {sysid} failed at t = {t:.1f} s", flush=True)

        self._add_vehicle_fault(fault, strike)

    def _add_kick(self, fault: FaultTrigger) -> None:
        """Push the vehicle ``fault`` hits KICK_M along the floor."""

        def strike(i: int, sysid: int, t: float) -> None:
            to = self.fleet.kick(i, KICK_M)
            print(
                f"sim_vehicle: sysid {sysid} kicked to ({to[0]:.2f}, {to[1]:.2f}) at t = {t:.1f} s",
                flush=True,
            )

        self._add_vehicle_fault(fault, strike)

    def _add_vehicle_fault(
        self, fault: FaultTrigger, strike: Callable[[int, int, float], None]
    ) -> None:
        """Check ``fault``'s trigger once a simulated second; once it fires, ``strike``
        (vehicle index, system id, t) the vehicle it hit, once."""
        fleet = self.fleet

        def check(t: float) -> None:
            if fault.hit is not None:
                return
            sysid = fault.fired(t, fleet, fleet.on_ground_mask() & ~fleet.motors)
            if sysid is not None:
                strike(list(fleet.sysids).index(sysid), sysid, t)

        self.simulator.add_periodic(1.0, check)

    def _warm_up(self) -> None:
        """Load (on a fresh machine: compile) every compiled kernel before the clock starts.

        A kernel's first call mid-run stalls the physics for seconds on a fresh machine. A
        throwaway fleet and console, so the run's own state and random draws are untouched.
        """
        fleet = Fleet(self.world, FLAVORS[self.args.flavor], min(self.args.count, 3))
        fleet.pos[:, 2] = 1.0  # airborne: the wall checks and scans run
        fleet.vel[:, 0] = 1.0
        for _ in range(3):
            fleet.step()
        fleet.scan(np.arange(fleet.count))
        if self.args.uwb:
            console = ConsoleEngine(
                self.world, FleetUwbNodes(fleet, self.world),
                UwbErrorModel.for_world(self.world, ideal=self.args.ideal or None),
                tag_rate_hz=self.args.uwb_rate, base_rate_hz=self.args.uwb_base_rate,
            )  # fmt: skip
            for k in range(3):
                console.step(k * console.tick_s * 10)

    def _add_uwb_console(self, args: argparse.Namespace) -> None:
        """The simulated UWB console, stepped by the simulator's clock after every tick."""
        engine = ConsoleEngine(
            self.world,
            FleetUwbNodes(self.fleet, self.world, args.uwb_silence),
            UwbErrorModel.for_world(self.world, ideal=self.args.ideal or None),
            tag_rate_hz=args.uwb_rate,
            base_rate_hz=args.uwb_base_rate,
            seed=args.seed,
        )
        endpoint = uwb_endpoint(args.uwb, None)
        self.uwb_endpoint = endpoint

        def serve(t: float) -> None:
            data = engine.step(t)
            if data:
                endpoint.write(data)

        self.simulator.add_periodic(engine.tick_s, serve)
        self.closers.append(endpoint.close)
        self.fleet_extras["uwb"] = {"url": endpoint.url, "protocol": "nlink"}

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        a = self.args
        triggers = [f for f in (a.uwb_silence, a.battery_fault, a.kick_station) if f is not None]
        if triggers:
            loop.add_signal_handler(signal.SIGUSR1, lambda: [f.trigger() for f in triggers])
        sim = self.simulator
        try:
            await sim.open()
            for opener in self.openers:
                await opener()
        except OSError as exc:
            await sim.close()
            for close in self.closers:
                close()
            print(f"sim_vehicle: error: cannot open link: {exc}", file=sys.stderr)
            return 2
        a = self.args
        first, last = self.urls[0], self.urls[-1]
        where = str(first) if first == last else f"{first} .. {last}"
        print(
            f"sim_vehicle: {a.count} {a.flavor} vehicle(s), scenario {self.world.spec.name}, "
            f"links {where}, speedup {a.speedup:g}, signing {'on' if self.key else 'off'}",
            flush=True,
        )
        if a.write_fleet:
            doc = fleet_document(a, self.world, self.fleet, self.urls) | self.fleet_extras
            write_atomically(
                a.write_fleet, yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
            )
            print(f"sim_vehicle: fleet file written to {a.write_fleet}", flush=True)
        duration = a.duration if a.duration is not None else float("inf")
        try:
            stats = await sim.run(stop, duration)
        finally:
            await sim.close()
            for close in self.closers:
                close()
        print(sim.summary_table(), flush=True)
        if a.stats_json:
            report = {
                "stats": stats.as_dict(),
                "links": sim.link_summary(),
                "vehicles": self.fleet.summary(),
            }
            write_atomically(a.stats_json, json.dumps(report, indent=2))
        return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        app = SimVehicleApp(args)
    except (ScenarioError, UrlError, SigningKeyError, ValueError) as exc:
        print(f"sim_vehicle: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the UWB console's TCP port is taken
        print(f"sim_vehicle: error: cannot serve the UWB console: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(app.run())
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
