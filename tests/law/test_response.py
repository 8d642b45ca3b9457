"""The velocity-response identifier against simulated lags and real SITL captures."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs import law
from gcs.response import ResponseIdentifier
from gcs.scenario import BrakingParams
from sim_vehicle.dynamics import Limits, step_velocity_tracking

DATA = Path(__file__).resolve().parents[1] / "data"
PERIOD = 0.1


def _commands(ticks: int, seed: int) -> np.ndarray:
    """A law-like command sequence: a new random heading and speed every 1–3 s."""
    rng = np.random.default_rng(seed)
    out, k = np.zeros((ticks, 2)), 0
    while k < ticks:
        hold = int(rng.integers(10, 30))
        heading, speed = rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 2.0)
        out[k : k + hold] = speed * np.array([np.cos(heading), np.sin(heading)])
        k += hold
    return out


def _fly(lags: list[float], delay_ticks: int = 0, ticks: int = 600, noise: float = 0.02):
    """Vehicles with the given first-order lags (sim_vehicle's kinematics at 50 Hz), fed to an
    identifier at 10 Hz with reports ``delay_ticks`` late and ``noise`` m/s of velocity noise."""
    n = len(lags)
    rng = np.random.default_rng(7)
    ident = ResponseIdentifier(n, PERIOD, accel_m_s2=3.0)
    pos, vel = np.zeros((n, 3)), np.zeros((n, 3))
    commands = np.stack([_commands(ticks, seed) for seed in range(n)], axis=1)
    reports: list[np.ndarray] = []
    for k in range(ticks):
        reports.append(vel[:, :2] + rng.normal(0, noise, (n, 2)))
        measured = reports[max(0, k - delay_ticks)]
        ident.observe(np.arange(n), measured, commands[k])
        cmd = np.zeros((n, 3))
        cmd[:, :2] = commands[k]
        for _ in range(5):
            for i, lag in enumerate(lags):  # one vehicle per lag: Limits carry one
                limits = Limits(2.5, 3.0, 1.0, 0.7, velocity_lag_s=lag)
                p, v = step_velocity_tracking(
                    pos[i : i + 1], vel[i : i + 1], cmd[i : i + 1], 0.02, limits
                )
                pos[i], vel[i] = p[0], v[0]
    return ident


def test_lags_of_simulated_vehicles_are_identified_each_on_its_own():
    ident = _fly([0.0, 0.3, 0.8, 1.5])
    lags = ident.lags()
    assert np.all(np.isfinite(lags))
    # Conservative: never below the true lag by more than a tick, nor far above it.
    assert lags == pytest.approx([0.05, 0.35, 0.85, 1.55], abs=0.2)
    assert ident.fit(2).time_constant_s == pytest.approx(0.8, abs=0.2)


def test_a_late_report_counts_as_delay():
    ident = _fly([0.3], delay_ticks=3)
    fit = ident.fit(0)
    assert fit.delay_s == pytest.approx(0.3, abs=0.1)
    assert fit.lag_s == pytest.approx(0.6, abs=0.2)


def test_no_estimate_until_the_commands_moved_the_vehicle():
    ident = ResponseIdentifier(2, PERIOD, 3.0)
    for _ in range(200):  # hovering: commands and velocity zero
        ident.observe(np.arange(2), np.zeros((2, 2)), np.zeros((2, 2)))
    assert np.isnan(ident.lags()).all()
    assert ident.fit(0) is None


def test_nan_rows_are_skipped_and_other_uavs_keep_their_state():
    ident = _fly([0.5, 0.5])
    before = ident.lags().copy()
    ident.observe(np.array([0, 1]), np.array([[np.nan, 0.0], [0.0, 0.0]]), np.zeros((2, 2)))
    assert ident.lags()[0] == before[0]


def _capture(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Commands sent and velocities reported, sample-and-hold at 10 Hz, from a tlog."""
    raw = (DATA / name).read_bytes()
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    sent, heard = [], []
    offset = 0
    while offset < len(raw):
        (stamp,) = struct.unpack(">Q", raw[offset : offset + 8])
        size = raw[offset + 9] + 12 + (13 if raw[offset + 10] & 1 else 0)
        msg = parser.decode(bytearray(raw[offset + 8 : offset + 8 + size]))
        offset += 8 + size
        row = (stamp / 1e6, msg.vx, msg.vy)
        (sent if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" else heard).append(row)
    sent_a, heard_a = np.array(sent), np.array(heard)
    ticks = np.arange(sent_a[0, 0], sent_a[-1, 0], PERIOD)

    def hold(series: np.ndarray) -> np.ndarray:
        idx = np.clip(np.searchsorted(series[:, 0], ticks, side="right") - 1, 0, None)
        return series[idx, 1:]

    return hold(sent_a), hold(heard_a)


@pytest.mark.parametrize(
    ("name", "low", "high"),
    [
        ("px4-sih-velocity-response.tlog", 0.7, 2.2),
        ("ardupilot-sitl-velocity-response.tlog", 0.3, 0.7),
    ],
)
def test_real_sitl_captures(name, low, high):
    commanded, measured = _capture(name)
    ident = ResponseIdentifier(1, PERIOD, 3.0)
    lags = []
    for c, v in zip(commanded, measured, strict=True):
        ident.observe(np.array([0]), v[None], c[None])
        lags.append(ident.lags()[0])
    lags = np.array(lags)
    identified = lags[np.isfinite(lags)]
    assert len(identified) > 0.7 * len(lags)  # within the first 30 s of a 120 s flight
    assert low <= identified.min() and identified.max() <= high


def test_a_longer_hold_brakes_earlier_and_a_pair_takes_the_longer():
    b = BrakingParams()
    positions = np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0]])
    desired = np.array([[2.0, 0.0], [0.0, 0.0], [2.0, 0.0]])
    wall = np.full((3, 1, 2), np.nan)
    wall[2, 0] = (12.0, 0.0)
    valid = np.array([[False], [False], [True]])
    steered = np.ones(3, dtype=bool)

    def run(hold):
        return law.braking_filter(positions, desired, steered, wall, valid, b, 2.5, hold_s=hold)

    quick, slow_wall, slow_pair = run(0.25), run([0.25, 0.25, 1.25]), run([0.25, 1.25, 0.25])
    wall_cap = law.held_braking_curve(
        2.0 - b.obstacle_clearance_m, b.accel_m_s2, b.gain_per_s, 1.25
    )
    assert slow_wall[2, 0] == pytest.approx(float(wall_cap))
    assert slow_wall[2, 0] < quick[2, 0]
    assert slow_pair[0, 0] < quick[0, 0]
    assert slow_pair[0, 0] == pytest.approx(run(1.25)[0, 0])
