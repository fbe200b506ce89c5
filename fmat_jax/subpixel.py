"""Sub-pixel refinement of putative matches on the full-resolution images (test time, no parameters).

A network that runs at a reduced input size localizes its matches on that grid (E2E: a stride-4
soft-argmax, then a resize back to the image's pixels), and every localization error grows with
the resize factor when it is scored at native size. :func:`refine_matches` moves each match
``pts2[i]`` to the zero-normalized cross-correlation (ZNCC) peak of the ``(2r+1)²`` patch of
image 1 around ``pts1[i]`` within ``±search`` pixels in image 2, with a parabola fit for the
sub-pixel offset of the peak: classical area-based matching (Lewis, "Fast normalized
cross-correlation", 1995; the 3-point parabola fit per axis, as in Szeliski, *Computer Vision:
Algorithms and Applications*, 2nd ed., §9.1, translational alignment). :func:`match_gate` turns its score into a mask.

Pure ``jnp`` functions of one pair, jit-compiled and vmapped at the call site. Used by
:class:`fmat_jax.predict.Predictor` when a run is loaded with ``subpix_radius > 0``
(eval entries ``name=path?subpix_radius=5&subpix_search=3&subpix_min_score=0.7``), where the F head
then runs again on the refined matches with the network's weights times the gate.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fmat_jax.models import layers

__all__ = ["sample_image", "refine_matches", "match_gate"]


def sample_image(image: jax.Array, xy: jax.Array) -> jax.Array:
    """Bilinear sample of a gray image at pixel positions (border clamped).

    Args:
      image: ``(H, W)``; pixel ``(i, j)`` is centred at ``(x, y) = (j, i)``.
      xy: ``(..., 2)`` positions ``(x, y)`` in pixels.
    Returns:
      ``(...)`` values.
    """
    h, w = image.shape
    idx, wts = layers._bilinear_corners(xy, h, w)  # the models' border-clamped bilinear corners
    flat = image.reshape(-1)
    return sum(wt * flat[i] for i, wt in zip(idx, wts))


def _offsets(r: int) -> jax.Array:
    o = jnp.arange(-r, r + 1, dtype=jnp.float32)
    gy, gx = jnp.meshgrid(o, o, indexing="ij")
    return jnp.stack([gx, gy], -1).reshape(-1, 2)  # ((2r+1)², 2), row-major over (dy, dx)


def _parabola(left: jax.Array, centre: jax.Array, right: jax.Array) -> jax.Array:
    """Vertex offset in ``[-0.5, 0.5]`` of the parabola through (−1, left), (0, centre), (1, right)."""
    curv = left - 2.0 * centre + right
    safe = jnp.where(curv < -1e-6, curv, -1.0)
    return jnp.where(curv < -1e-6, jnp.clip(0.5 * (left - right) / safe, -0.5, 0.5), 0.0)


def refine_matches(image1: jax.Array, image2: jax.Array, pts1: jax.Array, pts2: jax.Array, *,
                   radius: int = 5, search: int = 3, fine_step: float = 0.25,
                   eps: float = 1e-3) -> tuple[jax.Array, jax.Array, jax.Array]:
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
    Returns:
      ``(pts2_refined, score, valid)``: ``(N, 2)`` refined positions in image 2 (``pts2`` where a
      match is not valid), ``(N,)`` the best ZNCC found, in ``[-1, 1]``, and ``(N,)`` bool: the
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
        raise ValueError(f"refine_matches: expected pts1, pts2 of the same shape (N, 2), got {pts1.shape} and {pts2.shape}")
    radius, search, fine_step = int(radius), int(search), float(fine_step)
    if radius < 1 or search < 1:
        raise ValueError(f"refine_matches: radius and search must be >= 1, got radius={radius}, search={search}")
    if not 0.0 <= fine_step <= 0.5:
        raise ValueError(f"refine_matches: fine_step must be in [0, 0.5] pixels, got {fine_step}")
    patch = _offsets(radius)  # (P, 2)

    def standardize(v):
        v = v - jnp.mean(v, axis=-1, keepdims=True)
        return v / (jnp.sqrt(jnp.mean(v**2, axis=-1, keepdims=True)) + eps)

    def inside(p, img, margin):
        h, w = img.shape
        return (p[0] >= margin) & (p[1] >= margin) & (p[0] <= w - 1 - margin) & (p[1] <= h - 1 - margin)

    def peak(t, b, half, step):
        """Best of the ``(2 half + 1)²`` shifts ``step`` apart around ``b``, parabola-refined."""
        side = 2 * half + 1
        shifts = _offsets(half) * step
        c = standardize(sample_image(image2, b + shifts[:, None] + patch[None]))  # (S, P)
        s = jnp.mean(c * t[None], axis=-1).reshape(side, side)  # [dy, dx]
        k = jnp.argmax(s)
        iy, ix = k // side, k % side
        edge = (ix == 0) | (iy == 0) | (ix == side - 1) | (iy == side - 1)
        jy, jx = jnp.clip(iy, 1, side - 2), jnp.clip(ix, 1, side - 2)
        dx = _parabola(s[jy, jx - 1], s[jy, jx], s[jy, jx + 1])
        dy = _parabola(s[jy - 1, jx], s[jy, jx], s[jy + 1, jx])
        new = b + step * jnp.stack([jx - half + dx, jy - half + dy]).astype(b.dtype)
        return new, s[iy, ix], edge

    def one(a, b):
        t = standardize(sample_image(image1, a + patch))  # (P,)
        new, score, edge = peak(t, b, search, 1.0)
        if fine_step > 0:
            new, score2, _ = peak(t, new, 2, fine_step)
            score = jnp.maximum(score, score2)
        valid = ~edge & inside(a, image1, radius) & inside(b, image2, radius + search)
        return jnp.where(valid, new, b), score, valid

    return jax.vmap(one)(pts1, pts2)


def match_gate(score: jax.Array, valid: jax.Array, min_score: float) -> jax.Array:
    """``(N,)`` float mask: 1 where a refined match is valid and its ZNCC exceeds ``min_score``."""
    return (jnp.asarray(valid) & (jnp.asarray(score) > min_score)).astype(jnp.float32)
