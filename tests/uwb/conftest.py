"""Shared fixtures: a simulated console on the 'small' scenario, served on a pty or TCP."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from sim_vehicle.uwb_console import ConsoleEngine, ScenarioNodes, UwbConsole, scenario_base_stations
from sim_vehicle.world import World, load_world
from tests.uwb.standin import error_model


@pytest.fixture(scope="session")
def small_world() -> World:
    return load_world("small")


@pytest.fixture
def make_engine(small_world: World) -> Callable[..., ConsoleEngine]:
    def make(**kwargs: float) -> ConsoleEngine:
        nodes = ScenarioNodes(small_world, scenario_base_stations(small_world))
        model_args = {
            k: kwargs.pop(k) for k in ("los_sigma_m", "dropout_probability", "ideal") if k in kwargs
        }
        return ConsoleEngine(small_world, nodes, error_model(**model_args), **kwargs)

    return make


@pytest.fixture
def make_console(make_engine: Callable[..., ConsoleEngine]) -> Iterator[Callable[..., UwbConsole]]:
    started: list[UwbConsole] = []

    def make(serve: str = "pty", **kwargs: object) -> UwbConsole:
        engine_args = {k: kwargs.pop(k) for k in ("tag_rate_hz", "base_rate_hz") if k in kwargs}
        console = UwbConsole(make_engine(**engine_args), serve, **kwargs).start()
        started.append(console)
        return console

    yield make
    for console in started:
        console.stop()
