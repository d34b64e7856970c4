"""Mixed precision (``model.dtype``): the parameters are stored, updated and checkpointed
in float32; the forward pass reads them cast to the compute dtype, so the encoder's
matmuls and activations run in bfloat16 while the gradients reaching the float32
parameters, the optimizer state and the loss stay float32. Inside the model the encoder's
inputs are cast (``HGCRN``), the decoder reads the encoder's state back in float32 (the
trajectories are metres in a scene up to ~100 m across, where bfloat16 would round to
0.25-0.5 m), LayerNorm statistics are float32 (Flax computes them so), and segment sums
accumulate in float32 (``ops.segment_mean``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

DTYPES = ("float32", "bfloat16")


def cast_floats(tree: Any, dtype: str) -> Any:
    """Every floating leaf of ``tree`` in ``dtype``; other leaves (indices, masks) as they
    are."""
    want = jnp.dtype(dtype)

    def one(x):
        if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != want:
            return x.astype(want)
        return x

    return jax.tree.map(one, tree)


def forward(module: nn.Module, dtype: str) -> Callable[[Any, Any], Any]:
    """``(params, inputs) -> outputs`` of ``module`` with its parameters read in
    ``dtype`` (``module.apply`` itself for float32)."""
    if jnp.dtype(dtype) == jnp.float32:
        return module.apply
    return lambda params, inputs: module.apply(cast_floats(params, dtype), inputs)
