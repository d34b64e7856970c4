"""A run directory's files: its configuration, batch budgets, temperatures, plugins and
lock (``trained.load_model`` loads the model a run holds; ``checkpoints`` its states).

    config.json          the full Config (one per run: another one is refused)
    edge_budgets.json    the packed-batch budgets fitted on the training split
    buckets.json         batch-1 padding budgets in a few sizes (``batching.fit_buckets``)
    calibration.json     the softmax and top-mode temperatures and where they were fitted
    checkpoints/, best/  orbax checkpoints (see ``checkpoints``)
    log.jsonl            one row per epoch
    environment.json     library versions, code revision and machine of each training
                         invocation (``provenance``)
    train.lock           held (``flock``) by the training that writes the run, with its
                         pid; another training into the same directory is refused

A model folder (``package.py``) holds the same JSON files and, instead of checkpoints,
``params.npz``: the best parameters, pickle-free. It loads the same way.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from hgcrn_jax.batching import EdgeBudgets
from hgcrn_jax.checkpoints import checkpoint_managers, close, restore_newest, stored_structure
from hgcrn_jax.config import Config, override
from hgcrn_jax.errors import (
    CorruptFileError,
    MissingFileError,
    OutputError,
    SchemaMismatchError,
    UntrustedCodeError,
)
from hgcrn_jax.fsutil import ensure_dir, sha256, write_bytes_atomic, write_json_atomic
from hgcrn_jax.model import registry
from hgcrn_jax.prediction import param_structure, predict_fn
from hgcrn_jax.trained import TrainedModel, empty_batch

CONFIG_FILE = "config.json"
BUDGETS_FILE = "edge_budgets.json"
CALIBRATION_FILE = "calibration.json"
BUCKETS_FILE = "buckets.json"
LOG_FILE = "log.jsonl"
FINAL_METRICS_FILE = "final_val_metrics.json"
PARAMS_FILE = "params.npz"
LOCK_FILE = "train.lock"
SEP = "/"


def _by_name(tree) -> dict[str, Any]:
    """A nested dict's leaves by their path name, "a/b/c"."""
    return {
        SEP.join(str(getattr(k, "key", k)) for k in path): leaf
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
    }


def flatten(tree) -> dict[str, np.ndarray]:
    """A nested dict of arrays -> {"a/b/c": array}."""
    return {k: np.asarray(v) for k, v in _by_name(tree).items()}


def unflatten(flat: dict[str, np.ndarray], like, source: Path):
    """The arrays of ``flat`` in the structure of the parameter tree ``like``; names and
    shapes must match exactly (SchemaMismatchError otherwise)."""
    want = _by_name(like)  # shapes only: it may be abstract (``prediction.param_structure``)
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


@contextlib.contextmanager
def run_lock(run: Path) -> Iterator[None]:
    """Hold the run directory for one training: an exclusive ``flock`` on its
    ``train.lock``, released when the block ends or the process dies (the kernel drops
    the locks of a dead process, so a lock file left behind blocks nothing). A second
    training into the same directory is refused with an OutputError naming the holder's
    pid, before it writes anything."""
    ensure_dir(run)
    path = Path(run) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise OutputError(path, f"cannot open the run's lock ({err.strerror or err})") from err
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise OutputError(
                run,
                f"another training is writing this run directory (pid {holder}); "
                "wait for it to end or use another --run-dir",
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def prepare_run(run: Path, cfg: Config, fit: Callable[[], EdgeBudgets]) -> EdgeBudgets:
    """Write (or check) the run's config; fix the batch budgets (``fit()``) once per run.
    A run is resumed under another value of a prediction-time field (``model.top_mode``,
    ``config.PREDICTION_TIME``), which its config.json then records: the calibration
    report at its end and eval rank by it."""
    ensure_dir(run)
    cfg_path = run / CONFIG_FILE
    if cfg_path.exists():
        kept = read_config(run)
        if not kept.trains_as(cfg):
            raise SchemaMismatchError(
                cfg_path,
                "the run directory holds another configuration; "
                "use a new --run-dir or the same settings",
            )
        check_plugins(run, cfg)
        if kept != cfg:  # a prediction-time choice changed: the run is ranked as asked now
            write_json_atomic(cfg_path, cfg.to_dict())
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


def load_run_plugins(
    run: Path, cfg: Config, trust: bool = False, given: Sequence[str] = ()
) -> None:
    """Import the parts the run was built with. Opening a folder runs none of its code
    unless the user says so: its copies of plugin files are imported only with ``trust``
    (``--trust-plugins``), or are stood in for by a file the user gives (``given``,
    ``--plugin FILE``) with the same sha256; a module its config names is never imported
    from the config, only when the user gives it too (or has imported it already)."""
    if not all(isinstance(p, str) for p in cfg.plugins):
        raise CorruptFileError(run / CONFIG_FILE, f"plugins is not a list of names: {cfg.plugins}")
    files = [run / PLUGIN_DIR / Path(p).name for p in cfg.plugins if p.endswith(".py")]
    modules = {p for p in cfg.plugins if not p.endswith(".py")}
    for p in given:
        if p.endswith(".py") and not Path(p).is_file():
            raise MissingFileError(p, "plugin file not found")
    for f in files:
        if not f.is_file():
            raise MissingFileError(f, "cannot load the run's plugins (plugin file not found)")
    yours = {sha256(p) for p in given if p.endswith(".py")}
    kept = [f for f in files if sha256(f) not in yours]  # a file of yours stands in
    refused = []
    if kept and not trust:
        listed = ", ".join(f"{PLUGIN_DIR}/{_shown(f.name)} (sha256 {sha256(f)})" for f in kept)
        refused.append(
            f"opening it would run the code it holds: {listed}; read it, then pass "
            "--trust-plugins (trust_plugins=True in the API), or --plugin FILE with your "
            "own copy"
        )
    if unnamed := sorted(modules - set(given) - set(sys.modules)):
        refused.append(
            f"its config names plugin modules ({', '.join(map(_shown, unnamed))}), which are "
            "imported only when you name them: --plugin MODULE (plugins=[...] in the API)"
        )
    if refused:
        raise UntrustedCodeError(run, "; ".join(refused))
    for p in given:
        try:
            registry.load_plugins([p])
        except ImportError as err:
            raise MissingFileError(p, f"cannot import the plugin ({err})") from err
    try:
        registry.load_plugins(map(str, kept))
    except (FileNotFoundError, ImportError) as err:
        raise MissingFileError(run / PLUGIN_DIR, f"cannot load the run's plugins ({err})") from err


def _shown(name: str) -> str:
    """A name from a folder's config as one printable word."""
    return name if name.isprintable() and " " not in name else repr(name)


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
    temperature of the top mode's risk weights (``calibration.fit_top_mode_temperature``)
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


def load_model(
    run: str | Path,
    trust_plugins: bool = False,
    plugins: Sequence[str] = (),
    follow: str | None = None,
    top_mode: str | None = None,
) -> TrainedModel:
    """The run's best checkpoint (its latest where none was saved), or a model folder's
    parameters, ready to predict. The folder's plugins are imported only with
    ``trust_plugins``; ``plugins`` are the user's own (``runs.load_run_plugins``).
    ``follow`` and ``top_mode`` override the run's ``model.follow`` and
    ``model.top_mode`` (prediction-time choices)."""
    run = Path(run)
    if not run.is_dir():
        raise MissingFileError(run, "run directory does not exist")
    cfg, budgets = load_run_config(run)
    if follow is not None and follow != cfg.model.follow:
        cfg = override(cfg, [f"model.follow={follow}"])
    if top_mode is not None and top_mode != cfg.model.top_mode:
        cfg = override(cfg, [f"model.top_mode={top_mode}"])
    load_run_plugins(run, cfg, trust_plugins, plugins)
    try:
        registry.check(cfg)
    except ValueError as err:
        raise CorruptFileError(run / CONFIG_FILE, f"cannot build its model ({err})") from err
    temperature, top = load_calibration(run)
    like = param_structure(cfg, empty_batch(cfg, budgets))
    if (run / PARAMS_FILE).is_file():  # a model folder
        params = unflatten(read_params(run / PARAMS_FILE), like, run / PARAMS_FILE)
        info = {"kind": "packaged", "step": None, "meta": {}}
    else:
        params, info = _restore_best(run, like)
    return TrainedModel(
        cfg, params, predict_fn(cfg), temperature, top, read_buckets(run), budgets, run, info
    )


def _restore_best(run: Path, like) -> tuple[Any, dict]:
    latest, best = checkpoint_managers(run, writable=False)
    try:
        kind, mngr = ("best", best) if best.latest_step() is not None else ("latest", latest)
        if mngr.latest_step() is None:
            raise MissingFileError(run / "checkpoints", "the run has no checkpoint yet")
        # a training may replace the checkpoint while it is read: the newest is read
        step, state, meta = restore_newest(mngr, lambda s: stored_structure(mngr, like, s))
        return state["params"], {"kind": kind, "step": int(step), "meta": dict(meta)}
    finally:  # orbax's threads must end before the interpreter does
        close(latest, best)
