"""The weighted 8-point / consensus F head and its fields, declared once for the models that use it."""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fmat_jax import geometry
from fmat_jax.models.coords import normalization_matrix, normalize_points

__all__ = [
    "weighted_eight_point_head",
    "W8PT_HEAD_DEFAULTS",
    "W8PT_HEAD_FIELDS",
    "W8ptHeadFields",
    "add_w8pt_head_config",
]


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
    current F in [-1, 1] coordinates (:func:`~fmat_jax.models.coords.normalize_points`), ``w'_i = w_i / (1 + r_i/σ)``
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
        r = jax.vmap(geometry.sampson_residual)(Fn, p1n, p2n)
        w = weights / (1.0 + r / reweight_sigma)
        F = est(pts1, pts2, w)
    return F, w


class W8ptHeadFields(nn.Module):
    """Base of the modules that end in :func:`weighted_eight_point_head`: its fields, declared once.

    The keyword fields of the head that the models expose as their own fields (E2E's w8pt head
    and SIFT + PointCN); :data:`W8PT_HEAD_DEFAULTS` is derived from them. They have no
    parameters, so a trained checkpoint can be run with other values
    (``fmat_jax.inference.INFERENCE_FIELDS``). :meth:`w8pt_head` calls the head with them.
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
