"""A trained run as a deployable artifact: the batch-1 inference function serialised
with ``jax.export`` (StableHLO), its parameters and the preprocessing configuration in
one zip file. ``serving.load_artifact`` runs it on raw AV2 scenarios with jax, numpy and
the reading/graph modules only: no model, training or Flax code.

    python -m hgcrn_jax.export --run-dir runs/standard --out standard.hgcrn

The function takes the parameters as an argument (not as constants folded into the
program), so one artifact holds the program once and the weights once. It is lowered for
CPU and CUDA (``--platforms``), so the same file serves on either.

Artifact (zip, ``ARTIFACT_VERSION``):
    forecast_<i>.stablehlo  jax.export serialisation of (flat params, model inputs) ->
                         (trajectories (1, A, K, F, 2), scores (1, A, K)), one program per
                         padding bucket of the run (``batching.fit_buckets``; the full
                         per-scenario budgets for a run without buckets)
    params.npz           the parameters, {"a/b/c": array}, pickle-free
    config.json          the run's full Config (the graph settings rebuild its arrays)
    artifact.json        version, temperatures, platforms, jax version, buckets, origin,
                         and the sha256 of every other member (checked at load)
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import zipfile
from pathlib import Path

import jax
import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.batching import full_budgets
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.cli import add_run_dir_arg, add_trust_args
from hgcrn_jax.errors import MissingFileError, UserError
from hgcrn_jax.fsutil import check_output_file, write_bytes_atomic
from hgcrn_jax.hostenv import use_xla_flags
from hgcrn_jax.runs import flatten
from hgcrn_jax.serving import (
    ARTIFACT_VERSION,
    FILES,
    PROGRAM,
    member_checksums,
    single_scene_inputs,
)

PLATFORMS = ("cpu", "cuda")


def export(
    run: Path,
    out: Path,
    platforms: tuple[str, ...] = PLATFORMS,
    trust_plugins: bool = False,
    plugins: tuple[str, ...] = (),
) -> dict:
    """Write the artifact of ``run``'s best checkpoint (or model folder) to ``out``;
    returns its artifact.json. The run's plugins run only with ``trust_plugins``
    (``runs.load_run_plugins``); the artifact itself runs no code of the run's."""
    from hgcrn_jax.prediction import model_program
    from hgcrn_jax.runs import load_model

    if not Path(run).is_dir():
        raise MissingFileError(run, "run directory does not exist")
    check_output_file(out)
    m = load_model(Path(run), trust_plugins, plugins)
    apply = model_program(m.cfg.model, m.cfg.graph)
    flat = flatten(m.params)
    treedef = jax.tree.structure(m.params)
    names = list(flat)  # the order of jax.tree leaves, which flatten walks

    def forecast(flat_params: dict, inputs: dict):
        params = jax.tree.unflatten(treedef, [flat_params[k] for k in names])
        return apply(params, inputs)

    buckets = m.buckets or (full_budgets(schema.empty_rows(m.cfg.graph, 1), 1),)
    programs = []
    for b in buckets:  # one program per padding bucket: at most 4 shapes
        inputs = single_scene_inputs(m.cfg.graph, b)
        spec = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), (flat, inputs))
        programs.append(jax.export.export(jax.jit(forecast), platforms=platforms)(*spec))
    info = {
        "version": ARTIFACT_VERSION,
        "temperature": m.temperature,
        "top_mode_temperature": m.top_mode_temperature,
        "platforms": list(platforms),
        "jax": jax.__version__,
        "from_run": Path(run).name,
        "checkpoint": {k: m.checkpoint[k] for k in ("kind", "step")},
        "parameters": int(sum(v.size for v in flat.values())),
        "buckets": [b.__dict__ for b in buckets],
    }
    blobs = [bytes(exported.serialize()) for exported in programs]
    return write_artifact(out, blobs, flat, m.cfg.to_dict(), info)


def write_artifact(
    out: Path, programs: list[bytes], flat: dict[str, np.ndarray], config: dict, info: dict
) -> dict:
    """Write the artifact zip of serialised ``programs`` (one per bucket), parameters
    ``flat`` and ``config``; its artifact.json is ``info`` with the sha256 of every other
    member (``checksums``), which ``serving.load_artifact`` verifies. Returns that."""
    params = io.BytesIO()
    np.savez(params, **flat)
    members = {PROGRAM.format(i): blob for i, blob in enumerate(programs)}
    members[FILES["params"]] = params.getvalue()
    members[FILES["config"]] = json.dumps(config, indent=1).encode()
    info = {**info, "checksums": member_checksums(members)}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, blob in members.items():
            z.writestr(name, blob)
        z.writestr(FILES["info"], json.dumps(info, indent=1))
    write_bytes_atomic(out, buf.getvalue())
    return info


def main(argv: list[str] | None = None) -> int:
    use_xla_flags()  # XLA's CPU flags, before this command's first JAX computation
    quiet_checkpoint_logs()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    add_run_dir_arg(
        ap,
        "--checkpoint",
        dest="checkpoint",
        required=True,
        help="a training run or model folder; --checkpoint is the same",
    )
    ap.add_argument("--out", type=Path, required=True, help="the artifact file to write")
    ap.add_argument(
        "--platforms",
        nargs="+",
        default=list(PLATFORMS),
        help=f"platforms to lower for ({' '.join(PLATFORMS)})",
    )
    add_trust_args(ap)
    args = ap.parse_args(argv)
    try:
        info = export(
            args.checkpoint,
            args.out,
            tuple(args.platforms),
            args.trust_plugins,
            tuple(args.plugins),
        )
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    size = args.out.stat().st_size
    print(
        f"wrote {args.out} ({size / 1e6:.2f} MB; {info['parameters']} parameters; "
        f"platforms {', '.join(info['platforms'])})",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
