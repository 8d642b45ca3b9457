"""The live network solve: real NodeFrame2 bytes from sim_vehicle's console engine in, station
positions and covariances out; and the edge that runs the solve off the asyncio loop."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from scipy.stats import chi2

from gcs.network_service import NetworkService, timed_solve
from gcs.positioning.live_network import LiveNetwork, LiveSolution, SolveRequest, solve
from sim_vehicle.uwb_console import BASE_HEIGHT_M, ConsoleEngine, NodeState
from sim_vehicle.uwb_model import UwbErrorModel
from sim_vehicle.world import World, load_world
from uwb_driver import Role
from uwb_driver.protocols.nlink import NlinkDecoder

SIGMA_M = 0.1
PRIOR_SIGMA_M = 0.3


def _layout(world: World, rng: np.random.Generator, count: int) -> np.ndarray:
    """Three stations in the start box's corners, then ``count`` on free floor, 3 m apart."""
    x0, y0, x1, y1 = world.start_box.bounds
    start = [[x0 + 0.5, y0 + 0.5], [x1 - 0.5, y0 + 0.5], [x0 + 0.5, y1 - 0.5]]
    lo, hi = np.array(world.bounds).reshape(2, 2)
    found: list[np.ndarray] = [np.array(p) for p in start]
    while len(found) < count + 3:
        p = rng.uniform(lo, np.minimum(hi, lo + 30.0), (64, 2))
        for q in p[world.is_free(p)]:
            if len(found) < count + 3 and all(np.hypot(*(q - r)) > 3.0 for r in found):
                found.append(q)
    return np.array(found)


def _collect(
    world: World,
    truth: np.ndarray,
    registered: np.ndarray,
    seconds: float,
    seed: int,
    model: UwbErrorModel | None = None,
) -> tuple[LiveNetwork, ConsoleEngine]:
    """Console bytes for ``seconds`` of the static stations, decoded and fed to a LiveNetwork
    that knows the stations at their ``registered`` positions (the first three fixed)."""
    nodes = {k + 1: NodeState(Role.ANCHOR, (x, y, BASE_HEIGHT_M)) for k, (x, y) in enumerate(truth)}
    net = LiveNetwork(SIGMA_M, prior_sigma_m=PRIOR_SIGMA_M)
    # By default the ideal model: Gaussian LOS noise and an exact hint, as the bound assumes;
    # a LOS link then has no excess of its own (σ_l = 0) for its samples not to average out.
    if model is None:
        model = UwbErrorModel.ideal(los_sigma_m=SIGMA_M, max_range_m=world.spec.uwb.max_range_m)
        net = LiveNetwork(SIGMA_M, prior_sigma_m=PRIOR_SIGMA_M, link_sigma_m=0.0)
    engine = ConsoleEngine(world, lambda t: nodes, model, base_rate_hz=5.0, seed=seed)
    for k, p in enumerate(registered):
        assert net.add_station(k + 1, p, fixed=k < 3)
    decoder = NlinkDecoder()
    for step in range(round(seconds / engine.tick_s)):
        t = step * engine.tick_s
        for frame in decoder.feed(engine.step(t), rx_time=t):
            assert frame.kind == "nodeframe2"
            net.on_frame(frame)
    assert not decoder.errors
    return net, engine


def _scenario(world: World, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = _layout(world, rng, count)
    registered = truth.copy()
    registered[3:] += rng.normal(0.0, PRIOR_SIGMA_M, registered[3:].shape)  # landing drift
    return truth, registered


@pytest.mark.parametrize("scenario", ["open", "small"])
def test_solve_from_console_frames_is_accurate_and_consistent(
    scenario: str, open_floor: World
) -> None:
    """A known layout, 8 s of NodeFrame2 (with NLOS links through the walls on ``small``):
    every station within 3σ-ish (χ²₂ at 0.999) of its truth, much closer than it landed."""
    world = open_floor if scenario == "open" else load_world("small")
    truth, registered = _scenario(world, 14, seed=4)
    net, _ = _collect(world, truth, registered, 8.0, seed=5)
    assert net.due()
    solution = solve(net.request())
    assert not net.due()  # nothing new since the snapshot

    assert solution.converged and solution.links_used > 0
    assert solution.pairs <= len(truth) * (len(truth) - 1) // 2
    free = ~solution.fixed
    assert free.sum() == len(truth) - 3
    err = solution.positions - truth
    np.testing.assert_allclose(err[~free], 0.0)  # the start box is surveyed
    cov = solution.covariance[free]
    nees = np.einsum("ka,kab,kb->k", err[free], np.linalg.inv(cov), err[free])
    assert nees.max() < chi2.ppf(0.999, 2), nees.round(2)
    rmse = float(np.sqrt(np.mean(np.sum(err[free] ** 2, axis=1))))
    landed = float(np.sqrt(np.mean(np.sum((registered - truth)[free] ** 2, axis=1))))
    assert rmse < 0.08 and rmse < landed / 4, (rmse, landed)
    assert np.all(solution.sigma_m[free] < PRIOR_SIGMA_M / 3)
    assert solution.residual_rms_m < 3 * SIGMA_M

    # The tracker's anchors: solved where the solve is usable, surveyed for the start box.
    net.accept(solution)
    for k in range(len(truth)):
        expected = solution.positions[k] if free[k] else registered[k]
        np.testing.assert_allclose(net.anchor_position(k + 1), expected)
    doc = net.station(4)
    assert doc is not None and doc["sigma_m"] > 0 and len(doc["cov"]) == 3 and not doc["fixed"]


def test_realistic_ranges_are_calibrated_on_the_start_box_and_the_covariance_holds() -> None:
    """The realistic UWB model (LOS multipath: a positive bias and a spread above σ, hints that
    misclassify), each landed pair's channel held from packet to packet: the start box's
    surveyed pairs calibrate the range offset, each pair carries its held excess σ_l, and the
    solve's covariance holds on average. (Neither: 0.05–0.20 m off with a mean NEES of 8–180
    per seed; the calibration alone with per-packet channels: NEES ~2.)"""
    world = load_world("small")
    model = UwbErrorModel(max_range_m=world.spec.uwb.max_range_m)
    nees, errors, offsets = [], [], []
    for seed in range(1, 6):
        truth, registered = _scenario(world, 14, seed=seed)
        net, _ = _collect(world, truth, registered, 8.0, seed=seed + 100, model=model)
        solution = solve(net.request())
        assert solution.converged
        free = ~solution.fixed
        err = (solution.positions - truth)[free]
        nees.extend(np.einsum("ka,kab,kb->k", err, np.linalg.inv(solution.covariance[free]), err))
        errors.extend(np.sum(err**2, axis=1))
        offsets.append(solution.range_offset_m)
        assert 0 < solution.range_offset_sigma_m < 0.1
        net.accept(solution)
        assert net.range_offset_m == solution.range_offset_m
    # The trimmed mean of the model's LOS error, E = λ + p·μ_mp = 8 cm before trimming.
    assert 0.03 < np.mean(offsets) < model.mean_los_bias_m, offsets
    # 55 stations: the mean of χ²₂ draws is 2; below 3 with margin for their correlation, and
    # not so far below that the covariance says nothing.
    assert 0.3 < np.mean(nees) < 3.0, np.round(nees, 1)
    assert np.sqrt(np.mean(errors)) < 0.12  # the landing priors are 0.3 m off


def test_rings_keep_memory_bounded_and_the_schedule(open_floor: World) -> None:
    truth, registered = _scenario(open_floor, 5, seed=1)
    net, engine = _collect(open_floor, truth, registered, 30.0, seed=2)
    pairs = net.ranges.pairs
    assert pairs == len(truth) * (len(truth) - 1) // 2
    # 30 s at 5 Hz from both ends is 300 samples a pair; the rings hold the newest 64.
    assert net.ranges.samples >= 250 * pairs
    i, j, d, _ = net.request().samples()
    assert len(d) == pairs * net.ranges.ring and (i < j).all()
    assert (np.unique(i * 100 + j, return_counts=True)[1] == net.ranges.ring).all()
    assert net.ranges._range.shape[0] < 2 * max(pairs, 16)

    # Due after a registration, then only with new samples and after the period.
    assert not net.due()
    decoder = NlinkDecoder()
    later = [f for s in range(10) for f in decoder.feed(engine.step(30.0 + 0.05 * s))]
    frame = next(f for f in later if f.id == 1)
    net.on_frame(frame)
    assert net.fresh() and not net.due()  # new samples, period not over
    net.time_s += net.period_s
    assert net.due()
    net.request()
    net.add_station(99, (20.0, 20.0), fixed=False)
    net.on_frame(frame)
    assert net.due()  # a station registered: solve now


def test_solve_runs_off_the_loop_and_one_at_a_time(open_floor: World) -> None:
    """A slow solve (the real one, then 0.6 s asleep in the worker) while the loop ticks at
    100 Hz and frames keep coming: the ticks go on, a second solve waits for the first, and
    the answer is accepted on the loop's thread."""
    truth, registered = _scenario(open_floor, 10, seed=3)
    net, engine = _collect(open_floor, truth, registered, 4.0, seed=4)
    frames = [f for s in range(40) for f in NlinkDecoder().feed(engine.step(4.0 + 0.1 * s))]
    started: list[float] = []

    def slow(request: SolveRequest) -> tuple[LiveSolution, float]:
        started.append(time.monotonic())
        out = timed_solve(request)
        time.sleep(0.6)
        return out

    async def main() -> tuple[list[float], list[tuple[float, LiveSolution]]]:
        loop_thread = asyncio.get_running_loop()
        answers: list[tuple[float, LiveSolution]] = []

        def on_solution(solution: LiveSolution, seconds: float) -> None:
            assert asyncio.get_running_loop() is loop_thread
            answers.append((time.monotonic(), solution))

        service = NetworkService(net, on_solution, lambda exc: pytest.fail(repr(exc)), solver=slow)
        ticks: list[float] = []

        async def ticker() -> None:
            while True:
                ticks.append(time.monotonic())
                await asyncio.sleep(0.01)

        task = asyncio.create_task(ticker())
        service.poke()
        assert service.in_flight is not None
        for frame in frames:  # frames pour in while it solves: no second solve starts
            service.on_frame(frame)
            net.time_s += 1.0
            await asyncio.sleep(0.005)
        await service.finish(30.0)
        task.cancel()
        service.close()
        # Frames still arrive while the run shuts down (ArduCopter SITL, after "deployed"):
        # collected, no solve started on the closed pool.
        net.time_s += 10.0
        for frame in frames:
            service.on_frame(frame)
        assert service.in_flight is None
        return ticks, answers

    ticks, answers = asyncio.run(main())
    assert len(answers) >= 2 and len(started) == len(answers)
    first_done = answers[0][0]
    during = [t for t in ticks if started[0] < t < first_done]
    assert first_done - started[0] >= 0.6
    assert len(during) >= 20, f"the loop ticked {len(during)} times during a 0.6 s solve"
    assert np.diff(ticks).max() < 0.3
    assert started[1] >= first_done  # one solve in flight at a time
    assert net.solution is answers[-1][1] and net.solves == len(answers)
    assert net.solution.time_s > answers[0][1].time_s  # the latest data won


def test_each_station_carries_its_own_prior_sigma_into_the_solve() -> None:
    """The σ registered with a station (its UWB-aided landing covariance) is its prior in the
    solve request, never below MIN_PRIOR_SIGMA_M; without one the network's default; and
    ``anchor`` gives the vehicles' aiding that position and covariance."""
    from gcs.positioning.live_network import MIN_PRIOR_SIGMA_M

    net = LiveNetwork(SIGMA_M, prior_sigma_m=PRIOR_SIGMA_M)
    for k in range(3):
        net.add_station(k + 1, np.array([k, 0.0]), fixed=True)
    net.add_station(4, np.array([5.0, 5.0]), fixed=False, prior_sigma_m=0.12)
    net.add_station(5, np.array([6.0, 5.0]), fixed=False, prior_sigma_m=0.001)
    net.add_station(6, np.array([7.0, 5.0]), fixed=False)
    sigma = net.request().prior_sigma_m
    assert sigma[:3].tolist() == [np.inf] * 3
    assert sigma[3:].tolist() == [0.12, MIN_PRIOR_SIGMA_M, PRIOR_SIGMA_M]
    xy, cov = net.anchor(4)
    assert xy.tolist() == [5.0, 5.0] and cov == pytest.approx((0.0144, 0.0, 0.0144))
    assert net.anchor(1)[1] == (0.0, 0.0, 0.0) and net.anchor(99) is None


def test_a_station_flown_again_is_dropped_and_registered_anew(open_floor: World) -> None:
    """A repair flies a landed station again: its samples go, none are taken while it flies,
    it is no anchor; landed again, it is registered at its new position, and the old solve
    no longer answers for it (nor warm-starts it)."""
    truth, registered = _scenario(open_floor, 4, seed=3)
    net, engine = _collect(open_floor, truth, registered, 4.0, seed=3)
    net.accept(solve(net.request()))
    k, node = 4, 5  # a free station
    assert net.anchor(node) is not None
    net.suspend_station(node)
    net.suspend_station(99)  # no station: nothing to do
    decoder = NlinkDecoder()
    for step in range(round(1.0 / engine.tick_s)):  # it still reports (in flight)
        t = 4.0 + step * engine.tick_s
        for frame in decoder.feed(engine.step(t), rx_time=t):
            net.on_frame(frame)
    pairs, ring, _ = net.ranges.rings()
    with_k = (pairs == k).any(axis=1)
    assert not np.isfinite(ring[with_k]).any() and np.isfinite(ring[~with_k]).any()
    assert net.anchor(node) is None
    assert not net.add_station(node - 1, registered[k - 1], fixed=False)  # not suspended
    moved = registered[k] + np.array([1.0, 0.0])
    assert net.add_station(node, moved, fixed=False)
    np.testing.assert_array_equal(net.anchor_position(node), moved)
    request = net.request()
    assert np.isnan(request.initial[k]).all() and np.isfinite(request.initial[k - 1]).all()
