"""The cooperative figures of ``gcs positioning``: the joint (network + tag) bound against a
finite-difference Fisher matrix, the model's own hints in the station ranges, and the JSON."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np

from gcs.positioning.network import network_crlb, tag_crlb
from gcs.positioning.network_sim import station_links, station_ranges
from sim_vehicle.uwb_model import UwbErrorModel
from tests.positioning.test_network import _numeric_jacobian
from tests.util import REPO_ROOT, module_command, subprocess_env


def test_cooperative_crlb_is_the_tag_block_of_the_inverse_joint_fisher_matrix():
    """Two tags, each ranging a different subset of the stations (the ``used`` mask a fix
    reports), stations with drift priors: the bound the experiment computes (``network_crlb``
    then ``tag_crlb`` with its joint covariance) is the tag's block of the inverse of the
    joint Fisher matrix of (tag, free stations), from a numerical Jacobian of all ranges."""
    x = np.array([[0, 0], [6, 0], [0, 6], [9, 7], [4, 11], [12, 2], [14, 12], [3, 16]], float)
    fixed = np.arange(len(x)) < 3
    free = np.flatnonzero(~fixed)
    i = np.array([0, 0, 1, 1, 2, 2, 3, 3, 4, 5, 3, 1, 4, 6, 2])
    j = np.array([3, 4, 3, 5, 3, 4, 4, 6, 6, 6, 5, 6, 7, 7, 7])
    sig = np.linspace(0.05, 0.3, len(i))
    prior_sigma = np.array([np.inf, np.inf, np.inf, 0.3, 0.8, 0.5, 1.2, 2.0])
    tags = np.array([[7.0, 5.0], [5.0, 9.0]])
    tag_sigma = np.linspace(0.2, 0.5, len(x))
    used = np.ones((2, len(x)), dtype=bool)
    used[0, [1, 6]] = False
    used[1, [0, 3, 5]] = False

    net = network_crlb(x, i, j, sig, fixed, prior_sigma)
    ours = tag_crlb(tags, x, tag_sigma, net.joint_covariance, used)
    prior_info = np.repeat(1.0 / prior_sigma[free] ** 2, 2)
    for m, tag in enumerate(tags):
        n = np.flatnonzero(used[m])

        def ranges(theta, n=n):
            p = x.copy()
            p[free] = theta[2:].reshape(-1, 2)
            return np.concatenate(
                [np.linalg.norm(p[i] - p[j], axis=1), np.linalg.norm(theta[:2] - p[n], axis=1)]
            )

        jac = _numeric_jacobian(ranges, np.concatenate([tag, x[free].reshape(-1)]))
        r_inv = np.diag(1.0 / np.concatenate([sig, tag_sigma[n]]) ** 2)
        joint = jac.T @ r_inv @ jac + np.diag(np.concatenate([[0.0, 0.0], prior_info]))
        np.testing.assert_allclose(ours[m], np.linalg.inv(joint)[:2, :2], rtol=1e-6)
        known = tag_crlb(tag, x, tag_sigma, None, used[m])[0]
        assert np.trace(ours[m]) > np.trace(known)  # uncertain anchors cost accuracy


def test_station_ranges_carry_the_models_own_hints_and_inject_only_on_request(
    paper, standin_paper_stations
):
    links = station_links(paper, standin_paper_stations, 40.0)
    realistic = UwbErrorModel.for_world(paper)
    rr = station_ranges(links, realistic, np.random.default_rng(1), samples=3)
    assert not rr.pair_flipped.any()
    assert 0.01 < rr.misclassified_fraction < 0.3  # the realistic hint is wrong, both ways
    hints = rr.hint_errors()
    assert hints["hint_los_as_nlos"] > 0 and hints["hint_nlos_as_los"] > 0
    ideal = UwbErrorModel.ideal(los_sigma_m=0.1)
    assert station_ranges(links, ideal, np.random.default_rng(1), 3).misclassified_fraction == 0
    injected = station_ranges(links, ideal, np.random.default_rng(1), 3, misclassified=0.2)
    assert abs(injected.misclassified_fraction - 0.2) < 0.06


COOP_KEYS = (
    "station_network_rmse_m",
    "station_network_crlb_m",
    "station_network_crlb_ratio",
    "station_chain_rmse_m",
    "station_hint_misclassified",
    "deployed_coop_rmse_m",
    "deployed_coop_crlb_m",
    "deployed_coop_crlb_ratio",
    "deployed_crlb_ratio",
)


def test_small_scenario_reports_the_cooperative_figures(tmp_path):
    out = tmp_path / "small.json"
    proc = subprocess.run(
        module_command("gcs", "positioning", "--scenario", "small", "--seed", "1",
                       "--trials", "60", "--sigmas", "0.3", "1.0", "--floor-resolution", "2",
                       "--floor-trials", "2", "--chain-trials", "5", "--network-trials", "2",
                       "--network-samples", "5", "--json", str(out)),
        cwd=REPO_ROOT, env=subprocess_env(), capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads(out.read_text())
    for row in report["rows"]:
        for key in COOP_KEYS:
            assert isinstance(row[key], float) and math.isfinite(row[key]), key
        assert row["deployed_coop_crlb_m"] >= row["deployed_coop_known_anchor_crlb_m"]
        assert row["station_landing_rmse_m"] > 0
    coop = report["cooperative"]
    assert coop["network_trials"] == 2 and coop["samples_per_pair"] == 5
    assert math.isfinite(coop["drift_prior_sigma_median_m"])
    assert "solved anchors" in proc.stdout
