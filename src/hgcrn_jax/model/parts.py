"""The package's own parts, registered under the names the configuration uses (see
``registry``). Importing this module registers them."""

from __future__ import annotations

from functools import partial

import flax.linen as nn
import jax.numpy as jnp

from hgcrn_jax.model.decoder import PATH_DEGREE, AnchoredDecoder, PaperDecoder
from hgcrn_jax.model.hetero_conv import GCM, HeteroConv, HomoConv
from hgcrn_jax.model.losses import loss_fn
from hgcrn_jax.model.map_encoder import MapEncoder
from hgcrn_jax.model.motion import MotionEncoder
from hgcrn_jax.model.registry import register


class StateEmbedding(nn.Module):
    """No motion encoder: each snapshot's agent state embedded by one linear layer
    (table IV's "GCM without motion encoding")."""

    hidden: int
    local: bool = False  # ignored: kept for the motion-encoder interface

    @nn.compact
    def __call__(self, state, agent_type, disp, valid):
        return nn.Dense(self.hidden, name="state_embed")(state)


register("conv", "hetero", HeteroConv)  # the paper's operator, eqs. 6-10
register("conv", "homo", HomoConv)  # HomoGCN
register("gcm", "stack", GCM)
register("gate", "sum", lambda h, m: h + m)  # the paper's g
register("gate", "max", jnp.maximum)
register("map_encoder", "sage", MapEncoder)
register("motion_encoder", "gru", MotionEncoder)
register("motion_encoder", "none", StateEmbedding)
register("decoder", "anchored", AnchoredDecoder)
register("decoder", "paper", PaperDecoder)
register("decoder", "smooth", partial(AnchoredDecoder, path_degree=PATH_DEGREE))
register("decoder", "lanes", partial(AnchoredDecoder, lane_goals=True))
register("decoder", "kinematic", partial(AnchoredDecoder, lane_goals=True, kinematic=True))
register(
    "decoder",
    "worlds",
    partial(AnchoredDecoder, lane_goals=True, kinematic=True, world_scores=True),
)
register("loss", "hgcrn", loss_fn)
