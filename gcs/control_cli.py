"""``gcs control RUN_DIR COMMAND [SYSID | X0,Y0,X1,Y1]``: command a running ``gcs run``
(gcs/operator.py).

COMMAND is one of status, pause, resume, land SYSID, land-all, abort, spares-home, hazard
X0,Y0,X1,Y1 (the rectangle [X0, X1] × [Y0, Y1] in m, no-go from now on). Prints the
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
    parser.add_argument(
        "target", nargs="?", metavar="SYSID|X0,Y0,X1,Y1", help="land: the vehicle; hazard: where"
    )


def run(args: argparse.Namespace) -> int:
    sysid = polygon = None
    try:
        if args.command == "land":
            sysid = int(args.target)
        elif args.command == "hazard":
            if args.target is None:
                raise ValueError
            x0, y0, x1, y1 = (float(v) for v in args.target.split(","))
            if not (x1 > x0 and y1 > y0):
                raise ValueError
            polygon = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    except (TypeError, ValueError):
        what = "a SYSID" if args.command == "land" else "X0,Y0,X1,Y1 with X1 > X0, Y1 > Y0"
        print(f"gcs control: {args.command} needs {what}", file=sys.stderr)
        return 2
    try:
        reply = send_command(args.run_dir, args.command, sysid, polygon=polygon)
    except ControlError as exc:
        print(f"gcs control: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1
