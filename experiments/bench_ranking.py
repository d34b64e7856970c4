"""Batch-1 forecast latency of a model with each top-mode ranking: the whole
``Forecaster.predict_arrays`` call (packing, the jitted forward pass, the ranking and its
anchor, ``anchor.py``) on the behaviour suite's scenes, the rankings timed in turns in
one process so both face the same machine state.

    python -m experiments.bench_ranking [--run-dir src/hgcrn_jax/pretrained/standard]
        [--a expected_error] [--b kinematic] [--reps 10] [--rounds 5] [--name ranking_cost]

Writes ``experiments/results/ranking_cost.md`` and ``.json`` (``--name``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments import harness
from hgcrn_jax import behaviour as bh
from hgcrn_jax.checkpoints import quiet_checkpoint_logs
from hgcrn_jax.cli import add_run_dir_arg


def main(argv: list[str] | None = None) -> int:
    from hgcrn_jax.api import Forecaster
    from hgcrn_jax.graph.build import build_graph
    from hgcrn_jax.runs import load_model

    quiet_checkpoint_logs()
    ap = harness.parser(__doc__, reps=10, rounds=5, out=harness.RESULTS)
    add_run_dir_arg(ap, default=Path("src/hgcrn_jax/pretrained/standard"))
    ap.add_argument("--a", default="expected_error", help="side A's model.top_mode")
    ap.add_argument("--b", default="kinematic", help="side B's model.top_mode")
    ap.add_argument("--name", default="ranking_cost", help="the table: OUT/NAME.md and .json")
    args = ap.parse_args(argv)
    sides = {how: Forecaster(load_model(args.run_dir, top_mode=how)) for how in (args.a, args.b)}
    graph = sides[args.a].model.cfg.graph
    arrays = [build_graph(c.scenario, c.lane_map, graph)[0] for c in bh.suite()]
    for fc in sides.values():  # compile every bucket first
        for a in arrays:
            fc.predict_arrays(a)

    def turn(how: str) -> float:  # the median over reps of a scene's forecast
        per = [
            sum(harness.samples(sides[how].predict_arrays, a, reps=1)[0] for a in arrays)
            / len(arrays)
            for _ in range(args.reps)
        ]
        return float(np.median(per))

    times = harness.alternate(sides, turn, args.rounds)["seconds"]
    rows = [
        {
            "model.top_mode": how,
            "batch-1 ms (median over rounds)": round(harness.median_ms(t), 2),
            "rounds": args.rounds,
        }
        for how, t in times.items()
    ]
    ratio = harness.mean_std(times, args.b, args.a)
    extra = {
        "model": str(args.run_dir),
        "scenes": f"the behaviour suite's {len(arrays)} scenes, each forecast alone",
        f"time of {args.b} over {args.a} (mean, std over rounds)": ratio,
    }
    note = (
        f"{args.b} / {args.a}, batch-1 time (mean ± std of the per-round ratios): "
        f"{ratio[0]:.3f} ± {ratio[1]:.3f}; {extra['scenes']}, model {args.run_dir}"
    )
    harness.write_table(args.name, rows, list(rows[0]), extra, args.out, note=note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
