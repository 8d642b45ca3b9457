"""Station loss, the pieces: the GCS's silence rule, the fleet-file field, the tracker's
anchors, and sim_vehicle's UWB silence fault."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import yaml

from gcs.fleet import FleetFileError, load_fleet
from gcs.station_silence import StationSilence
from gcs.tags import TagPositioning
from sim_vehicle.autopilots import FLAVORS
from sim_vehicle.cli import FleetUwbNodes
from sim_vehicle.faults import FaultTrigger
from sim_vehicle.fleet import Fleet
from sim_vehicle.world import load_world


def hear_all(watch: StationSilence, nodes: list[int], t0: float, t1: float, dt: float = 0.2):
    for t in np.arange(t0, t1, dt):
        for node in nodes:
            watch.heard(node, float(t))


def test_a_station_silent_while_the_others_report_is_reported_once() -> None:
    watch = StationSilence(5.0)
    for node in (1, 2, 3, 4):
        watch.watch(node, 0.0)
    hear_all(watch, [1, 2, 3, 4], 0.0, 10.0)
    assert watch.silent(10.0) == []
    hear_all(watch, [1, 2, 3], 10.0, 14.9)  # 4 goes quiet after t ≈ 9.8
    assert watch.silent(14.7) == []
    hear_all(watch, [1, 2, 3], 14.9, 15.1)
    ((node, quiet),) = watch.silent(15.0)
    assert node == 4 and 5.0 <= quiet < 5.4
    assert watch.silent(20.0) == []  # reported once: no longer watched


def test_a_station_never_heard_counts_from_its_registration() -> None:
    watch = StationSilence(5.0)
    hear_all(watch, [1], 0.0, 3.0)
    watch.watch(7, 3.0)
    hear_all(watch, [1], 3.0, 8.1)
    assert watch.silent(7.9) == []
    assert [n for n, _ in watch.silent(8.0)] == [7]


def test_a_feed_outage_retires_no_one() -> None:
    """The console stops for 20 s: nothing is silent while it is down, and when it is back
    every station's silence counts from then."""
    watch = StationSilence(5.0)
    for node in (1, 2, 3):
        watch.watch(node, 0.0)
    hear_all(watch, [1, 2, 3], 0.0, 5.0)
    assert watch.silent(25.0) == []  # the feed is down
    watch.heard(1, 25.0)  # back, one node first
    assert watch.silent(25.0) == []
    hear_all(watch, [1, 2, 3], 25.2, 40.0)
    assert watch.silent(40.0) == []


def test_station_silent_s_is_validated(tmp_path: Path) -> None:
    doc = {
        "scenario": "small",
        "vehicles": [{"url": "udpin:127.0.0.1:14540", "sysid": 1, "uwb_node": 1, "origin": [1, 1]}],
        "uwb": {"url": "socket://127.0.0.1:7000", "protocol": "nlink"},
    }
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc))
    assert load_fleet(path).uwb.station_silent_s == 5.0
    doc["uwb"]["station_silent_s"] = 0
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(FleetFileError, match="station_silent_s"):
        load_fleet(path)


def test_a_removed_anchor_is_no_longer_used() -> None:
    tracker = TagPositioning([1, 2, 3])
    tracker.set_anchor(1, (0.0, 0.0))
    tracker.set_anchor(2, (5.0, 0.0))
    tracker.remove_anchor(2)
    tracker.remove_anchor(9)  # not an anchor: nothing to do
    assert set(tracker.anchors) == {1}


@pytest.mark.parametrize("text", ["3", "x@1", "3@-1", "0@2", "station@soon", "3@nan"])
def test_uwb_silence_refuses_bad_specs(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        FaultTrigger.parse(text)


def test_uwb_silence_switches_the_first_flown_station_off() -> None:
    world = load_world("small")
    fleet = Fleet(world, FLAVORS["px4"], 4)
    silence = FaultTrigger.parse("station@2")
    nodes = FleetUwbNodes(fleet, world, silence)
    assert set(nodes(0.0)) >= {1, 2, 3, 4}
    fleet.pos[1, 2] = 1.0  # sysid 2 flies ...
    assert 2 in nodes(1.0)
    fleet.pos[1, 2] = 0.0  # ... and lands (motors off) at t = 3
    assert 2 in nodes(3.0) and 2 in nodes(4.9)
    states = nodes(5.0)
    assert 2 not in states and {1, 3, 4} <= set(states)
    assert 2 not in nodes(100.0)


def test_uwb_silence_by_sysid_on_a_signal() -> None:
    world = load_world("small")
    fleet = Fleet(world, FLAVORS["px4"], 3)
    silence = FaultTrigger.parse("3@usr1")
    nodes = FleetUwbNodes(fleet, world, silence)
    assert 3 in nodes(10.0)
    silence.trigger()
    assert 3 not in nodes(10.1)
