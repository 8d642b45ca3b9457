"""What the page tests read from a page."""

from __future__ import annotations

from typing import Any


class PageWatch:
    """A page and every JavaScript error it reported (console errors and uncaught ones)."""

    def __init__(self, browser: Any) -> None:
        self.page = browser.new_page(viewport={"width": 1400, "height": 900})
        self.errors: list[str] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda exc: self.errors.append(f"uncaught: {exc}"))

    def state(self) -> dict[str, Any]:
        """What the page shows now: its last frame, what it drew, and the fleet table."""
        return self.page.evaluate(
            """() => ({
                frames: ff.frames, maps: ff.maps, drawn: ff.drawn, frame: ff.frame,
                map: ff.map && {cover: ff.map.cover, codes: ff.map.codes, sites: ff.map.sites},
                rows: Array.from(document.querySelectorAll('#fleet tbody tr')).map(
                    (tr) => Array.from(tr.cells).map((c) => c.textContent)),
                stations: document.getElementById('stations').textContent,
                connected: document.getElementById('conn').textContent === 'connected',
                events: Array.from(ff.events.values()).map((e) => e.event),
                cover: document.getElementById('cover').textContent,
                tags: Array.from(document.querySelectorAll('#tags [data-tag]')).map(
                    (d) => d.dataset.state),
                replayT: ff.replayT,
            })"""
        )
