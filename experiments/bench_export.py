"""The deployable artifact (``hgcrn_jax.export``) against the live model: its size, the
time to load it, and batch-1 latency on a raw AV2 scenario, split into the host's part
(reading the parquet and map, building the graph, packing) and the program's call.
The live and the exported program are timed alternately in one run, so both face the
same machine state; the ratio's spread is over the alternations.

    python -m experiments.bench_export [--run-dir RUN] [--scenario DIR] [--reps 20]

Without ``--run-dir`` the shipped standard model is used.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from experiments import harness
from hgcrn_jax import pretrained, schema
from hgcrn_jax.api import Forecaster
from hgcrn_jax.batching import full_budgets, pack
from hgcrn_jax.export import export
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io.av2 import read_scenario_dir
from hgcrn_jax.serving import load_artifact

SAMPLE = Path("../shared/data/av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151")


def _call_seconds(fc: Forecaster, batch: dict, reps: int) -> list[float]:
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        traj, _ = fc.model.predict(fc.model.params, batch)
        np.asarray(traj)  # wait for the result
        out.append(time.perf_counter() - t)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(__doc__, checkpoint=None, reps=20, alternations=5, out=harness.RESULTS)
    ap.add_argument("--scenario", type=Path, default=SAMPLE)
    args = ap.parse_args(argv)
    run = args.checkpoint or pretrained.path()
    with tempfile.TemporaryDirectory() as tmp:
        art = Path(tmp) / "model.hgcrn"
        t = time.perf_counter()
        info = export(run, art)
        export_s = time.perf_counter() - t
        size_mb = art.stat().st_size / 1e6
        t = time.perf_counter()
        served = load_artifact(art)
        load_s = time.perf_counter() - t
    live = Forecaster.from_run(run)
    t = time.perf_counter()
    scen, lmap = read_scenario_dir(args.scenario)
    arrays, _ = build_graph(scen, lmap, live.cfg.graph, source=str(args.scenario))
    rows = {k: v[None] for k, v in arrays.items()}
    batch = pack(rows, full_budgets(rows, 1))
    schema.check(arrays, live.cfg.graph, str(args.scenario))
    host_s = time.perf_counter() - t
    sides = {"live": live, "export": served}
    firsts = {n: _call_seconds(fc, batch, 1)[0] for n, fc in sides.items()}
    med = harness.alternate(
        sides,
        lambda n: float(np.median(_call_seconds(sides[n], batch, args.reps))),
        args.alternations,
    )["seconds"]
    rows_out = [
        {
            "what": name,
            "batch-1 call ms (median)": harness.median_ms(med[name]),
            "first call s (compile)": firsts[name],
        }
        for name in ("live", "export")
    ]
    extra = {
        "run": str(run),
        "parameters": info["parameters"],
        "artifact MB": size_mb,
        "export s": export_s,
        "artifact load s": load_s,
        "host ms (read + graph + pack)": 1e3 * host_s,
        "export / live call ratio": harness.mean_std(med, "export", "live"),
    }
    harness.write_table("export", rows_out, list(rows_out[0]), extra, args.out)
    for k, v in extra.items():
        print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
