"""Evaluate a trained run the way the Argoverse 2 leaderboard scores it.

    python -m hgcrn_jax.eval --run-dir runs/default --data data/processed/tiny/test
    python -m hgcrn_jax.eval --run-dir runs/default --data ../shared/data/av2   # raw AV2
    python -m hgcrn_jax.eval --data ../shared/data/av2   # the shipped standard model

Prints minADE/minFDE/MR at K=1 and 6 and brier-minFDE@6 of the model and of the
constant-velocity baseline on the same agents, for focal agents and for all scored
agents, beside the trust metrics (off-road endpoints and points, backwards modes; see
``metrics``), says which checkpoint it loaded and what the graph budgets truncated, and
writes the same as JSON. The configuration is read from the run directory,
so preprocessing settings cannot silently mismatch. A raw AV2 split (scenario folders with
parquet + map JSON) is preprocessed on the fly with the run's graph settings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hgcrn_jax import pretrained
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.cli import add_run_dir_arg, add_trust_args
from hgcrn_jax.config import CHOICES
from hgcrn_jax.ensemble import WEIGHTS
from hgcrn_jax.errors import MissingFileError, UserError
from hgcrn_jax.fsutil import check_output_file, ensure_dir, write_json_atomic
from hgcrn_jax.hostenv import use_xla_flags
from hgcrn_jax.metrics import METRIC_COLUMNS, TRUST_COLUMNS
from hgcrn_jax.scoring import TASKS, evaluate
from hgcrn_jax.world_metrics import WORLD_COLUMNS


def table(res: dict) -> str:
    """The leaderboard columns, then the trust metrics, per agent group and predictor."""
    cols = METRIC_COLUMNS + TRUST_COLUMNS
    head = f"{'':32s}" + "".join(f" {c:>17s}" for c in cols)
    lines = [head]
    for group in ("focal", "scored"):
        for who in ("model", "constant_velocity"):
            m = res["metrics"][f"{who}/{group}"]
            vals = "".join(f" {m.get(c, float('nan')):>17.3f}" for c in cols)
            lines.append(f"{who + ' / ' + group + ' (' + str(m.get('count', 0)) + ')':32s}{vals}")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m hgcrn_jax.eval`` (``hgcrn-eval``): one declaration
    per flag, long but flat."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    who = ap.add_mutually_exclusive_group()
    add_run_dir_arg(
        who,
        "--checkpoint",
        dest="checkpoint",
        help="training run directory or model folder (its config.json is used); "
        "--checkpoint is the same",
    )
    who.add_argument(
        "--pretrained",
        metavar="NAME",
        default=None,
        help="a model shipped with the package (the default when no --run-dir or "
        f"--ensemble is given: {pretrained.DEFAULT!r}); its metrics go to "
        "runs/pretrained-NAME/ unless --out is given",
    )
    who.add_argument(
        "--ensemble",
        type=Path,
        nargs="+",
        metavar="RUN",
        help="the self-ensemble of these runs, or of every run in one folder",
    )
    ap.add_argument(
        "--cluster",
        choices=("endpoints", "trajectories"),
        default="endpoints",
        help="what --ensemble clusters with k-means (endpoints)",
    )
    ap.add_argument(
        "--cluster-weights",
        choices=WEIGHTS,
        default="probability",
        help="what each pooled forecast weighs in --ensemble's k-means: its probability, or "
        "none (all the same); a cluster's confidence is its members' summed probability "
        "either way (probability)",
    )
    ap.add_argument(
        "--top-mode",
        choices=CHOICES["model.top_mode"],
        default=None,
        help="which mode gets the top probability, overriding the run's model.top_mode: "
        "platoon (the default: straight_on, a leader that keeps its follower's pace no "
        "hindrance), straight_on (kinematic, and a going agent's straight top mode the "
        "straight mode of its kinematics), kinematic (expected_error, and where nothing "
        "ahead asks an agent to stop the mode nearest its own constant-acceleration "
        "endpoint), expected_error (least expected endpoint error) or probability (the "
        "most probable); docs/configuration.md",
    )
    ap.add_argument(
        "--follow",
        choices=CHOICES["model.follow"],
        default=None,
        help="what holds each car's modes behind the car ahead in its lane, overriding the "
        "run's model.follow: kinematic (that car's constant-acceleration path), world (its "
        "mode of the same world) or none",
    )
    ap.add_argument(
        "--task",
        choices=TASKS,
        default="single",
        help="single: the single-agent track; multi_world: the multi-agent track, K joint "
        "worlds of every scored track (world metrics of the model and of constant velocity; "
        "the submission holds the worlds) (single)",
    )
    ap.add_argument(
        "--data",
        type=Path,
        required=True,
        help="a preprocessed split (with manifest.json), or a raw AV2 split or scenario "
        "directory; with --split, the dataset root that holds the split",
    )
    ap.add_argument(
        "--split",
        default=None,
        help="split folder below --data (train, val, test), e.g. --data data/processed/tiny "
        "--split test",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="metrics JSON (default: <run-dir>/eval_<data name>.json; for --ensemble "
        "<first RUN>/eval_ensemble_<cluster>_<weights>_<data name>.json)",
    )
    ap.add_argument(
        "--submission",
        type=Path,
        default=None,
        help="write the challenge submission here: the AV2 parquet (focal tracks), or for a "
        "name ending in .h5 the AV1 h5 file (the AGENT)",
    )
    ap.add_argument(
        "--all-scored",
        action="store_true",
        help="submission rows for every scored track, not only the focal one",
    )
    ap.add_argument(
        "--plot-dir",
        type=Path,
        default=None,
        help="write a PNG per scenario (lanes, histories, forecasts) here",
    )
    ap.add_argument("--max-plots", type=int, default=10, help="at most this many figures (10)")
    add_trust_args(ap)
    return ap


def _resolve(args: argparse.Namespace) -> Path:
    """Settle what the arguments leave open (the split below --data, the shipped model
    where no run is named) and return the metrics file, checked writable before the
    work, not after it."""
    data = args.data / args.split if args.split else args.data
    if args.split and not data.is_dir():
        raise MissingFileError(data, f"no split {args.split!r} below {args.data}")
    args.data = data
    if not (args.checkpoint or args.ensemble):
        name = args.pretrained or pretrained.DEFAULT
        args.checkpoint = pretrained.path(name)
        if args.out is None:
            args.out = Path("runs") / f"pretrained-{name}" / f"eval_{args.data.name}.json"
            ensure_dir(args.out.parent)
        print(f"model: the shipped {name!r} model ({args.checkpoint})", file=sys.stderr)
    where = args.checkpoint or args.ensemble[0]
    if not where.is_dir():
        raise MissingFileError(where, "run directory does not exist")
    # one file per clustering: an ensemble evaluated two ways keeps both
    kind = f"{args.cluster}_{args.cluster_weights}"
    name = f"eval_ensemble_{kind}_{args.data.name}.json" if args.ensemble else None
    task = "" if args.task == "single" else f"{args.task}_"
    out = args.out or where / (name or f"eval_{task}{args.data.name}.json")
    check_output_file(out)
    return out


def world_table(res: dict) -> str:
    """The multi-agent track's columns, for the model's worlds and constant velocity's."""
    head = f"{'':52s}" + "".join(f" {c:>17s}" for c in WORLD_COLUMNS)
    lines = [head]
    for who in ("model", "constant_velocity"):
        m = res["worlds"][who]
        vals = "".join(f" {m.get(c, float('nan')):>17.3f}" for c in WORLD_COLUMNS)
        label = f"{who} worlds ({m['scenes']} scenes, {m['actors']} actors)"
        lines.append(f"{label:52s}{vals}")
    return "\n".join(lines)


def _report(res: dict, args: argparse.Namespace, out: Path) -> None:
    print(table(res))
    if "worlds" in res:
        print(world_table(res))
    for s in res["skipped"]:
        print(f"skipped {s['scenario']}: {s['reason']}", file=sys.stderr)
    if "submission" in res:
        print(
            f"wrote {res['submission']['path']} ({res['submission']['rows']} rows)", file=sys.stderr
        )
    if res.get("figures"):
        print(f"wrote {len(res['figures'])} figures to {args.plot_dir}", file=sys.stderr)
    print(f"wrote {out}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    use_xla_flags()  # XLA's CPU flags, before this command's first JAX computation
    quiet_checkpoint_logs()
    args = parser().parse_args(argv)
    try:
        out = _resolve(args)
        res = evaluate(
            args.checkpoint,
            args.data,
            args.submission,
            args.all_scored,
            args.plot_dir,
            args.max_plots,
            ensemble=args.ensemble,
            cluster_mode=args.cluster,
            top_mode=args.top_mode,
            cluster_weights=args.cluster_weights,
            trust_plugins=args.trust_plugins,
            plugins=tuple(args.plugins),
            task=args.task,
            follow=args.follow,
        )
        write_json_atomic(out, res)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    _report(res, args, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
