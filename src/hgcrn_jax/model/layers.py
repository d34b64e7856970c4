"""Small building blocks."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax


class MLP(nn.Module):
    """Linear layers with ReLU between them (none after the last unless ``final_act``);
    with ``norm``, a LayerNorm before each ReLU."""

    features: Sequence[int]
    final_act: bool = False
    norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, f in enumerate(self.features):
            x = nn.Dense(f)(x)
            if i + 1 < len(self.features) or self.final_act:
                if self.norm:
                    x = nn.LayerNorm()(x)
                x = nn.relu(x)
        return x


class Norm(nn.Module):
    """LayerNorm, or the identity when ``enabled`` is False."""

    enabled: bool = True

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.LayerNorm()(x) if self.enabled else x
