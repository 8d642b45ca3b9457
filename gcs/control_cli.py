"""``gcs control RUN_DIR COMMAND [SYSID]``: command a running ``gcs run`` (gcs/operator.py).

COMMAND is one of status, pause, resume, land SYSID, land-all, abort, spares-home. Prints the
mission's JSON reply; exit code 0 if the command was accepted, 1 if it was refused (the reply
says why), 2 if no running mission answered in RUN_DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .operator import COMMANDS, ControlError, send_command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run's directory")
    parser.add_argument("command", choices=COMMANDS, metavar="COMMAND", help=", ".join(COMMANDS))
    parser.add_argument("sysid", type=int, nargs="?", help="the vehicle, for land")


def run(args: argparse.Namespace) -> int:
    if args.command == "land" and args.sysid is None:
        print("gcs control: land needs a SYSID", file=sys.stderr)
        return 2
    try:
        reply = send_command(args.run_dir, args.command, args.sysid)
    except ControlError as exc:
        print(f"gcs control: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1
