"""Mixed precision: the train step and batch-1 inference in float32 and in bfloat16
(``model.dtype``), timed alternately in one process on the same batches, so both face
the same machine state; the ratio is printed with its spread over the rounds.

    python -m experiments.bench_dtype [--data data/processed/tiny] [--preset tiny]
        [--batch 32] [--steps 10] [--rounds 5]

Use ``--data`` preprocessed at ``--preset`` (the av2 preset needs its own shards).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from experiments.report import write
from hgcrn_jax.config import override, preset
from hgcrn_jax.pipeline import fit_edge_budgets, full_budgets, pack, take
from hgcrn_jax.shards import load_split
from hgcrn_jax.training import Trainer

DTYPES = ("float32", "bfloat16")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data/processed/tiny"))
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    base = override(preset(args.preset), [f"train.batch_size={args.batch}"])
    data = load_split(args.data / "val", base.graph, base.graph_hash())
    budgets = fit_edge_budgets(data, args.batch)
    n = len(data["agent_mask"]) // args.batch
    batches = [
        pack(take(data, np.arange(i * args.batch, (i + 1) * args.batch)), budgets)
        for i in range(min(n, args.steps))
    ]
    one = take(data, np.arange(1))
    single = pack(one, full_budgets(one, 1))
    setups = {}
    for dt in DTYPES:
        trainer = Trainer(override(base, [f"model.dtype={dt}"]), 10_000)
        state = trainer.init(batches[0])
        state, parts = trainer.train_step(state, batches[0])  # compile
        jax.block_until_ready((parts, trainer.predict(state["params"], single)))
        setups[dt] = [trainer, state]
    step = {dt: [] for dt in DTYPES}
    infer = {dt: [] for dt in DTYPES}
    for r in range(args.rounds):
        for dt in DTYPES if r % 2 == 0 else DTYPES[::-1]:
            trainer, state = setups[dt]
            t = time.perf_counter()
            for b in batches:
                state, parts = trainer.train_step(state, b)
            jax.block_until_ready(parts)
            step[dt].append((time.perf_counter() - t) / len(batches))
            setups[dt][1] = state
            t = time.perf_counter()
            for _ in range(10):
                out = trainer.predict(state["params"], single)
            jax.block_until_ready(out)
            infer[dt].append((time.perf_counter() - t) / 10)
    ratio = np.array(step["float32"]) / np.array(step["bfloat16"])
    iratio = np.array(infer["float32"]) / np.array(infer["bfloat16"])
    rows = [
        {
            "dtype": dt,
            "train step ms (median)": 1e3 * float(np.median(step[dt])),
            "batch-1 ms (median)": 1e3 * float(np.median(infer[dt])),
            "rounds": args.rounds,
        }
        for dt in DTYPES
    ]
    extra = {
        "speedup of bf16, train step (mean, std)": [float(ratio.mean()), float(ratio.std())],
        "speedup of bf16, batch 1 (mean, std)": [float(iratio.mean()), float(iratio.std())],
        "preset": args.preset,
        "batch": args.batch,
    }
    write(f"dtype_{args.preset}", rows, list(rows[0]), extra)
    print(f"bf16 speedup, train step: {ratio.mean():.3f} +- {ratio.std():.3f}")
    print(f"bf16 speedup, batch 1:    {iratio.mean():.3f} +- {iratio.std():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
