"""The multi-agent track, model by model: K = 6 joint worlds of each scene's scored actors,
scored with the leaderboard's world metrics on val and test, over several seeds.

    python -m experiments.multi_world --seeds 0 1 2 --data data/processed/tiny \\
        --runs runs/quality --out experiments/results/multi_world

Three forecasters on the same scenes and actors: constant velocity (one world), the
default recipe's per-agent modes joined by index (world k = every actor's mode k, its
probability the mean of theirs), and the joint decoder (``model.decoder=worlds``, trained
with ``train.wta=scene``). The runs are the quality table's (``experiments.quality``):
a missing one is trained there, a finished one reused; each run's world metrics are kept
in its folder (``eval_worlds.json``). The targets of the track are checked and printed:
the joint decoder beats the index-joined baseline on avgMinFDE@6 and actorMR@6 outside
the seed spread, its actorCR is at most half the baseline's, and its focal agents'
single-agent minFDE@1 / minFDE@6 are within the seed spread of the marginal model's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from experiments import quality
from experiments.harness import parser, write_results
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.scoring import evaluate, load_data
from hgcrn_jax.world_metrics import COLLISION_THRESHOLD, WORLD_COLUMNS
from hgcrn_jax.worlds import score_worlds

# the marginal model: the default recipe's network with the single-agent ranking the joint
# rows share (model.top_mode=expected_error; the worlds never read that ranking, only the
# focal minFDE@1 target does)
MARGINAL, JOINT = "kinematic", "worlds"
# the joint decoder's rows: the track's recipe, and the same with each agent's own best mode
# trained beside its world's (train.lambda_marginal)
JOINTS = {
    JOINT: "joint decoder (worlds)",
    "worlds_marginal": "joint decoder + own modes",
    "worlds_collision": "joint decoder + own modes + collision term",
    "worlds_yield": "joint decoder + own modes, giving way at conflicts",
    "worlds_yield_own": "joint decoder + own modes x 3, giving way at conflicts",
    "worlds_yield_own2": "joint decoder + own modes x 2, giving way at conflicts",
}
WORLDS_FILE = "eval_worlds.json"
SPLITS = ("val", "test")
UNFOLLOWED = "model_without_follow"  # the same run's worlds with model.follow=none
FOCAL = ("minFDE@1", "minFDE@6")
RECORDED = "recorded_future"  # the data's own future as one world: its actorCR is the data's


def recorded_future(data: Path, cfg) -> dict[str, dict]:
    """The world metrics of each split's recorded future taken as a scene's one world:
    zero errors, and the actorCR of the data itself (actors of the truth that come
    within the collision threshold of each other, as pedestrians walking together do)."""
    out = {}
    for split in SPLITS:
        d, _, _ = load_data(data / split, cfg)
        out[split] = score_worlds(d, d["target"][:, :, None], np.ones((len(d["target"]), 1)))
    return out


def run_worlds(row: str, seed: int, data: Path, runs: Path) -> dict:
    """One (row, seed): its run trained if missing (``quality.run_one``), then its world
    metrics and constant velocity's on val and test, kept in the run's folder."""
    single = quality.run_one(row, seed, data, runs, log=lambda *_: None)
    follow = quality.row_config(row, seed).model.follow
    run = quality.run_folder(runs, row, seed)
    own = f"_{row}" if row in quality.SCORED_ON else ""  # in a folder another row trained
    done = run / WORLDS_FILE.replace(".json", f"{own}.json")
    res = json.loads(done.read_text()) if done.is_file() else {}
    if res.get("follow", "none") != follow:  # scored before model.follow, or with another
        res = {"row": row, "seed": seed, "follow": follow}
        quiet = lambda _: None  # noqa: E731
        for split in SPLITS:
            res[split] = evaluate(run, data / split, log=quiet, task="multi_world", follow=follow)[
                "worlds"
            ]
            if follow != "none":  # the same worlds with no mode held behind its leader
                free = evaluate(run, data / split, log=quiet, task="multi_world", follow="none")
                res[split][UNFOLLOWED] = free["worlds"]["model"]
        write_json_atomic(done, res)
    res["focal"] = {s: {k: single[s]["model/focal"][k] for k in FOCAL} for s in SPLITS}
    return res


def _stats(values: list[float]) -> tuple[float, float]:
    v = np.asarray(values, float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def _cell(values: list[float]) -> str:
    m, s = _stats(values)
    return f"{m:.3f} ± {s:.3f}" if len(values) > 1 else f"{m:.3f}"


def table(results: dict[str, list[dict]], split: str) -> list[str]:
    """The world metrics of constant velocity and the two models, mean ± std over seeds."""
    lines = [
        f"### {split}",
        "",
        "| forecaster | seeds | " + " | ".join(WORLD_COLUMNS) + " |",
        "|---|---|" + "---|" * len(WORLD_COLUMNS),
    ]
    cv = results[MARGINAL][0][split]["constant_velocity"]
    lines.append(
        "| constant velocity (one world) | - | "
        + " | ".join(f"{cv[c]:.3f}" for c in WORLD_COLUMNS)
        + " |"
    )
    if RECORDED in results:
        rec = results[RECORDED][split]
        lines.append(
            "| recorded future (one world: the data's own collisions) | - | "
            + " | ".join(f"{rec[c]:.3f}" for c in WORLD_COLUMNS)
            + " |"
        )
    names = {MARGINAL: "modes joined by index (default recipe)", **JOINTS}
    for row, label in names.items():
        rs = results.get(row, [])
        if rs:
            follow = rs[0].get("follow", "none")
            kinds = [("model", f"model.follow={follow}")]
            if follow != "none":
                kinds.append((UNFOLLOWED, "model.follow=none"))
            for key, what in kinds:
                if any(key not in r[split] for r in rs):
                    continue
                cells = [_cell([r[split][key][c] for r in rs]) for c in WORLD_COLUMNS]
                lines.append(f"| {label}, {what} | {len(rs)} | " + " | ".join(cells) + " |")
    scenes, actors = cv["scenes"], cv["actors"]
    return [*lines, "", f"{scenes} scenes, {actors} scored actors.", ""]


def focal_table(results: dict[str, list[dict]]) -> list[str]:
    lines = [
        "### focal agents, single-agent metrics",
        "",
        "| model | " + " | ".join(f"{s} {k}" for s in SPLITS for k in FOCAL) + " |",
        "|---|" + "---|" * (len(SPLITS) * len(FOCAL)),
    ]
    for row in (MARGINAL, *JOINTS):
        rs = results.get(row, [])
        if rs:
            cells = [_cell([r["focal"][s][k] for r in rs]) for s in SPLITS for k in FOCAL]
            lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def targets(results: dict[str, list[dict]], joint: str = JOINT) -> list[tuple[str, bool, str]]:
    """(target, met, the numbers) for each of the track's targets, on test, of the joint
    row ``joint``."""
    if not results.get(MARGINAL) or not results.get(joint):
        return []

    def stat(row, col, where="test"):
        return _stats([r[where]["model"][col] for r in results[row]])

    out = []
    for col in ("avgMinFDE@6", "actorMR@6"):
        (jm, js), (bm, bs) = stat(joint, col), stat(MARGINAL, col)
        met = jm + js < bm - bs
        out.append(
            (
                f"joint < joined on {col}, outside the seed spread",
                met,
                f"{jm:.3f} ± {js:.3f} vs {bm:.3f} ± {bs:.3f}",
            )
        )
    (jm, _), (bm, _) = stat(joint, "actorCR@6"), stat(MARGINAL, "actorCR@6")
    floor = (
        f"; the recorded future's own: {results[RECORDED]['test']['actorCR@6']:.3f}"
        if RECORDED in results
        else ""
    )
    out.append(("joint actorCR@6 <= half the joined", jm <= bm / 2, f"{jm:.3f} vs {bm:.3f}{floor}"))
    for k in FOCAL:
        (jm, js) = _stats([r["focal"]["test"][k] for r in results[joint]])
        (bm, bs) = _stats([r["focal"]["test"][k] for r in results[MARGINAL]])
        met = abs(jm - bm) <= max(js, bs)
        out.append(
            (
                f"focal {k} within the seed spread of the marginal model's",
                met,
                f"{jm:.2f} ± {js:.2f} vs {bm:.2f} ± {bs:.2f}",
            )
        )
    return out


def report(results: dict[str, list[dict]], argv_line: str) -> str:
    lines = [
        "# The multi-agent track: joint worlds",
        "",
        f"`{argv_line}`. K = 6 worlds of each scene's focal and scored tracks (those whose "
        "whole future is known are scored), the leaderboard's world metrics "
        "(`hgcrn_jax.world_metrics`, equal to av2 0.3.6's); the default recipe's size "
        "(the tiny preset, 8 epochs, the embedded data). The joined worlds' probabilities "
        "are the mean of the actors' mode-k probabilities before the single-agent "
        "top-mode ranking. `model.follow` holds each road user's modes behind the car ahead "
        "in its lane (`hgcrn_jax.model.follow`): kinematic behind that car's "
        "constant-acceleration path, world behind its mode of the same world; the "
        "`model.follow=none` rows are the same runs without it. The targets read each "
        "model as its recipe scores it (the first row of each). The recorded future, "
        "taken as one world, has no error; its actorCR is the data's own: actors of the "
        f"truth that come within {COLLISION_THRESHOLD:g} m of each other at the same step "
        "(most of them pedestrians that walk "
        "together), a floor for any forecaster that follows the truth.",
        "",
    ]
    for split in SPLITS:
        lines += table(results, split)
    lines += focal_table(results)
    for joint in JOINTS:
        checks = targets(results, joint)
        if checks:
            lines += [f"### targets (test): {joint}", "", "| target | met | numbers |"]
            lines += ["|---|---|---|"]
            lines += [f"| {t} | {'yes' if ok else '**no**'} | {n} |" for t, ok, n in checks]
            lines += [""]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from hgcrn_jax.hostenv import use_xla_flags

    use_xla_flags()
    quiet_checkpoint_logs()
    ap = parser(
        __doc__,
        seeds=[0, 1, 2],
        data=Path("data/processed/tiny"),
        runs=Path("runs/quality"),
        out=Path("experiments/results/multi_world"),
    )
    ap.add_argument(
        "--joint", nargs="+", default=list(JOINTS), choices=list(JOINTS), help="joint rows"
    )
    args = ap.parse_args(argv)
    results: dict = {}  # row -> its seeds' results; RECORDED -> split -> metrics
    for row in (MARGINAL, *args.joint):
        for seed in args.seeds:
            print(f"== {row} seed {seed}", file=sys.stderr, flush=True)
            results.setdefault(row, []).append(run_worlds(row, seed, args.data, args.runs))
    results[RECORDED] = recorded_future(args.data, quality.row_config(MARGINAL, args.seeds[0]))
    line = "python -m experiments.multi_world --seeds " + " ".join(map(str, args.seeds))
    if args.joint != list(JOINTS):
        line += " --joint " + " ".join(args.joint)
    write_results(args.out, report(results, line), results, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
