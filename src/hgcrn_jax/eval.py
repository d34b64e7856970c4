"""Evaluate a trained run the way the Argoverse 2 leaderboard scores it.

    python -m hgcrn_jax.eval --checkpoint runs/default --data data/processed/tiny/test
    python -m hgcrn_jax.eval --checkpoint runs/default --data ../shared/data/av2   # raw AV2

Prints minADE/minFDE/MR at K=1 and 6 and brier-minFDE@6 of the model and of the
constant-velocity baseline on the same agents, for focal agents and for all scored
agents, and writes the same as JSON. The configuration is read from the run directory,
so preprocessing settings cannot silently mismatch. A raw AV2 split (scenario folders with
parquet + map JSON) is preprocessed on the fly with the run's graph settings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from tqdm import tqdm

from hgcrn_jax import schema
from hgcrn_jax.config import Config
from hgcrn_jax.errors import InputError, MissingFileError
from hgcrn_jax.evaluation import eligible, predict_split, score, softmax
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io.av2 import list_scenario_dirs, read_scenario_dir
from hgcrn_jax.metrics import METRIC_COLUMNS, per_agent
from hgcrn_jax.pipeline import EdgeBudgets, full_budgets, pack
from hgcrn_jax.shards import MANIFEST, load_split, read_manifest
from hgcrn_jax.submission import submission_table, to_city, write_submission
from hgcrn_jax.train import (
    Trainer,
    checkpoint_managers,
    load_run_config,
    load_temperature,
    quiet_checkpoint_logs,
    restore,
)


def load_model(run: Path) -> tuple[Config, EdgeBudgets, Trainer, dict]:
    """Config, edge budgets, compiled predictor and parameters of a run (best if saved)."""
    if not (run / "config.json").is_file():
        raise MissingFileError(run / "config.json", "not a training run directory")
    cfg, budgets = load_run_config(run)
    trainer = Trainer(cfg, 1)
    latest, best = checkpoint_managers(run)
    mngr = best if best.latest_step() is not None else latest
    if mngr.latest_step() is None:
        raise MissingFileError(run / "checkpoints", "the run has no checkpoint yet")
    shapes = schema.shapes(cfg.graph)
    dummy = {k: np.zeros((budgets.batch_size, *s), d) for k, (s, d) in shapes.items()}
    state = trainer.init(pack(dummy, budgets))
    state, _ = restore(mngr, jax.tree.map(ocp.utils.to_shape_dtype_struct, state))
    return cfg, budgets, trainer, state["params"]


def load_data(
    path: Path, cfg: Config
) -> tuple[dict[str, np.ndarray], list[dict], list[Path | None]]:
    """A preprocessed split, or a raw AV2 split / scenario folder built on the fly.

    Returns the arrays, the skipped inputs, and per scenario its raw directory (for
    figures) where it can be found."""
    if (path / MANIFEST).is_file():
        data = load_split(path, cfg.graph, cfg.graph_hash())
        src = Path(read_manifest(path).get("source", ""))
        raw = [src / str(i) if (src / str(i)).is_dir() else None for i in data["scenario_id"]]
        return data, [], raw
    if not path.is_dir():
        raise MissingFileError(path, "data directory does not exist")
    dirs = list_scenario_dirs(path)
    rows, skipped, raw = [], [], []
    for d in tqdm(dirs, desc="preprocess", unit="scen", file=sys.stderr, disable=None):
        try:
            scen, lmap = read_scenario_dir(d)
            arrays, _ = build_graph(scen, lmap, cfg.graph, source=str(d))
        except InputError as err:
            skipped.append({"scenario": d.name, "reason": str(err)})
            continue
        rows.append(arrays)
        raw.append(d)
    if not rows:
        raise MissingFileError(
            path,
            "no readable scenario: neither a preprocessed split (with "
            "manifest.json) nor a folder of AV2 scenario folders",
        )
    return schema.stack(rows, cfg.graph), skipped, raw


def evaluate(
    run: Path,
    data_path: Path,
    submission: Path | None = None,
    all_scored: bool = False,
    plot_dir: Path | None = None,
    max_plots: int = 10,
) -> dict:
    """Score a run on a split; optionally write a submission and figures."""
    cfg, budgets, trainer, params = load_model(run)
    data, skipped, raw = load_data(data_path, cfg)
    n = len(data["agent_mask"])
    if n < budgets.batch_size:  # small inputs: one batch of the input's size, no overflow
        budgets = full_budgets(data, n)
    bar = tqdm(total=n, desc="predict", unit="scen", file=sys.stderr, disable=None)
    traj, scores, dropped = predict_split(trainer.predict, params, data, budgets, progress=bar)
    bar.close()
    temp = load_temperature(run)
    probs = softmax(scores / temp)
    res = {
        "run": str(run),
        "data": str(data_path),
        "scenarios": n,
        "skipped": skipped,
        "preset": cfg.preset,
        "softmax_temperature": temp,
        "edges_dropped_by_batch_budgets": dropped,
        "metrics": score(data, traj, probs),
    }
    city = to_city(traj, data["origin"], data["rotation"])  # (S, A, K, F, 2)
    if submission is not None:
        pick = data["agent_mask"] & data["agent_valid"][:, -1]
        pick = pick & data["agent_scored"] if all_scored else np.zeros_like(pick)
        pick[:, 0] = True  # the focal track
        s, a = np.nonzero(pick)
        table = submission_table(
            data["scenario_id"][s], data["agent_track_id"][s, a], city[s, a], probs[s, a]
        )
        write_submission(submission, table)
        res["submission"] = {"path": str(submission), "rows": table.num_rows}
    if plot_dir is not None:
        res["figures"] = _plots(data, city, probs, raw, plot_dir, max_plots)
    return res


def _plots(data, city, probs, raw, plot_dir: Path, max_plots: int) -> list[str]:
    from hgcrn_jax.viz import plot_scenario

    focal, _ = eligible(data)
    written = []
    for i, d in enumerate(raw):
        if len(written) >= max_plots:
            break
        if d is None:
            continue
        scen, lmap = read_scenario_dir(d)
        title = None
        if focal[i, 0]:
            gt = to_city(
                data["target"][i : i + 1, 0], data["origin"][i : i + 1], data["rotation"][i : i + 1]
            )[0]
            m = per_agent(city[i, 0], gt, probs[i, 0])
            title = {
                "minADE@6": float(m["min_ade"]),
                "minFDE@6": float(m["min_fde"]),
                "brier-minFDE@6": float(m["brier_min_fde"]),
            }
        out = plot_scenario(
            scen, lmap, city[i, 0], probs[i, 0], plot_dir / f"{scen.scenario_id}.png", title
        )
        written.append(str(out))
    return written


def table(res: dict) -> str:
    head = f"{'':32s}" + "".join(f"{c:>15s}" for c in METRIC_COLUMNS)
    lines = [head]
    for group in ("focal", "scored"):
        for who in ("model", "constant_velocity"):
            m = res["metrics"][f"{who}/{group}"]
            vals = "".join(f"{m.get(c, float('nan')):>15.3f}" for c in METRIC_COLUMNS)
            lines.append(f"{who + ' / ' + group + ' (' + str(m.get('count', 0)) + ')':32s}{vals}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--checkpoint",
        type=Path,
        required=True,
        help="training run directory (its config.json is used)",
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
        help="metrics JSON (default: <checkpoint>/eval_<data name>.json)",
    )
    ap.add_argument(
        "--submission",
        type=Path,
        default=None,
        help="write the AV2 challenge parquet (focal tracks) to this path",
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
    args = ap.parse_args(argv)
    try:
        data = args.data / args.split if args.split else args.data
        if args.split and not data.is_dir():
            raise MissingFileError(data, f"no split {args.split!r} below {args.data}")
        args.data = data
        res = evaluate(
            args.checkpoint,
            args.data,
            args.submission,
            args.all_scored,
            args.plot_dir,
            args.max_plots,
        )
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(table(res))
    for s in res["skipped"]:
        print(f"skipped {s['scenario']}: {s['reason']}", file=sys.stderr)
    out = args.out or args.checkpoint / f"eval_{args.data.name}.json"
    write_json_atomic(out, res)
    if "submission" in res:
        print(
            f"wrote {res['submission']['path']} ({res['submission']['rows']} rows)", file=sys.stderr
        )
    if res.get("figures"):
        print(f"wrote {len(res['figures'])} figures to {args.plot_dir}", file=sys.stderr)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
