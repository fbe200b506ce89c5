"""Training losses: the paper's loss and the documented, switchable auxiliary terms.

The paper's loss (Zhang, Zhao, Qian, Sec. 3.4) for one pair::

    L = α Σ|F̂ − F_gt| + β Σ(F̂ − F_gt)² + γ (1/N) Σ_i |m'_iᵀ F̂ m_i|

with both F max-abs normalized, the sign of F̂ chosen to fit F_gt best (F and −F are the
same geometry), and the last term ``l_e`` over the GT inlier correspondences of the pair.
Defaults α=0.1, β=0.01, γ=0.001.

The paper does not say in which image coordinates its F is compared. ``f_frame = "pixels"``
(default) compares the F that maps model-input pixels; ``"normalized"`` compares
``T⁻ᵀ F T⁻¹``, the F of the [-1, 1] coordinates of
:func:`~fmat_jax.models.coords.normalization_matrix` (Hartley & Zisserman 11.2). In pixels the
entries that multiply ``x x'``, ``x y'``, … are 10⁻⁴–10⁻⁷ of the largest after max-abs
normalization, so the L1 and L2 terms barely see them, though they decide the epipolar lines far
from the image origin; in [-1, 1] coordinates every entry counts alike. The ``l_e`` and
``geometric`` terms stay in pixels.

Auxiliary terms — **not in the paper**, off unless a config sets their weight (the
paper-faithful configs keep them at 0). They exist because an F loss alone does not teach the
matcher to match in a CPU budget (the ``e2e`` rows of docs/RESULTS.md):

* ``match_ce``: cross-entropy of each keypoint's correlation softmax (``match_logits``)
  against the candidate cell nearest to its GT match (dense synthetic targets only);
* ``match_l1``: L1 distance in pixels between the refined match ``m'`` and its GT
  location, clamped at ``match_clamp_px`` (dense targets only);
* ``match_epipolar``: mean over all queries of the refined match's distance in pixels from its
  epipolar line under F_gt (``x2`` from ``F_gt x1``), clamped at ``match_epipolar_clamp_px`` so
  that wrong matches give no gradient (dense and sparse targets: it needs F_gt only, so it
  supervises the sub-pixel position of every query of a real pair across the epipolar line);
* ``inlier_bce``: binary cross-entropy of the PointCN logits against inlier labels — GT
  match within ``inlier_px`` pixels where dense targets exist, otherwise symmetric
  epipolar distance under F_gt below ``inlier_px²`` (works for real data with F_gt only);
* ``geometric``: mean over the GT correspondences of ``min(√d_sym(F̂), geometric_clamp_px)``,
  a robust pixel-space error that supervises the epipolar geometry over the whole image
  (a small F-entry error is a huge geometric error, which the entry losses do not see).

``pass_gamma`` (**not in the paper**, 0 = off): with an fc head applied ``K`` times
(``model.fc_iterations``) the F terms are also taken on every earlier pass ``k`` with weight
``pass_gamma^(K−1−k)`` (the last pass has weight 1), as iterative flow networks train every
update (RAFT's loss over its update sequence, Teed & Deng 2020), so that each pass, not only
the last, is pulled to F_gt.

All functions are per pair (vmap at the call site); :func:`batch_loss` does that and
returns the mean loss with every term for logging.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from fmat_jax.geometry import normalize_maxabs, rescale_fundamental, unit_square_map
from fmat_jax.metrics import algebraic_residuals, symmetric_epipolar_distance_per_point

__all__ = [
    "fmatrix_l1_l2",
    "epipolar_term",
    "match_cross_entropy",
    "match_l1",
    "match_epipolar",
    "inlier_bce",
    "geometric_term",
    "inlier_labels",
    "to_normalized_frame",
    "batch_loss",
    "F_FRAMES",
    "LOSS_FIELDS",
]

# loss config fields and their defaults (configs/*.py set them under config.loss)
LOSS_FIELDS = {
    "l1": 0.1,  # α, paper
    "l2": 0.01,  # β, paper
    "epipolar": 0.001,  # γ, paper's l_e over GT inliers
    "match_ce": 0.0,  # auxiliary, see module docstring
    "match_l1": 0.0,
    "match_epipolar": 0.0,
    "inlier_bce": 0.0,
    "geometric": 0.0,
    "match_clamp_px": 8.0,
    "match_epipolar_clamp_px": 2.0,
    "inlier_px": 2.0,
    "geometric_clamp_px": 10.0,
    "f_loss_start": 0.0,  # fraction of training before the F terms (l1, l2, epipolar, geometric) switch on
    "f_frame": "pixels",  # coordinates of the l1/l2 comparison: "pixels" or "normalized" ([-1, 1], see above)
    # weight γ_p of the earlier passes of an iterated fc head (outputs["F_passes"]); see batch_loss
    "pass_gamma": 0.0,
}

F_FRAMES = ("pixels", "normalized")


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def fmatrix_l1_l2(F_pred: jax.Array, F_gt: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sign-invariant ``(Σ|F̂ − F_gt|, Σ(F̂ − F_gt)²)`` of max-abs normalized ``(3, 3)`` matrices.

    The sign of ``F̂`` is the one with the smaller ``L1`` (F and −F are the same geometry).
    """
    a = normalize_maxabs(F_pred)
    b = normalize_maxabs(F_gt)
    l1p, l1m = jnp.sum(jnp.abs(a - b)), jnp.sum(jnp.abs(a + b))
    l2p, l2m = jnp.sum((a - b) ** 2), jnp.sum((a + b) ** 2)
    plus = l1p <= l1m
    return jnp.where(plus, l1p, l1m), jnp.where(plus, l2p, l2m)


def to_normalized_frame(F: jax.Array, width: float, height: float) -> jax.Array:
    """``T⁻ᵀ F T⁻¹`` (``(3, 3)``): ``F`` of model-input pixels as the F of their [-1, 1] coordinates.

    ``T`` = :func:`~fmat_jax.geometry.unit_square_map` (the map of
    :func:`~fmat_jax.models.coords.normalization_matrix`; Hartley & Zisserman 11.2, with a fixed
    image-size normalization instead of the points' centroid and spread).
    """
    T = unit_square_map(jnp.array([width, height], F.dtype))
    return rescale_fundamental(F, T, T)


def epipolar_term(F_pred: jax.Array, pts1: jax.Array, pts2: jax.Array, mask: jax.Array) -> jax.Array:
    """The paper's ``l_e``: mean ``|m'ᵀ F̂ m|`` over GT inliers ``(N, 2)`` (masked), F̂ max-abs normalized."""
    r = algebraic_residuals(normalize_maxabs(F_pred), pts1, pts2)
    return _masked_mean(jnp.abs(r), mask)


def geometric_term(F_pred: jax.Array, pts1: jax.Array, pts2: jax.Array, mask: jax.Array, clamp_px: float) -> jax.Array:
    """Robust symmetric epipolar error in pixels over GT correspondences ``(N, 2)`` (masked)."""
    d = symmetric_epipolar_distance_per_point(F_pred, pts1, pts2)
    e = jnp.minimum(jnp.sqrt(d + 1e-8), clamp_px)
    return _masked_mean(e, mask)


def match_cross_entropy(match_logits: jax.Array, cell_xy: jax.Array, target2: jax.Array, valid: jax.Array) -> jax.Array:
    """Cross-entropy of ``match_logits (N, C)`` against the cell of ``cell_xy (C, 2)`` nearest ``target2 (N, 2)``."""
    d2 = jnp.sum((target2[:, None, :] - cell_xy[None, :, :]) ** 2, axis=-1)
    idx = jnp.argmin(d2, axis=1)
    logp = jax.nn.log_softmax(match_logits, axis=-1)
    nll = -jnp.take_along_axis(logp, idx[:, None], axis=1)[:, 0]
    return _masked_mean(nll, valid)


def match_l1(pts2: jax.Array, target2: jax.Array, valid: jax.Array, clamp_px: float) -> jax.Array:
    """Clamped L1 (pixels) between predicted ``pts2 (N, 2)`` and GT ``target2 (N, 2)`` where ``valid``."""
    e = jnp.minimum(jnp.sum(jnp.abs(pts2 - target2), axis=-1), clamp_px)
    return _masked_mean(e, valid)


def match_epipolar(pts1: jax.Array, pts2: jax.Array, F_gt: jax.Array, mask: jax.Array, clamp_px: float) -> jax.Array:
    """Mean over ``mask`` of ``min(d, clamp_px)``, ``d`` the distance in pixels of ``pts2 (N, 2)`` from
    the epipolar line ``F_gt x1`` of ``pts1 (N, 2)`` (Hartley & Zisserman 9.2; one side of
    :func:`~fmat_jax.metrics.symmetric_epipolar_distance_per_point`)."""
    x1 = jnp.concatenate([pts1, jnp.ones_like(pts1[:, :1])], axis=-1)
    x2 = jnp.concatenate([pts2, jnp.ones_like(pts2[:, :1])], axis=-1)
    line = x1 @ normalize_maxabs(F_gt).T
    d = jnp.abs(jnp.sum(x2 * line, axis=-1)) / jnp.sqrt(jnp.sum(line[:, :2] ** 2, axis=-1) + 1e-12)
    return _masked_mean(jnp.minimum(d, clamp_px), mask)


def inlier_labels(
    pts1: jax.Array,
    pts2: jax.Array,
    F_gt: jax.Array,
    inlier_px: float,
    target2: jax.Array | None = None,
    target_valid: jax.Array | None = None,
    target_known: jax.Array | None = None,
) -> jax.Array:
    """Inlier labels ``(N,)`` for putative matches: GT-match distance where dense targets exist, else epipolar.

    With ``target2`` a match is an inlier when within ``inlier_px`` of its target and the target
    is visible (``target_valid``); where ``target_known`` ``(N,)`` is 0 (a query of a real pair
    whose target is unknown) the label falls back to the epipolar test under ``F_gt``.
    """
    d_epi = symmetric_epipolar_distance_per_point(F_gt, pts1, pts2)
    epi = (d_epi < inlier_px**2).astype(pts1.dtype)
    if target2 is None:
        return epi
    close = (jnp.sqrt(jnp.sum((pts2 - target2) ** 2, axis=-1) + 1e-12) < inlier_px).astype(pts1.dtype)
    dense = close * target_valid.astype(pts1.dtype)
    if target_known is None:
        return dense
    known = target_known.astype(pts1.dtype)
    return known * dense + (1.0 - known) * epi


def inlier_bce(logits: jax.Array, labels: jax.Array, mask: jax.Array) -> jax.Array:
    """Class-balanced binary cross-entropy of ``logits (N,)`` against ``labels (N,)`` (masked)."""
    mask = mask.astype(logits.dtype)
    pos = labels * mask
    neg = (1.0 - labels) * mask
    lp = -jax.nn.log_sigmoid(logits)
    ln = -jax.nn.log_sigmoid(-logits)
    return 0.5 * (jnp.sum(lp * pos) / jnp.maximum(jnp.sum(pos), 1.0)
                  + jnp.sum(ln * neg) / jnp.maximum(jnp.sum(neg), 1.0))


def _f_terms(F: jax.Array, ex: Mapping[str, jax.Array], cfg: Mapping[str, float],
             image_hw: tuple[int, int] | None) -> dict[str, jax.Array]:
    """The F terms (``l1``, ``l2``, ``epipolar``, ``geometric``, unweighted) of one ``(3, 3)`` F of one pair."""
    terms = {}
    if cfg["f_frame"] == "normalized":
        h, w = image_hw
        terms["l1"], terms["l2"] = fmatrix_l1_l2(to_normalized_frame(F, w, h), to_normalized_frame(ex["F"], w, h))
    else:
        terms["l1"], terms["l2"] = fmatrix_l1_l2(F, ex["F"])
    terms["epipolar"] = epipolar_term(F, ex["points1"], ex["points2"], ex["points_mask"])
    terms["geometric"] = geometric_term(F, ex["points1"], ex["points2"], ex["points_mask"], cfg["geometric_clamp_px"])
    return terms


def _f_weighted(terms: Mapping[str, jax.Array], cfg: Mapping[str, float]) -> jax.Array:
    """``α l1 + β l2 + γ l_e + w_g geometric``: the weighted F loss of :func:`_f_terms`' terms."""
    return (cfg["l1"] * terms["l1"] + cfg["l2"] * terms["l2"] + cfg["epipolar"] * terms["epipolar"]
            + cfg["geometric"] * terms["geometric"])


def _pair_terms(out: Mapping[str, jax.Array], ex: Mapping[str, jax.Array], cfg: Mapping[str, float], dense: bool,
                image_hw: tuple[int, int] | None):
    """All loss terms of one pair (unweighted)."""
    terms = _f_terms(out["F"], ex, cfg, image_hw)
    if "F_passes" in out:  # (K, 3, 3): the weighted F loss of the earlier passes (pass_gamma > 0 only)
        k = out["F_passes"].shape[0]
        pass_w = cfg["pass_gamma"] ** jnp.arange(k - 1, 0, -1, dtype=out["F"].dtype)  # passes 0 … K-2
        per_pass = jax.vmap(lambda f: _f_weighted(_f_terms(f, ex, cfg, image_hw), cfg))(out["F_passes"][:-1])
        terms["earlier_passes"] = jnp.sum(pass_w * per_pass)
    if "logits" in out:
        if dense and "match_logits" in out:
            known = ex.get("query_known")
            valid = ex["query_visible"] * ex["query_mask"] * (1.0 if known is None else known)
            cell = out["cell_xy"]
            terms["match_ce"] = match_cross_entropy(out["match_logits"], cell, ex["query2"], valid)
            terms["match_l1"] = match_l1(out["pts2"], ex["query2"], valid, cfg["match_clamp_px"])
            terms["match_epipolar"] = match_epipolar(out["pts1"], out["pts2"], ex["F"], ex["query_mask"],
                                                     cfg["match_epipolar_clamp_px"])
            labels = inlier_labels(out["pts1"], out["pts2"], ex["F"], cfg["inlier_px"], ex["query2"], valid, known)
            mask = ex["query_mask"]
        else:
            labels = inlier_labels(out["pts1"], out["pts2"], ex["F"], cfg["inlier_px"])
            mask = ex["sift_mask"] if "sift_mask" in ex else jnp.ones_like(out["logits"])
        terms["inlier_bce"] = inlier_bce(out["logits"], jax.lax.stop_gradient(labels), mask)
        terms["inlier_ratio"] = _masked_mean(labels, mask)
    return terms


def batch_loss(
    outputs: Mapping[str, jax.Array],
    batch: Mapping[str, jax.Array],
    cfg: Mapping[str, float],
    progress: jax.Array | float = 1.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted loss averaged over the pairs of a batch, and every term for logging.

    Args:
      outputs: model outputs with a leading batch axis (``F`` ``(B, 3, 3)``; for
        correspondence models ``pts1``, ``pts2``, ``logits`` ``(B, N, …)``; for E2E's
        matcher ``match_logits`` ``(B, N, C)`` and ``cell_xy`` ``(C, 2)`` or ``(B, C, 2)``).
      batch: the training batch (``docs/ARCHITECTURE.md``).
      cfg: weights and options, keys of :data:`LOSS_FIELDS` (missing keys take the defaults);
        ``f_frame = "normalized"`` takes the frame from ``batch["image1"]`` ``(B, H, W)``.
      progress: fraction of training done, in ``[0, 1]`` (for ``f_loss_start``).
    Returns:
      ``(loss, terms)``: scalar loss and a dict of batch-mean terms (unweighted) plus ``loss``.
    """
    unknown = set(cfg) - set(LOSS_FIELDS)
    if unknown:
        raise ValueError(f"loss config: unknown fields {sorted(unknown)}; expected a subset of {sorted(LOSS_FIELDS)}")
    cfg = {**LOSS_FIELDS, **dict(cfg)}
    if cfg["f_frame"] not in F_FRAMES:
        raise ValueError(f"loss.f_frame: expected one of {F_FRAMES}, got {cfg['f_frame']!r}")
    image_hw = None
    if cfg["f_frame"] == "normalized":
        if "image1" not in batch:
            raise ValueError("loss.f_frame='normalized' needs the batch's image1 (its height and width set the frame)")
        image_hw = tuple(int(v) for v in batch["image1"].shape[1:3])
    # dense targets are used when the model was queried at the GT query points
    dense = ("query1" in batch and batch["query1"].shape[1] > 0 and "match_logits" in outputs
             and outputs["pts1"].shape[1] == batch["query1"].shape[1])
    if not cfg["pass_gamma"] >= 0:
        raise ValueError(f"loss.pass_gamma: expected a number >= 0, got {cfg['pass_gamma']!r}")
    names = ("F", "pts1", "pts2", "logits", "match_logits") + (("F_passes",) if cfg["pass_gamma"] > 0 else ())
    keys = [k for k in names if k in outputs]
    per_ex = {k: outputs[k] for k in keys}
    in_axes_out = {k: 0 for k in keys}
    if "cell_xy" in outputs:
        per_ex["cell_xy"] = outputs["cell_xy"]
        in_axes_out["cell_xy"] = 0 if outputs["cell_xy"].ndim == 3 else None
    ex_keys = ["F", "points1", "points2", "points_mask"]
    if dense:
        ex_keys += ["query2", "query_visible", "query_mask"] + (["query_known"] if "query_known" in batch else [])
    elif "sift_mask" in batch and "pts1" in outputs and outputs["pts1"].shape[1] == batch["sift_mask"].shape[1]:
        ex_keys += ["sift_mask"]  # correspondences are the (padded) SIFT matches
    ex = {k: batch[k] for k in ex_keys}
    terms = jax.vmap(lambda o, e: _pair_terms(o, e, cfg, dense, image_hw), in_axes=(in_axes_out, 0))(per_ex, ex)
    terms = {k: jnp.mean(v) for k, v in terms.items()}
    f_on = (jnp.asarray(progress) >= cfg["f_loss_start"]).astype(terms["l1"].dtype)
    loss = f_on * (_f_weighted(terms, cfg) + terms.get("earlier_passes", 0.0))
    for name in ("match_ce", "match_l1", "match_epipolar", "inlier_bce"):
        if name in terms and cfg[name]:
            loss = loss + cfg[name] * terms[name]
    terms["loss"] = loss
    return loss, terms
