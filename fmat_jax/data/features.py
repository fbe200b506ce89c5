"""Image reading and SIFT ratio-test matching (OpenCV), shared by the baselines and the GT builder.

Matching follows Lowe (IJCV 2004, §7.1): each descriptor of image 1 is matched to its two
nearest neighbours in image 2 (brute force, L2), and kept when
``d_best < ratio · d_second``. Output points are OpenCV keypoint positions, i.e. pixel
coordinates with the origin at the centre of the top-left pixel (the project convention).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "read_gray",
    "to_uint8_gray",
    "to_float_gray",
    "resize_gray",
    "detect_sift",
    "match_descriptors",
    "sift_matches",
]


def read_gray(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as a grayscale ``(H, W)`` array in its stored bit depth (uint8 or uint16).

    Uses ``cv2.IMREAD_UNCHANGED`` and converts colour (BGR / BGRA) to gray with OpenCV's
    weights. Raises ``FileNotFoundError`` (missing) or ``ValueError`` (unreadable / unsupported)
    naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode image: {path}")
    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: expected an 8- or 16-bit image, got dtype {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
        else:
            raise ValueError(f"{path}: expected 1, 3 or 4 channels, got {img.shape[2]}")
    if img.ndim != 2 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"{path}: expected a 2-D image, got shape {img.shape}")
    return img


def to_uint8_gray(img: np.ndarray, name: str = "img") -> np.ndarray:
    """Any supported image as ``(H, W)`` uint8 gray.

    Accepts uint8 / uint16 (scaled by 255/65535) or float in ``[0, 1]``, gray ``(H, W)``,
    ``(H, W, 1)`` or colour ``(H, W, 3)`` (BGR, OpenCV's order) / ``(H, W, 4)``.
    """
    img = np.asarray(img)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] in (3, 4):
            pass
        else:
            raise ValueError(f"{name}: expected 1, 3 or 4 channels, got shape {img.shape}")
    elif img.ndim != 2:
        raise ValueError(f"{name}: expected (H, W) or (H, W, C), got shape {img.shape}")
    if img.dtype == np.uint8:
        out = img
    elif img.dtype == np.uint16:
        out = np.round(img.astype(np.float32) * (255.0 / 65535.0)).astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        if img.size and (np.nanmin(img) < -1e-6 or np.nanmax(img) > 1.0 + 1e-6):
            raise ValueError(
                f"{name}: float images must lie in [0, 1], got range [{np.nanmin(img)}, {np.nanmax(img)}]"
            )
        out = np.round(np.clip(np.nan_to_num(img.astype(np.float32)), 0.0, 1.0) * 255.0).astype(np.uint8)
    else:
        raise ValueError(f"{name}: expected uint8, uint16 or float in [0, 1], got dtype {img.dtype}")
    if out.ndim == 3:
        out = cv2.cvtColor(out, cv2.COLOR_BGR2GRAY if out.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return np.ascontiguousarray(out)


def to_float_gray(img: np.ndarray) -> np.ndarray:
    """A gray uint8 / uint16 image as float32 in ``[0, 1]`` (float input is passed through)."""
    if img.dtype == np.uint8:
        return img.astype(np.float32) / np.float32(255.0)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(65535.0)
    return img.astype(np.float32)


def resize_gray(img: np.ndarray, W: int, H: int) -> np.ndarray:
    """A gray image as the model sees it: float32 ``(H, W)`` in ``[0, 1]`` (:func:`to_float_gray`),
    resized with ``cv2.INTER_AREA`` when its size differs (the training pipeline's resize)."""
    f = to_float_gray(img)
    if f.shape != (H, W):
        f = cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(f, np.float32)


def detect_sift(img: np.ndarray, max_features: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors of one image.

    Args:
      img: see :func:`to_uint8_gray`.
      max_features: at most this many keypoints (OpenCV keeps the strongest).
    Returns:
      ``(xy (K, 2) float64, desc (K, 128) float32)``.
    """
    gray = to_uint8_gray(img)
    sift = cv2.SIFT_create(nfeatures=int(max_features))
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2), np.float64), np.zeros((0, 128), np.float32)
    xy = np.array([kp.pt for kp in kps], dtype=np.float64).reshape(-1, 2)
    return xy, np.asarray(desc, np.float32)


def match_descriptors(
    desc1: np.ndarray, desc2: np.ndarray, ratio: float = 0.8, mutual: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lowe ratio-test matching of two descriptor sets (``cv2.BFMatcher`` L2, ``knnMatch`` k=2).

    Args:
      desc1: ``(K1, D)``, desc2: ``(K2, D)`` float32.
      ratio: keep when ``d1 < ratio · d2`` (d1, d2: distances to the two nearest neighbours).
      mutual: also require that the image-1 descriptor is the nearest neighbour of its match.
    Returns:
      ``(idx1 (M,), idx2 (M,), ratio (M,))`` sorted by ratio ascending (ties by ``idx1``).
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))
    if len(desc1) == 0 or len(desc2) < 2:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_L2, crossCheck=False)
    knn = matcher.knnMatch(desc1, desc2, k=2)
    i1, i2, r = [], [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if n.distance <= 0.0:
            continue
        q = m.distance / n.distance
        if q < ratio:
            i1.append(m.queryIdx)
            i2.append(m.trainIdx)
            r.append(q)
    if not i1:
        return empty
    idx1 = np.asarray(i1, np.int64)
    idx2 = np.asarray(i2, np.int64)
    score = np.asarray(r, np.float64)
    if mutual:
        back = matcher.match(desc2, desc1)
        nn21 = np.full(len(desc2), -1, np.int64)
        for m in back:
            nn21[m.queryIdx] = m.trainIdx
        keep = nn21[idx2] == idx1
        idx1, idx2, score = idx1[keep], idx2[keep], score[keep]
    order = np.lexsort((idx1, score))
    return idx1[order], idx2[order], score[order]


def sift_matches(
    img1: np.ndarray,
    img2: np.ndarray,
    ratio: float = 0.8,
    max_features: int = 4000,
    mutual: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SIFT + Lowe ratio test between two images; deterministic.

    Args:
      img1, img2: uint8 / uint16 / float-in-[0, 1] images, gray or colour (see
        :func:`to_uint8_gray`); they may differ in size.
      ratio: Lowe's ratio threshold (0.8, as in the paper's protocol).
      max_features: SIFT keypoints kept per image.
      mutual: additionally require mutual nearest neighbours.
    Returns:
      ``(pts1 (M, 2) float64, pts2 (M, 2) float64, score (M,) float64)``: pixel positions in
      each image and the distance ratio, best (smallest ratio) first.
    """
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio: expected a value in (0, 1], got {ratio}")
    xy1, d1 = detect_sift(img1, max_features)
    xy2, d2 = detect_sift(img2, max_features)
    i1, i2, score = match_descriptors(d1, d2, ratio=ratio, mutual=mutual)
    return xy1[i1].reshape(-1, 2), xy2[i2].reshape(-1, 2), score
