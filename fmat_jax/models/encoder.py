"""The convolutional encoder and the two Location Aware Poolings (E2E's soft one, DeepF's max).

Element ``(i, j)`` of a stride-``s`` map is centred at ``(s·j + (s − 1)/2, s·i + (s − 1)/2)``
(:func:`fmat_jax.models.coords.feature_positions`).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from fmat_jax.models.coords import feature_positions
from fmat_jax.models.sampling import unit_normalize

__all__ = ["Encoder", "soft_location_pool", "location_aware_max_pool"]


ACT_SLOPE = 0.1  # leaky-ReLU slope of the convolutional encoders


class Encoder(nn.Module):
    """Fully convolutional encoder to stride 4 (UCN-style, no spatial transformer).

    Layers (leaky ReLU 0.1 after each but the last, ``c = channels``):
    conv 4×4/2 (pad 1) → ``c[0]`` · conv 3×3 → ``c[0]`` · conv 2×2/2 → ``c[1]`` ·
    conv 3×3 → ``c[1]`` · conv 3×3 → ``c[2]`` · conv 3×3 → ``c[2]``. The strided layers are
    symmetric about the pixel blocks, so element ``(i, j)`` is centred at
    ``(4j + 1.5, 4i + 1.5)`` (:func:`~fmat_jax.models.coords.feature_positions`).

    Call with ``x: (B, H, W, C_in)``; returns ``(B, H/4, W/4, c[2])`` (activated), and with
    ``with_stride2=True`` also the second layer's ``(B, H/2, W/2, c[0])`` (E2E's fine stage).
    """

    channels: Sequence[int] = (16, 32, 64)

    @nn.compact
    def __call__(self, x: jax.Array, with_stride2: bool = False) -> jax.Array | tuple[jax.Array, jax.Array]:
        if len(self.channels) != 3:
            raise ValueError(f"Encoder channels: expected 3 values, got {tuple(self.channels)}")
        c0, c1, c2 = self.channels
        act = lambda y: nn.leaky_relu(y, ACT_SLOPE)  # noqa: E731
        x = act(nn.Conv(c0, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)), name="conv0")(x))
        x = s2 = act(nn.Conv(c0, (3, 3), padding="SAME", name="conv1")(x))
        x = act(nn.Conv(c1, (2, 2), strides=(2, 2), padding="VALID", name="conv2")(x))
        x = act(nn.Conv(c1, (3, 3), padding="SAME", name="conv3")(x))
        x = act(nn.Conv(c2, (3, 3), padding="SAME", name="conv4")(x))
        x = act(nn.Conv(c2, (3, 3), padding="SAME", name="conv5")(x))
        return (x, s2) if with_stride2 else x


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
    pooled = unit_normalize(pooled)
    positions = jnp.sum(wts * _windows_2x2(jnp.broadcast_to(pos, (b, h, w, 2))), axis=3)
    return pooled, positions


def location_aware_max_pool(x: jax.Array, stride: int, image_size: tuple[int, int]) -> jax.Array:
    """DeepF's Location Aware Pooling: 2×2 max pooling that appends where each maximum was.

    For every channel ``c`` and 2×2 window, the output holds the maximum and the
    ``(x, y)`` position of the element it came from, normalized to [-1, 1]
    (:func:`~fmat_jax.models.coords.normalize_points`), as two extra channels. Differentiable
    w.r.t. ``x`` (the maximum passes the gradient to its element); the positions are constants.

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
