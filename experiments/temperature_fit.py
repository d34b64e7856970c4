"""Which probabilities the softmax temperature should be fitted on. Training fits T on
the plain softmax(scores / T); eval then gives the top probability to the
``expected_error`` mode, which depends on T too. This fits T both ways on the even val
scenes of each trained model (``calibration.calibration_halves``) and scores both on the
odd val scenes and on test, with the probabilities eval reports.

    python -m experiments.temperature_fit --run-dir src/hgcrn_jax/pretrained/standard \\
        runs/quality/standard-s1 --data data/processed/tiny

Writes ``experiments/results/temperature_fit.md``.
"""

from __future__ import annotations

from pathlib import Path

from experiments.harness import Arg, add_shared, parser, write_markdown
from hgcrn_jax.anchor import anchor_for
from hgcrn_jax.batching import take
from hgcrn_jax.calibration import calibration_halves, fit_temperature
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.prediction import predict_split, probabilities
from hgcrn_jax.runs import load_model
from hgcrn_jax.scoring import score
from hgcrn_jax.shards import load_split


def compare(model_dir: Path, data: Path, report: str) -> list[str]:
    """Table rows (one per way of fitting) for one trained model."""
    m = load_model(model_dir)
    how = m.cfg.model.top_mode
    split = {}
    for name in ("val", report):
        d = load_split(data / name, m.cfg.graph, m.cfg.graph_hash())
        split[name] = (d, *predict_split(m.predict, m.params, d, m.budgets))
    val, traj, sc = split["val"]
    fit, held = calibration_halves(len(traj))
    rows = []
    for fitted_on in ("probability", how):
        half = take(val, fit)
        anchor = anchor_for(fitted_on, half, traj.shape[-2])
        t = fit_temperature(half, traj[fit], sc[fit], fitted_on, anchor)
        cells = [f"{t:.3f}"]
        for d, tr, s in ((take(val, held), traj[held], sc[held]), split[report]):
            anchor = anchor_for(how, d, tr.shape[-2])
            res = score(d, tr, probabilities(tr, s, t, how, anchor=anchor))["model/focal"]
            cells += [f"{res['brier-minFDE@6']:.3f}", f"{res['minFDE@1']:.3f}"]
        what = "plain softmax (training)" if fitted_on == "probability" else f"ranked ({how})"
        rows.append(f"| {model_dir} | {what} | " + " | ".join(cells) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(__doc__, models=Arg(required=True), data=Path("data/processed/tiny"))
    ap.add_argument("--report", default="test", help="the other split scored (test)")
    add_shared(ap, "out", Path("experiments/results/temperature_fit.md"))
    args = ap.parse_args(argv)
    lines = [
        "# The softmax temperature: fitted on the plain softmax or on the ranked probabilities",
        "",
        "`python -m experiments.temperature_fit --run-dir "
        + " ".join(map(str, args.models))
        + f" --data {args.data}`: T fitted on the even val scenes, both columns scored with "
        "the probabilities eval reports (the top mode by the run's `model.top_mode`); focal "
        "agents.",
        "",
        "| model | T fitted on | T | val (odd scenes) brier-minFDE@6 | val minFDE@1 "
        f"| {args.report} brier-minFDE@6 | {args.report} minFDE@1 |",
        "|---|---|---|---|---|---|---|",
    ]
    for model_dir in args.models:
        lines += compare(model_dir, args.data, args.report)
    text = "\n".join(lines) + "\n"
    write_markdown(args.out, text, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
