"""The training library: the compiled step, the epoch loop with orbax checkpoints and
resume, validation and the softmax-temperature calibration. ``train.py`` is its CLI.

The whole training step (scan encoder, decoder, loss, gradients, optax update) is one
``jax.jit`` program, and so is the inference step. Checkpoints keep the latest state every
``train.checkpoint_every`` steps and at each epoch end, and the best by validation
brier-minFDE@6; rerunning the same command resumes from the latest one. The best
checkpoint is written before any metadata records its score, and on resume the score is
read back from the best checkpoint itself, so a crash mid-save cannot lose it.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from hgcrn_jax import distributed, schema
from hgcrn_jax.checkpoints import checkpoint_managers, close, read_meta, restore, save
from hgcrn_jax.config import Config
from hgcrn_jax.errors import InputError
from hgcrn_jax.evaluation import (
    calibration_halves,
    fit_temperature,
    fit_top_mode_temperature,
    predict_split,
    probabilities,
    score,
    softmax,
)
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.input_pipeline import ShardSource, stream_batches
from hgcrn_jax.losses import across_devices
from hgcrn_jax.metric_writers import MetricWriter, NullWriter, create_writer
from hgcrn_jax.model import registry
from hgcrn_jax.model.hgcrn import HGCRN
from hgcrn_jax.model.precision import forward
from hgcrn_jax.pipeline import (
    EdgeBudgets,
    fit_buckets,
    fit_edge_budgets,
    pack,
    take,
    train_batches,
)
from hgcrn_jax.provenance import record_environment
from hgcrn_jax.runs import (
    BUCKETS_FILE,
    CALIBRATION_FILE,
    LOG_FILE,
    prepare_run,
    run_lock,
    write_buckets,
    write_temperature,
)
from hgcrn_jax.shards import load_split, split_fingerprints

FINAL_METRICS_FILE = "final_val_metrics.json"
LOG_EVERY = 20  # steps between reads of the loss from the device (no sync per step)
# what ``Trainer.put`` keeps on the host: the loop's counters, read with no device sync
HOST_KEYS = ("overflow", "scenes")


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite; no checkpoint of that state is written."""


@dataclass
class Trainer:
    """The compiled functions and optimizer of one configuration. With ``devices`` > 1
    the train step is data-parallel: batches carry a leading device axis (one pack per
    device, ``pipeline.pack_batch``) sharded over a ``data`` mesh axis, the state is
    replicated, and XLA inserts the gradient all-reduce; still one jitted step. In a
    multi-host job the mesh spans every process's devices and each process puts the
    packs of its own devices (``put``)."""

    cfg: Config
    total_steps: int
    devices: int = 1

    def __post_init__(self) -> None:
        t = self.cfg.train
        registry.check(self.cfg)  # plugins are loaded by train() or runs.load_trained()
        self.model = HGCRN(self.cfg.model, self.cfg.graph)
        self.loss = registry.get("loss", t.loss)
        sched = optax.warmup_cosine_decay_schedule(
            0.0,
            t.lr,
            max(1, min(t.warmup_steps, self.total_steps // 2)),
            max(2, self.total_steps),
            t.lr_end,
        )
        self.schedule = sched  # step -> learning rate (the training log reports it)
        self.tx = optax.chain(
            optax.clip_by_global_norm(t.grad_clip), optax.adamw(sched, weight_decay=t.weight_decay)
        )
        self.local_devices = 1  # of this process, in the mesh
        if self.devices == 1:
            self.train_step = jax.jit(self._train_step, donate_argnums=(0,))
        else:
            mesh = Mesh(np.asarray(jax.devices()[: self.devices]), ("data",))
            here = jax.process_index()
            self.local_devices = sum(d.process_index == here for d in mesh.devices.flat)
            self.replicated = NamedSharding(mesh, PartitionSpec())
            self.sharded = NamedSharding(mesh, PartitionSpec("data"))
            self.train_step = jax.jit(
                self._parallel_step,
                in_shardings=(self.replicated, self.sharded),
                out_shardings=(self.replicated, self.replicated),
                donate_argnums=(0,),
            )
        self.forward = forward(self.model, self.cfg.model.dtype)  # (params, inputs) -> out
        self._apply = jax.jit(self.forward)

    def predict(self, params, batch: dict[str, np.ndarray]):
        """Forecasts and scores of a packed batch; the labels never reach the model."""
        return self._apply(params, schema.model_inputs(batch))

    def init(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        """A fresh state from one device's packed batch (replicated over the devices)."""
        key = jax.random.key(self.cfg.train.seed)
        # the parameters of the float32 twin: the same tree, initialised where every
        # layer sees float32 (in bf16 the layers' carries would change dtype mid-scan)
        twin = HGCRN(replace(self.cfg.model, dtype="float32"), self.cfg.graph)
        params = jax.jit(twin.init)(key, schema.model_inputs(batch))
        state = {
            "params": params,
            "opt_state": self.tx.init(params),
            "step": jnp.zeros((), jnp.int32),
        }
        return self.place(state)

    def put(self, batch: dict[str, np.ndarray]) -> dict:
        """A packed batch on the devices the step reads it from. With several devices it
        holds this process's packs (L, ...), which become its shards of the global (D, ...)
        batch. The loop's counters (``HOST_KEYS``: dropped edges, real scenes) are
        computed here and stay on the host, so reading them needs no device sync."""
        host = {"overflow": batch["overflow"], "scenes": int(batch["agent_mask"][..., 0].sum())}
        rest = {k: v for k, v in batch.items() if k not in HOST_KEYS}
        if self.devices == 1:
            return {**jax.device_put(rest), **host}
        if self.local_devices == 1:  # one pack, unstacked: it is this process's (1, ...)
            rest = {k: v[None] for k, v in rest.items()}
        glob = jax.make_array_from_process_local_data
        return {**{k: glob(self.sharded, v) for k, v in rest.items()}, **host}

    def step(self, state, batch: dict):
        """One train step on a batch from ``put`` (its host counters left out)."""
        return self.train_step(state, {k: v for k, v in batch.items() if k not in HOST_KEYS})

    def place(self, state):
        """The state where the train step wants it: replicated over the devices (every
        process holds the same values, so each puts its own replicas)."""
        if self.devices == 1:
            return state
        if jax.process_count() == 1:
            return jax.device_put(state, self.replicated)

        def one(x):
            if isinstance(x, jax.Array) and x.sharding == self.replicated:
                return x  # restored by orbax into the mesh already
            return jax.make_array_from_process_local_data(self.replicated, np.asarray(x))

        return jax.tree.map(one, state)

    def _train_step(self, state, batch):
        inputs = schema.model_inputs(batch)

        def f(p):
            traj, scores = self.forward(p, inputs)
            return self.loss(traj, scores, batch, self.cfg.train, self.cfg.graph.lane_radius)

        (_, parts), grads = jax.value_and_grad(f, has_aux=True)(state["params"])
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        parts = {**parts, "grad_norm": optax.tree.norm(grads)}
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, parts

    def _parallel_step(self, state, batch):
        """The step over (D, ...) batches: each device's pack through the model and the
        loss (vmapped: XLA partitions it over the mesh), combined into the loss of the
        global batch (``losses.across_devices``)."""
        inputs = schema.model_inputs(batch)
        t, radius = self.cfg.train, self.cfg.graph.lane_radius

        def f(p):
            traj, scores = jax.vmap(self.forward, in_axes=(None, 0))(p, inputs)
            totals, parts = jax.vmap(lambda a, b, c: self.loss(a, b, c, t, radius))(
                traj, scores, batch
            )
            return across_devices(totals, parts, t)

        (_, parts), grads = jax.value_and_grad(f, has_aux=True)(state["params"])
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        parts = {**parts, "grad_norm": optax.tree.norm(grads)}
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, parts


@dataclass
class TrainData:
    """This process's training scenes, loaded whole (``train.input=memory``) or streamed
    from its shards (``stream``, ``input_pipeline``); either gives an epoch's batches from
    any batch on, deterministic in (seed, epoch). In a multi-host job each process holds
    a disjoint subset of the shards (``shards.process_shards``) and packs the scenes of its
    own devices; every process takes the same number of steps per epoch (``per_epoch``:
    the fewest any process's shards fill)."""

    cfg: Config
    arrays: dict[str, np.ndarray] | None = None
    source: ShardSource | None = None
    split_dir: Path | None = None
    process_index: int = 0
    process_count: int = 1

    @staticmethod
    def open(
        split_dir: Path, cfg: Config, process_index: int = 0, process_count: int = 1
    ) -> TrainData:
        h, share = cfg.graph_hash(), (process_index, process_count)
        if cfg.train.input == "stream":
            src = ShardSource.open(split_dir, cfg.graph, h, *share)
            return TrainData(cfg, None, src, split_dir, *share)
        arrays = load_split(split_dir, cfg.graph, h, *share)
        return TrainData(cfg, arrays, None, split_dir, *share)

    @property
    def num_scenarios(self) -> int:
        """Scenes of this process."""
        return self.source.num_scenarios if self.source else len(self.arrays["agent_mask"])

    def per_epoch(self, local_batch: int) -> int:
        """Steps per epoch with ``local_batch`` scenes per process and step."""
        if self.process_count == 1:
            return self.num_scenarios // local_batch
        g, h = self.cfg.graph, self.cfg.graph_hash()
        totals = [
            ShardSource.open(self.split_dir, g, h, p, self.process_count).num_scenarios
            for p in range(self.process_count)
        ]
        return min(totals) // local_batch

    def fit_sample(self) -> dict[str, np.ndarray]:
        """What the batch budgets are fitted on: the split, or its first shards. In a
        multi-host job the first shards of the whole split, so that every process fits
        the same budgets."""
        if self.process_count > 1:
            whole = ShardSource.open(self.split_dir, self.cfg.graph, self.cfg.graph_hash())
            return whole.sample(self.cfg.train.budget_scenes)
        return self.source.sample(self.cfg.train.budget_scenes) if self.source else self.arrays

    def first_rows(self) -> dict[str, np.ndarray]:
        """One batch of scenes, to build the parameter structures from."""
        rows = self.source.sample(self.cfg.train.batch_size) if self.source else self.arrays
        return take(rows, np.arange(self.cfg.train.batch_size))

    def batches(
        self, budgets: EdgeBudgets, epoch: int, start: int, transfer=None, stop: int = 0
    ) -> Iterator[tuple[int, dict]]:
        """Batches ``start`` .. ``stop`` (0: the epoch's end) of ``epoch``. ``budgets``
        are this process's (``devices``: its own devices). ``transfer``: what is done
        with a packed batch (``Trainer.put``: onto the devices; for a stream in the
        read-ahead thread, overlapping the step)."""
        t = self.cfg.train
        if self.source is None:
            it = train_batches(self.arrays, budgets, t.seed, epoch, start)
            if transfer is not None:
                it = ((i, transfer(b)) for i, b in it)
        else:
            it = stream_batches(
                self.source, budgets, t.seed, epoch, start, t.shuffle_shards, transfer=transfer
            )
        for i, b in it:
            if stop and i >= stop:
                return
            yield i, b


def num_devices(cfg: Config) -> int:
    """The data-parallel device count of ``cfg`` (``train.devices``; 0: all of them, over
    every process of a multi-host job), refused unless it divides the batch."""
    have = jax.device_count()
    d = cfg.train.devices or have
    if d > have:
        raise InputError("train.devices", f"{d} devices asked for, {have} present")
    if jax.process_count() > 1 and d != have:
        raise InputError("train.devices", f"a multi-host job trains on all {have} devices, not {d}")
    if cfg.train.batch_size % d:
        raise InputError(
            "train.batch_size", f"{cfg.train.batch_size} scenes do not split over {d} devices"
        )
    return d


def init_state(cfg: Config, budgets: EdgeBudgets, batch: dict[str, np.ndarray]):
    """A fresh training state of ``cfg`` (what a checkpoint is restored into)."""
    return Trainer(cfg, 1).init(batch)


def validate(
    trainer: Trainer, params, val: dict[str, np.ndarray], budgets: EdgeBudgets, max_batches: int = 0
) -> dict[str, dict[str, float]]:
    traj, scores = predict_split(trainer.predict, params, val, budgets, max_batches)
    return score(val, traj, softmax(scores), trainer.cfg.graph.lane_radius)


# where calibrate fits the top-mode temperature (calibration.json's top_mode_fitted_on)
TOP_MODE_FITTED_ON = "val, all positions"


def calibrate(
    trainer: Trainer,
    params,
    val: dict[str, np.ndarray],
    budgets: EdgeBudgets,
    run: Path,
    step: int,
) -> dict[str, Any]:
    """Fit the softmax temperature of ``params`` (the checkpoint of ``step``) on one half
    of validation and report metrics with T = 1 and the fitted T on the other half, so the
    calibrated numbers are out of sample. Then fit the temperature of the top mode's risk
    weights on all of validation: one scalar that only picks among the six modes, whose
    fit on half of a small split is noisy (on the standard recipe's seeds the half-split
    fit picked factors past the held-out half's optimum); ``as_eval`` (the probabilities
    eval gives) on the other half has therefore seen T_top's fit."""
    traj, scores = predict_split(trainer.predict, params, val, budgets)
    fit, held = calibration_halves(len(traj))
    temp = fit_temperature(take(val, fit), traj[fit], scores[fit])
    top = fit_top_mode_temperature(val, traj, scores, temp)
    write_temperature(run, temp, "val, even positions", step, top, TOP_MODE_FITTED_ON)
    report = take(val, held)
    radius = trainer.cfg.graph.lane_radius
    ranked = probabilities(traj[held], scores[held], temp, trainer.cfg.model.top_mode, top)
    return {
        "temperature": temp,
        "top_mode_temperature": top,
        "checkpoint_step": step,
        "fitted_on": f"val, even positions ({len(fit)} scenarios)",
        "reported_on": f"val, odd positions ({len(held)} scenarios)",
        "uncalibrated": score(report, traj[held], softmax(scores[held]), radius),
        "calibrated": score(report, traj[held], softmax(scores[held] / temp), radius),
        "as_eval": score(report, traj[held], ranked, radius),
    }


def _fetch(pending: list[tuple[int, int, int, Any]]) -> list[float]:
    """Read pending (step, epoch, batch, device loss) entries in one host sync; raise on
    a non-finite loss."""
    values = [float(v) for v in jax.device_get([p[3] for p in pending])]
    for (step, epoch, batch, _), v in zip(pending, values):
        if not np.isfinite(v):
            raise NonFiniteLossError(
                f"non-finite loss {v} at step {step} (epoch {epoch + 1}, batch {batch}); "
                "no checkpoint of it was written"
            )
    return values


class _Progress:
    """What the steps since the last read of the losses did: the scenes they trained on
    and the wall time they took (the host's own counts: no device sync)."""

    def __init__(self, writer: MetricWriter, schedule) -> None:
        self.writer, self.schedule = writer, schedule
        self.start, self.scenes = time.perf_counter(), 0

    def report(self, pending: list, values: list[float], dropped: int) -> None:
        now = time.perf_counter()
        seconds, self.start = max(now - self.start, 1e-9), now
        step = pending[-1][0]
        self.writer.write_scalars(
            step,
            {
                "train/loss": float(np.mean(values)),
                "train/lr": float(self.schedule(step)),
                "train/edges_dropped": dropped,
                "perf/steps_per_s": len(values) / seconds,
                "perf/scenes_per_s": self.scenes / seconds,
            },
        )
        self.scenes = 0


def _flush(pending: list, bar, meta: dict, progress: _Progress | None = None) -> dict:
    """Fetch the pending losses into the epoch's running sum (kept in the checkpoint
    metadata, so a resumed epoch still reports its whole mean) and, with ``progress``,
    write them to the metric writer."""
    values = _fetch(pending)
    if values:
        bar.set_postfix(loss=f"{values[-1]:.3f}")
        if progress is not None:
            progress.report(pending, values, meta["dropped"])
    pending.clear()
    return {
        **meta,
        "loss_sum": meta["loss_sum"] + float(np.sum(values)),
        "loss_count": meta["loss_count"] + len(values),
    }


def train(
    cfg: Config, data_root: Path, run: Path, log=print, stop_after: int = 0
) -> dict[str, Any]:
    """Train (or resume) and return the final validation metrics. ``stop_after`` ends this
    invocation after that many steps (with a checkpoint), e.g. for a timed job slot. In a
    multi-host job (``distributed.initialize`` first) every process calls this with the
    same arguments; only the primary one writes the run's files and logs, and holds the
    run directory's lock for as long as it trains (``runs.run_lock``: a second training
    into the same directory is refused)."""
    try:
        registry.load_plugins(cfg.plugins)
    except (FileNotFoundError, ImportError) as err:
        raise InputError(cfg.plugins[0] if cfg.plugins else "--plugin", str(err)) from err
    registry.check(cfg)  # an unknown part is refused before any data is read
    t = cfg.train
    primary = distributed.is_primary()
    if not primary:
        log = _quiet
    n_proc, me = distributed.process_count(), distributed.process_index()
    devices = num_devices(cfg)
    tr = TrainData.open(data_root / "train", cfg, me, n_proc)
    val = load_split(data_root / "val", cfg.graph, cfg.graph_hash())
    per_epoch = tr.per_epoch(t.batch_size // n_proc)
    if per_epoch == 0:
        raise InputError(
            data_root / "train",
            f"{tr.num_scenarios} scenarios, fewer than one batch of {t.batch_size}"
            + (f" over {n_proc} processes" if n_proc > 1 else ""),
        )
    if not len(val["agent_mask"]):
        raise InputError(data_root / "val", "the validation split holds no scenario")
    total = per_epoch * t.epochs
    if t.max_steps:
        total = min(total, t.max_steps)

    sample: list[dict[str, np.ndarray]] = []  # read at most once, and only if needed

    def fit_sample() -> dict[str, np.ndarray]:
        if not sample:
            sample.append(tr.fit_sample())
        return sample[0]

    def fit() -> EdgeBudgets:
        return replace(fit_edge_budgets(fit_sample(), t.batch_size // devices), devices=devices)

    with contextlib.ExitStack() as held:
        if primary:  # the others read what it wrote (or what was there)
            held.enter_context(run_lock(run))  # one training per run directory
            budgets = prepare_run(run, cfg, fit)
            if not (run / BUCKETS_FILE).is_file():  # batch-1 inference shapes, fitted once
                write_buckets(run, fit_buckets(fit_sample()))
            # the versions this invocation trains with, and the data it trains on
            record_environment(
                run, {s: split_fingerprints(data_root / s) for s in ("train", "val")}
            )
        distributed.barrier("run directory prepared")
        if not primary:
            budgets = prepare_run(run, cfg, fit)
        if budgets.devices != devices:
            raise InputError(
                run / "edge_budgets.json",
                f"the run was started on {budgets.devices} devices, this job has {devices}; "
                f"use --set train.devices={budgets.devices}",
            )
        trainer = Trainer(cfg, total, devices)
        state = trainer.init(pack(take(tr.first_rows(), np.arange(budgets.batch_size)), budgets))
        latest, best = checkpoint_managers(run)
        writer = create_writer(run) if primary else NullWriter()
        try:
            return _loop(
                cfg,
                trainer,
                state,
                tr,
                val,
                budgets,
                run,
                (latest, best),
                writer,
                (per_epoch, total),
                log,
                stop_after,
            )
        finally:  # let orbax's background threads finish before the interpreter goes down
            close(latest, best)
            writer.close()


def _quiet(*_: Any) -> None:
    """The log of a process other than the primary one: nothing."""


def _loop(cfg, trainer, state, tr, val, budgets, run, managers, writer, steps, log, stop_after):
    t = cfg.train
    latest, best = managers
    per_epoch, total = steps
    primary = distributed.is_primary()
    local = replace(budgets, devices=trainer.local_devices)  # this process's packs
    progress = _Progress(writer, trainer.schedule)
    meta = {"epoch": 0, "batch": 0, "best": None, "loss_sum": 0.0, "loss_count": 0, "dropped": 0}
    meta["seconds"] = 0.0  # training time of the state, summed over resumed invocations
    if latest.latest_step() is not None:
        state, saved = restore(latest, jax.tree.map(ocp.utils.to_shape_dtype_struct, state))
        state = trainer.place(state)
        meta = {**meta, **saved}
        best_meta = read_meta(best)  # the score best/ really holds, whatever latest says
        meta["best"] = best_meta.get("best") if best_meta else None
        log(
            f"resumed from step {int(state['step'])} (epoch {meta['epoch']}, batch {meta['batch']})"
        )
    log_path = run / LOG_FILE
    t0, base = time.time(), float(meta["seconds"])
    step = int(state["step"])
    end = min(total, step + stop_after) if stop_after else total
    while step < end:
        epoch, start = meta["epoch"], meta["batch"]
        bar = tqdm(
            total=per_epoch,
            initial=start,
            desc=f"epoch {epoch + 1}/{t.epochs}",
            unit="batch",
            file=sys.stderr,
            disable=None if primary else True,
        )
        pending: list[tuple[int, int, int, Any]] = []

        progress.start = time.perf_counter()  # the rates leave validation time out
        for i, batch in tr.batches(local, epoch, start, transfer=trainer.put, stop=per_epoch):
            meta["dropped"] += int(np.sum(batch["overflow"]))  # this process's
            progress.scenes += batch["scenes"]  # real ones, not padding
            state, parts = trainer.step(state, batch)
            step += 1
            pending.append((step, epoch, i, parts["loss"]))
            bar.update(1)
            meta = {**meta, "epoch": epoch, "batch": i + 1}
            if len(pending) >= LOG_EVERY:
                meta = _flush(pending, bar, meta, progress)
            if step % t.checkpoint_every == 0:
                meta = _flush(pending, bar, meta, progress)  # never checkpoint a non-finite loss
                meta["seconds"] = round(base + time.time() - t0, 1)
                save(latest, state, meta)
            if step >= end:
                break
        meta = _flush(pending, bar, meta, progress)
        bar.close()
        epoch_done = meta["batch"] >= per_epoch
        params = distributed.local_copy(state["params"])
        res = validate(trainer, params, val, budgets, t.eval_max_batches)
        # one decision for all processes, so that they all save the same checkpoints
        b = distributed.from_primary(res["model/focal"].get(selection_metric(cfg), float("inf")))
        row = {
            "step": step,
            "epoch": epoch + 1 if epoch_done else epoch,
            "train_loss": meta["loss_sum"] / meta["loss_count"] if meta["loss_count"] else None,
            "train_edges_dropped": meta["dropped"],
            "seconds": round(base + time.time() - t0, 1),
            **_flat(res),
        }
        if epoch_done:
            meta = {**meta, "epoch": epoch + 1, "batch": 0, "loss_sum": 0.0, "loss_count": 0}
            meta["dropped"] = 0
        meta["seconds"] = row["seconds"]
        if meta["best"] is None or b < meta["best"]:
            meta = {**meta, "best": b, "best_step": step}
            save(best, state, meta)  # first best/, then the record of it in latest/
        save(latest, state, meta)
        if primary:
            with open(log_path, "a") as fh:
                fh.write(json.dumps(row) + "\n")
        writer.write_scalars(step, {k: v for k, v in row.items() if k.startswith("val/")})
        writer.flush()
        log(_line(row, res))
    if step < total:  # stopped by stop_after: calibrated when the run is finished
        return {"step": step, "total_steps": total, "finished": False}
    # the temperature belongs to the parameters eval and the API load: best/'s
    best_state, _ = restore(best, jax.tree.map(ocp.utils.to_shape_dtype_struct, state))
    if not primary:  # the calibration is the primary process's to fit and write
        return {"step": step, "total_steps": total, "finished": True}
    params = distributed.local_copy(best_state["params"])
    final = calibrate(trainer, params, val, budgets, run, int(best_state["step"]))
    write_json_atomic(run / FINAL_METRICS_FILE, final)
    key = selection_metric(cfg)
    before = final["uncalibrated"]["model/focal"].get(key, float("nan"))
    after = final["calibrated"]["model/focal"].get(key, float("nan"))
    one = final["uncalibrated"]["model/focal"].get("minFDE@1", float("nan"))
    ranked = final["as_eval"]["model/focal"].get("minFDE@1", float("nan"))
    log(
        f"softmax temperature of the best checkpoint (step {best_state['step']}) fitted on "
        f"half of val: {final['temperature']:.3g} (focal {key} on the other half "
        f"{before:.2f} -> {after:.2f}); top-mode temperature "
        f"{final['top_mode_temperature']:.3g} fitted on all of val (focal minFDE@1 on the "
        f"other half: most probable mode at T = 1 {one:.2f}, as eval ranks it {ranked:.2f})"
    )
    return final


def recalibrate(
    run: Path, data_root: Path, trust_plugins: bool = False, plugins: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Refit a finished run's temperatures for the checkpoint it loads for inference (its
    best), as training now does; for runs calibrated before that was so, or before the
    top-mode temperature was fitted. A model folder (``package.py``) is refitted too."""
    from hgcrn_jax.runs import load_trained

    loaded = load_trained(run, init_state, trust_plugins, plugins)
    val = load_split(data_root / "val", loaded.cfg.graph, loaded.cfg.graph_hash())
    trainer = Trainer(loaded.cfg, 1)
    step = loaded.checkpoint["step"]
    packaged = step is None  # a model folder: the step its calibration already names
    if packaged:
        step = json.loads((Path(run) / CALIBRATION_FILE).read_text())["checkpoint_step"]
    final = calibrate(trainer, loaded.params, val, loaded.budgets, Path(run), step)
    if not packaged:  # a model folder holds what it ships, no metrics file
        write_json_atomic(Path(run) / FINAL_METRICS_FILE, final)
    return final


def selection_metric(cfg: Config) -> str:
    """The validation metric the best checkpoint is chosen by (lower is better)."""
    return f"brier-minFDE@{cfg.model.num_modes}"


def _flat(res: dict[str, dict[str, float]]) -> dict[str, float]:
    return {f"val/{k}/{m}": v for k, d in res.items() for m, v in d.items()}


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _line(row: dict, res: dict) -> str:
    f, c = res["model/focal"], res["constant_velocity/focal"]
    return (
        f"epoch {row['epoch']} step {row['step']} loss {_fmt(row['train_loss'], 3)} | val focal "
        f"minADE@6 {_fmt(f.get('minADE@6'))} minFDE@6 {_fmt(f.get('minFDE@6'))} "
        f"MR@6 {_fmt(f.get('MR@6'))} brier {_fmt(f.get('brier-minFDE@6'))} "
        f"minFDE@1 {_fmt(f.get('minFDE@1'))} (const. velocity minFDE {_fmt(c.get('minFDE@1'))})"
    )
