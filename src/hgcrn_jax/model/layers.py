"""Small building blocks: an MLP, and a Dense layer over the parts of a concatenation
that never builds the concatenation."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax

from hgcrn_jax.model.ops import gather

Array = jax.Array


class Gathered(NamedTuple):
    """The part ``gather(nodes, idx)`` (E, w), given as its node rows (N, w) and the
    edges' indices (E,), so that a layer reading it can project whichever is shorter:
    with fewer nodes than edges it projects the N rows and gathers the projections
    (the same values: each output row is the same dot products; bit for bit on CPU)."""

    nodes: Array  # (N, w)
    idx: Array  # (E,); out-of-range (padding) rows read zeros, before and after projection


Part = Array | Gathered


class PartsDense(nn.Module):
    """``Dense(features)(concatenate(parts, -1))`` without the concatenation: one kernel
    of shape (sum of widths, features), as Dense would hold, applied part by part. A
    ``Gathered`` part is projected before it is gathered when it has fewer node rows than
    edges (agents as sources: 4096 rows against 14-26 thousand edges at the av2 preset's
    batch 32), after it otherwise."""

    features: int

    @nn.compact
    def __call__(self, *parts: Part) -> Array:
        widths = [(p.nodes if isinstance(p, Gathered) else p).shape[-1] for p in parts]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(widths), self.features))
        y = self.param("bias", nn.initializers.zeros, (self.features,))
        start = 0
        for p, w in zip(parts, widths):
            k = kernel[start : start + w]
            if not isinstance(p, Gathered):
                y = y + p @ k
            elif p.nodes.shape[0] < p.idx.shape[0]:
                y = y + gather(p.nodes @ k, p.idx)
            else:
                y = y + gather(p.nodes, p.idx) @ k
            start += w
        return y


class MLP(nn.Module):
    """Linear layers with ReLU between them (none after the last unless ``final_act``);
    with ``norm``, a LayerNorm before each ReLU. The input may be given as several parts
    (the pieces of a concatenation; see ``PartsDense``). ``last_scale`` < 1 starts the
    output near zero (the last layer's weights drawn with variance scale ``last_scale``)."""

    features: Sequence[int]
    final_act: bool = False
    norm: bool = False
    last_scale: float = 1.0  # the last layer's initial weights scaled by this (2+ layers)

    @nn.compact
    def __call__(self, *x: Part) -> Array:
        y = PartsDense(self.features[0], name="Dense_0")(*x)
        last = nn.initializers.variance_scaling(self.last_scale, "fan_in", "truncated_normal")
        for i, f in enumerate(self.features):
            if i > 0:
                init = last if i + 1 == len(self.features) else nn.initializers.lecun_normal()
                y = nn.Dense(f, kernel_init=init, name=f"Dense_{i}")(y)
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
