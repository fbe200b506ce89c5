"""Context normalization and PointCN: per-correspondence weights from the matches of one pair.

Context normalization runs over the correspondences of one pair: nothing couples the pairs of a
batch (there is no BatchNorm).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["context_norm", "ContextNorm", "PointCN"]


def context_norm(x: jax.Array, mask: jax.Array | None = None, eps: float = 1e-3) -> jax.Array:
    """Context Normalization (Yi et al. 2018): normalize each channel over the points of one pair.

    ``(x − μ) / sqrt(σ² + eps)`` with ``μ``, ``σ²`` the mean and variance over the ``N``
    points of each example (over the points with ``mask > 0`` when a mask is given; a pair
    with no valid point uses ``μ = 0``, ``σ² = 0``).

    Args:
      x: ``(B, N, C)``.
      mask: ``(B, N)`` or None.
      eps: added to the variance (CNe uses 1e-3).
    Returns:
      ``(B, N, C)``.
    """
    if mask is None:
        mean = jnp.mean(x, axis=1, keepdims=True)
        var = jnp.mean((x - mean) ** 2, axis=1, keepdims=True)
    else:
        m = mask.astype(x.dtype)[..., None]
        cnt = jnp.maximum(jnp.sum(m, axis=1, keepdims=True), 1.0)
        mean = jnp.sum(m * x, axis=1, keepdims=True) / cnt
        var = jnp.sum(m * (x - mean) ** 2, axis=1, keepdims=True) / cnt
    return (x - mean) / jnp.sqrt(var + eps)


class ContextNorm(nn.Module):
    """:func:`context_norm` followed by a learned per-channel scale and bias.

    The affine takes the place of the BatchNorm that CNe puts after context normalization
    (BatchNorm would couple the pairs of a batch).
    """

    eps: float = 1e-3

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        shape = (1,) * (x.ndim - 1) + (c,)
        return context_norm(x, mask, self.eps) * scale.reshape(shape) + bias.reshape(shape)


class PointCN(nn.Module):
    """PointCN (Yi et al. 2018, "Learning to Find Good Correspondences").

    Per correspondence: ``Dense(channels)`` → ``blocks`` residual blocks, each
    ``(Dense → ContextNorm → ReLU) × 2`` plus the skip connection → ``Dense(1)``. Dense layers
    act on every correspondence alone (CNe's 1×1 convolutions); context norm is the only
    operation that sees the other correspondences, and only those of the same pair.

    Call with ``x: (B, N, C_in)`` and optional ``mask: (B, N)``; returns logits ``(B, N)``.
    """

    channels: int = 128
    blocks: int = 6
    eps: float = 1e-3

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        b, n, _ = x.shape
        c = self.channels

        def dense(features: int, name: str, v: jax.Array) -> jax.Array:
            # on (B·N, C): XLA:CPU runs the backward of a 2-D matmul far faster than of
            # (B, N, C) @ (C, C'), whose weight gradient contracts two axes
            return nn.Dense(features, name=name)(v.reshape(b * n, -1)).reshape(b, n, features)

        h = dense(c, "input", x)
        for i in range(self.blocks):
            y = h
            for j in range(2):
                y = dense(c, f"block{i}_dense{j}", y)
                y = ContextNorm(self.eps, name=f"block{i}_cn{j}")(y, mask)
                y = nn.relu(y)
            h = h + y
        return dense(1, "output", h)[..., 0]
