"""Tracking EKF: convergence on a simulated walk, χ² gating of NLOS spikes."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.positioning.tracking import TagTracker

ANCHORS = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 30.0], [0.0, 30.0], [15.0, -5.0]])


def walk(duration_s: float, dt: float) -> np.ndarray:
    """A firefighter walking a rounded square at about 1 m/s."""
    t = np.arange(0.0, duration_s, dt)
    return np.stack([15 + 8 * np.cos(t / 8), 15 + 8 * np.sin(t / 8)], axis=1)


def run_tracker(tracker, truth, dt, rng, sigma, spike_rate=0.0, hint_spikes=False):
    errors, spikes_applied, spikes = [], 0, 0
    for k, p in enumerate(truth):
        if k:
            tracker.predict(dt)
        i = k % len(ANCHORS)  # round-robin TWR, one range per slot as a LinkTrack tag does
        d = np.linalg.norm(p - ANCHORS[i]) + rng.normal(0, sigma)
        spike = rng.random() < spike_rate
        if spike:
            d += rng.uniform(2.0, 6.0)
            spikes += 1
        upd = tracker.update_range(ANCHORS[i], d, nlos_hint=spike and hint_spikes)
        spikes_applied += spike and upd.applied
        errors.append(np.linalg.norm(tracker.position - p))
    return np.array(errors), spikes_applied, spikes


def test_converges_on_a_simulated_walk_from_a_poor_start():
    dt, sigma = 0.02, 0.1
    truth = walk(60.0, dt)
    rng = np.random.default_rng(0)
    tracker = TagTracker(truth[0] + [3.0, -2.0], sigma_m=sigma, accel_noise=0.5, position_std_m=4.0)
    errors, _, _ = run_tracker(tracker, truth, dt, rng, sigma)
    steady = errors[len(errors) // 4 :]
    assert np.sqrt(np.mean(steady**2)) < 0.1
    # The filter's own covariance is consistent with its error (within a factor of 3).
    assert np.sqrt(np.trace(tracker.covariance[:2, :2])) == pytest.approx(
        np.sqrt(np.mean(steady[-500:] ** 2)), rel=2.0
    )
    speed = np.linalg.norm(tracker.velocity)
    assert speed == pytest.approx(1.0, abs=0.3)


def test_chi_square_gate_rejects_nlos_spikes_the_hint_missed():
    dt, sigma = 0.02, 0.1
    truth = walk(60.0, dt)
    rng = np.random.default_rng(1)
    gated = TagTracker(truth[0], sigma_m=sigma, accel_noise=0.5)
    errors, applied, spikes = run_tracker(gated, truth, dt, rng, sigma, spike_rate=0.1)
    assert spikes > 200
    assert applied / spikes < 0.02
    assert np.sqrt(np.mean(errors[500:] ** 2)) < 0.12
    # Without the gate the same spikes pull the estimate off by far more.
    open_gate = TagTracker(truth[0], sigma_m=sigma, accel_noise=0.5, gate_chi2=1e12)
    errors_open, _, _ = run_tracker(
        open_gate, truth, dt, np.random.default_rng(1), sigma, spike_rate=0.1
    )
    assert np.sqrt(np.mean(errors_open[500:] ** 2)) > 3 * np.sqrt(np.mean(errors[500:] ** 2))


def test_nlos_hint_and_missing_ranges_are_not_applied():
    tracker = TagTracker(np.array([10.0, 10.0]))
    assert not tracker.update_range(ANCHORS[0], 14.0, nlos_hint=True).applied
    assert not tracker.update_range(ANCHORS[0], float("nan")).applied
    assert tracker.rejected == 2 and tracker.applied == 0
    np.testing.assert_array_equal(tracker.position, [10.0, 10.0])


def test_reopens_after_many_rejections_so_a_lost_filter_recovers():
    dt, sigma = 0.05, 0.1
    truth = np.tile([[20.0, 12.0]], (1500, 1))
    tracker = TagTracker(
        np.array([5.0, 25.0]), sigma_m=sigma, accel_noise=0.1, position_std_m=0.2, reopen_after=10
    )
    errors, _, _ = run_tracker(tracker, truth, dt, np.random.default_rng(2), sigma)
    assert errors[-1] < 0.2


def test_bad_arguments():
    with pytest.raises(ValueError):
        TagTracker(np.zeros(2), sigma_m=0.0)
    with pytest.raises(ValueError, match="dt"):
        TagTracker(np.zeros(2)).predict(float("nan"))


def test_an_uncertain_anchor_weighs_less_along_its_line_of_sight():
    """R = σ² + uᵀC_a u: a range to an anchor whose position is uncertain along the line of
    sight moves the tag less, and leaves its covariance larger, than one to a surveyed anchor;
    uncertainty across the line of sight changes nothing."""
    anchor = np.array([10.0, 0.0])  # the tag at the origin: the line of sight is along x

    def after(cov: tuple[float, float, float]) -> TagTracker:
        tracker = TagTracker(np.zeros(2), sigma_m=0.1, position_std_m=0.2)
        assert tracker.update_range(anchor, 9.7, anchor_cov=cov).applied
        return tracker

    sure, along, across = after((0.0, 0.0, 0.0)), after((0.09, 0.0, 0.0)), after((0.0, 0.0, 0.09))
    assert abs(along.position[0]) < 0.5 * abs(sure.position[0])
    assert along.covariance[0, 0] > 2 * sure.covariance[0, 0]
    np.testing.assert_allclose(across.position, sure.position)
    np.testing.assert_allclose(across.covariance, sure.covariance)
