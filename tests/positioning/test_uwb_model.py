"""The UWB range error model: chords and detours, material delay, RSSI hint, limits, shapes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely

from sim_vehicle.uwb_model import (
    NLOS_HINT_DB,
    NLOS_MIN_GAP_DB,
    RangeMeasurements,
    UwbErrorModel,
    link_geometry,
)
from sim_vehicle.world import ScenarioSpec, World, load_world
from uwb_driver.frame import NodeFrame, RangeNode, Role
from uwb_driver.protocols.nlink import NlinkDecoder, encode_nodeframe3

IDEAL = -math.inf  # sensitivity of an ideal receiver: every direct path is detected


def make_world(obstacles: list[dict], area=None) -> World:
    spec = ScenarioSpec.model_validate(
        {
            "name": "test",
            "area": area or [[0, 0], [60, 0], [60, 60], [0, 60]],
            "obstacles": obstacles,
            "start_box": {"min": [0, 0], "max": [6, 6]},
            "uavs": 3,
        }
    )
    return World(spec, "test floor")


@pytest.fixture(scope="module")
def paper():
    return load_world("paper")


@pytest.fixture(scope="module")
def block():
    """One 10 m × 20 m block in the middle of an open 60 m floor."""
    return make_world([{"rect": [20, 20, 30, 40]}])


def test_chords_are_the_lengths_shapely_measures(paper):
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 70, (3000, 2)), rng.uniform(0, 70, (3000, 2))
    links = link_geometry(paper, a, b)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    expected = np.stack([shapely.length(shapely.intersection(lines, o)) for o in paper.obstacles])
    np.testing.assert_allclose(links.chord_m[:, :-1], expected.T, atol=1e-9)
    assert np.all(links.chord_m[:, -1] < 1e-9)  # nothing leaves the square floor
    np.testing.assert_array_equal(links.nlos, links.material_m > 0)
    # A non-convex floor and an L-shaped obstacle: triangulated pieces, and the outside counts.
    lshape = make_world(
        [{"polygon": [[12, 2], [20, 2], [20, 8], [18, 8], [18, 4], [12, 4]]}],
        area=[[0, 0], [30, 0], [30, 10], [10, 10], [10, 30], [0, 30]],
    )
    a, b = rng.uniform(0, 30, (3000, 2)), rng.uniform(0, 30, (3000, 2))
    links = link_geometry(lshape, a, b)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    np.testing.assert_allclose(
        links.chord_m[:, 0],
        shapely.length(shapely.intersection(lines, lshape.obstacles[0])),
        atol=1e-9,
    )
    outside = shapely.length(lines) - shapely.length(shapely.intersection(lines, lshape.area))
    np.testing.assert_allclose(links.chord_m[:, 1], outside, atol=1e-9)


def test_detour_is_the_shortest_way_around(block):
    a = np.array([[10.0, 30.0], [10.0, 30.0], [25.0, 10.0]])
    b = np.array([[40.0, 30.0], [40.0, 45.0], [25.0, 50.0]])
    links = link_geometry(block, a, b)
    over_the_top = 2 * math.hypot(10, 10) + 10  # (10,30)→(20,40)→(30,40)→(40,30)
    via_corner = math.hypot(10, 10) + math.hypot(20, 5)  # (10,30)→(20,40)→(40,45)
    around_side = 2 * math.hypot(5, 10) + 20  # (25,10)→(20,20)→(20,40)→(25,50)
    np.testing.assert_allclose(links.detour_m, [over_the_top, via_corner, around_side], atol=5e-3)
    los = link_geometry(block, np.array([5.0, 5.0]), np.array([50.0, 10.0]))
    assert not los.nlos and los.detour_m == pytest.approx(los.distance_m)


def test_no_bias_in_ideal_los_and_the_bias_grows_with_the_chord_through_the_block(block):
    # The ideal model (no LOS multipath, no range-dependent σ): the material's delay alone.
    model = UwbErrorModel.ideal(los_sigma_m=0.0, sensitivity_dbm=IDEAL)
    # Horizontal links through the block, entering at x = 20: chords from 0.5 m to 10 m.
    chord = np.array([0.5, 1.0, 2.0, 4.0, 7.0, 10.0])
    a = np.column_stack([np.full(6, 5.0), np.full(6, 30.0)])
    b = np.column_stack([20.0 + chord + np.where(chord < 10, 0.0, 5.0), np.full(6, 30.0)])
    links = link_geometry(block, a, b)
    np.testing.assert_allclose(links.material_m, chord, atol=1e-9)
    r = model.sample(links, np.random.default_rng(1), (20_000,))
    bias = r.dis_m - links.distance_m
    assert np.all(bias >= chord * (math.sqrt(model.permittivity_min) - 1.0))
    mean = bias.mean(axis=0)
    assert np.all(np.diff(mean) > 0)
    np.testing.assert_allclose(mean, model.mean_bias_m(links), rtol=0.02)
    slope, intercept = np.polyfit(chord, mean, 1)
    assert slope == pytest.approx(model.mean_delay_factor, rel=0.03)
    assert intercept == pytest.approx(model.detection_bias_mean_m, abs=0.05)
    # E[√εr − 1] for εr ~ U(5, 9), in closed form and by sampling.
    eps = np.random.default_rng(2).uniform(5, 9, 200_000)
    assert model.mean_delay_factor == pytest.approx(np.mean(np.sqrt(eps) - 1), rel=1e-3)
    # LOS links next to the block: exactly the true distance.
    los = link_geometry(
        block, np.array([[5.0, 10.0], [5.0, 50.0]]), np.array([[40.0, 10.0], [40.0, 50.0]])
    )
    r = model.sample(los, np.random.default_rng(3), (1000,))
    assert not r.nlos.any()
    np.testing.assert_array_equal(r.dis_m, np.broadcast_to(los.distance_m, (1000, 2)))


def test_a_real_receiver_loses_the_direct_path_through_a_block_and_ranges_around_it(block):
    model = UwbErrorModel(los_sigma_m=0.0, range_sigma_per_m=0.0)  # sensitivity −106 dBm
    thick = link_geometry(block, np.array([10.0, 30.0]), np.array([40.0, 30.0]))
    assert model.penetration_loss_db(thick)[()] > 1000
    assert not model.direct_path_detectable(thick)
    assert dataclasses.replace(model, sensitivity_dbm=IDEAL).direct_path_detectable(thick)
    # 10 cm of concrete 4 m away fits in the margin: the range goes through, delayed.
    partition = make_world([{"rect": [10, 0, 10.1, 60]}])
    thin = link_geometry(partition, np.array([8.0, 5.0]), np.array([12.0, 5.0]))
    assert thin.material_m == pytest.approx(0.1) and model.direct_path_detectable(thin)
    r = model.sample(thin, np.random.default_rng(4), (20_000,))
    assert (r.dis_m - 4.0).mean() == pytest.approx(model.mean_bias_m(thin), rel=0.03)
    r = model.sample(thick, np.random.default_rng(4), (40_000,))
    excess = thick.detour_m - thick.distance_m
    assert r.valid.mean() > 0.999  # rarely, shadowing takes the level below −106 dBm
    bias = (r.dis_m - thick.distance_m)[r.valid]
    assert np.all(bias >= excess - 1e-9)
    assert bias.mean() == pytest.approx(excess + model.detour_bias_mean_m, rel=0.02)
    # 0.2 m of ITU-R P.2040 concrete at 6.49 GHz: about 30 dB (143 dB/m plus two interfaces).
    wall = link_geometry(make_world([{"rect": [10, 0, 10.2, 60]}]), np.array([5.0, 5]), [15.0, 5])
    assert model.penetration_loss_db(wall)[()] == pytest.approx(0.2 * 143 + 1.44, abs=0.5)


def test_no_way_around_means_no_range():
    closed_room = make_world(
        [
            {"rect": [20, 20, 40, 21]},
            {"rect": [20, 39, 40, 40]},
            {"rect": [20, 21, 21, 39]},
            {"rect": [39, 21, 40, 39]},
        ]
    )
    links = link_geometry(closed_room, np.array([[10.0, 10.0], [25.0, 25.0]]), [30.0, 30.0])
    assert np.isinf(links.detour_m[0]) and links.detour_m[1] == pytest.approx(links.distance_m[1])
    r = UwbErrorModel().sample(links, np.random.default_rng(5), (10,))
    assert not r.valid[:, 0].any() and r.valid[:, 1].all()
    premise = UwbErrorModel(sensitivity_dbm=IDEAL).sample(links, np.random.default_rng(5), (10,))
    assert premise.valid.all()  # an ideal receiver hears through the wall


def test_ideal_rssi_hint_separates_los_from_nlos_even_in_nlinks_half_db_steps(paper):
    model = UwbErrorModel.ideal()
    rng = np.random.default_rng(3)
    a = rng.uniform(0.5, 69.5, size=(4000, 2))
    b = rng.uniform(0.5, 69.5, size=(4000, 2))
    r = model.measure(paper, a, b, rng)
    ok = r.valid
    gap = r.rx_rssi_dbm - r.fp_rssi_dbm
    assert np.all(gap[ok & r.nlos] > NLOS_MIN_GAP_DB)
    assert np.all(gap[ok & ~r.nlos] <= NLOS_HINT_DB - 0.5)
    np.testing.assert_array_equal(r.nlos_hint[ok], r.nlos[ok])
    # DW1000 levels: about −63 dBm at 1 m, −83 dBm at 10 m in LOS (free-space, channel 5).
    p = model.mean_rx_power_dbm(np.array([1.0, 10.0, 40.0]), np.zeros(3))
    np.testing.assert_allclose(p, [-63.0, -83.0, -95.0], atol=0.3)
    assert np.all((r.rx_rssi_dbm[ok] < -55) & (r.rx_rssi_dbm[ok] > -140))
    assert np.all(r.fp_rssi_dbm[ok] <= r.rx_rssi_dbm[ok])
    # Through the wire: NLink bytes hold −2·dBm, and the hint survives the rounding.
    wire = ok & (r.fp_rssi_dbm > -127.0)  # the byte saturates at −127.5 dBm
    idx = np.flatnonzero(wire)[:400]
    nodes = tuple(
        RangeNode(k % 250, Role.ANCHOR, float(r.dis_m[i]), float(r.fp_rssi_dbm[i]),
                  float(r.rx_rssi_dbm[i]))
        for k, i in enumerate(idx)
    )  # fmt: skip
    decoder = NlinkDecoder()
    decoded = []
    for start in range(0, len(nodes), 40):
        frame = NodeFrame(
            "nlink", "nodeframe3", Role.TAG, 200, nodes[start : start + 40], 0, 0, 5.0
        )
        decoded += [n for f in decoder.feed(encode_nodeframe3(frame), rx_time=0.0) for n in f.nodes]
    assert not decoder.errors and len(decoded) == len(idx)
    wire_hint = np.array([n.rx_rssi_dbm - n.fp_rssi_dbm > NLOS_HINT_DB for n in decoded])
    np.testing.assert_array_equal(wire_hint, r.nlos[idx])
    assert r.nlos[idx].any() and (~r.nlos[idx]).any()


def test_no_range_beyond_max_range(paper):
    model = UwbErrorModel(max_range_m=20.0)
    a = np.array([[1.0, 50.0]])
    b = np.array([[19.9, 50.0], [1.0, 49.0], [1.0, 50.0 - 20.1], [40.0, 50.0]])
    r = model.measure(paper, np.broadcast_to(a, b.shape), b, np.random.default_rng(4))
    np.testing.assert_array_equal(r.valid, [True, True, False, False])
    assert np.isnan(r.rx_rssi_dbm[2]) and np.isnan(r.fp_rssi_dbm[3])


def test_dropouts_happen_at_the_configured_rate(paper):
    model = UwbErrorModel(dropout_probability=0.3)
    a = np.tile([[5.0, 50.0]], (20_000, 1))
    r = model.measure(paper, a, np.array([10.0, 50.0]), np.random.default_rng(5))
    assert (~r.valid).mean() == pytest.approx(0.3, abs=0.015)


def test_vectorised_over_any_leading_shape_and_broadcasts(paper):
    model = UwbErrorModel()
    anchors = np.array([[5.0, 60.0], [20.0, 50.0], [60.0, 40.0]])  # (3, 2)
    tags = np.random.default_rng(6).uniform(1, 69, size=(7, 1, 2))  # (7, 1, 2)
    r = model.measure(paper, anchors[None], tags, np.random.default_rng(7))
    assert isinstance(r, RangeMeasurements)
    for field in dataclasses.fields(r):
        assert getattr(r, field.name).shape == (7, 3)
    assert r.nlos.dtype == bool
    links = link_geometry(paper, anchors[None], tags)
    trials = model.sample(links, np.random.default_rng(7), (5, 2))
    assert trials.dis_m.shape == (5, 2, 7, 3)
    assert links[2:4, 1].shape == (2,) and links[2:4, 1].chord_m.shape == (2, 14)
    # 3-D points: the chord is the floor-plane share of the 3-D length.
    up = link_geometry(paper, np.array([10.0, 42.0, 0.1]), np.array([40.0, 42.0, 1.3]))
    flat = link_geometry(paper, np.array([10.0, 42.0]), np.array([40.0, 42.0]))
    assert up.material_m == pytest.approx(flat.material_m * up.distance_m / flat.distance_m)
    empty = model.measure(paper, np.zeros((0, 2)), np.zeros((0, 2)), np.random.default_rng(0))
    assert empty.dis_m.shape == (0,)


def test_seeded_generator_reproduces_measurements(paper):
    model = UwbErrorModel()
    a, b = np.array([[5.0, 60.0], [30.0, 30.0]]), np.array([55.0, 48.0])
    r1 = model.measure(paper, a, b, np.random.default_rng(42))
    r2 = model.sample(link_geometry(paper, a, b), np.random.default_rng(42))
    np.testing.assert_array_equal(r1.dis_m, r2.dis_m)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"los_sigma_m": -1.0},
        {"dropout_probability": 1.5},
        {"max_range_m": float("nan")},
        {"permittivity_max": 2.0},
        {"sensitivity_dbm": float("nan")},
    ],
)
def test_bad_parameters_are_named(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        UwbErrorModel(**kwargs)


def test_bad_points_are_rejected(paper):
    model = UwbErrorModel()
    with pytest.raises(ValueError, match="finite"):
        model.measure(
            paper, np.array([[np.nan, 1.0]]), np.array([1.0, 1.0]), np.random.default_rng()
        )
    with pytest.raises(ValueError, match="shape"):
        model.measure(paper, np.zeros((2, 4)), np.zeros((2, 4)), np.random.default_rng())


def _hint_errors(r: RangeMeasurements) -> tuple[float, float]:
    """(LOS links hinted NLOS, NLOS links hinted LOS) as shares of the measured links."""
    ok = r.valid
    return (
        float((r.nlos_hint & ~r.nlos & ok).sum() / (~r.nlos & ok).sum()),
        float((~r.nlos_hint & r.nlos & ok).sum() / (r.nlos & ok).sum()),
    )


def test_realistic_hint_is_wrong_both_ways_at_a_reported_rate(paper):
    # Maranò et al. 2010 and APS006 Part 3: 5–15 % of links misclassified on measured data.
    rng = np.random.default_rng(11)
    a = rng.uniform(0.5, 69.5, size=(20_000, 2))
    b = rng.uniform(0.5, 69.5, size=(20_000, 2))
    r = UwbErrorModel().measure(paper, a, b, rng)
    los_as_nlos, nlos_as_los = _hint_errors(r)
    assert 0.03 < los_as_nlos < 0.15 and 0.03 < nlos_as_los < 0.15
    ok = r.valid
    gap = (r.rx_rssi_dbm - r.fp_rssi_dbm)[ok]
    # The gaps overlap: LOS above 6 dB and NLOS below it, both present; NLink's 0.5 dB steps.
    assert (gap[~r.nlos[ok]] > NLOS_HINT_DB).any() and (gap[r.nlos[ok]] <= NLOS_HINT_DB).any()
    np.testing.assert_allclose(r.rx_rssi_dbm[ok] * 2, np.round(r.rx_rssi_dbm[ok] * 2))
    # The ideal model on the same links: never wrong.
    ideal = UwbErrorModel.ideal().measure(paper, a, b, np.random.default_rng(11))
    assert _hint_errors(ideal) == (0.0, 0.0)


def test_thin_drywall_reads_los_more_often_than_concrete_and_delays_less():
    walls = {
        m: make_world([{"rect": [10, 0, 10.2, 60], "material": m}]) for m in ("drywall", "concrete")
    }
    a, b = np.array([8.0, 30.0]), np.array([12.0, 30.0])  # 4 m: both direct paths detected
    model = UwbErrorModel()
    out = {}
    for m, world in walls.items():
        links = link_geometry(world, a, b)
        r = model.sample(links, np.random.default_rng(12), (20_000,))
        assert r.nlos.all() and r.valid.all()
        out[m] = (float((~r.nlos_hint).mean()), float(np.mean(r.dis_m - 4.0)))
        assert out[m][1] == pytest.approx(model.mean_bias_m(links), rel=0.05)
    assert out["drywall"][0] > 2 * out["concrete"][0]  # thin material: small first-path loss
    assert out["drywall"][1] < 0.6 * out["concrete"][1]
    # ITU-R P.2040-2: 0.2 m of plasterboard ≈ 10 dB, of concrete ≈ 30 dB.
    loss = {m: model.penetration_loss_db(link_geometry(w, a, b))[()] for m, w in walls.items()}
    assert loss["drywall"] == pytest.approx(0.2 * 48.8 + 0.54, abs=0.2)
    assert loss["concrete"] == pytest.approx(0.2 * 142.6 + 1.45, abs=0.2)


def test_metal_is_opaque_even_to_an_ideal_receiver():
    world = make_world([{"rect": [20, 20, 30, 40], "material": "metal"}])
    links = link_geometry(world, np.array([10.0, 30.0]), np.array([40.0, 30.0]))
    model = UwbErrorModel(sensitivity_dbm=IDEAL)
    assert not model.direct_path_detectable(links)
    r = model.sample(links, np.random.default_rng(13), (2000,))
    assert np.all(r.dis_m - links.distance_m > links.detour_m - links.distance_m - 0.5)


def test_realistic_los_has_a_small_positive_bias_and_a_sigma_growing_with_range(paper):
    model = UwbErrorModel(los_sigma_m=0.05)
    a = np.array([[2.0, 50.0], [2.0, 50.0]])
    b = np.array([[5.0, 50.0], [38.0, 50.0]])  # LOS along y = 50, 3 m and 36 m
    links = link_geometry(paper, a, b)
    assert not links.nlos.any()
    r = model.sample(links, np.random.default_rng(14), (40_000,))
    err = r.dis_m - links.distance_m
    expected = model.los_bias_mean_m + model.multipath_probability * model.multipath_bias_mean_m
    np.testing.assert_allclose(err.mean(axis=0), expected, atol=0.005)
    assert np.all(err.mean(axis=0) > 0)
    near, far = err.std(axis=0)
    assert far > near
    ideal = UwbErrorModel.ideal(los_sigma_m=0.05).sample(
        links, np.random.default_rng(14), (40_000,)
    )
    np.testing.assert_allclose((ideal.dis_m - links.distance_m).mean(axis=0), 0.0, atol=0.002)


def test_links_below_the_decoding_sensitivity_drop_out(block):
    # Behind two blocks' worth of material the total level falls below −106 dBm at long range.
    far = link_geometry(block, np.array([5.0, 30.0]), np.array([45.0, 30.0]))
    model = UwbErrorModel(shadowing_sigma_db=0.0, obstacle_loss_db=40.0)
    assert model.mean_rx_power_dbm(far.distance_m, 1.0) < model.decode_sensitivity_dbm
    assert not model.sample(far, np.random.default_rng(15), (100,)).valid.any()
    ideal = UwbErrorModel.ideal(shadowing_sigma_db=0.0, obstacle_loss_db=40.0)
    assert ideal.sample(far, np.random.default_rng(15), (100,)).valid.all()


def test_ideal_switch_from_scenario_and_override():
    spec = {
        "name": "t",
        "area": [[0, 0], [20, 0], [20, 20], [0, 20]],
        "start_box": {"min": [0, 0], "max": [5, 5]},
        "uavs": 3,
    }
    plain = World(ScenarioSpec.model_validate(spec))
    ideal = World(ScenarioSpec.model_validate({**spec, "uwb": {"ideal": True, "max_range_m": 30}}))
    assert not UwbErrorModel.for_world(plain).is_ideal
    assert UwbErrorModel.for_world(ideal).is_ideal
    assert UwbErrorModel.for_world(ideal).max_range_m == 30
    assert UwbErrorModel.for_world(plain, ideal=True).is_ideal
    assert not UwbErrorModel.for_world(ideal, ideal=False).is_ideal


def test_bad_material_names_the_obstacle_and_the_allowed_names(tmp_path):
    import yaml

    from sim_vehicle.world import ScenarioError

    spec = {
        "name": "t",
        "area": [[0, 0], [20, 0], [20, 20], [0, 20]],
        "start_box": {"min": [0, 0], "max": [5, 5]},
        "uavs": 3,
        "obstacles": [{"name": "pillar", "rect": [10, 10, 11, 11], "material": "cheese"}],
    }
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(spec))
    with pytest.raises(
        ScenarioError,
        match=r"obstacles.0.*obstacle 'pillar': unknown material "
        r"'cheese': allowed are concrete, masonry, drywall, glass, wood, metal",
    ):
        load_world(path)
    path.write_text(yaml.safe_dump({**spec, "obstacles": [], "material": "tin"}))
    with pytest.raises(ScenarioError, match="scenario material: unknown material 'tin'"):
        load_world(path)
    path.write_text(
        yaml.safe_dump({**spec, "material": "Brick", "obstacles": [{"rect": [10, 10, 11, 11]}]})
    )
    assert load_world(path).obstacle_materials == ["masonry"]


def test_bundled_scenarios_carry_their_materials():
    highrise = load_world("highrise")
    names = [ob.name for ob in highrise.spec.obstacles]
    materials = dict(zip(names, highrise.obstacle_materials, strict=True))
    assert materials["core"] == "concrete" and highrise.exterior_material == "concrete"
    assert all(materials[n] == "drywall" for n in names if n.startswith(("wall-", "part-")))
    assert materials["cabinet-se"] == "metal" and materials["desk-sw"] == "wood"
    for name in ("paper", "small"):
        world = load_world(name)
        assert set(world.obstacle_materials) == {"concrete"}
    # A drywall partition of the highrise: its direct path is heard through it at office range.
    links = link_geometry(highrise, np.array([10.0, 4.0]), np.array([16.0, 4.0]))  # part-s-1
    assert links.nlos and UwbErrorModel().direct_path_detectable(links)
