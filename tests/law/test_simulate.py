"""Headless deployments to completion, and the ``gcs simulate`` command."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from gcs.simulate import simulate
from gcs.site_plan import PLAN_STEPS_PER_TICK
from sim_vehicle.world import World, load_world
from tests.util import module_command, subprocess_env

SUMMARY_KEYS = {
    "los3_fraction",
    "localizable",
    "completion_time_s",
    "base_stations",
    "uavs",
    "collisions",
    "boundary_exits",
    "min_uav_separation_m",
    "min_obstacle_clearance_m",
    "wall_time_s",
    "realtime_factor",
}


def _assert_deployed(summary: dict, body_radius: float) -> None:
    assert summary["los3_fraction"] == 1.0
    assert summary["localizable"] is True
    assert summary["completion_time_s"] is not None
    assert summary["collisions"] == 0
    assert summary["boundary_exits"] == 0
    assert summary["min_uav_separation_m"] >= 2 * body_radius
    assert summary["min_obstacle_clearance_m"] > body_radius


def test_small_deploys_to_full_cover():
    world = load_world("small")
    result = simulate(world, seed=1)
    summary = result.summary
    assert summary.keys() >= SUMMARY_KEYS
    _assert_deployed(summary, world.spec.vehicle.body_radius_m)
    assert summary["base_stations"] == len(result.base_stations) <= summary["uavs"] == 8


def test_a_fleet_too_small_for_the_floor_never_reports_cover():
    """Five vehicles on `small` (the oracle's localisable optimum is six, FireField plans
    seven): every vehicle lands as a station, and the cover is reported short, not met."""
    world = load_world("small")
    result = simulate(world, seed=3, uavs=5)
    summary = result.summary
    assert summary["short_of_vehicles"] is True
    assert summary["base_stations"] == 5
    assert summary["los3_fraction"] < 1.0
    assert summary["gcs_cover_time_s"] is None and summary["completion_time_s"] is None
    # It ends when the last vehicle is down, not at the time limit.
    assert summary["simulated_time_s"] < world.spec.time_limit_s - 30
    events = [e.kind for e in result.engine.events]
    assert "cover_short_of_vehicles" in events and "cover_complete" not in events
    assert simulate(world, seed=3).summary["short_of_vehicles"] is False


@pytest.mark.slow
def test_spares_beyond_the_home_slots_land_where_they_hold() -> None:
    """Twelve vehicles on `small`: more spares than the start box has free slots. Those left
    without one hold where they are and land there once the cover is met; left exploring they
    hovered over the explored floor until the time limit (seen over MAVLink)."""
    world = load_world("small")
    result = simulate(world, seed=1, uavs=12)
    summary = result.summary
    _assert_deployed(summary, world.spec.vehicle.body_radius_m)
    events = result.engine.events
    in_place = [e for e in events if e.kind == "spare_return" and e.detail.get("in_place")]
    assert in_place, "no spare was left without a home slot: the case is not exercised"
    assert summary["settled_time_s"] is not None
    assert summary["simulated_time_s"] < world.spec.time_limit_s - 30
    assert summary["spares_parked"] + summary["base_stations"] == 12
    landed = {e.uav for e in events if e.kind == "spare_parked"}
    assert {e.uav for e in in_place} <= landed


def _with_reserve(world: World, spares: int) -> World:
    law = dict(world.spec.law or {}) | {"stations": {"reserve_spares": spares}}
    return World(world.spec.model_copy(update={"law": law}), world.label)


def test_reserved_spares_are_held_back_and_released_only_when_the_cover_needs_them() -> None:
    """``stations.reserve_spares``: twelve vehicles on `small` keep three spares parked; eight
    (the plan wants seven) cannot cover without them: the plan takes them back (event
    ``reserve_released``) and the cover is still met."""
    small = load_world("small")
    held = simulate(_with_reserve(small, 3), seed=2, uavs=12)
    _assert_deployed(held.summary, small.spec.vehicle.body_radius_m)
    assert held.summary["spares_parked"] >= 3 and held.summary["reserve_released"] is False
    tight = simulate(_with_reserve(small, 3), seed=1, uavs=8)
    _assert_deployed(tight.summary, small.spec.vehicle.body_radius_m)
    released = [e for e in tight.engine.events if e.kind == "reserve_released"]
    assert len(released) == 1 and released[0].detail["spares"] == 3
    assert tight.summary["reserve_released"] is True
    assert tight.summary["short_of_vehicles"] is False


def test_paper_deploys_to_full_cover_with_spares_home():
    world = load_world("paper")
    result = simulate(world, seed=1)
    summary = result.summary
    _assert_deployed(summary, world.spec.vehicle.body_radius_m)
    assert summary["uavs"] == 78
    assert summary["base_stations"] < 78  # some UAVs were not needed …
    assert summary["spares_parked"] == 78 - summary["base_stations"]  # … and landed at home
    assert summary["completion_time_s"] <= 120.0  # simulated time: deterministic
    # Spares park in the start box.
    (x0, y0), (x1, y1) = world.spec.start_box.min, world.spec.start_box.max
    engine = result.engine
    parked = [e for e in engine.events if e.kind == "spare_parked"]
    assert len(parked) == summary["spares_parked"]
    for event in parked:
        x, y = event.detail["position"]
        assert x0 <= x <= x1 and y0 <= y <= y1
    # The plan was spread over ticks, a bounded number of steps each, so no tick ran long.
    (plan,) = [e for e in engine.events if e.kind == "plan_complete"]
    ticks, steps = plan.detail["plan_ticks"], plan.detail["plan_steps"]
    assert ticks > 10 and steps <= ticks * PLAN_STEPS_PER_TICK


def test_the_same_seed_gives_the_same_deployment():
    world = load_world("small")
    a = simulate(world, seed=3).summary
    b = simulate(world, seed=3).summary
    timing = {"wall_time_s", "realtime_factor"}
    assert {k: v for k, v in a.items() if k not in timing} == {
        k: v for k, v in b.items() if k not in timing
    }


def test_simulate_command_writes_summary_and_figures(tmp_path):
    out = tmp_path / "figs"
    summary_path = tmp_path / "summary.json"
    proc = subprocess.run(
        module_command(
            "gcs",
            "simulate",
            "--scenario",
            "small",
            "--seed",
            "1",
            "--json",
            summary_path,
            "--out",
            out,
        ),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(summary_path.read_text())
    assert summary.keys() >= SUMMARY_KEYS
    assert json.loads(proc.stdout) == summary
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["small_deployment.png", "small_los_cover.png"]
    assert all((out / p).stat().st_size > 10_000 for p in pngs)


def test_simulate_sweep_prints_statistics(tmp_path):
    proc = subprocess.run(
        module_command(
            "gcs",
            "simulate",
            "--scenario",
            "small",
            "--seeds",
            "1-2",
            "--jobs",
            "2",
            "--json",
            tmp_path / "sweep.json",
        ),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "los3_fraction" in proc.stdout and "median" in proc.stdout
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["seed"] for r in sweep["runs"]] == [1, 2]
    assert sweep["statistics"]["collisions"]["max"] == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "nowhere"], "unknown scenario 'nowhere'"),
        (["--scenario", "missing.yaml"], "does not exist"),
        (["--seeds", "5-2"], "ends before it starts"),
    ],
)
def test_simulate_command_rejects_bad_input_clearly(args, message):
    proc = subprocess.run(
        module_command("gcs", "simulate", *args),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


WARM_UP_CHECK = """
import json
import numpy as np
from numba.core.registry import CPUDispatcher
from gcs import kernels
from gcs.deployment import warm_up
from gcs.scenario import load_scenario
from gcs.simulate import simulate
from sim_vehicle.world import load_world

def signatures():
    return {
        name: len(kernel.signatures)
        for name in dir(kernels)
        if isinstance(kernel := getattr(kernels, name), CPUDispatcher)
    }

world = load_world("small")
_, mission = load_scenario("small")
warm_up(mission, world.start_positions(world.spec.uavs, np.random.default_rng(1)))
warmed = signatures()
simulate(world, seed=1)
print(json.dumps({"warmed": warmed, "after": signatures()}))
"""


def test_engine_warm_up_loads_every_kernel_a_deployment_uses():
    """In a fresh process, the live engine's warm-up compiles (or loads) every kernel, with
    the signature a whole deployment then uses: none is compiled mid-flight."""
    proc = subprocess.run(
        [module_command("json")[0], "-c", WARM_UP_CHECK],
        capture_output=True,
        text=True,
        timeout=600,
        env=subprocess_env(),
    )
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["after"] == found["warmed"]
    used = {name: count for name, count in found["after"].items() if count}
    assert len(used) >= 10 and all(count == 1 for count in used.values()), used


def test_uavs_regained_after_the_plan_go_home_each_to_a_slot_of_its_own() -> None:
    """Lost before the plan and back after it, a UAV is a spare: sent home, not left hovering
    (exploring) until the time limit, and to a slot no other spare holds (two sent to one slot
    hover over it, each waiting for the other, until the time limit: seen over MAVLink)."""
    from gcs.deployment import Phase

    world, engine, fly = _engine_on_small(seed=3)
    n = engine.n
    pos = fly.pos
    victims = [u for u in range(n) if u not in engine.first_three][:2]
    regained: dict[int, float] = {}
    for step in range(1, 900):
        t = step * 0.1
        if step % 2 == 1:
            flying = np.nonzero(pos[:, 2] > 0.05)[0]
            flying = flying[~np.isin(flying, [v for v in victims if v not in regained])]
            engine.observe_scans(flying, pos[flying, :2], world.scan(pos[flying, :2]))
        if step == 30:
            for victim in victims:
                engine.on_lost(victim, t)
        if engine.plan_complete:
            for k, victim in enumerate(victims):  # one at once, then the other 2 s later
                if victim not in regained and (k == 0 or t - regained[victims[0]] >= 2.0):
                    engine.on_regained(victim, t)
                    regained[victim] = t
        pos = fly.step(t)
        if len(regained) == 2 and all(engine.phase[v] is not Phase.EXPLORE for v in victims):
            break
    assert len(regained) == 2, "the plan never completed"
    returns = [e for e in engine.events if e.kind == "spare_return"]
    for victim in victims:
        assert engine.phase[victim] in (Phase.RETURN, Phase.HOME_LANDING, Phase.LANDING)
        assert any(e.uav == victim for e in returns)
    slots = [tuple(e.detail["slot"]) for e in returns if e.detail["slot"] is not None]
    assert len(set(slots)) == len(slots), slots


def test_no_sensing_never_completes_exploration_or_cover() -> None:
    """UAVs that send no obstacle ranges leave the belief map empty: the engine explores on
    (an empty map is no explored floor) and never claims the cover."""
    _, engine, fly = _engine_on_small(seed=4)
    for step in range(1, 601):  # 60 s, no observe_scans call: the sensors are off
        fly.step(step * 0.1)
    kinds = {e.kind for e in engine.events}
    assert not engine.belief.known_free.any()
    assert not engine.exploration_done and not engine.plan_complete
    assert not kinds & {"exploration_complete", "cover_complete"}, kinds


class _PointMasses:
    """The engine's UAVs as sim_vehicle's point masses at take-off height, 0.1 s per step."""

    def __init__(self, engine, start: np.ndarray, vehicle) -> None:
        from sim_vehicle.dynamics import Limits

        n = len(start)
        self.engine = engine
        self.pos = np.column_stack([start, np.full(n, vehicle.takeoff_altitude_m)])
        self.vel = np.zeros((n, 3))
        v = vehicle
        self.limits = Limits(v.v_max_m_s, v.a_max_m_s2, v.climb_rate_m_s, v.descent_rate_m_s)

    def step(self, t: float) -> np.ndarray:
        """One engine tick at ``t`` and 0.1 s of flight; the new positions (n, 3)."""
        from sim_vehicle.dynamics import step_velocity_tracking

        cmd = self.engine.step(t, self.pos[:, :2], self.vel[:, :2], 0.1)
        v_cmd = np.zeros((len(self.pos), 3))
        steer = ~np.isnan(cmd.velocity[:, 0])
        v_cmd[steer, :2] = cmd.velocity[steer]
        self.pos, self.vel = step_velocity_tracking(self.pos, self.vel, v_cmd, 0.1, self.limits)
        return self.pos


def _engine_on_small(seed: int):
    """``small``'s world, a warmed-up engine on seeded start points, and its point masses."""
    from gcs.deployment import DeploymentEngine, warm_up
    from gcs.scenario import mission_of
    from sim_vehicle.world import load_world

    world = load_world("small")
    mission = mission_of(world)
    start = world.start_positions(world.spec.uavs, np.random.default_rng(seed))
    warm_up(mission, start)
    engine = DeploymentEngine(mission, start)
    return world, engine, _PointMasses(engine, start, world.spec.vehicle)
