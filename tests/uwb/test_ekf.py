"""Range filter: the same numbers as filterpy, convergence, NLOS spike rejection, recovery."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from sim_vehicle.world import load_world
from tests.uwb.standin import error_model
from uwb_driver import NodeFrame, RangeFilter, RangeFilterBank, RangeFilterConfig, RangeNode, Role


def test_steps_match_filterpy_kalman_filter() -> None:
    cfg = RangeFilterConfig(gate_probability=1 - 1e-15)  # gate wide open: compare pure KF
    ours = RangeFilter(cfg)
    rng = np.random.default_rng(3)
    t, z = 0.0, 10.0
    ours.update(t, z)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = np.array([[z], [0.0]])
    kf.P = np.diag([cfg.los_sigma_m**2, cfg.initial_rate_sigma_m_s**2])
    kf.H = np.array([[1.0, 0.0]])
    for _ in range(300):
        dt = rng.uniform(0.01, 0.5)
        t += dt
        z += rng.normal(0.3 * dt, 0.1)
        hint = rng.random() < 0.2
        sigma = cfg.nlos_sigma_m if hint else cfg.los_sigma_m
        kf.predict(
            F=np.array([[1.0, dt], [0.0, 1.0]]),
            Q=Q_discrete_white_noise(dim=2, dt=dt, var=cfg.max_accel_m_s2**2),
        )
        kf.update(z, R=np.array([[sigma**2]]))
        est = ours.update(t, z, nlos_hint=hint)
        assert est.accepted
        assert [est.range_m, est.rate_m_s] == pytest.approx(kf.x.ravel(), rel=1e-9, abs=1e-12)
        assert [[ours.p00, ours.p01], [ours.p01, ours.p11]] == pytest.approx(kf.P, rel=1e-9)
        assert est.mahalanobis2 == pytest.approx(float(kf.mahalanobis) ** 2, rel=1e-9)


def _walk(duration_s: float, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Times and true ranges of a tag walking a rounded square (1.2 m/s) round an anchor."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    angle = 0.12 * t
    radius = 8.0 + 3.0 * np.sin(0.4 * t)
    pos = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    return t, np.linalg.norm(pos, axis=1)


def test_converges_on_a_walk_and_smooths_the_noise() -> None:
    t, truth = _walk(60.0, 20.0)
    rng = np.random.default_rng(7)
    z = truth + rng.normal(0.0, 0.1, len(t))
    filt = RangeFilter()
    est = np.array([filt.update(ti, zi).range_m for ti, zi in zip(t, z, strict=True)])
    settled = t > 2.0
    raw_rms = np.sqrt(np.mean((z - truth)[settled] ** 2))
    filtered_rms = np.sqrt(np.mean((est - truth)[settled] ** 2))
    assert filtered_rms < 0.6 * raw_rms
    assert filtered_rms < 0.06


def test_rejects_injected_nlos_spikes() -> None:
    t, truth = _walk(30.0, 20.0)
    rng = np.random.default_rng(11)
    z = truth + rng.normal(0.0, 0.1, len(t))
    spikes = np.zeros(len(t), dtype=bool)
    spikes[40::17] = True  # isolated NLOS outliers, 6 % of the samples
    clean = z.copy()
    z[spikes] += rng.uniform(1.0, 5.0, spikes.sum())
    filt = RangeFilter()
    results = [filt.update(ti, zi) for ti, zi in zip(t, z, strict=True)]
    accepted = np.array([r.accepted for r in results])
    nlos = np.array([r.nlos for r in results])
    assert not accepted[spikes].any() and nlos[spikes].all()
    assert accepted[~spikes][20:].mean() > 0.99
    reference = RangeFilter()
    clean_est = np.array(
        [reference.update(ti, zi).range_m for ti, zi in zip(t, clean, strict=True)]
    )
    rms = np.sqrt(np.mean((np.array([r.range_m for r in results]) - truth)[40:] ** 2))
    clean_rms = np.sqrt(np.mean((clean_est - truth)[40:] ** 2))
    assert rms < 1.15 * clean_rms  # the spikes leave almost no trace
    assert rms < 0.07


def test_recovers_after_a_real_jump() -> None:
    cfg = RangeFilterConfig()
    filt = RangeFilter(cfg)
    rng = np.random.default_rng(5)
    t = 0.0
    for _ in range(100):
        t += 0.05
        filt.update(t, 5.0 + rng.normal(0.0, 0.1))
    steps = []
    for _ in range(cfg.reinit_after + 10):  # the other node moved while unseen: 5 m → 12 m
        t += 0.05
        steps.append(filt.update(t, 12.0 + rng.normal(0.0, 0.1)))
    assert not any(s.accepted for s in steps[: cfg.reinit_after - 1])
    assert steps[cfg.reinit_after - 1].accepted  # the restart
    assert all(abs(s.range_m - 12.0) < 0.3 for s in steps[cfg.reinit_after :])


def test_nlos_hint_inflates_measurement_noise() -> None:
    los, hinted = RangeFilter(), RangeFilter()
    for f in (los, hinted):
        for k in range(50):
            f.update(0.05 * k, 5.0)
    a = los.update(2.5, 5.3)
    b = hinted.update(2.5, 5.3, nlos_hint=True)
    assert b.nlos and not a.nlos
    assert abs(b.range_m - 5.0) < abs(a.range_m - 5.0)  # a hinted range pulls far less


@pytest.mark.parametrize("ideal", [True, False], ids=["ideal", "realistic"])
@pytest.mark.parametrize("seed", range(4))
def test_smooths_ranges_of_the_scenario_error_model_through_walls(seed: int, ideal: bool) -> None:
    """A tag walking past the pillar of 'small': NLOS spikes are cut, the walk is smoother.

    A sustained NLOS stretch biases every range upward; no range-only filter can remove a
    mean bias, but the hinted ranges are down-weighted and the worst spikes do not get through.
    With the realistic hint (wrong on some links both ways) an NLOS range hinted LOS gets full
    weight, so the mean NLOS error is no longer always below the raw one, and the walk's RMSE
    may not improve at all (seed 2: NLOS mean 1.19 vs 1.12 m raw, RMSE 0.69 vs 0.68 m raw);
    the spikes are still cut, and the walk is at most a few per cent worse.
    """
    world = load_world("small")
    model = error_model(ideal=ideal)
    rng = np.random.default_rng(seed)
    anchor = np.array([10.75, 4.0, 0.1])  # south of the pillar
    t = np.arange(0.0, 20.0, 0.05)
    tag = np.stack([4.0 + 0.6 * t, np.full_like(t, 14.0), np.full_like(t, 1.2)], axis=1)
    m = model.measure(world, tag, np.broadcast_to(anchor, tag.shape), rng)
    truth = np.linalg.norm(tag - anchor, axis=1)
    hint = (m.rx_rssi_dbm - m.fp_rssi_dbm) > 6.0
    nlos = np.asarray(m.nlos)
    assert nlos.any() and (~nlos).any()
    bank = RangeFilterBank()
    est = np.array(
        [
            bank.update(200, 1, ti, zi, hi).range_m
            for ti, zi, hi in zip(t, m.dis_m, hint, strict=True)
        ]
    )
    raw_err, est_err = np.abs(m.dis_m - truth), np.abs(est - truth)
    # Spikes are what sits on top of the stretch's sustained bias (its median error).
    bias = np.median((m.dis_m - truth)[nlos])
    raw_spike = np.abs(m.dis_m - truth - bias)[nlos].max()
    est_spike = np.abs(est - truth - bias)[nlos].max()
    assert est_spike < 0.6 * raw_spike  # 0.15-0.45 over seeds 0-19
    if ideal:
        assert est_err[nlos].mean() <= raw_err[nlos].mean()
    gain = 0.85 if ideal else 1.05
    assert np.sqrt(np.mean(est_err[20:] ** 2)) < gain * np.sqrt(np.mean(raw_err[20:] ** 2))


def test_bank_keys_links_by_unordered_pair_and_reads_frames() -> None:
    bank = RangeFilterBank()
    frame = NodeFrame(
        "nlink", "nodeframe3", Role.TAG, 200,
        (RangeNode(1, Role.ANCHOR, 5.0, -80.0, -79.0), RangeNode(2, Role.ANCHOR, 7.0, -90.0, -80.0),
         RangeNode(3, Role.ANCHOR, math.nan)),
        system_time_ms=1000,
    )  # fmt: skip
    out = bank.update_frame(frame)
    assert set(out) == {(1, 200), (2, 200)}
    assert out[(2, 200)].nlos  # rx − fp = 10 dB
    assert out[(2, 200)].variance_m2 == pytest.approx(1.0)  # R inflated to σ_nlos²
    assert bank.estimate(200, 1) is bank.estimate(1, 200) is not None
    assert (200, 2) in bank and (200, 3) not in bank and len(bank) == 2
    reply = NodeFrame("nlink", "nodeframe3", Role.ANCHOR, 1, (RangeNode(200, Role.TAG, 5.02),),
                      system_time_ms=1050)  # fmt: skip
    bank.update_frame(reply)
    assert len(bank) == 2 and bank.estimate(1, 200).time_s == pytest.approx(1.05)


def test_bad_configuration_and_input_are_refused() -> None:
    with pytest.raises(ValueError, match="gate_probability"):
        RangeFilterConfig(gate_probability=1.0)
    with pytest.raises(ValueError, match="los_sigma_m"):
        RangeFilterConfig(los_sigma_m=0.0)
    with pytest.raises(ValueError, match="finite"):
        RangeFilter().update(0.0, math.nan)


@pytest.mark.parametrize("p", [0.5, 0.95, 0.9973, 0.999999])
def test_gate_is_the_chi_square_quantile_with_one_degree_of_freedom(p: float) -> None:
    from scipy.stats import chi2

    assert RangeFilterConfig(gate_probability=p).gate == pytest.approx(chi2.ppf(p, df=1), rel=1e-9)
