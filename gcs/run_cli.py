"""Deploy a real or simulated fleet from a fleet file: the law on live MAVLink telemetry.

The ground station connects to every vehicle, runs preflight checks, takes off all but the
first three (which are the first base stations where they stand), flies the deployment law
with velocity setpoints, lands each UAV where the law says as a UWB base station, and then
serves live firefighter positions from the UWB console until Ctrl-C. Everything is logged to
the run directory (--out, default: the fleet file's log_dir/run-<time>); `gcs report DIR`
draws its figures. `--resume DIR` goes on with a run whose ground station died: it reconnects,
keeps the registered stations, takes the airborne vehicles back and appends to DIR's logs
(``gcs.mission.resume``).

Exit codes: 0 deployed (or stopped after deployment), 1 the objective could not be met,
2 a bad fleet file, link, signing key, preflight check or run directory to resume, 130
interrupted before deployment.
Every airborne vehicle is landed on every way out.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
from pathlib import Path

from .fleet import FleetFileError, load_fleet
from .rundir import RunDir, default_run_dir
from .scenario import load_scenario

SUMMARY_KEYS = (
    "los3_fraction",
    "localizable",
    "completion_time_s",
    "base_stations",
    "uavs",
    "spares_parked",
    "collisions",
    "commands_sent",
    "commands_failed",
    "late_ticks_fraction",
    "vehicles_lost",
    "wall_time_s",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fleet", required=True, type=Path, help="fleet file (YAML)")
    parser.add_argument("--out", type=Path, help="run directory (default: log_dir/run-<time>)")
    parser.add_argument(
        "--resume",
        type=Path,
        metavar="RUN_DIR",
        help="go on with the deployment of RUN_DIR after its ground station died: reconnect, "
        "keep its stations, take the airborne vehicles back; logs append to RUN_DIR",
    )
    parser.add_argument(
        "--allow-partial", action="store_true", help="go on without vehicles that do not answer"
    )
    parser.add_argument(
        "--exit-when-deployed",
        action="store_true",
        help="exit 0 once the cover objective is met and every spare has landed",
    )
    parser.add_argument(
        "--time-limit", type=float, metavar="S", help="give up after S s (default: scenario's)"
    )
    parser.add_argument(
        "--view",
        choices=("auto", "live", "lines", "none"),
        default="auto",
        help="live terminal view, periodic lines, or nothing (auto: live on a terminal)",
    )
    from . import web

    web.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    try:
        fleet = load_fleet(args.fleet)
    except FleetFileError as exc:
        print(f"gcs run: {exc}", file=sys.stderr)
        return 2
    if fleet.signing is not None and not fleet.signing.key_file.is_file():
        print(
            f"gcs run: {args.fleet}: field 'signing.key_file': no such file "
            f"{str(fleet.signing.key_file)!r}",
            file=sys.stderr,
        )
        return 2
    world, mission = load_scenario(fleet.scenario)
    checkpoint = None
    resume = getattr(args, "resume", None)
    if resume is not None:
        from .mission.resume import ResumeError, check_fits, read_checkpoint

        if args.out is not None and Path(args.out).resolve() != resume.resolve():
            print("gcs run: --resume writes to the run directory it resumes: drop --out",
                  file=sys.stderr)  # fmt: skip
            return 2
        try:
            checkpoint = read_checkpoint(resume)
            check_fits(checkpoint, mission.name, {v.sysid for v in fleet.vehicles})
        except ResumeError as exc:
            print(f"gcs run: --resume: {exc}", file=sys.stderr)
            return 2
    out = resume or args.out or default_run_dir(fleet.log_dir)
    run_dir = RunDir(out)
    print(f"gcs run: {'resuming ' if resume else ''}run directory {out}", flush=True)
    view = args.view
    if view == "auto":
        view = "live" if sys.stdout.isatty() else "lines"
    result = asyncio.run(_run(fleet, world, mission, run_dir, args, view, checkpoint))
    print(json.dumps({k: result.summary.get(k) for k in SUMMARY_KEYS}, indent=2), flush=True)
    stream = sys.stdout if result.exit_code == 0 else sys.stderr
    print(f"gcs run: {result.reason}", file=stream, flush=True)
    print(f"gcs run: summary in {out / 'summary.json'}", flush=True)
    return result.exit_code


async def _run(
    fleet, world, mission, run_dir: RunDir, args: argparse.Namespace, view: str, checkpoint=None
):
    from .live import LiveView
    from .mission import Supervisor

    supervisor = Supervisor(
        fleet,
        world,
        mission,
        run_dir,
        allow_partial=args.allow_partial,
        exit_when_deployed=args.exit_when_deployed,
        time_limit_s=args.time_limit,
        say=lambda text: print(text, flush=True),
        resume=checkpoint,
    )
    viewer = None
    if view != "none":
        viewer = asyncio.create_task(LiveView(supervisor, tty=view == "live").run())
    server = None
    if not getattr(args, "no_web", True):  # a Namespace built without the web flags: none
        from .web.live import serve

        server = await serve(supervisor, args)
    try:
        return await supervisor.run()
    finally:
        if server is not None:
            await server.close()
        if viewer is not None:
            viewer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await viewer
