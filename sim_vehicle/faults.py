"""When and to whom an injected fault happens: ``SYSID@S``, ``station@S``, ``...@usr1``.

The same trigger drives every per-vehicle fault the CLI injects (``--uwb-silence``,
``--battery-fault``): a system id or ``station`` (the first vehicle that came to rest on the
floor, motors off, after it flew: a flown base station), at ``S`` simulated seconds from the
start (for ``station``: from when it came to rest), or, with ``usr1``, when the process gets
SIGUSR1 (:meth:`FaultTrigger.trigger`).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from .fleet import Fleet


class FaultTrigger:
    """Whom a fault hits and when; :meth:`fired` says who, once it has happened."""

    def __init__(self, sysid: int | None, at_s: float | None) -> None:
        self.sysid = sysid
        self.station = sysid is None  # the first flown station, chosen when it lands
        self.at_s = at_s
        self.hit: int | None = None  # the system id, once the fault happened
        self._triggered = False  # SIGUSR1 came (when at_s is None)
        self._rested: float | None = None  # when the chosen station came to rest
        self._flew: np.ndarray | None = None

    @classmethod
    def parse(cls, text: str) -> FaultTrigger:
        who, sep, when = text.partition("@")
        try:
            at_s = None if when == "usr1" else float(when)
            sysid = None if who == "station" else int(who)
        except ValueError:
            sep = ""
        if (
            not sep
            or (at_s is not None and not (math.isfinite(at_s) and at_s >= 0))
            or (sysid is not None and sysid < 1)
        ):
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected SYSID@S, station@S, SYSID@usr1 or station@usr1"
            )
        return cls(sysid, at_s)

    def trigger(self) -> None:
        """The fault happens now (``at_s`` None): the next :meth:`fired` reports it."""
        self._triggered = True

    def fired(self, t: float, fleet: Fleet, resting: np.ndarray) -> int | None:
        """The system id hit by simulated time ``t`` (None while none is); ``resting`` per
        vehicle: on the floor, motors off."""
        if self.hit is not None:
            return self.hit
        if self._flew is None:
            self._flew = np.zeros(fleet.count, dtype=bool)
        self._flew |= ~fleet.on_ground_mask()  # airborne once: armed on the floor is not
        start = 0.0
        if self.station:
            landed = np.flatnonzero(self._flew & resting)
            if self._rested is None and landed.size:  # the first flown station, kept
                self.sysid, self._rested = int(fleet.sysids[landed[0]]), t
            start = self._rested
        who = self.sysid
        if who is None or start is None:
            return None
        if self._triggered if self.at_s is None else t - start >= self.at_s:
            self.hit = who
        return self.hit
