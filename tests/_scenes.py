"""Random calibrated two-view scenes in float64 NumPy, shared by the geometry and metrics tests."""

from __future__ import annotations

import cv2
import numpy as np

from _reference import fundamental_from_pose, maxabs


def random_camera_pair(rng: np.random.Generator, forward: bool = False):
    """Two cameras looking at a cloud of points 4–12 units in front of camera 1.

    Returns ``(K1, K2, R, t)`` with ``X_cam2 = R X_cam1 + t``.
    """
    K1 = np.array([[rng.uniform(500, 900), 0, rng.uniform(300, 340)],
                   [0, rng.uniform(500, 900), rng.uniform(220, 260)], [0, 0, 1.0]])
    K2 = np.array([[rng.uniform(500, 900), 0, rng.uniform(300, 340)],
                   [0, rng.uniform(500, 900), rng.uniform(220, 260)], [0, 0, 1.0]])
    R = cv2.Rodrigues(rng.normal(size=3) * 0.08)[0]
    if forward:
        t = np.array([rng.normal() * 0.1, rng.normal() * 0.1, -rng.uniform(0.5, 2.0)])
    else:
        t = np.array([-rng.uniform(0.3, 1.0), rng.normal() * 0.1, rng.normal() * 0.1])
    return K1, K2, R, t


def project_scene(rng: np.random.Generator, K1, K2, R, t, n: int = 60, noise: float = 0.0):
    """Project ``n`` random 3D points into both cameras; returns ``(pts1, pts2, X)`` (N, 2)."""
    X = np.c_[rng.uniform(-3, 3, (n, 2)), rng.uniform(4, 12, n)]
    x1 = X @ K1.T
    x2 = (X @ R.T + t) @ K2.T
    pts1 = x1[:, :2] / x1[:, 2:]
    pts2 = x2[:, :2] / x2[:, 2:]
    if noise:
        pts1 = pts1 + rng.normal(scale=noise, size=pts1.shape)
        pts2 = pts2 + rng.normal(scale=noise, size=pts2.shape)
    return pts1, pts2, X


def np_fundamental(K1, K2, R, t) -> np.ndarray:
    """Independent float64 reference ``F = K2⁻ᵀ [t]ₓ R K1⁻¹``, max-abs normalized."""
    return maxabs(fundamental_from_pose(K1, K2, R, t))


def same_up_to_scale(A: np.ndarray, B: np.ndarray) -> float:
    """Distance between two matrices up to scale and sign (0 when equal up to ±scale)."""
    a = np.asarray(A, np.float64).ravel()
    b = np.asarray(B, np.float64).ravel()
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    return float(min(np.linalg.norm(a - b), np.linalg.norm(a + b)))
