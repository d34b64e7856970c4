"""The training loss (section V-E), multi-agent and mask-aware.

An agent takes part when it is observed at the last history step and its final future
position is valid. k* is the mode with the smallest smooth-L1 goal error. Goal and
regression losses are smooth-L1 on k* (regression over steps 1..T-1 that are valid); the
score loss is the max-margin loss pushing q_{k*} above every other q_k by epsilon. Each
term is averaged over participating agents of the whole batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hgcrn_jax.config import TrainConfig


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def loss_fn(
    traj: jax.Array, scores: jax.Array, batch: dict[str, jax.Array], cfg: TrainConfig
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """traj (B, A, K, F, 2), scores (B, A, K) -> (loss, parts)."""
    target = batch["target"]  # (B, A, F, 2)
    tvalid = batch["target_valid"]  # (B, A, F)
    agent = batch["agent_mask"] & batch["agent_valid"][:, -1] & tvalid[..., -1]
    w = agent.astype(traj.dtype)
    n = jnp.maximum(w.sum(), 1.0)
    K = traj.shape[2]

    goal_err = smooth_l1(traj[..., -1, :] - target[:, :, None, -1]).sum(-1)  # (B, A, K)
    k_star = jnp.argmin(goal_err, axis=-1)  # (B, A)
    best = jnp.take_along_axis(traj, k_star[..., None, None, None], axis=2)[:, :, 0]  # (B,A,F,2)
    l_goal = (jnp.min(goal_err, -1) * w).sum() / n

    step_err = smooth_l1(best[:, :, :-1] - target[:, :, :-1]).sum(-1)  # (B, A, F-1)
    sv = tvalid[:, :, :-1].astype(traj.dtype)
    per_agent = (step_err * sv).sum(-1) / jnp.maximum(sv.sum(-1), 1.0)
    l_reg = (per_agent * w).sum() / n

    if cfg.score_loss == "cross_entropy":
        logp = jax.nn.log_softmax(scores, axis=-1)
        per = -jnp.take_along_axis(logp, k_star[..., None], axis=-1)[..., 0]
    else:  # max-margin, the paper's eq.: mean over k != k* of max(q_k - q_k* + eps, 0)
        q_star = jnp.take_along_axis(scores, k_star[..., None], axis=-1)  # (B, A, 1)
        margin = jax.nn.relu(scores - q_star + cfg.score_margin)
        others = 1.0 - jax.nn.one_hot(k_star, K, dtype=traj.dtype)
        per = (margin * others).sum(-1) / (K - 1)
    l_score = (per * w).sum() / n

    total = cfg.lambda_goal * l_goal + cfg.lambda_reg * l_reg + cfg.lambda_score * l_score
    return total, {"loss": total, "goal": l_goal, "reg": l_reg, "score": l_score, "agents": n}
