"""Base stations whose UWB module fell silent (sans-IO).

A landed station's module reports a NodeFrame2 several times a second (5 Hz in the simulated
console). One that has sent nothing for ``silent_s`` while the rest of the feed keeps coming
serves no one: no tag or vehicle ranges to it, no inter-station ranges. The mission retires it
(``DeploymentEngine.retire_stations(..., "uwb_silent")``) and the engine repairs the cover.

Silence is judged against the feed, not the clock alone: a frame from any node within
``FEED_GAP_S`` says the console still talks. When the whole feed stops (a cable, the console
process) nothing is retired, and when it comes back every station's silence counts from then,
so an outage of the feed never retires the lot. Times are the mission clock (vehicle time:
``speedup`` × wall), in s.
"""

from __future__ import annotations

import math

FEED_GAP_S = 1.0  # no frame from any node for this long: the feed is down, not a station


class StationSilence:
    """Watches registered stations' UWB nodes; reports those silent for ``silent_s``."""

    def __init__(self, silent_s: float, feed_gap_s: float = FEED_GAP_S) -> None:
        if not (math.isfinite(silent_s) and silent_s > 0):
            raise ValueError(f"station silence must be a positive time, got {silent_s}")
        self.silent_s = silent_s
        self.feed_gap_s = feed_gap_s
        self.last_heard: dict[int, float] = {}  # node -> last frame it sent
        self.watched: dict[int, float] = {}  # station node -> when its silence starts to count
        self.newest = -math.inf  # the newest frame from any node

    def heard(self, node: int, t: float) -> None:
        """A frame sent by ``node`` arrived at ``t``."""
        if t - self.newest > self.feed_gap_s:  # the feed was down: silence counts from now
            for station in self.watched:
                self.watched[station] = t
        self.newest = max(self.newest, t)
        self.last_heard[int(node)] = t

    def watch(self, node: int, t: float) -> None:
        """``node`` became a station at ``t`` (a no-op for one watched already)."""
        self.watched.setdefault(int(node), t)

    def forget(self, node: int) -> None:
        """``node`` is no station any more (retired, or it took off again)."""
        self.watched.pop(int(node), None)

    def silent(self, t: float) -> list[tuple[int, float]]:
        """(node, seconds silent) of the watched stations silent for ``silent_s`` at ``t``
        while the feed is up; they are no longer watched."""
        if t - self.newest > self.feed_gap_s:
            return []
        found = []
        for node, since in self.watched.items():
            quiet = t - max(since, self.last_heard.get(node, -math.inf))
            if quiet >= self.silent_s:
                found.append((node, quiet))
        for node, _ in found:
            del self.watched[node]
        return found
