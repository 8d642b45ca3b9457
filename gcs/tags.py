"""Live firefighter positions from the UWB console, with the landed base stations as anchors.

:class:`TagPositioning` is sans-IO (frames in, estimates out; no port, clock or thread): every
UWB node that is not a vehicle's is a firefighter tag. For each range between a tag and a
registered base station (whichever of the two reported it):

1. ``uwb_driver.RangeFilterBank`` smooths the link and gates it (χ², 3σ), with the frame's
   NLOS hint (rx − fp > 6 dB) weakening it;
2. the range is brought to the floor plane, r₂ = √(max(r² − Δz², 0)), Δz the tag's height
   above the anchor's module (both from the fleet file's ``uwb`` entry), since the law's map
   and the fixes are 2-D;
3. the tag's ``gcs.positioning.TagTracker`` (constant-velocity EKF) predicts to the frame's
   time and applies the raw range if the link filter accepted it and it is hinted LOS;
4. a one-shot fix (``gcs.positioning.locate_batch`` on every anchor's latest smoothed range,
   the ``all_los`` rule, every ``FIX_PERIOD_S``) starts the tracker once its HDOP is at most
   ``START_HDOP`` and is reported beside it; a well-conditioned fix that the tracker stays far
   from, fix after fix, restarts the tracker there (a filter locked onto a wrong solution gates
   the right ranges out). A tracker whose σ grows past ``LOST_STD_M`` (no usable ranges) is
   dropped: no estimate is better than a wrong one.
5. The tag is on this floor: given the floor outline (the mission's, never its obstacles), a
   fix more than ``OUTSIDE_M`` outside it does not start a tracker, and a tracker that wanders
   that far out is restarted at the current fix (dropped if there is none). With three
   anchors close together in the start box, the ranges to a tag across the floor fit two
   points, the tag and its mirror image behind the anchors; when the tag's links all go NLOS
   for a moment, a tracker coasting on a few biased ranges can slide onto the mirror and keep
   it, every range agreeing, until a fourth station is up (measured on ``small``, 3 start-box
   anchors, realistic UWB model: 10–15 m off for the rest of the walk in 1 seed of 20).

Times are the module's (``NodeFrame.time_s``): the console's synchronised system time.
:class:`UwbFeed` is the edge: a ``uwb_driver.UwbReader`` and ``Notifier`` delivering frames on
the asyncio loop's thread.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import shapely

from gcs.positioning import TagTracker, locate_batch, select_anchors
from uwb_driver import Notifier, RangeFilterBank, UwbReader
from uwb_driver.frame import NLOS_RSSI_GAP_DB, NodeFrame

FRESH_RANGE_S = 1.0  # a smoothed range older than this does not enter a fix
FIX_PERIOD_S = 0.5  # one-shot fixes beside the tracker, per tag (module time)
START_HDOP = 5.0  # a tracker starts only from a fix with geometry at least this good
CHECK_HDOP, CHECK_ANCHORS = 3.0, 4  # a fix this good can overrule a diverged tracker...
DIVERGED_M = 1.0  # ...that sits more than this (plus 3σ) from it...
DIVERGED_FIXES = 2  # ...at this many fixes in a row
LOST_STD_M = 5.0  # a tracker coasting without ranges this long is dropped (the tag is lost)
OUTSIDE_M = 1.0  # a fix or a tracker this far outside the floor outline is a wrong solution


@dataclass(frozen=True)
class TagEstimate:
    """Where one tag is, by the tracker and by a one-shot fix (scenario frame, m)."""

    tag: int
    time_s: float  # module time of the frame that produced it
    position: tuple[float, float]  # tracker
    velocity: tuple[float, float]
    std_m: float  # √ of the larger eigenvalue of the tracker's position covariance
    fix: tuple[float, float] | None
    fix_hdop: float | None
    anchors: int  # anchors with a fresh range
    los_anchors: int  # of which hinted LOS
    #: the tracker's position covariance (xx, xy, yy), m²: the live page's error ellipse
    covariance: tuple[float, float, float] | None = None

    def as_dict(self) -> dict[str, object]:
        return {
            "tag": self.tag,
            "module_time_s": round(self.time_s, 3),
            "x": round(self.position[0], 3),
            "y": round(self.position[1], 3),
            "vx": round(self.velocity[0], 3),
            "vy": round(self.velocity[1], 3),
            "std_m": round(self.std_m, 3),
            "fix": None if self.fix is None else [round(v, 3) for v in self.fix],
            "fix_hdop": None if self.fix_hdop is None else round(self.fix_hdop, 3),
            "anchors": self.anchors,
            "los_anchors": self.los_anchors,
            "cov": None if self.covariance is None else [round(v, 4) for v in self.covariance],
        }


class _Tag:
    __slots__ = ("disagree", "fix", "fix_time", "fix_used", "last_time", "latest", "tracker")

    def __init__(self) -> None:
        self.tracker: TagTracker | None = None
        self.last_time = math.nan
        self.fix_time = -math.inf
        self.fix: tuple[tuple[float, float] | None, float | None, int, int] = (None, None, 0, 0)
        self.fix_used = 0
        self.disagree = 0
        # anchor node -> (module time, smoothed floor range, nlos)
        self.latest: dict[int, tuple[float, float, bool]] = {}


class TagPositioning:
    """Tags tracked from UWB frames against the registered base stations (sans-IO)."""

    def __init__(
        self,
        vehicle_nodes: Iterable[int],
        *,
        tag_height_m: float = 1.2,
        anchor_height_m: float = 0.1,
        sigma_m: float = 0.1,
        floor: Iterable[tuple[float, float]] | None = None,
    ) -> None:
        """``floor``: the floor outline (x, y) m a tag must be on (None: anywhere)."""
        self.floor = None if floor is None else shapely.Polygon(list(floor)).buffer(OUTSIDE_M)
        if self.floor is not None:
            shapely.prepare(self.floor)
        self.vehicle_nodes = frozenset(int(n) for n in vehicle_nodes)
        self.dz2 = (tag_height_m - anchor_height_m) ** 2
        self.sigma_m = sigma_m
        self.anchors: dict[int, np.ndarray] = {}
        self.anchor_cov: dict[int, tuple[float, float, float]] = {}
        self.bank = RangeFilterBank()
        self.tags: dict[int, _Tag] = {}
        self.estimates: dict[int, TagEstimate] = {}
        self.frames = 0
        self.ranges_used = 0
        self.restarts = 0  # trackers restarted at a fix they had diverged from (or off the floor)
        self.range_offset_m = 0.0  # the network's calibrated LOS offset, off every range

    def set_anchor(
        self,
        node: int,
        position: Iterable[float],
        covariance: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        """A base station registered at ``position`` (x, y) m, with that position's covariance
        (xx, xy, yy) m²: its ranges count from now on."""
        self.anchors[int(node)] = np.asarray(list(position)[:2], dtype=float)
        self.anchor_cov[int(node)] = tuple(float(c) for c in covariance)

    def remove_anchor(self, node: int) -> None:
        """A base station retired (its module silent): its ranges count no more."""
        self.anchors.pop(int(node), None)
        self.anchor_cov.pop(int(node), None)
        for state in self.tags.values():
            state.latest.pop(int(node), None)

    def _floor_range(self, r: float) -> float:
        return math.sqrt(max(r * r - self.dz2, 0.0))

    def on_frame(self, frame: NodeFrame) -> list[TagEstimate]:
        """Fold in one frame; returns the estimates of the tags it moved."""
        self.frames += 1
        t = frame.time_s
        reporter = frame.id
        anchors = self.anchors
        vehicles = self.vehicle_nodes
        touched: dict[int, list[tuple[int, float, bool]]] = {}
        if reporter not in vehicles and reporter not in anchors:  # a tag's own report
            touched[reporter] = []
        for node in frame.nodes:
            dis = node.dis_m - self.range_offset_m
            if not math.isfinite(dis):
                continue
            if reporter in anchors and node.id not in vehicles and node.id not in anchors:
                tag, anchor = node.id, reporter
            elif node.id in anchors and reporter not in vehicles and reporter not in anchors:
                tag, anchor = reporter, node.id
            else:
                continue
            hint = node.rx_rssi_dbm - node.fp_rssi_dbm > NLOS_RSSI_GAP_DB
            est = self.bank.update(tag, anchor, t, dis, hint)
            state = self._state(tag)
            state.latest[anchor] = (t, self._floor_range(est.range_m), est.nlos)
            if est.accepted and not hint:
                touched.setdefault(tag, []).append((anchor, self._floor_range(dis), hint))
            else:
                touched.setdefault(tag, [])
        out = []
        for tag, ranges in touched.items():
            estimate = self._update_tag(tag, t, ranges)
            if estimate is not None:
                self.estimates[tag] = estimate
                out.append(estimate)
        return out

    def _state(self, tag: int) -> _Tag:
        state = self.tags.get(tag)
        if state is None:
            state = self.tags[tag] = _Tag()
        return state

    def _on_floor(self, xy: tuple[float, float] | np.ndarray) -> bool:
        return self.floor is None or bool(shapely.contains_xy(self.floor, xy[0], xy[1]))

    def _diverged(self, state: _Tag) -> bool:
        """The tracker and a well-conditioned fix disagree, fix after fix: the tracker has
        locked onto a wrong solution (e.g. started on few anchors) and gates the good ranges
        out while a few consistent with it keep it from reopening. Restart it at the fix."""
        fix, hdop, _, _ = state.fix
        if fix is None or hdop > CHECK_HDOP or state.fix_used < CHECK_ANCHORS:
            return False
        p = state.tracker.position
        std = math.sqrt(max(float(np.linalg.eigvalsh(state.tracker.covariance[:2, :2]).max()), 0))
        if math.dist(p, fix) > DIVERGED_M + 3.0 * std:
            state.disagree += 1
        else:
            state.disagree = 0
        return state.disagree >= DIVERGED_FIXES

    def _restart(self, state: _Tag) -> None:
        """Drop a tracker gone wrong; the caller starts a new one at the fix, if there is one."""
        self.restarts += 1
        state.disagree = 0
        state.tracker = None

    def _fix(self, state: _Tag, t: float) -> None:
        """A one-shot fix from every anchor's latest smoothed range (numpy, no scipy)."""
        state.fix_time = t
        nodes = [a for a, (ta, _, _) in state.latest.items() if t - ta <= FRESH_RANGE_S]
        if len(nodes) < 3:
            state.fix = (None, None, len(nodes), 0)
            return
        pos = np.array([self.anchors[a] for a in nodes])
        ranges = np.array([[state.latest[a][1] for a in nodes]])
        nlos = np.array([[state.latest[a][2] for a in nodes]])
        used, los = select_anchors(ranges, nlos, "all_los")
        fix = locate_batch(pos, ranges, used, self.sigma_m, los_count=los)
        p = fix.position[0]
        ok = bool(np.isfinite(p).all()) and self._on_floor(p)  # off the floor: the mirror
        state.fix_used = int(fix.used[0].sum())
        state.fix = (
            (float(p[0]), float(p[1])) if ok else None,
            float(fix.hdop[0]) if ok else None,
            len(nodes),
            int(los[0]),
        )

    def _update_tag(
        self, tag: int, t: float, ranges: list[tuple[int, float, bool]]
    ) -> TagEstimate | None:
        state = self._state(tag)
        tracker = state.tracker
        fresh_fix = tracker is None or t - state.fix_time >= FIX_PERIOD_S
        if fresh_fix:
            self._fix(state, t)
        fix, hdop, count, los = state.fix
        if tracker is not None and fresh_fix and self._diverged(state):
            self._restart(state)
            tracker = None  # started again below, at the fix
        if tracker is not None:
            dt = t - state.last_time
            if dt > 0:
                tracker.predict(dt)
            for anchor, r, hint in ranges:
                cov = self.anchor_cov[anchor]
                if tracker.update_range(self.anchors[anchor], r, hint, cov).applied:
                    self.ranges_used += 1
            if not self._on_floor(tracker.position):  # slid onto the mirror image
                self._restart(state)
                tracker = None
        if tracker is None:
            if fix is None or hdop > START_HDOP:
                self.estimates.pop(tag, None)  # (re)started with no fix to start from
                return None
            tracker = state.tracker = TagTracker(np.array(fix), sigma_m=self.sigma_m)
        state.last_time = t
        p, v = tracker.position, tracker.velocity
        cov = tracker.covariance[:2, :2]
        std = math.sqrt(max(float(np.linalg.eigvalsh(cov).max()), 0.0))
        if std > LOST_STD_M:  # out of the stations' reach: say nothing rather than guess
            state.tracker = None
            self.estimates.pop(tag, None)
            return None
        return TagEstimate(
            tag,
            t,
            (float(p[0]), float(p[1])),
            (float(v[0]), float(v[1])),
            std,
            fix,
            hdop,
            count,
            los,
            (float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])),
        )


class UwbFeed:
    """Frames from a UWB port, delivered to ``on_frame`` on the running asyncio loop."""

    def __init__(self, reader: UwbReader, on_frame: Callable[[NodeFrame], object]) -> None:
        self.reader = reader
        self.notifier = Notifier(reader, [on_frame], loop=asyncio.get_running_loop())

    @classmethod
    async def open(
        cls,
        url: str,
        protocol: str,
        on_frame: Callable[[NodeFrame], object],
        *,
        baudrate: int | None = None,
        connect_timeout_s: float = 5.0,
    ) -> UwbFeed:
        """Open the port (off the loop: opening may wait); raises UwbPortError naming it."""
        loop = asyncio.get_running_loop()
        reader = await loop.run_in_executor(
            None,
            lambda: UwbReader(
                url, protocol, baudrate, connect_timeout_s=connect_timeout_s, retry_interval_s=0.2
            ),
        )
        return cls(reader, on_frame)

    @property
    def stats(self) -> dict[str, object]:
        r = self.reader
        return {
            "url": r.url,
            "bytes": r.bytes_received,
            "disconnects": r.disconnects,
            "decoder_errors": dict(r.errors),
            "listener_errors": self.notifier.listener_errors,
        }

    def close(self) -> None:
        self.notifier.stop(timeout=2.0)
        self.reader.close()
