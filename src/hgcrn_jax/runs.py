"""A run directory: its configuration, batch budgets, softmax temperature and
checkpoints, and loading a trained model from it for inference (eval, the API).

    config.json          the full Config (one per run: another one is refused)
    edge_budgets.json    the packed-batch budgets fitted on the training split
    buckets.json         batch-1 padding budgets in a few sizes (``pipeline.fit_buckets``)
    calibration.json     the softmax and top-mode temperatures and where they were fitted
    checkpoints/, best/  orbax checkpoints (see ``checkpoints``)
    log.jsonl            one row per epoch
    environment.json     library versions, code revision and machine of each training
                         invocation (``provenance``)

A model folder (``package.py``) holds the same JSON files and, instead of checkpoints,
``params.npz``: the best parameters, pickle-free. It loads the same way.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from hgcrn_jax import schema
from hgcrn_jax.checkpoints import checkpoint_managers, close, restore
from hgcrn_jax.config import Config
from hgcrn_jax.errors import CorruptFileError, MissingFileError, SchemaMismatchError
from hgcrn_jax.fsutil import ensure_dir, write_bytes_atomic, write_json_atomic
from hgcrn_jax.model import registry
from hgcrn_jax.pipeline import EdgeBudgets, pack

CONFIG_FILE = "config.json"
BUDGETS_FILE = "edge_budgets.json"
CALIBRATION_FILE = "calibration.json"
BUCKETS_FILE = "buckets.json"
LOG_FILE = "log.jsonl"
PARAMS_FILE = "params.npz"
SEP = "/"


def flatten(tree) -> dict[str, np.ndarray]:
    """A nested dict of arrays -> {"a/b/c": array}."""
    return {
        SEP.join(str(getattr(k, "key", k)) for k in path): np.asarray(leaf)
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
    }


def unflatten(flat: dict[str, np.ndarray], like, source: Path):
    """The arrays of ``flat`` in the structure of the parameter tree ``like``; names and
    shapes must match exactly (SchemaMismatchError otherwise)."""
    want = flatten(like)
    if set(want) != set(flat):
        missing, extra = sorted(set(want) - set(flat)), sorted(set(flat) - set(want))
        raise SchemaMismatchError(
            source,
            f"the parameters do not fit the configuration (missing {missing[:3]}, "
            f"unexpected {extra[:3]})",
        )
    for k, v in want.items():
        if v.shape != flat[k].shape:
            raise SchemaMismatchError(
                source, f"parameter {k} is {flat[k].shape}, the configuration builds {v.shape}"
            )
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), [flat[k] for k in want])


def read_params(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as err:
        raise CorruptFileError(path, f"cannot read the parameters ({err})") from err


def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise MissingFileError(path, f"not a training run directory (no {what})")
    try:
        return json.loads(path.read_text())
    except RecursionError:  # the parser recurses per level of nesting
        raise CorruptFileError(path, f"{what} is not valid JSON (nested too deep)") from None
    except ValueError as err:
        raise CorruptFileError(path, f"{what} is not valid JSON ({err})") from err


def read_config(run: Path) -> Config:
    d = _read_json(run / CONFIG_FILE, "run configuration")
    try:
        return Config.from_dict(d)
    except (KeyError, TypeError, ValueError) as err:
        raise CorruptFileError(
            run / CONFIG_FILE, f"not a configuration of this version ({err})"
        ) from err


def read_budgets(run: Path) -> EdgeBudgets:
    d = _read_json(run / BUDGETS_FILE, "batch budgets")
    try:
        return EdgeBudgets(**d)
    except TypeError as err:
        raise CorruptFileError(run / BUDGETS_FILE, f"not batch budgets ({err})") from err


def load_run_config(run: Path) -> tuple[Config, EdgeBudgets]:
    return read_config(run), read_budgets(run)


def prepare_run(run: Path, cfg: Config, fit: Callable[[], EdgeBudgets]) -> EdgeBudgets:
    """Write (or check) the run's config; fix the batch budgets (``fit()``) once per run."""
    ensure_dir(run)
    cfg_path = run / CONFIG_FILE
    if cfg_path.exists():
        if read_config(run) != cfg:
            raise SchemaMismatchError(
                cfg_path,
                "the run directory holds another configuration; "
                "use a new --run-dir or the same settings",
            )
        check_plugins(run, cfg)
        return read_budgets(run)
    budgets = fit()
    write_json_atomic(run / BUDGETS_FILE, budgets.__dict__)
    keep_plugins(run, cfg)
    write_json_atomic(cfg_path, cfg.to_dict())
    return budgets


PLUGIN_DIR = "plugins"


def keep_plugins(run: Path, cfg: Config) -> None:
    """Copy the plugin files of ``cfg`` into the run, so its model can be rebuilt from
    the run directory alone (module plugins must stay importable)."""
    for p in cfg.plugins:
        if p.endswith(".py"):
            src = Path(p)
            if not src.is_file():
                raise MissingFileError(src, "plugin file not found")
            write_bytes_atomic(run / PLUGIN_DIR / src.name, src.read_bytes())


def check_plugins(run: Path, cfg: Config) -> None:
    """A resumed run must train the parts it was started with: each plugin file must
    still equal the run's copy of it."""
    for p in cfg.plugins:
        if p.endswith(".py"):
            src, kept = Path(p), run / PLUGIN_DIR / Path(p).name
            if src.is_file() and kept.is_file() and src.read_bytes() != kept.read_bytes():
                raise SchemaMismatchError(
                    src,
                    f"differs from the copy the run was started with ({kept}); "
                    "use a new --run-dir, or restore the file",
                )


def load_run_plugins(run: Path, cfg: Config) -> None:
    """Import the parts the run was built with: its copies of plugin files, and plugin
    modules by name."""
    files = [str(run / PLUGIN_DIR / Path(p).name) for p in cfg.plugins if p.endswith(".py")]
    mods = [p for p in cfg.plugins if not p.endswith(".py")]
    try:
        registry.load_plugins([*files, *mods])
    except (FileNotFoundError, ImportError) as err:
        raise MissingFileError(run / PLUGIN_DIR, f"cannot load the run's plugins ({err})") from err


def train_seconds(run: Path) -> float | None:
    """The training time of a run as its log's last row records it (summed over resumed
    invocations), or None without a log."""
    path = run / LOG_FILE
    rows = path.read_text().splitlines() if path.is_file() else []
    return float(json.loads(rows[-1])["seconds"]) if rows else None


def write_temperature(
    run: Path,
    temperature: float,
    fitted_on: str,
    step: int,
    top_mode_temperature: float | None = None,
    top_mode_fitted_on: str | None = None,
) -> None:
    """The softmax temperature of the checkpoint of ``step`` (the best one), and the
    temperature of the top mode's risk weights (``evaluation.fit_top_mode_temperature``)
    with where it was fitted."""
    body: dict = {"temperature": temperature, "fitted_on": fitted_on, "checkpoint_step": step}
    if top_mode_temperature is not None:
        body["top_mode_temperature"] = top_mode_temperature
        body["top_mode_fitted_on"] = top_mode_fitted_on
    write_json_atomic(run / CALIBRATION_FILE, body)


def write_buckets(run: Path, buckets: tuple[EdgeBudgets, ...]) -> None:
    write_json_atomic(Path(run) / BUCKETS_FILE, [b.__dict__ for b in buckets])


def read_buckets(run: Path) -> tuple[EdgeBudgets, ...]:
    """The run's batch-1 buckets; () for a run made before there were any (batch-1
    forecasts then use the full per-scenario budgets)."""
    path = Path(run) / BUCKETS_FILE
    if not path.is_file():
        return ()
    try:
        return tuple(EdgeBudgets(**d) for d in _read_json(path, "buckets"))
    except TypeError as err:
        raise CorruptFileError(path, f"not batch budgets ({err})") from err


def load_calibration(run: Path) -> tuple[float, float | None]:
    """The run's softmax temperature (1 before calibration) and its top mode's risk
    temperature (None where it was calibrated before that was fitted: the risk is then
    weighed by the probabilities themselves, as it was)."""
    path = run / CALIBRATION_FILE
    if not path.is_file():
        return 1.0, None
    body = _read_json(path, "calibration")
    try:
        top = body.get("top_mode_temperature")
        return float(body["temperature"]), None if top is None else float(top)
    except (AttributeError, KeyError, TypeError, ValueError) as err:
        raise CorruptFileError(path, f"not a calibration ({err!r})") from err


def dummy_batch(cfg: Config, budgets: EdgeBudgets) -> dict[str, np.ndarray]:
    """An empty packed batch of the run's shapes (to build parameter structures)."""
    return schema.model_inputs(pack(schema.empty_rows(cfg.graph, budgets.batch_size), budgets))


@dataclass(frozen=True)
class LoadedRun:
    """A trained run ready for inference."""

    run: Path
    cfg: Config
    budgets: EdgeBudgets
    params: Any
    temperature: float
    checkpoint: dict  # which checkpoint: kind (best | latest), step, its metadata
    top_mode_temperature: float | None = None  # load_calibration


def load_trained(run: Path, init_state) -> LoadedRun:
    """Restore the best checkpoint of ``run`` (the latest where no best was saved).
    ``init_state(cfg, budgets, batch) -> state`` builds the training-state structure the
    checkpoint is restored into."""
    run = Path(run)
    if not run.is_dir():
        raise MissingFileError(run, "run directory does not exist")
    cfg, budgets = load_run_config(run)
    load_run_plugins(run, cfg)
    try:
        registry.check(cfg)
    except ValueError as err:
        raise CorruptFileError(run / CONFIG_FILE, f"cannot build its model ({err})") from err
    temperature, top_mode_temperature = load_calibration(run)
    if (run / PARAMS_FILE).is_file():  # a model folder
        like = init_state(cfg, budgets, dummy_batch(cfg, budgets))["params"]
        params = unflatten(read_params(run / PARAMS_FILE), like, run / PARAMS_FILE)
        info = {"kind": "packaged", "step": None, "meta": {}}
        return LoadedRun(run, cfg, budgets, params, temperature, info, top_mode_temperature)
    latest, best = checkpoint_managers(run, writable=False)
    try:
        kind, mngr = ("best", best) if best.latest_step() is not None else ("latest", latest)
        if mngr.latest_step() is None:
            raise MissingFileError(run / "checkpoints", "the run has no checkpoint yet")
        state = init_state(cfg, budgets, dummy_batch(cfg, budgets))
        state, meta = restore(mngr, jax.tree.map(ocp.utils.to_shape_dtype_struct, state))
        info = {"kind": kind, "step": int(mngr.latest_step()), "meta": dict(meta)}
    finally:  # orbax's threads must end before the interpreter does
        close(latest, best)
    return LoadedRun(run, cfg, budgets, state["params"], temperature, info, top_mode_temperature)
