"""E2E: the paper's end-to-end network, image pair → putative matches → weights → F.

Zhang, Zhao, Qian, "An End to End Network Architecture for Fundamental Matrix Estimation".
Three submodels trained jointly; the paper leaves the differentiable correspondence step open,
and the design below is our choice.

1. **Putative correspondences** (``m`` in image 1, ``m'`` in image 2, model-input pixels).

   * Siamese encoder (:class:`~fmat_jax.models.encoder.Encoder`, shared weights, UCN-style, no
     spatial transformer; both images run as one ``2B`` batch) to stride 4, then a 1×1 conv to
     ``descriptor_dim`` channels, L2-normalized per pixel, and a 1×1 conv to one score channel.
     Each image is standardized on its own first (mean 0, variance 1).
   * **Location Aware Pooling** on image 2
     (:func:`~fmat_jax.models.encoder.soft_location_pool`): every 2×2 window of the stride-4
     map becomes one stride-8 *cell* holding the descriptor at the window's (soft) maximum of
     the score and that maximum's pixel position, appended as channels. The arg-max is a
     softmax over the 4 elements, so positions move continuously with the features (the
     temperature is folded into the learned score layer).
   * Keypoints ``m``: the stride-8 cell centres ``(8j + 3.5, 8i + 3.5)`` (``N = H W / 64``), or
     ``query1`` when the batch has it (dense training targets). Their descriptors are
     bilinearly sampled from image 1's stride-4 map and re-normalized.
   * Coarse matching: ``match_logits = s_c · ⟨d1, d_cell⟩`` over all ``C = H W / 64`` cells of
     image 2 (cosine similarity scaled by a learned inverse temperature ``s_c``, initialized to
     ``corr_inv_temperature``); ``pts2_coarse`` = soft-argmax: the softmax-weighted mean of
     the cells' LAP positions. A soft-argmax keeps the match differentiable and gives a
     supervisable distribution (cross-entropy against the GT cell: the ``match_ce`` loss term).
     ``coarse_readout = "peak"`` (not in the paper; an inference option, no parameter depends on it)
     takes that mean over the 3×3 cells around the most probable cell only
     (:func:`peak_soft_argmax`): on repeated texture the softmax has far modes, and their mean lies
     between them.
   * Refinement at stride 4: the correlation of ``d1`` with image 2's stride-4 descriptor
     map, bilinearly interpolated on a ``refine_window²`` grid of stride-4 steps centred on
     ``pts2_coarse`` (:func:`~fmat_jax.models.sampling.window_correlation`: only a small patch
     per keypoint is gathered; the interpolation keeps it differentiable w.r.t. the coarse
     location), and ``pts2`` = soft-argmax over the window (learned inverse temperature
     ``s_r``). This recovers the precision the stride-8 cells lose.
   * Fine stage (``fine_window > 0``, off by default; not in the paper): the same windowed
     soft-argmax on learned stride-2 descriptors of the encoder's second layer, around the
     stride-4 match (:mod:`fmat_jax.models.fine`), for the sub-pixel precision an F needs;
     ``pts2_stride4`` keeps the match before it.
   * ``conf`` = the maximum coarse softmax probability, in [0, 1].
   * Forward-backward check (``cycle_check_px > 0``, off by default; not in the paper; an inference
     option, no parameter depends on it): each final match ``m'`` is matched back to image 1 by the
     same coarse and stride-4 steps (against image 1's LAP cells), and a match that lands farther than
     ``cycle_check_px`` model-input pixels from ``m`` gets weight 0 after PointCN (the learned mutual
     check of dense matchers: a wrong match on repeated texture or at a large motion rarely comes
     back). ``cycle_err`` holds the distance.
   * Epipolar-guided matching (``guide_band_px > 0`` and a ``guide_F`` input, off by default; not in
     the paper; an inference option, no parameter depends on it): the coarse softmax of keypoint ``m``
     is restricted to the cells whose LAP position lies within ``guide_band_px`` model-input pixels of
     its epipolar line ``guide_F m`` (the others' logits lowered by :data:`GUIDE_PENALTY`, so a line
     that misses every cell still gives a finite softmax): the guided matching of Hartley & Zisserman
     §11.6 (Algorithm 11.4, step v), with the network's own first estimate as ``guide_F``
     (``predict.Predictor`` runs the two passes). ``conf`` stays the unguided softmax's maximum (how
     distinctive the keypoint is, as PointCN was trained on), ``match_logits`` are the lowered ones.

2. **Outlier rejection**: :class:`~fmat_jax.models.pointcn.PointCN` over
   ``[m, m' (both in [-1, 1]), conf]`` → ``logits``; ``weights = relu(tanh(logits))`` (CNe's
   choice: exactly-zero weights for rejected matches, bounded by 1).

3. **F head** (``head``):

   * ``"fc"`` — the paper's head: ``[m, m', weights]`` (coordinates in [-1, 1]) flattened
     (``N·5``) → Dense 512 → Dense 256 → Dense 8 → reconstruction layer
     ``[f1, f2, α f1 + β f2]`` (rank ≤ 2) in [-1, 1] coordinates → ``F = Tᵀ F_n T`` →
     ``F / max|F|``. The flatten fixes ``N`` to the grid size ``H W / 64``: a ``query1``
     with another count raises ``ValueError``. The last layer starts near a forward-motion F
     (:data:`~fmat_jax.models.fc_head.FC_INIT_PARAMS`), or at ``fc_init_F`` (e.g. the training
     set's prior F). In this layer ``(−α, −β)`` is the epipole of image 1 in [-1, 1]
     coordinates, so a near-rectified stereo F needs ``|α|`` in the hundreds (exact rectified
     stereo only as a limit); ``fc_parametrization`` selects another layer
     (:func:`~fmat_jax.geometry.reconstruct_fc`: the dependent column moved, rows, or the
     complete ``U diag(1, s, 0) Vᵀ``); ``tools/paper_head_expressiveness.py`` measures it.
     ``fc_input = "prior_residual"`` adds one number per cell to the flatten: ``w ·`` the match's
     signed distance from its epipolar line under ``fc_init_F`` (:func:`prior_residuals`, divided
     by its clip, ``fc_residual_clip_px``, 10 px by default), in which a correction to that F is
     linear. With ``fc_iterations = K > 1`` the same layers run ``K`` times: pass ``k`` reads the
     residuals under pass ``k − 1``'s F (not differentiated through) and adds its output less the
     start to pass ``k − 1``'s parameters, so ``K = 1`` is the single pass and an untrained head
     still outputs ``fc_init_F``.
   * ``"w8pt"`` — the weighted 8-point problem the paper says its FC layers approximate:
     :func:`~fmat_jax.models.w8pt_head.weighted_eight_point_head` (``geometry.weighted_eight_point``
     plus ``reweight_iters`` rounds of Sampson-residual reweighting with scale
     ``reweight_sigma``), or with ``consensus_hypotheses > 0`` a consensus head on the same
     weights (:func:`~fmat_jax.geometry.consensus_eight_point`: weight-guided minimal sets,
     MSAC scoring, refinement of the best; no parameters, so a trained w8pt checkpoint can be
     evaluated with it, see ``predict.load_predictor(overrides=...)``).

Outputs of ``E2E.apply(variables, inputs)`` (``B`` pairs, ``N`` keypoints, ``C`` cells):

=================  ============  ==========================================================
key                shape         meaning
=================  ============  ==========================================================
``F``              (B, 3, 3)     estimate in model-input pixels, ``x2ᵀ F x1 = 0``, max|F| = 1
``pts1``           (B, N, 2)     keypoints ``m`` (grid or ``query1``)
``pts2``           (B, N, 2)     refined matches ``m'`` (after the fine stage when it is on)
``pts2_stride4``   (B, N, 2)     the stride-4 refined matches (= ``pts2`` without the fine stage)
``pts2_coarse``    (B, N, 2)     coarse soft-argmax matches
``logits``         (B, N)        PointCN outputs
``weights``        (B, N)        ``relu(tanh(logits))`` (input of the F head; 0 where the
                                 forward-backward check fails, when it is on)
``weights_final``  (B, N)        weights of the last reweighting round (w8pt; = weights for fc)
``conf``           (B, N)        max coarse softmax probability
``match_logits``   (B, N, C)     coarse correlation logits against the cells (lowered by
                                 ``GUIDE_PENALTY`` outside the band when guided)
``cell_xy``        (C, 2)        fixed cell centres ``(8j + 3.5, 8i + 3.5)``, row-major; cell
                                 ``(i, j)`` covers the pixel area ``[8j − 0.5, 8j + 7.5)`` ×
                                 ``[8i − 0.5, 8i + 7.5)``, so the GT cell of a point is
                                 :func:`cell_index` ``= ⌊(y + 0.5)/8⌋·W/8 + ⌊(x + 0.5)/8⌋``
``cell_pos``       (B, C, 2)     per-example LAP positions of the cells (what the coarse
                                 soft-argmax averages)
``cycle_err``      (B, N)        only with ``cycle_check_px > 0``: pixels between ``m`` and
                                 ``m'`` matched back to image 1
``guide_dist``     (B, N)        only with guided matching: pixels between ``m'`` and the
                                 epipolar line of ``m`` under ``guide_F``
``F_passes``       (B, K, 3, 3)  only with ``fc_iterations = K > 1``: each pass's F (the last is
                                 ``F``), for the loss's ``pass_gamma``
=================  ============  ==========================================================
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fmat_jax import geometry
from fmat_jax.models.coords import (
    check_fmats,
    check_images,
    check_points,
    feature_positions,
    normalize_points,
    pixels_to_feature,
    standardize_images,
)
from fmat_jax.models.encoder import Encoder, soft_location_pool
from fmat_jax.models.fc_head import FCHead, check_fc_parametrization, fc_head_to_pixels, fc_init_params
from fmat_jax.models.fine import FineFeatures, fine_match
from fmat_jax.models.pointcn import PointCN
from fmat_jax.models.sampling import sample_unit, soft_argmax, unit_normalize, window_correlation
from fmat_jax.models.w8pt_head import W8ptHeadFields, add_w8pt_head_config

__all__ = ["E2E", "default_config", "cell_index", "epipolar_line_distance", "peak_soft_argmax"]

STRIDE = 4  # descriptor map stride
CELL = 8  # LAP cell stride


def cell_index(pts: jax.Array, height: int, width: int) -> jax.Array:
    """Index (into ``match_logits``' last axis / ``cell_xy``) of the stride-8 cell holding each point.

    Args:
      pts: ``(…, 2)`` model-input pixels ``(x, y)``.
      height, width: model input size (multiples of 8).
    Returns:
      ``(…,)`` int32 ``⌊(y + 0.5)/8⌋ · W/8 + ⌊(x + 0.5)/8⌋``, clamped to the image's cells
      (mask points outside the image yourself).
    """
    col = jnp.clip(jnp.floor((pts[..., 0] + 0.5) / CELL), 0, width // CELL - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor((pts[..., 1] + 0.5) / CELL), 0, height // CELL - 1).astype(jnp.int32)
    return row * (width // CELL) + col


def default_config() -> ml_collections.ConfigDict:
    """All E2E fields with their defaults (sized for 2 CPU cores at 128×416)."""
    c = ml_collections.ConfigDict()
    c.name = "e2e"
    # encoder channels of its three stages (stride 2, 4, 4); tiny: (8, 16, 16)
    c.encoder_channels = (16, 32, 64)
    # descriptor channels D of the stride-4 map (L2-normalized per pixel)
    c.descriptor_dim = 64
    # initial inverse temperature of the coarse correlation softmax (learned); at 30 the untrained
    # matcher already finds whole-cell shifts of a texture (~2 px median error), at 10 it is a blur
    c.corr_inv_temperature = 30.0
    # side of the stride-4 refinement window in stride-4 steps (odd)
    c.refine_window = 5
    # the coarse match read from the cell softmax: "expectation" (the softmax-weighted mean of all cells'
    # positions, the paper's soft-argmax) or "peak" (the same mean over the 3x3 cells around the most
    # probable cell only: a multi-modal softmax, e.g. repeated texture, does not pull it between modes)
    c.coarse_readout = "expectation"
    # forward-backward check (not in the paper; an inference option, no parameter depends on it): a match
    # whose image-2 point, matched back to image 1 by the same matcher, lands farther than this many
    # model-input pixels from its keypoint gets weight 0 (0 = off)
    c.cycle_check_px = 0.0
    # epipolar-guided matching (not in the paper; an inference option, no parameter depends on it): with a
    # guide_F input (model-input pixels), the coarse match of a keypoint is sought only among the cells
    # within this many model-input pixels of its epipolar line under guide_F (0 = off)
    c.guide_band_px = 0.0
    # initial inverse temperature of the refinement softmax (learned)
    c.refine_inv_temperature = 30.0
    # fine stage (models/fine.py): side of its window in stride-2 steps (odd; 0 = off, the paper's matcher)
    c.fine_window = 0
    # channels of the fine stage's stride-2 descriptors
    c.fine_dim = 16
    # initial inverse temperature of the fine softmax (learned)
    c.fine_inv_temperature = 20.0
    # PointCN width; tiny: 32
    c.pointcn_channels = 128
    # PointCN residual blocks; tiny: 2
    c.pointcn_blocks = 6
    # context-norm epsilon added to the variance
    c.cn_eps = 1e-3
    # F head: "w8pt" (weighted 8-point) or "fc" (the paper's FC + reconstruction layer)
    c.head = "w8pt"
    # hidden widths of the fc head
    c.fc_hidden = (512, 256)
    # fc head reconstruction layer (geometry.reconstruct_fc): paper (f3 = a f1 + b f2), transposed, pivot1, pivot2, svd
    c.fc_parametrization = "paper"
    # fc head start: () = fc_head.FC_INIT_PARAMS_BY_PARAMETRIZATION, or 9 numbers: row-major F in
    # model-input pixels (a prior)
    c.fc_init_F = ()
    # fc head input per grid cell: "paper" ([m, m', w]) or "prior_residual" (also w·r/cap: the match's
    # distance in pixels from its epipolar line under fc_init_F, clipped to ±fc_residual_clip_px; needs fc_init_F)
    c.fc_input = "paper"
    # fc head passes (fc_input="prior_residual" only): 1 = the head once at fc_init_F; K > 1: the same layers
    # applied K times, each adding its correction to the last pass's parameters, the residuals taken under
    # the last pass's F (a learned iterative solver)
    c.fc_iterations = 1
    # |residual| cap (model-input pixels) of the prior_residual input; the input is w·r/cap, in [-1, 1]
    c.fc_residual_clip_px = 10.0
    # the w8pt head's fields (w8pt_head.W8PT_HEAD_FIELDS: reweighting, rank-2, consensus head; unused by fc)
    add_w8pt_head_config(c)
    return c


# |residual| cap (pixels) of the prior_residual fc input, the default of ``fc_residual_clip_px``: an outlier's
# residual says nothing more
RESIDUAL_CLIP_PX = 10.0


class E2E(W8ptHeadFields):
    """The end-to-end network (see the module docstring for the design and outputs).

    Call with the batch dict: ``image1``, ``image2`` ``(B, H, W)`` in [0, 1] (``H``, ``W``
    multiples of 8), optional ``query1`` ``(B, Q, 2)`` keypoints in model-input pixels and optional
    ``guide_F`` ``(B, 3, 3)`` (model-input pixels, ``x2ᵀ F x1 = 0``; used when ``guide_band_px > 0``).
    """

    encoder_channels: Sequence[int] = (16, 32, 64)
    descriptor_dim: int = 64
    corr_inv_temperature: float = 30.0
    refine_window: int = 5
    coarse_readout: str = "expectation"
    cycle_check_px: float = 0.0
    guide_band_px: float = 0.0
    refine_inv_temperature: float = 30.0
    fine_window: int = 0
    fine_dim: int = 16
    fine_inv_temperature: float = 20.0
    pointcn_channels: int = 128
    pointcn_blocks: int = 6
    cn_eps: float = 1e-3
    head: str = "w8pt"
    fc_hidden: Sequence[int] = (512, 256)
    fc_parametrization: str = "paper"
    fc_init_F: Sequence[float] = ()
    fc_input: str = "paper"
    fc_iterations: int = 1
    fc_residual_clip_px: float = RESIDUAL_CLIP_PX
    # (and the w8pt head's fields, w8pt_head.W8PT_HEAD_FIELDS, from W8ptHeadFields)

    def _check_fields(self) -> None:
        if self.head not in ("w8pt", "fc"):
            raise ValueError(f"model.head: expected 'w8pt' or 'fc', got {self.head!r}")
        if self.consensus_hypotheses > 0 and self.head != "w8pt":
            raise ValueError(f"model.consensus_hypotheses: the consensus head replaces the w8pt head's 8-point; "
                             f"it needs head='w8pt', got head={self.head!r}")
        check_fc_parametrization(self.fc_parametrization)
        if len(self.fc_init_F) not in (0, 9):
            raise ValueError("model.fc_init_F: expected () or 9 numbers (row-major F), "
                             f"got {len(self.fc_init_F)} numbers")
        if self.fc_input not in FC_INPUTS:
            raise ValueError(f"model.fc_input: expected one of {FC_INPUTS}, got {self.fc_input!r}")
        if self.fc_input == "prior_residual" and not self.fc_init_F:
            raise ValueError("model.fc_input='prior_residual' needs model.fc_init_F (the F the residuals are "
                             "taken under, e.g. the training prior: scripts/prior_f.py)")
        if not (isinstance(self.fc_iterations, int) and self.fc_iterations >= 1):
            raise ValueError(f"model.fc_iterations: expected an integer >= 1, got {self.fc_iterations!r}")
        if self.fc_iterations > 1 and self.fc_input != "prior_residual":
            raise ValueError(f"model.fc_iterations={self.fc_iterations} needs model.fc_input='prior_residual' "
                             f"(each pass reads the residuals under the last pass's F), got {self.fc_input!r}")
        if not self.fc_residual_clip_px > 0:
            raise ValueError(f"model.fc_residual_clip_px: expected a number > 0 (pixels), "
                             f"got {self.fc_residual_clip_px}")
        if self.refine_window < 1 or self.refine_window % 2 == 0:
            raise ValueError(f"model.refine_window: expected an odd number >= 1, got {self.refine_window}")
        if self.coarse_readout not in COARSE_READOUTS:
            raise ValueError(f"model.coarse_readout: expected one of {COARSE_READOUTS}, got {self.coarse_readout!r}")
        if not self.cycle_check_px >= 0:
            raise ValueError(f"model.cycle_check_px: expected a number >= 0 (0: off), got {self.cycle_check_px}")
        if not self.guide_band_px >= 0:
            raise ValueError(f"model.guide_band_px: expected a number >= 0 (0: off), got {self.guide_band_px}")
        if self.fine_window < 0 or (self.fine_window and self.fine_window % 2 == 0):
            raise ValueError(f"model.fine_window: expected 0 (off) or an odd number >= 1, got {self.fine_window}")

    # the forward pass in the paper's order (matcher, PointCN, F head), about 70 lines of code: one piece
    @nn.compact
    def __call__(self, inputs: dict) -> dict[str, jax.Array]:
        self._check_fields()
        b, h, w = check_images(inputs, multiple=CELL)
        h8, w8 = h // CELL, w // CELL
        n_grid = h8 * w8
        grid = feature_positions(h8, w8, CELL)  # (C, 2) cell centres
        if inputs.get("query1") is not None:
            pts1 = check_points(inputs["query1"], "query1", b)
            if self.head == "fc" and pts1.shape[1] != n_grid:
                raise ValueError(
                    f"batch inputs['query1']: the fc head flattens a fixed number of "
                    f"correspondences, the grid's {n_grid} for image size ({h}, {w}); "
                    f"got {pts1.shape[1]} queries"
                )
        else:
            pts1 = jnp.broadcast_to(grid, (b, n_grid, 2))

        # 1. siamese encoder: both images as one batch of 2B
        x = standardize_images(jnp.concatenate([inputs["image1"], inputs["image2"]], axis=0))
        feat, feat_s2 = Encoder(tuple(self.encoder_channels), name="encoder")(x, with_stride2=True)
        desc = nn.Conv(self.descriptor_dim, (1, 1), name="descriptor")(feat)
        desc = unit_normalize(desc)
        score = nn.Conv(1, (1, 1), name="lap_score")(feat)
        desc1, desc2, score2 = desc[:b], desc[b:], score[b:]

        # LAP cells of image 2
        cell_desc, cell_pos = soft_location_pool(desc2, score2, STRIDE)
        cell_desc = cell_desc.reshape(b, n_grid, self.descriptor_dim)
        cell_pos = cell_pos.reshape(b, n_grid, 2)

        # keypoint descriptors of image 1
        uv1 = pixels_to_feature(pts1, STRIDE)
        d1 = jax.vmap(sample_unit)(desc1, uv1)

        # coarse: correlation with the cells, soft-argmax over their LAP positions
        s_c = jnp.exp(self.param("corr_log_inv_temp", _const(jnp.log(self.corr_inv_temperature)), ()))
        s_r = jnp.exp(self.param("refine_log_inv_temp", _const(jnp.log(self.refine_inv_temperature)), ()))
        radius = self.refine_window // 2

        guide = None
        if self.guide_band_px > 0 and inputs.get("guide_F") is not None:
            guide = check_fmats(inputs["guide_F"], "guide_F", b)

        def match(d_query, cells, positions, desc_map, outside=None):
            """Coarse soft-argmax over the cells, then the stride-4 windowed refinement: the logits over the
            cells, the maximum of their softmax, the coarse and the refined matches (``outside``: ``(B, N, C)``
            1 for the cells excluded from each query's softmax, or None; ``conf`` is the unguided one's)."""
            logits_c = s_c * jnp.einsum("bnd,bcd->bnc", d_query, cells)
            prob = jax.nn.softmax(logits_c, axis=-1)
            conf = jnp.max(prob, axis=-1)  # (unguided: how distinctive the query is)
            if outside is not None:
                logits_c = logits_c - GUIDE_PENALTY * outside
                prob = jax.nn.softmax(logits_c, axis=-1)
            if self.coarse_readout == "peak":
                coarse = peak_soft_argmax(logits_c, positions, w8)
            else:
                coarse = jnp.einsum("bnc,bcd->bnd", prob, positions)
            # refinement: windowed soft-argmax on the stride-4 correlation
            vals, uv_k = jax.vmap(lambda d, f, uv: window_correlation(d, f, uv, radius))(
                d_query, desc_map, pixels_to_feature(coarse, STRIDE)
            )  # (B, N, K), (B, N, K, 2)
            return logits_c, conf, coarse, soft_argmax(s_r * vals, uv_k * STRIDE + (STRIDE - 1) / 2.0)

        outside = None
        if guide is not None:
            outside = jax.lax.stop_gradient(
                epipolar_line_distance(guide, pts1, cell_pos) > self.guide_band_px).astype(jnp.float32)
        match_logits, conf, pts2_coarse, pts2 = match(d1, cell_desc, cell_pos, desc2, outside)
        pts2_stride4 = pts2
        if self.fine_window:
            fine = FineFeatures(self.fine_dim, name="fine")(feat_s2)
            s_f = jnp.exp(self.param("fine_log_inv_temp", _const(jnp.log(self.fine_inv_temperature)), ()))
            radius_f = self.fine_window // 2
            pts2 = jax.vmap(lambda f1, f2, p1, p2: fine_match(f1, f2, p1, p2, radius_f, s_f))(
                fine[:b], fine[b:], pts1, pts2_stride4)

        # 2. outlier rejection
        p1n = normalize_points(pts1, w, h)
        p2n = normalize_points(pts2, w, h)
        cn_in = jnp.concatenate([p1n, p2n, conf[..., None]], axis=-1)
        logits = PointCN(self.pointcn_channels, self.pointcn_blocks, self.cn_eps, name="pointcn")(cn_in)
        weights = nn.relu(jnp.tanh(logits))
        cycle_err = None
        if self.cycle_check_px > 0:
            # the same matcher from image 2 back to image 1 (image 1's LAP cells), from the final matches
            cells1, cell_pos1 = soft_location_pool(desc1, score[:b], STRIDE)
            d2 = jax.vmap(sample_unit)(desc2, pixels_to_feature(pts2, STRIDE))
            *_, pts1_back = match(d2, cells1.reshape(b, n_grid, -1), cell_pos1.reshape(b, n_grid, 2), desc1)
            cycle_err = jnp.linalg.norm(pts1_back - pts1, axis=-1)
            weights = weights * jax.lax.stop_gradient(cycle_err <= self.cycle_check_px).astype(weights.dtype)

        # 3. F head
        extra = {}  # outputs only some configurations have
        if self.head == "fc":
            init = fc_init_params(self.fc_init_F, self.fc_parametrization, w, h) if self.fc_init_F else None
            head = FCHead(tuple(self.fc_hidden), self.fc_parametrization, init, name="fc_head")
            F, theta, f_passes = None, None, []
            for k in range(self.fc_iterations):  # one pass unless fc_iterations > 1 (same layers each pass)
                cols = [p1n, p2n, weights[..., None]]
                if self.fc_input == "prior_residual":
                    clip = self.fc_residual_clip_px
                    r = (prior_residuals(self.fc_init_F, pts1, pts2, clip) if k == 0
                         else epipolar_residuals(jax.lax.stop_gradient(F), pts1, pts2, clip))
                    cols.append(weights[..., None] * (r / clip)[..., None])  # in [-1, 1] as the rest
                out = head(jnp.concatenate(cols, axis=-1).reshape(b, -1))
                # pass k adds its correction (its output less the start) to pass k-1's parameters
                theta = out if k == 0 else theta + out - jnp.asarray(init, out.dtype)[None]
                F = fc_head_to_pixels(theta, w, h, self.fc_parametrization)
                f_passes.append(F)
            weights_final = weights
            if len(f_passes) > 1:
                extra["F_passes"] = jnp.stack(f_passes, axis=1)
        else:
            F, weights_final = self.w8pt_head(pts1, pts2, weights, width=w, height=h)
        return {
            "F": F,
            "pts1": pts1,
            "pts2": pts2,
            "pts2_stride4": pts2_stride4,
            "pts2_coarse": pts2_coarse,
            "logits": logits,
            "weights": weights,
            "weights_final": weights_final,
            "conf": conf,
            "match_logits": match_logits,
            "cell_xy": grid,
            "cell_pos": cell_pos,
        } | extra | ({} if cycle_err is None else {"cycle_err": cycle_err}) | (
            {} if guide is None else {"guide_dist": _matched_line_distance(guide, pts1, pts2)})


COARSE_READOUTS = ("expectation", "peak")
#: how much the coarse logits of the cells outside the guided band are lowered (a mask that keeps every
#: softmax finite: a query whose line misses every cell keeps its unguided softmax)
GUIDE_PENALTY = 1e4


def _matched_line_distance(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """``(B, N)`` distance of each ``pts2[b, n]`` from the line ``F x1`` of its own ``pts1[b, n]``."""
    return jax.vmap(lambda f, p1, p2: geometry.point_line_distance(p2, geometry.epipolar_lines(f, p1)))(
        F, pts1, pts2)


def epipolar_line_distance(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """Distance in pixels of points of image 2 from the epipolar lines ``F x1`` (the one-sided term of the
    symmetric epipolar distance, Hartley & Zisserman §11.4.3).

    Args:
      F: ``(B, 3, 3)``, ``x2ᵀ F x1 = 0``, any scale.
      pts1: ``(B, N, 2)`` points of image 1.
      pts2: ``(B, C, 2)`` points of image 2, each measured against every line.
    Returns:
      ``(B, N, C)``: ``|x2ᵀ F x1| / ‖(F x1)₁,₂‖`` (a line with a zero normal: distance from a tiny
      normal, i.e. huge, not NaN).
    """
    line = jax.vmap(geometry.epipolar_lines)(F, pts1)  # (B, N, 3)
    norm = jnp.sqrt(jnp.sum(line[..., :2] ** 2, axis=-1) + 1e-20)
    num = jnp.einsum("bnk,bck->bnc", line[..., :2], pts2) + line[..., 2:3]
    return jnp.abs(num) / norm[..., None]


def peak_soft_argmax(logits: jax.Array, positions: jax.Array, cols: int) -> jax.Array:
    """Soft-argmax restricted to the 3×3 cells around each row's most probable cell.

    ``logits``: ``(B, N, C)`` over a row-major grid of ``C`` cells with ``cols`` columns;
    ``positions``: ``(B, C, 2)``. Returns ``(B, N, 2)``: the softmax of ``logits`` over the cells
    within one row and one column of the arg-max, times their positions. Unlike the full
    expectation, a second mode far away (repeated texture) does not drag the match between the
    two; differentiable in ``logits`` and ``positions`` (the arg-max itself is piecewise constant).
    """
    c = logits.shape[-1]
    k = jnp.argmax(logits, axis=-1)  # (B, N)
    idx = jnp.arange(c).reshape((1,) * k.ndim + (c,))
    near = ((jnp.abs(idx // cols - (k // cols)[..., None]) <= 1)
            & (jnp.abs(idx % cols - (k % cols)[..., None]) <= 1))
    p = jax.nn.softmax(jnp.where(near, logits, -jnp.inf), axis=-1)
    return jnp.einsum("bnc,bcd->bnd", p, positions)


FC_INPUTS = ("paper", "prior_residual")


def prior_residuals(F0: Sequence[float], pts1: jax.Array, pts2: jax.Array,
                    clip_px: float = RESIDUAL_CLIP_PX) -> jax.Array:
    """``x2ᵀ F0 x1 / ‖(F0 x1)₁,₂‖`` per match, clipped to ±``clip_px`` (the model's ``fc_residual_clip_px``,
    default :data:`RESIDUAL_CLIP_PX`): the signed distance in
    pixels of ``x2`` from its epipolar line under the fixed ``F0`` (9 numbers, model-input pixels).

    For ``F = F0 + ΔF`` near ``F0`` these residuals are linear in ``ΔF`` (Hartley & Zisserman
    11.1: each is one row of the 8-point system times ``ΔF``), which is what lets a fully connected
    layer read a correction to the prior from them. ``pts1``, ``pts2``: ``(B, N, 2)``; returns ``(B, N)``.
    """
    F = jnp.asarray(np.asarray(F0, np.float64).reshape(3, 3) / np.abs(np.asarray(F0, np.float64)).max(), jnp.float32)
    return epipolar_residuals(jnp.broadcast_to(F, (pts1.shape[0], 3, 3)), pts1, pts2, clip_px)


def epipolar_residuals(F: jax.Array, pts1: jax.Array, pts2: jax.Array,
                       clip_px: float = RESIDUAL_CLIP_PX) -> jax.Array:
    """:func:`prior_residuals` under one F per pair: ``F`` ``(B, 3, 3)`` (model-input pixels, any scale),
    ``pts1``, ``pts2`` ``(B, N, 2)``; returns ``(B, N)``, clipped to ±``clip_px``."""
    x1 = jnp.concatenate([pts1, jnp.ones_like(pts1[..., :1])], axis=-1)
    x2 = jnp.concatenate([pts2, jnp.ones_like(pts2[..., :1])], axis=-1)
    line = jnp.einsum("bij,bnj->bni", F, x1)
    r = jnp.sum(x2 * line, axis=-1) / jnp.sqrt(jnp.sum(line[..., :2] ** 2, axis=-1) + 1e-12)
    return jnp.clip(r, -clip_px, clip_px)


def _const(value):
    """Initializer of a scalar parameter with a fixed value."""
    return lambda key, shape: jnp.full(shape, value, jnp.float32)
