"""The ground station's belief map as one small picture: what the live page and a replay show.

The engine (in its own process) owns the belief map; every ``MAP_PERIOD_S`` of mission time
the supervisor asks it for a :class:`BeliefSnapshot`: one code per grid cell (outside,
unknown, free, occupied, free and seen by ≥ 3 registered stations), the cover fraction and the
planned sites. It is the GCS's belief only, never the simulator's ground truth. The snapshots
are kept and written to ``belief.npz`` at the end of a run, so a replay shows the map as it was
learned.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .deployment import DeploymentEngine

MAP_PERIOD_S = 1.0  # mission s between snapshots: a map changes slowly, and each costs a copy
OUTSIDE, UNKNOWN, FREE, OCCUPIED, COVERED = range(5)
CODE_NAMES = ["outside", "unknown", "free", "occupied", "covered"]


@dataclass
class BeliefSnapshot:
    t: float
    codes: np.ndarray  # (ny, nx) uint8, the unpadded grid, row 0 at the grid's origin (south)
    cover: float  # belief cover fraction (known-free cells seen by ≥ 3 stations)
    #: (x, y, status, uav) of every site the planner holds: planned, committed, registered
    sites: list[tuple[float, float, str, int | None]] = field(default_factory=list)


def snapshot(engine: DeploymentEngine, t: float) -> BeliefSnapshot:
    """The engine's belief now (in the engine process)."""
    from .landing import SiteStatus

    b = engine.belief
    codes = np.full(b.shape, OUTSIDE, dtype=np.uint8)
    codes[b.unknown] = UNKNOWN
    codes[b.known_free] = FREE
    codes[b.occupied & b.inside] = OCCUPIED
    count = engine.planner.count((SiteStatus.REGISTERED,))
    codes[b.known_free & (count >= 3)] = COVERED
    sites = [
        (round(float(s.position[0]), 3), round(float(s.position[1]), 3), s.status.value, s.uav)
        for s in engine.planner.sites
    ]
    return BeliefSnapshot(t, b.interior(codes).copy(), engine.belief_cover_fraction(), sites)


def write(path: Path, snapshots: list[BeliefSnapshot]) -> None:
    """``belief.npz``: ``t`` (K,), ``codes`` (K, ny, nx), ``cover`` (K,), ``code_names``,
    ``sites`` (K,) each snapshot's sites as JSON ``[[x, y, status, uav], ...]``."""
    if not snapshots:
        return
    np.savez_compressed(
        path,
        t=np.array([s.t for s in snapshots]),
        codes=np.stack([s.codes for s in snapshots]),
        cover=np.array([s.cover for s in snapshots]),
        code_names=np.array(CODE_NAMES),
        sites=np.array([json.dumps(s.sites) for s in snapshots]),
    )
