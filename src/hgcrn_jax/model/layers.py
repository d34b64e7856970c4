"""Small building blocks: an MLP, and a Dense layer over the parts of a concatenation
that never builds the concatenation."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax

Array = jax.Array


class PartsDense(nn.Module):
    """``Dense(features)(concatenate(parts, -1))`` without the concatenation: one kernel
    of shape (sum of widths, features), as Dense would hold, applied part by part."""

    features: int

    @nn.compact
    def __call__(self, *parts: Array) -> Array:
        widths = [p.shape[-1] for p in parts]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(widths), self.features))
        y = self.param("bias", nn.initializers.zeros, (self.features,))
        start = 0
        for p, w in zip(parts, widths):
            y = y + p @ kernel[start : start + w]
            start += w
        return y


class MLP(nn.Module):
    """Linear layers with ReLU between them (none after the last unless ``final_act``);
    with ``norm``, a LayerNorm before each ReLU. The input may be given as several parts
    (the pieces of a concatenation; see ``PartsDense``)."""

    features: Sequence[int]
    final_act: bool = False
    norm: bool = False

    @nn.compact
    def __call__(self, *x: Array) -> Array:
        y = PartsDense(self.features[0], name="Dense_0")(*x)
        for i, f in enumerate(self.features):
            if i > 0:
                y = nn.Dense(f, name=f"Dense_{i}")(y)
            if i + 1 < len(self.features) or self.final_act:
                if self.norm:
                    y = nn.LayerNorm(dtype=y.dtype, name=f"LayerNorm_{i}")(y)
                y = nn.relu(y)
        return y


class Norm(nn.Module):
    """LayerNorm, or the identity when ``enabled`` is False."""

    enabled: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        # the output keeps the input's dtype (Flax would promote it to the float32 of its
        # statistics); the statistics themselves are float32
        return nn.LayerNorm(dtype=x.dtype, name="LayerNorm_0")(x) if self.enabled else x
