"""The behaviour suite over trained models: hand-made scenes whose right answer the
history and the map alone decide (``hgcrn_jax.behaviour``: a free road at 5-25 m/s, a
junction ahead, braking, a parked car, a slower leader), each check with its tolerance,
for the shipped ``standard`` model, every run or model folder of ``--runs`` (by default
the default recipe's seeds in runs/quality, those that exist) and constant velocity as a
reference.

    python -m experiments.behaviour [--runs runs/quality/lane_candidates-s0 ...]

Writes ``experiments/results/behaviour.md`` and ``.json`` (``--out``); ``--plot-dir``
draws each case's forecast per model, ``--scenes`` writes the scenes as AV2 scenario
folders (``eval --data`` reads them).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, replace
from pathlib import Path

from experiments.harness import add_shared, parser, write_results
from experiments.quality import DEFAULT_ROW, row_config, run_folder
from hgcrn_jax import behaviour as bh
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.config import CHOICES
from hgcrn_jax.errors import UserError

REFERENCE = "constant velocity (reference)"
SHIPPED = "shipped standard"
UNFOLLOWED = "model.follow=none"
LEARNT = "model.top_mode=expected_error"
DEFAULT_RUNS = tuple(run_folder(Path("runs/quality"), DEFAULT_ROW, s) for s in (0, 1, 2))
# the default recipe's ranking (its run folders may hold another: quality.SCORED_ON)
DEFAULT_TOP_MODE = row_config(DEFAULT_ROW, 0).model.top_mode


def forecasters(
    runs: list[Path],
    shipped: bool,
    unfollowed: bool = False,
    learnt: bool = False,
    top_mode: dict[Path, str] | None = None,
    shipped_top_mode: str | None = None,
) -> list[tuple[str, object]]:
    """(label, forecast(scenario, lane_map)) of constant velocity and each model, ranked by
    ``top_mode[run]`` where given and not None (its own ``model.top_mode`` elsewhere); with
    ``unfollowed`` each model again with ``model.follow=none`` (the constraint's before),
    with ``learnt`` again with ``model.top_mode=expected_error`` (the anchor's before)."""
    from hgcrn_jax.api import Forecaster

    how = top_mode or {}
    out = [(REFERENCE, bh.constant_velocity_forecasts)]
    ship = lambda follow=None, top=shipped_top_mode: Forecaster.pretrained(  # noqa: E731
        follow=follow, top_mode=top
    )
    named = ([(SHIPPED, ship)] if shipped else []) + [
        (
            str(r),
            lambda follow=None, top=how.get(r), r=r: Forecaster.from_run(
                r, follow=follow, top_mode=top
            ),
        )
        for r in runs
    ]
    models = [(label, make()) for label, make in named]
    if unfollowed:
        models += [(f"{label}, {UNFOLLOWED}", make(follow="none")) for label, make in named]
    if learnt:
        models += [(f"{label}, {LEARNT}", make(top="expected_error")) for label, make in named]
    for label, fc in models:
        out.append((label, lambda s, m, fc=fc: fc.forecast_scenario(s, m, all_agents=True)))
    return out


def _fmt(x: float) -> str:
    return "off every exit lane" if math.isnan(x) else f"{x:.2f}"


def table(rows: list[dict], labels: list[str], kept: tuple[str, ...] = ()) -> list[str]:
    """The summary (a row per model; ``kept``: models whose rows come from the table
    before), the measured quantities and a row per case, check and model."""
    lines = [
        "| case | check | model | measured | tolerance | pass |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['check']} | {r['model']} | {_fmt(r['measured'])} | "
            f"{r['tolerance']} | {'pass' if r['passed'] else '**FAIL**'} |"
        )
    summary = [
        "| model | checks passed | cases passed | failed cases | measured |",
        "|---|---|---|---|---|",
    ]
    for label in labels:
        mine = [r for r in rows if r["model"] == label]
        cases = list(dict.fromkeys(r["case"] for r in mine))
        failed = [c for c in cases if not all(r["passed"] for r in mine if r["case"] == c)]
        summary.append(
            f"| {label} | {sum(r['passed'] for r in mine)} / {len(mine)} | "
            f"{len(cases) - len(failed)} / {len(cases)} | {', '.join(failed) or '-'} | "
            f"{'kept' if label in kept else 'now'} |"
        )
    quantities = ["| check | measured quantity |", "|---|---|"]
    for check, q in dict.fromkeys((r["check"], r["quantity"]) for r in rows):
        quantities.append(f"| {check} | {q} |")
    return [*summary, "", *quantities, "", *lines]


def _plot(case: bh.Case, traj, prob, label: str, outcomes, plot_dir: Path) -> None:
    from hgcrn_jax.viz import plot_scenario

    scen = case.scenario
    scen = replace(scen, focal_index=scen.track_ids.index(case.subject))  # draw the subject
    title = {o.check: o.measured for o in outcomes}
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in label)
    plot_scenario(scen, case.lane_map, traj, prob, plot_dir / f"{case.name}-{name}.png", title)


def _kept(stored: Path, measured: list[str]) -> dict[str, list[dict]]:
    """The rows of ``stored`` (a JSON this script wrote) of models other than
    ``measured``, by model, in its order (a missing measurement read back as NaN)."""
    if not stored.is_file():
        return {}
    old = json.loads(stored.read_text())
    out: dict[str, list[dict]] = {}
    for r in old["rows"]:
        if r["model"] not in measured:
            nan = r["measured"] is None
            out.setdefault(r["model"], []).append(
                {**r, "measured": math.nan if nan else r["measured"]}
            )
    return out


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(__doc__)
    ap.add_argument(
        "--runs",
        nargs="*",
        type=Path,
        default=None,
        help="runs or model folders (default: the default recipe's seeds that exist)",
    )
    ap.add_argument("--no-shipped", action="store_true", help="leave out the shipped model")
    ap.add_argument(
        "--top-mode",
        choices=CHOICES["model.top_mode"],
        default=None,
        help="rank every model's top mode so (default: the default recipe's runs as its "
        "row says, every other model by its own model.top_mode)",
    )
    ap.add_argument(
        "--learnt-rank",
        action="store_true",
        help="also measure each model with model.top_mode=expected_error (the top mode by "
        "the learnt scores alone): the kinematic anchor's before/after in one table",
    )
    ap.add_argument(
        "--without-follow",
        action="store_true",
        help="also measure each model with model.follow=none (no mode held behind its "
        "leader): the constraint's before/after in one table",
    )
    add_shared(ap, "out", Path("experiments/results/behaviour"))
    ap.add_argument("--plot-dir", type=Path, default=None, help="a figure per case and model")
    ap.add_argument("--scenes", type=Path, default=None, help="write the scenes (AV2 folders)")
    ap.add_argument(
        "--keep",
        action="store_true",
        help="keep the rows of --out's JSON of models not measured now (the runs of a "
        "recipe before a change, whose folders are gone): a before/after in one table",
    )
    args = ap.parse_args(argv)
    runs = [r for r in DEFAULT_RUNS if r.is_dir()] if args.runs is None else args.runs
    # --top-mode, else the default recipe's runs ranked as its row says (whoever names
    # them) and every other model by its own (None)
    top_mode = {r: args.top_mode or (DEFAULT_TOP_MODE if r in DEFAULT_RUNS else None) for r in runs}
    cases = bh.suite()
    try:
        if args.scenes is not None:
            from hgcrn_jax.io import av2

            for c in cases:
                av2.write_scenario_dir(c.scenario, c.lane_map, args.scenes)
        models = forecasters(
            runs,
            not args.no_shipped,
            args.without_follow,
            args.learnt_rank,
            top_mode,
            args.top_mode,
        )
        rows = []
        for label, forecast in models:
            for case in cases:
                traj, prob = forecast(case.scenario, case.lane_map)[case.subject]
                outcomes = bh.evaluate(case, traj, prob)
                rows += [{"model": label, **asdict(o)} for o in outcomes]
                if args.plot_dir is not None:
                    _plot(case, traj, prob, label, outcomes, args.plot_dir)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    labels = [label for label, _ in models]
    kept = _kept(args.out.with_suffix(".json"), labels) if args.keep else {}
    for label, old in kept.items():
        labels.append(label)
        rows += old
    lines = [
        "# The behaviour suite: hand-made scenes the history and the map alone decide",
        "",
        "`python -m experiments.behaviour"
        + (" --no-shipped" if args.no_shipped else "")
        + (" --without-follow" if args.without_follow else "")
        + (f" --top-mode {args.top_mode}" if args.top_mode else "")
        + (" --learnt-rank" if args.learnt_rank else "")
        + (" --keep" if args.keep else "")
        + (" --runs " + " ".join(map(str, runs)) if runs else "")
        + "` (`make behaviour`). The scenes and checks are `hgcrn_jax.behaviour` "
        "(its docstring says how each is built): AV2 scenarios at 10 Hz, 50 steps observed "
        "and 60 forecast, a two-way road of one 3.5 m lane each way, the AV behind the "
        "focal car, a few static objects on the sidewalk. Every model is asked for every "
        "track (`Forecaster.forecast_scenario(..., all_agents=True)`); the top mode is the "
        "most probable after the model's own ranking (`model.top_mode`); each road user's "
        "modes are held behind the car ahead in its lane as the model's `model.follow` says "
        f"(`hgcrn_jax.model.follow`; rows marked {UNFOLLOWED}: the same model without it; "
        f"rows marked {LEARNT}: the same model, its top mode by the learnt scores alone, "
        "without the kinematic anchor of `hgcrn_jax.anchor`). The default recipe's runs "
        f"are ranked as its row says (model.top_mode={DEFAULT_TOP_MODE}). "
        "The leader case's check reads the leader's "
        "constant-velocity path from its history, not the model's. Constant velocity (one "
        "mode, the last observed velocity held) is the reference: it passes the steady cases "
        "and the parked car and must fail the braking and "
        "leader ones.",
        "",
        "The summary's `measured` column says which rows were measured by this command "
        "(`now`)"
        + (
            " and which were kept from the table before (`kept`: ranked and followed as "
            "that table said, their folders' configurations then; the folders may be gone)."
            if kept
            else "."
        )
        + ("" if runs else " No default-recipe run was found."),
        "",
        *table(rows, labels, tuple(kept)),
    ]
    text = "\n".join(lines) + "\n"
    clean = [{**r, "measured": None if math.isnan(r["measured"]) else r["measured"]} for r in rows]
    cases_json = [{"case": c.name, "kind": c.kind, "subject": c.subject, **c.params} for c in cases]
    write_results(args.out, text, {"models": labels, "cases": cases_json, "rows": clean}, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
