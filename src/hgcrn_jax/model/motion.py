"""The motion encoding module: two shared 2-layer MLPs embed, per snapshot, the agent
states (positions, velocity, heading, type) and the displacements; two 1-layer GRUs run
over the snapshots (causal: M_p sees snapshots 1..p); a linear layer fuses them.

A snapshot in which an agent is not observed enters as zeros; its GRU step is masked, so
the agent's state stays what it was (a GRU fed zeros would still move its state, and an
agent that appears late would start from a state that depends on how long it was absent).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.model.layers import MLP
from hgcrn_jax.scenario import OBJECT_TYPES


class MaskedGRU(nn.Module):
    """A GRU over the leading (time) axis that keeps its state where ``valid`` is False:
    x (P, N, d_in), valid (P, N) -> states (P, N, d)."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array, valid: jax.Array) -> jax.Array:
        def step(cell, h, inputs):
            xt, vt = inputs
            h_new, _ = cell(h, xt)
            h = jnp.where(vt[:, None], h_new, h)
            return h, h

        scan = nn.scan(
            step, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0
        )
        h0 = jnp.zeros((x.shape[1], self.features), x.dtype)
        _, states = scan(nn.GRUCell(self.features, name="cell"), h0, (x, valid))
        return states


def local_motion(state: jax.Array, disp: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Each snapshot's velocity (P, N, 2) and displacements (P, N, TAU*3) rotated into the
    agent's frame at that snapshot (its heading then): the same manoeuvre reads the same
    whichever way the agent faces, and snapshot p still sees nothing after p."""
    c, s = state[..., 4:5], state[..., 5:6]  # (P, N, 1)
    vx, vy = state[..., 2:3], state[..., 3:4]
    vel = jnp.concatenate([c * vx + s * vy, -s * vx + c * vy], -1)
    d = disp.reshape(*disp.shape[:2], -1, 3)  # (P, N, TAU, 3): dx, dy, valid
    c, s = c[..., None], s[..., None]
    dx, dy = d[..., 0:1], d[..., 1:2]
    rot = jnp.concatenate([c * dx + s * dy, -s * dx + c * dy, d[..., 2:3]], -1)
    return vel, rot.reshape(disp.shape)


class MotionEncoder(nn.Module):
    hidden: int
    local: bool = True  # add the agent-frame velocity and displacements (``local_motion``)

    @nn.compact
    def __call__(
        self, state: jax.Array, agent_type: jax.Array, disp: jax.Array, valid: jax.Array
    ) -> jax.Array:
        """state (P, N, 6), agent_type (N,), disp (P, N, TAU*3), valid (P, N) -> (P, N, d)."""
        d = self.hidden
        onehot = jax.nn.one_hot(agent_type, len(OBJECT_TYPES), dtype=state.dtype)
        onehot = jnp.broadcast_to(onehot, state.shape[:2] + onehot.shape[-1:])
        v = valid[..., None].astype(state.dtype)
        parts = [state, onehot]
        if self.local:
            vel, disp_local = local_motion(state, disp)
            parts.append(vel)
            disp = disp_local  # displacements in the agent's frame instead
        pos = MLP((d, d), final_act=True, name="pos_mlp")(*parts) * v
        dsp = MLP((d, d), final_act=True, name="disp_mlp")(disp) * v
        gp = MaskedGRU(d, name="pos_gru")(pos, valid)
        gd = MaskedGRU(d, name="disp_gru")(dsp, valid)
        return nn.Dense(d, name="fuse")(jnp.concatenate([gp, gd], -1))
