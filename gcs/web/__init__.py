"""The incident commander's plan view in a browser: live during ``gcs run`` / ``gcs demo``,
and over a finished run directory with ``gcs report RUN_DIR --web``.

``server`` carries frames (aiohttp, on the GCS's own asyncio loop); ``live`` reads them from
the supervisor, ``replay`` from a run directory; ``static/`` is the page (plain HTML, JS and
canvas, no network beyond its own server). ``screenshot`` photographs the page with a headless
Chromium (Playwright). The CLI flags are added here so ``gcs run``, ``gcs demo`` and
``gcs report`` spell them alike.
"""

from __future__ import annotations

import argparse

DEFAULT_BIND = "127.0.0.1:8080"


def _bind(text: str) -> str:
    from .server import parse_bind

    try:
        parse_bind(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_arguments(parser: argparse.ArgumentParser, *, live: bool = True) -> None:
    if live:
        parser.add_argument(
            "--web",
            metavar="HOST:PORT",
            type=_bind,
            default=DEFAULT_BIND,
            help=f"serve the live plan view here (default {DEFAULT_BIND}; port 0: any free)",
        )
        parser.add_argument("--no-web", action="store_true", help="no live plan view")
    else:
        parser.add_argument(
            "--web",
            metavar="HOST:PORT",
            type=_bind,
            nargs="?",
            const=DEFAULT_BIND,
            help=f"serve the replay page (default {DEFAULT_BIND}) until Ctrl-C",
        )
    parser.add_argument(
        "--web-token",
        metavar="TOKEN",
        help="token the page and WebSocket require (off-loopback default: a generated one)",
    )
    parser.add_argument(
        "--web-rate", type=float, default=5.0, metavar="HZ", help="state frames per second"
    )
