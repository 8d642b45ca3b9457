"""UWB-aided vehicle positions (gcs.positioning.aided): consistency and robust gating."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from gcs.positioning.aided import GATED, NLOS, USED, AidedPosition
from sim_vehicle.nav_drift import DriftParams, NavDrift

STATIONS = np.array([[0.0, 0.0], [3.0, 1.0], [1.0, 3.0], [20.0, 0.0], [20.0, 15.0], [0.0, 15.0]])
STATION_SIGMA_M = 0.05  # the stations' own uncertainty, drawn and reported
ALTITUDE_M = 1.5
RANGE_SIGMA_M = 0.1


def _run(seed: int, misclassified: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One 60 s flight on a loop through the stations (odometry at 10 Hz from sim_vehicle's
    drift model at 1 % and 0.5 °/√min, ranges at 5 Hz): errors of the odometry and of the
    fused position (T, 2), and the fused covariances (T, 2, 2)."""
    rng = np.random.default_rng(seed)
    nav = NavDrift(1, DriftParams(), rng)
    # The stations are known at STATIONS, truly a draw of their σ away.
    truth_stations = STATIONS + rng.normal(0, STATION_SIGMA_M, STATIONS.shape)
    f = AidedPosition()
    cov = (STATION_SIGMA_M**2, 0.0, STATION_SIGMA_M**2)
    loop = np.array([[2.0, 2.0], [18.0, 2.0], [18.0, 13.0], [2.0, 13.0]])
    p = loop[0].copy()
    target = 1
    odo_err, fused_err, covs = [], [], []
    dt = 0.1
    for k in range(600):
        step = loop[target] - p
        if np.hypot(*step) < 0.25:
            target = (target + 1) % len(loop)
            step = loop[target] - p
        new = p + step / np.hypot(*step) * min(2.0 * dt, np.hypot(*step))
        nav.step(p[None], new[None], np.ones(1, dtype=bool), dt)
        p = new
        odometry = p + nav.error[0]
        f.predict(odometry, k * dt, np.array([2.0, 0.0]))
        if k % 2 == 0:
            for s, s_known in zip(truth_stations, STATIONS, strict=True):
                horizontal = math.hypot(*(p - s))
                r = math.hypot(horizontal, ALTITUDE_M) + rng.normal(0, RANGE_SIGMA_M)
                hint = False
                if rng.random() < 0.2:  # an NLOS link: biased long
                    r += rng.exponential(1.0) + 0.3
                    hint = rng.random() >= misclassified  # most are hinted, some not
                f.update_range(r, s_known, cov, ALTITUDE_M, hint)
        odo_err.append(odometry - p)
        fused_err.append(f.position() - p)
        covs.append(f.covariance)
    return np.array(odo_err), np.array(fused_err), np.array(covs)


def test_a_drifting_vehicles_fused_position_stays_within_its_covariance() -> None:
    """NEES ε = eᵀP⁻¹e of the fused position over 20 runs of 60 s: its mean over runs at
    each time is within the χ² bound of a consistent (or conservative) filter, N·ε̄ ≤
    χ²₀.₉₉₅(2N), at all but 1 % of the times; and the fused error is far below the drift."""
    runs = 20
    nees = []
    fused_rms, odo_rms = [], []
    for seed in range(runs):
        odo, fused, covs = _run(seed)
        nees.append(np.einsum("ti,tij,tj->t", fused, np.linalg.inv(covs), fused))
        fused_rms.append(np.sqrt((fused[100:] ** 2).sum(axis=1).mean()))
        odo_rms.append(np.sqrt((odo[100:] ** 2).sum(axis=1).mean()))
    mean_nees = np.mean(nees, axis=0)  # over runs, per time
    upper = stats.chi2.ppf(0.995, 2 * runs) / runs
    assert np.mean(mean_nees > upper) <= 0.01, (mean_nees.max(), upper)
    assert float(np.mean(mean_nees)) <= 2.0 + 0.5  # 2 when exactly consistent
    assert np.mean(fused_rms) < 0.12
    assert np.mean(fused_rms) < np.mean(odo_rms) / 2


def test_misclassified_nlos_ranges_are_gated_and_do_not_pull_it_off() -> None:
    """With 20 % of links NLOS and a quarter of those hinted LOS (5 % of all links
    misclassified), the innovation gate keeps the fused error as small as with perfect hints."""
    clean = np.mean([np.sqrt((_run(s)[1][100:] ** 2).sum(axis=1).mean()) for s in range(8)])
    wrong = np.mean([np.sqrt((_run(s, 0.25)[1][100:] ** 2).sum(axis=1).mean()) for s in range(8)])
    assert wrong < max(1.5 * clean, clean + 0.03)


def test_gating_and_hints_in_one_update() -> None:
    f = AidedPosition()
    f.predict(np.array([5.0, 5.0]), 0.0)
    anchor = np.array([0.0, 0.0])
    true_range = math.hypot(5.0, 5.0)
    assert f.update_range(true_range + 3.0, anchor, nlos_hint=True) == NLOS
    assert f.update_range(true_range + 3.0, anchor) == GATED  # far too long for its σ
    before = f.sigma_m
    assert f.update_range(true_range + 0.05, anchor) == USED
    assert f.sigma_m < before + 1e-12
    # Many gated ranges in a row: the filter admits it is lost and widens its covariance.
    g = AidedPosition()
    g.predict(np.array([5.0, 5.0]), 0.0)
    for _ in range(g.params.reinflate_after):
        g.update_range(true_range + 1.0, anchor)
    assert g.sigma_m > 0.4
    assert g.update_range(true_range + 1.0, anchor) == USED  # and lets them pull it back
    assert np.linalg.norm(g.position() - np.array([5.0, 5.0])) > 0.5 * 0.9


def test_slant_ranges_are_reduced_to_the_floor() -> None:
    f = AidedPosition()
    f.predict(np.array([3.0, 4.0]), 0.0)
    for _ in range(20):
        f.update_range(math.hypot(5.0, 1.5), np.zeros(2), dz_m=1.5)
    assert f.position() == pytest.approx([3.0, 4.0], abs=1e-6)


def test_live_hub_fuses_console_frames_of_a_drifting_vehicle() -> None:
    """gcs.aiding.VehicleAiding on real NodeFrame2 bytes from sim_vehicle's console: a
    vehicle (node 9) flying a drifting line among four stations ends well inside its drift,
    and within 3σ of the truth; frames of a vehicle on the ground are not fused."""
    from gcs.aiding import VehicleAiding
    from sim_vehicle.uwb_console import BASE_HEIGHT_M, ConsoleEngine, NodeState
    from sim_vehicle.uwb_model import UwbErrorModel
    from sim_vehicle.world import load_world
    from uwb_driver import Role
    from uwb_driver.protocols.nlink import NlinkDecoder

    world = load_world("small")
    stations = {1: (1.0, 8.0), 2: (4.0, 12.0), 3: (1.0, 12.0), 4: (18.0, 3.0)}
    rng = np.random.default_rng(7)
    nav = NavDrift(1, DriftParams(0.03, 0.02, 2.0, 0.0), rng)  # a bad day: 3 %
    p = np.array([3.0, 10.0])
    alt = [0.0]

    def nodes(t: float) -> dict[int, NodeState]:
        out = {k: NodeState(Role.ANCHOR, (x, y, BASE_HEIGHT_M)) for k, (x, y) in stations.items()}
        out[9] = NodeState(Role.NODE, (p[0], p[1], alt[0] + BASE_HEIGHT_M))
        return out

    model = UwbErrorModel(max_range_m=40.0)
    console = ConsoleEngine(world, nodes, model, base_rate_hz=5.0, seed=3)
    decoder = NlinkDecoder()
    hub = VehicleAiding([9, 1, 2, 3, 4])
    anchors = {k: (np.array(v), (0.0, 0.0, 0.0)) for k, v in stations.items()}
    used = 0
    dt = 0.1
    for k in range(300):
        t = k * dt
        if k >= 20:  # aloft from 2 s on, flying east then north at 1 m/s
            alt[0] = 1.5
            step = np.array([1.0, 0.0]) if k < 160 else np.array([0.0, 0.5])
            new = p + step * dt
            nav.step(p[None], new[None], np.ones(1, dtype=bool), dt)
            p[:] = new
        hub.odometry(9, p + nav.error[0], alt[0], np.zeros(2), t)
        for frame in decoder.feed(console.step(t), rx_time=t):
            n = hub.on_frame(frame, anchors.get)
            used += n
            if k < 20:
                assert n == 0  # on the ground: not aided
    error = np.linalg.norm(hub.position(9) - p)
    assert used > 100
    assert error < 0.25 and error < np.linalg.norm(nav.error[0]) / 2
    assert error < 3 * hub.sigma_m(9) + 0.05
