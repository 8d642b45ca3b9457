"""One-shot fixes: exactness, robustness, efficiency against the CRLB, batch = scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from gcs.positioning.bounds import crlb
from gcs.positioning.experiment import monte_carlo_fix
from gcs.positioning.fix import Selection, locate, locate_batch, select_anchors
from sim_vehicle.uwb_model import UwbErrorModel

ANCHORS = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 15.0], [0.0, 15.0], [10.0, -5.0]])


def test_exact_on_noiseless_ranges():
    rng = np.random.default_rng(0)
    for tag in rng.uniform(1, 19, size=(20, 2)):
        d = np.linalg.norm(ANCHORS - tag, axis=1)
        fix = locate(ANCHORS, d, np.ones(5, bool), sigma_m=0.1)
        np.testing.assert_allclose(fix.position, tag, atol=1e-6)
        assert fix.ok and fix.used.all()
        three = np.array([True, True, True, False, False])
        np.testing.assert_allclose(locate(ANCHORS, d, three, 0.1).position, tag, atol=1e-6)
    tags = rng.uniform(1, 19, size=(50, 2))
    d = np.linalg.norm(ANCHORS[None] - tags[:, None], axis=-1)
    batch = locate_batch(ANCHORS, d, np.ones_like(d, bool), 0.1)
    np.testing.assert_allclose(batch.position, tags, atol=1e-6)


def test_robust_fit_rejects_one_biased_anchor_when_there_are_four_or_more():
    rng = np.random.default_rng(1)
    tag = np.array([8.0, 6.0])
    sigma = 0.1
    errs_robust, errs_plain = [], []
    for _ in range(50):
        d = np.linalg.norm(ANCHORS - tag, axis=1) + rng.normal(0, sigma, 5)
        d[2] += 4.0  # one NLOS range the hint missed
        fix = locate(ANCHORS, d, np.ones(5, bool), sigma)
        assert not fix.used[2] and fix.used.sum() == 4
        errs_robust.append(np.linalg.norm(fix.position - tag))
        # Ordinary least squares over all five for comparison.
        sol = least_squares(lambda p, d=d: np.linalg.norm(ANCHORS - p, axis=1) - d, tag + 1.0)
        errs_plain.append(np.linalg.norm(sol.x - tag))
    assert np.sqrt(np.mean(np.square(errs_robust))) < 0.2
    assert np.mean(errs_plain) > 5 * np.mean(errs_robust)
    # Same for four anchors, and the batch solver drops the same one.
    four = np.array([True, True, True, True, False])
    d = np.linalg.norm(ANCHORS - tag, axis=1) + rng.normal(0, sigma, 5)
    d[2] += 4.0
    assert not locate(ANCHORS, d, four, sigma).used[2]
    assert not locate_batch(ANCHORS, d[None], four[None], sigma).used[0, 2]


def test_monte_carlo_rmse_of_the_los_fix_is_within_ten_percent_of_the_crlb(open_floor):
    anchors = np.array([[5.0, 5.0], [40.0, 8.0], [30.0, 45.0], [8.0, 35.0], [50.0, 30.0]])
    tag = np.array([24.0, 22.0])
    for sigma in (0.1, 0.5, 1.0):
        # The bound assumes Gaussian LOS noise: the ideal model's. (The realistic model's LOS
        # multipath tail is measured against the bound by gcs positioning.)
        model = UwbErrorModel.ideal(los_sigma_m=sigma)
        mc = monte_carlo_fix(
            open_floor, anchors, tag, model, Selection.ALL_LOS, np.random.default_rng(3), 4000
        )
        bound = crlb(anchors, tag, sigma)
        assert mc.rmse == pytest.approx(bound, rel=0.10), (sigma, mc.rmse, bound)


def test_batch_solver_agrees_with_scipy():
    rng = np.random.default_rng(4)
    b, n = 300, 6
    anchors = rng.uniform(0, 30, size=(b, n, 2))
    tags = rng.uniform(5, 25, size=(b, 2))
    d = np.linalg.norm(anchors - tags[:, None], axis=-1) + rng.normal(0, 0.2, (b, n))
    d[:, 0] += rng.exponential(2.0, b)
    used = np.ones((b, n), bool)
    batch = locate_batch(anchors, d, used, 0.2)
    single = [locate(anchors[i], d[i], used[i], 0.2) for i in range(b)]
    pos = np.array([f.position for f in single])
    agree = np.abs(pos - batch.position).max(axis=1) < 1e-4
    # The rare disagreement is a different local minimum of the robust cost, not a bug.
    assert agree.mean() > 0.98
    same_set = np.array([(f.used == batch.used[i]).all() for i, f in enumerate(single)])
    assert same_set.mean() > 0.98


def test_selection_uses_the_hint_not_the_truth():
    d = np.array([3.0, 1.0, 2.0, np.nan, 5.0, 4.0])
    hint = np.array([False, True, False, False, False, False])
    used, los = select_anchors(d, hint, Selection.NEAREST3)
    np.testing.assert_array_equal(used, [True, False, True, False, False, True])
    assert los == 4
    used, _ = select_anchors(d, hint, Selection.ALL_LOS)
    np.testing.assert_array_equal(used, [True, False, True, False, True, True])
    used, _ = select_anchors(d, hint, Selection.ALL)
    np.testing.assert_array_equal(used, np.isfinite(d))
    # Too few LOS anchors: the nearest other ranges fill up to three.
    used, los = select_anchors(d, np.array([True, True, False, False, True, True]), "nearest3")
    assert los == 1
    np.testing.assert_array_equal(used, [True, True, True, False, False, False])
    # A map prior can veto an anchor the hint passed.
    prior = np.array([False, True, True, True, True, True])
    used, _ = select_anchors(d, hint, Selection.NEAREST3, los_prior=prior)
    assert not used[0]


def test_too_few_ranges_and_bad_input():
    fix = locate(ANCHORS, np.array([1.0, np.nan, 2.0, np.nan, np.nan]), np.ones(5, bool), 0.1)
    assert not fix.ok and np.isnan(fix.position).all()
    with pytest.raises(ValueError, match="disagree"):
        locate(ANCHORS, np.ones(3), np.ones(3, bool), 0.1)
    with pytest.raises(ValueError, match="sigma"):
        locate(ANCHORS, np.ones(5), np.ones(5, bool), 0.0)
    with pytest.raises(ValueError, match="ranges"):
        locate_batch(ANCHORS, np.ones(5), np.ones(5, bool), 0.1)


def test_floor_map_counts_cells_without_a_fix(open_floor):
    from gcs.positioning.experiment import floor_map

    # Three stations in one corner: far cells are out of range and cannot be located.
    anchors = np.array([[2.0, 2.0], [8.0, 2.0], [2.0, 8.0]])
    model = UwbErrorModel(los_sigma_m=0.2, max_range_m=30.0)
    rmse, bound, extent = floor_map(open_floor, anchors, model, np.random.default_rng(0), 5.0, 4)
    assert rmse.shape == bound.shape == (12, 12)
    assert extent == (0.0, 60.0, 0.0, 60.0)
    assert np.isinf(rmse[-1, -1]) and np.isfinite(rmse[1, 1])
    near = np.isfinite(rmse)
    assert np.all(rmse[near] < 10 * bound[near] + 1.0)


def test_the_baseline_is_ordinary_least_squares_on_every_perimeter_range(paper):
    """The common method: every range, no down-weighting, no rejection — scipy's plain LS."""
    from gcs.positioning.anchors import perimeter_anchors
    from sim_vehicle.uwb_model import link_geometry

    anchors = perimeter_anchors(paper)
    tag = np.array([55.0, 48.0])
    model = UwbErrorModel(  # the paper's premise: an ideal receiver ranging the whole floor
        los_sigma_m=0.4, max_range_m=99.0, sensitivity_dbm=-np.inf, decode_sensitivity_dbm=-np.inf
    )
    meas = model.sample(link_geometry(paper, anchors, tag), np.random.default_rng(8), (200,))
    assert meas.valid.all() and meas.nlos.sum(axis=1).min() == 7
    used, los_count = select_anchors(meas.dis_m, meas.nlos_hint, Selection.ALL)
    assert used.all()
    plain = locate_batch(anchors, meas.dis_m, used, 0.4, los_count=los_count, robust=False)
    assert plain.used.all()
    for i in range(len(meas.dis_m)):
        d = meas.dis_m[i]
        ref = least_squares(
            lambda p, d=d: np.linalg.norm(anchors - p, axis=1) - d,
            tag,
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
        )
        np.testing.assert_allclose(plain.position[i], ref.x, atol=1e-4)
        assert locate(anchors, d, used[i], 0.4, robust=False).position == pytest.approx(
            ref.x, abs=1e-4
        )
    # The robust fit on the same ranges drops anchors and lands elsewhere.
    robust = locate_batch(anchors, meas.dis_m, used, 0.4)
    assert robust.used.sum(axis=1).mean() < 7
    assert np.abs(robust.position - plain.position).max() > 1.0


def test_plain_least_squares_on_los_ranges_is_efficient(open_floor):
    anchors = np.array([[5.0, 5.0], [40.0, 8.0], [30.0, 45.0], [8.0, 35.0], [50.0, 30.0]])
    tag = np.array([24.0, 22.0])
    model = UwbErrorModel(los_sigma_m=0.5)
    mc = monte_carlo_fix(
        open_floor, anchors, tag, model, Selection.ALL, np.random.default_rng(9), 4000, robust=False
    )
    assert mc.rmse == pytest.approx(crlb(anchors, tag, 0.5), rel=0.10)


def test_nearest_good_triple_skips_collinear_and_non_enclosing_triples():
    from gcs.positioning.bounds import hdop
    from gcs.positioning.fix import nearest_good_triple

    tag = np.array([10.0, 10.0])
    # The three nearest lie on a line through the tag; the others are off it.
    anchors = np.array([[12.0, 10.0], [14.0, 10.0], [16.0, 10.0], [10.0, 17.0], [3.0, 3.0]])
    d = np.linalg.norm(anchors - tag, axis=1)[None]
    hint = np.zeros_like(d, dtype=bool)
    raw, _ = select_anchors(d, hint, Selection.NEAREST3)
    np.testing.assert_array_equal(raw[0], [True, True, True, False, False])
    assert np.isinf(hdop(anchors[raw[0]], tag))
    good, los = nearest_good_triple(anchors, d, hint, tag[None])
    assert los[0] == 5
    # Ranks follow range here; by farthest member then rank sum, the first triple that is
    # well conditioned and encloses the tag is (0, 3, 4).
    np.testing.assert_array_equal(good[0], [True, False, False, True, True])
    assert hdop(anchors[good[0]], tag) <= 2.0
    # An NLOS-hinted anchor is never chosen; with < 3 LOS it falls back to the nearest three.
    hint[0, 3] = True
    good, _ = nearest_good_triple(anchors, d, hint, tag[None])
    assert not good[0, 3] and good[0, 4] and hdop(anchors[good[0]], tag) <= 2.0
    hint[0, :3] = True
    good, _ = nearest_good_triple(anchors, d, hint, tag[None])
    np.testing.assert_array_equal(good, select_anchors(d, hint, Selection.NEAREST3)[0])


def test_an_enclosing_triple_avoids_the_flip_ambiguity(paper):
    """Stations landed by ``gcs simulate`` round the paper's tag: the three nearest leave it
    outside their triangle, and noisy circles then often meet at the mirror point."""
    from gcs.positioning.fix import nearest_good_triple
    from sim_vehicle.uwb_model import link_geometry

    anchors = np.array(
        [[54.25, 45.25], [49.25, 48.25], [49.25, 51.25], [58.25, 41.25], [61.25, 41.25],
         [66.25, 48.25]]
    )  # fmt: skip
    tag = np.array([55.0, 48.0])
    model = UwbErrorModel.ideal(los_sigma_m=0.6)  # the flip ambiguity alone, not wrong hints
    meas = model.sample(link_geometry(paper, anchors, tag), np.random.default_rng(10), (3000,))
    every = locate_batch(anchors, meas.dis_m, np.ones((3000, 6), bool), 0.6)
    raw, _ = select_anchors(meas.dis_m, meas.nlos_hint, Selection.NEAREST3)
    good, _ = nearest_good_triple(anchors, meas.dis_m, meas.nlos_hint, every.position)
    assert (raw != good).any(axis=1).mean() > 0.5

    def rmse(used: np.ndarray) -> float:
        fix = locate_batch(anchors, meas.dis_m, used, 0.6)
        return float(np.sqrt(np.mean(np.sum((fix.position - tag) ** 2, axis=1))))

    assert rmse(good) < 0.5 * rmse(raw)
    bound = np.sqrt(np.mean(crlb(anchors, tag, 0.6, good) ** 2))
    assert rmse(good) < 1.25 * bound
