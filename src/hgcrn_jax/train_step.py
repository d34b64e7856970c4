"""The compiled training step of one configuration: the model, the loss and the optax
update in one ``jax.jit`` program, data-parallel over a device mesh when asked
(``Trainer``), and the device count a configuration trains on (``num_devices``)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hgcrn_jax import schema
from hgcrn_jax.config import Config, TrainConfig
from hgcrn_jax.errors import InputError
from hgcrn_jax.model import registry
from hgcrn_jax.model.hgcrn import HGCRN
from hgcrn_jax.model.losses import across_devices
from hgcrn_jax.model.precision import forward
from hgcrn_jax.prediction import init_params, predict_fn

# what ``Trainer.put`` keeps on the host: the loop's counters, read with no device sync
HOST_KEYS = ("overflow", "scenes")


def _optimizer(t, total_steps: int) -> tuple[optax.GradientTransformation, Any]:
    """AdamW under gradient clipping, and its schedule: linear warmup from 0 (at most
    half the steps), then cosine decay to ``lr_end`` at ``total_steps``."""
    sched = optax.warmup_cosine_decay_schedule(
        0.0, t.lr, max(1, min(t.warmup_steps, total_steps // 2)), max(2, total_steps), t.lr_end
    )
    tx = optax.chain(
        optax.clip_by_global_norm(t.grad_clip), optax.adamw(sched, weight_decay=t.weight_decay)
    )
    return tx, sched


# train settings that reach the step only through its length (``total_steps``, a key of
# its own) or not at all: runs that differ in them share one compiled step
_NOT_IN_STEP = (
    "epochs",
    "max_steps",
    "checkpoint_every",
    "eval_max_batches",
    "seed",
    "input",
    "shuffle_shards",
    "budget_scenes",
)


class _Step:
    """The jitted train step of one configuration, run length and device count, built
    once per process (``_step_program``): every Trainer of that configuration calls the
    same function, so a second training in a process traces and compiles nothing."""

    def __init__(self, cfg: Config, total_steps: int, devices: int, parts: tuple) -> None:
        del parts  # part of the cache key only: a re-registered part is another program
        self.cfg, self.devices = cfg, devices
        self.tx, self.schedule = _optimizer(cfg.train, total_steps)
        self.forward = forward(HGCRN(cfg.model, cfg.graph), cfg.model.dtype)
        self.loss = registry.get("loss", cfg.train.loss)
        self.local_devices = 1  # of this process, in the mesh
        if devices == 1:
            self.jitted = jax.jit(self._train_step, donate_argnums=(0,))
        else:
            mesh = Mesh(np.asarray(jax.devices()[:devices]), ("data",))
            here = jax.process_index()
            self.local_devices = sum(d.process_index == here for d in mesh.devices.flat)
            self.replicated = NamedSharding(mesh, PartitionSpec())
            self.sharded = NamedSharding(mesh, PartitionSpec("data"))
            self.jitted = jax.jit(
                self._parallel_step,
                in_shardings=(self.replicated, self.sharded),
                out_shardings=(self.replicated, self.replicated),
                donate_argnums=(0,),
            )

    def _update(self, f, state):
        (_, parts), grads = jax.value_and_grad(f, has_aux=True)(state["params"])
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        parts = {**parts, "grad_norm": optax.tree.norm(grads)}
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, parts

    def _train_step(self, state, batch):
        inputs = schema.model_inputs(batch)
        t, radius = self.cfg.train, self.cfg.graph.lane_radius

        def f(p):
            traj, scores = self.forward(p, inputs)
            return self.loss(traj, scores, batch, t, radius)

        return self._update(f, state)

    def _parallel_step(self, state, batch):
        """The step over (D, ...) batches: each device's pack through the model and the
        loss (vmapped: XLA partitions it over the mesh), combined into the loss of the
        global batch (``model.losses.across_devices``)."""
        inputs = schema.model_inputs(batch)
        t, radius = self.cfg.train, self.cfg.graph.lane_radius

        def f(p):
            traj, scores = jax.vmap(self.forward, in_axes=(None, 0))(p, inputs)
            totals, parts = jax.vmap(lambda a, b, c: self.loss(a, b, c, t, radius))(
                traj, scores, batch
            )
            return across_devices(totals, parts, t)

        return self._update(f, state)


@functools.lru_cache(maxsize=16)
def _step_program(cfg: Config, total_steps: int, devices: int, parts: tuple) -> _Step:
    return _Step(cfg, total_steps, devices, parts)


@dataclass
class Trainer:
    """The compiled functions and optimizer of one configuration. With ``devices`` > 1
    the train step is data-parallel: batches carry a leading device axis (one pack per
    device, ``batching.pack_batch``) sharded over a ``data`` mesh axis, the state is
    replicated, and XLA inserts the gradient all-reduce; still one jitted step. In a
    multi-host job the mesh spans every process's devices and each process puts the
    packs of its own devices (``put``). Trainers of one configuration and length share
    one compiled step (``_step_program``)."""

    cfg: Config
    total_steps: int
    devices: int = 1

    def __post_init__(self) -> None:
        # an unknown part is refused here; plugins are loaded by train() or runs.load_model()
        parts = registry.resolved(self.cfg)
        self.model = HGCRN(self.cfg.model, self.cfg.graph)
        same = {f: getattr(TrainConfig, f) for f in _NOT_IN_STEP}  # the defaults
        key = replace(self.cfg, train=replace(self.cfg.train, **same))
        self._program = _step_program(key, self.total_steps, self.devices, parts)
        self.tx = self._program.tx
        self.schedule = self._program.schedule  # step -> learning rate (the log reports it)
        self.local_devices = self._program.local_devices
        if self.devices > 1:
            self.replicated = self._program.replicated
            self.sharded = self._program.sharded
        self.forward = self._program.forward  # (params, inputs) -> out
        # (state, batch on the devices, host counters left out) -> (state, loss parts)
        self.train_step = self._program.jitted
        # forecasts and scores of a packed batch (validation); the labels never reach it
        self.predict = predict_fn(self.cfg)

    def init(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        """A fresh state from one device's packed batch (replicated over the devices)."""
        params = init_params(self.cfg, batch)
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
