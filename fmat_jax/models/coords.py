"""The networks' input checks, per-image standardization and coordinate conventions.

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

Per-image standardization uses one image: nothing couples the examples of a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fmat_jax.geometry import normalize_maxabs, unit_square_map

__all__ = [
    "check_images",
    "check_points",
    "check_fmats",
    "standardize_images",
    "feature_positions",
    "normalization_matrix",
    "normalize_points",
    "pixels_to_feature",
]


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


def check_fmats(x: jax.Array, name: str, batch: int) -> jax.Array:
    """Check a ``(B, 3, 3)`` array of fundamental matrices of the batch; float32, max-abs normalized per pair
    (an all-zero matrix stays zero)."""
    shape = tuple(jnp.shape(x))
    if shape != (batch, 3, 3):
        raise ValueError(f"batch inputs[{name!r}]: expected shape ({batch}, 3, 3), got {shape}")
    return jax.vmap(normalize_maxabs)(jnp.asarray(x, jnp.float32))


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

    The pixel area ``[-0.5, W − 0.5]`` maps onto ``[-1, 1]`` (likewise for ``y``):
    :func:`fmat_jax.geometry.unit_square_map` in float32.

    Returns:
      ``(3, 3)`` float32 with ``x_n = T x`` (homogeneous).
    """
    return unit_square_map(jnp.array([width, height], jnp.float32))


def normalize_points(pts: jax.Array, width: float, height: float) -> jax.Array:
    """``(…, 2)`` pixel points to ``[-1, 1]`` coordinates (:func:`normalization_matrix`)."""
    scale = jnp.array([2.0 / width, 2.0 / height], jnp.float32).reshape((1,) * (jnp.ndim(pts) - 1) + (2,))
    return (pts + 0.5) * scale - 1.0


def pixels_to_feature(pts: jax.Array, stride: int) -> jax.Array:
    """Pixel ``(x, y)`` to fractional feature-map ``(column, row)`` of a stride-``stride`` map."""
    return (pts - (stride - 1) / 2.0) / stride
