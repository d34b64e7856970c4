"""Prediction with a trained model's parameters, and nothing of training: the model's
forward pass (``predict_fn``: packed batch -> trajectories and scores, the network and
the followers' constraint (``model.follow``) in one jitted XLA program, one per
configuration in a process), fresh parameters of a configuration
(``init_params``) or their shapes alone (``param_structure``), a whole split through the
forward pass (``predict_split``), and the forecast's probabilities with the top mode
ranked (``probabilities``). Constant velocity, the baseline every table sets the model
against, is here too."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import jax
import numpy as np

from hgcrn_jax import schema
from hgcrn_jax.anchor import ANCHORED, Anchor, comes_to_rest, goes_straight
from hgcrn_jax.batching import EdgeBudgets, eval_batches
from hgcrn_jax.config import CHOICES, Config
from hgcrn_jax.scenario import STEP_S

Predict = Callable[[Any, dict[str, np.ndarray]], tuple[Any, Any]]


def predict_fn(cfg: Config) -> Predict:
    """``(params, packed batch) -> (trajectories (B, A, K, F, 2), scores (B, A, K))``,
    jitted, in the configuration's compute dtype. Only ``schema.model_inputs`` of the
    batch reach the model: the labels never do."""
    from hgcrn_jax.model import registry  # not on import: artifacts load without the model

    # an unknown part is refused here; plugins are loaded by whoever read the configuration
    apply = _apply_program(cfg.model, cfg.graph, registry.resolved(cfg))

    def predict(params, batch: dict[str, np.ndarray]):
        return apply(params, schema.model_inputs(batch))

    return predict


@functools.lru_cache(maxsize=16)
def _apply_program(model_cfg, graph_cfg, parts: tuple):
    """The jitted forward pass of one model, made once per process: every predictor of
    that configuration (runs, ensemble members, validation) calls the same function, so
    it is traced and compiled once per input shape. ``parts`` (``registry.resolved``)
    keys it too."""
    del parts
    return jax.jit(model_program(model_cfg, graph_cfg))


def model_program(model_cfg, graph_cfg) -> Predict:
    """The forward pass as a plain function ``(params, model inputs) -> (trajectories,
    scores)``: the network in its compute dtype, then each follower's modes held behind
    its leader (``model.follow``). What ``predict_fn`` jits and ``export`` exports."""
    from hgcrn_jax.model.follow import follow
    from hgcrn_jax.model.hgcrn import HGCRN
    from hgcrn_jax.model.precision import forward

    apply = forward(HGCRN(model_cfg, graph_cfg), model_cfg.dtype)
    how = model_cfg.follow
    if how == "none":
        return apply

    def run(params, inputs):
        traj, scores = apply(params, inputs)
        return follow(traj, inputs, how), scores

    return run


@functools.lru_cache(maxsize=16)
def _init_program(model_cfg, graph_cfg, parts: tuple):
    """The jitted initialiser of a model's float32 twin, made once per process."""
    from hgcrn_jax.model.hgcrn import HGCRN

    del parts
    return jax.jit(HGCRN(replace(model_cfg, dtype="float32"), graph_cfg).init)


def _twin_init(cfg: Config):
    from hgcrn_jax.model import registry

    return _init_program(cfg.model, cfg.graph, registry.resolved(cfg))


def init_params(cfg: Config, batch: dict[str, np.ndarray]) -> Any:
    """Fresh parameters of ``cfg`` from a packed batch, seeded by ``train.seed``. They
    are the float32 twin's: the same tree, initialised where every layer sees float32
    (in bfloat16 the layers' carries would change dtype mid-scan)."""
    key = jax.random.key(cfg.train.seed)
    return _twin_init(cfg)(key, schema.model_inputs(batch))


def param_structure(cfg: Config, batch: dict[str, np.ndarray]) -> Any:
    """The parameter tree ``init_params`` gives, as shapes and dtypes only
    (``jax.ShapeDtypeStruct`` leaves): what loading trained parameters checks them
    against, traced without compiling or running the initialiser."""
    key = jax.random.key(cfg.train.seed)
    return jax.eval_shape(_twin_init(cfg), key, schema.model_inputs(batch))


def constant_velocity(data: dict[str, np.ndarray], num_future: int) -> np.ndarray:
    """Last observed position moved on with the last observed velocity: (S, A, F, 2)."""
    state = data["agent_state"][:, -1]  # (S, A, 6)
    t = STEP_S * np.arange(1, num_future + 1)
    return state[:, :, None, :2] + t[None, None, :, None] * state[:, :, None, 2:4]


def softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def rank_top_mode(
    traj: np.ndarray,
    probs: np.ndarray,
    how: str,
    weights: np.ndarray | None = None,
    anchor: Anchor | None = None,
) -> np.ndarray:
    """traj (..., K, F, 2), probs (..., K) -> probs with the top mode chosen by ``how``
    (``model.top_mode``). ``probability`` leaves them as they are. ``expected_error``
    gives the largest probability to the mode whose endpoint is nearest, in expectation
    under ``weights`` (..., K; ``probs`` where None), to the endpoint of the mode that
    will turn out best: argmin_k sum_j w_j |end_k - end_j|, the minimum-Bayes-risk choice
    for minFDE@1. Under winner-takes-all training the most probable mode is often an
    extreme one (a braking or an accelerating variant of the same path); the central one
    is what a single forecast should be. ``kinematic`` is ``expected_error`` except for
    the agents ``anchor`` (``anchor.Anchor``, indexed as traj's leading axes) marks free:
    there the mode whose endpoint is nearest the agent's constant-acceleration endpoint;
    and for those it marks ``going``, the modes that come to rest are passed over where
    another is left (``anchor.comes_to_rest``). ``straight_on`` is ``kinematic``, and
    where a going agent's top mode goes straight (``anchor.goes_straight``), the straight
    mode nearest its constant-acceleration endpoint; ``platoon`` is ``straight_on`` on an
    anchor that counts no leader keeping its follower's pace (``anchor.keeps_pace``). The
    two modes swap probabilities, so
    the set of K probabilities, and every K = 6 metric except through the Brier term of
    the best mode, is unchanged."""
    if how == "probability":
        return probs
    if how not in ("expected_error", *ANCHORED):
        raise ValueError(f"model.top_mode={how!r}: one of {', '.join(CHOICES['model.top_mode'])}")
    risk = endpoint_risk(traj, probs if weights is None else weights)
    if how == "expected_error":
        return put_first(probs, risk)
    if anchor is None:
        raise ValueError(f"model.top_mode={how} needs the agents' anchor.Anchor")
    off = np.linalg.norm(traj[..., -1, :] - anchor.end[..., None, :], axis=-1)  # (..., K)
    risk = np.where(anchor.free[..., None], off, risk)
    if anchor.going is not None:  # a road user that keeps going: not a mode at rest
        rest = comes_to_rest(traj)  # (..., K)
        drop = anchor.going[..., None] & rest & ~rest.all(-1, keepdims=True)
        risk = np.where(drop, np.inf, risk)
    ranked = put_first(probs, risk)
    if how == "kinematic" or anchor.going is None:
        return ranked
    # straight on: a going agent whose top mode goes straight, by its kinematics
    straight = goes_straight(traj)  # (..., K)
    top_straight = np.take_along_axis(straight, ranked.argmax(-1)[..., None], -1)[..., 0]
    chosen = (anchor.going & top_straight)[..., None]
    return np.where(chosen, put_first(ranked, np.where(straight, off, np.inf)), ranked)


def endpoint_risk(traj: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """traj (..., K, F, 2), weights (..., K) -> (..., K): each mode's expected endpoint
    distance to the others', sum_j w_j |end_k - end_j| (``rank_top_mode``'s risk)."""
    end = traj[..., -1, :]  # (..., K, 2)
    dist = np.linalg.norm(end[..., :, None, :] - end[..., None, :, :], axis=-1)  # (..., K, K)
    return (dist * weights[..., None, :]).sum(-1)


def put_first(probs: np.ndarray, risk: np.ndarray) -> np.ndarray:
    """probs (..., K) with the mode of least ``risk`` (..., K) and the most probable one
    swapping probabilities, so the former is the top mode."""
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
    anchor: Anchor | None = None,
) -> np.ndarray:
    """The forecast's probabilities (..., K) from the model's scores: softmax(scores / T),
    the top mode chosen by ``top_mode`` (``rank_top_mode``) with the expected error
    weighed by softmax(scores / ``top_mode_temperature``) (by the probabilities
    themselves where None: runs calibrated before it was fitted) and, for ``kinematic``,
    the agents' ``anchor``."""
    scores = np.asarray(scores, np.float64)
    top_t = top_mode_temperature
    weights = None if top_t is None else softmax(scores / top_t)
    return rank_top_mode(traj, softmax(scores / temperature), top_mode, weights, anchor)


def predict_split(
    predict: Predict,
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
