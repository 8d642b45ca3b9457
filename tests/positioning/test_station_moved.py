"""A moved base station: NodeFrame2 bytes from sim_vehicle's console engine with its realistic
error model (multipath bias, NLOS hint errors, per-link excess) into the live network; the
station moved is found from its ranges, and none is while all stay put."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.positioning.live_network import LiveNetwork, solve
from gcs.station_moved import PERSIST_S, StationMoved
from sim_vehicle.uwb_console import BASE_HEIGHT_M, ConsoleEngine, NodeState
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import load_world
from tests.positioning.test_live_network import _scenario
from uwb_driver import Role
from uwb_driver.protocols.nlink import NlinkDecoder

SIGMA_M = 0.1
CHECK_S = 0.5  # the mission checks about this often


class _Floor:
    """Landed stations on ``small`` reporting over the console; one can be moved."""

    def __init__(self, seed: int, count: int = 9) -> None:
        self.world = load_world("small")
        self.truth, registered = _scenario(self.world, count, seed)
        self.nodes = {
            k + 1: NodeState(Role.ANCHOR, (x, y, BASE_HEIGHT_M))
            for k, (x, y) in enumerate(self.truth)
        }
        self.net = LiveNetwork(SIGMA_M)
        for k, p in enumerate(registered):
            self.net.add_station(k + 1, p, fixed=k < 3)
        model = UwbErrorModel.for_world(self.world)  # realistic: the scenario's errors
        self.engine = ConsoleEngine(self.world, lambda t: self.nodes, model, seed=seed)
        self.decoder = NlinkDecoder()
        self.moved = StationMoved()
        self.t = 0.0

    def run(self, seconds: float) -> list[tuple[float, int]]:
        """Frames for ``seconds``: a solve every 5 s, a moved-check every CHECK_S."""
        found: list[tuple[float, int]] = []
        next_check = self.t
        end = self.t + seconds
        while self.t < end:
            for frame in self.decoder.feed(self.engine.step(self.t), rx_time=self.t):
                self.net.on_frame(frame)
            if self.net.due():
                self.net.accept(solve(self.net.request()))
                self.moved.update_references(self.net)
            if self.t >= next_check:
                found += [(self.t, node) for node, _ in self.moved.check(self.t, self.net)]
                next_check += CHECK_S
            self.t += self.engine.tick_s
        assert not self.decoder.errors
        return found

    def move(self, node: int, by_m: float) -> np.ndarray:
        """Push ``node`` ``by_m`` to the first free spot around it; returns where."""
        x, y, z = self.nodes[node].position_m
        for angle in np.linspace(0.0, 2 * np.pi, 16, endpoint=False):
            to = np.array([x, y]) + by_m * np.array([np.cos(angle), np.sin(angle)])
            if self.world.is_free(to[None])[0] and self.world.clearance(to[None])[0] > 0.3:
                self.nodes[node] = NodeState(Role.ANCHOR, (float(to[0]), float(to[1]), z))
                return to
        raise AssertionError(f"no free spot {by_m} m around station {node}")


@pytest.mark.parametrize("seed", [4, 7])
def test_a_kicked_station_is_found_and_only_it(seed: int) -> None:
    floor = _Floor(seed)
    assert floor.run(25.0) == [], "a station that stayed put was called moved"
    assert len(floor.moved.reference) == len(floor.truth)
    victim = 6
    floor.move(victim, 1.5)
    kicked_at = floor.t
    found = floor.run(15.0)
    assert [node for _, node in found] == [victim], found
    delay = found[0][0] - kicked_at
    assert PERSIST_S <= delay < PERSIST_S + 4.0, delay
    assert victim not in floor.moved.reference  # judged once: forgotten


def test_a_push_below_the_threshold_is_no_move() -> None:
    floor = _Floor(seed=4)
    floor.run(25.0)
    floor.move(6, 0.2)
    assert floor.run(15.0) == []
