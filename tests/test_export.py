"""The deployable artifact (export.py / serving.py): forecasts equal the live model's,
and the loader runs without the model, training or Flax code."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from hgcrn_jax.errors import CorruptFileError, SchemaMismatchError
from hgcrn_jax.export import main as export_main
from hgcrn_jax.serving import load_artifact

LOADER = """
import importlib.abc
import sys

BANNED = ("hgcrn_jax.model", "hgcrn_jax.training", "hgcrn_jax.train_step", "hgcrn_jax.runs",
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
    assert load_artifact(art).model.top_mode_temperature == cal["top_mode_temperature"]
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


@pytest.fixture(scope="module")
def toy_artifact(tmp_path_factory):
    """A small artifact in the real format, written by the exporter's own writer: the tiny
    preset's configuration, one padding bucket, and for the model a stand-in program
    (constant forecasts from two parameters), so the loader's checks run without a
    trained run. Tests tamper with copies of it."""
    import jax
    import jax.numpy as jnp

    from hgcrn_jax import schema
    from hgcrn_jax.batching import full_budgets
    from hgcrn_jax.configs import preset
    from hgcrn_jax.export import write_artifact
    from hgcrn_jax.serving import ARTIFACT_VERSION, single_scene_inputs

    cfg = preset("tiny")
    g, K = cfg.graph, cfg.model.num_modes
    bucket = full_budgets(schema.empty_rows(g, 1), 1)
    flat = {"params/w": np.ones(3, np.float32), "params/b": np.zeros((2, 2), np.float32)}

    def forecast(p, inputs):
        A = inputs["agent_mask"].shape[-1]
        traj = jnp.zeros((1, A, K, g.num_future, 2)) + p["params/w"].sum() + p["params/b"].sum()
        return traj, jnp.zeros((1, A, K))

    spec = jax.tree.map(
        lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), (flat, single_scene_inputs(g, bucket))
    )
    program = jax.export.export(jax.jit(forecast), platforms=("cpu",))(*spec)
    info = {
        "version": ARTIFACT_VERSION,
        "temperature": 1.5,
        "top_mode_temperature": 1.1,
        "buckets": [bucket.__dict__],
    }
    art = tmp_path_factory.mktemp("artifact") / "toy.hgcrn"
    write_artifact(art, [bytes(program.serialize())], flat, cfg.to_dict(), info)
    return art


def _members(art) -> dict[str, bytes]:
    with zipfile.ZipFile(art) as z:
        return {n: z.read(n) for n in z.namelist()}


def _rewrite(art, out, changes: dict, info: dict | None = None, checksums: bool = True):
    """``art`` with members replaced (None: removed) and artifact.json updated by ``info``;
    its checksums recomputed (``checksums``): a consistent artifact with wrong contents."""
    from hgcrn_jax.serving import member_checksums

    members = {**_members(art), **changes}
    members = {n: b for n, b in members.items() if b is not None}
    meta = {**json.loads(members.pop("artifact.json")), **(info or {})}
    if checksums:
        meta["checksums"] = member_checksums(members)
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for name, blob in members.items():
            z.writestr(name, blob)
        z.writestr("artifact.json", json.dumps(meta))
    return out


def _npz(**arrays) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _refusal(art) -> str:
    """The one-line error (naming the file) that loading ``art`` is refused with."""
    with pytest.raises(CorruptFileError) as info:
        load_artifact(art)
    msg = str(info.value)
    assert msg.startswith(f"{art}: ") and "\n" not in msg, msg
    return msg


def test_the_artifact_records_the_checksums_of_its_members_and_loads(toy_artifact):
    from hgcrn_jax import schema
    from hgcrn_jax.serving import member_checksums

    members = _members(toy_artifact)
    info = json.loads(members.pop("artifact.json"))
    assert info["checksums"] == member_checksums(members)
    assert sorted(info["checksums"]) == ["config.json", "forecast_0.stablehlo", "params.npz"]
    fc = load_artifact(toy_artifact)
    assert (fc.model.temperature, fc.model.top_mode_temperature) == (1.5, 1.1)
    traj, prob = fc.predict_arrays(schema.empty(fc.cfg.graph))
    assert np.all(traj == 3.0) and np.allclose(prob, 1 / fc.cfg.model.num_modes)


def test_flipped_bytes_inside_the_artifact_are_a_corrupt_file(toy_artifact, tmp_path):
    with zipfile.ZipFile(toy_artifact) as z:
        zi = z.getinfo("params.npz")
    data = bytearray(toy_artifact.read_bytes())
    start = zi.header_offset + 30 + len(zi.filename.encode()) + len(zi.extra)
    for i in range(start + 10, start + zi.compress_size - 10, 7):  # inside its deflate data
        data[i] ^= 0xFF
    flipped = tmp_path / "flipped.hgcrn"
    flipped.write_bytes(bytes(data))
    assert re.search("not a forecasting artifact", _refusal(flipped))
    # a member changed in a way the zip's CRC cannot see: its sha256 no longer matches
    other = _npz(**{"params/w": np.full(3, 2.0, np.float32), "params/b": np.zeros((2, 2))})
    changed = _rewrite(
        toy_artifact, tmp_path / "changed.hgcrn", {"params.npz": other}, checksums=False
    )
    assert re.search(
        "params.npz is damaged: its sha256 is not the one artifact.json records", _refusal(changed)
    )
    info = {"checksums": None}
    bare = _rewrite(toy_artifact, tmp_path / "bare.hgcrn", {}, info=info, checksums=False)
    assert re.search("artifact.json records no checksums", _refusal(bare))


@pytest.mark.parametrize(
    "key, value",
    [
        ("temperature", "abc"),
        ("temperature", 0.0),
        ("temperature", -1.0),
        ("temperature", float("nan")),
        ("temperature", float("inf")),
        ("temperature", True),
        ("temperature", None),
        ("top_mode_temperature", 0.0),
        ("top_mode_temperature", "abc"),
    ],
)
def test_temperatures_must_be_finite_and_positive(toy_artifact, tmp_path, key, value):
    bad = _rewrite(toy_artifact, tmp_path / "t.hgcrn", {}, info={key: value})
    assert re.search(
        f"artifact.json: {key} {re.escape(repr(value))} is not a finite number above 0",
        _refusal(bad),
    )


def test_parameters_that_do_not_fit_the_programs_are_refused_at_load(toy_artifact, tmp_path):
    w, b = np.ones(3, np.float32), np.zeros((2, 2), np.float32)
    cases = [
        (
            {"params/w": w},
            r"params.npz: the parameters do not fit forecast_0.stablehlo "
            r"\(missing \['params/b'\], unexpected \[\]\)",
        ),
        ({"params/w": w, "params/b": b, "params/c": w}, r"unexpected \['params/c'\]"),
        (
            {"params/w": np.ones(4, np.float32), "params/b": b},
            r"params.npz: params/w of the parameters is float32\(4,\), forecast_0.stablehlo takes "
            r"float32\(3,\)",
        ),
        (
            {"params/w": w.astype(np.int32), "params/b": b},
            r"params/w of the parameters is int32\(3,\)",
        ),
    ]
    for arrays, match in cases:
        bad = _rewrite(toy_artifact, tmp_path / "p.hgcrn", {"params.npz": _npz(**arrays)})
        assert re.search(match, _refusal(bad))


def test_a_configuration_the_programs_do_not_take_is_refused_at_load(toy_artifact, tmp_path):
    cfg = json.loads(_members(toy_artifact)["config.json"])
    cfg["graph"]["max_agents"] += 1  # the program takes the exported agent slots
    bad = _rewrite(toy_artifact, tmp_path / "c.hgcrn", {"config.json": json.dumps(cfg).encode()})
    assert re.search(
        r"config.json: agent_category of the inputs its graph settings build is int8\(1, 49\), "
        r"forecast_0.stablehlo takes int8\(1, 48\)",
        _refusal(bad),
    )
    cfg["graph"]["max_agents"] = -5
    bad = _rewrite(toy_artifact, tmp_path / "c.hgcrn", {"config.json": json.dumps(cfg).encode()})
    assert re.search(r"graph.max_agents=-5 must be >= 1", _refusal(bad))


def test_an_artifact_of_the_version_before_checksums_still_loads(toy_artifact, tmp_path):
    old = _rewrite(
        toy_artifact,
        tmp_path / "v4.hgcrn",
        {},
        info={"version": 4, "checksums": None},
        checksums=False,
    )
    meta = json.loads(_members(old)["artifact.json"])
    assert meta["version"] == 4 and meta["checksums"] is None
    assert load_artifact(old).model.temperature == 1.5
    with pytest.raises(SchemaMismatchError, match="artifact version 3, this code reads 4, 5"):
        load_artifact(_rewrite(toy_artifact, tmp_path / "v3.hgcrn", {}, info={"version": 3}))
