"""Building blocks shared by the networks: encoder, pooling, context norm, PointCN, heads.

Coordinates (see ``docs/ARCHITECTURE.md``): points are ``(x, y)`` model-input pixels with the
origin at the centre of the top-left pixel. A feature map of stride ``s`` (``s`` a power of
two) has its element ``(i, j)`` centred on the pixel block it summarizes, at
``x = s·j + (s − 1)/2``, ``y = s·i + (s − 1)/2`` (:func:`feature_positions`); the encoder's
downsampling convolutions (kernel 4 / stride 2 / padding 1 and kernel 2 / stride 2) are
symmetric about these block centres, so the convention is exact, not approximate.

The networks see points "normalized to [-1, 1] by the image size": the image area
``[-0.5, W − 0.5] × [-0.5, H − 0.5]`` maps onto ``[-1, 1]²`` by the affine map
:func:`normalization_matrix` ``T`` (``x_n = (2x + 1)/W − 1``); an F estimated in those
coordinates is brought back to pixels by ``F = T2ᵀ F_n T1``.

Nothing here couples the examples of a batch: there is no BatchNorm, context normalization
runs over the correspondences of one pair, and per-image standardization uses one image.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fmat_jax import geometry

__all__ = [
    "check_images",
    "check_points",
    "standardize_images",
    "feature_positions",
    "normalization_matrix",
    "normalize_points",
    "pixels_to_feature",
    "bilinear_sample",
    "window_correlation",
    "soft_argmax",
    "soft_location_pool",
    "location_aware_max_pool",
    "context_norm",
    "ContextNorm",
    "PointCN",
    "Encoder",
    "FCHead",
    "FC_INIT_PARAMS",
    "FC_INIT_PARAMS_BY_PARAMETRIZATION",
    "FC_INIT_MAX_COEFFICIENT",
    "check_fc_parametrization",
    "fc_init_params",
    "sampson_distance",
    "fc_head_to_pixels",
    "weighted_eight_point_head",
    "W8PT_HEAD_DEFAULTS",
    "W8PT_HEAD_FIELDS",
    "W8ptHeadFields",
    "add_w8pt_head_config",
]

_ACT_SLOPE = 0.1  # leaky-ReLU slope of the convolutional encoders


def check_images(inputs: dict, *, multiple: int = 8) -> tuple[int, int, int]:
    """Check ``image1``/``image2`` of a batch and return ``(B, H, W)``.

    Args:
      inputs: batch dict with ``image1``, ``image2`` of shape ``(B, H, W)``.
      multiple: ``H`` and ``W`` must be multiples of it (0 or 1: no constraint).
    Raises:
      ValueError: a key is missing, the shapes differ or are not ``(B, H, W)``, or ``H``/``W``
        is not a multiple of ``multiple``.
    """
    for key in ("image1", "image2"):
        if key not in inputs:
            raise ValueError(f"batch inputs: missing key {key!r}; found keys {sorted(inputs)}")
        if jnp.ndim(inputs[key]) != 3:
            raise ValueError(
                f"batch inputs[{key!r}]: expected shape (B, H, W), got {tuple(jnp.shape(inputs[key]))}"
            )
    s1, s2 = tuple(jnp.shape(inputs["image1"])), tuple(jnp.shape(inputs["image2"]))
    if s1 != s2:
        raise ValueError(f"batch inputs: image1 has shape {s1} but image2 has shape {s2}")
    b, h, w = s1
    if multiple > 1 and (h % multiple or w % multiple):
        raise ValueError(
            f"batch inputs['image1']: height and width must be multiples of {multiple}, "
            f"got (H, W) = ({h}, {w})"
        )
    return b, h, w


def check_points(x: jax.Array, name: str, batch: int, n: int | None = None) -> jax.Array:
    """Check a ``(B, N, 2)`` point array of the batch (``n`` None: any ``N``)."""
    shape = tuple(jnp.shape(x))
    if len(shape) != 3 or shape[0] != batch or shape[2] != 2 or (n is not None and shape[1] != n):
        want = f"({batch}, {'N' if n is None else n}, 2)"
        raise ValueError(f"batch inputs[{name!r}]: expected shape {want}, got {shape}")
    return jnp.asarray(x, jnp.float32)


def standardize_images(images: jax.Array, eps: float = 1e-4) -> jax.Array:
    """Per-image standardization ``(I − mean) / sqrt(var + eps)``.

    Statistics of each image alone (no coupling across the batch); a constant (e.g. all
    black) image becomes all zeros.

    Args:
      images: ``(B, H, W)`` in [0, 1].
    Returns:
      ``(B, H, W, 1)`` float32.
    """
    x = jnp.asarray(images, jnp.float32)
    mean = jnp.mean(x, axis=(1, 2), keepdims=True)
    var = jnp.mean((x - mean) ** 2, axis=(1, 2), keepdims=True)
    return ((x - mean) / jnp.sqrt(var + eps))[..., None]


def feature_positions(h: int, w: int, stride: int) -> jax.Array:
    """Pixel centres of the elements of an ``(h, w)`` feature map of the given stride.

    Returns:
      ``(h * w, 2)`` float32 ``(x, y)``, row-major (index ``i * w + j``), with
      ``x = stride·j + (stride − 1)/2`` and ``y = stride·i + (stride − 1)/2``.
    """
    off = (stride - 1) / 2.0
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    return jnp.stack([xs.ravel() * stride + off, ys.ravel() * stride + off], axis=1)


def normalization_matrix(width: float, height: float) -> jax.Array:
    """Affine map ``T`` of model-input pixels onto ``[-1, 1]²``: ``x_n = (2x + 1)/W − 1``.

    The pixel area ``[-0.5, W − 0.5]`` maps onto ``[-1, 1]`` (likewise for ``y``).

    Returns:
      ``(3, 3)`` float32 with ``x_n = T x`` (homogeneous).
    """
    sx, sy = 2.0 / width, 2.0 / height
    return jnp.array([[sx, 0.0, 0.5 * sx - 1.0], [0.0, sy, 0.5 * sy - 1.0], [0.0, 0.0, 1.0]], jnp.float32)


def normalize_points(pts: jax.Array, width: float, height: float) -> jax.Array:
    """``(…, 2)`` pixel points to ``[-1, 1]`` coordinates (:func:`normalization_matrix`)."""
    scale = jnp.array([2.0 / width, 2.0 / height], jnp.float32).reshape((1,) * (jnp.ndim(pts) - 1) + (2,))
    return (pts + 0.5) * scale - 1.0


def pixels_to_feature(pts: jax.Array, stride: int) -> jax.Array:
    """Pixel ``(x, y)`` to fractional feature-map ``(column, row)`` of a stride-``stride`` map."""
    return (pts - (stride - 1) / 2.0) / stride


def _bilinear_corners(uv: jax.Array, h: int, w: int):
    """Indices and weights of the four neighbours of ``uv`` (clamped to the map, border mode)."""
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
      uv: ``(N, 2)`` fractional ``(column, row)`` (see :func:`pixels_to_feature`).
    Returns:
      ``(N, C)``.
    """
    h, w, c = fmap.shape
    flat = fmap.reshape(h * w, c)
    idx, wts = _bilinear_corners(uv, h, w)
    return sum(wt[:, None] * flat[i] for i, wt in zip(idx, wts))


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


def _windows_2x2(x: jax.Array) -> jax.Array:
    """``(B, h, w, C)`` with even ``h, w`` to ``(B, h/2, w/2, 4, C)``, window index ``2·dy + dx``."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // 2, 2, w // 2, 2, c)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, h // 2, w // 2, 4, c)


def _check_even(x: jax.Array, name: str) -> None:
    if x.ndim != 4 or x.shape[1] % 2 or x.shape[2] % 2:
        raise ValueError(f"{name}: expected (B, h, w, C) with even h and w, got {tuple(x.shape)}")


def soft_location_pool(
    desc: jax.Array, score: jax.Array, stride: int, temperature: float = 1.0
) -> tuple[jax.Array, jax.Array]:
    """Soft Location Aware Pooling (the E2E matcher's LAP): 2×2 windows, keeping *where*.

    Within each 2×2 window of a stride-``stride`` map, the four elements get weights
    ``softmax(score / temperature)`` (a differentiable arg-max of the learned score), and the
    pooled cell gets the weighted descriptor (re-normalized to unit length) and the weighted
    pixel position of the four elements — the position of the maximum, to sub-pixel
    precision, that the caller appends to the cell's channels.

    Args:
      desc: ``(B, h, w, D)`` descriptors, ``h`` and ``w`` even.
      score: ``(B, h, w)`` or ``(B, h, w, 1)`` learned score.
      stride: stride of ``desc`` in pixels (the output has ``2·stride``).
      temperature: softmax temperature (the score layer's scale is learned, so 1 suffices).
    Returns:
      ``(pooled, positions)``: ``(B, h/2, w/2, D)`` unit descriptors and ``(B, h/2, w/2, 2)``
      pixel ``(x, y)`` of the soft maximum.
    """
    _check_even(desc, "soft_location_pool desc")
    b, h, w, d = desc.shape
    score = score.reshape(b, h, w, 1)
    pos = feature_positions(h, w, stride).reshape(1, h, w, 2)
    wts = jax.nn.softmax(_windows_2x2(score / temperature), axis=3)  # (B, h/2, w/2, 4, 1)
    pooled = jnp.sum(wts * _windows_2x2(desc), axis=3)
    pooled = pooled / jnp.sqrt(jnp.sum(pooled**2, axis=-1, keepdims=True) + 1e-12)
    positions = jnp.sum(wts * _windows_2x2(jnp.broadcast_to(pos, (b, h, w, 2))), axis=3)
    return pooled, positions


def location_aware_max_pool(x: jax.Array, stride: int, image_size: tuple[int, int]) -> jax.Array:
    """DeepF's Location Aware Pooling: 2×2 max pooling that appends where each maximum was.

    For every channel ``c`` and 2×2 window, the output holds the maximum and the
    ``(x, y)`` position of the element it came from, normalized to [-1, 1]
    (:func:`normalize_points`), as two extra channels. Differentiable w.r.t. ``x`` (the
    maximum passes the gradient to its element); the positions are constants.

    Args:
      x: ``(B, h, w, C)`` features of stride ``stride``, ``h`` and ``w`` even.
      stride: stride of ``x`` in pixels.
      image_size: model input ``(H, W)`` (for the [-1, 1] normalization).
    Returns:
      ``(B, h/2, w/2, 3C)``: ``[max (C), x_n (C), y_n (C)]``.
    """
    _check_even(x, "location_aware_max_pool x")
    b, h, w, c = x.shape
    win = _windows_2x2(x)  # (B, h/2, w/2, 4, C)
    k = jnp.argmax(win, axis=3)  # (B, h/2, w/2, C)
    val = jnp.take_along_axis(win, k[:, :, :, None, :], axis=3)[:, :, :, 0, :]
    rows = jnp.arange(h // 2, dtype=jnp.float32)[None, :, None, None]
    cols = jnp.arange(w // 2, dtype=jnp.float32)[None, None, :, None]
    off = (stride - 1) / 2.0
    px = (2.0 * cols + (k % 2).astype(jnp.float32)) * stride + off
    py = (2.0 * rows + (k // 2).astype(jnp.float32)) * stride + off
    height, width = image_size
    xn = (px + 0.5) * (2.0 / width) - 1.0
    yn = (py + 0.5) * (2.0 / height) - 1.0
    return jnp.concatenate([val, jax.lax.stop_gradient(xn), jax.lax.stop_gradient(yn)], axis=-1)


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


class Encoder(nn.Module):
    """Fully convolutional encoder to stride 4 (UCN-style, no spatial transformer).

    Layers (leaky ReLU 0.1 after each but the last, ``c = channels``):
    conv 4×4/2 (pad 1) → ``c[0]`` · conv 3×3 → ``c[0]`` · conv 2×2/2 → ``c[1]`` ·
    conv 3×3 → ``c[1]`` · conv 3×3 → ``c[2]`` · conv 3×3 → ``c[2]``. The strided layers are
    symmetric about the pixel blocks, so element ``(i, j)`` is centred at
    ``(4j + 1.5, 4i + 1.5)`` (:func:`feature_positions`).

    Call with ``x: (B, H, W, C_in)``; returns ``(B, H/4, W/4, c[2])`` (activated).
    """

    channels: Sequence[int] = (16, 32, 64)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if len(self.channels) != 3:
            raise ValueError(f"Encoder channels: expected 3 values, got {tuple(self.channels)}")
        c0, c1, c2 = self.channels
        act = lambda y: nn.leaky_relu(y, _ACT_SLOPE)  # noqa: E731
        x = act(nn.Conv(c0, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)), name="conv0")(x))
        x = act(nn.Conv(c0, (3, 3), padding="SAME", name="conv1")(x))
        x = act(nn.Conv(c1, (2, 2), strides=(2, 2), padding="VALID", name="conv2")(x))
        x = act(nn.Conv(c1, (3, 3), padding="SAME", name="conv3")(x))
        x = act(nn.Conv(c2, (3, 3), padding="SAME", name="conv4")(x))
        x = act(nn.Conv(c2, (3, 3), padding="SAME", name="conv5")(x))
        return x


# The fc heads start near F_n = [t]ₓ with t = (0, 0, 1) (forward motion, epipoles at the image
# centres) in [-1, 1] coordinates: columns f1 = (0, 1, 0), f2 = (−1, 0, 0), f3 = 0·f1 + 0·f2.
FC_INIT_PARAMS = (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0)

# The start of every parametrization of geometry.reconstruct_fc with an untrained head: F_n = [e_k]ₓ
# with k the axis whose epipole makes α = β = 0 (the forward-motion F above for "paper",
# "transposed" and "svd"; sideways motion along x for "pivot1", along y for "pivot2").
FC_INIT_PARAMS_BY_PARAMETRIZATION = {
    "paper": FC_INIT_PARAMS,
    "transposed": (0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
    "pivot1": (0.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0),
    "pivot2": (0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0),
    "svd": (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0),
}

# |α|, |β| above which fc_init_params refuses an F (float32 cannot carry the cancellation it needs)
FC_INIT_MAX_COEFFICIENT = 1e4


def check_fc_parametrization(parametrization: str, field: str = "model.fc_parametrization") -> None:
    """``ValueError`` naming ``field`` unless ``parametrization`` is a key of ``geometry.FC_PARAMETRIZATIONS``."""
    if parametrization not in geometry.FC_PARAMETRIZATIONS:
        raise ValueError(f"{field}: expected one of {sorted(geometry.FC_PARAMETRIZATIONS)}, got {parametrization!r}")


def fc_init_params(F: Sequence[float], parametrization: str, width: int, height: int) -> tuple[float, ...]:
    """The head outputs (last-layer bias) whose F in model-input pixels is ``F`` (up to scale).

    ``F_n = T⁻ᵀ F T⁻¹`` in the heads' [-1, 1] coordinates (:func:`normalization_matrix`), then
    ``geometry.fc_params_from_fundamental(F_n, parametrization)`` (rank-2 part of ``F``), so that
    :func:`fc_head_to_pixels` of the result is ``enforce_rank2(F) / max|·|`` with ``F``'s sign.
    Evaluated eagerly (also inside a trace): the result is a constant of the model.

    Args:
      F: 9 numbers, row-major, ``x2ᵀ F x1 = 0`` in model-input pixels (e.g. the training set's
        prior, ``evaluation.compute_prior(...).at(size, size)`` for ``size = (W, H)``).
      parametrization: a key of ``geometry.FC_PARAMETRIZATIONS``.
      width, height: model input size.
    Returns:
      ``FC_PARAMETRIZATIONS[parametrization]`` floats.
    Raises:
      ValueError: ``F`` is not 9 finite numbers, is zero, or the parametrization cannot express it
        with ``|α|, |β| <=`` :data:`FC_INIT_MAX_COEFFICIENT` (its epipole is at or near infinity
        along the pivot: e.g. a rectified-stereo F with ``"paper"``; ``"pivot1"`` or ``"svd"`` can).
    """
    check_fc_parametrization(parametrization)
    Fa = np.asarray(F, np.float64).reshape(-1)
    if Fa.shape != (9,) or not np.all(np.isfinite(Fa)) or not np.any(Fa != 0):
        raise ValueError(f"model.fc_init_F: expected 9 finite numbers, not all zero (row-major F), got {tuple(F)!r}")
    with jax.ensure_compile_time_eval():
        Ti = np.linalg.inv(np.asarray(normalization_matrix(width, height), np.float64))
        Fn = Ti.T @ Fa.reshape(3, 3) @ Ti
        Fn = Fn / np.abs(Fn).max()
        p = np.asarray(geometry.fc_params_from_fundamental(jnp.asarray(Fn, jnp.float32), parametrization), np.float64)
    if parametrization != "svd":
        coef = np.abs(p[6:8])
        if not np.all(np.isfinite(coef)) or coef.max() > FC_INIT_MAX_COEFFICIENT:
            raise ValueError(
                f"model.fc_init_F: the {parametrization!r} reconstruction layer cannot start at this F: it needs "
                f"|alpha|, |beta| = {tuple(float(c) for c in coef)} (the epipole in [-1, 1] coordinates), above "
                f"{FC_INIT_MAX_COEFFICIENT:g}; use model.fc_parametrization = 'svd' (any rank-2 F) or the pivot "
                f"of the largest entry of F's null vector ('pivot1' for sideways motion)"
            )
    return tuple(float(v) for v in p)


class FCHead(nn.Module):
    """Fully connected layers to the parameters of the reconstruction layer (``[f1, f2, α, β]`` for the paper's).

    ``Dense(hidden[0]) → ReLU → … → Dense(P)`` with ``P = geometry.FC_PARAMETRIZATIONS[parametrization]``;
    the last layer has small weights (std ``1e-3``) and the bias ``init_params`` (None:
    :data:`FC_INIT_PARAMS_BY_PARAMETRIZATION`, for the paper's layer :data:`FC_INIT_PARAMS`), so
    training starts from a finite rank-2 F; the output for a zero input is exactly the bias.

    Call with ``x: (B, K)``; returns ``(B, P)``.
    """

    hidden: Sequence[int] = (512, 256)
    parametrization: str = "paper"
    init_params: Sequence[float] | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        check_fc_parametrization(self.parametrization)
        n_out = geometry.FC_PARAMETRIZATIONS[self.parametrization]
        init = FC_INIT_PARAMS_BY_PARAMETRIZATION[self.parametrization] if self.init_params is None else self.init_params
        if len(init) != n_out:
            raise ValueError(
                f"FCHead.init_params: expected {n_out} numbers for parametrization {self.parametrization!r}, got {len(init)}"
            )
        for i, c in enumerate(self.hidden):
            x = nn.relu(nn.Dense(c, name=f"dense{i}")(x))
        bias = jnp.asarray(init, jnp.float32)
        return nn.Dense(
            n_out,
            kernel_init=nn.initializers.normal(1e-3),
            bias_init=lambda *_: bias,
            name="params_out",
        )(x)


def fc_head_to_pixels(params: jax.Array, width: int, height: int, parametrization: str = "paper") -> jax.Array:
    """Reconstruction layer, de-normalization and max-abs normalization of the fc heads.

    ``F_n = geometry.reconstruct_fc(params, parametrization)`` in [-1, 1] coordinates (the
    paper's ``[f1, f2, α f1 + β f2]`` by default), ``F = Tᵀ F_n T`` (both images have the
    model-input size, so ``T1 = T2 = T``), ``F / max|F|``.

    Args:
      params: ``(B, P)``, ``P = geometry.FC_PARAMETRIZATIONS[parametrization]``.
      parametrization: a key of ``geometry.FC_PARAMETRIZATIONS`` (static).
    Returns:
      ``(B, 3, 3)`` F in model-input pixels.
    """
    T = normalization_matrix(width, height)
    Fn = jax.vmap(lambda p: geometry.reconstruct_fc(p, parametrization))(params)
    F = jnp.einsum("ji,bjk,kl->bil", T, Fn, T)
    return jax.vmap(geometry.normalize_maxabs)(F)


def sampson_distance(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """Sampson distance (H&Z eq. 11.9), not squared: :func:`fmat_jax.geometry.sampson_residual`
    (:func:`fmat_jax.metrics.sampson_distance_sq` is the squared metric, px²).

    Args:
      F: ``(3, 3)``; pts1, pts2: ``(N, 2)`` in the coordinates of ``F``.
    Returns:
      ``(N,)``.
    """
    return geometry.sampson_residual(F, pts1, pts2)


def weighted_eight_point_head(
    pts1: jax.Array,
    pts2: jax.Array,
    weights: jax.Array,
    *,
    width: int,
    height: int,
    reweight_iters: int = 2,
    reweight_sigma: float = 0.01,
    rank2: bool = True,
    consensus_hypotheses: int = 0,
    consensus_threshold_px: float = 2.0,
    consensus_top: int = 8,
    consensus_refine_iters: int = 4,
    consensus_seed: int = 0,
) -> tuple[jax.Array, jax.Array]:
    """Differentiable weighted 8-point head with iterative reweighting, or a consensus head.

    ``F⁰ = geometry.weighted_eight_point(pts1, pts2, w)`` (weighted Hartley normalization,
    smallest eigenvector of ``XᵀWX``, optional rank-2 projection, de-normalization); then
    ``reweight_iters`` times: ``r_i`` = Sampson distance of correspondence ``i`` under the
    current F in [-1, 1] coordinates (:func:`normalize_points`), ``w'_i = w_i / (1 + r_i/σ)``
    and F re-estimated with ``w'`` — a simplified form of Ranftl & Koltun's (2018) iterative
    reweighting, with the network's weights kept as the prior of every iteration. Gradients
    flow through every iteration.

    Args:
      pts1, pts2: ``(B, N, 2)`` correspondences in model-input pixels.
      weights: ``(B, N)`` non-negative.
      width, height: model input size (for the residual normalization).
      reweight_iters: number of reweighting iterations (0: plain weighted 8-point).
      reweight_sigma: ``σ`` of the kernel in [-1, 1] units (0.01 ≈ 2 px across 416 px).
      rank2: rank-2 projection inside the 8-point.
      consensus_hypotheses: ``K > 0`` replaces the 8-point + reweighting above by
        :func:`fmat_jax.geometry.consensus_eight_point` on the model-input pixels: ``K``
        weight-guided minimal sets, MSAC scoring at ``consensus_threshold_px``, the
        ``consensus_top`` best refined by ``consensus_refine_iters`` rounds (``reweight_iters``
        and ``reweight_sigma`` are then unused). The sampling key is fixed
        (``PRNGKey(consensus_seed)`` folded with the pair's index in the batch), so the head is
        deterministic; other seeds draw other minimal sets, which measures how much an estimate
        owes to the draw (``tools/seed_spread.py``).
      consensus_seed: the consensus head's sampling seed, an integer >= 0.
    Returns:
      ``(F, w_final)``: ``(B, 3, 3)`` max-abs normalized F in pixels and the ``(B, N)`` weights
      of the last estimate.
    """
    if consensus_hypotheses > 0:
        if isinstance(consensus_seed, bool) or not isinstance(consensus_seed, int | np.integer) or consensus_seed < 0:
            raise ValueError(f"consensus_seed: expected an integer >= 0, got {consensus_seed!r}")
        base = jax.random.PRNGKey(int(consensus_seed))
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(pts1.shape[0]))
        return jax.vmap(lambda a, b, w_, k: geometry.consensus_eight_point(
            a, b, w_, k, hypotheses=int(consensus_hypotheses), threshold=float(consensus_threshold_px),
            top=int(consensus_top), refine_iters=int(consensus_refine_iters), rank2=rank2))(pts1, pts2, weights, keys)
    T = normalization_matrix(width, height)
    Tinv = jnp.linalg.inv(T)
    p1n, p2n = normalize_points(pts1, width, height), normalize_points(pts2, width, height)
    est = jax.vmap(lambda a, b, w: geometry.weighted_eight_point(a, b, w, rank2=rank2))
    w = weights
    F = est(pts1, pts2, w)
    for _ in range(reweight_iters):
        Fn = jnp.einsum("ji,bjk,kl->bil", Tinv, F, Tinv)  # F_n = T⁻ᵀ F T⁻¹
        Fn = jax.vmap(geometry.normalize_maxabs)(Fn)
        r = jax.vmap(sampson_distance)(Fn, p1n, p2n)
        w = weights / (1.0 + r / reweight_sigma)
        F = est(pts1, pts2, w)
    return F, w


class W8ptHeadFields(nn.Module):
    """Base of the modules that end in :func:`weighted_eight_point_head`: its fields, declared once.

    The keyword fields of the head that the models expose as their own fields (E2E's w8pt head
    and SIFT + PointCN); :data:`W8PT_HEAD_DEFAULTS` is derived from them. They have no
    parameters, so a trained checkpoint can be run with other values
    (``fmat_jax.predict.INFERENCE_FIELDS``). :meth:`w8pt_head` calls the head with them.
    Subclasses add their own fields after these (all fields have defaults).
    """

    # rounds of Sampson reweighting after the first weighted 8-point estimate
    reweight_iters: int = 2
    # reweighting kernel scale in [-1, 1] units (0.01 ~ 2 px across 416 px)
    reweight_sigma: float = 0.01
    # rank-2 projection inside the 8-point
    rank2: bool = True
    # > 0 replaces the weighted 8-point + reweighting by a consensus head of this many weight-guided
    # minimal sets (geometry.consensus_eight_point; no parameters, so any checkpoint can use it)
    consensus_hypotheses: int = 0
    # consensus head: MSAC inlier scale of the Sampson distance, model-input pixels
    consensus_threshold_px: float = 2.0
    # consensus head: hypotheses refined, and refinement rounds of each
    consensus_top: int = 8
    consensus_refine_iters: int = 4
    # consensus head: sampling seed of its minimal sets (0: the default draw)
    consensus_seed: int = 0

    def w8pt_head(self, pts1: jax.Array, pts2: jax.Array, weights: jax.Array, *, width: int,
                  height: int) -> tuple[jax.Array, jax.Array]:
        """:func:`weighted_eight_point_head` with this module's head fields."""
        return weighted_eight_point_head(pts1, pts2, weights, width=width, height=height,
                                         **{name: getattr(self, name) for name in W8PT_HEAD_FIELDS})


# field -> default of W8ptHeadFields (flax's own ``parent`` / ``name`` left out)
W8PT_HEAD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(W8ptHeadFields)
                      if f.name not in ("parent", "name")}
W8PT_HEAD_FIELDS = tuple(W8PT_HEAD_DEFAULTS)


def add_w8pt_head_config(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Add :data:`W8PT_HEAD_DEFAULTS` to a model config (in place; returned)."""
    for name, default in W8PT_HEAD_DEFAULTS.items():
        setattr(c, name, default)
    return c
