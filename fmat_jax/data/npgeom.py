"""Float64 NumPy two-view geometry: the twins of ``fmat_jax.geometry`` (and the per-point M_ED of
``fmat_jax.metrics``) that data preparation, evaluation, scripts and benchmarks use.

JAX computes in float32 by default, which is too coarse for ground truth (the synthetic GT
residuals are checked below 1e-6 px²); data preparation therefore uses these float64 NumPy
versions. They follow the conventions of ``fmat_jax.geometry`` (``docs/ARCHITECTURE.md``):
``x2ᵀ F x1 = 0`` in pixels, relative pose ``X_cam2 = R X_cam1 + t``, points ``(N, 2)`` of
``(x, y)``, image sizes ``(W, H)``. Equations are those of Hartley & Zisserman, *Multiple View
Geometry in Computer Vision*, 2nd ed. (H&Z). Names ending in ``_np`` have a ``jnp`` namesake in
``fmat_jax.geometry``; tests check that the two agree.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "skew_np",
    "normalize_maxabs_np",
    "normalize_frobenius_np",
    "enforce_rank2_np",
    "FUNDAMENTAL_NORMALIZATIONS",
    "fundamental_from_pose_np",
    "sampson_sq_np",
    "fundamental_from_projections_np",
    "symmetric_epipolar_sq",
    "resize_matrix_np",
    "rescale_fundamental_np",
    "transform_points_np",
]

#: the values of ``fundamental_from_pose_np(..., normalize=)``
FUNDAMENTAL_NORMALIZATIONS = ("maxabs", "frobenius", None)


def skew_np(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]ₓ`` with ``[v]ₓ u = v × u`` (H&Z A4.5).

    Args:
      v: ``(3,)`` (any shape with 3 elements).
    Returns:
      ``(3, 3)`` float64 skew-symmetric matrix.
    """
    v = np.asarray(v, np.float64).reshape(3)
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def normalize_maxabs_np(F: np.ndarray) -> np.ndarray:
    """``F / max|F_ij|`` in float64 (the paper's normalization, sign kept).

    An F whose largest absolute entry is 0 or not finite is returned unchanged (as float64).

    Args:
      F: ``(3, 3)`` (any shape).
    Returns:
      the same shape, float64.
    """
    F = np.asarray(F, np.float64)
    m = np.max(np.abs(F))
    return F / m if m > 0 and np.isfinite(m) else F


def normalize_frobenius_np(F: np.ndarray) -> np.ndarray:
    """``F / ‖F‖_F`` in float64 (sign kept).

    An F whose norm is 0 or not finite is returned unchanged (as float64).

    Args:
      F: ``(3, 3)`` (any shape).
    Returns:
      the same shape, float64.
    """
    F = np.asarray(F, np.float64)
    n = np.linalg.norm(F)
    return F / n if n > 0 and np.isfinite(n) else F


def enforce_rank2_np(F: np.ndarray) -> np.ndarray:
    """Closest rank-2 matrix in Frobenius norm (H&Z 11.1.1): ``U diag(σ1, σ2, 0) Vᵀ``.

    Args:
      F: ``(3, 3)``.
    Returns:
      ``(3, 3)`` float64 of rank ≤ 2 (same scale as ``F``, not normalized).
    """
    U, s, Vt = np.linalg.svd(np.asarray(F, np.float64))
    return U @ np.diag([s[0], s[1], 0.0]) @ Vt


def fundamental_from_pose_np(K1: np.ndarray, K2: np.ndarray, R: np.ndarray, t: np.ndarray, *,
                             normalize: str | None) -> np.ndarray:
    """``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` (float64) for ``X_cam2 = R X_cam1 + t`` (H&Z eq. 9.12).

    Args:
      K1, K2: ``(3, 3)`` intrinsics of cameras 1 and 2; R: ``(3, 3)``; t: ``(3,)``.
      normalize: ``"maxabs"`` (:func:`normalize_maxabs_np`, the paper's), ``"frobenius"``
        (:func:`normalize_frobenius_np`) or ``None`` (the product as computed).
    Returns:
      ``(3, 3)`` with ``x2ᵀ F x1 = 0``.
    """
    if normalize not in FUNDAMENTAL_NORMALIZATIONS:
        raise ValueError(f"normalize: expected one of {FUNDAMENTAL_NORMALIZATIONS}, got {normalize!r}")
    E = skew_np(t) @ np.asarray(R, np.float64)
    F = np.linalg.inv(np.asarray(K2, np.float64)).T @ E @ np.linalg.inv(np.asarray(K1, np.float64))
    if normalize == "maxabs":
        return normalize_maxabs_np(F)
    if normalize == "frobenius":
        return normalize_frobenius_np(F)
    return F


def fundamental_from_projections_np(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """``F = [e2]ₓ P2 P1⁺`` with ``e2 = P2 C1``, ``C1`` the null vector of ``P1`` (H&Z eq. 9.1).

    Args ``(3, 4)`` each; returns ``(3, 3)`` with unit Frobenius norm, ``x2ᵀ F x1 = 0``.
    """
    P1 = np.asarray(P1, np.float64)
    P2 = np.asarray(P2, np.float64)
    if P1.shape != (3, 4) or P2.shape != (3, 4):
        raise ValueError(f"P1, P2: expected shape (3, 4), got {P1.shape} and {P2.shape}")
    C = np.linalg.svd(P1)[2][-1]
    F = skew_np(P2 @ C) @ P2 @ np.linalg.pinv(P1)
    return F / np.linalg.norm(F)


def _epipolar_terms(F: np.ndarray, pts1: np.ndarray, pts2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r, l1, l2)`` float64: the residuals ``x2ᵀ F x1`` ``(N,)`` and the lines ``l1 = Fᵀ x2`` (in image 1),
    ``l2 = F x1`` (in image 2), ``(N, 3)``."""
    F = np.asarray(F, np.float64)
    x1 = np.concatenate([np.asarray(pts1, np.float64), np.ones((len(pts1), 1))], axis=1)
    x2 = np.concatenate([np.asarray(pts2, np.float64), np.ones((len(pts2), 1))], axis=1)
    l2 = x1 @ F.T
    return np.sum(x2 * l2, axis=1), x2 @ F, l2


def symmetric_epipolar_sq(F: np.ndarray, pts1: np.ndarray, pts2: np.ndarray) -> np.ndarray:
    """Squared symmetric epipolar distance per point, px² (float64; ``metrics`` M_ED per point).

    ``r² (1/(l2₀² + l2₁²) + 1/(l1₀² + l1₁²))`` with ``r = x2ᵀ F x1``, ``l2 = F x1``,
    ``l1 = Fᵀ x2`` (H&Z eq. 11.10). Invariant to the scale and sign of F.

    Args:
      F: ``(3, 3)``; pts1, pts2: ``(N, 2)``.
    Returns:
      ``(N,)``.
    """
    r, l1, l2 = _epipolar_terms(F, pts1, pts2)
    tiny = 1e-300
    return r**2 * (1.0 / np.maximum(l2[:, 0] ** 2 + l2[:, 1] ** 2, tiny)
                   + 1.0 / np.maximum(l1[:, 0] ** 2 + l1[:, 1] ** 2, tiny))


def sampson_sq_np(F: np.ndarray, pts1: np.ndarray, pts2: np.ndarray) -> np.ndarray:
    """Squared Sampson distance per point, px² (float64; ``metrics.sampson_distance_sq`` in numpy).

    ``r² / (l2₀² + l2₁² + l1₀² + l1₁²)`` with ``r = x2ᵀ F x1``, ``l2 = F x1``, ``l1 = Fᵀ x2``
    (H&Z eq. 11.9, the first-order geometric error). Invariant to the scale and sign of F.

    Args:
      F: ``(3, 3)``; pts1, pts2: ``(N, 2)``.
    Returns:
      ``(N,)``.
    """
    r, l1, l2 = _epipolar_terms(F, pts1, pts2)
    return r**2 / np.maximum(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2, 1e-300)


def resize_matrix_np(size_from: Sequence[float], size_to: Sequence[float]) -> np.ndarray:
    """Affine pixel map of a resize ``(W, H) → (W', H')``: ``x' = (x + 0.5) W'/W − 0.5``, likewise
    for ``y`` (pixel centres, as ``cv2.resize``).

    Returns:
      ``(3, 3)`` float64 ``S`` with ``x'_h = S x_h``.
    """
    sx = float(size_to[0]) / float(size_from[0])
    sy = float(size_to[1]) / float(size_from[1])
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def rescale_fundamental_np(F: np.ndarray, S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
    """F of transformed images: ``F' = S2⁻ᵀ F S1⁻¹`` for pixel maps ``x_i' = S_i x_i``.

    Args:
      F: ``(3, 3)``; S1, S2: ``(3, 3)`` maps of images 1 and 2 (e.g. :func:`resize_matrix_np`).
    Returns:
      ``(3, 3)`` float64 (same scale as ``F``, not normalized).
    """
    return np.linalg.inv(S2).T @ np.asarray(F, np.float64) @ np.linalg.inv(S1)


def transform_points_np(S: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply an affine ``(3, 3)`` map to points: ``(N, 2)`` → ``(N, 2)`` float64."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    return pts @ S[:2, :2].T + S[:2, 2]
