"""The live ground station's UWB-aided vehicle positions (sans-IO): one filter per vehicle.

Each vehicle reports its drifting odometry (LOCAL_POSITION_NED) and its own UWB node reports
its ranges (NodeFrame2: every neighbour it hears). This hub keeps one
``gcs.positioning.aided.AidedPosition`` per vehicle node and gives the mission, for every
odometry report, the fused position the law, the planner, the scan placement and the station
registration use. Fused while the vehicle is aloft (reported altitude above ``AIRBORNE_M``):

* ranges to **stations** (registered nodes), against the live network's anchor for it (solved
  position and covariance once a solve has it, else registered position and prior σ);
* ranges to **other flying vehicles** closer than ``PEER_RANGE_M``, against the peer's fused
  position with its covariance counted ``PEER_COV_FACTOR`` times: such exchanges correlate the
  two estimates, which per-vehicle filters cannot track, and the inflation (as covariance
  intersection's weights would) keeps them from growing overconfident. These keep close
  neighbours' relative positions right, which is what their separation needs.

Timing: a range and an odometry report are not simultaneous, and on a busy loop a frame may
be handled well after it arrived. Each range is fused against the vehicle's odometry carried
to the frame's receive time (``NodeFrame.rx_time``, stamped by the reader as the bytes come
in) from its last report: o(t_rx) = o_k + v_k (t_rx − t_k)·speedup (at most
``MAX_CARRY_S``), so loop lag does not become position error.

A landed vehicle's filter is frozen (no aiding on the ground): its registered position is the
fused one at touchdown, its σ (``sigma_m``) that station's prior in the network solve.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from gcs.positioning.aided import MODULE_HEIGHT_M, AidedPosition, AidingParams
from uwb_driver.frame import NodeFrame

AIRBORNE_M = 0.2  # reported altitude above which a vehicle is aided
PEER_RANGE_M = 6.0  # peers fused within this (the separation the law keeps is ~0.6 m)
PEER_COV_FACTOR = 3.0
MAX_CARRY_S = 0.5  # wall s an odometry report is carried forward to a frame's time
# The fused covariance is optimistic where peers correlated it (headless paper runs: NEES
# median 1.35 but mean ~10): a landing position's prior σ in the network solve is this many
# times its fused σ, so a confident but wrong landing report does not hold a station off.
PRIOR_INFLATION = 2.0

Anchor = Callable[[int], tuple[np.ndarray, tuple[float, float, float]] | None]


class VehicleAiding:
    """Fused positions of the fleet's vehicles, by UWB node id."""

    def __init__(
        self, nodes: list[int], params: AidingParams | None = None, speedup: float = 1.0
    ) -> None:
        self.filters = {int(n): AidedPosition(params) for n in nodes}
        self.altitude = dict.fromkeys(self.filters, 0.0)
        self.speedup = speedup
        # Each node's last odometry report: (x, y), velocity (x, y), wall receive time.
        self.reports: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self.frames = 0
        self.ranges = 0
        self.range_offset_m = 0.0  # the network's calibrated LOS offset, off every range

    def odometry(
        self,
        node: int,
        xy: np.ndarray,
        altitude_m: float,
        velocity_xy: np.ndarray,
        time_s: float,
        received_s: float = math.nan,
        at_xy: np.ndarray | None = None,
    ) -> np.ndarray:
        """A vehicle's odometry report ``xy`` (scenario frame) received at wall time
        ``received_s``: its fused position at ``at_xy`` (the report carried forward by the
        caller), or at the report."""
        f = self.filters.get(int(node))
        if f is None:
            return np.asarray(xy if at_xy is None else at_xy, dtype=float)[:2]
        self.altitude[int(node)] = float(altitude_m)
        f.predict(xy, time_s, velocity_xy)
        self.reports[int(node)] = (
            np.asarray(xy, dtype=float)[:2].copy(),
            np.asarray(velocity_xy, dtype=float)[:2].copy(),
            float(received_s),
        )
        return f.position(at_xy)

    def _odometry_at(self, node: int, rx_time: float) -> np.ndarray | None:
        """The node's odometry carried to wall time ``rx_time`` (None: its latest report)."""
        report = self.reports.get(node)
        if report is None or not (math.isfinite(rx_time) and math.isfinite(report[2])):
            return None
        xy, v, t = report
        carry = min(max(rx_time - t, -MAX_CARRY_S), MAX_CARRY_S) * self.speedup
        return xy + v * carry

    def aloft(self, node: int) -> bool:
        return self.altitude.get(int(node), 0.0) > AIRBORNE_M

    def on_frame(self, frame: NodeFrame, anchor: Anchor) -> int:
        """A frame of a flying vehicle's node: fuse its ranges; returns how many were used."""
        node = int(frame.id)
        f = self.filters.get(node)
        if f is None or f.odometry is None or not self.aloft(node):
            return 0
        self.frames += 1
        used = 0
        height = self.altitude[node]
        rx = frame.rx_time
        at = self._odometry_at(node, rx)
        here = f.position(at)
        for r in frame.nodes:
            if not math.isfinite(r.dis_m):
                continue
            other = int(r.id)
            station = anchor(other)
            if station is not None:
                xy, cov = station
                dz = height  # both modules MODULE_HEIGHT_M above their own ground
            else:
                peer = self.filters.get(other)
                if peer is None or peer.odometry is None or not self.aloft(other):
                    continue
                xy = peer.position(self._odometry_at(other, rx))
                if math.hypot(xy[0] - here[0], xy[1] - here[1]) > PEER_RANGE_M:
                    continue
                cov = tuple(c * PEER_COV_FACTOR for c in peer.P)
                dz = height - self.altitude[other]
            dis = r.dis_m - self.range_offset_m
            used += f.update_range(dis, xy, cov, dz, r.nlos_hint, at) == "used"
        self.ranges += used
        return used

    def position(self, node: int) -> np.ndarray:
        return self.filters[int(node)].position()

    def sigma_m(self, node: int) -> float:
        """The larger per-axis σ of the node's fused position, m."""
        return self.filters[int(node)].sigma_m

    def prior_sigma_m(self, node: int) -> float:
        """The σ per axis its landing position carries into the network solve, m."""
        return PRIOR_INFLATION * self.sigma_m(node)

    def summary(self) -> dict[str, object]:
        counts: dict[str, int] = {}
        for f in self.filters.values():
            for k, v in f.counts.items():
                counts[k] = counts.get(k, 0) + v
        return {"frames": self.frames, "ranges": counts, "module_height_m": MODULE_HEIGHT_M}
