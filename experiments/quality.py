"""Forecast quality, recipe by recipe: train each over several seeds, evaluate on val and
test against constant velocity on the same agents, and write one before/after table.

    python -m experiments.quality --rows paper_baseline anchored --seeds 0 1 2 \\
        --data data/processed/tiny --runs runs/quality --out experiments/results/quality

Every (row, seed) is its own run directory under ``--runs``; a finished run (its eval
JSONs exist) is not trained again and an interrupted one resumes, so the table can be
built up over several interrupted runs. A (row, seed) of the table's JSON whose run
directory is gone keeps its record; one whose directory is there (trained again, or
moved there from ``make train``) is scored on it. Rows are named configurations (``ROWS``): each
adds one change to the row before it, which is what makes the table a before/after
record. A row of ``DATA_ROWS`` is the row it builds on trained on another training split,
the simulator's mix of that name; its val and test are the default's scenes:

    make data DATA=data/sim_free SIM_ARGS="--mix free_roads"
    make preprocess DATA=data/sim_free PROC=data/processed_free PREP_ARGS="..."
    python -m experiments.quality --rows free_roads --data data/processed_free/tiny

(free_roads builds on kinematic_rank, a row of the 60 m lane crop: PREP_ARGS as below.)

The rows before lane_reach, and standard_kinematic, keep the lane crop of 60 m
(``tiny.LANE_60``): they train on data preprocessed with that crop,

    make preprocess PROC=data/processed_60 PREP_ARGS="--set graph.lane_radius=60 \\
        --set graph.max_lanes=384 --set graph.max_e0=384 --set graph.max_map_edges=384"
    python -m experiments.quality --rows kinematic standard_kinematic \\
        --data data/processed_60/tiny

lane_reach and the rows on it, and the standard row, the tiny preset's crop of 150 m, on
``make preprocess``'s (the standard preset has the same graph settings).
"""

from __future__ import annotations

import copy
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from experiments.harness import grid, parser, resume, run_cells, write_results
from hgcrn_jax import pretrained
from hgcrn_jax.anchor import ANCHORED
from hgcrn_jax.calibration import TOP_MODE_FITTED_ON, recalibrate
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.config import override
from hgcrn_jax.configs import preset
from hgcrn_jax.configs.tiny import LANE_60
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.metrics import METRIC_COLUMNS, OFFROAD_DISTANCE
from hgcrn_jax.provenance import read_environment
from hgcrn_jax.runs import (
    CALIBRATION_FILE,
    CONFIG_FILE,
    load_calibration,
    read_config,
    train_seconds,
)
from hgcrn_jax.scoring import evaluate
from hgcrn_jax.training import train

# lane_reach's lane crop and its lane budgets: the tiny preset's (the 99th percentile of
# 600 training scenes), set against the 60 m of the rows before it
LANE_REACH = " ".join(
    f"graph.{k}={getattr(preset('tiny').graph, k):g}"
    for k in ("lane_radius", "max_lanes", "max_e0", "max_map_edges")
)

# Each row adds one change to the row before it (or to the row it names), from the
# paper's decoder and loss on the data as it is now to the default recipe.
STEPS: list[tuple[str, str, str] | tuple[str, str, str, str]] = [
    # (row name, the overrides it adds, what it changes[, the row it builds on])
    ("paper_baseline", "", "the paper's decoder and max-margin scores, every agent in the loss"),
    (
        "anchored",
        "model.decoder=anchored",
        "+ decoder in each agent's frame on its constant-velocity path",
    ),
    (
        "local_motion",
        "model.local_motion=true",
        "+ motion encoder sees each agent's own-frame motion",
    ),
    ("dynamic_agents", "train.loss_agents=dynamic", "+ static objects out of the loss"),
    ("cross_entropy", "train.score_loss=cross_entropy", "+ cross-entropy scores"),
    ("road", "train.lambda_road=0.5", "+ on-road term for the modes WTA leaves untrained"),
    ("smooth_paths", "model.decoder=smooth", "+ paths in a Bernstein basis (degree 8)"),
    (
        "top_mode",
        "model.top_mode=expected_error",
        "road + the @1 mode by least expected endpoint error",
        "road",
    ),
    (
        "lane_goals",
        "model.decoder=lanes",
        "top_mode + each mode's goal anchored on the lane graph by a pointer over lane nodes",
        "top_mode",
    ),
    (
        "lane_candidates",
        "model.lane_candidates=128",
        "lane_goals + the pointer weighs the 128 lane nodes nearest the CV endpoint, not all",
    ),
    (
        "kinematic",
        "model.decoder=kinematic",
        "lane_candidates + the decoder reads the acceleration: its constant-acceleration"
        " path is a goal candidate and the prior path",
        "lane_candidates",
    ),
    (
        "kinematic_rank",
        "model.top_mode=kinematic",
        "kinematic + the top mode of a road user with no junction and no agent ahead in"
        " its reach: the mode nearest its constant-acceleration endpoint",
    ),
    (
        "free_roads",
        "",
        "kinematic trained on the mix free_roads: a fifth of the training split from a"
        " generated quarter of free-flowing streets (val and test the same scenes)",
        "kinematic_rank",
    ),
    (
        "lane_reach",
        LANE_REACH,
        "kinematic_rank with the lane pieces of 150 m around the focal agent, not 60 m: a"
        " 25 m/s car's end in 6 s lies on the map (lane budgets at the 99th percentile)",
        "kinematic_rank",
    ),
    (
        "straight_on",
        "model.top_mode=straight_on",
        "lane_reach + the top mode of a road user that keeps going towards a junction, where"
        " it goes straight: the straight mode nearest its constant-acceleration endpoint",
    ),
    (
        "road_path",
        "train.lambda_road_path=1",
        "straight_on + an on-road term over the paths of the modes WTA leaves untrained:"
        " a point each second within a lane's half width of a lane piece",
    ),
    (
        "platoon",
        "model.top_mode=platoon",
        "road_path + a leader that keeps going at its follower's pace no hindrance to the"
        " follower's straight_on top mode (a car in a platoon is not ranked to brake)",
    ),
    (
        "road_path_half",
        "train.lambda_road_path=0.5",
        "straight_on + the path term at half road_path's weight (train.lambda_road_path=0.5)",
        "straight_on",
    ),
    (
        "worlds",
        "model.decoder=worlds train.wta=scene model.follow=world",
        "kinematic + one score per world from a scene-level head, joint"
        " winner-takes-all, each mode behind its leader's mode of the same world (the"
        " multi-agent track)",
        "kinematic",
    ),
    (
        "worlds_marginal",
        "train.lambda_marginal=1",
        "worlds + each scored agent's own best mode trained beside its world's"
        " (train.lambda_marginal=1)",
    ),
    (
        "worlds_collision",
        "train.lambda_collision=1",
        "worlds_marginal + the actors of each world kept 1 m apart where the truth keeps"
        " them apart (train.lambda_collision=1)",
    ),
    (
        "worlds_yield",
        "model.follow=yield",
        "worlds_marginal + in each world the road users give way where two agents come"
        " within 1.2 m at a step (model.follow=yield)",
        "worlds_marginal",
    ),
    (
        "worlds_yield_own",
        "train.lambda_marginal=3",
        "worlds_yield with each scored agent's own best mode weighed 3 x beside its"
        " world's (train.lambda_marginal=3)",
    ),
    (
        "worlds_yield_own2",
        "train.lambda_marginal=2",
        "worlds_yield with each scored agent's own best mode weighed 2 x beside its"
        " world's (train.lambda_marginal=2)",
        "worlds_yield",
    ),
    (
        "road_all",
        "train.road_lanes=all",
        "top_mode + the on-road term against every lane piece of the crop, not the reachable",
        "top_mode",
    ),
]
DEFAULT_ROW = "platoon"  # the default recipe: what `make train` trains
# rows whose change is a prediction-time choice only (model.top_mode, model.follow): the
# same gradient steps as the row named, so they score that row's runs (``run_folder``);
# model.follow also enters training's validation, so they keep that row's best checkpoint
# and its calibration
SCORED_ON = {
    "kinematic_rank": "kinematic",
    "straight_on": "lane_reach",
    "platoon": "road_path",
    "worlds_yield": "worlds_marginal",
}
# rows of the row they build on trained on another mix of the simulator (``simulate --mix``,
# ``data_prep/sim/catalog.py``: MIXES): row -> mix
DATA_ROWS = {"free_roads": "free_roads"}
PAPER = [  # every default the rows below change, set back to the paper's (and 60 m lanes)
    *LANE_60,
    "model.decoder=paper",
    "model.local_motion=false",
    "train.score_loss=max_margin",
    "train.loss_agents=all",
    "train.lambda_road=0",
    "train.lambda_road_path=0",
    "train.road_lanes=reachable",
    "model.top_mode=probability",
    "model.lane_candidates=0",
]


def _rows() -> dict[str, tuple[str, list[str], str]]:
    rows, extra = {}, list(PAPER)
    for name, change, what, *after in STEPS:
        if after:
            extra = list(rows[after[0]][1])
        for one in change.split():
            key = one.split("=")[0]
            extra = [e for e in extra if not e.startswith(key + "=")] + [one]
        rows[name] = ("tiny", list(extra), what)
    return rows


ROWS: dict[str, tuple[str, list[str], str]] = _rows()
# The standard recipe (``make standard``), the shipped model's: the default recipe, wider,
# deeper and trained three times as long; a row of the same table so that it is scored the
# same way.
STANDARD_ROW = "standard"
ROWS[STANDARD_ROW] = (
    "standard",
    [],
    "platoon at d=64, 3 GCM layers, 24 epochs, lr 1e-3 (the shipped model's recipe)",
)
# The standard recipe before it took the default's lane crop, ranking and path term: the
# before of the standard row (the shipped model's recipe until then).
STANDARD_KINEMATIC = [*LANE_60, "model.top_mode=kinematic", "train.lambda_road_path=0"]
ROWS["standard_kinematic"] = (
    "standard",
    STANDARD_KINEMATIC,
    "standard before: kinematic_rank's 60 m lane crop and ranking, no path term",
)
# The standard recipe as it was shipped before the kinematic decoder and model.follow: the
# before of standard_kinematic (its runs are measured before and not kept).
ROWS["standard_lanes"] = (
    "standard",
    [*STANDARD_KINEMATIC, "model.decoder=lanes", "model.follow=none"],
    "standard_kinematic before: lane_candidates' decoder, no mode held behind its leader",
)
# The shipped model is the standard row's seed 0, packaged by `make standard`: where that
# run folder is not kept, the row's prediction-time changes are scored on the model folder
# (``shipped_rescored``)
SHIPPED = (STANDARD_ROW, 0)
METRICS = METRIC_COLUMNS
PAIRED = "ranked_by_probability"  # a row's runs scored again with model.top_mode=probability
# a row's runs scored again with the top mode's risk weighed by the probabilities (T_top = T)
PLAIN_RISK = "top_mode_risk_by_probabilities"
# a kinematic row's runs ranked again by the learnt scores alone (model.top_mode=expected_error)
LEARNT_RANK = "ranked_by_expected_error"
# a row's runs scored again with no mode held behind its leader (model.follow=none)
UNFOLLOWED = "without_follow"
TRUST = ("offroad_endpoints", "backwards_modes")


def row_config(name: str, seed: int):
    """The configuration of one (row, seed)."""
    base, extra, _ = ROWS[name]
    return override(preset(base), [*extra, f"train.seed={seed}"])


def run_folder(runs: Path, name: str, seed: int) -> Path:
    """The run folder of one (row, seed): a row of ``SCORED_ON`` scores another's."""
    return runs / f"{SCORED_ON.get(name, name)}-s{seed}"


def result_file(runs: Path, name: str, seed: int) -> Path:
    """Where one (row, seed)'s scores are kept, in its run folder."""
    suffix = f"_{name}" if name in SCORED_ON else ""
    return run_folder(runs, name, seed) / f"eval_quality{suffix}.json"


def run_one(name: str, seed: int, data: Path, runs: Path, log, real: Path | None = None) -> dict:
    """Train (or resume) one (row, seed) and evaluate it on val and test (and on the raw
    scenes of ``real``); a finished run is only re-scored where something is missing."""
    cfg = row_config(name, seed)
    run = run_folder(runs, name, seed)
    # a run trained under another default ranking (a `make train` run moved there) is
    # resumed as the same run: the ranking is chosen at prediction time (prepare_run)
    trained = row_config(SCORED_ON.get(name, name), seed)
    done = result_file(runs, name, seed)
    res = json.loads(done.read_text()) if done.is_file() else None
    if res is None:
        train(trained, data, run, log=log)
        res = {"row": name, "seed": seed, "train_seconds": round(train_seconds(run), 1)}
        res["environment"] = read_environment(run)  # the versions behind its numbers
        stale = True
    else:  # calibrated before the temperature followed the best checkpoint, or before the
        # top-mode temperature was fitted as training fits it now: refit them
        cal = json.loads((run / CALIBRATION_FILE).read_text())
        stale = "checkpoint_step" not in cal or cal.get("top_mode_fitted_on") != TOP_MODE_FITTED_ON
        # or calibrated and scored before the followers' constraint, or with another one
        stale = stale or res.get("follow", "none") != cfg.model.follow
        if stale:
            recalibrate(run, data, follow=trained.model.follow)
        # or ranked another way than the row's model.top_mode (a scored-on row's, or a
        # preset's default changed since its run was trained)
        stale = stale or (res.get("top_mode") or _trained_top_mode(run)) != cfg.model.top_mode
    res, stale = _score(run, cfg, res, stale, data, real)
    if stale:
        write_json_atomic(done, res)
    return res


_SCORED: dict[tuple, dict] = {}  # this process's evaluations (rows scoring the same runs)


def _metrics(run: Path, split: Path, **how) -> dict:
    """``evaluate``'s metrics of ``run`` on ``split`` ranked and followed as ``how`` says;
    evaluated once per process for each calibration of the run (a row scored on another
    row's runs repeats that row's paired rankings)."""
    cal = run / CALIBRATION_FILE
    key = (str(run), str(split), cal.read_text() if cal.is_file() else "", *sorted(how.items()))
    if key not in _SCORED:
        _SCORED[key] = evaluate(run, split, log=lambda _: None, **how)["metrics"]
    return copy.deepcopy(_SCORED[key])  # a record of its own


def _score(
    run: Path, cfg, res: dict, stale: bool, data: Path, real: Path | None
) -> tuple[dict, bool]:
    """Score the model of ``run`` (a run or model folder) as ``cfg`` ranks and follows,
    where ``stale`` or a score of it is missing: (the scores, whether any changed)."""
    # the row's choices at prediction time, not the run folder's config.json
    how, follow = cfg.model.top_mode, cfg.model.follow
    if stale:
        for split in ("val", "test"):
            res[split] = _metrics(run, data / split, follow=follow, top_mode=how)
    if stale and real is None:  # scored as it was before: not this run's any more
        res.pop("real", None)
    if real is not None and (stale or "real" not in res):
        res["real"] = _metrics(run, real, follow=follow, top_mode=how)
        stale = True
    where = {"val": data / "val", "test": data / "test", **({"real": real} if real else {})}
    ranked = how != "probability"
    if ranked and (stale or PAIRED not in res):
        # the same network with the paper's ranking: a paired before/after of the top mode
        res[PAIRED] = {
            k: _metrics(run, v, top_mode="probability", follow=follow) for k, v in where.items()
        }
        stale = True
    if how in ANCHORED and (stale or LEARNT_RANK not in res):
        # the same network ranked by the learnt scores alone: the anchor's before/after
        res[LEARNT_RANK] = {
            k: _metrics(run, v, top_mode="expected_error", follow=follow) for k, v in where.items()
        }
        stale = True
    if ranked and (stale or PLAIN_RISK not in res):
        # the same ranking with its risk weighed by the probabilities: T_top's before/after
        res[PLAIN_RISK] = {
            k: _metrics(run, v, plain_risk=True, follow=follow, top_mode=how)
            for k, v in where.items()
        }
        stale = True
    if follow != "none" and (stale or UNFOLLOWED not in res):
        # the same forecasts with no mode held behind its leader: model.follow's before/after
        res[UNFOLLOWED] = {
            k: _metrics(run, v, follow="none", top_mode=how) for k, v in where.items()
        }
        stale = True
    if stale:
        res["follow"], res["top_mode"] = follow, how
        res["top_mode_temperature"] = load_calibration(run)[1]  # None: T_top = T
    return res, stale


def shipped_rescored(old: dict, data: Path, runs: Path, real: Path | None) -> dict | None:
    """The shipped model's record (``SHIPPED``) scored again on the shipped model folder,
    where its run folder is not kept and the row now ranks or follows otherwise than the
    record was scored (or ``real`` is asked for and the record has none): a prediction-time
    change, so the packaged parameters are its run's best checkpoint and nothing is
    trained. None where that does not apply."""
    cell = (old["row"], old["seed"])
    cfg = row_config(*cell)
    if cell != SHIPPED or run_folder(runs, *cell).exists():
        return None
    scored = (old.get("top_mode"), old.get("follow")) == (cfg.model.top_mode, cfg.model.follow)
    if scored and (real is None or "real" in old):
        return None
    folder = pretrained.path(STANDARD_ROW)
    same = _ranked(read_config(folder), cfg.model.top_mode, cfg.model.follow) == cfg
    made = json.loads((folder / "model.json").read_text())["from_run"]
    if not same or made != f"{cell[0]}-s{cell[1]}":
        raise ValueError(f"{folder}: not the run of the row {cell[0]}, seed {cell[1]}")
    res, _ = _score(folder, cfg, dict(old), True, data, real)
    return res


def _ranked(cfg, top_mode: str, follow: str):
    """``cfg`` with its prediction-time choices set (``model.top_mode``, ``model.follow``)."""
    return replace(cfg, model=replace(cfg.model, top_mode=top_mode, follow=follow))


def _trained_top_mode(run: Path) -> str:
    """The model.top_mode a run folder was trained with (its config.json)."""
    return json.loads((run / CONFIG_FILE).read_text())["model"]["top_mode"]


def _mean_std(values: list[float]) -> str:
    v = np.asarray(values, float)
    if len(v) < 2:  # one seed has no spread to show
        return f"{v.mean():.2f}"
    return f"{v.mean():.2f} ± {v.std(ddof=1):.2f}"


def table(results: dict[str, list[dict]], split: str) -> str:
    cols = [*METRICS, *TRUST]
    ratios = ("minFDE@1", "minFDE@6", "brier-minFDE@6")
    head = (
        "| row | change | seeds | "
        + " | ".join(cols)
        + " | "
        + " | ".join(f"{c} / CV" for c in ratios)
        + " |"
    )
    lines = [head, "|---" * (len(cols) + len(ratios) + 3) + "|"]
    entries = []
    for name, rs in results.items():
        entries.append((name, ROWS[name][2], [r[split] for r in rs]))
        paired = [r[PAIRED][split] for r in rs if split in r.get(PAIRED, {})]
        if paired:
            entries.append((f"{name}, ranked by probability", "the same runs, before", paired))
        learnt = [r[LEARNT_RANK][split] for r in rs if split in r.get(LEARNT_RANK, {})]
        if learnt:
            what = "the same runs, ranked by the learnt scores alone (expected_error)"
            entries.append((f"{name}, ranked by expected_error", what, learnt))
        before = [r[PLAIN_RISK][split] for r in rs if split in r.get(PLAIN_RISK, {})]
        if before:
            what = "the same runs, the top mode's risk weighed by the probabilities (T_top = T)"
            entries.append((f"{name}, T_top = T", what, before))
        free = [r[UNFOLLOWED][split] for r in rs if split in r.get(UNFOLLOWED, {})]
        if free:
            what = "the same runs, no mode held behind its leader (model.follow=none)"
            entries.append((f"{name}, follow=none", what, free))
    for name, what, rs in entries:
        if not rs:
            continue
        m = [r["model/focal"] for r in rs]
        cv = [r["constant_velocity/focal"] for r in rs]
        cells = [_mean_std([x.get(c, np.nan) for x in m]) for c in cols]
        # CV's minFDE@6 is its minFDE@1 (one mode), so each ratio is to CV's value of it
        ratio = [_mean_std([a[c] / b[c] for a, b in zip(m, cv)]) for c in ratios]
        lines.append(
            f"| {name} | {what} | {len(rs)} | "
            + " | ".join(cells)
            + " | "
            + " | ".join(ratio)
            + " |"
        )
    c = results[next(n for n in results if results[n])][0][split]["constant_velocity/focal"]
    lines.append(
        "| constant velocity | same agents | - | "
        + " | ".join(f"{c.get(k, np.nan):.2f}" for k in cols)
        + " | 1.00" * len(ratios)
        + " |"
    )
    return "\n".join(lines)


def _log(message: str) -> None:
    print(message, file=sys.stderr)


def _crop_rows(radius: float) -> list[str]:
    """The rows whose graphs keep the lane crop of ``radius`` metres."""
    return [
        n for n, (b, e, _) in ROWS.items() if override(preset(b), e).graph.lane_radius == radius
    ]


def header(fitted: list[str], followed: list[str], recorded: list[str] | None = None) -> list[str]:
    """The table's legend, a bullet each: what a row is, the metrics, the lane crop, the
    data, the ranking, the following constraint and the machines (the row lists from
    ``ROWS`` and the records)."""
    scored = ", ".join(f"{r} scores {b}'s" for r, b in SCORED_ON.items())
    mixes = ", ".join(f"{r} trains on the mix {m}" for r, m in DATA_ROWS.items())
    return [
        "Each row adds one change to the row its description starts with (the tiny preset, "
        "8 epochs, the embedded data), trained once per seed: the mean ± std over its "
        "seeds. A row whose change is a prediction-time choice scores the runs of the row "
        f"it builds on ({scored}); a row named `X, ...` scores X's runs another way.",
        "",
        f"- **The default recipe** (what `make train` trains): {DEFAULT_ROW}. "
        f"**{STANDARD_ROW}**: the standard recipe (`make standard`: the standard preset, "
        "the default recipe at d=64, 3 GCM layers and 24 epochs, the shipped model's).",
        "- **Agents and metrics.** Focal agents; constant velocity (CV) on the same agents; "
        "a ratio is the row's value over CV's. `offroad_endpoints`: the share of the K = 6 "
        f"forecast endpoints farther than {OFFROAD_DISTANCE} m from every lane segment, "
        "among those inside the lane crop; `backwards_modes`: the share of modes of moving "
        "agents that end behind the agent's current position (`metrics`).",
        "- **Lane crop.** 60 m around the focal agent: " + ", ".join(_crop_rows(60.0)) + ". "
        "150 m (the tiny preset's): " + ", ".join(_crop_rows(150.0)) + "; their runs train "
        "on embedded maps cropped 160 m around the focal agent's history, not 110 m (the "
        "60 m graphs are the same shards on both).",
        f"- **Training data.** {mixes} (`data_prep/sim/catalog.py`: a fifth of the "
        "training split from a generated quarter of free-flowing streets); val and test "
        "are every row's scenes.",
        "- **The top mode.** The rows up to smooth_paths rank modes by probability "
        "(smooth_paths measured worse, so top_mode builds on road). The @1 columns of "
        + (", ".join(fitted) or "no row")
        + " weigh the top mode's risk by softmax(scores / T_top), T_top fitted on all of "
        "val (`calibration.fit_top_mode_temperature`; their `T_top = T` row: the same runs "
        "weighing it by the probabilities); the other rows were scored before T_top was "
        "fitted (T_top = T).",
        "- **Following.** "
        + (", ".join(followed) or "No row")
        + " hold each road user's modes behind the car ahead in its lane (`model.follow`, "
        "`hgcrn_jax.model.follow`; their `follow=none` row: the same runs without it); the "
        "other rows were scored before that constraint existed (as `model.follow=none`).",
        "- **Machines.** The records of "
        + (", ".join(recorded or []) or "no row")
        + " in this table's JSON hold an `environment` for each invocation of training on "
        "their runs (a finished run's too, resumed to be scored): the packages, the CPU, "
        "the host settings and the data's "
        "fingerprints (a recipe's training takes another path on another CPU: "
        "docs/design.md, Host settings and determinism); the other rows were recorded "
        "before that existed.",
    ]


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(
        __doc__,
        seeds=[0, 1, 2],
        data=Path("data/processed/tiny"),
        runs=Path("runs/quality"),
        out=Path("experiments/results/quality"),
        real=None,
    )
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--table-only", action="store_true", help="tabulate finished runs only")
    ap.add_argument(
        "--fresh",
        action="store_true",
        help="ignore the results already in --out's JSON (by default every (row, seed) "
        "recorded there is kept and not trained again, asked for or not)",
    )
    args = ap.parse_args(argv)
    stored = args.out.with_suffix(".json")
    kept = json.loads(stored.read_text()) if stored.is_file() and not args.fresh else {}
    cells = grid([n for n in ROWS if n in args.rows], args.seeds)
    # what was measured stays, asked for or not (only --fresh drops it)
    results: dict[str, list[dict]] = {
        name: [r for r in kept.get(name, []) if (name, r.get("seed")) not in cells] for name in ROWS
    }

    def finished_cell(cell: tuple[str, int]) -> dict | None:
        name, seed = cell
        done = result_file(args.runs, name, seed)
        old = next((r for r in kept.get(name, []) if r.get("seed") == seed), None)
        kept_folder = run_folder(args.runs, name, seed).is_dir()
        if old is not None and not done.is_file() and (args.table_only or not kept_folder):
            if not args.table_only:  # the shipped model's, scored again where due
                again = shipped_rescored(old, args.data, args.runs, args.real)
                if again is not None:
                    return again
            return old  # measured before (a run directory not kept; one there is scored)
        if args.table_only and done.is_file():
            return json.loads(done.read_text())
        return None  # trained, resumed or re-scored by run_one (not with --table-only)

    def train_cell(cell: tuple[str, int]) -> dict:
        return run_one(*cell, args.data, args.runs, _log, args.real)

    def finished(cell: tuple[str, int], r: dict) -> None:
        results[cell[0]].append(r)

    done, todo = resume(cells, finished_cell)
    for (name, _), r in done.items():
        results[name].append(r)
    if not args.table_only:
        run_cells(todo, train_cell, finished, log=lambda c: _log(f"== {c[0]} seed {c[1]}"))
    for rs in results.values():
        rs.sort(key=lambda r: r.get("seed", 0))
    measured = sorted({r["seed"] for rs in results.values() for r in rs})
    fitted = [
        n for n, rs in results.items() if rs and all(r.get("top_mode_temperature") for r in rs)
    ]
    followed = [
        n for n, rs in results.items() if rs and all(r.get("follow", "none") != "none" for r in rs)
    ]
    recorded = [n for n, rs in results.items() if rs and all(r.get("environment") for r in rs)]
    md = [
        "# Forecast quality, recipe by recipe",
        "",
        f"`python -m experiments.quality --seeds {' '.join(map(str, measured))}"
        + (f" --real {args.real}`" if args.real else "`"),
        "",
        *header(fitted, followed, recorded),
        "",
    ]
    everyone = [r for rs in results.values() for r in rs]
    for split in ("val", "test", "real"):
        if not everyone or any(split not in r for r in everyone):
            continue
        title = "the real AV2 sample" if split == "real" else f"{split} split"
        md += [
            f"### focal agents, {title} (mean ± std over seeds)",
            "",
            table(results, split),
            "",
        ]
    write_results(args.out, "\n".join(md), results, echo=True)
    return 0


if __name__ == "__main__":
    from hgcrn_jax.hostenv import use_hugepages

    use_hugepages()  # XLA's buffers on huge pages: started again once with the tunable
    raise SystemExit(main())
