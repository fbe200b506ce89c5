"""Evaluation metrics for fundamental matrices, pure ``jax.numpy`` and one pair per call.

Definitions follow the paper (M_EC, M_ED, M_EA) and FM-Bench (NSGD, Bian et al. 2019);
``jax.vmap`` them over a batch and reduce with :func:`aggregate`. ``x2ᵀ F x1 = 0`` in pixels.
Every function that takes points accepts an optional ``mask`` ``(N,)`` (1 = real point,
0 = padding) so that padded, fixed-size point sets jit without Python branching.

The relative-pose helpers at the end (:func:`pose_error_from_fundamental`,
:func:`pose_auc`) use NumPy/OpenCV: they are evaluation-time only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fmat_jax.geometry import (
    _check_same_length,
    _check_shape,
    _float,
    epipolar_lines,
    normalize_maxabs,
    point_line_distance,
    to_homogeneous,
)

__all__ = [
    "algebraic_residuals",
    "epipolar_constraint",
    "symmetric_epipolar_distance_per_point",
    "symmetric_epipolar_distance",
    "sampson_distance_sq",
    "inlier_epipolar_angle",
    "nsgd",
    "recall",
    "aggregate",
    "pose_error_from_fundamental",
    "pose_auc",
]

_EPS = 1e-12


def _points(F, pts1, pts2, mask):
    F = _float(_check_shape(F, (3, 3), "F"))
    pts1 = _float(_check_shape(pts1, (None, 2), "pts1"))
    pts2 = _float(_check_shape(pts2, (None, 2), "pts2"))
    _check_same_length(pts1, pts2, "pts1", "pts2")
    if mask is None:
        mask = jnp.ones(pts1.shape[0], pts1.dtype)
    mask = _check_shape(mask, (None,), "mask")
    _check_same_length(pts1, mask, "pts1", "mask")
    return F, pts1, pts2, mask.astype(pts1.dtype)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    n = jnp.sum(mask)
    return jnp.sum(jnp.where(mask > 0, x, 0.0)) / jnp.maximum(n, 1.0)


def algebraic_residuals(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """``r_i = x2ᵢᵀ F x1ᵢ`` for ``(N, 2)`` points; returns ``(N,)`` (H&Z eq. 9.3)."""
    F, pts1, pts2, _ = _points(F, pts1, pts2, None)
    return jnp.sum(to_homogeneous(pts2) * epipolar_lines(F, pts1), axis=1)


def epipolar_constraint(F: jax.Array, pts1: jax.Array, pts2: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """M_EC: mean ``|x2ᵀ F x1|`` with F normalized by ``max|F_ij|`` (the paper's metric).

    Args:
      F: ``(3, 3)``; pts1, pts2: ``(N, 2)``; mask: ``(N,)`` or None.
    Returns:
      scalar (0 when the mask is empty).
    """
    F, pts1, pts2, mask = _points(F, pts1, pts2, mask)
    r = algebraic_residuals(normalize_maxabs(F), pts1, pts2)
    return _masked_mean(jnp.abs(r), mask)


def symmetric_epipolar_distance_per_point(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """Squared symmetric epipolar distance per point, px² (H&Z eq. 11.10).

    ``r² (1/(l2₀² + l2₁²) + 1/(l1₀² + l1₁²))`` with ``l2 = F x1``, ``l1 = Fᵀ x2``.
    Invariant to the scale and sign of F.

    Args:
      F: ``(3, 3)``; pts1, pts2: ``(N, 2)``.
    Returns:
      ``(N,)``.
    """
    F, pts1, pts2, _ = _points(F, pts1, pts2, None)
    Fn = normalize_maxabs(F)  # conditioning only: the distance is scale-invariant
    l2 = epipolar_lines(Fn, pts1)
    l1 = epipolar_lines(Fn.T, pts2)
    r = jnp.sum(to_homogeneous(pts2) * l2, axis=1)
    d2 = jnp.maximum(l2[:, 0] ** 2 + l2[:, 1] ** 2, _EPS)
    d1 = jnp.maximum(l1[:, 0] ** 2 + l1[:, 1] ** 2, _EPS)
    return r**2 * (1.0 / d2 + 1.0 / d1)


def symmetric_epipolar_distance(F: jax.Array, pts1: jax.Array, pts2: jax.Array,
                                mask: jax.Array | None = None) -> jax.Array:
    """M_ED: masked mean of :func:`symmetric_epipolar_distance_per_point`, px². Scalar."""
    F, pts1, pts2, mask = _points(F, pts1, pts2, mask)
    return _masked_mean(symmetric_epipolar_distance_per_point(F, pts1, pts2), mask)


def sampson_distance_sq(F: jax.Array, pts1: jax.Array, pts2: jax.Array) -> jax.Array:
    """Squared Sampson distance per point, px² (H&Z eq. 11.9).

    ``r² / (l2₀² + l2₁² + l1₀² + l1₁²)``, the first-order geometric error; the square of
    :func:`fmat_jax.geometry.sampson_residual` (with F max-abs normalized first). Returns ``(N,)``.
    """
    F, pts1, pts2, _ = _points(F, pts1, pts2, None)
    Fn = normalize_maxabs(F)
    l2 = epipolar_lines(Fn, pts1)
    l1 = epipolar_lines(Fn.T, pts2)
    r = jnp.sum(to_homogeneous(pts2) * l2, axis=1)
    den = l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2
    return r**2 / jnp.maximum(den, _EPS)


def _abs_cos(la: jax.Array, lb: jax.Array) -> jax.Array:
    """|cos| of the angle between the normals (a, b) of two sets of lines ``(N, 3)``."""
    na = jnp.sqrt(jnp.maximum(la[:, 0] ** 2 + la[:, 1] ** 2, _EPS))
    nb = jnp.sqrt(jnp.maximum(lb[:, 0] ** 2 + lb[:, 1] ** 2, _EPS))
    return jnp.abs(la[:, 0] * lb[:, 0] + la[:, 1] * lb[:, 1]) / (na * nb)


def inlier_epipolar_angle(
    F_est: jax.Array,
    F_gt: jax.Array,
    pts1: jax.Array,
    pts2: jax.Array,
    mask: jax.Array | None = None,
    threshold: float = 0.1,
) -> tuple[jax.Array, jax.Array]:
    """M_EA, the paper's inlier epipolar angle, in degrees.

    EA-inliers are the (unmasked) points whose squared symmetric epipolar distance under
    ``F_est`` is below ``threshold`` px². For them ``cos1 = |cos∠(l2(F_est), l2(F_gt))|`` and
    ``cos2 = |cos∠(l1(F_est), l1(F_gt))|`` (line normals ``(a, b)``); the angle is
    ``degrees(acos(mean((cos1 + cos2) / 2)))``.

    Args:
      F_est, F_gt: ``(3, 3)``; pts1, pts2: ``(N, 2)`` GT correspondences; mask: ``(N,)``.
      threshold: EA-inlier threshold, px² of squared symmetric epipolar distance.
    Returns:
      ``(angle_deg, n_inliers)``: the angle is NaN when there is no EA-inlier.
    """
    F_est, pts1, pts2, mask = _points(F_est, pts1, pts2, mask)
    F_gt = _float(_check_shape(F_gt, (3, 3), "F_gt"))
    d = symmetric_epipolar_distance_per_point(F_est, pts1, pts2)
    inl = (d < threshold) & (mask > 0)
    Fe, Fg = normalize_maxabs(F_est), normalize_maxabs(F_gt)
    cos1 = _abs_cos(epipolar_lines(Fe, pts1), epipolar_lines(Fg, pts1))
    cos2 = _abs_cos(epipolar_lines(Fe.T, pts2), epipolar_lines(Fg.T, pts2))
    c = 0.5 * (cos1 + cos2)
    n = jnp.sum(inl.astype(pts1.dtype))
    mean_c = jnp.sum(jnp.where(inl, c, 0.0)) / jnp.maximum(n, 1.0)
    # clip strictly inside [-1, 1] so that the gradient of acos stays finite
    angle = jnp.degrees(jnp.arccos(jnp.clip(mean_c, -1.0 + 1e-15, 1.0 - 1e-15)))
    angle = jnp.where(mean_c >= 1.0 - 1e-15, 0.0, angle)
    return jnp.where(n > 0, angle, jnp.nan), n.astype(jnp.int32)


def _line_segment_in_box(line: jax.Array, width: jax.Array, height: jax.Array):
    """Clip lines ``(N, 3)`` to the box ``[0, W] × [0, H]`` (Liang–Barsky).

    Returns ``(p0, direction, t_min, t_max, valid)``: points ``p0 + t·direction`` for
    ``t ∈ [t_min, t_max]`` lie on the line inside the box; ``valid`` is False where the line
    misses the box.
    """
    a, b, c = line[:, 0], line[:, 1], line[:, 2]
    n2 = jnp.maximum(a * a + b * b, _EPS)
    p0 = jnp.stack([-a * c / n2, -b * c / n2], axis=1)
    d = jnp.stack([-b, a], axis=1) / jnp.sqrt(n2)[:, None]
    big = 1e12

    def axis_range(p, dd, hi):
        safe = jnp.where(jnp.abs(dd) > 1e-12, dd, 1.0)
        t0, t1 = (0.0 - p) / safe, (hi - p) / safe
        lo_t, hi_t = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
        inside = (p >= 0.0) & (p <= hi)
        lo_t = jnp.where(jnp.abs(dd) > 1e-12, lo_t, jnp.where(inside, -big, big))
        hi_t = jnp.where(jnp.abs(dd) > 1e-12, hi_t, jnp.where(inside, big, -big))
        return lo_t, hi_t

    lx, hx = axis_range(p0[:, 0], d[:, 0], width)
    ly, hy = axis_range(p0[:, 1], d[:, 1], height)
    t_min, t_max = jnp.maximum(lx, ly), jnp.minimum(hx, hy)
    return p0, d, t_min, t_max, t_max > t_min


def _nsgd_one_way(Fa, Fb, size1, size2, key, num):
    """Mean normalized distance for virtual correspondences generated by ``Fa``, scored by ``Fb``."""
    k1, k2 = jax.random.split(key)
    u = jax.random.uniform(k1, (num, 2), dtype=Fa.dtype)
    x1 = u * size1[None, :]
    l2 = epipolar_lines(Fa, x1)
    p0, d, t0, t1, valid = _line_segment_in_box(l2, size2[0], size2[1])
    s = jax.random.uniform(k2, (num,), dtype=Fa.dtype)
    x2 = p0 + (t0 + s * (t1 - t0))[:, None] * d
    x2 = jnp.where(valid[:, None], x2, 0.0)
    diag1 = jnp.sqrt(jnp.sum(size1**2))
    diag2 = jnp.sqrt(jnp.sum(size2**2))
    e2 = point_line_distance(x2, epipolar_lines(Fb, x1)) / diag2
    e1 = point_line_distance(x1, epipolar_lines(Fb.T, x2)) / diag1
    e = 0.5 * (e1 + e2)
    nvalid = jnp.sum(valid)
    # no virtual correspondence at all (the line never meets the image): worst score
    return jnp.where(nvalid > 0, jnp.sum(jnp.where(valid, e, 0.0)) / jnp.maximum(nvalid, 1), 1.0)


def nsgd(
    F_gt: jax.Array,
    F_est: jax.Array,
    size1: Sequence[float],
    size2: Sequence[float],
    key: jax.Array,
    num: int = 1000,
) -> jax.Array:
    """FM-Bench's normalized symmetric geometric distance (Bian et al. 2019).

    ``num`` virtual points are drawn uniformly in image 1; for each, a point is drawn
    uniformly on the part of its epipolar line (under one F) inside image 2; its
    distances to the epipolar lines of the other F, in both images, are divided by the
    image diagonals and averaged. Done both ways (F_gt→F_est and F_est→F_gt), averaged and
    capped at 1. A non-finite ``F_est`` scores 1.

    Args:
      F_gt, F_est: ``(3, 3)``.
      size1, size2: ``(width, height)`` of images 1 and 2.
      key: a ``jax.random`` key.
      num: virtual points per direction.
    Returns:
      scalar in ``[0, 1]``.
    """
    F_gt = normalize_maxabs(_float(_check_shape(F_gt, (3, 3), "F_gt")))
    F_est = _float(_check_shape(F_est, (3, 3), "F_est"))
    finite = jnp.all(jnp.isfinite(F_est))
    F_est = normalize_maxabs(jnp.where(finite, F_est, jnp.eye(3, dtype=F_est.dtype)))
    size1 = _float(_check_shape(size1, (2,), "size1")).astype(F_gt.dtype)
    size2 = _float(_check_shape(size2, (2,), "size2")).astype(F_gt.dtype)
    ka, kb = jax.random.split(key)
    e_ab = _nsgd_one_way(F_gt, F_est, size1, size2, ka, num)
    e_ba = _nsgd_one_way(F_est, F_gt, size1, size2, kb, num)
    value = jnp.minimum(0.5 * (e_ab + e_ba), 1.0)
    return jnp.where(finite, value, 1.0)


def recall(nsgd_values: jax.Array, threshold: float = 0.05) -> jax.Array:
    """Fraction of pairs with NSGD below ``threshold`` (FM-Bench's %Recall; NaN counts as a miss).

    Args:
      nsgd_values: ``(P,)`` per-pair NSGD.
    Returns:
      scalar in ``[0, 1]`` (NaN for an empty input).
    """
    v = jnp.asarray(nsgd_values)
    if v.ndim != 1:
        raise ValueError(f"nsgd_values: expected shape (P,), got {tuple(v.shape)}")
    hit = jnp.where(jnp.isfinite(v), v < threshold, False)
    return jnp.mean(hit.astype(jnp.result_type(float)))


def aggregate(per_pair: Mapping[str, np.ndarray],
              recall_thresholds: Sequence[float] = (0.01, 0.02, 0.05)) -> dict[str, float]:
    """Reduce per-pair metrics to the table values, as the protocol says.

    Args:
      per_pair: arrays over pairs ``(P,)``: ``M_EC``, ``M_ED``, ``M_EA`` (NaN where a pair has
        no EA-inlier), ``n_inliers`` (EA-inliers), ``n_points`` (GT points scored), optional
        ``NSGD``, ``failed`` (bool: the method returned no F; its metrics should already be
        those of a fallback F, or NaN).
    Returns:
      ``M_EC``, ``M_ED`` (means over pairs, NaN ignored), ``M_ED_median``, ``M_EA`` (mean over
      pairs that have EA-inliers), ``M_EA_median``, ``EA_coverage_points`` (Σ inliers / Σ
      points), ``EA_coverage_pairs`` (fraction of pairs with an EA-inlier), ``NSGD``
      (mean), ``NSGD_median``, ``recall@t`` for each threshold, ``failures`` and ``pairs``.
    """
    def arr(name):
        return np.asarray(per_pair[name], dtype=np.float64)

    n_pairs = len(arr("M_ED"))
    if n_pairs == 0:
        raise ValueError("aggregate: no pairs to reduce")

    def nanstat(fn, x):
        x = x[np.isfinite(x)]
        return float(fn(x)) if x.size else float("nan")

    out: dict[str, float] = {"pairs": float(n_pairs)}
    out["M_EC"] = nanstat(np.mean, arr("M_EC"))
    out["M_ED"] = nanstat(np.mean, arr("M_ED"))
    out["M_ED_median"] = nanstat(np.median, arr("M_ED"))
    ea = arr("M_EA")
    out["M_EA"] = nanstat(np.mean, ea)
    out["M_EA_median"] = nanstat(np.median, ea)
    n_in, n_pts = arr("n_inliers"), arr("n_points")
    out["EA_coverage_points"] = float(n_in.sum() / max(n_pts.sum(), 1.0))
    out["EA_coverage_pairs"] = float(np.mean(n_in > 0))
    if "NSGD" in per_pair:
        v = arr("NSGD")
        out["NSGD"] = nanstat(np.mean, v)
        out["NSGD_median"] = nanstat(np.median, v)
        for t in recall_thresholds:
            out[f"recall@{t:g}"] = float(recall(jnp.asarray(v), t))
    out["failures"] = float(np.sum(np.asarray(per_pair.get("failed", np.zeros(n_pairs)), bool)))
    return out


# ----------------------------------------------------------------------------------------
# Relative pose from F with known intrinsics (NumPy / OpenCV, evaluation only)


def _angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-15)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error_from_fundamental(
    F: np.ndarray,
    K1: np.ndarray,
    K2: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    pts1: np.ndarray,
    pts2: np.ndarray,
) -> tuple[float, float]:
    """Rotation and translation-direction errors (degrees) of the pose recovered from F.

    ``E = K2ᵀ F K1`` is decomposed with ``cv2.recoverPose`` (cheirality test on the given
    correspondences, H&Z 9.6.3). The translation error is the angle between the directions
    up to sign (``min(θ, 180° − θ)``, as SuperGlue's evaluation), since a pose from F has
    no scale. Returns ``(inf, inf)`` when F is missing or not finite.

    Args:
      F: ``(3, 3)`` or None; K1, K2, R_gt: ``(3, 3)``; t_gt: ``(3,)``; pts1, pts2: ``(N, 2)``.
    """
    import cv2

    if F is None or not np.all(np.isfinite(F)):
        return float("inf"), float("inf")
    F, K1, K2 = (np.asarray(a, np.float64) for a in (F, K1, K2))
    pts1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    pts2 = np.asarray(pts2, np.float64).reshape(-1, 2)
    if pts1.shape[0] < 1:
        return float("inf"), float("inf")
    E = K2.T @ F @ K1
    # normalized coordinates so that recoverPose can use the identity camera
    n1 = cv2.undistortPoints(pts1[:, None], K1, None).reshape(-1, 2)
    n2 = cv2.undistortPoints(pts2[:, None], K2, None).reshape(-1, 2)
    try:
        _, R, t, _ = cv2.recoverPose(E, n1, n2, np.eye(3))
    except cv2.error:
        return float("inf"), float("inf")
    R_gt = np.asarray(R_gt, np.float64)
    cos_r = (np.trace(R @ R_gt.T) - 1.0) / 2.0
    err_r = float(np.degrees(np.arccos(np.clip(cos_r, -1.0, 1.0))))
    err_t = _angle_between_deg(t.ravel(), np.asarray(t_gt, np.float64).ravel())
    err_t = min(err_t, 180.0 - err_t)
    return err_r, err_t


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = (5, 10, 20)) -> dict[str, float]:
    """Area under the recall curve of pose errors up to each threshold, normalized (SuperGlue).

    Args:
      errors: per-pair pose errors in degrees (usually ``max(err_R, err_t)``; inf = failure).
      thresholds: degrees.
    Returns:
      ``{"auc@5": …, "auc@10": …, "auc@20": …}`` in ``[0, 1]``.
    """
    errors = np.asarray(errors, np.float64).ravel()
    if errors.size == 0:
        raise ValueError("pose_auc: errors is empty")
    errors = np.where(np.isnan(errors), np.inf, errors)
    order = np.sort(errors)
    rec = (np.arange(len(order)) + 1) / len(order)
    order = np.r_[0.0, order]
    rec = np.r_[0.0, rec]
    out = {}
    for t in thresholds:
        last = np.searchsorted(order, t)
        r = np.r_[rec[:last], rec[last - 1]]
        e = np.r_[order[:last], t]
        out[f"auc@{t:g}"] = float(np.trapezoid(r, x=e) / t)
    return out
