"""A trained run as a small, self-contained model folder: the parameters of its best
checkpoint as one pickle-free ``params.npz``, beside the run's configuration, batch
budgets and softmax temperature. Eval, the API and the figures load such a folder like a
run directory (``runs.load_model``), so a model can ship with the code.

    python -m hgcrn_jax.package --run-dir runs/standard --out models/standard
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.cli import add_run_dir_arg, add_trust_args
from hgcrn_jax.errors import OutputError, UserError
from hgcrn_jax.fsutil import ensure_dir, write_bytes_atomic, write_json_atomic
from hgcrn_jax.hostenv import use_xla_flags
from hgcrn_jax.provenance import ENVIRONMENT_FILE
from hgcrn_jax.runs import (
    BUCKETS_FILE,
    BUDGETS_FILE,
    CALIBRATION_FILE,
    CONFIG_FILE,
    PARAMS_FILE,
    PLUGIN_DIR,
    flatten,
)

INFO_FILE = "model.json"


def package(
    run: Path, out: Path, trust_plugins: bool = False, plugins: tuple[str, ...] = ()
) -> Path:
    """Write the model folder of ``run`` (its best checkpoint) to ``out``. The run's
    plugins run only with ``trust_plugins`` (``runs.load_run_plugins``); the folder keeps
    their copies, which whoever opens it must trust in turn."""
    from hgcrn_jax.runs import load_model

    model = load_model(run, trust_plugins, plugins)
    ensure_dir(out.parent)
    # the folder is built beside ``out`` and swapped in whole: no half-written model, and
    # nothing of an older model left in it
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write(run, model, tmp)
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        moved = out.exists()
        if moved:
            out.rename(old)
        try:
            tmp.rename(out)
        except OSError:
            if moved:  # the older model goes back where it was
                old.rename(out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    except OSError as err:
        raise OutputError(out, f"cannot write the model folder ({err.strerror or err})") from err
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _write(run: Path, model, out: Path) -> None:
    out.mkdir()
    buf = io.BytesIO()
    np.savez_compressed(buf, **flatten(model.params))
    write_bytes_atomic(out / PARAMS_FILE, buf.getvalue())
    for name in (CONFIG_FILE, BUDGETS_FILE, CALIBRATION_FILE, BUCKETS_FILE, ENVIRONMENT_FILE):
        if (run / name).is_file():
            shutil.copyfile(run / name, out / name)
    if (run / PLUGIN_DIR).is_dir():
        shutil.copytree(run / PLUGIN_DIR, out / PLUGIN_DIR)
    write_json_atomic(
        out / INFO_FILE,
        {
            "from_run": run.name,
            "checkpoint": {k: model.checkpoint[k] for k in ("kind", "step")},
            "val_focal_brier_minFDE6": model.checkpoint["meta"].get("best"),
            "parameters": int(sum(v.size for v in flatten(model.params).values())),
        },
    )


def main(argv: list[str] | None = None) -> int:
    use_xla_flags()  # XLA's CPU flags, before this command's first JAX computation
    quiet_checkpoint_logs()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_run_dir_arg(
        ap, "--run", dest="run", required=True, help="a training run directory; --run is the same"
    )
    ap.add_argument("--out", type=Path, required=True, help="the model folder to write")
    add_trust_args(ap)
    args = ap.parse_args(argv)
    try:
        out = package(args.run, args.out, args.trust_plugins, tuple(args.plugins))
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    size = sum(p.stat().st_size for p in out.iterdir())
    print(f"wrote {out} ({size / 1e6:.1f} MB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
