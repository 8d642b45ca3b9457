"""A new deployment engine seeded with what an earlier one had done (``gcs run --resume``).

When the ground station dies mid-deployment the engine dies with it. The resumed run builds a
new :class:`~gcs.deployment.DeploymentEngine` over the same vehicles (same engine indices)
and seeds it with an :class:`EngineSeed`, recovered from the run directory's checkpoint
(``gcs.mission.resume``) and from the vehicles' state now:

* the registered base stations, at their registered positions, in landing order (the first
  three among them): REGISTERED sites, their vehicles STATION;
* the learnt belief map (:meth:`gcs.belief.BeliefMap.state`), so the floor already explored
  needs no second look and the stations' views are judged on the same map as before;
* stations retired earlier stay RETIRED; vehicles airborne again under velocity control
  EXPLORE (every site planned but not landed is planned again); ground spares are PARKED, or
  flown again at once (``relaunch``, as a repair does) while the cover is still short;
  vehicles that could not be taken back are LOST;
* a cover met before the restart stays met (its spares still in the air are sent home);
* a fault before the restart still counts (plans land only stations they can locate), and
  spares the plan had taken back from its reserve stay taken. Hazard zones are declared
  again by the mission (``gcs.mission.resume``), as the operator had.

Pure, as the engine is: no I/O, no clock (``t`` comes in).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .deployment import DeploymentEngine, Phase
from .landing import SiteStatus


@dataclass
class EngineSeed:
    """What a new engine takes over; UAVs are engine indices, positions scenario m."""

    first_three: list[int]
    stations: list[tuple[int, tuple[float, float]]]  # registered, in landing order
    belief: dict[str, np.ndarray] | None = None  # BeliefMap.state()
    retired: list[int] = field(default_factory=list)
    parked: list[int] = field(default_factory=list)  # on the floor, not stations: stay there
    relaunch: list[int] = field(default_factory=list)  # on the floor: fly again at once
    lost: list[int] = field(default_factory=list)
    exploration_done: bool = False
    cover_complete: bool = False
    faulted: bool = False  # a fault came before: plans land only stations they can locate
    reserve_released: bool = False  # the plan took back the spares it held


@dataclass
class EngineState:
    """What a checkpoint keeps of a live engine (beside the stations a tick reports)."""

    belief: dict[str, np.ndarray]
    exploration_done: bool
    cover_complete: bool
    faulted: bool = False
    reserve_released: bool = False


def engine_state(engine: DeploymentEngine) -> EngineState:
    return EngineState(
        engine.belief.state(),
        bool(engine.exploration_done),
        engine.cover_time is not None,
        bool(engine._faulted),
        bool(engine.reserve_released),
    )


def seed_engine(engine: DeploymentEngine, seed: EngineSeed, t: float) -> None:
    """Put ``engine`` (new, never stepped) in the state ``seed`` describes, at time ``t``.

    Raises ValueError for a seed that does not fit the engine (indices, belief arrays).
    """
    n = engine.n
    named = [seed.first_three, [u for u, _ in seed.stations], seed.retired, seed.parked,
             seed.relaunch, seed.lost]  # fmt: skip
    for uav in (u for group in named for u in group):
        if not 0 <= uav < n:
            raise ValueError(f"engine seed: UAV {uav} out of range (the engine has {n})")
    if len(seed.first_three) != 3:
        raise ValueError(f"engine seed: {len(seed.first_three)} first-three UAVs, not 3")
    if seed.belief is not None:
        engine.belief.restore(seed.belief)
    engine._first_three = list(seed.first_three)
    for uav, position in seed.stations:
        site = engine.planner.add_site(np.asarray(position, float), SiteStatus.REGISTERED, t)
        site.uav = uav
        engine.site_of[uav] = site
        engine.landing_order.append(uav)
        engine._enter(uav, Phase.STATION)
        engine.log(t, "station_restored", uav, site=site.index, position=list(position))
    # With stations down the first three landed long ago; with none, the engine lands them
    # at its first tick where they stand, as a new run does.
    engine._started = bool(seed.stations)
    for uav in seed.retired:
        engine._enter(uav, Phase.RETIRED)
        engine.stations_retired.append(uav)
    for uav in seed.parked:
        engine._enter(uav, Phase.PARKED)
    for uav in seed.relaunch:
        engine._relaunch(uav)
    engine.exploration_done = seed.exploration_done
    engine._faulted = engine._faulted or seed.faulted
    engine.reserve_released = seed.reserve_released
    if seed.cover_complete:
        engine.exploration_done = True
        engine.plan_complete = True
        engine._needs_plan = False
        engine.cover_time = t
        engine._regained_spare = True  # whoever is in the air is a spare: home it goes
    for uav in seed.lost:
        engine.on_lost(uav, t)
    engine.log(
        t, "engine_seeded", stations=len(seed.stations), retired=len(seed.retired),
        parked=len(seed.parked), relaunch=len(seed.relaunch), lost=len(seed.lost),
        belief=seed.belief is not None, cover_complete=seed.cover_complete,
    )  # fmt: skip
