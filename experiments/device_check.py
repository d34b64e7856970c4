"""The accelerator check: the av2 preset (the paper's size) measured on one device in one
call, for a GPU slot of a few minutes, proven beforehand on the CPU by its quick mode.

    PYTHONPATH=src:. python -m experiments.device_check --device gpu [--out experiments/results]
    python -m experiments.device_check --quick --device cpu --out DIR   (what the test runs)
    make device-check [DEVICE_ARGS="--device gpu"]        (default: --quick --device cpu)

It writes ``DIR/device_<name>.json`` and ``.md`` (``<name>`` from the device kind: cpu,
h100, h200; ``_quick`` added in quick mode), rewritten after every section so a run cut
short keeps what it measured. A progress line per section gives the elapsed time. The
sections, in this order (the cheap and the most asked-for first):

- ``environment``: the device, library versions, and the measured matmul rate in float32
  and bfloat16 (random 8192^2 operands on a GPU), with NVIDIA's datasheet peaks where
  the device kind is known. On a CPU there is no datasheet figure: shares are of the
  rate measured here, and it says so.
- ``scenes``: generated scenes at AV2's density (``dense_scenes``: no data is needed on
  the device's host), their sizes beside the profile they are calibrated to and the real
  AV2 sample's.
- ``segment_ops``: the masked segment reductions of ``model/ops.py`` (segment_max, and
  segment_mean over a float32 segment_sum) against a plain ``jax.ops.segment_max`` /
  ``segment_sum`` on the edge lists of a packed batch (the operator's relations into lane
  and agent nodes), float32 and bfloat16, ids as packed, sorted and shuffled, forward and
  forward + backward. A regression of XLA's scatter shows up here by relation and layout.
- ``train_step``: the train step at batch 32 and 128, float32 and bfloat16 alternated in
  rounds (``bench_variants.alternate`` on ``harness.alternate``): median and spread over
  rounds, compile time, XLA's planned memory and the device's peak memory
  (``memory_stats``; not available on a CPU), and the share of the matmul rate reached,
  with FLOPs from XLA's cost analysis of the compiled step and from the jaxpr (scans
  expanded, ``bench_model.grad_flops``).
- ``loss_20``: the loss of both dtypes over the same 20 steps from the same state.
- ``batch1``: the batch-1 forecast per padding bucket (``batching.fit_buckets`` on the
  generated scenes), against the paper's 57 ms on an RTX 2080.
- ``projection``: one AV2 training epoch (199,908 scenarios) and the paper's recipe
  (batch 128, the preset's epochs) on 1 device (from the measured step) and on 8
  (projected from the batch-size fit, a ring all-reduce and the host's packing; said so).

``--budget-s`` (420 s by default; quick: none) stops starting compiles past the budget:
the rest is marked skipped. Quick mode runs every section on a model and graph small
enough for a loaded 2-core CPU (compiled with XLA's backend optimisation off): it proves
the script, its figures are not measurements of the preset.
"""

from __future__ import annotations

import gc
import math
import re
import resource
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, replace
from importlib import metadata
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import dense_scenes
from experiments.bench_model import grad_flops, matmul_rate, scenes
from experiments.bench_variants import alternate
from experiments.harness import Arg, add_shared, markdown, parser, samples
from hgcrn_jax import schema
from hgcrn_jax.batching import (
    BUCKET_QUANTILES,
    fit_buckets,
    fit_edge_budgets,
    pack,
    pick_bucket,
    take,
)
from hgcrn_jax.config import Config, override
from hgcrn_jax.configs import preset
from hgcrn_jax.fsutil import write_bytes_atomic, write_json_atomic
from hgcrn_jax.model import ops
from hgcrn_jax.model.hgcrn import HGCRN
from hgcrn_jax.model.precision import forward
from hgcrn_jax.provenance import environment
from hgcrn_jax.train_step import Trainer

SECTIONS = ("environment", "scenes", "segment_ops", "train_step", "loss_20", "batch1", "projection")
DTYPES = ("float32", "bfloat16")
AV2_TRAIN_SCENARIOS = 199_908
PAPER_BATCH1_MS = 57.0
PAPER_DEVICE = "NVIDIA GeForce RTX 2080"
REAL_SAMPLE = Path("../shared/data/av2")
# NVIDIA's datasheet dense peaks (no sparsity), TFLOP/s, by a part of ``device_kind``
# (the first that matches): FP32 on CUDA cores, TF32 and BF16 on tensor cores
DATASHEET = (
    ("H100 PCIe", {"fp32": 51.2, "tf32": 378.0, "bf16": 756.0}),
    ("H100 NVL", {"fp32": 60.0, "tf32": 417.5, "bf16": 835.5}),
    ("H100", {"fp32": 66.9, "tf32": 494.7, "bf16": 989.4}),  # SXM5
    ("H200", {"fp32": 66.9, "tf32": 494.7, "bf16": 989.4}),
)
NVLINK_BYTES_S = 300e9  # assumed all-reduce bus bandwidth per GPU of an 8-GPU NVLink node
# quick mode: the tiny preset made smaller still, so every section compiles in seconds
QUICK_SETS = (
    "model.hidden=8",
    "model.num_gcm_layers=1",
    "model.map_layers=1",
    "graph.num_observed=10",
    "graph.num_future=10",
)
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def device_name(dev) -> str:
    """cpu, or the model in the device kind (NVIDIA H100 80GB HBM3 -> h100)."""
    if dev.platform == "cpu":
        return "cpu"
    m = re.search(r"\b([A-Z]{1,2}\d{2,4}[A-Z]?)\b", dev.device_kind)
    name = m.group(1) if m else dev.device_kind
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or dev.platform


def pick_device(kind: str):
    """The first JAX device of ``kind`` (cpu | gpu), or None with JAX's reason."""
    try:
        return jax.devices(kind)[0], ""
    except RuntimeError as err:
        return None, str(err).splitlines()[0]


def versions() -> dict[str, str | None]:
    names = (
        "jax",
        "jaxlib",
        "jax-cuda12-plugin",
        "jax-cuda12-pjrt",
        "jax-cuda13-plugin",
        "jax-cuda13-pjrt",
        "flax",
        "optax",
        "orbax-checkpoint",
        "numpy",
    )
    out = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out


def datasheet(dev) -> dict[str, float] | None:
    if dev.platform == "cpu":
        return None
    for part, peaks in DATASHEET:
        if part in dev.device_kind:
            return peaks
    return None


def spread(xs: list[float]) -> dict[str, float]:
    """Median, min, max, p10, p90 and relative sd of ``xs`` (seconds -> ms)."""
    a = 1e3 * np.asarray(xs, np.float64)
    return {
        "ms": float(np.median(a)),
        "ms min": float(a.min()),
        "ms max": float(a.max()),
        "ms p10": float(np.percentile(a, 10)),
        "ms p90": float(np.percentile(a, 90)),
        "rel sd": float(a.std(ddof=1) / a.mean()) if len(a) > 1 else 0.0,
        "n": len(a),
    }


def copy_tree(tree):
    return jax.tree.map(jnp.copy, tree)


def flops_of(compiled) -> float | None:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) and cost else cost
    v = cost.get("flops") if isinstance(cost, dict) else None
    return float(v) if v is not None and v >= 0 else None


def planned_bytes(compiled) -> dict[str, int] | None:
    """XLA's memory plan of a compiled program: arguments, outputs, temporaries."""
    m = compiled.memory_analysis()
    if m is None:
        return None
    out = {
        k: int(getattr(m, f"{k}_size_in_bytes", 0) or 0)
        for k in ("argument", "output", "alias", "temp")
    }
    out["total"] = out["argument"] + out["output"] - out["alias"] + out["temp"]
    return out


def device_memory(dev) -> dict[str, int] | None:
    """The device allocator's counters (None on a CPU, whose devices keep none)."""
    stats = dev.memory_stats()
    if not stats:
        return None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")
    return {k: int(stats[k]) for k in keys if k in stats}


class Check:
    """One run: its settings, the report being filled, the clock and the writer."""

    def __init__(self, args, dev) -> None:
        self.args, self.dev = args, dev
        self.t0 = time.perf_counter()
        self.deadline = self.t0 + args.budget_s if args.budget_s > 0 else math.inf
        self.opts = FAST_COMPILE if args.quick else None
        sets = [*(QUICK_SETS if args.quick else ()), *args.overrides]
        self.cfg: Config = override(preset(args.preset), sets)
        self.name = "device_" + device_name(dev) + ("_quick" if args.quick else "")
        self.out = args.out / self.name
        self.rng = np.random.default_rng(0)
        is_gpu = dev.platform != "cpu"
        self.report: dict = {
            "script": "experiments.device_check",
            "run": (
                f"{'quick ' if args.quick else ''}{'accelerator' if is_gpu else 'CPU'} run on "
                f"{dev.device_kind if is_gpu else 'the host CPU (no accelerator)'}"
            ),
            "quick": args.quick,
            "device": {
                "platform": dev.platform,
                "is_gpu": is_gpu,
                "kind": dev.device_kind,
                "name": device_name(dev),
                "count": len(jax.devices(dev.platform)),
            },
            "versions": versions(),
            "settings": {
                "preset": args.preset,
                "overrides": sets,
                "density": args.density,
                "batches": args.batches,
                "rounds": args.rounds,
                "steps per round": args.steps,
                "loss steps": args.loss_steps,
                "scenes": args.scenes,
                "budget s": args.budget_s,
                "compile options": self.opts,
                "model": asdict(self.cfg.model),
            },
            "sections": dict.fromkeys(SECTIONS, "not run"),
            "elapsed s": {},
        }
        self.state0 = None  # the float32 initial training state every setup starts from
        self.rates = dict.fromkeys(DTYPES, float("nan"))  # matmul FLOP/s (environment)
        self.peaks: dict[str, float] = {}
        self.host_pack_s: dict[int, float] = {}

    # ---- bookkeeping
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def log(self, msg: str) -> None:
        print(f"[{self.elapsed():7.1f} s] {msg}", flush=True)

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def compile(self, lowered):
        return lowered.compile() if self.opts is None else lowered.compile(self.opts)

    def save(self) -> None:
        self.report["elapsed s"]["total"] = self.elapsed()
        write_json_atomic(self.out.with_suffix(".json"), self.report)
        write_bytes_atomic(self.out.with_suffix(".md"), render(self.report).encode())

    def section(self, key: str, fn: Callable[[], object]) -> None:
        if self.left() <= 0:
            self.report["sections"][key] = "skipped: past the time budget"
            self.log(f"{key}: skipped (past the {self.args.budget_s:.0f} s budget)")
            self.save()
            return
        self.log(f"{key} ...")
        t = time.perf_counter()
        try:
            out = fn()
        except Exception as err:  # one section's failure must not lose the others
            traceback.print_exc()
            msg = str(err).strip().splitlines()[0][:300] if str(err).strip() else ""
            self.report["sections"][key] = f"failed: {type(err).__name__}: {msg}"
        else:
            if out is not None:
                self.report[key] = out
            self.report["sections"][key] = "done"
        self.report["elapsed s"][key] = time.perf_counter() - t
        self.save()
        self.log(f"{key}: {self.report['sections'][key]} ({time.perf_counter() - t:.1f} s)")

    # ---- sections
    def environment(self) -> dict:
        env = environment()
        n, reps = (256, 3) if self.args.quick else (2048, 10)
        if self.report["device"]["is_gpu"]:
            n, reps = 8192, 10
        rates = {dt: matmul_rate(n, reps, dt) for dt in DTYPES}
        self.rates = rates
        sheet = datasheet(self.dev)
        self.peaks = {}  # the datasheet peak each dtype's matmuls run against
        if sheet:
            # float32 dots on tensor cores (TF32) where the measured rate says so
            tf32 = rates["float32"] / 1e12 > sheet["fp32"]
            self.peaks = {"float32": sheet["tf32" if tf32 else "fp32"], "bfloat16": sheet["bf16"]}
        return {
            **env,
            "device platform version": getattr(self.dev.client, "platform_version", None),
            "matmul": {
                "measured TFLOP/s": {dt: r / 1e12 for dt, r in rates.items()},
                "how": f"{n}^2 x {n}^2 random operands under jit, best of 3 x {reps}",
                "datasheet TFLOP/s": sheet,
                "peak used for shares": "the measured rate of the same dtype"
                + ("" if sheet else " (no datasheet figure for this device)"),
                "datasheet peak per dtype": self.peaks or None,
            },
            "memory_stats": "available" if device_memory(self.dev) else "not available",
        }

    def scenes(self) -> dict:
        g = self.cfg.graph
        self.data = dense_scenes.graphs(self.args.scenes, g, self.args.density, seed=0)
        got = dense_scenes.profile(self.data)
        real = None
        if REAL_SAMPLE.is_dir():  # read in place where it is (not on the device's host)
            real = dense_scenes.profile(scenes(self.args.preset, 1, REAL_SAMPLE))
        trunc = self.data["truncated"].sum(0)
        return {
            "generated": self.args.scenes,
            "density": self.args.density,
            "sizes (mean, sd)": got,
            "calibrated to (av2 preset)": dense_scenes.PROFILES[self.args.density],
            "real AV2 sample (av2 preset)": dense_scenes.PROFILES["sample"],
            "real AV2 sample, this preset, read here": real,
            "truncated": dict(zip(schema.TRUNCATION_FIELDS, trunc.tolist())),
        }

    def batches(self, B: int, k: int) -> tuple[list[dict], list[dict]]:
        """``k`` packed batches of ``B`` generated scenes (host and device copies), packed
        to budgets fitted on the generated scenes as training fits them."""
        n = len(self.data["agent_mask"])
        budgets = fit_edge_budgets(self.data, B)
        host = [
            pack(take(self.data, self.rng.choice(n, B, replace=n < B)), budgets) for _ in range(k)
        ]
        times = []
        for _ in range(3):
            t = time.perf_counter()
            pack(take(self.data, self.rng.choice(n, B, replace=n < B)), budgets)
            times.append(time.perf_counter() - t)
        self.host_pack_s[B] = float(np.median(times))
        return host, [jax.device_put(b) for b in host]

    def segment_ops(self) -> dict:
        B = self.args.batches[0]
        host, _ = self.batches(B, 1)
        b = host[0]
        P = b["e1"].shape[0]
        n_l, n_a = b["lane_mask"].shape[0], b["agent_slots"].shape[0]
        suc = schema.MAP_RELATIONS.index("suc")
        rels = {  # into lanes and agents from each side, and the map encoder's mean
            "e1 agent->lane": ("max", b["e1"][P - 1, 1], b["e1_mask"][P - 1], n_l),
            "e2 lane->agent": ("max", b["e1"][P - 1, 0], b["e1_mask"][P - 1], n_a),
            "e3 agent->agent": ("max", b["e3"][P - 1, 1], b["e3_mask"][P - 1], n_a),
            "e0 lane->lane": ("max", b["e0"][1], b["e0_mask"], n_l),
            "map suc lane->lane": ("sum", b["map_edges"][suc, 1], b["map_edges_mask"][suc], n_l),
        }
        if self.args.quick:
            rels = {k: v for k, v in rels.items() if k in ("e1 agent->lane", "map suc lane->lane")}
        d = self.cfg.model.hidden
        reps = 3 if self.args.quick else 30
        rows = []
        for rel, (red, seg, mask, num) in rels.items():
            if self.left() <= 0:
                rows.append({"relation": rel, "status": "skipped: past the time budget"})
                continue
            E = len(seg)
            key = np.where(mask, seg, num)
            orders = {
                "as packed": np.arange(E),
                "sorted": np.argsort(key, kind="stable"),
                "shuffled": self.rng.permutation(E),
            }
            impls = {
                "max": {
                    "ops": lambda x, s, m, num=num: ops.segment_max(x, s, m, num),
                    "jax.ops": lambda x, s, m, num=num: jax.ops.segment_max(
                        x, jnp.where(m, s, num), num_segments=num
                    ),
                },
                "sum": {
                    "ops": lambda x, s, m, num=num: ops.segment_mean(x, s, m, num),
                    "jax.ops": lambda x, s, m, num=num: jax.ops.segment_sum(
                        x, jnp.where(m, s, num), num_segments=num
                    ),
                },
            }[red]
            for dt in DTYPES:
                x = jnp.asarray(self.rng.normal(size=(E, d)), dt)
                w = jnp.asarray(self.rng.normal(size=(num, d)), dt)
                args = {
                    o: (x, jnp.asarray(seg[i]), jnp.asarray(mask[i])) for o, i in orders.items()
                }
                for impl, f in impls.items():
                    progs = {
                        "fwd": (jax.jit(f), ()),
                        "fwd+bwd": (
                            jax.jit(lambda x, s, m, w, f=f: jax.vjp(lambda y: f(y, s, m), x)[1](w)),
                            (w,),
                        ),
                    }
                    for pas, (fn, extra) in progs.items():
                        a0 = (*args["as packed"], *extra)
                        t = time.perf_counter()
                        compiled = self.compile(fn.lower(*a0))
                        compile_s = time.perf_counter() - t
                        for order, a in args.items():
                            full = (*a, *extra)
                            jax.block_until_ready(compiled(*full))
                            rows.append(
                                {
                                    "relation": rel,
                                    "reduction": red,
                                    "impl": impl,
                                    "dtype": dt,
                                    "ids": order,
                                    "pass": pas,
                                    "edges": E,
                                    "segments": num,
                                    "d": d,
                                    "compile s": compile_s,
                                    **spread(samples(compiled, *full, reps=reps)),
                                }
                            )
        # ops / jax.ops per (relation, dtype, ids, pass): above 1, ours is slower
        by = {
            (r["relation"], r["dtype"], r["ids"], r["pass"], r["impl"]): r["ms"]
            for r in rows
            if "ms" in r
        }
        for r in rows:
            if r.get("impl") == "ops":
                other = by.get((r["relation"], r["dtype"], r["ids"], r["pass"], "jax.ops"))
                r["ops / jax.ops"] = r["ms"] / other if other else None
        return {"batch": B, "rows": rows}

    def init_state(self, host_batch: dict) -> None:
        """``Trainer.init``'s state on one device (the float32 twin's parameters and the
        optimizer's state), its init compiled with the run's compile options."""
        if self.state0 is not None:
            return
        trainer = Trainer(self.cfg, 10_000)
        key, inputs = jax.random.key(self.cfg.train.seed), schema.model_inputs(host_batch)
        twin = HGCRN(replace(self.cfg.model, dtype="float32"), self.cfg.graph)
        params = self.compile(jax.jit(twin.init).lower(key, inputs))(key, inputs)
        state = {"params": params, "opt_state": trainer.tx.init(params), "step": 0}
        self.state0 = {**state, "step": jnp.zeros((), jnp.int32)}
        jax.block_until_ready(self.state0)

    def train_step(self) -> dict:
        rows: list[dict] = []
        self.report["train_step"] = {"rows": rows}
        self.losses: dict | None = None
        estimate = 0.0  # seconds the last batch size took
        for B in self.args.batches:
            if self.left() < estimate:
                rows.append({"batch": B, "status": "skipped: past the time budget"})
                self.log(f"train step, batch {B}: skipped (needs ~{estimate:.0f} s)")
                continue
            t_b = time.perf_counter()
            host, dev = self.batches(B, self.args.steps)
            self.init_state(host[0])
            setups, info = {}, {}
            for dt in DTYPES:
                cfg = override(self.cfg, [f"model.dtype={dt}"])
                trainer = Trainer(cfg, 10_000)
                state = copy_tree(self.state0)
                t = time.perf_counter()
                compiled = self.compile(trainer.train_step.lower(state, dev[0]))
                compile_s = time.perf_counter() - t
                trainer.train_step = compiled
                info[dt] = {
                    "compile s": compile_s,
                    "XLA GFLOP/step": (flops_of(compiled) or float("nan")) / 1e9,
                    "planned": planned_bytes(compiled),
                }
                setups[dt] = [trainer, state]
                self.log(f"  batch {B} {dt}: compiled in {compile_s:.1f} s")
            if self.args.batches[0] == B:
                self.losses = self.loss_run(setups, dev)
            for dt, (trainer, state) in setups.items():  # first (warm-up) call, then memory
                state, parts = trainer.train_step(state, dev[0])
                jax.block_until_ready(parts)
                setups[dt][1] = state
                info[dt]["device memory"] = device_memory(self.dev)
            step, _ = alternate(setups, dev, None, self.args.rounds)
            plain = HGCRN(replace(self.cfg.model, remat=False), self.cfg.graph)
            model_flops = grad_flops(plain, self.cfg, self.state0["params"], host[0])
            for dt in DTYPES:
                s = spread(step[dt])
                rate = self.rates[dt]
                xla = info[dt]["XLA GFLOP/step"] * 1e9
                mem = info[dt]["device memory"]
                rows.append(
                    {
                        "batch": B,
                        "dtype": dt,
                        "compile s": info[dt]["compile s"],
                        "step ms": s["ms"],
                        "step ms min": s["ms min"],
                        "step ms max": s["ms max"],
                        "rel sd": s["rel sd"],
                        "rounds": s["n"],
                        "scenes/s": 1e3 * B / s["ms"],
                        "XLA GFLOP/step": xla / 1e9,
                        "jaxpr GFLOP/step (scans expanded)": model_flops / 1e9,
                        "% of matmul rate (XLA FLOPs)": 100 * xla / (s["ms"] / 1e3) / rate,
                        "% of matmul rate (jaxpr FLOPs)": 100
                        * model_flops
                        / (s["ms"] / 1e3)
                        / rate,
                        "% of datasheet peak (jaxpr FLOPs)": (
                            100 * model_flops / (s["ms"] / 1e3) / (self.peaks[dt] * 1e12)
                            if dt in self.peaks
                            else None
                        ),
                        "planned MiB": (info[dt]["planned"] or {}).get("total", 0) / 2**20,
                        "planned temp MiB": (info[dt]["planned"] or {}).get("temp", 0) / 2**20,
                        "peak device MiB": mem["peak_bytes_in_use"] / 2**20 if mem else None,
                        "step s per round": step[dt],
                        "budgets": asdict(fit_edge_budgets(self.data, B)),
                    }
                )
            del setups, dev, host
            gc.collect()
            estimate = time.perf_counter() - t_b
            self.log(f"  batch {B}: done in {estimate:.1f} s")
            self.save()
        mem_note = (
            "peak device MiB: the allocator's running peak of the process, read after each "
            "setup's first step (a row lower than an earlier one reads as the earlier one)"
            if device_memory(self.dev)
            else "peak device memory: not available on a CPU (device.memory_stats() is "
            f"None); the host's peak RSS so far: "
            f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
        )
        return {
            "rows": rows,
            "memory": mem_note,
            "flops": "XLA's cost analysis of the compiled step (a scan's body may be counted "
            "once) and the jaxpr's matmuls with scans expanded, remat's recomputation left "
            "out; shares are of the measured matmul rate of the same dtype",
        }

    def loss_run(self, setups: dict, dev: list[dict]) -> dict:
        """Both dtypes' losses over the same steps from the same initial state."""
        out = {}
        for dt, (trainer, _) in setups.items():
            state = copy_tree(self.state0)
            losses = []
            for i in range(self.args.loss_steps):
                state, parts = trainer.train_step(state, dev[i % len(dev)])
                losses.append(float(parts["loss"]))
            out[dt] = losses
        f, b = np.asarray(out["float32"]), np.asarray(out["bfloat16"])
        rel = np.abs(b - f) / np.maximum(np.abs(f), 1e-12)
        return {
            "batch": self.args.batches[0],
            "steps": self.args.loss_steps,
            "distinct batches": len(dev),
            "losses": out,
            "final float32": float(f[-1]),
            "final bfloat16": float(b[-1]),
            "final rel diff": float(rel[-1]),
            "max rel diff": float(rel.max()),
            "all finite": bool(np.isfinite(f).all() and np.isfinite(b).all()),
        }

    def loss_20(self) -> dict:
        if getattr(self, "losses", None) is None:
            raise RuntimeError("the train step section did not reach its first batch size")
        return self.losses

    def batch1(self) -> dict:
        data = self.data
        n = len(data["agent_mask"])
        buckets = fit_buckets(data, (50.0,) if self.args.quick else BUCKET_QUANTILES)
        picks = [pick_bucket(take(data, np.array([i])), buckets) for i in range(n)]
        if self.state0 is None:
            self.init_state(pack(take(data, np.arange(1)), buckets[-1]))
        params = self.state0["params"]
        reps = 5 if self.args.quick else 50
        rows = []
        qs = (50.0,) if self.args.quick else BUCKET_QUANTILES
        labels = [f"p{q:.0f}" for q in qs][: len(buckets) - 1] + ["full"]
        estimate = 0.0
        for k, bucket in enumerate(buckets):
            members = [i for i, p in enumerate(picks) if p == bucket]
            i = members[0] if members else 0
            one = pack(take(data, np.array([i])), bucket)
            t = time.perf_counter()
            pack(take(data, np.array([i])), bucket)
            host_ms = 1e3 * (time.perf_counter() - t)
            inputs = jax.device_put(schema.model_inputs(one))
            for dt in DTYPES if k == 0 else DTYPES[:1]:  # bf16 in the commonest bucket
                if self.left() < estimate:
                    rows.append({"bucket": labels[k], "dtype": dt, "status": "skipped: budget"})
                    continue
                model = HGCRN(replace(self.cfg.model, dtype=dt), self.cfg.graph)
                fn = jax.jit(forward(model, dt))
                t = time.perf_counter()
                compiled = self.compile(fn.lower(params, inputs))
                compile_s = time.perf_counter() - t
                estimate = 1.5 * compile_s
                jax.block_until_ready(compiled(params, inputs))
                s = spread(samples(compiled, params, inputs, reps=reps))
                rows.append(
                    {
                        "bucket": labels[k],
                        "dtype": dt,
                        "share of scenes": len(members) / n,
                        "lane rows": bucket.lanes,
                        "agent rows": bucket.agents,
                        "e1 rows": bucket.e1,
                        "compile s": compile_s,
                        "ms": s["ms"],
                        "ms p10": s["ms p10"],
                        "ms p90": s["ms p90"],
                        "x paper's 57 ms": s["ms"] / PAPER_BATCH1_MS,
                        "host pack ms": host_ms,
                    }
                )
                self.log(f"  batch 1, bucket {labels[k]} {dt}: {s['ms']:.2f} ms")
        return {
            "rows": rows,
            "paper": f"{PAPER_BATCH1_MS:.0f} ms at batch 1 on an {PAPER_DEVICE}",
            "what": "the compiled forward on device-resident inputs; host pack ms is the "
            "packing of the scene on this host, before it",
            "buckets": [asdict(b) for b in buckets],
        }

    def projection(self) -> dict:
        rows = [r for r in self.report.get("train_step", {}).get("rows", []) if "step ms" in r]
        if not rows:
            raise RuntimeError("no train step was measured")
        t = self.cfg.train
        B, epochs = t.batch_size, t.epochs
        steps = AV2_TRAIN_SCENARIOS // B  # the loop drops an epoch's last partial batch
        n_params = sum(x.size for x in jax.tree.leaves(self.state0["params"]))
        allreduce_s = 2 * 7 / 8 * 4 * n_params / NVLINK_BYTES_S
        sizes = sorted(self.host_pack_s)
        pack_s = self.host_pack_s[sizes[-1]] * B / sizes[-1]  # per global batch of B
        out = []
        for dt in DTYPES:
            pts = sorted((r["batch"], r["step ms"] / 1e3) for r in rows if r["dtype"] == dt)
            if not pts:
                continue
            bs, ts = np.array([p[0] for p in pts], float), np.array([p[1] for p in pts])
            if len(pts) > 1:
                slope, icept = np.polyfit(bs, ts, 1)
                icept = max(icept, 0.0)
            else:
                slope, icept = ts[0] / bs[0], 0.0
            measured = dict(pts)
            t1 = measured.get(B, icept + slope * B)
            t8 = icept + slope * (B / 8)
            for devices, t_dev, how in (
                (1, t1, "measured" if B in measured else "extrapolated from the batch fit"),
                (8, t8 + allreduce_s, "projected"),
            ):
                epoch = steps * max(t_dev, pack_s)
                out.append(
                    {
                        "dtype": dt,
                        "devices": devices,
                        "step s": t_dev,
                        "how": how,
                        f"host pack s (batch of {B})": pack_s,
                        "epoch min (packing overlapped)": epoch / 60,
                        "epoch min (packing serial)": steps * (t_dev + pack_s) / 60,
                        f"{epochs} epochs h": epochs * epoch / 3600,
                    }
                )
        return {
            "rows": out,
            "scenarios": AV2_TRAIN_SCENARIOS,
            "batch": B,
            "steps per epoch": steps,
            "epochs": epochs,
            "parameters": int(n_params),
            "assumptions": (
                "1 device: the measured step at the batch (or the batch fit where it was not "
                "measured). 8 devices: projected, not measured: each device's step at "
                f"{B // 8} scenes from a straight-line fit of step time over the measured "
                f"batches, plus a ring all-reduce of the float32 gradients at "
                f"{NVLINK_BYTES_S / 1e9:.0f} GB/s. Packing on the host (one thread, as "
                "train.input=memory does) overlaps the device's step when the step is "
                "dispatched ahead; the serial column is the bound if it does not. "
                "Validation, checkpoints and the input's reading are left out."
            ),
        }


def render(rep: dict, segments: bool = True) -> str:
    """The markdown of a report (as far as it has got); ``segments=False`` leaves out the
    long table of the segment reductions (the summary printed at the end)."""
    d, v = rep["device"], rep["versions"]
    env = rep.get("environment") or {}
    title = d["kind"] if d["is_gpu"] else f"CPU ({env.get('cpu', 'the host')}), no accelerator"
    lines = [
        f"# Device check: {title}",
        "",
        f"{rep['run']}. `python -m experiments.device_check"
        f"{' --quick' if rep['quick'] else ''} --device {'gpu' if d['is_gpu'] else 'cpu'}`; "
        f"jax {v.get('jax')}, jaxlib {v.get('jaxlib')}"
        + "".join(f", {k} {x}" for k, x in v.items() if "cuda" in k and x)
        + f", flax {v.get('flax')}, optax {v.get('optax')}, numpy {v.get('numpy')}.",
        "",
        f"Preset {rep['settings']['preset']}"
        + (
            f" with {' '.join(rep['settings']['overrides'])}"
            if rep["settings"]["overrides"]
            else ""
        )
        + f"; scenes generated at the {rep['settings']['density']} density. Sections: "
        + ", ".join(f"{k} {s}" for k, s in rep["sections"].items())
        + f"; {rep['elapsed s'].get('total', 0):.0f} s in all.",
    ]
    if rep["quick"]:
        lines += ["", "Quick mode: a smoke test of the script, not a measurement of the preset."]
    if env:
        m = env["matmul"]
        lines += [
            "",
            "## Matmul rate",
            "",
            ", ".join(f"{k} {x:.2f} TFLOP/s" for k, x in m["measured TFLOP/s"].items())
            + f" measured ({m['how']}); datasheet: {m['datasheet TFLOP/s'] or 'none for a CPU'}"
            + f"; shares below use {m['peak used for shares']}.",
        ]
    sc = rep.get("scenes")
    if sc:
        profiles = [
            (f"generated, {sc['generated']} scenes (mean)", sc["sizes (mean, sd)"]),
            ("calibrated to (av2 preset)", sc["calibrated to (av2 preset)"]),
            ("real AV2 sample (av2 preset)", sc["real AV2 sample (av2 preset)"]),
        ]
        if sc.get("real AV2 sample, this preset, read here"):
            profiles.append(
                (
                    "real AV2 sample (this run's preset), read in place",
                    sc["real AV2 sample, this preset, read here"],
                )
            )
        rows = [{"scenes": k, **{f: round(x[0], 1) for f, x in p.items()}} for k, p in profiles]
        lines += [
            "",
            "## Scenes: rows a scene needs (e1, e3 per snapshot, map edges per relation)",
            "",
            markdown(rows, list(rows[0])),
        ]
    tr = rep.get("train_step")
    if tr:
        cols = ["batch", "dtype", "compile s", "step ms", "step ms min", "step ms max"]
        cols += ["rel sd", "scenes/s", "XLA GFLOP/step", "jaxpr GFLOP/step (scans expanded)"]
        cols += ["% of matmul rate (XLA FLOPs)", "% of matmul rate (jaxpr FLOPs)"]
        cols += ["% of datasheet peak (jaxpr FLOPs)"]
        cols += ["planned MiB", "peak device MiB", "status"]
        lines += ["", "## Train step", "", markdown(tr["rows"], cols)]
        lines += [tr.get("memory", ""), "", tr.get("flops", "")]
    ls = rep.get("loss_20")
    if ls:
        lines += [
            "",
            f"## Loss after the same {ls['steps']} steps (batch {ls['batch']})",
            "",
            f"float32 {ls['final float32']:.5f}, bfloat16 {ls['final bfloat16']:.5f}: "
            f"relative difference {ls['final rel diff']:.2e} at the end, "
            f"{ls['max rel diff']:.2e} at most; all finite: {ls['all finite']}.",
        ]
    b1 = rep.get("batch1")
    if b1:
        cols = ["bucket", "dtype", "share of scenes", "lane rows", "e1 rows", "compile s", "ms"]
        cols += ["ms p10", "ms p90", "x paper's 57 ms", "host pack ms", "status"]
        lines += [
            "",
            "## Batch-1 forecast per padding bucket",
            "",
            markdown(b1["rows"], cols),
            f"Paper: {b1['paper']}. Timed: {b1['what']}.",
        ]
    pr = rep.get("projection")
    if pr:
        lines += [
            "",
            f"## AV2 training time ({pr['scenarios']:,} scenarios, batch {pr['batch']}, "
            f"{pr['steps per epoch']} steps an epoch, {pr['epochs']} epochs)",
            "",
            markdown(pr["rows"], list(pr["rows"][0])) if pr["rows"] else "",
            pr["assumptions"],
        ]
    seg = rep.get("segment_ops") if segments else None
    if seg:
        rows = []
        for r in seg["rows"]:
            if r.get("impl") == "ops":
                other = next(
                    (
                        o["ms"]
                        for o in seg["rows"]
                        if o.get("impl") == "jax.ops"
                        and all(o[k] == r[k] for k in ("relation", "dtype", "ids", "pass"))
                    ),
                    None,
                )
                keys = ("relation", "reduction", "dtype", "ids", "pass", "edges", "segments")
                rows.append(
                    {
                        **{k: r[k] for k in keys},
                        "ops ms": r["ms"],
                        "jax.ops ms": other,
                        "ops / jax.ops": r["ops / jax.ops"],
                    }
                )
            elif "status" in r:
                rows.append(r)
        cols = ["relation", "reduction", "dtype", "ids", "pass", "edges", "segments"]
        cols += ["ops ms", "jax.ops ms", "ops / jax.ops", "status"]
        lines += [
            "",
            f"## Segment reductions (the edge lists of a packed batch of {seg['batch']})",
            "",
            "`ops`: `model/ops.py` (segment_max with its own gradient; segment_mean, a "
            "float32 segment_sum and a count); `jax.ops`: a plain segment_max / segment_sum "
            "with JAX's own gradient. Medians of the calls; ids as packed (the model's order),"
            " sorted by target, or shuffled.",
            "",
            markdown(rows, cols),
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--quick", action="store_true", help="every section, small and fast")
    ap.add_argument("--device", choices=("cpu", "gpu"), default="gpu")
    add_shared(ap, "out", Path("experiments/results"))
    add_shared(ap, "preset", Arg(help="av2 (quick: tiny, made smaller)"))
    add_shared(ap, "set", Arg([], dest="overrides", more=(("metavar", "S.F=V"),)))
    ap.add_argument("--density", choices=sorted(dense_scenes.DENSITIES), default="embedded")
    ap.add_argument("--batches", default=None, help="train batch sizes (32,128; quick 4)")
    add_shared(ap, "rounds", Arg(help="timing rounds (5; quick 2)"))
    add_shared(ap, "steps", Arg(help="steps a round (3; quick 1)"))
    ap.add_argument("--loss-steps", type=int, default=None, help="(20; quick 3)")
    add_shared(ap, "scenes", Arg(help="generated scenes (64; quick 8)"))
    ap.add_argument("--budget-s", type=float, default=None, help="(420; quick: none)")
    args = ap.parse_args(argv)
    q = args.quick
    defaults = {
        "preset": "tiny" if q else "av2",
        "batches": "4" if q else "32,128",
        "rounds": 2 if q else 5,
        "steps": 1 if q else 3,
        "loss_steps": 3 if q else 20,
        "scenes": 8 if q else 64,
        "budget_s": 0.0 if q else 420.0,
    }
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.batches = [int(b) for b in str(args.batches).split(",")]
    dev, why = pick_device(args.device)
    if dev is None:
        print(
            f"error: --device {args.device}: JAX sees no {args.device.upper()} ({why}); "
            "on a CUDA machine: pip install -e '.[cuda]'",
            file=sys.stderr,
        )
        return 2
    check = Check(args, dev)
    check.log(f"{check.report['run']}; writing {check.out}.json/.md")
    with jax.default_device(dev):
        for key in SECTIONS:
            check.section(key, getattr(check, key))
    print(render(check.report, segments=False), flush=True)
    check.log(f"wrote {check.out}.json and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
