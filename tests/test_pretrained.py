"""The model that ships with the package (hgcrn_jax.pretrained): it loads and forecasts
right after install, with no training and no data of ours."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from scenes import lane, moving_agents, scenario

from hgcrn_jax import eval as ev
from hgcrn_jax import pretrained
from hgcrn_jax.api import Forecaster
from hgcrn_jax.errors import MissingFileError
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.scenario import LaneMap


@pytest.fixture(scope="module")
def shipped() -> Forecaster:
    return Forecaster.pretrained()


def test_the_standard_model_ships_and_loads(shipped):
    assert "standard" in pretrained.names()
    info = json.loads((pretrained.path() / "model.json").read_text())
    assert shipped.cfg.preset == "standard" and shipped.cfg.model.hidden == 64
    n = sum(np.size(v) for v in jax.tree.leaves(shipped.model.params))
    assert n == info["parameters"]
    # the temperature was fitted on val for these parameters, not left at the default of 1
    cal = json.loads((pretrained.path() / "calibration.json").read_text())
    assert cal["checkpoint_step"] == info["checkpoint"]["step"]
    assert shipped.model.temperature == cal["temperature"] != 1.0
    assert 0.1 < shipped.model.temperature < 10.0
    with pytest.raises(MissingFileError, match="no shipped model 'nope'"):
        pretrained.path("nope")


def test_the_standard_preset_is_the_shipped_models_recipe():
    """``make standard`` trains what was shipped: a default changed without pinning the
    standard preset to the shipped value fails here."""
    from hgcrn_jax.config import Config
    from hgcrn_jax.configs import preset

    shipped_cfg = json.loads((pretrained.path() / "config.json").read_text())
    assert Config.from_dict(shipped_cfg) == preset("standard")


def _long_road() -> LaneMap:
    """Two east-bound lanes side by side, 300 m long, in 100 m segments."""
    lanes = []
    for y, first in ((0.0, 1), (3.5, 11)):
        for i, x in enumerate((-100.0, 0.0, 100.0)):
            succ = (first + i + 1,) if i < 2 else ()
            pred = (first + i - 1,) if i else ()
            pts = [[x + d, y] for d in np.linspace(0.0, 100.0, 11)]
            lanes.append(lane(first + i, pts, succ=succ, pred=pred))
    return LaneMap({seg.id: seg for seg in lanes})


def test_the_shipped_model_follows_a_car_down_a_straight_road(shipped):
    # a car at 10 m/s east on a long straight road, a second one behind it in the other
    # lane: the truth is the constant-velocity future, which a forecaster must come close to
    pos = moving_agents([[-50, 0], [-70, 3.5]], [10.0, 9.0])
    scen = scenario(pos)
    arrays, _ = build_graph(scen, _long_road(), shipped.cfg.graph, source="straight road")
    traj, prob = shipped.predict_arrays(arrays)
    assert np.allclose(prob.sum(-1)[arrays["agent_mask"]], 1.0)
    truth = arrays["target"][0]  # (F, 2) scenario frame (+x: the car's heading)
    ends = traj[0, :, -1]  # (K, 2) the focal car's six endpoints
    assert (ends[:, 0] > 20.0).all() and (np.abs(ends[:, 1]) < 3.0).all()  # ahead, on its road
    assert np.linalg.norm(ends - truth[-1], axis=-1).min() < 4.0  # the truth drives 60 m
    # (where the top mode ends is the behaviour suite's check: experiments/behaviour.py)


def test_eval_without_a_checkpoint_uses_the_shipped_model(
    av2_sample_dir, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    assert ev.main(["--data", str(av2_sample_dir)]) == 0
    err = capsys.readouterr().err
    assert "the shipped 'standard' model" in err
    res = json.loads(
        (tmp_path / "runs" / "pretrained-standard" / f"eval_{av2_sample_dir.name}.json").read_text()
    )
    m, cv = res["metrics"]["model/focal"], res["metrics"]["constant_velocity/focal"]
    assert m["count"] == 1 and m["minFDE@6"] < cv["minFDE@6"]
    assert res["top_mode"] == "platoon"
    # the paper's ranking, the same modes: only the top one can differ
    out = tmp_path / "probability.json"
    assert (
        ev.main(["--data", str(av2_sample_dir), "--top-mode", "probability", "--out", str(out)])
        == 0
    )
    p = json.loads(out.read_text())
    assert p["top_mode"] == "probability"
    assert p["metrics"]["model/focal"]["minFDE@6"] == m["minFDE@6"]


def test_forecast_scenario_takes_a_scene_in_memory(shipped, tmp_path):
    # the scene of a behaviour case, in memory and as the AV2 folder it writes: the same
    # forecasts, by track id, in city coordinates
    from hgcrn_jax import behaviour
    from hgcrn_jax.io import av2

    case = behaviour.parked()
    scen, lmap = case.scenario, case.lane_map
    mem = shipped.forecast_scenario(scen, lmap)
    assert set(mem) == {t for t, c in zip(scen.track_ids, scen.categories) if c >= 2}
    av2.write_scenario_dir(scen, lmap, tmp_path)
    disk = shipped.forecast(tmp_path / scen.scenario_id)
    assert set(disk) == set(mem)
    for tid, (traj, prob) in mem.items():
        assert traj.shape == (6, 60, 2) and np.isclose(prob.sum(), 1.0)
        np.testing.assert_allclose(disk[tid][0], traj, atol=1e-2)
    everyone = shipped.forecast_scenario(scen, lmap, all_agents=True)
    assert set(everyone) == set(scen.track_ids)
