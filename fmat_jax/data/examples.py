"""One pair → a fixed-shape training example (decoding, resizing, augmentation, padding).

A training example is the dict of ``docs/ARCHITECTURE.md`` ("A training example"):

=================================================  ===========================================
``image1``, ``image2`` (H, W) float32 in [0, 1]     grayscale, resized with ``cv2.INTER_AREA``
``F`` (3, 3) float32                                F_gt in model-input pixels, max-abs normalized
``points1``, ``points2`` (P, 2), ``points_mask``    GT correspondences (model-input pixels), padded
``query1``, ``query2`` (Q, 2), ``query_visible``,   matcher targets (zero masks when the source has
``query_mask``, ``query_known`` (Q,)                none); ``query_known`` 0 marks a query whose
                                                    target is unknown (sparse real-data targets)
``sift1``, ``sift2`` (M, 2), ``sift_mask`` (M,)     SIFT ratio-test matches (only with ``sift_matches``)
``K1``, ``K2``, ``R`` (3, 3), ``t`` (3,),           intrinsics rescaled to the model input;
``has_pose`` ()                                     identity / zeros and ``has_pose = 0`` when unknown
``size1``, ``size2`` (2,) float32                   original (W, H) of each image
``index`` () int32                                  position of the pair in its split
=================================================  ===========================================

Resizing maps pixels by ``x' = S x`` with ``S = resize_matrix((W, H), (W', H'))`` (pixel
centres, as ``cv2.resize``), so ``F' = S2⁻ᵀ F S1⁻¹``, ``K' = S K`` and points map by ``S``
(float64 NumPy twins of ``geometry.resize_matrix`` / ``geometry.rescale_fundamental``).

:class:`ExampleCache` keeps prepared pairs (:func:`prepare_pair`) for
:class:`fmat_jax.data.batching.BatchIterator`.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from fmat_jax.data.features import read_gray, resize_gray, to_uint8_gray
from fmat_jax.data.features import sift_matches as _sift_matches
from fmat_jax.data.manifest import PairRecord, load_matches
from fmat_jax.data.npgeom import normalize_maxabs_np, rescale_fundamental_np, resize_matrix_np, transform_points_np

__all__ = [
    "check_image_size",
    "prepare_pair",
    "finalize_example",
    "roll_camera2",
    "roll_image",
    "photometric_jitter",
    "load_example",
    "load_native",
    "ExampleCache",
]


def check_image_size(image_size: Sequence[int]) -> tuple[int, int]:
    """``(H, W)`` as two ints, or ValueError naming what was expected and found."""
    try:
        H, W = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size: expected (H, W) of two positive ints, got {image_size!r}") from None
    if H < 1 or W < 1:
        raise ValueError(f"image_size: expected (H, W) of two positive ints, got {image_size!r}")
    return H, W


def _size_wh(img: np.ndarray) -> tuple[int, int]:
    return int(img.shape[1]), int(img.shape[0])


def prepare_pair(
    record: PairRecord,
    image_size: Sequence[int],
    *,
    sift_matches: bool = False,
    sift_resolution: str = "native",
    sift_ratio: float = 0.8,
    require_same_size: bool = False,
) -> dict[str, Any]:
    """Decode, resize and rescale one pair: the deterministic, cacheable part of an example.

    Args:
      record: the pair.
      image_size: model input ``(H, W)``.
      sift_matches: also compute SIFT ratio-test matches (all of them, best first).
      sift_resolution: ``"native"`` (detect on the stored images, then map to the input frame)
        or ``"input"`` (detect on the resized images).
      sift_ratio: Lowe ratio for those matches.
      require_same_size: raise ``ValueError`` when the two images differ in size.
    Returns:
      a dict of float32 images, float64 geometry and the full (unpadded) point arrays in
      model-input pixels, for :func:`finalize_example`.
    """
    H, W = check_image_size(image_size)
    raw1, raw2 = read_gray(record.image1), read_gray(record.image2)
    size1, size2 = _size_wh(raw1), _size_wh(raw2)
    if require_same_size and size1 != size2:
        raise ValueError(
            f"images of different sizes (W, H): {record.image1} is {size1}, {record.image2} is {size2}; "
            "expected equal (require_same_size=True)"
        )
    S1 = resize_matrix_np(size1, (W, H))
    S2 = resize_matrix_np(size2, (W, H))
    F = normalize_maxabs_np(rescale_fundamental_np(record.F, S1, S2))
    out: dict[str, Any] = {
        "image1": resize_gray(raw1, W, H),
        "image2": resize_gray(raw2, W, H),
        "F": F,
        "size1": np.array(size1, np.float32),
        "size2": np.array(size2, np.float32),
        "has_pose": record.has_pose,
        "K1": S1 @ record.K1 if record.K1 is not None else None,
        "K2": S2 @ record.K2 if record.K2 is not None else None,
        "R": record.R,
        "t": record.t,
    }
    empty = np.zeros((0, 2), np.float64)
    out["points1"], out["points2"] = empty, empty
    out["query1"], out["query2"], out["query_visible"] = empty, empty, np.zeros(0, np.float64)
    if record.matches is not None:
        m = load_matches(record)
        out["points1"] = transform_points_np(S1, m["points1"])
        out["points2"] = transform_points_np(S2, m["points2"])
        if "query1" in m:
            out["query1"] = transform_points_np(S1, m["query1"])
            out["query2"] = transform_points_np(S2, m["query2"])
            out["query_visible"] = np.asarray(m["query_visible"], np.float64).reshape(-1)
            out["query_sparse"] = bool(m.get("query_sparse", False))
    if sift_matches:
        if sift_resolution == "native":
            p1, p2, _ = _sift_matches(to_uint8_gray(raw1), to_uint8_gray(raw2), ratio=sift_ratio)
            out["sift1"], out["sift2"] = transform_points_np(S1, p1), transform_points_np(S2, p2)
        elif sift_resolution == "input":
            p1, p2, _ = _sift_matches(out["image1"], out["image2"], ratio=sift_ratio)
            out["sift1"], out["sift2"] = p1, p2
        else:
            raise ValueError(f"sift_resolution: expected 'native' or 'input', got {sift_resolution!r}")
    return out


def _roll_rotation(angle_deg: float) -> np.ndarray:
    """``Rz``: the rotation by ``angle_deg`` about the z axis (positive: clockwise as an image is shown)."""
    a = np.deg2rad(float(angle_deg))
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def roll_image(img: np.ndarray, angle_deg: float, K: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(rolled, H)``: a 2-D image as seen by its camera rolled by ``angle_deg`` about the optical axis.

    ``H = K Rz K⁻¹`` (H&Z §8.4.2, a camera rotating about its centre) maps the image's pixels to the
    rolled image's (``x' = H x``); with ``K`` None, the rotation about the image centre (a camera with
    square pixels and a centred principal point). Bilinear, zeros outside, the same size and dtype.
    0 returns the image itself and the identity.

    Args:
      img: ``(H, W)``.
      angle_deg: the roll (positive: clockwise as the image is shown, x to the right, y down).
      K: ``(3, 3)`` intrinsics of the image's camera, or None.
    """
    if float(angle_deg) == 0.0:
        return img, np.eye(3)
    h, w = img.shape[:2]
    if K is None:
        K = np.array([[1.0, 0.0, (w - 1) / 2.0], [0.0, 1.0, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    K = np.asarray(K, np.float64)
    H = K @ _roll_rotation(angle_deg) @ np.linalg.inv(K)
    out = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, H


def roll_camera2(prepared: Mapping[str, Any], angle_deg: float) -> dict[str, Any]:
    """The same pair with camera 2 rolled by ``angle_deg`` about its optical axis: an exact new pair.

    A rotation ``Rz`` of camera 2 about its own z axis moves its pixels by the homography
    ``H = K2 Rz K2⁻¹`` (H&Z §8.4.2, a camera rotating about its centre), so ``x2' = H x2``,
    ``F' = H⁻ᵀ F`` (then max-abs normalized), ``R' = Rz R``, ``t' = Rz t`` and ``K2`` is unchanged.
    With ``K2`` unknown, ``H`` is the rotation about the image centre (the roll of a camera with
    square pixels and a centred principal point) and only F and the points are updated. Image 2 is
    warped by :func:`roll_image` (bilinear, zeros outside; it stays ``(H, W)``); GT points and SIFT
    matches whose image-2 point leaves the image are dropped, and dense queries leaving it become
    invisible. Image 1 is untouched.

    Args:
      prepared: a :func:`prepare_pair` result (model-input pixels).
      angle_deg: the roll (positive: clockwise as the image is shown, x to the right, y down).
    Returns:
      a new dict of the same keys (the input is not modified).
    """
    out = dict(prepared)
    if float(angle_deg) == 0.0:
        return out
    Hh, Ww = prepared["image2"].shape[:2]
    K2 = prepared.get("K2")
    out["image2"], Hm = roll_image(prepared["image2"], angle_deg, K2)
    out["F"] = normalize_maxabs_np(np.linalg.inv(Hm).T @ np.asarray(prepared["F"], np.float64))
    if K2 is not None and prepared.get("R") is not None and prepared.get("t") is not None:
        Rz = _roll_rotation(angle_deg)
        out["R"] = Rz @ np.asarray(prepared["R"], np.float64)
        out["t"] = Rz @ np.asarray(prepared["t"], np.float64).reshape(3)

    def inside(p):
        return (p[:, 0] >= -0.5) & (p[:, 0] < Ww - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] < Hh - 0.5)

    for a1, a2 in (("points1", "points2"), ("sift1", "sift2")):
        if a2 in prepared:
            p2 = transform_points_np(Hm, prepared[a2]) if len(prepared[a2]) else prepared[a2]
            keep = inside(p2) if len(p2) else np.zeros(0, bool)
            out[a1], out[a2] = prepared[a1][keep], p2[keep]
    if len(prepared["query2"]):
        q2 = transform_points_np(Hm, prepared["query2"])
        out["query2"] = q2
        out["query_visible"] = prepared["query_visible"] * inside(q2)
    return out


def photometric_jitter(image: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A real camera's photometric variation applied to one float32 ``(H, W)`` image in [0, 1].

    Gamma ``exp(±0.3 s)``, contrast about the mean ``exp(±0.3 s)``, brightness ``±0.08 s``, with
    probability ``0.3 s`` a Gaussian blur of sigma 0.3–1.2 px (defocus, motion), and Gaussian noise
    of sigma up to ``0.02 s`` (sensor noise); all drawn from ``rng``, ``s = strength`` in [0, 1].
    Geometry is untouched, so F and every point target stay exact. Returns a new array.
    """
    s = float(strength)
    if not (np.isfinite(s) and 0.0 <= s <= 1.0):
        raise ValueError(f"strength (data.augment_photometric): expected a value in [0, 1], got {strength}")
    img = np.clip(np.asarray(image, np.float32), 0.0, 1.0)
    if s == 0.0:
        return img.copy()
    gamma, contrast = np.exp(rng.uniform(-0.3, 0.3, 2) * s)
    brightness = rng.uniform(-0.08, 0.08) * s
    out = img ** np.float32(gamma)
    mean = float(out.mean())
    out = (out - mean) * np.float32(contrast) + mean + np.float32(brightness)
    if rng.uniform() < 0.3 * s:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.3, 1.2)))
    sigma = rng.uniform(0.0, 0.02 * s)
    out = out + rng.normal(0.0, sigma, out.shape).astype(np.float32)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _take(n: int, k: int, rng: np.random.Generator | None) -> np.ndarray:
    """Indices of ``min(n, k)`` items: the first ones, or a sorted random subset when ``rng``."""
    if rng is None or n <= k:
        return np.arange(min(n, k))
    return np.sort(rng.choice(n, size=k, replace=False))


def _pad_points(a: np.ndarray, b: np.ndarray, k: int, rng: np.random.Generator | None):
    idx = _take(len(a), k, rng)
    pa = np.zeros((k, 2), np.float32)
    pb = np.zeros((k, 2), np.float32)
    mask = np.zeros(k, np.float32)
    pa[: len(idx)] = a[idx]
    pb[: len(idx)] = b[idx]
    mask[: len(idx)] = 1.0
    return pa, pb, mask, idx


def _sparse_queries(prepared: Mapping[str, Any], num_query: int, fraction: float,
                    rng: np.random.Generator | None, index: int):
    """Queries of a pair with sparse targets: at most ``round(fraction Q)`` of the known targets,
    the rest points drawn uniformly in image 1 whose target is unknown (``known = 0``), so that the
    matcher and PointCN also see the textureless places they meet on a keypoint grid."""
    q1, q2, qmask, qidx = _pad_points(prepared["query1"], prepared["query2"],
                                      min(num_query, int(round(fraction * num_query))), rng)
    k = len(qidx)
    h, w = prepared["image1"].shape[:2]
    r = rng if rng is not None else np.random.default_rng([int(index), 7])
    fill = np.stack([r.uniform(0, w - 1, num_query - k), r.uniform(0, h - 1, num_query - k)], axis=1)
    query1 = np.concatenate([q1[:k], fill.astype(np.float32)])
    query2 = np.concatenate([q2[:k], np.zeros((num_query - k, 2), np.float32)])
    visible = np.zeros(num_query, np.float32)
    visible[:k] = prepared["query_visible"][qidx]
    known = np.zeros(num_query, np.float32)
    known[:k] = 1.0
    return query1, query2, visible, np.ones(num_query, np.float32), known


def finalize_example(
    prepared: Mapping[str, Any],
    num_points: int,
    num_query: int = 0,
    num_sift: int = 0,
    rng: np.random.Generator | None = None,
    index: int = 0,
    sparse_query_fraction: float = 0.5,
) -> dict[str, np.ndarray]:
    """Pad / sample a :func:`prepare_pair` result to fixed shapes (see the module table).

    Points and queries are subsampled with ``rng`` when there are more than asked for (a
    sorted random subset), else the first ones in stored order; SIFT matches are always the
    ``num_sift`` best. Padding is zeros with mask 0. ``sift*`` keys appear only when the
    prepared pair has SIFT matches. A pair with sparse matcher targets (``query_sparse``: the
    verified SIFT matches of a real pair, ``gt_matches``) fills all ``num_query`` queries: at most
    ``sparse_query_fraction`` of them known targets, the rest uniform points of image 1 with
    ``query_known = 0`` (their inlier label then comes from F_gt, ``losses.inlier_labels``).
    """
    ex: dict[str, np.ndarray] = {
        "image1": prepared["image1"],
        "image2": prepared["image2"],
        "F": prepared["F"].astype(np.float32),
    }
    ex["points1"], ex["points2"], ex["points_mask"], _ = _pad_points(
        prepared["points1"], prepared["points2"], int(num_points), rng
    )
    if prepared.get("query_sparse", False) and int(num_query) > 0:
        if not 0.0 <= float(sparse_query_fraction) <= 1.0:
            raise ValueError(f"sparse_query_fraction (data.sparse_query_fraction): expected a fraction in [0, 1], "
                             f"got {sparse_query_fraction}")
        q1, q2, qvis, qmask, qknown = _sparse_queries(prepared, int(num_query), float(sparse_query_fraction),
                                                      rng, index)
    else:
        q1, q2, qmask, qidx = _pad_points(prepared["query1"], prepared["query2"], int(num_query), rng)
        qvis = np.zeros(int(num_query), np.float32)
        qvis[: len(qidx)] = prepared["query_visible"][qidx]
        qknown = qmask.copy()
    ex.update(query1=q1, query2=q2, query_visible=qvis, query_mask=qmask, query_known=qknown)
    if "sift1" in prepared:
        ex["sift1"], ex["sift2"], ex["sift_mask"], _ = _pad_points(prepared["sift1"], prepared["sift2"],
                                                                   int(num_sift), None)
    eye = np.eye(3, dtype=np.float32)
    ex["K1"] = prepared["K1"].astype(np.float32) if prepared["K1"] is not None else eye.copy()
    ex["K2"] = prepared["K2"].astype(np.float32) if prepared["K2"] is not None else eye.copy()
    ex["R"] = prepared["R"].astype(np.float32) if prepared["R"] is not None else eye.copy()
    ex["t"] = prepared["t"].astype(np.float32) if prepared["t"] is not None else np.zeros(3, np.float32)
    ex["has_pose"] = np.float32(1.0 if prepared["has_pose"] else 0.0)
    ex["size1"] = prepared["size1"]
    ex["size2"] = prepared["size2"]
    ex["index"] = np.int32(index)
    return ex


def load_example(
    record: PairRecord,
    image_size: Sequence[int],
    num_points: int,
    num_query: int = 0,
    sift_matches: bool = False,
    num_sift: int = 0,
    rng: np.random.Generator | None = None,
    *,
    index: int = 0,
    require_same_size: bool = False,
    sift_resolution: str = "native",
) -> dict[str, np.ndarray]:
    """One training example (the table in the module docstring / ``ARCHITECTURE.md``).

    Args:
      record: the pair (``record.matches`` optional).
      image_size: ``(H, W)`` of the model input.
      num_points: P, GT correspondences kept (padded with mask 0).
      num_query: Q, dense query targets kept.
      sift_matches: add ``sift1``, ``sift2``, ``sift_mask`` with ``num_sift`` = M matches.
      rng: subsample points/queries at random; ``None`` keeps the first ones (deterministic).
      index: value of the ``index`` key.
      require_same_size: raise when the two images differ in size.
      sift_resolution: see :func:`prepare_pair`.
    """
    prepared = prepare_pair(
        record, image_size, sift_matches=sift_matches, sift_resolution=sift_resolution,
        require_same_size=require_same_size,
    )
    return finalize_example(prepared, num_points, num_query, num_sift, rng, index)


def load_native(record: PairRecord) -> dict[str, Any]:
    """A pair at native resolution, for evaluation.

    Returns:
      ``image1``, ``image2`` (H_i, W_i) uint8 gray; ``F`` (3, 3) float64 as stored;
      ``points1``, ``points2`` (N, 2) float64 GT correspondences ((0, 2) without a matches
      file); ``K1``, ``K2``, ``R``, ``t`` (float64 or ``None``); ``size1``, ``size2`` (W, H).
    """
    img1 = to_uint8_gray(read_gray(record.image1), str(record.image1))
    img2 = to_uint8_gray(read_gray(record.image2), str(record.image2))
    p1 = p2 = np.zeros((0, 2), np.float64)
    if record.matches is not None:
        m = load_matches(record)
        p1 = np.asarray(m["points1"], np.float64)
        p2 = np.asarray(m["points2"], np.float64)
    return {
        "image1": img1,
        "image2": img2,
        "F": record.F.copy(),
        "points1": p1,
        "points2": p2,
        "K1": record.K1,
        "K2": record.K2,
        "R": record.R,
        "t": record.t,
        "size1": _size_wh(img1),
        "size2": _size_wh(img2),
    }


def _nbytes(d: Mapping[str, Any]) -> int:
    return sum(v.nbytes for v in d.values() if isinstance(v, np.ndarray))


class ExampleCache:
    """Thread-safe LRU of prepared pairs (:func:`prepare_pair` results) bounded by array bytes.

    Keys name the pair and every setting its prepared arrays depend on, so one cache may be
    shared by several :class:`~fmat_jax.data.batching.BatchIterator` (e.g. the validation
    iterator made anew at every evaluation). A dataset larger than the bound cycles through an
    LRU without hits: size the bound to the split.

    Args:
      max_mb: bound in MiB.
    """

    def __init__(self, max_mb: float):
        self.max_bytes = int(max_mb * 2**20)
        self._d: collections.OrderedDict[Any, tuple[dict, int]] = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, key: Any):
        with self._lock:
            item = self._d.get(key)
            if item is None:
                self.misses += 1
                return None
            self._d.move_to_end(key)
            self.hits += 1
            return item[0]

    def put(self, key: Any, value: dict) -> None:
        size = _nbytes(value)
        if size > self.max_bytes:
            return
        with self._lock:
            if key in self._d:
                return
            self._d[key] = (value, size)
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, (_, s) = self._d.popitem(last=False)
                self._bytes -= s

    @property
    def nbytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._d)
