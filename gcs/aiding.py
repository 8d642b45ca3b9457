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
PEER_RANGE_M = 4.0  # peers fused within this (the separation the law keeps is ~0.6 m)
PEER_COV_FACTOR = 3.0

Anchor = Callable[[int], tuple[np.ndarray, tuple[float, float, float]] | None]


class VehicleAiding:
    """Fused positions of the fleet's vehicles, by UWB node id."""

    def __init__(self, nodes: list[int], params: AidingParams | None = None) -> None:
        self.filters = {int(n): AidedPosition(params) for n in nodes}
        self.altitude = dict.fromkeys(self.filters, 0.0)
        self.frames = 0
        self.ranges = 0

    def odometry(
        self,
        node: int,
        xy: np.ndarray,
        altitude_m: float,
        velocity_xy: np.ndarray,
        time_s: float,
    ) -> np.ndarray:
        """A vehicle's odometry report (scenario frame): its fused position."""
        f = self.filters.get(int(node))
        if f is None:
            return np.asarray(xy, dtype=float)[:2]
        self.altitude[int(node)] = float(altitude_m)
        f.predict(xy, time_s, velocity_xy)
        return f.position()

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
        here = f.position()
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
                xy = peer.position()
                if math.hypot(xy[0] - here[0], xy[1] - here[1]) > PEER_RANGE_M:
                    continue
                cov = tuple(c * PEER_COV_FACTOR for c in peer.P)
                dz = height - self.altitude[other]
            used += f.update_range(r.dis_m, xy, cov, dz, r.nlos_hint) == "used"
        self.ranges += used
        return used

    def position(self, node: int) -> np.ndarray:
        return self.filters[int(node)].position()

    def sigma_m(self, node: int) -> float:
        """The larger per-axis σ of the node's fused position, m."""
        return self.filters[int(node)].sigma_m

    def summary(self) -> dict[str, object]:
        counts: dict[str, int] = {}
        for f in self.filters.values():
            for k, v in f.counts.items():
                counts[k] = counts.get(k, 0) + v
        return {"frames": self.frames, "ranges": counts, "module_height_m": MODULE_HEIGHT_M}
