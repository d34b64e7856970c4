"""The map encoder: a 2-layer GraphSAGE-style network over the lane graph.

Each layer concatenates a node's state with the mean of its neighbours' states per lane
relation (predecessor, successor, left, right), then a linear layer, ReLU and a residual.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hgcrn_jax.model.graph_batch import Edges
from hgcrn_jax.model.layers import MLP
from hgcrn_jax.model.ops import gather, segment_mean


class MapEncoder(nn.Module):
    hidden: int
    num_layers: int = 2

    @nn.compact
    def __call__(
        self, lane_feat: jax.Array, lane_mask: jax.Array, relations: tuple[Edges, ...]
    ) -> jax.Array:
        n = lane_feat.shape[0]
        x = MLP((self.hidden, self.hidden), final_act=True)(lane_feat)
        for i in range(self.num_layers):
            aggs = [segment_mean(gather(x, e.src), e.tgt, e.mask, n) for e in relations]
            x = nn.relu(
                nn.Dense(self.hidden, name=f"sage_{i}")(jnp.concatenate([x, *aggs], -1)) + x
            )
        return x * lane_mask[:, None]
