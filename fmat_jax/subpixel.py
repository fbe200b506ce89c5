"""Sub-pixel refinement of putative matches on the full-resolution images (test time, no parameters).

A network that runs at a reduced input size localizes its matches on that grid (E2E: a stride-4
soft-argmax, then a resize back to the image's pixels), and every localization error grows with
the resize factor when it is scored at native size. :func:`refine_matches` moves each match
``pts2[i]`` to the zero-normalized cross-correlation (ZNCC) peak of the ``(2r+1)²`` patch of
image 1 around ``pts1[i]`` within ``±search`` pixels in image 2, with a parabola fit for the
sub-pixel offset of the peak: classical area-based matching (Lewis, "Fast normalized
cross-correlation", 1995; the 3-point parabola fit per axis, as in Szeliski, *Computer Vision:
Algorithms and Applications*, 2nd ed., §9.1, translational alignment). :func:`match_gate` turns its score into a mask.
Where the images are much larger than the network's input, a match can be off by more pixels
than the search covers: :func:`refine_matches_pyramid` runs the same search coarse to fine on an
image pyramid (Szeliski §9.1.1, hierarchical motion estimation), its coarsest level chosen by
:func:`pyramid_levels` no coarser than the network's input.

Pure ``jnp`` functions of one pair, jit-compiled and vmapped at the call site. The refinement
stage of inference is :func:`reestimate`: a network's matches of one pair refined on the images
as given and the F head run again on them with the network's weights times the gate
(:func:`refine_and_fit`), or the network's own estimate where too few matches pass or the refined F
is near rank 1. :class:`fmat_jax.predict.Predictor` calls it when a run is loaded with
``subpix_radius > 0`` (:class:`fmat_jax.inference.InferenceOptions`; eval entries
``name=path?subpix_radius=5&subpix_search=3&subpix_min_score=0.7``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fmat_jax import geometry
from fmat_jax.data.npgeom import normalize_maxabs_np
from fmat_jax.inference import InferenceOptions
from fmat_jax.models import sampling, w8pt_head

__all__ = ["sample_image", "refine_matches", "refine_matches_pyramid", "downsample2", "pyramid_levels",
           "match_gate", "padded_size", "refine_and_fit", "fit_refined", "reestimate"]


def sample_image(image: jax.Array, xy: jax.Array) -> jax.Array:
    """Bilinear sample of a gray image at pixel positions (border clamped).

    Args:
      image: ``(H, W)``; pixel ``(i, j)`` is centred at ``(x, y) = (j, i)``.
      xy: ``(..., 2)`` positions ``(x, y)`` in pixels.
    Returns:
      ``(...)`` values.
    """
    h, w = image.shape
    idx, wts = sampling.bilinear_corners(xy, h, w)  # the models' border-clamped bilinear corners
    flat = image.reshape(-1)
    return sum(wt * flat[i] for i, wt in zip(idx, wts))


def _parabola(left: jax.Array, centre: jax.Array, right: jax.Array) -> jax.Array:
    """Vertex offset in ``[-0.5, 0.5]`` of the parabola through (−1, left), (0, centre), (1, right)."""
    curv = left - 2.0 * centre + right
    safe = jnp.where(curv < -1e-6, curv, -1.0)
    return jnp.where(curv < -1e-6, jnp.clip(0.5 * (left - right) / safe, -0.5, 0.5), 0.0)


def refine_matches(image1: jax.Array, image2: jax.Array, pts1: jax.Array, pts2: jax.Array, *,
                   radius: int = 5, search: int = 3, fine_step: float = 0.25,
                   eps: float = 1e-3, edge_moves: bool = False) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Move each match to its ZNCC peak near where it is, with a sub-pixel parabola fit.

    For match ``i``: the template is image 1 sampled on the ``(2r+1)²`` grid of whole-pixel
    offsets around ``pts1[i]`` (bilinear; ``r = radius``), made zero-mean and unit-variance.
    Its ZNCC with image 2 is evaluated at ``pts2[i] + (dx, dy)`` for the whole-pixel shifts
    ``|dx|, |dy| <= search``; the best shift plus the vertex of the parabola through its two
    neighbours on each axis is the first estimate. A parabola fit on a 1-px grid is biased
    towards whole pixels by up to a few tenths of a pixel, so a second grid of ``5 × 5``
    shifts ``fine_step`` apart around the first estimate is scored and fitted the same way
    (``fine_step = 0``: one stage only).

    Args:
      image1, image2: ``(H1, W1)``, ``(H2, W2)`` gray images (any consistent intensity scale).
      pts1, pts2: ``(N, 2)`` match positions ``(x, y)`` in the pixels of each image.
      radius: ``r`` of the ``(2r+1)²`` patch (static, >= 1).
      search: half-width of the whole-pixel shift grid (static, >= 1).
      fine_step: spacing of the second grid in pixels (static, in ``[0, 0.5]``).
      eps: added to each patch's standard deviation (a flat patch scores ~0, never NaN).
      edge_moves: also move a match whose peak lies on the grid's edge (static; still not
        ``valid``), as the coarse levels of :func:`refine_matches_pyramid` do.
    Returns:
      ``(pts2_refined, score, valid)``: ``(N, 2)`` refined positions in image 2 (``pts2`` where a
      match is not valid, or where its patches leave the images with ``edge_moves``), ``(N,)`` the
      best ZNCC found, in ``[-1, 1]``, and ``(N,)`` bool: the
      whole-pixel peak is inside the shift grid (not on its edge, where the true peak may lie
      beyond it) and both patches lie inside their images.
    Raises:
      ValueError: bad shapes, ``radius < 1``, ``search < 1`` or ``fine_step`` outside ``[0, 0.5]``.
    """
    image1, image2 = jnp.asarray(image1, jnp.float32), jnp.asarray(image2, jnp.float32)
    pts1, pts2 = jnp.asarray(pts1, jnp.float32), jnp.asarray(pts2, jnp.float32)
    if image1.ndim != 2 or image2.ndim != 2:
        raise ValueError(f"refine_matches: expected gray images (H, W), got {image1.shape} and {image2.shape}")
    if pts1.ndim != 2 or pts1.shape[-1] != 2 or pts1.shape != pts2.shape:
        raise ValueError(f"refine_matches: expected pts1, pts2 of the same shape (N, 2), "
                         f"got {pts1.shape} and {pts2.shape}")
    radius, search, fine_step = int(radius), int(search), float(fine_step)
    if radius < 1 or search < 1:
        raise ValueError(f"refine_matches: radius and search must be >= 1, got radius={radius}, search={search}")
    if not 0.0 <= fine_step <= 0.5:
        raise ValueError(f"refine_matches: fine_step must be in [0, 0.5] pixels, got {fine_step}")
    patch = sampling.window_offsets(radius)  # (P, 2)

    def standardize(v):
        v = v - jnp.mean(v, axis=-1, keepdims=True)
        return v / (jnp.sqrt(jnp.mean(v**2, axis=-1, keepdims=True)) + eps)

    def inside(p, img, margin):
        h, w = img.shape
        return (p[0] >= margin) & (p[1] >= margin) & (p[0] <= w - 1 - margin) & (p[1] <= h - 1 - margin)

    def peak(t, b, half, step):
        """Best of the ``(2 half + 1)²`` shifts ``step`` apart around ``b``, parabola-refined."""
        side = 2 * half + 1
        shifts = sampling.window_offsets(half) * step
        c = standardize(sample_image(image2, b + shifts[:, None] + patch[None]))  # (S, P)
        s = jnp.mean(c * t[None], axis=-1).reshape(side, side)  # [dy, dx]
        k = jnp.argmax(s)
        iy, ix = k // side, k % side
        edge = (ix == 0) | (iy == 0) | (ix == side - 1) | (iy == side - 1)
        jy, jx = jnp.clip(iy, 1, side - 2), jnp.clip(ix, 1, side - 2)
        dx = _parabola(s[jy, jx - 1], s[jy, jx], s[jy, jx + 1])
        dy = _parabola(s[jy - 1, jx], s[jy, jx], s[jy + 1, jx])
        new = b + step * jnp.stack([jx - half + dx, jy - half + dy]).astype(b.dtype)
        if edge_moves:  # a peak on the edge: the edge shift itself (the parabola needs both neighbours)
            new = jnp.where(edge, b + step * jnp.stack([ix - half, iy - half]).astype(b.dtype), new)
        return new, s[iy, ix], edge

    def one(a, b):
        t = standardize(sample_image(image1, a + patch))  # (P,)
        new, score, edge = peak(t, b, search, 1.0)
        if fine_step > 0:
            new, score2, _ = peak(t, new, 2, fine_step)
            score = jnp.maximum(score, score2)
        inside_both = inside(a, image1, radius) & inside(b, image2, radius + search)
        valid = ~edge & inside_both
        if edge_moves:  # a coarse pyramid level: the edge of the grid is a step towards the peak
            return jnp.where(inside_both, new, b), score, valid
        return jnp.where(valid, new, b), score, valid

    return jax.vmap(one)(pts1, pts2)


def downsample2(image: jax.Array) -> jax.Array:
    """``(H, W)`` → ``(H // 2, W // 2)``: the mean of each 2×2 block (an odd last row / column is dropped).

    Coarse pixel ``(i, j)`` is centred at fine position ``(x, y) = (2j + 0.5, 2i + 0.5)``, so
    ``x_coarse = (x_fine - 0.5) / 2``.
    """
    image = jnp.asarray(image, jnp.float32)
    if image.ndim != 2 or min(image.shape) < 2:
        raise ValueError(f"downsample2: expected a gray image (H, W) with H, W >= 2, got {image.shape}")
    h, w = image.shape[0] // 2, image.shape[1] // 2
    return image[: 2 * h, : 2 * w].reshape(h, 2, w, 2).mean(axis=(1, 3))


def pyramid_levels(scale: float, min_side: int | None = None, radius: int = 0) -> int:
    """Coarse levels for images ``scale`` times the network's input: ``floor(log2(scale))``, >= 0.

    The coarsest level is then no coarser than the network's input, where its matches were made
    (1.25× → 0, 2.5× → 1, 3× → 1, 4× → 2). With ``min_side`` (the smaller image's shorter side),
    no more levels than leave a coarsest side of at least ``2 (2 radius + 2)`` pixels.
    """
    scale = float(scale)
    if not scale > 0 or not math.isfinite(scale):
        raise ValueError(f"pyramid_levels: expected a scale > 0, got {scale}")
    levels = max(0, int(math.floor(math.log2(scale) + 1e-9)))
    if min_side is not None:
        while levels > 0 and int(min_side) // 2**levels < _min_coarse_side(radius):
            levels -= 1
    return levels


def _min_coarse_side(radius: int) -> int:
    """Smallest side of a pyramid's coarsest level that a ``radius`` patch with its search fits in."""
    return 2 * (2 * int(radius) + 2)


def refine_matches_pyramid(image1: jax.Array, image2: jax.Array, pts1: jax.Array, pts2: jax.Array, *,
                           levels: int, radius: int = 5, search: int = 3, fine_step: float = 0.25,
                           eps: float = 1e-3) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`refine_matches` coarse to fine on ``levels`` 2× box-filtered levels, then full size.

    At each coarse level ``l = levels, …, 1`` (images :func:`downsample2`-ed ``l`` times, points
    mapped by ``x_l = (x + 0.5) / 2^l - 0.5``) every match moves to its whole-pixel ZNCC peak within
    ``±search`` with the parabola fit (one stage; a peak on the grid's edge is a step towards the
    true one, so the match moves there too), so it may move up to about
    ``±search (2^(levels+1) - 1)`` full-size pixels in all (the last level's peak must lie inside
    its grid).
    The full-size level is :func:`refine_matches` with all its arguments, and its score and
    validity are returned. ``levels = 0`` is :func:`refine_matches`.

    Args:
      levels: number of coarse levels (static, >= 0; the coarsest side must be >= 2 (2 radius + 2)).
      others: as :func:`refine_matches`.
    Returns:
      ``(pts2_refined, score, valid)`` as :func:`refine_matches`, of the full-size level.
    Raises:
      ValueError: as :func:`refine_matches`, ``levels < 0``, or images too small for ``levels``.
    """
    levels = int(levels)
    if levels < 0:
        raise ValueError(f"refine_matches_pyramid: levels must be >= 0, got {levels}")
    image1, image2 = jnp.asarray(image1, jnp.float32), jnp.asarray(image2, jnp.float32)
    if levels > 0 and min(*image1.shape, *image2.shape) // 2**levels < _min_coarse_side(radius):
        raise ValueError(f"refine_matches_pyramid: images {image1.shape}, {image2.shape} are too small for "
                         f"{levels} levels with radius {radius} (the coarsest side would be under "
                         f"{_min_coarse_side(radius)} pixels; pyramid_levels(..., min_side=...) gives what fits)")
    pyr1, pyr2 = [image1], [image2]
    for _ in range(levels):
        pyr1.append(downsample2(pyr1[-1]))
        pyr2.append(downsample2(pyr2[-1]))
    pts1, p2 = jnp.asarray(pts1, jnp.float32), jnp.asarray(pts2, jnp.float32)
    for lvl in range(levels, 0, -1):
        f = float(2**lvl)
        q2, _, _ = refine_matches(pyr1[lvl], pyr2[lvl], (pts1 + 0.5) / f - 0.5, (p2 + 0.5) / f - 0.5,
                                  radius=radius, search=search, fine_step=0.0, eps=eps, edge_moves=True)
        p2 = (q2 + 0.5) * f - 0.5  # unmoved where a patch leaves the level's images
    return refine_matches(image1, image2, pts1, p2, radius=radius, search=search, fine_step=fine_step, eps=eps)


def match_gate(score: jax.Array, valid: jax.Array, min_score: float) -> jax.Array:
    """``(N,)`` float mask: 1 where a refined match is valid and its ZNCC exceeds ``min_score``."""
    return (jnp.asarray(valid) & (jnp.asarray(score) > min_score)).astype(jnp.float32)


def padded_size(n: int, cap: int | None = None) -> int:
    """The number of matches to refine when ``n`` need it: the next power of two >= ``n``, at least
    64 and at most ``cap``, so that a jitted refinement compiles for few sizes."""
    k = max(64, 1 << (max(int(n), 1) - 1).bit_length())
    return k if cap is None else min(int(cap), k)


def _gate_and_fit(pts1, pts2, weights, idx, p2k, score, valid, min_score, head, width, height, threshold):
    gate = match_gate(score, valid, min_score)
    pts2r = pts2.at[idx].set(jnp.where(weights[idx, None] > 0, p2k, pts2[idx]))  # padding: unmoved
    w = jnp.zeros_like(weights).at[idx].set(weights[idx] * gate)
    fields = {**dict(head), "consensus_threshold_px": threshold}
    F, _ = w8pt_head.weighted_eight_point_head(pts1[None], pts2r[None], w[None], width=width, height=height, **fields)
    return F[0], pts2r, w


@functools.partial(jax.jit, static_argnames=("radius", "search", "min_score", "head", "width", "height", "threshold",
                                             "levels"))
def refine_and_fit(image1: jax.Array, image2: jax.Array, pts1: jax.Array, pts2: jax.Array, weights: jax.Array,
                   idx: jax.Array, *, radius: int, search: int, min_score: float, head: tuple, width: int,
                   height: int, threshold: float, levels: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Refine matches ``idx`` (:func:`refine_matches_pyramid`), gate their weights (:func:`match_gate`),
    and run the F head (``models.w8pt_head.weighted_eight_point_head``) on all ``N`` matches.

    Args:
      image1, image2: ``(H1, W1)``, ``(H2, W2)`` gray images.
      pts1, pts2: ``(N, 2)`` matches in their pixels; weights: ``(N,)`` the head's input weights.
      idx: ``(K,)`` int32 the matches to refine (the weighted ones, padded to :func:`padded_size`);
        the others keep weight 0 and their position, as does a refined match of weight 0.
      radius, search, min_score, levels: the refinement and its gate (static).
      head: the head's fields as ``(name, value)`` pairs (static); ``consensus_threshold_px`` is
        replaced by ``threshold`` (image pixels). width, height: image 1's size (static).
    Returns:
      ``(F, pts2_refined, weights_gated)``: ``(3, 3)``, ``(N, 2)``, ``(N,)``.
    """
    p2k, score, valid = refine_matches_pyramid(image1, image2, pts1[idx], pts2[idx], levels=levels, radius=radius,
                                               search=search)
    return _gate_and_fit(pts1, pts2, weights, idx, p2k, score, valid, min_score, head, width, height, threshold)


@functools.partial(jax.jit, static_argnames=("min_score", "head", "width", "height", "threshold"))
def fit_refined(pts1: jax.Array, pts2: jax.Array, weights: jax.Array, idx: jax.Array, p2k: jax.Array,
                score: jax.Array, valid: jax.Array, *, min_score: float, head: tuple, width: int, height: int,
                threshold: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`refine_and_fit` for matches ``idx`` refined elsewhere (the learned refiner): ``p2k``
    ``(K, 2)`` their new positions, ``score`` ``(K,)`` gated at ``min_score`` where ``valid`` ``(K,)``."""
    return _gate_and_fit(pts1, pts2, weights, idx, p2k, score, valid, min_score, head, width, height, threshold)


def reestimate(image1: np.ndarray, image2: np.ndarray, unrefined: Mapping[str, np.ndarray], weights: np.ndarray, *,
               scale1: float, scale2: float, options: InferenceOptions,
               head: Mapping[str, Any], refiner: Any = None) -> dict[str, np.ndarray]:
    """One pair's network estimate re-estimated on its matches refined on the images as given.

    Only matches with a non-zero network weight are refined (the others keep the network's
    position), coarse to fine where ``options.subpix_levels`` says (-1: :func:`pyramid_levels` of
    the smaller-scaled resize); the F head runs again on them (:func:`refine_and_fit`) with the
    network's weights times the gate, its MSAC threshold ``options.subpix_threshold_px`` or else
    the model's ``consensus_threshold_px`` times ``scale2``. With fewer than
    ``options.subpix_min_matches`` weighted (or gated) matches, or a refined F whose
    ``geometry.singular_value_ratio`` is under ``options.subpix_min_sv_ratio`` (when > 0):
    ``unrefined``, as without refinement.

    Args:
      image1, image2: gray float32 ``(H1, W1)``, ``(H2, W2)`` images as given (not resized).
      unrefined: the network's estimate in these images' pixels: ``F`` ``(3, 3)``, ``pts1``,
        ``pts2`` ``(N, 2)`` float64 and ``weights`` ``(N,)`` (its head's last weights).
      weights: ``(N,)`` the network's (PointCN) weights, the F head's input.
      scale1, scale2: image pixels per model-input pixel of each image's resize.
      options: the ``subpix_*`` fields are read (``options.refines``).
      head: the F head's fields as the model runs them (``inference.head_fields``).
      refiner: with ``options.subpix_refiner``: the loaded learned refiner
        (``refiner_lib.load_refiner(...)[2]``, ``(image1, image2, pts1, pts2) -> (pts2, score)``), which
        replaces the ZNCC search (:func:`fit_refined` then gates and fits).
    Returns:
      ``F`` ``(3, 3)`` max-abs normalized, ``pts1``, ``pts2`` ``(N, 2)``, ``weights`` ``(N,)``
      float64: the refined result, or ``unrefined`` itself.
    """
    g1, g2 = image1, image2
    p1, p2 = unrefined["pts1"], unrefined["pts2"]
    radius = int(options.subpix_radius)
    thr = float(options.subpix_threshold_px) or float(head["consensus_threshold_px"]) * scale2
    w_net = np.asarray(weights, np.float32)
    nmin = int(options.subpix_min_matches)
    nz = int(np.count_nonzero(w_net > 0))
    if nz < nmin:  # the gate cannot leave enough: skip the refinement
        return unrefined
    # only the weighted matches are refined (a zero weight stays zero after the gate, and the head
    # ignores zero-weight matches), padded to a power of two so few sizes compile
    idx = np.argsort(-w_net, kind="stable")[:padded_size(nz, cap=w_net.size)].astype(np.int32)
    p1f, p2f = np.asarray(p1, np.float32), np.asarray(p2, np.float32)
    fit = dict(min_score=float(options.subpix_min_score), head=tuple(head.items()), width=int(g1.shape[1]),
               height=int(g1.shape[0]), threshold=thr)
    if options.subpix_refiner:
        if refiner is None:
            raise ValueError(f"subpix_refiner={options.subpix_refiner!r}: reestimate needs the loaded refiner "
                             f"(refiner_lib.load_refiner(...)[2]) as its refiner argument")
        p2k, score = jax.device_get(refiner(np.asarray(g1, np.float32), np.asarray(g2, np.float32), p1f[idx], p2f[idx]))
        h2, w2 = g2.shape
        valid = np.all((p2k >= -0.5) & (p2k <= np.asarray([w2, h2], np.float32) - 0.5), axis=-1)
        F, p2r, w = jax.device_get(fit_refined(p1f, p2f, w_net, idx, p2k, score, valid, **fit))
    else:
        levels = int(options.subpix_levels)
        if levels < 0:  # from the resize of the smaller-scaled image
            levels = pyramid_levels(min(scale2, scale1), min_side=min(*g1.shape, *g2.shape), radius=radius)
        F, p2r, w = jax.device_get(refine_and_fit(
            g1, g2, p1f, p2f, w_net, idx, radius=radius, search=int(options.subpix_search), levels=levels, **fit))
    svr = float(options.subpix_min_sv_ratio)
    if np.count_nonzero(w) < nmin or (svr > 0 and float(geometry.singular_value_ratio(
            np.asarray(F, np.float32), (g1.shape[1], g1.shape[0]), (g2.shape[1], g2.shape[0]))) < svr):
        return unrefined  # too few pass, or the refined F is near rank 1: the network's own estimate
    return {"F": normalize_maxabs_np(F), "pts1": p1, "pts2": np.asarray(p2r, np.float64),
            "weights": np.asarray(w, np.float64)}
