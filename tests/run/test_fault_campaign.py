"""The fault campaign (``python -m bench faults``, issue 14): its invariants on a smoke run,
how it draws runs, and how it tells a complete log from one that lost lines.

A behaviour test: no timing is asserted (the campaign's figures are in the README).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import shapely

from bench import bench_faults as bf
from sim_vehicle.world import load_world


def test_campaign_is_drawn_from_its_seed_with_hazards_in_free_space() -> None:
    runs = bf.draw_campaign(21, 2, seed=3)
    assert runs == bf.draw_campaign(21, 2, seed=3)  # the same command, the same campaign
    assert runs != bf.draw_campaign(21, 2, seed=4)
    headless = [r for r in runs if r.kind == "headless"]
    assert [r.seed for r in headless] == list(range(bf.FIRST_SEED, bf.FIRST_SEED + 21))
    # Each mix in equal shares.
    assert sorted(r.mix for r in headless) == sorted(list(bf.HEADLESS_MIXES) * 3)
    world = load_world("paper")
    after, within = bf.MID_MISSION_S["paper"]
    for r in headless:
        assert ("retire_stations" in r.params) == ("station_loss" in r.mix)
        assert ("lose_fraction" in r.params) == ("vehicle_loss" in r.mix)
        if "hazard" not in r.mix:
            continue
        rect = shapely.box(*r.params["hazard_rect"])
        assert world.free_space.intersection(rect).area >= bf.HAZARD_MIN_FREE * rect.area
        assert rect.distance(world.start_box) >= bf.HAZARD_START_BOX_GAP_M
        assert 0.07 <= rect.area / world.free_space.area <= 0.11, rect.area
        assert after <= r.params["hazard_at_s"] <= within
    mavlink = [r for r in runs if r.kind == "mavlink"]
    assert len(mavlink) == 2 and all(r.params["loss"] == bf.PACKET_LOSS for r in mavlink)


def _run_dir(tmp_path: Path, events: list[str], written: dict[str, int] | None) -> Path:
    run = tmp_path / "run"
    run.mkdir(parents=True)
    lines = list(events)
    if written is not None:
        lines.append(json.dumps({"event": "run_end", "lines_written": written}))
    (run / "events.jsonl").write_text("".join(f"{line}\n" for line in lines))
    (run / "tags.jsonl").write_text('{"t": 1}\n{"t": 2}\n')
    (run / "network.jsonl").write_text("")
    (run / "summary.json").write_text("{}")
    return run


def test_log_check_counts_lost_lines(tmp_path: Path) -> None:
    counts = {"events.jsonl": 2, "tags.jsonl": 2, "network.jsonl": 0}
    complete = _run_dir(tmp_path / "a", ['{"event": "a"}', '{"event": "b"}'], counts)
    assert bf.check_logs(complete) == (0, [])
    # A line cut short, and one missing against run_end's count.
    cut = _run_dir(tmp_path / "b", ['{"event": "a"}', '{"event": '], counts | {"tags.jsonl": 3})
    lost, problems = bf.check_logs(cut)
    assert lost == 2, problems
    assert any("does not parse" in p for p in problems)
    assert any("tags.jsonl: 2 lines, 3 written" in p for p in problems)
    # No run_end: the log cannot be vouched for.
    lost, problems = bf.check_logs(_run_dir(tmp_path / "c", ['{"event": "a"}'], None))
    assert lost == 1 and "events.jsonl does not end with run_end" in problems


@pytest.mark.timeout(900)
def test_quick_campaign_accounts_for_every_run_and_lands_everything(tmp_path: Path) -> None:
    """``--quick``: 4 headless runs on paper (a process pool of 2) and one MAVLink run of the
    small fleet under 20 % loss, link flaps and a station's silence."""
    args = bf.build_parser().parse_args(["--quick", "--workers", "2", "--out", str(tmp_path)])
    settings = bf.settings_of(args)
    assert (settings.runs, settings.mavlink_runs, settings.scenario) == (4, 1, "paper")
    document = bf.campaign(settings, tmp_path)
    rows = document["runs"]
    assert len(rows) == 5 and sorted(r["index"] for r in rows) == list(range(5))
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    for r in rows:
        assert r["collisions"] == 0, r
        if r["kind"] == "mavlink":  # an exit: everything on the floor, disarmed
            assert r["airborne_at_exit"] == 0, r
        else:  # no exit: what the engine had flying when the run stopped
            assert r["airborne_at_exit"] is None and r["flying_at_end"] is not None, r
    (mavlink,) = [r for r in rows if r["kind"] == "mavlink"]
    assert mavlink["log_lines_lost"] == 0 and mavlink["log_problems"] == [], mavlink
    assert mavlink["packets_flapped"] > 0 and mavlink["packets_lost"] > 0, mavlink
    assert mavlink["retired_sysid"] is not None or not mavlink["restored"], mavlink
    table = {line["row"]: line for line in document["table"]}
    assert table["total"]["runs"] == 5 and table["total"]["failed"] == 0
    assert table["headless: all"]["runs"] + table["mavlink: all"]["runs"] == 5
    assert table["total"]["airborne_at_exit"] == 0 and table["total"]["log_lines_lost"] == 0
    assert "mavlink: gcs_restart" not in table  # --quick draws no restart run (none claimed)
    verdicts = document["acceptance"]
    assert verdicts["0 vehicles airborne at exit"] and verdicts["0 log lines lost"]
    assert not any(">= 100" in k for k in verdicts)  # a smoke run claims no acceptance
    saved = json.loads((tmp_path / "campaign.json").read_text())
    assert len(saved["runs"]) == 5
    with (tmp_path / "campaign.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 5


def test_run_dir_counts_what_it_writes_for_run_end(tmp_path: Path) -> None:
    from gcs.rundir import RunDir

    run = RunDir(tmp_path / "run")
    for k in range(3):
        run.event({"event": "e", "k": k})
    run.tag({"t": 0.5, "x": float("nan")})  # strict JSON: NaN is written as null
    run.network({"engine_t": 1.0})
    run.event({"event": "run_end", "lines_written": run.lines_written()})
    run.close()
    run.event({"event": "late"})  # after close: dropped, and not counted
    run.write_json("summary.json", {})
    assert run.lines_written() == {"events.jsonl": 4, "tags.jsonl": 1, "network.jsonl": 1}
    assert bf.check_logs(run.path) == (0, [])
