"""Metrics against the official AV2 API's golden vectors; the constant-velocity baseline."""

from __future__ import annotations

import json

import numpy as np

from hgcrn_jax import metrics
from hgcrn_jax.evaluation import constant_velocity


def test_golden_vectors_from_the_official_api(metric_vectors_path):
    cases = json.loads(metric_vectors_path.read_text())["cases"]
    assert len(cases) == 22
    for c in cases:
        f = np.array(c["forecasted_trajectories"])
        gt = np.array(c["gt_trajectory"])
        p = np.array(c["probabilities"])
        m = metrics.per_mode(f, gt, p)
        for k in ("ade", "fde", "brier_fde"):
            np.testing.assert_allclose(m[k], c[k], atol=1e-6, err_msg=f"{c['name']} {k}")
        # the stored inputs are rounded to 1e-6; where the official FDE lies within that of
        # the 2 m threshold (one mode of edge_fde_exactly_2m: 2.0000001) the miss flag
        # depends on digits the file does not hold, so it is compared only elsewhere
        clear = np.abs(np.array(c["fde"]) - metrics.MISS_THRESHOLD) > 1e-6
        np.testing.assert_array_equal(m["is_missed"][clear], np.array(c["is_missed"])[clear])
        a = metrics.per_agent(f, gt, p)
        assert int(a["best_mode"]) == c["best_mode_by_fde"], c["name"]
        np.testing.assert_allclose(a["min_ade"], c["min_ade_of_best_fde_mode"], atol=1e-6)
        np.testing.assert_allclose(a["min_fde"], c["min_fde"], atol=1e-6)
        assert bool(a["miss"]) == c["miss_of_best_mode"], c["name"]
        np.testing.assert_allclose(a["brier_min_fde"], c["brier_min_fde"], atol=1e-6)
    names = {c["name"] for c in cases}
    assert {"edge_fde_exactly_2m", "edge_tie_first_index"} <= names


def test_constant_velocity_is_exact_on_a_straight_line():
    v = np.array([3.0, -1.0])
    state = np.zeros((1, 1, 6))
    state[0, 0, :2] = [5.0, 2.0]
    state[0, 0, 2:4] = v
    data = {"agent_state": state[:, None].repeat(10, 1)}
    pred = constant_velocity(data, 60)
    truth = np.array([5.0, 2.0]) + 0.1 * np.arange(1, 61)[:, None] * v
    s = metrics.summarize(pred[:, 0, None], np.ones((1, 1)), truth[None])
    assert s["minADE@1"] < 1e-9 and s["minFDE@1"] < 1e-9 and s["MR@1"] == 0.0
    six = metrics.summarize(np.repeat(pred[:, 0, None], 6, 1), np.full((1, 6), 1 / 6), truth[None])
    assert six["minFDE@6"] < 1e-9 and six["MR@6"] == 0.0
    np.testing.assert_allclose(six["brier-minFDE@6"], (5 / 6) ** 2)  # six modes, p = 1/6


def test_fitted_temperature_sharpens_well_ranked_scores():
    from hgcrn_jax.evaluation import fit_temperature, softmax

    rng = np.random.default_rng(0)
    S, A, K, F = 40, 2, 6, 60
    gt = rng.normal(size=(S, A, F, 2))
    offsets = rng.uniform(1, 10, size=(S, A, K))
    forecasts = gt[:, :, None] + offsets[..., None, None]
    k_star = offsets.argmin(-1)
    scores = rng.normal(0, 0.05, size=(S, A, K))
    np.put_along_axis(scores, k_star[..., None], 0.2, axis=-1)  # ranked right, small margin
    data = {
        "agent_mask": np.ones((S, A), bool),
        "agent_valid": np.ones((S, 10, A), bool),
        "target_valid": np.ones((S, A, F), bool),
        "agent_scored": np.ones((S, A), bool),
        "target": gt,
    }
    t = fit_temperature(data, forecasts, scores)
    assert t < 0.5

    def brier(temp):
        p = softmax(scores / temp)
        return np.mean((1 - np.take_along_axis(p, k_star[..., None], -1)) ** 2)

    assert brier(t) < 0.5 * brier(1.0)
