"""A trained run put to use: load it for prediction, and evaluate it on a split the way
the Argoverse 2 leaderboard scores it (with a submission file and figures). Used by the
eval CLI and the Python API."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hgcrn_jax.config import Config
from hgcrn_jax.ensemble import forecast, members, predict_members
from hgcrn_jax.evaluation import (
    eligible,
    load_data,
    predict_split,
    probabilities,
    score,
    truncation,
)
from hgcrn_jax.fsutil import check_output_file, ensure_dir
from hgcrn_jax.io.formats import read_any
from hgcrn_jax.metrics import per_agent
from hgcrn_jax.pipeline import EdgeBudgets
from hgcrn_jax.runs import load_trained, read_buckets
from hgcrn_jax.submission import (
    submission_table,
    to_city,
    write_av1_submission,
    write_submission,
)
from hgcrn_jax.training import Trainer, init_state


@dataclass
class Model:
    """A trained run's configuration, parameters, compiled predictor and temperature."""

    cfg: Config
    budgets: EdgeBudgets
    params: Any
    predict: Any  # (params, packed batch) -> (trajectories, scores)
    temperature: float
    checkpoint: dict  # kind (best | latest | packaged), step and metadata of what was loaded
    buckets: tuple = ()  # batch-1 padding budgets (pipeline.fit_buckets); () for none
    top_mode_temperature: float | None = None  # of the top mode's risk (runs.load_calibration)

    def describe(self) -> str:
        c = self.checkpoint
        if c["kind"] == "packaged":
            return "the packaged parameters"
        b = c["meta"].get("best")
        score_txt = f", val focal brier-minFDE@6 {b:.3f}" if c["kind"] == "best" and b else ""
        return f"the {c['kind']} checkpoint, step {c['step']}{score_txt}"


def load_model(run: Path, trust_plugins: bool = False, plugins: Sequence[str] = ()) -> Model:
    """The run's best checkpoint (its latest where none was saved), ready to predict. Its
    plugins are imported only with ``trust_plugins`` (``runs.load_run_plugins``)."""
    loaded = load_trained(Path(run), init_state, trust_plugins, plugins)
    trainer = Trainer(loaded.cfg, 1)
    return Model(
        loaded.cfg,
        loaded.budgets,
        loaded.params,
        trainer.predict,
        loaded.temperature,
        loaded.checkpoint,
        read_buckets(Path(run)),
        loaded.top_mode_temperature,
    )


def evaluate(
    run: Path | None,
    data_path: Path,
    submission: Path | None = None,
    all_scored: bool = False,
    plot_dir: Path | None = None,
    max_plots: int = 10,
    log=lambda msg: print(msg, file=sys.stderr),
    ensemble: list[Path] | None = None,
    cluster_mode: str = "endpoints",
    top_mode: str | None = None,
    cluster_weights: str = "probability",
    plain_risk: bool = False,
    trust_plugins: bool = False,
    plugins: Sequence[str] = (),
) -> dict:
    """Score a run (or, with ``ensemble``, the self-ensemble of several runs) on a split;
    optionally write a submission and figures. Outputs are checked for writability
    before any prediction is made. ``top_mode`` overrides the run's ``model.top_mode``;
    ``plain_risk`` weighs its risk by the probabilities (T_top = T), as runs calibrated
    before the top-mode temperature was fitted do. ``trust_plugins`` and ``plugins``:
    ``load_model``."""
    if submission is not None:
        check_output_file(submission)
    if plot_dir is not None:
        ensure_dir(plot_dir)
    runs = members(ensemble) if ensemble else [run]
    models = [load_model(r, trust_plugins, plugins) for r in runs]
    for r, m in zip(runs, models):
        log(f"loaded {m.describe()} of {r}")
    cache: dict[str, tuple] = {}

    def data_for(cfg):
        if cfg.graph_hash() not in cache:
            cache[cfg.graph_hash()] = load_data(data_path, cfg)
        return cache[cfg.graph_hash()]

    cfg = models[0].cfg
    top_mode = top_mode or cfg.model.top_mode
    data, skipped, raw = data_for(cfg)
    n = len(data["agent_mask"])
    if len(models) == 1:
        model = models[0]
        bar = tqdm(total=n, desc="predict", unit="scen", file=sys.stderr, disable=None)
        traj, scores = predict_split(model.predict, model.params, data, model.budgets, progress=bar)
        bar.close()
        top_t = None if plain_risk else model.top_mode_temperature
        probs = probabilities(traj, scores, model.temperature, top_mode, top_t)
    else:  # members as they score; the top mode is chosen among the cluster centres
        m_traj, m_probs, _ = predict_members(models, lambda c: data_for(c)[0])
        traj, probs = forecast(m_traj, m_probs, data, cluster_mode, cluster_weights, top_mode)
    cut = truncation(data)
    if cut["scenes"]:
        log(
            f"warning: the graph budgets of preset {cfg.preset!r} truncated {cut['scenes']} of "
            f"{n} scenes: "
            + ", ".join(f"{v} {k}" for k, v in cut["dropped"].items() if v)
            + " dropped (see 'truncation' in the JSON)"
        )
    res = {
        "run": str(run) if not ensemble else None,
        "ensemble": {
            "members": [str(r) for r in runs],
            "clustering": cluster_mode,
            "weights": cluster_weights,
            "clustered_agents": "focal and scored tracks (the others: member 1's forecasts)",
            "softmax_temperatures": [m.temperature for m in models],
            # members with other graph settings build other graphs, cut by other budgets
            "truncation": [truncation(data_for(m.cfg)[0]) for m in models],
        }
        if ensemble
        else None,
        "checkpoint": models[0].checkpoint if not ensemble else None,
        "data": str(data_path),
        "scenarios": n,
        "skipped": skipped,
        "preset": cfg.preset,
        "softmax_temperature": models[0].temperature if not ensemble else None,
        "top_mode_temperature": None if ensemble or plain_risk else models[0].top_mode_temperature,
        "top_mode": top_mode,
        "truncation": cut,
        "metrics": score(data, traj, probs, cfg.graph.lane_radius),
    }
    city = to_city(traj, data["origin"], data["rotation"])  # (S, A, K, F, 2)
    if submission is not None:
        pick = data["agent_mask"] & data["agent_valid"][:, -1]
        pick = pick & data["agent_scored"] if all_scored else np.zeros_like(pick)
        pick[:, 0] = True  # the focal track
        s, a = np.nonzero(pick)
        if Path(submission).suffix == ".h5":  # AV1: the AGENT (focal) only
            rows = write_av1_submission(
                submission,
                data["scenario_id"],
                city[:, 0],
                probs[:, 0],
                data["agent_track_id"][:, 0],
            )
        else:
            table = submission_table(
                data["scenario_id"][s], data["agent_track_id"][s, a], city[s, a], probs[s, a]
            )
            write_submission(submission, table)
            rows = table.num_rows
        res["submission"] = {"path": str(submission), "rows": rows}
    if plot_dir is not None:
        res["figures"] = _plots(data, city, probs, raw, plot_dir, max_plots)
    return res


def _plots(data, city, probs, raw, plot_dir: Path, max_plots: int) -> list[str]:
    from hgcrn_jax.viz import plot_scenario

    focal, _ = eligible(data)
    written = []
    for i, d in enumerate(raw):
        if len(written) >= max_plots:
            break
        if d is None:
            continue
        scen, lmap = read_any(d)
        title = None
        if focal[i, 0]:
            gt = to_city(
                data["target"][i : i + 1, 0], data["origin"][i : i + 1], data["rotation"][i : i + 1]
            )[0]
            m = per_agent(city[i, 0], gt, probs[i, 0])
            title = {
                "minADE@6": float(m["min_ade"]),
                "minFDE@6": float(m["min_fde"]),
                "brier-minFDE@6": float(m["brier_min_fde"]),
            }
        out = plot_scenario(
            scen, lmap, city[i, 0], probs[i, 0], plot_dir / f"{scen.scenario_id}.png", title
        )
        written.append(str(out))
    return written
