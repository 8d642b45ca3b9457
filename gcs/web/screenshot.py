"""Photograph the plan view with a headless Chromium: ``python -m gcs.web.screenshot URL PNG``.

Uses Playwright's Python package with the system's Chromium (Debian's ``chromium``), found on
PATH; Playwright's own browser download is never used. ``gcs report RUN_DIR --web
--screenshot PNG [--at T]`` calls :func:`shoot` on its replay page.
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import sys
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
# No first-run, sync, update or QUIC traffic: the page's own server is the only peer.
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
PAGE_TIMEOUT_MS = 30_000


class BrowserMissingError(RuntimeError):
    """No Chromium, or no Playwright package: say what to install."""


def chromium_path() -> str:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    raise BrowserMissingError(
        "no Chromium on PATH (looked for " + ", ".join(CHROMIUM_NAMES) + "): "
        "install Debian's package with `apt-get install -y chromium`"
    )


async def shoot(
    url: str, path: Path, *, at: float | None = None, width: int = 1600, height: int = 1000
) -> Path:
    """Load ``url``, wait for a frame (and, in a replay, scrub to ``at``), save a PNG."""
    try:
        from playwright.async_api import async_playwright
    except ImportError:
        raise BrowserMissingError(
            "the playwright package is missing: pip install playwright (no `playwright install`"
            " needed: the system Chromium is used)"
        ) from None
    executable = chromium_path()
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = await browser.new_page(viewport={"width": width, "height": height})
            await page.goto(url)
            ready = "window.ff && window.ff.frames > 0"
            await page.wait_for_function(ready, timeout=PAGE_TIMEOUT_MS)
            if at is not None:
                await page.wait_for_function("typeof window.ff.seek === 'function'")
                await page.evaluate(f"window.ff.seek({float(at)})")
                await page.wait_for_function(
                    f"Math.abs(window.ff.replayT - {float(at)}) < 0.5", timeout=PAGE_TIMEOUT_MS
                )
            await page.wait_for_timeout(300)  # the map image decodes after its frame
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            await page.screenshot(path=str(path))
        finally:
            await browser.close()
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m gcs.web.screenshot", description=__doc__)
    parser.add_argument("url", help="the page, e.g. http://127.0.0.1:8080/ (with ?token=)")
    parser.add_argument("png", type=Path)
    parser.add_argument("--at", type=float, help="replay: engine time to show, s")
    args = parser.parse_args(argv)
    try:
        print(f"wrote {asyncio.run(shoot(args.url, args.png, at=args.at))}")
    except BrowserMissingError as exc:
        print(f"screenshot: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
