"""E2E's learned fine-matching stage: stride-2 features and a windowed soft-argmax around each match.

After the coarse (stride 8) and refined (stride 4) steps of :class:`~fmat_jax.models.e2e.E2E`, a
match is known to a few pixels; the F head needs it to a fraction of one. This stage (as in
LoFTR's fine module, Sun et al. CVPR 2021, Sec. 3.4; not in the paper) takes the encoder's
stride-2 features (its second layer), maps them to unit ``dim``-channel descriptors with two
3×3 convolutions and a 1×1 (:class:`FineFeatures`), samples image 1's descriptor at ``m``, and
correlates it with image 2's map on a ``window²`` grid of stride-2 steps centred on the refined
match; the new ``m'`` is the soft-argmax over that window (:func:`fine_match`).
"""

from __future__ import annotations

import flax.linen as nn
import jax

from fmat_jax.models.coords import pixels_to_feature
from fmat_jax.models.encoder import ACT_SLOPE
from fmat_jax.models.sampling import sample_unit, soft_argmax, unit_normalize, window_correlation

__all__ = ["FineFeatures", "fine_match", "FINE_STRIDE"]

FINE_STRIDE = 2  # stride of the fine descriptor map (the encoder's first stage)


class FineFeatures(nn.Module):
    """Stride-2 encoder features ``(B, H/2, W/2, C)`` → unit descriptors ``(B, H/2, W/2, dim)``.

    conv 3×3 → ``dim`` · conv 3×3 → ``dim`` (leaky ReLU 0.1 after each) · conv 1×1 → ``dim``,
    then L2 normalization per pixel. Receptive field: the encoder's 8 px plus 8 (16 px).
    """

    dim: int = 16

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = lambda y: nn.leaky_relu(y, ACT_SLOPE)  # noqa: E731
        x = act(nn.Conv(self.dim, (3, 3), padding="SAME", name="conv0")(x))
        x = act(nn.Conv(self.dim, (3, 3), padding="SAME", name="conv1")(x))
        x = nn.Conv(self.dim, (1, 1), name="desc")(x)
        return unit_normalize(x)


def fine_match(fine1: jax.Array, fine2: jax.Array, pts1: jax.Array, pts2: jax.Array, radius: int,
               inv_temperature: jax.Array) -> jax.Array:
    """Fine matches of one pair: soft-argmax of the stride-2 correlation around ``pts2``.

    Args:
      fine1, fine2: ``(h, w, D)`` unit descriptor maps of stride :data:`FINE_STRIDE` (images 1, 2).
      pts1: ``(N, 2)`` keypoints ``m`` in model-input pixels.
      pts2: ``(N, 2)`` their matches so far (the window centres), model-input pixels.
      radius: window half-size in stride-2 steps (the window has ``(2r + 1)²`` points, ``±2r`` px).
      inv_temperature: scalar softmax scale of the correlations.
    Returns:
      ``(N, 2)`` fine matches in model-input pixels (differentiable w.r.t. every input).
    """
    d1 = sample_unit(fine1, pixels_to_feature(pts1, FINE_STRIDE))
    vals, uv_k = window_correlation(d1, fine2, pixels_to_feature(pts2, FINE_STRIDE), radius)
    return soft_argmax(inv_temperature * vals, uv_k * FINE_STRIDE + (FINE_STRIDE - 1) / 2.0)
