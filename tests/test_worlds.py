"""The multi-agent track: worlds from per-agent modes joined by index, constant
velocity's one world, the world submission (read back as av2's ChallengeSubmission reads
it) and ``eval --task multi_world`` on a trained run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hgcrn_jax import eval as ev
from hgcrn_jax.submission import world_submission_table, write_submission
from hgcrn_jax.world_metrics import WORLD_COLUMNS
from hgcrn_jax.worlds import constant_velocity_world, index_joined, score_worlds


def test_index_joined_worlds_take_the_mean_of_their_actors_probabilities():
    rng = np.random.default_rng(1)
    traj = rng.normal(size=(2, 4, 6, 60, 2))
    probs = rng.dirichlet(np.ones(6), size=(2, 4))
    actors = np.array([[True, True, False, True], [False, False, False, False]])
    worlds, p = index_joined(traj, probs, actors)
    assert worlds is traj  # world k is every actor's mode k, as it is
    np.testing.assert_allclose(p[0], probs[0, [0, 1, 3]].mean(0))
    np.testing.assert_allclose(p[1], np.full(6, 1 / 6))  # no actor: uniform
    np.testing.assert_allclose(p.sum(-1), 1.0)


def _data(S=3, A=4, F=60):
    rng = np.random.default_rng(2)
    state = np.zeros((S, 10, A, 6), np.float32)
    state[:, -1, :, :2] = rng.uniform(-20, 20, (S, A, 2))
    state[:, -1, :, 2:4] = rng.uniform(-10, 10, (S, A, 2))
    mask = np.ones((S, A), bool)
    mask[0, 3] = False
    return {
        "agent_state": state,
        "agent_mask": mask,
        "agent_valid": np.repeat(mask[:, None], 10, 1),
        "agent_scored": np.ones((S, A), bool),
        "target": rng.normal(0, 30, (S, A, F, 2)).astype(np.float32),
        "target_valid": np.ones((S, A, F), bool),
        "scenario_id": np.array([f"s{i}" for i in range(S)]),
        "agent_track_id": np.array([[f"t{a}" for a in range(A)]] * S),
    }


def test_constant_velocity_is_one_world_scored_on_the_same_actors():
    data = _data()
    worlds, p = constant_velocity_world(data)
    assert worlds.shape[2] == 1 and (p == 1).all()
    res = score_worlds(data, worlds, p)
    assert res["actors"] == 11 and res["scenes"] == 3  # the masked-out slot is left out
    assert res["avgMinFDE@6"] == pytest.approx(res["avgMinFDE@1"])
    assert res["avgMinFDE@6"] == res["avgBrierMinFDE@6"]  # (1 - 1)^2 = 0


def test_the_world_submission_lines_up_every_tracks_worlds(tmp_path):
    """Read back as av2's ChallengeSubmission.from_parquet does (rows sorted by
    descending probability, grouped by scenario and track): each track's K trajectories
    come back in its scene's world order, and each scene's probabilities sum to 1."""
    rng = np.random.default_rng(3)
    S, A, K = 3, 4, 6
    worlds = rng.normal(size=(S, A, K, 60, 2))
    probs = rng.dirichlet(np.ones(K), size=S)
    actors = np.array([[1, 1, 0, 1], [1, 0, 0, 0], [1, 1, 1, 1]], bool)
    sids = np.array(["a", "b", "c"])
    tids = np.array([[f"{s}{t}" for t in range(A)] for s in sids])
    path = tmp_path / "worlds.parquet"
    write_submission(path, world_submission_table(sids, tids, worlds, probs, actors))
    df = pd.read_parquet(path).sort_values(by="probability", ascending=False)
    assert len(df) == actors.sum() * K
    for s, sid in enumerate(sids):
        order = np.argsort(-probs[s])
        scene = df[df.scenario_id == sid]
        for a in np.flatnonzero(actors[s]):
            rows = scene[scene.track_id == tids[s, a]]
            xy = np.stack(
                [np.stack(rows.predicted_trajectory_x), np.stack(rows.predicted_trajectory_y)], -1
            )
            np.testing.assert_allclose(xy, worlds[s, a, order])
            np.testing.assert_allclose(rows.probability.to_numpy(), probs[s, order])
        assert scene.groupby("track_id").probability.sum().to_numpy() == pytest.approx(1.0)


def test_eval_scores_the_multi_agent_track(trained_run, tiny_processed, tmp_path, capsys):
    out, sub = tmp_path / "m.json", tmp_path / "worlds.parquet"
    base = ["--run-dir", str(trained_run), "--data", str(tiny_processed / "val")]
    figs = ["--plot-dir", str(tmp_path / "fig"), "--max-plots", "2"]
    args = [*base, "--task", "multi_world", "--out", str(out), "--submission", str(sub), *figs]
    assert ev.main(args) == 0
    printed = capsys.readouterr().out
    assert all(c in printed for c in WORLD_COLUMNS) and "constant_velocity worlds" in printed
    res = json.loads(out.read_text())
    model, cv = res["worlds"]["model"], res["worlds"]["constant_velocity"]
    assert model["scenes"] == cv["scenes"] > 0 and model["actors"] == cv["actors"]
    assert model["avgMinFDE@6"] <= model["avgMinFDE@1"]  # the best of K worlds, or the likeliest
    assert len(res["figures"]) == 2 and all(Path(f).stat().st_size > 0 for f in res["figures"])
    K = 6
    df = pd.read_parquet(sub)
    assert len(df) == df.groupby(["scenario_id", "track_id"]).ngroups * K
    sums = df.groupby(["scenario_id", "track_id"]).probability.sum()
    assert sums.to_numpy() == pytest.approx(1.0)
    per_scene = df.groupby(["scenario_id", "track_id"]).probability.apply(tuple)
    for _, tracks in per_scene.groupby(level=0):
        assert len(set(tracks)) == 1  # every track of a scene: the same world probabilities
    # AV1 has no multi-agent track
    rc = ev.main([*base, "--task", "multi_world", "--submission", str(tmp_path / "x.h5")])
    err = capsys.readouterr().err
    assert rc == 2 and "no multi-agent track" in err and err.count("\n") == 1


def test_the_api_gives_the_worlds_of_a_raw_scene(av2_sample_dir):
    from hgcrn_jax.api import Forecaster

    fc = Forecaster.pretrained()
    probs, worlds = fc.forecast_worlds(av2_sample_dir)
    marginal = fc.forecast(av2_sample_dir)  # the focal and scored tracks, mode by mode
    assert probs.shape == (6,) and probs.sum() == pytest.approx(1.0)
    assert set(worlds) == set(marginal)
    for track, (traj, _) in marginal.items():
        np.testing.assert_array_equal(worlds[track], traj)  # world k: every track's mode k
    # a world's probability is the mean of its tracks' mode-k probabilities before the
    # single-agent ranking, which swaps two of them track by track
    from hgcrn_jax.graph.build import build_graph
    from hgcrn_jax.io.formats import read_any

    arrays, _ = build_graph(*read_any(av2_sample_dir), fc.cfg.graph)
    _, ranked = fc.predict_arrays(arrays)
    _, plain = fc.predict_arrays(arrays, top_mode="probability")
    ids = [str(t) for t in arrays["agent_track_id"]]
    rows = [ids.index(t) for t in marginal]
    np.testing.assert_allclose(probs, plain[rows].mean(0))
    np.testing.assert_allclose(np.sort(ranked[rows], -1), np.sort(plain[rows], -1))
