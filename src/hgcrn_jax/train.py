"""Train HeteroGCN: ``python -m hgcrn_jax.train --data data/processed/tiny --preset tiny``.

The whole training step (scan encoder, decoder, loss, gradients, optax update) is one
``jax.jit`` program, and so is the inference step. Checkpoints (orbax) keep the latest
state every ``train.checkpoint_every`` steps and at each epoch end, and the best by
validation brier-minFDE@6; rerunning the same command resumes from the latest one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm import tqdm

from hgcrn_jax.config import Config, add_config_args, config_from_args
from hgcrn_jax.errors import SchemaMismatchError
from hgcrn_jax.evaluation import fit_temperature, predict_split, score, softmax
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.losses import loss_fn
from hgcrn_jax.model.hgcrn import HGCRN
from hgcrn_jax.pipeline import EdgeBudgets, fit_edge_budgets, pack, take, train_batches
from hgcrn_jax.shards import load_split

CONFIG_FILE = "config.json"
BUDGETS_FILE = "edge_budgets.json"


def quiet_checkpoint_logs() -> None:
    """orbax reports every wait for a save through absl at WARNING; keep the console for
    our own lines."""
    import absl.logging

    absl.logging.set_verbosity(absl.logging.ERROR)


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite; no checkpoint of that state is written."""


@dataclass
class Trainer:
    """The compiled functions and optimizer of one configuration."""

    cfg: Config
    total_steps: int

    def __post_init__(self) -> None:
        t = self.cfg.train
        self.model = HGCRN(self.cfg.model, self.cfg.graph)
        sched = optax.warmup_cosine_decay_schedule(
            0.0,
            t.lr,
            max(1, min(t.warmup_steps, self.total_steps // 2)),
            max(2, self.total_steps),
            t.lr_end,
        )
        self.tx = optax.chain(
            optax.clip_by_global_norm(t.grad_clip), optax.adamw(sched, weight_decay=t.weight_decay)
        )
        self.train_step = jax.jit(self._train_step, donate_argnums=(0,))
        self.predict = jax.jit(self.model.apply)

    def init(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        key = jax.random.key(self.cfg.train.seed)
        params = jax.jit(self.model.init)(key, batch)
        return {
            "params": params,
            "opt_state": self.tx.init(params),
            "step": jnp.zeros((), jnp.int32),
        }

    def _train_step(self, state, batch):
        def f(p):
            traj, scores = self.model.apply(p, batch)
            return loss_fn(traj, scores, batch, self.cfg.train)

        (_, parts), grads = jax.value_and_grad(f, has_aux=True)(state["params"])
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        parts = {**parts, "grad_norm": optax.tree.norm(grads)}
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, parts


def checkpoint_managers(run: Path) -> tuple[ocp.CheckpointManager, ocp.CheckpointManager]:
    latest = ocp.CheckpointManager(
        (run / "checkpoints").absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=2, create=True),
    )
    best = ocp.CheckpointManager(
        (run / "best").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=1, create=True)
    )
    return latest, best


def save(mngr: ocp.CheckpointManager, state, meta: dict) -> None:
    step = int(state["step"])
    if step in mngr.all_steps():  # same step, newer metadata (epoch end, best)
        mngr.delete(step)
    mngr.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        force=True,
    )
    mngr.wait_until_finished()


def restore(mngr: ocp.CheckpointManager, abstract_state, step: int | None = None):
    step = mngr.latest_step() if step is None else step
    out = mngr.restore(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()
        ),
    )
    return out["state"], out["meta"]


def load_run_config(run: Path) -> tuple[Config, EdgeBudgets]:
    cfg = Config.from_dict(json.loads((run / CONFIG_FILE).read_text()))
    b = json.loads((run / BUDGETS_FILE).read_text())
    return cfg, EdgeBudgets(**b)


def prepare_run(run: Path, cfg: Config, train_data: dict[str, np.ndarray]) -> EdgeBudgets:
    """Write (or check) the run's config; fix the edge budgets once per run."""
    run.mkdir(parents=True, exist_ok=True)
    cfg_path = run / CONFIG_FILE
    if cfg_path.exists():
        old = Config.from_dict(json.loads(cfg_path.read_text()))
        if old != cfg:
            raise SchemaMismatchError(
                cfg_path,
                "the run directory holds another configuration; "
                "use a new --run-dir or the same settings",
            )
        return EdgeBudgets(**json.loads((run / BUDGETS_FILE).read_text()))
    budgets = fit_edge_budgets(train_data, cfg.train.batch_size)
    write_json_atomic(run / BUDGETS_FILE, budgets.__dict__)
    write_json_atomic(cfg_path, cfg.to_dict())
    return budgets


CALIBRATION_FILE = "calibration.json"


def validate(
    trainer: Trainer, params, val: dict[str, np.ndarray], budgets: EdgeBudgets, max_batches: int = 0
) -> dict[str, dict[str, float]]:
    traj, scores, _ = predict_split(trainer.predict, params, val, budgets, max_batches)
    return score(val, traj, softmax(scores))


def calibrate(
    trainer: Trainer, params, val: dict[str, np.ndarray], budgets: EdgeBudgets, run: Path
) -> dict[str, Any]:
    """Fit the softmax temperature on validation; report metrics with T = 1 and fitted T."""
    traj, scores, _ = predict_split(trainer.predict, params, val, budgets)
    temp = fit_temperature(val, traj, scores)
    write_json_atomic(run / CALIBRATION_FILE, {"temperature": temp, "fitted_on": "val"})
    return {
        "temperature": temp,
        "uncalibrated": score(val, traj, softmax(scores)),
        "calibrated": score(val, traj, softmax(scores / temp)),
    }


def load_temperature(run: Path) -> float:
    """The run's fitted softmax temperature (1 before calibration)."""
    path = run / CALIBRATION_FILE
    return float(json.loads(path.read_text())["temperature"]) if path.is_file() else 1.0


def train(
    cfg: Config, data_root: Path, run: Path, log=print, stop_after: int = 0
) -> dict[str, Any]:
    """Train (or resume) and return the final validation metrics. ``stop_after`` ends this
    invocation after that many steps (with a checkpoint), e.g. for a timed job slot."""
    tr = load_split(data_root / "train", cfg.graph, cfg.graph_hash())
    val = load_split(data_root / "val", cfg.graph, cfg.graph_hash())
    t = cfg.train
    n_train = len(tr["agent_mask"])
    per_epoch = n_train // t.batch_size
    if per_epoch == 0:
        raise ValueError(
            f"{data_root / 'train'}: {n_train} scenarios, fewer than one batch of {t.batch_size}"
        )
    total = per_epoch * t.epochs
    if t.max_steps:
        total = min(total, t.max_steps)
    budgets = prepare_run(run, cfg, tr)
    trainer = Trainer(cfg, total)
    first = pack(take(tr, np.arange(t.batch_size)), budgets)
    state = trainer.init(first)
    latest, best = checkpoint_managers(run)
    meta = {"epoch": 0, "batch": 0, "best": None}
    if latest.latest_step() is not None:
        state, meta = restore(latest, jax.tree.map(ocp.utils.to_shape_dtype_struct, state))
        log(
            f"resumed from step {int(state['step'])} (epoch {meta['epoch']}, batch {meta['batch']})"
        )
    log_path = run / "log.jsonl"
    t0 = time.time()
    step = int(state["step"])
    if stop_after:
        total = min(total, step + stop_after)
    while step < total:
        epoch, start = meta["epoch"], meta["batch"]
        bar = tqdm(
            total=per_epoch,
            initial=start,
            desc=f"epoch {epoch + 1}/{t.epochs}",
            unit="batch",
            file=sys.stderr,
            disable=None,
        )
        losses = []
        dropped = 0
        for i, batch in train_batches(tr, budgets, t.seed, epoch, start):
            dropped += int(batch["overflow"])
            state, parts = trainer.train_step(state, batch)
            step += 1
            loss = float(parts["loss"])
            if not np.isfinite(loss):
                raise NonFiniteLossError(
                    f"non-finite loss {loss} at step {step} (epoch {epoch + 1}, batch {i}); "
                    f"the last checkpoint (step {latest.latest_step()}) is intact"
                )
            losses.append(loss)
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}")
            meta = {**meta, "epoch": epoch, "batch": i + 1}
            if step % t.checkpoint_every == 0:
                save(latest, state, meta)
            if step >= total:
                break
        bar.close()
        epoch_done = meta["batch"] >= per_epoch
        if epoch_done:
            meta = {**meta, "epoch": epoch + 1, "batch": 0}
        res = validate(trainer, state["params"], val, budgets, t.eval_max_batches)
        b = res["model/focal"].get("brier-minFDE@6", float("inf"))
        improved = meta["best"] is None or b < meta["best"]
        if improved:
            meta = {**meta, "best": b}
        save(latest, state, meta)
        if improved:
            save(best, state, meta)
        row = {
            "step": step,
            "epoch": meta["epoch"],
            "train_loss": float(np.mean(losses)) if losses else None,
            "train_edges_dropped": dropped,
            "seconds": round(time.time() - t0, 1),
            **_flat(res),
        }
        with open(log_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        log(_line(row, res))
    latest.close()
    best.close()
    final = calibrate(trainer, state["params"], val, budgets, run)
    write_json_atomic(run / "final_val_metrics.json", final)
    before = final["uncalibrated"]["model/focal"].get("brier-minFDE@6", float("nan"))
    after = final["calibrated"]["model/focal"].get("brier-minFDE@6", float("nan"))
    log(
        f"softmax temperature fitted on val: {final['temperature']:.3g} "
        f"(focal brier-minFDE@6 {before:.2f} -> {after:.2f})"
    )
    return final


def _flat(res: dict[str, dict[str, float]]) -> dict[str, float]:
    return {f"val/{k}/{m}": v for k, d in res.items() for m, v in d.items()}


def _line(row: dict, res: dict) -> str:
    f, c = res["model/focal"], res["constant_velocity/focal"]
    return (
        f"epoch {row['epoch']} step {row['step']} loss {row['train_loss']:.3f} | val focal "
        f"minADE@6 {f.get('minADE@6', float('nan')):.2f} minFDE@6 "
        f"{f.get('minFDE@6', float('nan')):.2f} MR@6 {f.get('MR@6', float('nan')):.2f} "
        f"brier {f.get('brier-minFDE@6', float('nan')):.2f} minFDE@1 "
        f"{f.get('minFDE@1', float('nan')):.2f} (const. velocity minFDE "
        f"{c.get('minFDE@1', float('nan')):.2f})"
    )


def main(argv: list[str] | None = None) -> int:
    quiet_checkpoint_logs()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--data",
        type=Path,
        default=Path("data/processed/tiny"),
        help="preprocessed dataset root (with train/ and val/)",
    )
    ap.add_argument(
        "--run-dir",
        type=Path,
        default=Path("runs/default"),
        help="checkpoints, config and logs (runs/default)",
    )
    ap.add_argument(
        "--stop-after",
        type=int,
        default=0,
        metavar="N",
        help="stop this invocation after N steps (checkpointed; rerun resumes)",
    )
    add_config_args(ap)
    args = ap.parse_args(argv)
    cfg = config_from_args(args)
    try:
        final = train(cfg, args.data, args.run_dir, stop_after=args.stop_after)
    except (SchemaMismatchError, NonFiniteLossError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(final, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
