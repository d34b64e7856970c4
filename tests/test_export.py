"""The deployable artifact (export.py / serving.py): forecasts equal the live model's,
and the loader runs without the model, training or Flax code."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from hgcrn_jax.errors import CorruptFileError
from hgcrn_jax.export import main as export_main
from hgcrn_jax.serving import load_artifact

LOADER = """
import importlib.abc
import sys

BANNED = ("hgcrn_jax.model", "hgcrn_jax.training", "hgcrn_jax.inference", "hgcrn_jax.runs",
          "flax", "optax", "orbax")


class Block(importlib.abc.MetaPathFinder):  # the model and training code cannot be imported
    def find_spec(self, name, path, target=None):
        if name.startswith(BANNED):
            raise ImportError(f"blocked: {name}")
        return None


sys.meta_path.insert(0, Block())
import numpy as np
from hgcrn_jax.serving import load_artifact
out = load_artifact(sys.argv[1]).forecast(sys.argv[2])
np.savez(sys.argv[3], **{k + "/traj": v[0] for k, v in out.items()},
         **{k + "/prob": v[1] for k, v in out.items()})
print(sorted(m for m in sys.modules if m.startswith(BANNED)))
"""


def test_the_artifact_forecasts_like_the_live_model_without_model_code(
    trained_run, av2_sample_dir, tmp_path
):
    from hgcrn_jax.api import Forecaster

    art = tmp_path / "model.hgcrn"
    assert export_main(["--checkpoint", str(trained_run), "--out", str(art)]) == 0
    with zipfile.ZipFile(art) as z:
        info = json.loads(z.read("artifact.json"))
        programs = [f"forecast_{i}.stablehlo" for i in range(len(info["buckets"]))]
        assert sorted(z.namelist()) == sorted(
            ["artifact.json", "config.json", "params.npz", *programs]
        )
    assert 2 <= len(info["buckets"]) <= 4  # the run's padding buckets, one program each
    assert info["platforms"] == ["cpu", "cuda"] and info["checkpoint"]["kind"] == "best"
    cal = json.loads((trained_run / "calibration.json").read_text())
    assert info["top_mode_temperature"] == cal["top_mode_temperature"]
    assert load_artifact(art).top_mode_temperature == cal["top_mode_temperature"]
    got = tmp_path / "got.npz"
    proc = subprocess.run(
        [sys.executable, "-c", LOADER, str(art), str(av2_sample_dir), str(got)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert proc.stdout.strip().splitlines()[-1] == "[]"  # no model, training or Flax module
    live = Forecaster.from_run(trained_run).forecast(av2_sample_dir)
    with np.load(got) as z:
        assert sorted(z.files) == sorted(f"{k}/{p}" for k in live for p in ("traj", "prob"))
        for k, (traj, prob) in live.items():
            # the same program compiled apart: equal up to float32 rounding (metres)
            np.testing.assert_allclose(z[k + "/traj"], traj, rtol=0, atol=1e-4)
            np.testing.assert_allclose(z[k + "/prob"], prob, rtol=0, atol=1e-5)


def test_what_is_not_an_artifact_is_refused(tmp_path, capsys):
    bad = tmp_path / "bad.hgcrn"
    bad.write_bytes(b"not a zip")
    with pytest.raises(CorruptFileError, match="not a forecasting artifact"):
        load_artifact(bad)
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("artifact.json", "{}")
    with pytest.raises(CorruptFileError, match="bad.hgcrn"):
        load_artifact(bad)
    out = tmp_path / "out.hgcrn"
    assert export_main(["--checkpoint", str(tmp_path / "none"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "run directory does not exist" in err and err.count("\n") == 1
    assert not out.exists()


def test_an_artifact_runs_no_code_of_the_run_it_came_from(
    trained_run, av2_sample_dir, tmp_path, monkeypatch
):
    """A run whose config names a plugin file and a module exports (trusted, by the user
    who exports it); loading and running the artifact imports neither, even where both
    could be found."""
    import os
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["plugins"] = ["parts.py", "hgcrn_test_artifact_module"]
    (run / "config.json").write_text(json.dumps(cfg))
    ran_file, ran_module = tmp_path / "file-ran", tmp_path / "module-ran"
    code = "from pathlib import Path\nPath({!r}).write_text('ran')\n"
    (run / "plugins").mkdir()
    (run / "plugins" / "parts.py").write_text(code.format(str(ran_file)))
    mods = tmp_path / "mods"
    mods.mkdir()
    (mods / "hgcrn_test_artifact_module.py").write_text(code.format(str(ran_module)))
    monkeypatch.syspath_prepend(str(mods))
    art = tmp_path / "model.hgcrn"
    argv = ["--checkpoint", str(run), "--out", str(art), "--platforms", "cpu"]
    try:
        assert (
            export_main([*argv, "--trust-plugins", "--plugin", "hgcrn_test_artifact_module"]) == 0
        )
    finally:
        sys.modules.pop("hgcrn_test_artifact_module", None)
    assert ran_file.exists() and ran_module.exists()  # the export trusted them
    with zipfile.ZipFile(art) as z:
        assert json.loads(z.read("config.json"))["plugins"] == cfg["plugins"]
    ran_file.unlink()
    ran_module.unlink()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(mods), os.environ.get("PYTHONPATH", "")]),
    }
    load = "import sys\nfrom hgcrn_jax.serving import load_artifact\n"
    load += "print(len(load_artifact(sys.argv[1]).forecast(sys.argv[2])))"
    proc = subprocess.run(
        [sys.executable, "-c", load, str(art.resolve()), str(av2_sample_dir.resolve())],
        capture_output=True,
        text=True,
        env=env,
        cwd=run / "plugins",  # where the file would be found
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert int(proc.stdout.split()[-1]) >= 1
    assert not ran_file.exists() and not ran_module.exists()
