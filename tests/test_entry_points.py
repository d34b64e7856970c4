"""The commands: the console scripts of pyproject.toml run the modules' functions (their
return value the exit code), and a run directory is --run-dir on every command line, the
older names (eval's and export's --checkpoint, package's --run) kept as aliases."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

from hgcrn_jax import eval as ev
from hgcrn_jax import export, package

ROOT = Path(__file__).resolve().parents[1]


def _scripts() -> dict[str, str]:
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def test_each_console_script_answers_help(monkeypatch, capsys):
    scripts = _scripts()
    assert set(scripts) == {"hgcrn-preprocess", "hgcrn-train", "hgcrn-eval", "hgcrn-export"}
    monkeypatch.setenv("HGCRN_JAX_HUGEPAGES", "0")  # train's cli: not started again here
    for name, target in scripts.items():
        module, func = target.split(":")
        monkeypatch.setattr(sys, "argv", [name, "--help"])
        with pytest.raises(SystemExit) as done:
            getattr(importlib.import_module(module), func)()
        assert done.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: {name} ")


def test_a_console_script_exits_with_what_main_returns(monkeypatch, tmp_path, capsys):
    # the script runs sys.exit(main()): main reads sys.argv and returns the exit code
    missing = tmp_path / "missing"
    argv = ["hgcrn-eval", "--run-dir", str(missing), "--data", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", argv)
    assert ev.main() == 2
    assert f"{missing}: run directory does not exist" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("main", "old", "more"),
    [
        (ev.main, "--checkpoint", ["--data", ""]),
        (export.main, "--checkpoint", ["--out", "x.hgcrn"]),
        (package.main, "--run", ["--out", "model"]),
    ],
)
def test_the_run_directory_is_run_dir_everywhere_and_the_old_name_stays(
    main, old, more, tmp_path, capsys
):
    missing = tmp_path / "missing"
    errors = []
    more = [more[0], str(tmp_path / more[1])]  # nothing is written: the run is missing
    for flag in ("--run-dir", old):
        assert main([flag, str(missing), *more]) == 2
        errors.append(capsys.readouterr().err)
    assert errors[0] == errors[1] and f"{missing}: run directory does not exist" in errors[0]


@pytest.mark.parametrize(("name", "old"), [("checkpoint", "--checkpoint"), ("models", "--models")])
def test_the_experiments_take_run_dir_and_keep_their_old_names(name, old):
    from experiments.harness import parser

    ap = parser(None, **{name: None})
    new, before = (vars(ap.parse_args([flag, "runs/a"])) for flag in ("--run-dir", old))
    assert new == before and new[name] in (Path("runs/a"), [Path("runs/a")])
