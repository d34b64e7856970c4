"""Masked gather and segment reductions over padded edge lists.

Indices equal to (or beyond) the number of nodes are padding: gathers read zeros and
segment reductions drop them, so padded edges contribute nothing.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


def gather(h: jax.Array, idx: jax.Array) -> jax.Array:
    """h (N, d), idx (E,) -> (E, d) (any index shape: idx (B, L) -> (B, L, d));
    out-of-range (padding) rows are zeros (False for a boolean h)."""
    return jnp.take(h, idx, axis=0, mode="fill", fill_value=0)


def segment_max(data: jax.Array, seg: jax.Array, mask: jax.Array, num: int) -> jax.Array:
    """Max of ``data`` (E, d) over edges into each of ``num`` segments; 0 where a segment
    has no (unmasked) edge, so neither -inf nor NaN reaches the output or the gradient."""
    seg = jnp.where(mask, seg, num)
    out = _segment_max(data, seg, num)
    # an empty segment holds the max's identity, -inf; no finite message can equal it (a
    # count of edges per segment would say the same at the cost of another scatter)
    return jnp.where(out == -jnp.inf, 0.0, out)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _segment_max(data: jax.Array, seg: jax.Array, num: int) -> jax.Array:
    """``jax.ops.segment_max`` with a cheaper gradient of the same value: each segment's
    cotangent goes to the edges that hold its max, split evenly among ties, as JAX's own
    rule does. JAX differentiates the scatter-max through its JVP (gathers of operand and
    result, a scatter-add of tie counts and one of the tangents); this is one gather of
    the result, one scatter-add for the ties and one gather of the cotangent, about 2.5x
    faster on CPU for the operator's edge arrays."""
    return jax.ops.segment_max(data, seg, num_segments=num)


def _segment_max_fwd(data, seg, num):
    out = jax.ops.segment_max(data, seg, num_segments=num)
    return out, (data, seg, out)


def _segment_max_bwd(num, res, g):
    data, seg, out = res
    # padding edges (seg == num) read +inf and so never win
    win = data == jnp.take(out, seg, axis=0, mode="fill", fill_value=jnp.inf)  # (E, d)
    ties = jax.ops.segment_sum(win.astype(g.dtype), seg, num_segments=num)  # (num, d)
    share = jnp.take(g / jnp.maximum(ties, 1.0), seg, axis=0, mode="fill", fill_value=0)
    return jnp.where(win, share, 0.0), None


_segment_max.defvjp(_segment_max_fwd, _segment_max_bwd)


def segment_mean(data: jax.Array, seg: jax.Array, mask: jax.Array, num: int) -> jax.Array:
    """Mean over edges into each segment; 0 for a segment with no edge."""
    seg = jnp.where(mask, seg, num)
    # summed in float32 whatever the compute dtype (bf16 sums of many edges lose digits)
    acc = jnp.promote_types(data.dtype, jnp.float32)
    total = jax.ops.segment_sum((data * mask[:, None]).astype(acc), seg, num_segments=num)
    count = jax.ops.segment_sum(mask.astype(acc), seg, num_segments=num)
    return (total / jnp.maximum(count, 1.0)[:, None]).astype(data.dtype)
