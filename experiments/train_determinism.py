"""Train one recipe twice on the same data, in fresh processes with other hash seeds, and
compare what comes out: every epoch's logged numbers and the best parameters.

    python -m experiments.train_determinism --data data/processed/tiny [--preset tiny]
        [--set KEY=VALUE ...] [--out experiments/results]

Writes ``train_determinism.md`` and ``.json``: the data fingerprints both trainings
recorded, the first epoch whose log differs (if any), and per parameter the largest
absolute difference. Exit 0 when the two runs' parameters are bit-identical, 1 otherwise.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.harness import Arg, machine, parser, write_results
from hgcrn_jax.provenance import read_environment
from hgcrn_jax.runs import LOG_FILE, PARAMS_FILE, read_params


def train_once(data: Path, run: Path, preset: str, sets: list[str], hash_seed: int) -> float:
    """``hgcrn_jax.train`` then ``hgcrn_jax.package`` in fresh processes; seconds taken."""
    env = {**os.environ, "PYTHONHASHSEED": str(hash_seed)}
    cmd = [sys.executable, "-m", "hgcrn_jax.train", "--data", str(data), "--preset", preset]
    cmd += ["--run-dir", str(run)] + [a for s in sets for a in ("--set", s)]
    t0 = time.time()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    pkg = [
        sys.executable,
        "-m",
        "hgcrn_jax.package",
        "--run-dir",
        str(run),
        "--out",
        str(run / "m"),
    ]
    subprocess.run(pkg, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.time() - t0


def log_rows(run: Path) -> list[dict]:
    """The epoch rows of a run's log without their wall-clock fields."""
    rows = [json.loads(line) for line in (run / LOG_FILE).read_text().splitlines() if line]
    return [{k: v for k, v in r.items() if "time" not in k and "second" not in k} for r in rows]


def compare_runs(a: Path, b: Path) -> dict:
    """What differs between two runs: the first differing epoch row and per parameter
    the largest absolute difference (0.0 everywhere: bit-identical)."""
    la, lb = log_rows(a), log_rows(b)
    first = next((i for i, (x, y) in enumerate(zip(la, lb)) if x != y), None)
    if first is None and len(la) != len(lb):
        first = min(len(la), len(lb))
    pa, pb = read_params(a / "m" / PARAMS_FILE), read_params(b / "m" / PARAMS_FILE)
    diffs = {
        k: float(np.max(np.abs(pa[k].astype(np.float64) - pb[k].astype(np.float64))))
        if pa[k].shape == pb[k].shape
        else float("inf")
        for k in sorted(pa.keys() & pb.keys())
    }
    same = (
        pa.keys() == pb.keys() and all(np.array_equal(pa[k], pb[k]) for k in pa) and first is None
    )
    return {
        "identical": same,
        "epochs": [len(la), len(lb)],
        "first_differing_epoch": first,
        "params_max_abs_diff": max(diffs.values(), default=0.0),
        "params_differing": sorted(k for k, v in diffs.items() if v != 0.0),
        "params_count": len(diffs),
        "data": [read_environment(r)[0].get("data") for r in (a, b)],
    }


def main(argv: list[str] | None = None) -> int:
    ap = parser(
        __doc__,
        data=Arg(required=True, help="a preprocessed dataset root"),
        preset="tiny",
        set=[],
        out=Path("experiments/results"),
    )
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hgcrn-train-check-") as tmp:
        runs = [Path(tmp) / "run1", Path(tmp) / "run2"]
        secs = [train_once(args.data, r, args.preset, args.sets, s) for r, s in zip(runs, (1, 2))]
        result = compare_runs(*runs)
    result.update({"preset": args.preset, "sets": args.sets, "seconds": secs, "machine": machine()})
    m = result["machine"]
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, XLA_FLAGS={m['xla_flags']!r}",
        "",
        f"Two trainings of preset `{args.preset}` {' '.join(args.sets)} on the same data "
        f"(fingerprints equal: {result['data'][0] == result['data'][1]}), "
        f"{result['epochs'][0]} epochs each, {secs[0]:.0f} s and {secs[1]:.0f} s.",
        "",
        "| what | result |",
        "|---|---|",
        f"| parameters bit-identical | {result['identical']} |",
        f"| first differing epoch row | {result['first_differing_epoch']} |",
        f"| largest absolute parameter difference | {result['params_max_abs_diff']:.3g} |",
        f"| parameters that differ | {len(result['params_differing'])} of "
        f"{result['params_count']} |",
    ]
    write_results(args.out / "train_determinism", "\n".join(lines) + "\n", result)
    print("\n".join(lines))
    return 0 if result["identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
