"""Small building blocks: an MLP, a LayerNorm with a hand-written gradient, and a Dense
layer over the parts of a concatenation that never builds the concatenation."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: Array, scale: Array, bias: Array, eps: float = 1e-6) -> Array:
    """LayerNorm over the last axis: x (..., d), scale and bias (d,).

    Same function as ``flax.linen.LayerNorm`` (two-pass variance). The gradient is written
    out so that XLA gets two row reductions and one element-wise pass instead of the
    chain autodiff makes of mean, variance and rsqrt: on CPU this is most of the cost of
    a norm's backward pass (measured ~2x faster on the operator's edge arrays).
    """
    return _layer_norm_fwd(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    mu = jnp.mean(x, -1, keepdims=True)
    xc = x - mu
    rstd = jax.lax.rsqrt(jnp.mean(xc * xc, -1, keepdims=True) + eps)
    xhat = xc * rstd
    return xhat * scale + bias, (xhat, rstd, scale)


def _layer_norm_bwd(eps, res, g):
    xhat, rstd, scale = res
    gx = g * scale
    dx = rstd * (
        gx - jnp.mean(gx, -1, keepdims=True) - xhat * jnp.mean(gx * xhat, -1, keepdims=True)
    )
    axes = tuple(range(g.ndim - 1))
    return dx, jnp.sum(g * xhat, axes), jnp.sum(g, axes)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class LayerNorm(nn.Module):
    """``flax.linen.LayerNorm`` (same parameters ``scale`` and ``bias``) on ``layer_norm``."""

    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, x: Array) -> Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (d,))
        bias = self.param("bias", nn.initializers.zeros, (d,))
        return layer_norm(x, scale, bias, self.epsilon)


class PartsDense(nn.Module):
    """``Dense(features)(concatenate(parts, -1))`` without the concatenation: one kernel
    of shape (sum of widths, features), as Dense would hold, applied part by part. Parts
    of width <= 4 (coordinate offsets) are multiplied out element-wise, not by a matmul."""

    features: int

    @nn.compact
    def __call__(self, *parts: Array) -> Array:
        widths = [p.shape[-1] for p in parts]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(widths), self.features))
        y = self.param("bias", nn.initializers.zeros, (self.features,))
        start = 0
        for p, w in zip(parts, widths):
            k = kernel[start : start + w]
            if w <= 4:
                for i in range(w):
                    y = y + p[..., i : i + 1] * k[i]
            else:
                y = y + p @ k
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
                    y = LayerNorm(name=f"LayerNorm_{i}")(y)
                y = nn.relu(y)
        return y


class Norm(nn.Module):
    """LayerNorm, or the identity when ``enabled`` is False."""

    enabled: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return LayerNorm(name="LayerNorm_0")(x) if self.enabled else x
