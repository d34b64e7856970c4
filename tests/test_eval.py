"""Evaluation CLI, submission file, city-frame mapping, figures, Python API, bad input."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pandas as pd

from hgcrn_jax import eval as ev
from hgcrn_jax.submission import to_city, to_local
from hgcrn_jax.viz import DPI, FIG_INCHES


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def test_eval_cli_on_the_real_sample(trained_run, av2_sample_dir, tmp_path, capsys):
    sub = tmp_path / "sub.parquet"
    plots = tmp_path / "plots"
    rc = ev.main(
        [
            "--checkpoint",
            str(trained_run),
            "--data",
            str(av2_sample_dir),
            "--out",
            str(tmp_path / "m.json"),
            "--submission",
            str(sub),
            "--plot-dir",
            str(plots),
            "--all-scored",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "model / focal (1)" in out and "constant_velocity / focal (1)" in out
    assert "brier-minFDE@6" in out
    df = pd.read_parquet(sub)
    assert list(df.columns) == [
        "scenario_id",
        "track_id",
        "probability",
        "predicted_trajectory_x",
        "predicted_trajectory_y",
    ]
    sums = df.groupby(["scenario_id", "track_id"])["probability"].sum()
    np.testing.assert_allclose(sums.to_numpy(), 1.0, rtol=1e-9)
    assert (df.groupby(["scenario_id", "track_id"]).size() == 6).all()
    assert "138951" in set(df.track_id)
    assert all(len(x) == 60 for x in df.predicted_trajectory_x)
    assert all(len(y) == 60 for y in df.predicted_trajectory_y)
    pngs = list(plots.glob("*.png"))
    assert len(pngs) == 1 and pngs[0].stat().st_size > 10_000
    assert _png_size(pngs[0]) == (int(FIG_INCHES * DPI), int(FIG_INCHES * DPI))


def test_eval_on_a_preprocessed_split(trained_run, tiny_processed, tmp_path, capsys):
    rc = ev.main(
        [
            "--checkpoint",
            str(trained_run),
            "--data",
            str(tiny_processed / "val"),
            "--out",
            str(tmp_path / "m.json"),
        ]
    )
    assert rc == 0
    assert "model / scored" in capsys.readouterr().out


def test_city_frame_round_trip():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 3, 6, 60, 2)) * 50
    origin = rng.normal(size=(5, 2)) * 1000
    rot = rng.uniform(-np.pi, np.pi, 5)
    np.testing.assert_allclose(to_local(to_city(x, origin, rot), origin, rot), x, atol=1e-9)
    # a point one metre along the frame's +x lands one metre along the rotation
    p = to_city(np.array([[[1.0, 0.0]]]), np.zeros((1, 2)), np.array([np.pi / 2]))
    np.testing.assert_allclose(p[0, 0], [0.0, 1.0], atol=1e-12)


def test_python_api_forecasts_in_city_coordinates(trained_run, av2_sample_dir):
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.io.av2 import read_scenario_dir

    fc = Forecaster.from_run(trained_run)
    out = fc.forecast(av2_sample_dir)
    traj, prob = out["138951"]
    assert traj.shape == (6, 60, 2) and prob.shape == (6,)
    np.testing.assert_allclose(prob.sum(), 1.0, rtol=1e-9)
    scen, _ = read_scenario_dir(av2_sample_dir)
    last = scen.positions[scen.focal_index, 49]
    assert np.linalg.norm(traj[:, 0] - last, axis=-1).max() < 50.0  # near the agent, not 0,0


def test_bad_inputs_give_clear_errors(trained_run, tmp_path, av2_sample_dir, capsys):
    assert ev.main(["--checkpoint", str(tmp_path), "--data", str(av2_sample_dir)]) == 2
    assert "not a training run directory" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert ev.main(["--checkpoint", str(trained_run), "--data", str(empty)]) == 2
    assert "no readable scenario" in capsys.readouterr().err
    broken = tmp_path / "split" / "s1"
    shutil.copytree(av2_sample_dir, broken)
    next(broken.glob("*.json")).unlink()
    assert ev.main(["--checkpoint", str(trained_run), "--data", str(tmp_path / "split")]) == 2
    assert "no readable scenario" in capsys.readouterr().err


def test_data_of_another_preset_is_refused(trained_run, av2_sample_dir, tmp_path, capsys):
    import data_prep.preprocess as prep
    from hgcrn_jax.config import preset

    prep.preprocess_split(av2_sample_dir.parent, tmp_path / "av2", preset("av2"), 8, 1)
    assert ev.main(["--checkpoint", str(trained_run), "--data", str(tmp_path / "av2")]) == 2
    err = capsys.readouterr().err
    assert "preset 'av2'" in err and "Traceback" not in err


def test_run_without_config_or_checkpoint_is_refused(trained_run, av2_sample_dir, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    (run / "config.json").unlink()
    assert ev.main(["--checkpoint", str(run), "--data", str(av2_sample_dir)]) == 2
    assert "config.json: not a training run directory" in capsys.readouterr().err
    shutil.copy(trained_run / "config.json", run)
    shutil.rmtree(run / "checkpoints")
    shutil.rmtree(run / "best")
    assert ev.main(["--checkpoint", str(run), "--data", str(av2_sample_dir)]) == 2
    assert "the run has no checkpoint yet" in capsys.readouterr().err
