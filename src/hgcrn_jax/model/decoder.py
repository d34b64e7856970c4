"""The goal-based decoder (section V-D): goal, regression and score branches (MLPs)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.model.graph_batch import COORD_SCALE
from hgcrn_jax.model.layers import MLP


class Decoder(nn.Module):
    hidden: int
    num_modes: int
    num_future: int

    @nn.compact
    def __call__(self, h: jax.Array) -> tuple[jax.Array, jax.Array]:
        """h (N, d) -> offsets (N, K, F, 2) in metres from the current position, scores (N, K).

        The goal branch predicts K goals; the regression branch completes steps 1..F-1 of
        each from an embedding of its goal and h (as a residual on the straight line from the
        current position to the goal); the score branch rates each trajectory.
        """
        d, K, F = self.hidden, self.num_modes, self.num_future
        goals = MLP((d, d, K * 2), name="goal_head")(h).reshape(-1, K, 2)  # in 10 m units
        goal_emb = MLP((d,), final_act=True, name="goal_embed")(goals)
        hk = jnp.broadcast_to(h[:, None], (h.shape[0], K, d))
        z = jnp.concatenate([hk, goal_emb], -1)
        body = MLP((d, d, (F - 1) * 2), name="reg_head")(z).reshape(-1, K, F - 1, 2)
        # the regression branch completes the path as a residual on the straight line to the
        # goal: a prior that makes steps 1..T-1 learnable as fast as the goal itself
        ramp = (jnp.arange(1, F, dtype=h.dtype) / F)[None, None, :, None]
        body = body + ramp * goals[:, :, None]
        traj = jnp.concatenate([body, goals[:, :, None]], axis=2)  # (N, K, F, 2)
        traj_emb = MLP((d,), final_act=True, name="traj_embed")(traj.reshape(-1, K, F * 2))
        scores = MLP((d, d, 1), name="score_head")(jnp.concatenate([z, traj_emb], -1))[..., 0]
        return traj / COORD_SCALE, scores
