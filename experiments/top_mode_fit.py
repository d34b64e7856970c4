"""Before/after of the top-mode temperature: the @1 forecast (``model.top_mode =
expected_error``) picks the mode of least expected endpoint error, the expectation taken
under softmax(scores / T_top). Before, T_top was the softmax temperature T fitted for the
Brier term; now training fits T_top to the top mode's endpoint error on all of val
(``calibration.fit_top_mode_temperature``, ``calibration.calibrate``). For each trained model
this fits both as training does (T on the even val scenes, T_top on all of val) and
scores val (which T_top has seen), the ``--report`` split (test) and any raw scenes both
ways, with the probabilities eval reports.

    python -m experiments.top_mode_fit --run-dir src/hgcrn_jax/pretrained/standard \\
        runs/quality/standard-s1 runs/quality/standard-s2 --real ../shared/data/av2

Writes ``experiments/results/top_mode_fit.md`` and ``.json``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.harness import Arg, add_shared, parser, write_results
from hgcrn_jax.anchor import anchor_for
from hgcrn_jax.batching import take
from hgcrn_jax.calibration import calibration_halves, fit_temperature, fit_top_mode_temperature
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.prediction import predict_split, probabilities
from hgcrn_jax.runs import load_model
from hgcrn_jax.scoring import load_data, score

COLUMNS = ("minFDE@1", "minADE@1", "brier-minFDE@6")


def compare(model_dir: Path, data: Path, report: str, real: Path | None) -> dict:
    """One model's temperatures and its focal metrics with T_top = T and the fitted one."""
    m = load_model(model_dir)
    radius = m.cfg.graph.lane_radius
    val = load_data(data / "val", m.cfg)[0]
    traj, sc = predict_split(m.predict, m.params, val, m.budgets)
    fit, _ = calibration_halves(len(traj))
    t = fit_temperature(take(val, fit), traj[fit], sc[fit])
    t_top = fit_top_mode_temperature(val, traj, sc, t)
    where = {"val": (val, traj, sc)}
    for name, path in ((report, data / report), ("real", real)):
        if path is not None:
            d = load_data(path, m.cfg)[0]
            where[name] = (d, *predict_split(m.predict, m.params, d, m.budgets))
    out = {"model": str(model_dir), "temperature": t, "top_mode_temperature": t_top}
    how = m.cfg.model.top_mode
    for name, (d, tr, s) in where.items():
        anchor = anchor_for(how, d, tr.shape[-2])
        out[name] = {
            which: score(d, tr, probabilities(tr, s, t, how, top, anchor), radius)
            for which, top in (("before", t), ("after", t_top))
        }
        out[name]["constant_velocity"] = out[name]["after"]["constant_velocity/focal"]
    return out


def _cell(rows: list[dict], split: str, which: str, col: str) -> list[float]:
    return [r[split][which]["model/focal"][col] for r in rows if split in r]


def table(rows: list[dict]) -> list[str]:
    head = "| model | T | T_top / T | split | " + " | ".join(
        f"{c} before | {c} after" for c in COLUMNS
    )
    lines = [head + " | CV minFDE |", "|---" * (4 + 2 * len(COLUMNS) + 1) + "|"]
    splits = [k for k in rows[0] if isinstance(rows[0][k], dict)]
    for split in splits:
        for r in rows:
            if split not in r:
                continue
            cells = [
                f"{r[split][w]['model/focal'][c]:.3f}" for c in COLUMNS for w in ("before", "after")
            ]
            lines.append(
                f"| {r['model']} | {r['temperature']:.3f} | "
                f"{r['top_mode_temperature'] / r['temperature']:.2f} | {split} | "
                + " | ".join(cells)
                + f" | {r[split]['constant_velocity']['minFDE@1']:.2f} |"
            )
        if len([r for r in rows if split in r]) > 1:
            cells = []
            for c in COLUMNS:
                for w in ("before", "after"):
                    v = np.asarray(_cell(rows, split, w, c))
                    cells.append(f"{v.mean():.3f} ± {v.std(ddof=1):.3f}")
            cv = rows[0][split]["constant_velocity"]["minFDE@1"]
            lines.append(f"| mean ± std | | | {split} | " + " | ".join(cells) + f" | {cv:.2f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = parser(__doc__, models=Arg(required=True), data=Path("data/processed/tiny"))
    ap.add_argument("--report", default="test", help="the other split scored (test)")
    add_shared(ap, "real", None)
    add_shared(ap, "out", Path("experiments/results/top_mode_fit"))
    args = ap.parse_args(argv)
    rows = [compare(m, args.data, args.report, args.real) for m in args.models]
    lines = [
        "# The top mode's risk temperature: T_top = T (before) against T_top fitted (after)",
        "",
        "`python -m experiments.top_mode_fit --run-dir "
        + " ".join(map(str, args.models))
        + f" --data {args.data}"
        + (f" --report {args.report}" if args.report != "test" else "")
        + (f" --real {args.real}" if args.real else "")
        + "`: T fitted on the even val scenes, T_top on all of val, as training fits them "
        "(so the val rows have seen T_top's fit; the others have not); focal agents; the @1 "
        "columns score the mode `expected_error` puts first, its risk weighed by "
        "softmax(scores / T_top). The K = 6 metrics other than the Brier term do not change.",
        "",
        *table(rows),
    ]
    text = "\n".join(lines) + "\n"
    write_results(args.out, text, rows, echo=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
