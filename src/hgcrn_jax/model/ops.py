"""Masked gather and segment reductions over padded edge lists.

Indices equal to (or beyond) the number of nodes are padding: gathers read zeros and
segment reductions drop them, so padded edges contribute nothing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gather(h: jax.Array, idx: jax.Array) -> jax.Array:
    """h (N, d), idx (E,) -> (E, d); out-of-range (padding) rows are zeros."""
    return jnp.take(h, idx, axis=0, mode="fill", fill_value=0)


def segment_max(data: jax.Array, seg: jax.Array, mask: jax.Array, num: int) -> jax.Array:
    """Max of ``data`` (E, d) over edges into each of ``num`` segments; 0 where a segment
    has no (unmasked) edge, so neither -inf nor NaN reaches the output or the gradient."""
    seg = jnp.where(mask, seg, num)
    out = jax.ops.segment_max(data, seg, num_segments=num)
    count = jax.ops.segment_sum(mask.astype(data.dtype), seg, num_segments=num)
    return jnp.where(count[:, None] > 0, out, 0.0)


def segment_mean(data: jax.Array, seg: jax.Array, mask: jax.Array, num: int) -> jax.Array:
    """Mean over edges into each segment; 0 for a segment with no edge."""
    seg = jnp.where(mask, seg, num)
    total = jax.ops.segment_sum(data * mask[:, None], seg, num_segments=num)
    count = jax.ops.segment_sum(mask.astype(data.dtype), seg, num_segments=num)
    return total / jnp.maximum(count, 1.0)[:, None]
