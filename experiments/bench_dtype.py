"""Mixed precision: the train step and batch-1 inference in float32 and in bfloat16
(``model.dtype``), timed alternately in one process on the same batches, so both face
the same machine state; the ratio is printed with its spread over the rounds.

    python -m experiments.bench_dtype [--data data/processed/tiny] [--preset tiny]
        [--batch 32] [--steps 10] [--rounds 5]

Use ``--data`` preprocessed at ``--preset`` (the av2 preset needs its own shards).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from experiments.bench_variants import time_alternately, val_batches
from experiments.report import write
from hgcrn_jax.config import override, preset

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
    batches, single = val_batches(args.data, base, args.batch, args.steps)
    configs = {dt: override(base, [f"model.dtype={dt}"]) for dt in DTYPES}
    step, infer = time_alternately(configs, batches, single, args.rounds)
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
