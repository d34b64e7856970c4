"""Shared evaluation: run a predictor over a split, score focal and scored agents, and the
constant-velocity baseline on exactly the same agents."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hgcrn_jax import metrics
from hgcrn_jax.pipeline import EdgeBudgets, eval_batches

STEP_S = 0.1


def constant_velocity(data: dict[str, np.ndarray], num_future: int) -> np.ndarray:
    """Last observed position moved on with the last observed velocity: (S, A, F, 2)."""
    state = data["agent_state"][:, -1]  # (S, A, 6)
    t = STEP_S * np.arange(1, num_future + 1)
    return state[:, :, None, :2] + t[None, None, :, None] * state[:, :, None, 2:4]


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def predict_split(
    predict: Callable,
    params,
    data: dict[str, np.ndarray],
    budgets: EdgeBudgets,
    max_batches: int = 0,
    progress=None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Forecasts (S, A, K, F, 2) and raw scores (S, A, K) for the first scenarios of a
    split (all of them unless ``max_batches``), and how many edges the batch budgets
    dropped (0 unless a batch was larger than the training split's fit)."""
    trajs, scores = [], []
    dropped = 0
    for i, (idx, batch) in enumerate(eval_batches(data, budgets)):
        if max_batches and i >= max_batches:
            break
        tr, sc = predict(params, batch)
        trajs.append(np.asarray(tr)[: len(idx)])
        scores.append(np.asarray(sc, np.float64)[: len(idx)])
        dropped += int(batch["overflow"])
        if progress is not None:
            progress.update(len(idx))
    return np.concatenate(trajs), np.concatenate(scores), dropped


def fit_temperature(
    data: dict[str, np.ndarray], forecasts: np.ndarray, scores: np.ndarray
) -> float:
    """The softmax temperature T minimising the Brier term (1 - p_{k*})^2 over eligible
    agents (k* = the minimum-FDE mode): probabilities = softmax(scores / T). Ranking, and
    so every metric but brier-minFDE, does not depend on T."""
    _, mask = eligible({k: v[: len(forecasts)] for k, v in data.items()})
    if not mask.any():
        return 1.0
    gt = data["target"][: len(forecasts)][mask]
    fde = np.linalg.norm(forecasts[mask][:, :, -1] - gt[:, None, -1], axis=-1)
    k = fde.argmin(-1)
    q = scores[mask]
    grid = np.exp(np.linspace(np.log(0.02), np.log(50.0), 161))
    loss = [np.mean((1 - np.take_along_axis(softmax(q / t), k[:, None], -1)) ** 2) for t in grid]
    return float(grid[int(np.argmin(loss))])


def eligible(data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(focal, scored) masks (S, A): observed now and with a fully valid future."""
    ok = data["agent_mask"] & data["agent_valid"][:, -1] & data["target_valid"].all(-1)
    focal = np.zeros_like(ok)
    focal[:, 0] = ok[:, 0]
    return focal, ok & data["agent_scored"]


def score(
    data: dict[str, np.ndarray], forecasts: np.ndarray, probs: np.ndarray
) -> dict[str, dict[str, float]]:
    """Metrics of the model and of constant velocity, for focal and for scored agents."""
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
        out[f"model/{group}"] = metrics.summarize(forecasts[mask], probs[mask], gt)
        out[f"constant_velocity/{group}"] = metrics.summarize(cv_k[mask], uniform[mask], gt)
    return out
