"""The whole chain at a tiny size, through the same entry points the Make targets call:
simulate -> preprocess -> train (a few steps) -> resume -> eval."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.slow


def test_simulate_preprocess_train_eval(sumo_available, tmp_path, capsys):
    import data_prep.preprocess as prep
    import data_prep.simulate as sim
    from hgcrn_jax import eval as ev
    from hgcrn_jax import train

    raw, proc, run = tmp_path / "sim", tmp_path / "proc", tmp_path / "run"
    assert (
        sim.main(
            [
                "--out",
                str(raw),
                "--train",
                "4",
                "--val",
                "2",
                "--test",
                "2",
                "--sim-seconds",
                "22",
                "--warmup-seconds",
                "40",
                "--workers",
                "2",
            ]
        )
        == 0
    )
    for split, n in (("train", 4), ("val", 2), ("test", 2)):
        m = json.loads((raw / split / "manifest.json").read_text())
        assert m["count"] == n and m["sumo_version"].startswith("1.28")
        assert "OpenStreetMap" in json.dumps(m["networks"]) or split == "test"
    assert (
        prep.main(
            [
                "--data",
                str(raw),
                "--out",
                str(proc),
                "--preset",
                "tiny",
                "--workers",
                "1",
                "--shard-size",
                "4",
            ]
        )
        == 0
    )
    small = [
        "--set",
        "model.hidden=16",
        "--set",
        "model.num_gcm_layers=1",
        "--set",
        "train.batch_size=2",
        "--set",
        "train.epochs=2",
    ]
    args = ["--data", str(proc), "--run-dir", str(run), "--preset", "tiny", *small]
    # 4 scenes in batches of 2: 2 steps an epoch; stopped mid-epoch, resumed
    assert train.main([*args, "--stop-after", "1"]) == 0
    assert train.main(args) == 0  # resumes and finishes both epochs
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [row["step"] for row in log] == [1, 2, 4]
    assert log[-1]["epoch"] == 2 and log[-1]["step"] == 4
    assert "val/constant_velocity/focal/minFDE@6" in log[-1]
    capsys.readouterr()
    assert ev.main(["--checkpoint", str(run), "--data", str(proc / "test")]) == 0
    assert "model / focal (2)" in capsys.readouterr().out
