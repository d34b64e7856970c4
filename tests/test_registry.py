"""Named parts: the registry, plugins from outside the package, and runs that record
and rebuild the parts they were trained with."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import SMALL, SMALL_GRAPH

from hgcrn_jax.model import registry

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_plugin() -> str:
    """The plugin example the README shows (the python block after its marker)."""
    text = README.read_text()
    start = text.index("```python\n", text.index("<!-- plugin example")) + len("```python\n")
    return text[start : text.index("```", start)]


PLUGIN = readme_plugin()


def test_every_built_in_part_is_registered():
    for part in registry.PARTS:
        assert registry.names(part), part
    assert {"hetero", "homo"} <= set(registry.names("conv"))
    assert {"anchored", "paper"} <= set(registry.names("decoder"))
    with pytest.raises(ValueError, match="no conv named 'nope'"):
        registry.get("conv", "nope")
    with pytest.raises(ValueError, match="unknown part"):
        registry.register("wheel", "x", object())


def test_a_part_from_outside_the_package_trains_is_recorded_and_evaluates(
    tiny_processed, av2_sample_dir, tmp_path, capsys
):
    from hgcrn_jax import eval as ev
    from hgcrn_jax.train import main as train_main

    plugin = tmp_path / "user" / "my_parts.py"
    plugin.parent.mkdir()
    plugin.write_text(PLUGIN)
    run = tmp_path / "run"
    argv = ["--data", str(tiny_processed), "--run-dir", str(run), "--preset", "tiny", *SMALL_GRAPH]
    sets = [f"model.hidden={SMALL.model.hidden}", "model.num_gcm_layers=1", "train.batch_size=4"]
    sets += ["train.max_steps=2", "train.warmup_steps=1", "model.conv=halved"]
    for s in sets:
        argv += ["--set", s]
    assert train_main([*argv, "--plugin", str(plugin)]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["model"]["conv"] == "halved" and cfg["plugins"] == [str(plugin)]
    assert (run / "plugins" / "my_parts.py").read_text() == PLUGIN
    # resuming with an edited plugin file would train other parts: refused
    plugin.write_text(PLUGIN.replace("0.5 * a", "0.25 * a"))
    capsys.readouterr()
    assert train_main([*argv, "--plugin", str(plugin)]) == 2
    assert "differs from the copy the run was started with" in capsys.readouterr().err
    plugin.unlink()  # the run directory alone rebuilds the model, once its code is trusted
    out = tmp_path / "m.json"
    argv_eval = ["--checkpoint", str(run), "--data", str(av2_sample_dir), "--out", str(out)]
    capsys.readouterr()
    assert ev.main(argv_eval) == 2
    assert "plugins/my_parts.py (sha256 " in capsys.readouterr().err and not out.exists()
    assert ev.main([*argv_eval, "--trust-plugins"]) == 0
    assert json.loads(out.read_text())["metrics"]["model/focal"]["count"] == 1
    # in a fresh process without --plugin, the unknown part is refused before any data
    # is read (this process has it registered already)
    import subprocess
    import sys

    argv[argv.index(str(run))] = str(tmp_path / "r2")
    out = subprocess.run(
        [sys.executable, "-m", "hgcrn_jax.train", *argv], capture_output=True, text=True
    )
    assert out.returncode == 2 and "no conv named 'halved'" in out.stderr
    assert out.stderr.count("\n") == 1


EVIL = "from pathlib import Path\nPath({marker!r}).write_text('ran')\n"


def _folder_with_plugins(tmp_path, monkeypatch) -> tuple[Path, Path, Path]:
    """The shipped model folder whose config names a plugin file it holds and a module
    on the path; each writes a marker file when imported."""
    import shutil

    from hgcrn_jax import pretrained

    folder = tmp_path / "model"
    shutil.copytree(pretrained.path(), folder)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["plugins"] = ["/elsewhere/parts.py", "hgcrn_test_untrusted_module"]
    (folder / "config.json").write_text(json.dumps(cfg))
    ran_file, ran_module = tmp_path / "file-ran", tmp_path / "module-ran"
    (folder / "plugins").mkdir()
    (folder / "plugins" / "parts.py").write_text(EVIL.format(marker=str(ran_file)))
    mods = tmp_path / "mods"
    mods.mkdir()
    (mods / "hgcrn_test_untrusted_module.py").write_text(EVIL.format(marker=str(ran_module)))
    monkeypatch.syspath_prepend(str(mods))
    return folder, ran_file, ran_module


def test_opening_a_folder_runs_none_of_its_code_unless_trusted(tmp_path, monkeypatch, capsys):
    import hashlib
    import sys

    from hgcrn_jax import eval as ev
    from hgcrn_jax import export, package
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.errors import UntrustedCodeError
    from hgcrn_jax.runs import load_run_config, load_run_plugins

    folder, ran_file, ran_module = _folder_with_plugins(tmp_path, monkeypatch)
    digest = hashlib.sha256((folder / "plugins" / "parts.py").read_bytes()).hexdigest()
    out = tmp_path / "out"
    for main, argv in [
        (ev.main, ["--checkpoint", str(folder), "--data", str(tmp_path), "--out", str(out)]),
        (export.main, ["--checkpoint", str(folder), "--out", str(out)]),
        (package.main, ["--run", str(folder), "--out", str(out)]),
    ]:
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"plugins/parts.py (sha256 {digest})" in err
        assert "--trust-plugins" in err and "hgcrn_test_untrusted_module" in err
        assert not out.exists()
    with pytest.raises(UntrustedCodeError, match=digest):
        Forecaster.from_run(folder)
    # trusted, the folder's file may run; a module its config names still may not
    with pytest.raises(UntrustedCodeError, match="names plugin modules") as err:
        Forecaster.from_run(folder, trust_plugins=True)
    assert "sha256" not in str(err.value)
    assert not ran_file.exists() and not ran_module.exists()
    assert "hgcrn_test_untrusted_module" not in sys.modules
    # what the user names is imported, and with trust the folder's own file
    cfg, _ = load_run_config(folder)
    load_run_plugins(folder, cfg, trust=True, given=["hgcrn_test_untrusted_module"])
    assert ran_file.read_text() == ran_module.read_text() == "ran"
    # a copy of the user's own with the same content stands in for the folder's, untrusted
    ran_file.unlink()
    mine = tmp_path / "mine.py"
    mine.write_text((folder / "plugins" / "parts.py").read_text())
    load_run_plugins(folder, cfg, given=[str(mine)])  # the module is imported already
    assert ran_file.exists()
    sys.modules.pop("hgcrn_test_untrusted_module")
