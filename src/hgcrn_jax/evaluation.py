"""Evaluation: run a predictor over a split, score focal and scored agents with the AV2
leaderboard metrics and the trust metrics (off-road, backwards modes), and the
constant-velocity baseline on exactly the same agents; load a split (preprocessed or raw)
for a run; write submissions and figures. ``eval.py`` is its CLI."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hgcrn_jax import metrics, schema
from hgcrn_jax.config import Config
from hgcrn_jax.errors import InputError, MissingFileError
from hgcrn_jax.graph.build import build_graph
from hgcrn_jax.io import formats
from hgcrn_jax.pipeline import EdgeBudgets, eval_batches
from hgcrn_jax.scenario import ROAD_USERS, STEP_S
from hgcrn_jax.shards import is_preprocessed, load_split, read_manifest


def constant_velocity(data: dict[str, np.ndarray], num_future: int) -> np.ndarray:
    """Last observed position moved on with the last observed velocity: (S, A, F, 2)."""
    state = data["agent_state"][:, -1]  # (S, A, 6)
    t = STEP_S * np.arange(1, num_future + 1)
    return state[:, :, None, :2] + t[None, None, :, None] * state[:, :, None, 2:4]


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def rank_top_mode(
    traj: np.ndarray, probs: np.ndarray, how: str, weights: np.ndarray | None = None
) -> np.ndarray:
    """traj (..., K, F, 2), probs (..., K) -> probs with the top mode chosen by ``how``
    (``model.top_mode``). ``probability`` leaves them as they are. ``expected_error``
    gives the largest probability to the mode whose endpoint is nearest, in expectation
    under ``weights`` (..., K; ``probs`` where None), to the endpoint of the mode that
    will turn out best: argmin_k sum_j w_j |end_k - end_j|, the minimum-Bayes-risk choice
    for minFDE@1. Under winner-takes-all training the most probable mode is often an
    extreme one (a braking or an accelerating variant of the same path); the central one
    is what a single forecast should be. The two modes swap probabilities, so the set of
    K probabilities, and every K = 6 metric except through the Brier term of the best
    mode, is unchanged."""
    if how == "probability":
        return probs
    if how != "expected_error":
        raise ValueError(f"model.top_mode={how!r}: expected_error or probability")
    w = probs if weights is None else weights
    end = traj[..., -1, :]  # (..., K, 2)
    dist = np.linalg.norm(end[..., :, None, :] - end[..., None, :, :], axis=-1)  # (..., K, K)
    risk = (dist * w[..., None, :]).sum(-1)  # (..., K)
    central, top = risk.argmin(-1)[..., None], probs.argmax(-1)[..., None]
    out = probs.copy()
    np.put_along_axis(out, central, np.take_along_axis(probs, top, -1), -1)
    np.put_along_axis(out, top, np.take_along_axis(probs, central, -1), -1)
    return out


def probabilities(
    traj: np.ndarray,
    scores: np.ndarray,
    temperature: float,
    top_mode: str,
    top_mode_temperature: float | None = None,
) -> np.ndarray:
    """The forecast's probabilities (..., K) from the model's scores: softmax(scores / T),
    the top mode chosen by ``top_mode`` (``rank_top_mode``) with the expected error
    weighed by softmax(scores / ``top_mode_temperature``) (by the probabilities
    themselves where None: runs calibrated before it was fitted)."""
    scores = np.asarray(scores, np.float64)
    top_t = top_mode_temperature
    weights = None if top_t is None else softmax(scores / top_t)
    return rank_top_mode(traj, softmax(scores / temperature), top_mode, weights)


def predict_split(
    predict: Callable,
    params,
    data: dict[str, np.ndarray],
    budgets: EdgeBudgets,
    max_batches: int = 0,
    progress=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Forecasts (S, A, K, F, 2) and raw scores (S, A, K) for the first scenarios of a
    split (all of them unless ``max_batches``). Batches are packed greedily and never drop
    anything, so each scene's forecast is the one it gets alone."""
    trajs, scores = [], []
    for i, (idx, batch) in enumerate(eval_batches(data, budgets)):
        if max_batches and i >= max_batches:
            break
        tr, sc = predict(params, batch)
        trajs.append(np.asarray(tr)[: len(idx)])
        scores.append(np.asarray(sc, np.float64)[: len(idx)])
        if progress is not None:
            progress.update(len(idx))
    return np.concatenate(trajs), np.concatenate(scores)


def calibration_halves(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Scene indices to fit the softmax temperature on (even positions) and to report the
    calibrated metrics on (odd positions): out-of-sample numbers from one split."""
    idx = np.arange(n)
    return idx[0::2], idx[1::2]


def fit_temperature(
    data: dict[str, np.ndarray],
    forecasts: np.ndarray,
    scores: np.ndarray,
    top_mode: str = "probability",
) -> float:
    """The softmax temperature T minimising the Brier term (1 - p_{k*})^2 over eligible
    agents (k* = the minimum-FDE mode), p = ``probabilities(forecasts, scores, T,
    top_mode)``. Training fits it on the plain softmax (``top_mode="probability"``), on
    which only brier-minFDE depends. Under ``expected_error`` the top mode depends on T
    too; fitting on those ranked probabilities instead moved the held-out Brier term of
    the standard recipe's seeds 0-1 by under 0.01 m and made test minFDE@1 worse
    (``experiments/temperature_fit.py``), so training keeps the plain fit."""
    _, mask = eligible({k: v[: len(forecasts)] for k, v in data.items()})
    if not mask.any():
        return 1.0
    gt = data["target"][: len(forecasts)][mask]
    traj = forecasts[mask]
    fde = np.linalg.norm(traj[:, :, -1] - gt[:, None, -1], axis=-1)
    k = fde.argmin(-1)[:, None]
    q = scores[mask]
    grid = np.exp(np.linspace(np.log(0.02), np.log(50.0), 161))
    loss = [
        np.mean((1 - np.take_along_axis(probabilities(traj, q, t, top_mode), k, -1)) ** 2)
        for t in grid
    ]
    return float(grid[int(np.argmin(loss))])


# top-mode temperatures tried, as multiples of the fitted T: 2^(k/6), k = -6..12
TOP_MODE_TEMPERATURE_FACTORS = 2.0 ** (np.arange(-6, 13) / 6)


def fit_top_mode_temperature(
    data: dict[str, np.ndarray],
    forecasts: np.ndarray,
    scores: np.ndarray,
    temperature: float,
) -> float:
    """The temperature T_top of the weights of ``expected_error``'s risk that minimises
    the top mode's endpoint error (minFDE@1) over eligible agents, searched over
    ``TOP_MODE_TEMPERATURE_FACTORS`` x ``temperature`` (ties: the factor nearest 1).

    Why a second temperature: ``temperature`` calibrates the probability that each mode
    is the best one (the Brier term), while the risk asks where the endpoint will be.
    Each mode stands for a region of endpoints, not a point, so the risk under the
    calibrated probabilities counts the chosen mode's own region as error-free and
    leans towards the most probable, extreme, mode; flatter weights (T_top > T) lean
    towards the central one. Fitted on all of val, T_top is 1.6-2.5x T on the standard
    and default recipes' seeds, and every seed's test-city minFDE@1 falls
    (``experiments/top_mode_fit.py``)."""
    _, mask = eligible({k: v[: len(forecasts)] for k, v in data.items()})
    if not mask.any():
        return float(temperature)
    traj, q = forecasts[mask], np.asarray(scores, np.float64)[mask]
    gt_end = data["target"][: len(forecasts)][mask][:, -1]  # (N, 2)
    probs = softmax(q / temperature)
    losses = []
    for f in TOP_MODE_TEMPERATURE_FACTORS:
        top = rank_top_mode(traj, probs, "expected_error", softmax(q / (f * temperature)))
        end = np.take_along_axis(traj[:, :, -1], top.argmax(-1)[:, None, None], 1)[:, 0]
        losses.append(np.linalg.norm(end - gt_end, axis=-1).mean())
    tied = TOP_MODE_TEMPERATURE_FACTORS[np.asarray(losses) == min(losses)]
    return float(tied[np.argmin(np.abs(np.log(tied)))] * temperature)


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
