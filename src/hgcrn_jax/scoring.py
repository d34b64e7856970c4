"""Evaluation of a split the way the Argoverse 2 leaderboard scores it: the split loaded
for a model (preprocessed shards, or raw AV2 / AV1 scenes built on the fly), the model's
forecasts scored for focal and scored agents with the leaderboard metrics and the trust
metrics (off-road, backwards modes), constant velocity on exactly the same agents, and
optionally a submission file and figures (``evaluate``). ``eval.py`` is its CLI."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hgcrn_jax import metrics, schema
from hgcrn_jax.anchor import anchor_for
from hgcrn_jax.config import Config
from hgcrn_jax.ensemble import forecast, members, predict_members
from hgcrn_jax.errors import InputError, MissingFileError
from hgcrn_jax.fsutil import check_output_file, ensure_dir
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io import formats
from hgcrn_jax.metrics import per_agent
from hgcrn_jax.prediction import constant_velocity, predict_split, probabilities
from hgcrn_jax.runs import load_model
from hgcrn_jax.scenario import ROAD_USERS
from hgcrn_jax.shards import is_preprocessed, load_split, read_manifest
from hgcrn_jax.submission import (
    submission_table,
    to_city,
    world_submission_table,
    write_av1_submission,
    write_submission,
)
from hgcrn_jax.worlds import constant_velocity_world, index_joined, score_worlds, world_actors

TASKS = ("single", "multi_world")


def eligible(data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(focal, scored) masks (S, A): observed now and with a fully valid future."""
    ok = data["agent_mask"] & data["agent_valid"][:, -1] & data["target_valid"].all(-1)
    focal = np.zeros_like(ok)
    focal[:, 0] = ok[:, 0]
    return focal, ok & data["agent_scored"]


def trust(
    data: dict[str, np.ndarray], forecasts: np.ndarray, mask: np.ndarray, lane_radius: float
) -> dict[str, float]:
    """Off-road rates (endpoints and all points farther than ``metrics.OFFROAD_DISTANCE``
    from every lane centerline, judged where the lane crop reaches), drivable-area
    compliance (the share of modes with no such point) and the backwards-mode rate, over
    the road users (vehicles, buses, motorcyclists, cyclists: not pedestrians, who walk
    beside the lanes) among the agents in ``mask`` (S, A)."""
    mask = mask & np.isin(data["agent_type"], ROAD_USERS)
    judged_r = lane_radius - metrics.OFFROAD_DISTANCE
    off_end = judged_end = off_pts = judged_pts = on_modes = judged_modes = 0
    for s in np.nonzero(mask.any(1))[0]:
        lm = data["lane_mask"][s]
        mid, vec = data["lane_coord"][s][lm], data["lane_feat"][s][lm, 2:4]
        off, judged = metrics.offroad(forecasts[s][mask[s]], mid, vec, judged_r)
        off_end += off[..., -1].sum()
        judged_end += judged[..., -1].sum()
        off_pts += off.sum()
        judged_pts += judged.sum()
        seen = judged.any(-1)  # (N, K) modes with a point where the map is known
        on_modes += (seen & ~off.any(-1)).sum()
        judged_modes += seen.sum()
    state = data["agent_state"][:, -1][mask]  # (N, 6)
    back, moving = metrics.backwards(
        forecasts[mask], state[:, :2], state[:, 4:6], np.linalg.norm(state[:, 2:4], axis=-1)
    )
    K = forecasts.shape[2]
    n_end = int(mask.sum()) * K
    return {
        "offroad_endpoints": float(off_end / judged_end) if judged_end else float("nan"),
        "offroad_points": float(off_pts / judged_pts) if judged_pts else float("nan"),
        "offroad_judged": float(judged_end / n_end) if n_end else float("nan"),
        # Argoverse 1's drivable-area compliance, with lane corridors (every judged point
        # within OFFROAD_DISTANCE of a centerline) for AV1's drivable-area raster
        "DAC": float(on_modes / judged_modes) if judged_modes else float("nan"),
        "backwards_modes": float(back.sum() / (moving.sum() * K)) if moving.any() else 0.0,
    }


def score(
    data: dict[str, np.ndarray],
    forecasts: np.ndarray,
    probs: np.ndarray,
    lane_radius: float | None = None,
) -> dict[str, dict[str, float]]:
    """Metrics of the model and of constant velocity, for focal and for scored agents;
    with ``lane_radius`` (the graph's lane crop), the trust metrics too."""
    n = len(forecasts)
    data = {k: v[:n] for k, v in data.items()}
    F = data["target"].shape[2]
    K = forecasts.shape[2]
    cv = constant_velocity(data, F)
    cv_k = np.repeat(cv[:, :, None], K, axis=2)
    uniform = np.full(probs.shape, 1.0 / K)
    out = {}
    for group, mask in zip(("focal", "scored"), eligible(data)):
        gt = data["target"][mask]
        for who, f, p in (("model", forecasts, probs), ("constant_velocity", cv_k, uniform)):
            res = metrics.summarize(f[mask], p[mask], gt)
            if lane_radius is not None and mask.any():
                res.update(trust(data, f, mask, lane_radius))
            out[f"{who}/{group}"] = res
    return out


def truncation(data: dict[str, np.ndarray]) -> dict:
    """What the graph budgets cut when the scenes were built: scenes affected and items
    dropped per budget (agents, lanes, edges)."""
    tr = data["truncated"]  # (S, len(TRUNCATION_FIELDS))
    hit = tr.sum(1) > 0
    return {
        "scenes": int(hit.sum()),
        "of": int(len(tr)),
        "dropped": {k: int(tr[:, i].sum()) for i, k in enumerate(schema.TRUNCATION_FIELDS)},
        "per_scene": {
            str(data["scenario_id"][s]): {
                k: int(tr[s, i]) for i, k in enumerate(schema.TRUNCATION_FIELDS) if tr[s, i]
            }
            for s in np.nonzero(hit)[0]
        },
    }


def load_data(
    path: Path, cfg: Config
) -> tuple[dict[str, np.ndarray], list[dict], list[Path | None]]:
    """A preprocessed split, or a raw AV2 split / scenario folder built on the fly.

    Returns the arrays, the skipped inputs, and per scenario its raw directory (for
    figures) where it can be found."""
    if is_preprocessed(path):
        data = load_split(path, cfg.graph, cfg.graph_hash())
        if not len(data["agent_mask"]):
            raise InputError(path, "the preprocessed split holds no scenario")
        src = Path(read_manifest(path).get("source", ""))
        raw = [formats.find_item(src, str(i)) for i in data["scenario_id"]]
        return data, [], raw
    if not path.is_dir():
        raise MissingFileError(path, "data directory does not exist")
    g = cfg.graph
    form = formats.for_steps(path, g.num_observed, g.num_future, preset=cfg.preset)
    dirs = form.list(path)
    rows, skipped, raw = [], [], []
    for d in tqdm(dirs, desc="preprocess", unit="scen", file=sys.stderr, disable=None):
        try:
            scen, lmap = form.read(d)
            arrays, _ = build_graph(scen, lmap, cfg.graph, source=str(d))
        except InputError as err:
            skipped.append(
                {"scenario": d.stem if d.suffix == ".csv" else d.name, "reason": str(err)}
            )
            continue
        rows.append(arrays)
        raw.append(d)
    if not rows:
        raise InputError(path, _none_readable(path, form.name, len(dirs), skipped))
    return schema.stack(rows, cfg.graph), skipped, raw


def _none_readable(path: Path, form: str, found: int, skipped: list[dict], show: int = 3) -> str:
    """Why a raw split gave no scenario: how many it holds, that all were skipped, and
    the reasons of the first ``show`` (their paths relative to the split)."""
    what = "AV1 sequence CSV" if form == "av1" else "AV2 scenario folder"
    if not found:
        return f"no readable scenario: the folder holds no {what}"
    prefix = f"{path}{os.sep}"
    reasons = [
        s["reason"][len(prefix) :] if s["reason"].startswith(prefix) else s["reason"]
        for s in skipped[:show]
    ]
    more = f"; and {len(skipped) - show} more" if len(skipped) > show else ""
    n = len(skipped)
    holds = f"{found} {what}{'s' if found > 1 else ''} and {n} {'was' if n == 1 else 'were'}"
    return f"no readable scenario: the folder holds {holds} skipped: {'; '.join(reasons)}{more}"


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
    task: str = "single",
    follow: str | None = None,
) -> dict:
    """Score a run (or, with ``ensemble``, the self-ensemble of several runs) on a split;
    optionally write a submission and figures. ``task``: ``single`` (the single-agent
    track) or ``multi_world`` (the multi-agent track: the world metrics of the worlds
    ``_worlds`` makes and of constant velocity's one world are added as ``worlds``, and
    the submission holds the worlds of each scene's scored tracks). Outputs are checked
    for writability before any prediction is made. ``top_mode`` overrides the run's
    ``model.top_mode`` and ``follow`` its ``model.follow``; ``plain_risk`` weighs the
    top mode's risk by the probabilities (T_top = T), as runs calibrated before the
    top-mode temperature was fitted do. ``trust_plugins`` and ``plugins``:
    ``load_model``. Long: its signature and the result record it fills are the command
    line's; the work is in the helpers below."""
    if task not in TASKS:
        raise InputError("--task", f"{task!r} is not one of {list(TASKS)}")
    if submission is not None:
        check_output_file(submission)
        if task == "multi_world" and Path(submission).suffix == ".h5":
            raise InputError(submission, "AV1 has no multi-agent track: write a .parquet")
    if plot_dir is not None:
        ensure_dir(plot_dir)
    runs = members(ensemble) if ensemble else [run]
    models = [load_model(r, trust_plugins, plugins, follow) for r in runs]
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
    if len(models) == 1:
        traj, probs, unranked = _forecast_one(models[0], data, top_mode, plain_risk)
    else:  # members as they score; the top mode is chosen among the cluster centres
        m_traj, m_probs, _ = predict_members(models, lambda c: data_for(c)[0])
        traj, probs = forecast(m_traj, m_probs, data, cluster_mode, cluster_weights, top_mode)
        unranked = probs
    cut = truncation(data)
    if cut["scenes"]:
        log(
            f"warning: the graph budgets of preset {cfg.preset!r} truncated {cut['scenes']} of "
            f"{len(data['agent_mask'])} scenes: "
            + ", ".join(f"{v} {k}" for k, v in cut["dropped"].items() if v)
            + " dropped (see 'truncation' in the JSON)"
        )
    single = models[0] if not ensemble else None
    res = {
        "run": str(run) if not ensemble else None,
        "ensemble": _ensemble_info(runs, models, data_for, cluster_mode, cluster_weights)
        if ensemble
        else None,
        "checkpoint": single.checkpoint if single else None,
        "data": str(data_path),
        "scenarios": len(data["agent_mask"]),
        "skipped": skipped,
        "preset": cfg.preset,
        "softmax_temperature": single.temperature if single else None,
        "top_mode_temperature": None if not single or plain_risk else single.top_mode_temperature,
        "top_mode": top_mode,
        "follow": cfg.model.follow,
        "truncation": cut,
        "metrics": score(data, traj, probs, cfg.graph.lane_radius),
    }
    city = to_city(traj, data["origin"], data["rotation"])  # (S, A, K, F, 2)
    joint = cfg.model.decoder == "worlds"
    world_probs = _add_worlds(res, traj, unranked, data, joint) if task == "multi_world" else None
    if submission is not None:
        rows = _write_submission(submission, data, city, probs, all_scored, world_probs)
        res["submission"] = {"path": str(submission), "rows": rows}
    if plot_dir is not None and task == "multi_world":
        res["figures"] = _world_plots(data, city, world_probs, raw, plot_dir, max_plots)
    elif plot_dir is not None:
        res["figures"] = _plots(data, city, probs, raw, plot_dir, max_plots)
    return res


def _add_worlds(
    res: dict, traj: np.ndarray, probs: np.ndarray, data, joint: bool = False
) -> np.ndarray:
    """Score the K worlds of every scene's scored actors (the model's per-agent modes
    joined by index, ``worlds.index_joined``) and constant velocity's one world into
    ``res["worlds"]``; returns the worlds' probabilities (S, K). ``probs`` are the
    softmax of the scores before the single-agent top-mode ranking, which swaps two
    modes' probabilities agent by agent: a world's probability is its own, and a worlds
    decoder's (``model.decoder=worlds``) are the same for every actor of a scene."""
    worlds, world_probs = index_joined(traj, probs, world_actors(data))
    res["task"] = "multi_world"
    res["worlds"] = {
        "model": score_worlds(data, worlds, world_probs),
        "constant_velocity": score_worlds(data, *constant_velocity_world(data)),
        "model_worlds": "joint: the worlds decoder's own, one score per world"
        if joint
        else "index_joined: world k = every actor's mode k, its probability the mean of theirs",
    }
    return world_probs


def _forecast_one(model, data: dict[str, np.ndarray], top_mode: str, plain_risk: bool):
    """One model's forecasts (S, A, K, F, 2), probabilities (S, A, K) of a split, and
    the probabilities before the top mode's ranking (``prediction.probabilities``)."""
    n = len(data["agent_mask"])
    bar = tqdm(total=n, desc="predict", unit="scen", file=sys.stderr, disable=None)
    traj, scores = predict_split(model.predict, model.params, data, model.budgets, progress=bar)
    bar.close()
    top_t = None if plain_risk else model.top_mode_temperature
    anchor = anchor_for(top_mode, data, traj.shape[-2])
    ranked = probabilities(traj, scores, model.temperature, top_mode, top_t, anchor)
    return traj, ranked, probabilities(traj, scores, model.temperature, "probability")


def _ensemble_info(runs, models, data_for, cluster_mode: str, cluster_weights: str) -> dict:
    return {
        "members": [str(r) for r in runs],
        "clustering": cluster_mode,
        "weights": cluster_weights,
        "clustered_agents": "focal and scored tracks (the others: member 1's forecasts)",
        "softmax_temperatures": [m.temperature for m in models],
        # members with other graph settings build other graphs, cut by other budgets
        "truncation": [truncation(data_for(m.cfg)[0]) for m in models],
    }


def _write_submission(
    path: Path,
    data: dict[str, np.ndarray],
    city: np.ndarray,
    probs: np.ndarray,
    all_scored: bool,
    world_probs: np.ndarray | None = None,
) -> int:
    """The challenge file: AV2's parquet (focal tracks, or every scored one; with
    ``world_probs`` (S, K) the multi-agent track's worlds of every scene's scored
    tracks), or for a ``.h5`` path AV1's h5 (the AGENT only); returns its rows."""
    if world_probs is not None:
        ids = data["agent_track_id"]
        table = world_submission_table(
            data["scenario_id"], ids, city, world_probs, world_actors(data)
        )
        write_submission(path, table)
        return table.num_rows
    pick = data["agent_mask"] & data["agent_valid"][:, -1]
    pick = pick & data["agent_scored"] if all_scored else np.zeros_like(pick)
    pick[:, 0] = True  # the focal track
    s, a = np.nonzero(pick)
    if Path(path).suffix == ".h5":  # AV1: the AGENT (focal) only
        return write_av1_submission(
            path,
            data["scenario_id"],
            city[:, 0],
            probs[:, 0],
            data["agent_track_id"][:, 0],
        )
    table = submission_table(
        data["scenario_id"][s], data["agent_track_id"][s, a], city[s, a], probs[s, a]
    )
    write_submission(path, table)
    return table.num_rows


def _scenes_to_plot(raw: list[Path | None], max_plots: int):
    """(index, scenario, lane map) of the first ``max_plots`` scenes whose raw folder is
    known."""
    known = [(i, d) for i, d in enumerate(raw) if d is not None][:max_plots]
    for i, d in known:
        scen, lmap = formats.read_any(d)
        yield i, scen, lmap


def _plots(data, city, probs, raw, plot_dir: Path, max_plots: int) -> list[str]:
    from hgcrn_jax.viz import plot_scenario

    focal, _ = eligible(data)
    written = []
    for i, scen, lmap in _scenes_to_plot(raw, max_plots):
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


def _world_plots(data, city, world_probs, raw, plot_dir: Path, max_plots: int) -> list[str]:
    """One figure per scene (at most ``max_plots``): its worlds, one colour each."""
    from hgcrn_jax.viz import plot_worlds

    actors = world_actors(data)
    written = []
    for i, scen, lmap in _scenes_to_plot(raw, max_plots):
        ids = data["agent_track_id"][i]
        worlds = {str(ids[a]): city[i, a] for a in np.flatnonzero(actors[i])}
        out = plot_worlds(scen, lmap, worlds, world_probs[i], plot_dir / f"{scen.scenario_id}.png")
        written.append(str(out))
    return written
