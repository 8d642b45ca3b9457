"""`gcs run --resume`, the pieces: the checkpoint written, read back and merged into a new
run's state; an engine seeded with registered stations, a belief map and spares; and bad
run directories, which end `gcs run` with exit 2 and a message naming the problem."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from gcs import cli
from gcs.deployment import DeploymentEngine, Phase
from gcs.engine_process import TickOutput
from gcs.engine_seed import EngineSeed, EngineState, engine_state, seed_engine
from gcs.fleet import load_fleet
from gcs.landing import SiteStatus
from gcs.mission import Supervisor
from gcs.mission.resume import CHECKPOINT_JSON, CHECKPOINT_NPZ, read_checkpoint
from gcs.mission.resume import _write_npz as write_npz
from gcs.rundir import RunDir
from gcs.scenario import load_scenario

STARTS = [(1.0, 8.5), (2.5, 11.5), (4.0, 8.5), (2.5, 9.5), (1.5, 10.0)]


def fleet_file(tmp_path: Path) -> Path:
    doc = {
        "scenario": "small",
        "vehicles": [
            {"url": "udpin:127.0.0.1:14600", "sysid": k + 1, "uwb_node": k + 1, "origin": list(o)}
            for k, o in enumerate(STARTS)
        ],
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def supervisor(tmp_path: Path, run: Path, resume=None) -> Supervisor:
    world, mission = load_scenario("small")
    fleet = load_fleet(fleet_file(tmp_path))
    return Supervisor(fleet, world, mission, RunDir(run), say=lambda _: None, resume=resume)


def engine_with_a_map() -> tuple[DeploymentEngine, dict]:
    """An engine that has seen some floor, and its state."""
    _, mission = load_scenario("small")
    start = np.array(STARTS)
    engine = DeploymentEngine(mission, start)
    sensor = mission.sensor
    engine.observe_scans(np.arange(len(start)), start, np.full((len(start), sensor.sectors), 3.0))
    return engine, engine_state(engine).belief


def test_checkpoint_round_trip_and_merge(tmp_path: Path) -> None:
    """What a run checkpoints comes back in a resumed run: stations in landing order,
    trajectory, belief, counters; its clocks go on from the checkpoint's."""
    run = tmp_path / "run"
    first = supervisor(tmp_path, run)
    (run / "run.json").write_text("{}")
    first.uavs = first.slots
    for k, slot in enumerate(first.uavs):
        slot.uav = k
        slot.first_three = k < 3
    first.start_positions = np.array(STARTS)
    first.engine = object()  # stands in: a checkpoint is only written once there is one
    first.deploy_start = 1.0
    phases = np.array([Phase.STATION] * 3 + [Phase.EXPLORE, Phase.STATION], dtype=object)
    first.output = TickOutput(
        np.zeros((5, 2)), [], [], phases, None, False,
        [(0, (1.0, 8.5)), (1, (2.5, 11.5)), (2, (4.0, 8.5)), (4, (6.0, 3.0))], 0.4, 0.01,
    )  # fmt: skip
    first.output.committed = [(3, (5.0, 6.0))]  # told to land, not yet confirmed
    first.output.landing_order = [0, 1, 2, 3, 4]
    first.uavs[4].landing_sigma_m = 0.05
    _, belief = engine_with_a_map()
    first._engine_state = EngineState(belief, True, False, faulted=True)
    first.hazards_declared.append(np.array([[15.0, 1.0], [18.0, 1.0], [18.0, 4.0]]))
    for k in range(7):
        first._traj_t.append(0.1 * k)
        first._traj_pos.append(np.full((5, 3), k, dtype=np.float32))
        first._traj_phase.append(np.zeros(5, dtype=np.int8))
        first.tick_times.append(0.01)
        first.step_times.append(0.002)
    first.counters["commands_sent"] = 12
    first.ticks = 7
    first._write_checkpoint_json()
    write_npz(run / CHECKPOINT_NPZ, first._checkpoint_arrays())
    first.run_dir.close()

    checkpoint = read_checkpoint(run)
    doc = checkpoint.doc
    assert doc.sysids == [1, 2, 3, 4, 5] and doc.first_three == [1, 2, 3]
    assert [s.sysid for s in doc.stations] == [1, 2, 3, 5]
    assert doc.stations[3].position == (6.0, 3.0) and doc.stations[3].sigma_m == 0.05
    assert [(s.sysid, s.position) for s in doc.committed] == [(4, (5.0, 6.0))]
    assert doc.landing_order == [1, 2, 3, 4, 5]
    assert doc.exploration_done and not doc.cover_complete
    assert doc.faulted and not doc.reserve_released
    assert doc.hazards == [[(15.0, 1.0), (18.0, 1.0), (18.0, 4.0)]]
    assert set(checkpoint.belief) == set(belief)
    assert np.array_equal(checkpoint.belief["free"], belief["free"])
    assert checkpoint.trajectory["traj_position"].shape == (7, 5, 3)

    second = supervisor(tmp_path, run, resume=checkpoint)
    assert second._traj_t == pytest.approx([0.1 * k for k in range(7)])
    assert len(second._traj_pos) == 7 and second.ticks == 7
    assert second.counters["commands_sent"] == 12
    assert second.clock.now() >= doc.mission_t  # the mission clock goes on
    assert second._engine_time() >= doc.engine_t
    assert second._pids[-1] != doc.pid or len(second._pids) == 2
    assert second._checkpoint_hazards == doc.hazards  # declared again with the new engine
    second.run_dir.close()


def test_seeded_engine_keeps_stations_belief_and_spares() -> None:
    source, belief = engine_with_a_map()
    _, mission = load_scenario("small")
    engine = DeploymentEngine(mission, np.array(STARTS))
    stations = [(0, STARTS[0]), (1, STARTS[1]), (2, STARTS[2])]
    seed = EngineSeed([0, 1, 2], stations, belief, relaunch=[4], exploration_done=False)
    seed_engine(engine, seed, 50.0)
    assert np.array_equal(engine.belief.free, source.belief.free)
    assert np.array_equal(engine.belief.coverage, source.belief.coverage)
    assert [s.uav for s in engine.stations] == [0, 1, 2]
    assert all(s.status is SiteStatus.REGISTERED for s in engine.planner.sites)
    assert list(engine.phase[:3]) == [Phase.STATION] * 3
    assert engine.first_three == [0, 1, 2]
    commands = engine.step(50.1, np.array(STARTS), np.zeros((5, 2)), 0.1)
    assert commands.land == []  # the first three are stations already: no landing again
    assert commands.take_off == [4]  # the ground spare flies again
    assert engine.phase[3] is Phase.EXPLORE and engine.phase[4] is Phase.EXPLORE
    kinds = [e.kind for e in engine.events]
    assert kinds.count("station_restored") == 3 and "engine_seeded" in kinds


def test_seeded_engine_without_stations_lands_the_first_three() -> None:
    _, mission = load_scenario("small")
    engine = DeploymentEngine(mission, np.array(STARTS))
    seed_engine(engine, EngineSeed([2, 0, 1], [], None), 0.0)
    commands = engine.step(0.0, np.array(STARTS), np.zeros((5, 2)), 0.1)
    assert sorted(commands.land) == [0, 1, 2]


def test_a_fault_and_a_released_reserve_survive_the_restart() -> None:
    """An engine that had seen a fault (a retirement, a hazard) plans only localisable
    stations; its state says so, and a seeded engine goes on that way."""
    _, mission = load_scenario("small")
    before = DeploymentEngine(mission, np.array(STARTS))
    before.declare_hazard(np.array([[15.0, 1.0], [18.0, 1.0], [18.0, 4.0], [15.0, 4.0]]), 5.0)
    before.reserve_released = True
    state = engine_state(before)
    assert state.faulted and state.reserve_released
    after = DeploymentEngine(mission, np.array(STARTS))
    assert not after._faulted
    seed_engine(after, EngineSeed([0, 1, 2], [], None, faulted=True, reserve_released=True), 9.0)
    assert after._faulted and after.reserve_released


def test_seed_that_does_not_fit_is_refused() -> None:
    _, mission = load_scenario("small")
    engine = DeploymentEngine(mission, np.array(STARTS))
    with pytest.raises(ValueError, match="out of range"):
        seed_engine(engine, EngineSeed([0, 1, 9], [], None), 0.0)
    with pytest.raises(ValueError, match="'free'"):
        seed_engine(engine, EngineSeed([0, 1, 2], [], {"free": np.zeros((3, 3), bool)}), 0.0)


def good_run(tmp_path: Path) -> Path:
    """A run directory with a valid checkpoint (written as a run writes it)."""
    run = tmp_path / "run"
    test_checkpoint_round_trip_and_merge(tmp_path)
    assert read_checkpoint(run) is not None
    return run


def gcs_run(fleet: Path, run: Path, capsys) -> tuple[int, str]:
    code = cli.main(["run", "--fleet", str(fleet), "--resume", str(run), "--view", "none"])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def corrupt_json(run: Path) -> None:
    text = (run / CHECKPOINT_JSON).read_text()
    (run / CHECKPOINT_JSON).write_text(text[: len(text) // 2])


def wrong_field(run: Path) -> None:
    doc = json.loads((run / CHECKPOINT_JSON).read_text())
    doc["stations"][0]["position"] = "north"
    (run / CHECKPOINT_JSON).write_text(json.dumps(doc))


def corrupt_npz(run: Path) -> None:
    (run / CHECKPOINT_NPZ).write_bytes(b"PK\x03\x04 not a zip file")


def ended(run: Path) -> None:
    doc = json.loads((run / CHECKPOINT_JSON).read_text())
    doc["ended"] = {"exit_code": 0, "reason": "deployed"}
    (run / CHECKPOINT_JSON).write_text(json.dumps(doc))


def other_scenario(run: Path) -> None:
    doc = json.loads((run / CHECKPOINT_JSON).read_text())
    doc["scenario"] = "paper"
    (run / CHECKPOINT_JSON).write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("spoil", "words"),
    [
        (lambda run: None, "no such directory"),
        (lambda run: run.mkdir(), "not a run directory"),
        (lambda run: (run / CHECKPOINT_JSON).unlink(), "no checkpoint"),
        (corrupt_json, "checkpoint.json: corrupt checkpoint"),
        (wrong_field, "field 'stations.0.position'"),
        (corrupt_npz, "checkpoint.npz: corrupt checkpoint"),
        (ended, "the run ended (exit 0: deployed); nothing to resume"),
        (other_scenario, "flew scenario 'paper'"),
    ],
    ids=[
        "missing",
        "not-a-run",
        "no-checkpoint",
        "corrupt-json",
        "bad-field",
        "corrupt-npz",
        "ended",
        "other-scenario",
    ],
)
def test_bad_run_directory_is_refused_with_exit_2(tmp_path: Path, capsys, spoil, words) -> None:
    if spoil.__name__ == "<lambda>" and words in ("no such directory", "not a run directory"):
        run = tmp_path / "elsewhere"
    else:
        run = good_run(tmp_path)
        capsys.readouterr()
    spoil(run)
    start = time.monotonic()
    code, text = gcs_run(fleet_file(tmp_path), run, capsys)
    assert code == 2, text
    assert "Traceback" not in text
    assert words in text, text
    assert time.monotonic() - start < 10.0  # refused before connecting to anything


def test_a_landing_ordered_before_a_relaunch_got_up_waits_for_it(tmp_path: Path) -> None:
    """The engine sends a spare it has just re-launched home at once (a one-tick plan on a
    restored map): if the take-off never left the floor the landing is confirmed where it
    stands; if it did, the vehicle is landed once it is up."""
    import asyncio
    from types import SimpleNamespace

    from gcs.mission import SlotState

    sup = supervisor(tmp_path, tmp_path / "run")
    slot = sup.slots[3]
    slot.uav = 3
    tel = SimpleNamespace(
        armed=False, position_ned=(1.0, 2.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
        position_time=time.monotonic(), altitude=0.0,
    )  # fmt: skip
    slot.vehicle = SimpleNamespace(telemetry=tel)
    landings: list[str] = []
    sup._start_landing = lambda s, reason, register=False: landings.append(reason)

    async def scenario(final: SlotState) -> None:
        relaunch = asyncio.get_running_loop().create_future()
        slot.relaunch_task, slot.state = relaunch, SlotState.LAUNCHING
        assert sup._relaunching(slot)
        waiting = asyncio.ensure_future(sup._land_after_relaunch(slot, "home_landing"))
        await asyncio.sleep(0.01)
        assert not waiting.done()  # nothing happens before the re-launch is over
        slot.state = final
        relaunch.set_result(None)
        await waiting

    asyncio.run(scenario(SlotState.LANDED))  # it never left the floor
    ((uav, position, _),) = sup._pending_landed
    assert uav == 3 and position.tolist() == pytest.approx([STARTS[3][0] + 2.0, STARTS[3][1] + 1.0])
    assert landings == []
    sup._pending_landed.clear()
    asyncio.run(scenario(SlotState.FLYING))  # up: landed as any landing the engine orders
    assert landings == ["home_landing"] and sup._pending_landed == []
    sup.run_dir.close()


def test_a_spare_stalled_on_its_way_home_lands_where_it_is() -> None:
    """A spare sent home that comes no closer once the cover is met (seen over MAVLink: held
    at the pillar's corner on `small`, its path and the wall's push in balance, for 90 s, past
    the time limit) lands where it is after SPARE_STALL_S; one still getting closer does not."""
    from gcs.deployment import SPARE_STALL_S

    _, mission = load_scenario("small")
    engine = DeploymentEngine(mission, np.array(STARTS))
    stations = [(0, STARTS[0]), (1, STARTS[1]), (2, STARTS[2])]
    seed_engine(engine, EngineSeed([0, 1, 2], stations, engine_with_a_map()[1]), 0.0)
    positions = np.array(STARTS, dtype=float)
    positions[3:] = [[14.0, 12.5], [10.0, 16.0]]  # far from home, both
    engine.step(0.0, positions, np.zeros((5, 2)), 0.1)
    engine._send_spares_home(1.0, positions)
    assert list(engine.phase[3:]) == [Phase.RETURN, Phase.RETURN]
    engine.cover_time = 2.0
    goal = engine.goal[4].copy()
    landed: list[int] = []
    t = 2.0
    while t < 2.0 + SPARE_STALL_S + 2.0 and not landed:
        t += 0.5
        positions[4] += 0.2 * 0.5 * (goal - positions[4]) / np.linalg.norm(goal - positions[4])
        landed = engine.step(t, positions, np.zeros((5, 2)), 0.5).land
    assert landed == [3] and SPARE_STALL_S < t - 2.0 <= SPARE_STALL_S + 1.0, (landed, t)
    assert engine.phase[4] is Phase.RETURN  # getting closer: it flies on home
    (event,) = [e for e in engine.events if e.kind == "land_spare" and e.uav == 3]
    assert event.detail.get("in_place") is True, event.detail


def test_more_spares_than_home_slots_land_where_they_are() -> None:
    """A restart (or a repair) that flew a parked spare again can leave more spares than home
    slots: those without one hold where they are and land there once the cover is met,
    instead of exploring on to the time limit."""
    _, mission = load_scenario("small")
    engine = DeploymentEngine(mission, np.array(STARTS))
    stations = [(0, STARTS[0]), (1, STARTS[1]), (2, STARTS[2])]
    seed_engine(engine, EngineSeed([0, 1, 2], stations, engine_with_a_map()[1]), 0.0)
    positions = np.array(STARTS)
    engine.step(0.0, positions, np.zeros((5, 2)), 0.1)  # the graph the fields are traced on
    slot = np.array([[4.4, 7.9]])
    engine._home_slots = lambda: slot  # one slot for two spares
    engine._send_spares_home(1.0, positions)
    assert list(engine.phase[3:]) == [Phase.RETURN, Phase.RETURN]
    homed = [u for u in (3, 4) if np.allclose(engine.goal[u], slot[0])]
    (stranded,) = {3, 4} - set(homed)
    assert len(homed) == 1 and np.allclose(engine.goal[stranded], positions[stranded])
    (event,) = [e for e in engine.events if e.kind == "spare_return" and e.uav == stranded]
    assert event.detail == {"slot": None, "in_place": True}
    engine.cover_time = 2.0  # once the cover is met it lands where it holds
    commands = engine.step(3.0, positions, np.zeros((5, 2)), 0.1)
    assert stranded in commands.land
