"""Batch-1 padding buckets: the share of the rows a forecast computes that are padding,
with the full per-scenario budgets and with the run's buckets, and batch-1 latency both
ways (alternating rounds over the same scenes, after compiling every shape).

    python -m experiments.bench_buckets [--run-dir RUN] [--data data/processed/tiny/val]

Rows are lane nodes and edges (per snapshot for E1/E3, per relation for the map), the
arrays the operators' matmuls and gathers run over; their padded share is the share of
that work spent on padding. Without ``--run-dir`` the shipped standard model is used
(with buckets fitted on ``--data`` where the model has none).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from experiments import harness
from hgcrn_jax import pretrained
from hgcrn_jax.api import Forecaster
from hgcrn_jax.batching import (
    BUDGET_FIELDS,
    fit_buckets,
    full_budgets,
    pick_bucket,
    scene_sizes,
    take,
)
from hgcrn_jax.shards import load_split


def rows_of(budgets, cfg) -> int:
    per = {f: getattr(budgets, f) for f in BUDGET_FIELDS}
    return sum(v * (cfg.num_snapshots if f in ("e1", "e3") else 1) for f, v in per.items())


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(
        __doc__,
        checkpoint=None,
        data=Path("data/processed/tiny/val"),
        scenes=100,
        rounds=3,
        out=harness.RESULTS,
    )
    args = ap.parse_args(argv)
    fc = Forecaster.from_run(args.checkpoint or pretrained.path())
    g = fc.cfg.graph
    data = load_split(args.data, g, fc.cfg.graph_hash())
    n = min(args.scenes, len(data["agent_mask"]))
    data = take(data, np.arange(n))
    buckets = fc.model.buckets or fit_buckets(data)
    bucketed = replace(fc, model=replace(fc.model, buckets=buckets))
    plain = replace(fc, model=replace(fc.model, buckets=()))
    sizes = scene_sizes(data)
    real = sum(int(sizes[f].sum()) for f in BUDGET_FIELDS)
    full = full_budgets(data, 1)
    picks = [pick_bucket(take(data, np.array([i])), buckets) for i in range(n)]
    rows_full = n * rows_of(full, g)
    rows_buck = sum(rows_of(b, g) for b in picks)
    scenes = [{k: np.asarray(v[i]) for k, v in data.items()} for i in range(n)]
    for s in scenes:  # compile every shape first
        bucketed.predict_arrays(s)
    plain.predict_arrays(scenes[0])

    sides = {"full budgets": plain, "buckets": bucketed}

    def turn(name: str) -> float:
        t = time.perf_counter()
        for s in scenes:
            sides[name].predict_arrays(s)
        return (time.perf_counter() - t) / n

    times = harness.alternate(sides, turn, args.rounds)["seconds"]
    out = [
        {
            "budgets": "full per-scenario",
            "shapes": 1,
            "rows computed per scene": rows_full / n,
            "padding share": 1 - real / rows_full,
            "batch-1 ms (median of rounds)": harness.median_ms(times["full budgets"]),
        },
        {
            "budgets": "buckets",
            "shapes": len(buckets),
            "rows computed per scene": rows_buck / n,
            "padding share": 1 - real / rows_buck,
            "batch-1 ms (median of rounds)": harness.median_ms(times["buckets"]),
        },
    ]
    extra = {
        "scenes": n,
        "buckets": [b.__dict__ for b in buckets],
        "latency ratio buckets/full": harness.mean_std(times, "buckets", "full budgets"),
    }
    harness.write_table("buckets", out, list(out[0]), extra, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
