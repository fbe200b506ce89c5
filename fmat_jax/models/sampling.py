"""Differentiable sampling of feature maps: bilinear interpolation, windowed correlation, soft-argmax.

Positions are fractional feature-map ``(column, row)``
(:func:`fmat_jax.models.coords.pixels_to_feature`), clamped to the map (border mode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "unit_normalize",
    "bilinear_corners",
    "bilinear_sample",
    "sample_unit",
    "window_correlation",
    "soft_argmax",
]


def unit_normalize(x: jax.Array) -> jax.Array:
    """``x`` divided by its L2 norm over the last axis (``1e-12`` under the root: a zero vector stays
    zero, with finite gradients). Any shape ``(…, C)``."""
    return x / jnp.sqrt(jnp.sum(x**2, axis=-1, keepdims=True) + 1e-12)


def bilinear_corners(uv: jax.Array, h: int, w: int):
    """Indices and weights of the four neighbours of ``uv`` (clamped to the map, border mode).

    Args:
      uv: ``(…, 2)`` fractional ``(column, row)`` on an ``(h, w)`` map.
      h, w: the map's size.
    Returns:
      ``(idx, wts)``: four ``(…,)`` int32 indices into the row-major flattened map (``i·w + j``)
      and their four ``(…,)`` bilinear weights (summing to 1), in the order top-left, top-right,
      bottom-left, bottom-right.
    """
    u = jnp.clip(uv[..., 0], 0.0, w - 1.0)
    v = jnp.clip(uv[..., 1], 0.0, h - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0.0, max(w - 2, 0))
    v0 = jnp.clip(jnp.floor(v), 0.0, max(h - 2, 0))
    fu, fv = u - u0, v - v0
    u0i, v0i = u0.astype(jnp.int32), v0.astype(jnp.int32)
    u1i, v1i = jnp.minimum(u0i + 1, w - 1), jnp.minimum(v0i + 1, h - 1)
    idx = (v0i * w + u0i, v0i * w + u1i, v1i * w + u0i, v1i * w + u1i)
    wts = ((1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv)
    return idx, wts


def bilinear_sample(fmap: jax.Array, uv: jax.Array) -> jax.Array:
    """Bilinear sampling of one feature map at fractional positions (border clamped).

    Differentiable w.r.t. ``fmap`` and ``uv`` (zero position gradient outside the map).

    Args:
      fmap: ``(h, w, C)``.
      uv: ``(N, 2)`` fractional ``(column, row)`` (see :func:`~fmat_jax.models.coords.pixels_to_feature`).
    Returns:
      ``(N, C)``.
    """
    h, w, c = fmap.shape
    flat = fmap.reshape(h * w, c)
    idx, wts = bilinear_corners(uv, h, w)
    return sum(wt[:, None] * flat[i] for i, wt in zip(idx, wts))


def sample_unit(fmap: jax.Array, uv: jax.Array) -> jax.Array:
    """Unit descriptors at fractional positions: :func:`bilinear_sample`, then :func:`unit_normalize`
    (interpolating unit vectors shortens them). ``fmap (h, w, C)``, ``uv (N, 2)`` → ``(N, C)``."""
    return unit_normalize(bilinear_sample(fmap, uv))


def window_correlation(
    desc: jax.Array, fmap: jax.Array, uv: jax.Array, radius: int
) -> tuple[jax.Array, jax.Array]:
    """Correlation of each descriptor with a feature map on a window around its own position.

    For descriptor ``n`` and window offset ``(a, b) ∈ [-radius, radius]²`` (in feature-map
    steps) the value is the bilinear interpolation, at ``uv_n + (a, b)``, of the correlation
    ``⟨desc_n, fmap[i, j]⟩`` on the integer grid. Computed from one
    ``(2·radius + 2)²`` integer patch per descriptor (all window points share the fractional
    part of ``uv_n``), so only the patch is gathered, not the full correlation volume.
    Positions are clamped to the map (border mode). Differentiable w.r.t. ``desc``, ``fmap``
    and ``uv``.

    Args:
      desc: ``(N, D)``.
      fmap: ``(h, w, D)``.
      uv: ``(N, 2)`` fractional ``(column, row)`` of the window centres.
      radius: window half-size ``r`` (the window has ``K = (2r + 1)²`` points).
    Returns:
      ``(values, uv_k)``: ``(N, K)`` correlations and ``(N, K, 2)`` their (clamped)
      fractional positions, row-major over ``(b, a)``.
    """
    h, w, d = fmap.shape
    n = desc.shape[0]
    size = 2 * radius + 1
    u = jnp.clip(uv[:, 0], 0.0, w - 1.0)
    v = jnp.clip(uv[:, 1], 0.0, h - 1.0)
    u0, v0 = jnp.floor(u), jnp.floor(v)
    fu, fv = (u - u0)[:, None, None], (v - v0)[:, None, None]
    k = jnp.arange(-radius, radius + 2)
    cols = jnp.clip(u0.astype(jnp.int32)[:, None] + k[None, :], 0, w - 1)  # (N, size + 1)
    rows = jnp.clip(v0.astype(jnp.int32)[:, None] + k[None, :], 0, h - 1)
    idx = rows[:, :, None] * w + cols[:, None, :]  # (N, size + 1, size + 1)
    patch = fmap.reshape(h * w, d)[idx.reshape(n, -1)]  # (N, (size + 1)², D)
    c = jnp.einsum("nd,nkd->nk", desc, patch).reshape(n, size + 1, size + 1)
    vals = (1 - fv) * ((1 - fu) * c[:, :-1, :-1] + fu * c[:, :-1, 1:]) + fv * (
        (1 - fu) * c[:, 1:, :-1] + fu * c[:, 1:, 1:]
    )
    off = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    pu = jnp.clip(u[:, None, None] + off[None, None, :], 0.0, w - 1.0)
    pv = jnp.clip(v[:, None, None] + off[None, :, None], 0.0, h - 1.0)
    uv_k = jnp.stack(jnp.broadcast_arrays(pu, pv), axis=-1).reshape(n, size * size, 2)
    return vals.reshape(n, size * size), uv_k


def soft_argmax(logits: jax.Array, positions: jax.Array) -> jax.Array:
    """Expected position under ``softmax(logits)``: ``Σ_k softmax(l)_k p_k``.

    Args:
      logits: ``(…, K)``.
      positions: ``(…, K, 2)`` or ``(K, 2)`` (shared by all leading indices).
    Returns:
      ``(…, 2)``.
    """
    p = jax.nn.softmax(logits, axis=-1)
    if positions.ndim == 2:
        return p @ positions
    return jnp.einsum("...k,...kd->...d", p, positions)


def window_offsets(r: int) -> jax.Array:
    """``((2r+1)², 2)`` float32 whole-pixel offsets ``(dx, dy)`` in ``[-r, r]²``, row-major over ``(dy, dx)``."""
    o = jnp.arange(-r, r + 1, dtype=jnp.float32)
    gy, gx = jnp.meshgrid(o, o, indexing="ij")
    return jnp.stack([gx, gy], -1).reshape(-1, 2)
