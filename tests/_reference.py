"""Float64 NumPy references the tests check the package against, written here from the textbook
formulas (Hartley & Zisserman, 2nd ed.) and independent of ``fmat_jax``.

Conventions as in the package: ``x2ᵀ F x1 = 0``, ``X_cam2 = R X_cam1 + t``, points ``(N, 2)``.
"""

from __future__ import annotations

import numpy as np


def skew(v) -> np.ndarray:
    """``[v]ₓ`` ``(3, 3)`` float64 with ``[v]ₓ u = v × u`` (H&Z A4.5); ``v``: 3 numbers."""
    v = np.asarray(v, np.float64).reshape(3)
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental_from_pose(K1, K2, R, t) -> np.ndarray:
    """``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` ``(3, 3)`` float64, not normalized (H&Z eq. 9.12)."""
    return np.linalg.inv(K2).T @ skew(t) @ R @ np.linalg.inv(K1)


def maxabs(F) -> np.ndarray:
    """``F / max|F_ij|`` (float64)."""
    F = np.asarray(F, np.float64)
    return F / np.abs(F).max()


def symmetric_epipolar_sq(F, p1, p2) -> np.ndarray:
    """Squared symmetric epipolar distance per point, px² ``(N,)`` (H&Z eq. 11.10; the paper's M_ED)."""
    x1 = np.c_[p1, np.ones(len(p1))]
    x2 = np.c_[p2, np.ones(len(p2))]
    l2 = x1 @ np.asarray(F).T
    l1 = x2 @ np.asarray(F)
    r = np.sum(x2 * l2, axis=1)
    return r**2 * (1.0 / (l2[:, 0] ** 2 + l2[:, 1] ** 2) + 1.0 / (l1[:, 0] ** 2 + l1[:, 1] ** 2))
