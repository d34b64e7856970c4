"""Model speed per preset on scenes of realistic size (the embedded data):
train-step time and scenarios/s, inference latency at batch 1 and 32, compile time, peak
memory, and model FLOPs per scenario as a share of this machine's matmul rate, measured
between the timed steps (the machine's speed drifts; the highest rate is used).

FLOPs are counted two ways and both are reported: (a) analytically from the jaxpr, every
dot_general's 2*M*N*K with a scan's body multiplied by its trip count; (b) XLA's
``cost_analysis()`` of the compiled step, which counts a scan body once (so it is lower).
With remat, "model" FLOPs leave out the recomputed forward pass; "executed" count it.

    python -m experiments.bench_model [--presets tiny,av1,av2] [--steps 3]
    python -m experiments.bench_model --against REV [--presets av2] [--alternations 5] [--name ab]

``--against`` times this checkout and another git revision in one run, in turns
(``experiments/ab.py``), and prints the ratio this / REV with its spread.
"""

from __future__ import annotations

import resource
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import harness
from experiments.harness import Arg, samples
from hgcrn_jax import schema
from hgcrn_jax.batching import fit_edge_budgets, full_budgets, pack, take
from hgcrn_jax.configs import preset
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io.formats import list_any, read_any
from hgcrn_jax.model.hgcrn import HGCRN
from hgcrn_jax.model.losses import loss_fn
from hgcrn_jax.train_step import Trainer


def matmul_rate(n: int = 2048, reps: int = 10, dtype: str = "float32") -> float:
    """Measured matmul FLOP/s of this machine's default JAX device (XLA on the CPU) in
    ``dtype``, on random data (an accelerator runs a product of constants faster)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.dtype(dtype))
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    best = 0.0
    for _ in range(3):  # best of three: the rate this machine can sustain
        t = time.perf_counter()
        for _ in range(reps):
            f(a).block_until_ready()
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t))
    return best


def jaxpr_flops(jaxpr) -> float:
    """Matmul FLOPs of a (closed) jaxpr, expanding scans by their length."""
    total = 0.0
    for eqn in jaxpr.eqns:
        p = eqn.primitive.name
        if p == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            k = np.prod([lhs[i] for i in lc]) if lc else 1
            total += 2.0 * np.prod(eqn.outvars[0].aval.shape) * k
        for key, sub in eqn.params.items():
            mult = eqn.params["length"] if p == "scan" and key == "jaxpr" else 1
            for j in sub if isinstance(sub, list | tuple) else [sub]:
                inner = getattr(j, "jaxpr", j)
                if hasattr(inner, "eqns"):
                    total += mult * jaxpr_flops(inner)
    return total


def grad_flops(model: HGCRN, cfg, params, batch) -> float:
    """Matmul FLOPs of one gradient of the training loss (the jaxpr, scans expanded)."""

    def loss(p):
        return loss_fn(*model.apply(p, batch), batch, cfg.train)[0]

    return jaxpr_flops(jax.make_jaxpr(jax.grad(loss))(params).jaxpr)


def compiled_step(name: str, data: dict[str, np.ndarray], batch: int):
    """A trainer of preset ``name``, its state after one (compiling) train step on the
    first ``batch`` scenes packed to budgets fitted on ``data``, the batch, compile s."""
    b = pack(take(data, np.arange(batch)), fit_edge_budgets(data, batch))
    trainer = Trainer(preset(name), 1000)
    state = trainer.init(b)
    t = time.perf_counter()
    state, parts = trainer.train_step(state, b)
    jax.block_until_ready(parts)
    return trainer, state, b, time.perf_counter() - t


def scenes(name: str, n: int, data_root: Path) -> dict[str, np.ndarray]:
    cfg = preset(name).graph
    rows = []
    for d in list_any(data_root)[:n]:
        scen, lmap = read_any(d)
        rows.append(build_graph(scen, lmap, cfg)[0])
    return schema.stack(rows, cfg)


def timed(f, *args, reps: int) -> float:
    return float(np.median(samples(f, *args, reps=reps)))


def bench(name: str, data: dict[str, np.ndarray], batch: int, steps: int) -> dict:
    cfg = preset(name)
    trainer, state, b, compile_s = compiled_step(name, data, batch)
    # this shared machine's speed drifts by tens of percent within minutes: the matmul
    # rate is measured between the timed steps, and the highest is used (conservative)
    times, rates = [], [matmul_rate()]
    for _ in range(steps):
        t = time.perf_counter()
        state, parts = trainer.train_step(state, b)
        jax.block_until_ready(parts)
        times.append(time.perf_counter() - t)
        rates.append(matmul_rate())
    step_s = float(np.median(times))
    rate = max(rates)

    executed = grad_flops(trainer.model, cfg, state["params"], b)
    if cfg.model.remat:  # model FLOPs exclude the forward pass that remat recomputes
        plain = HGCRN(replace(cfg.model, remat=False), cfg.graph)
        flops_step = grad_flops(plain, cfg, state["params"], b)
    else:
        flops_step = executed
    xla = trainer.train_step.lower(state, b).compile().cost_analysis()
    xla = xla[0] if isinstance(xla, list) else xla
    xla_flops = float(xla.get("flops", float("nan"))) if xla else float("nan")
    one = pack(take(data, np.arange(1)), full_budgets(data, 1))
    trainer.predict(state["params"], one)  # compile
    lat1 = timed(trainer.predict, state["params"], one, reps=10)
    b32 = pack(
        take(data, np.arange(min(32, len(data["agent_mask"])))),
        fit_edge_budgets(data, min(32, len(data["agent_mask"]))),
    )
    trainer.predict(state["params"], b32)
    lat32 = timed(trainer.predict, state["params"], b32, reps=3)
    return {
        "preset": name,
        "batch": batch,
        "hidden": cfg.model.hidden,
        "gcm layers": cfg.model.num_gcm_layers,
        "snapshots": cfg.graph.num_snapshots,
        "agents/scene": float(data["agent_mask"].sum(1).mean()),
        "lanes/scene": float(data["lane_mask"].sum(1).mean()),
        "compile s": compile_s,
        "train step s": step_s,
        "train scen/s": batch / step_s,
        "infer b1 ms": 1000 * lat1,
        "infer b32 ms": 1000 * lat32,
        "remat": cfg.model.remat,
        "GFLOP/scen (train)": flops_step / batch / 1e9,
        "executed GFLOP/scen": executed / batch / 1e9,
        "XLA GFLOP/step (scan once)": xla_flops / 1e9,
        "matmul GFLOP/s": rate / 1e9,
        "% of matmul rate": 100 * flops_step / step_s / rate,
        "% executed": 100 * executed / step_s / rate,
        "peak RSS MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main(argv: list[str] | None = None) -> int:
    ap = harness.parser(
        __doc__,
        data=Path("data/sim/val"),
        presets="tiny,av1,av2",
        batch=32,
        steps=3,
        against=Arg(help="A/B against a git revision"),
        alternations=Arg(5, help="A/B turns per side (5)"),
        out=harness.RESULTS,
    )
    ap.add_argument("--name", default="ab", help="--against's table: OUT/NAME.md and .json")
    args = ap.parse_args(argv)
    if args.against:
        return against(args)
    rows = []
    for name in args.presets.split(","):
        data = scenes(name, max(args.batch, 32), args.data)
        rows.append(bench(name, data, args.batch, args.steps))
        print(rows[-1])
    cols = list(rows[0])
    harness.write_table(
        "model",
        rows,
        cols,
        {
            "matmul": "float32 2048^2 x 2048^2 under jit, best of 3 x 10, measured between "
            "each preset's timed steps; the highest is the row's rate",
            "reference": "LaneGCN official code on a 2-core CPU: 67 ms "
            "batch-1 inference, 8.2-8.9 s batch-32 step",
        },
        args.out,
    )
    return 0


def against(args) -> int:
    from experiments.ab import compare

    rows = []
    for name in args.presets.split(","):
        res = compare(args.against, name, args.data, args.batch, args.alternations, args.steps)
        for mode, m in res["modes"].items():
            rows.append(
                {
                    "preset": name,
                    "mode": f"train step (batch {args.batch})" if mode == "train" else "infer b1",
                    "this s (median)": float(np.median(m["this s"])),
                    f"{args.against} s (median)": float(np.median(m["rev s"])),
                    "ratio this/rev": m["ratio mean"],
                    "ratio sd": m["ratio std"],
                    "ratio min": m["ratio min"],
                    "ratio max": m["ratio max"],
                    "alternations": args.alternations,
                }
            )
        commit = res["commit"]
    harness.write_table(
        args.name, rows, list(rows[0]), {"against": args.against, "commit": commit}, args.out
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
