"""A learned refinement of matches on the full-resolution images: stride-1 patch descriptors and a
windowed soft-argmax (not in the paper; the learned counterpart of :mod:`fmat_jax.subpixel`'s ZNCC).

A network that runs at a reduced input size localizes its matches on that grid, and every
localization error grows with the resize when the F is scored at the images' size. The classical
remedy (``subpixel.refine_matches``) is a ZNCC search on the full-resolution images; this module
learns it instead: a small CNN of stride 1 (3×3 convolutions, ``dilations`` setting the receptive
field) describes the patch of image 1 around each ``pts1[i]`` by one unit descriptor (bilinear
between the four whole-pixel positions around it) and every whole-pixel position of image 2
within ``±search`` px of ``round(pts2[i])``; the refined match is the soft-argmax of their
correlations (the fine module of LoFTR, Sun et al., CVPR 2021, Sec. 3.4, here at the images'
resolution), the score the largest cosine similarity (a gate at test time).

The CNN runs on patches (``VALID`` convolutions, border pixels clamped), never on a whole image,
so a pair of any size costs ``N`` small patches, and training and inference compute the same
thing. Each patch is standardized (zero mean, unit deviation) first, as ZNCC does.

Trained on its own (``fmat_jax.refiner_lib``; ``train.py`` with ``model.name = "refiner"``):
the GT-verified SIFT matches of a real manifest, ``pts2`` displaced at random, regressed back.
At test time it refines an E2E model's matches before the F head runs again
(``subpix_refiner=<run or shipped name>`` of :class:`fmat_jax.inference.InferenceOptions`).

Shapes (one pair; batches by ``jax.vmap``): images ``(H, W)`` in [0, 1]; ``pts1``, ``pts2``
``(N, 2)`` as ``(x, y)`` with pixel ``(i, j)`` centred at ``(j, i)``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from fmat_jax.models.sampling import unit_normalize, window_offsets

__all__ = ["Refiner", "default_config", "gather_patches"]


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "refiner"
    # channels of the 3x3 convolutions (leaky ReLU 0.1 after each), then a 1x1 to descriptor_dim
    c.channels = (16, 16, 16, 16)
    # dilation of each 3x3 convolution (receptive field 1 + 2 * sum(dilations) px)
    c.dilations = (1, 1, 2, 2)
    c.descriptor_dim = 16
    # the window: whole pixels within +-search of round(pts2)
    c.search = 4
    # initial inverse temperature of the softmax over the window (learned)
    c.inv_temperature = 20.0
    return c


def gather_patches(image: jax.Array, corner: jax.Array, size: int) -> jax.Array:
    """``(N, size, size)`` patches of ``image`` ``(H, W)`` whose top-left pixels are ``corner``
    ``(N, 2)`` int32 ``(x, y)``; pixels outside the image are clamped to its border."""
    h, w = image.shape
    o = jnp.arange(size, dtype=jnp.int32)
    ys = jnp.clip(corner[:, 1:2] + o[None], 0, h - 1)  # (N, size)
    xs = jnp.clip(corner[:, 0:1] + o[None], 0, w - 1)
    return image[ys[:, :, None], xs[:, None, :]]


def _standardize(patches: jax.Array, eps: float = 0.02) -> jax.Array:
    mean = patches.mean(axis=(-2, -1), keepdims=True)
    std = jnp.sqrt(jnp.mean((patches - mean) ** 2, axis=(-2, -1), keepdims=True) + 1e-12)
    return (patches - mean) / (std + eps)


class Refiner(nn.Module):
    """Refine matches ``pts2`` of ``pts1`` on the full-resolution images (one pair per call).

    ``__call__(image1, image2, pts1, pts2)`` → ``(pts2_refined (N, 2), score (N,))``: the
    soft-argmax position in image 2's pixels (differentiable w.r.t. the parameters and ``pts2``'s
    sub-pixel part) and the largest cosine similarity in the window, in [-1, 1].
    """

    channels: tuple[int, ...] = (16, 16, 16, 16)
    dilations: tuple[int, ...] = (1, 1, 2, 2)
    descriptor_dim: int = 16
    search: int = 4
    inv_temperature: float = 20.0

    def __post_init__(self):
        if len(self.channels) != len(self.dilations) or not self.channels:
            raise ValueError(f"model.channels and model.dilations: expected equal non-empty lengths, got "
                             f"{self.channels} and {self.dilations}")
        if any(int(d) < 1 for d in self.dilations):
            raise ValueError(f"model.dilations: expected integers >= 1, got {self.dilations}")
        if self.search < 1:
            raise ValueError(f"model.search: expected an integer >= 1 (pixels), got {self.search}")
        super().__post_init__()

    @property
    def margin(self) -> int:
        """Pixels of context on each side that one descriptor needs (half the receptive field)."""
        return int(sum(self.dilations))

    def setup(self):
        self.convs = [nn.Conv(int(c), (3, 3), kernel_dilation=(int(d), int(d)), padding="VALID", name=f"conv{i}")
                      for i, (c, d) in enumerate(zip(self.channels, self.dilations))]
        self.desc = nn.Conv(self.descriptor_dim, (1, 1), name="desc")
        self.log_inv_temp = self.param("log_inv_temp", lambda _rng: jnp.log(jnp.float32(self.inv_temperature)))

    def describe(self, patches: jax.Array) -> jax.Array:
        """``(M, P, P)`` patches → ``(M, P − 2·margin, P − 2·margin, D)`` unit descriptors."""
        x = _standardize(patches)[..., None]
        for conv in self.convs:
            x = nn.leaky_relu(conv(x), 0.1)
        return unit_normalize(self.desc(x))

    def __call__(self, image1: jax.Array, image2: jax.Array, pts1: jax.Array,
                 pts2: jax.Array) -> tuple[jax.Array, jax.Array]:
        m, s = self.margin, int(self.search)
        # image 1: the descriptor at pts1, bilinear between the 2x2 whole pixels around it
        base1 = jnp.floor(pts1)
        frac = pts1 - base1
        p1 = gather_patches(image1, base1.astype(jnp.int32) - m, 2 * m + 2)
        d1 = self.describe(p1)  # (N, 2, 2, D)
        fx, fy = frac[:, 0, None], frac[:, 1, None]
        d1 = ((1 - fy) * ((1 - fx) * d1[:, 0, 0] + fx * d1[:, 0, 1])
              + fy * ((1 - fx) * d1[:, 1, 0] + fx * d1[:, 1, 1]))
        d1 = unit_normalize(d1)
        # image 2: descriptors on the (2s+1)^2 whole pixels around round(pts2)
        centre = jnp.round(jax.lax.stop_gradient(pts2))
        p2 = gather_patches(image2, centre.astype(jnp.int32) - s - m, 2 * (s + m) + 1)
        d2 = self.describe(p2).reshape(pts2.shape[0], -1, self.descriptor_dim)  # (N, (2s+1)^2, D)
        corr = jnp.einsum("nd,nkd->nk", d1, d2)
        prob = jax.nn.softmax(jnp.exp(self.log_inv_temp) * corr, axis=-1)
        refined = centre + prob @ window_offsets(s)  # row-major over (dy, dx), as the patch
        return refined, corr.max(axis=-1)
