"""The motion encoding module: two shared 2-layer MLPs embed, per snapshot, the agent
states (positions, velocity, heading, type) and the displacements; two 1-layer GRUs run
over the snapshots (causal: M_p sees snapshots 1..p); a linear layer fuses them."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.model.layers import MLP
from hgcrn_jax.scenario import OBJECT_TYPES


class MotionEncoder(nn.Module):
    hidden: int

    @nn.compact
    def __call__(
        self, state: jax.Array, agent_type: jax.Array, disp: jax.Array, valid: jax.Array
    ) -> jax.Array:
        """state (P, N, 6), agent_type (N,), disp (P, N, TAU*3), valid (P, N) -> (P, N, d)."""
        d = self.hidden
        onehot = jax.nn.one_hot(agent_type, len(OBJECT_TYPES))
        onehot = jnp.broadcast_to(onehot, state.shape[:2] + onehot.shape[-1:])
        v = valid[..., None].astype(state.dtype)
        pos = MLP((d, d), final_act=True, name="pos_mlp")(jnp.concatenate([state, onehot], -1)) * v
        dsp = MLP((d, d), final_act=True, name="disp_mlp")(disp) * v
        # GRUs over snapshots: nn.RNN wants (batch, time, features)
        gp = nn.RNN(nn.GRUCell(d), name="pos_gru")(jnp.swapaxes(pos, 0, 1))
        gd = nn.RNN(nn.GRUCell(d), name="disp_gru")(jnp.swapaxes(dsp, 0, 1))
        fused = nn.Dense(d, name="fuse")(jnp.concatenate([gp, gd], -1))
        return jnp.swapaxes(fused, 0, 1)
