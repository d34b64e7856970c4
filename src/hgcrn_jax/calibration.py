"""Calibration of a trained model's probabilities on validation: the softmax temperature
T (the Brier term of the best mode) and the temperature T_top of the top mode's risk
weights (minFDE@1), fitted once a training ends (``calibrate``) or again for a finished
run (``recalibrate``), and written to the run's ``calibration.json``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hgcrn_jax.anchor import Anchor, anchor_for
from hgcrn_jax.batching import EdgeBudgets, take
from hgcrn_jax.config import Config
from hgcrn_jax.fsutil import write_json_atomic
from hgcrn_jax.prediction import Predict, predict_split, probabilities, rank_top_mode, softmax
from hgcrn_jax.runs import CALIBRATION_FILE, FINAL_METRICS_FILE, load_model, write_temperature
from hgcrn_jax.scoring import eligible, score
from hgcrn_jax.shards import load_split

# where calibrate fits the top-mode temperature (calibration.json's top_mode_fitted_on)
TOP_MODE_FITTED_ON = "val, all positions"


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
    anchor: Anchor | None = None,
) -> float:
    """The softmax temperature T minimising the Brier term (1 - p_{k*})^2 over eligible
    agents (k* = the minimum-FDE mode), p = ``probabilities(forecasts, scores, T,
    top_mode)``. Training fits it on the plain softmax (``top_mode="probability"``), on
    which only brier-minFDE depends. Under ``expected_error`` the top mode depends on T
    too; fitting on those ranked probabilities instead moved the held-out Brier term of
    the standard recipe's seeds 0-1 by under 0.01 m and made test minFDE@1 worse
    (``experiments/temperature_fit.py``), so training keeps the plain fit. ``anchor``
    (S, A, as the forecasts) is ``kinematic``'s (``anchor.anchor_for``)."""
    _, mask = eligible({k: v[: len(forecasts)] for k, v in data.items()})
    if not mask.any():
        return 1.0
    gt = data["target"][: len(forecasts)][mask]
    traj = forecasts[mask]
    fde = np.linalg.norm(traj[:, :, -1] - gt[:, None, -1], axis=-1)
    k = fde.argmin(-1)[:, None]
    q = scores[mask]
    anchor = None if anchor is None else anchor.take(mask)
    grid = np.exp(np.linspace(np.log(0.02), np.log(50.0), 161))

    def brier(t: float) -> float:
        p = probabilities(traj, q, t, top_mode, anchor=anchor)
        return float(np.mean((1 - np.take_along_axis(p, k, -1)) ** 2))

    loss = [brier(t) for t in grid]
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


def calibrate(
    predict: Predict,
    params,
    cfg: Config,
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
    traj, scores = predict_split(predict, params, val, budgets)
    fit, held = calibration_halves(len(traj))
    temp = fit_temperature(take(val, fit), traj[fit], scores[fit])
    top = fit_top_mode_temperature(val, traj, scores, temp)
    write_temperature(run, temp, "val, even positions", step, top, TOP_MODE_FITTED_ON)
    report = take(val, held)
    radius = cfg.graph.lane_radius
    how = cfg.model.top_mode
    anchor = anchor_for(how, report, traj.shape[-2])
    ranked = probabilities(traj[held], scores[held], temp, how, top, anchor)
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


def recalibrate(
    run: Path,
    data_root: Path,
    trust_plugins: bool = False,
    plugins: tuple[str, ...] = (),
    follow: str | None = None,
) -> dict[str, Any]:
    """Refit a finished run's temperatures for the checkpoint it loads for inference (its
    best), as training now does; for runs calibrated before that was so, or before the
    top-mode temperature was fitted, or before ``model.follow`` (``follow`` overrides the
    run's). A model folder (``package.py``) is refitted too."""
    model = load_model(run, trust_plugins, plugins, follow)
    val = load_split(data_root / "val", model.cfg.graph, model.cfg.graph_hash())
    step = model.checkpoint["step"]
    packaged = step is None  # a model folder: the step its calibration already names
    if packaged:
        step = json.loads((Path(run) / CALIBRATION_FILE).read_text())["checkpoint_step"]
    final = calibrate(model.predict, model.params, model.cfg, val, model.budgets, Path(run), step)
    if not packaged:  # a model folder holds what it ships, no metrics file
        write_json_atomic(Path(run) / FINAL_METRICS_FILE, final)
    return final
