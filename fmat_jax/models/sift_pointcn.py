"""SIFT + PointCN baseline, in the spirit of CNe (Yi et al. 2018) and OANet (Zhang et al. 2019).

The putative correspondences are the batch's SIFT ratio-test matches (``sift1``, ``sift2``,
``sift_mask``), not learned:

* :class:`~fmat_jax.models.pointcn.PointCN` (same module as E2E, ``pointcn_blocks`` residual
  blocks) over ``[x1, x2]`` in [-1, 1] coordinates, with the context normalization restricted
  to the valid (``sift_mask > 0``) matches of each pair → ``logits``.
* ``weights = relu(tanh(logits)) · sift_mask`` (padded matches get weight 0).
* :func:`~fmat_jax.models.w8pt_head.weighted_eight_point_head`: the weighted 8-point with
  ``reweight_iters`` rounds of Sampson reweighting, or with ``consensus_hypotheses > 0`` the
  consensus head (:func:`~fmat_jax.geometry.consensus_eight_point`) on the same weights.

Images are only read for their size (the coordinate normalization). Outputs: ``F``
``(B, 3, 3)`` (pixels, max-abs normalized), ``pts1``/``pts2`` = the SIFT matches, ``logits``,
``weights``, ``weights_final`` ``(B, M)`` and ``conf`` = ``sift_mask``. A pair with no valid
match gets a finite (meaningless) F and finite gradients.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from fmat_jax.models.coords import check_images, check_points, normalize_points
from fmat_jax.models.pointcn import PointCN
from fmat_jax.models.w8pt_head import W8ptHeadFields, add_w8pt_head_config

__all__ = ["SiftPointCN", "default_config"]


def default_config() -> ml_collections.ConfigDict:
    """All SIFT + PointCN fields with their defaults."""
    c = ml_collections.ConfigDict()
    c.name = "sift_pointcn"
    # PointCN width; tiny: 32
    c.pointcn_channels = 128
    # PointCN residual blocks; tiny: 2
    c.pointcn_blocks = 6
    # context-norm epsilon added to the variance
    c.cn_eps = 1e-3
    # the weighted 8-point head's fields (w8pt_head.W8PT_HEAD_FIELDS: reweighting, rank-2, consensus head)
    add_w8pt_head_config(c)
    return c


class SiftPointCN(W8ptHeadFields):
    """SIFT matches → PointCN → weighted 8-point (see the module docstring).

    Call with ``image1``, ``image2`` ``(B, H, W)`` and ``sift1``, ``sift2`` ``(B, M, 2)`` in
    model-input pixels, ``sift_mask`` ``(B, M)``.
    """

    pointcn_channels: int = 128
    pointcn_blocks: int = 6
    cn_eps: float = 1e-3
    # (and the head's fields, w8pt_head.W8PT_HEAD_FIELDS, from W8ptHeadFields)

    @nn.compact
    def __call__(self, inputs: dict) -> dict[str, jax.Array]:
        b, h, w = check_images(inputs, multiple=1)
        for key in ("sift1", "sift2", "sift_mask"):
            if key not in inputs:
                raise ValueError(
                    f"batch inputs: the sift_pointcn model needs {key!r} (data.sift_matches); "
                    f"found keys {sorted(inputs)}"
                )
        pts1 = check_points(inputs["sift1"], "sift1", b)
        m = pts1.shape[1]
        pts2 = check_points(inputs["sift2"], "sift2", b, m)
        mask = jnp.asarray(inputs["sift_mask"], jnp.float32)
        if mask.shape != (b, m):
            raise ValueError(f"batch inputs['sift_mask']: expected shape ({b}, {m}), got {tuple(mask.shape)}")
        x = jnp.concatenate([normalize_points(pts1, w, h), normalize_points(pts2, w, h)], axis=-1)
        logits = PointCN(self.pointcn_channels, self.pointcn_blocks, self.cn_eps, name="pointcn")(x, mask)
        weights = nn.relu(jnp.tanh(logits)) * mask
        F, weights_final = self.w8pt_head(pts1, pts2, weights, width=w, height=h)
        return {
            "F": F,
            "pts1": pts1,
            "pts2": pts2,
            "logits": logits,
            "weights": weights,
            "weights_final": weights_final,
            "conf": mask,
        }
