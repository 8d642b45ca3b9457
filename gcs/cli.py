"""The ``gcs`` command: one subcommand per job, each in the module that does the job.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``; this file only
lists them. Errors that name a problem (a bad scenario, fleet file or URL) end with exit code 2
and one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name → (module, one-line help)
SUBCOMMANDS = {
    "simulate": ("gcs.simulate_cli", "run the deployment law headless on simulated point masses"),
    "oracle": ("gcs.oracle_cli", "the fewest stations for 3-LOS cover of the ground truth (MILP)"),
    "positioning": ("gcs.positioning.cli", "reproduce the paper's positioning comparison"),
    "scenarios": ("gcs.scenarios_cli", "list bundled scenarios, or every scenario parameter"),
    "run": ("gcs.run_cli", "deploy a real or simulated fleet from a fleet file over MAVLink"),
    "demo": ("gcs.demo", "78 simulated vehicles on the paper scenario, flown by gcs run"),
    "control": ("gcs.control_cli", "pause, resume, land or abort a running gcs run"),
    "report": ("gcs.report", "draw the figures of a gcs run directory"),
    "sitl": ("gcs.sitl", "start N ArduPilot or PX4 SITL instances, write their fleet"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``only``, just that subcommand's module is imported (the
    others are listed, not loaded): ``gcs control`` answers in a fraction of a second, not the
    seconds numpy, numba and shapely take to import."""
    parser = argparse.ArgumentParser(
        prog="gcs",
        description="FireField ground station: deploy UAVs as UWB base stations, locate tags.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, summary) in SUBCOMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=summary)
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=summary, description=module.__doc__)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    chosen = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    args = build_parser(chosen).parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except Exception as exc:
        # Not imported, never raised: the scenario model loads only for the commands using it.
        world = sys.modules.get("sim_vehicle.world")
        if world is None or not isinstance(exc, world.ScenarioError):
            raise
        print(f"gcs {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gcs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
