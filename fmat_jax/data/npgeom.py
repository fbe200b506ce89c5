"""Float64 NumPy twins of the few ``fmat_jax.geometry`` functions the data code needs.

JAX computes in float32 by default, which is too coarse for ground truth (the synthetic GT
residuals are checked below 1e-6 px²); data preparation therefore uses these float64 NumPy
versions. They follow the same conventions (``docs/ARCHITECTURE.md``) and tests check that they
agree with ``fmat_jax.geometry``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
    "skew_np",
    "fundamental_from_pose_np",
    "fundamental_from_projections_np",
    "resize_matrix_np",
    "rescale_fundamental_np",
    "transform_points_np",
]


def skew_np(v: np.ndarray) -> np.ndarray:
    """``[v]ₓ`` (3, 3) with ``[v]ₓ u = v × u``."""
    v = np.asarray(v, np.float64).reshape(3)
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_from_pose_np(K1: np.ndarray, K2: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` (float64, not normalized) for ``X_cam2 = R X_cam1 + t`` (H&Z eq. 9.12).

    Shapes: K1, K2, R (3, 3); t (3,). Returns (3, 3).
    """
    E = skew_np(t) @ np.asarray(R, np.float64)
    return np.linalg.inv(np.asarray(K2, np.float64)).T @ E @ np.linalg.inv(np.asarray(K1, np.float64))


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


def resize_matrix_np(size_from: Sequence[float], size_to: Sequence[float]) -> np.ndarray:
    """``(3, 3)`` pixel map of a resize ``(W, H) → (W', H')``: ``x' = (x + 0.5) W'/W − 0.5``."""
    sx = float(size_to[0]) / float(size_from[0])
    sy = float(size_to[1]) / float(size_from[1])
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def rescale_fundamental_np(F: np.ndarray, S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
    """``F' = S2⁻ᵀ F S1⁻¹`` for pixel maps ``x_i' = S_i x_i`` (float64, not normalized)."""
    return np.linalg.inv(S2).T @ np.asarray(F, np.float64) @ np.linalg.inv(S1)


def transform_points_np(S: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply an affine ``(3, 3)`` map to ``(N, 2)`` points (float64)."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    return pts @ S[:2, :2].T + S[:2, 2]
