"""TUM RGB-D readers (Sturm et al., IROS 2012) for the files exactly as TUM ships them.

Layout of one sequence folder (e.g. ``rgbd_dataset_freiburg1_desk``)::

    rgb.txt           '#' comment lines, then 'timestamp filename' (filename: rgb/<timestamp>.png)
    rgb/<timestamp>.png
    groundtruth.txt   '#' comment lines, then 'timestamp tx ty tz qx qy qz qw': the pose of the
                      colour camera's optical frame in the world (camera-to-world, X_w = R(q) X_cam + t)

The ground truth (motion capture, about 100 Hz) is interpolated at each image time: linearly for
the position, by SLERP along the shorter arc for the orientation (``q`` and ``−q`` are the same
rotation, and a file may hold either sign). Images before the first or after the last GT sample,
or between two GT samples further apart than ``max_gt_gap`` seconds, have no pose and are dropped
(logged).

Intrinsics are TUM's published ones for the colour camera of each Kinect (``TUM_CAMERAS``,
distortion in OpenCV's order ``k1 k2 p1 p2 k3``); the camera is read from the folder name
``rgbd_dataset_freiburgN_…`` or given explicitly. **Images of a camera with lens distortion
(freiburg1, freiburg2) are undistorted** (``cv2.undistort`` with the same K as the new camera
matrix) and written once, as lossless PNG with atomic writes, to a cache folder; the records point
at those undistorted images, so ``x2ᵀ F x1 = 0`` holds for their pixels with
``F = K⁻ᵀ [t]ₓ R K⁻¹``. freiburg3 images are used as they are.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from fmat_jax.data.kitti_odometry import pose_in_range, rotation_angle_deg
from fmat_jax.data.manifest import PairRecord
from fmat_jax.data.npgeom import fundamental_from_pose_np
from fmat_jax.io import atomic_write_bytes

__all__ = [
    "TUM_CAMERAS",
    "tum_camera",
    "infer_camera",
    "read_rgb_list",
    "read_groundtruth",
    "quaternion_to_rotation",
    "slerp",
    "interpolate_poses",
    "undistort_image",
    "tum_rgbd_pairs",
]

log = logging.getLogger(__name__)

#: published colour-camera calibrations: (fx, fy, cx, cy), distortion (k1, k2, p1, p2, k3)
TUM_CAMERAS: dict[str, tuple[tuple[float, float, float, float], tuple[float, float, float, float, float]]] = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}

_GT_FIELDS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def _camera_key(name: str) -> str:
    key = re.sub(r"^fr(\d)$", r"freiburg\1", str(name))
    if key not in TUM_CAMERAS:
        raise ValueError(f"camera: expected one of {list(TUM_CAMERAS)} (or 'fr1' ...), got {name!r}")
    return key


def tum_camera(name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), dist (5,))`` of ``"freiburg1"`` / ``"freiburg2"`` / ``"freiburg3"`` (or ``"fr1"`` …)."""
    (fx, fy, cx, cy), d = TUM_CAMERAS[_camera_key(name)]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.array(d, np.float64)


def infer_camera(sequence_dir: str | os.PathLike[str]) -> str:
    """``"freiburgN"`` from a folder name ``rgbd_dataset_freiburgN_…`` (``ValueError`` otherwise)."""
    name = Path(sequence_dir).name
    m = re.search(r"(?:^|_)freiburg([123])(?:_|$)", name)
    if not m:
        raise ValueError(
            f"{sequence_dir}: cannot infer the camera from the folder name {name!r} (expected "
            f"'rgbd_dataset_freiburgN_...'); pass camera= one of {list(TUM_CAMERAS)}"
        )
    return f"freiburg{m.group(1)}"


def _data_lines(path: Path, what: str) -> Iterable[tuple[int, list[str]]]:
    if not path.is_file():
        raise FileNotFoundError(f"TUM {what} file not found: {path}")
    with path.open("r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            s = line.strip()
            if s and not s.startswith("#"):
                yield lineno, s.split()


def _float(value: str, where: str, field: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise ValueError(f"{where}: field '{field}': expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{where}: field '{field}': expected a finite number, got {value!r}")
    return x


def read_rgb_list(path: str | os.PathLike[str]) -> list[tuple[float, str, int]]:
    """``(timestamp, filename, line number)`` per image of ``rgb.txt``, in file order.

    Raises ``FileNotFoundError`` or ``ValueError`` naming the file, line and field (not two
    fields, a non-numeric timestamp, timestamps not increasing, no images).
    """
    path = Path(path)
    out: list[tuple[float, str, int]] = []
    for lineno, vals in _data_lines(path, "image list"):
        where = f"{path} line {lineno}"
        if len(vals) != 2:
            raise ValueError(f"{where}: expected 2 fields (timestamp filename), got {len(vals)}")
        t = _float(vals[0], where, "timestamp")
        if out and t <= out[-1][0]:
            raise ValueError(f"{where}: field 'timestamp': expected increasing timestamps, "
                             f"got {vals[0]} after {out[-1][0]!r}")
        out.append((t, vals[1], lineno))
    if not out:
        raise ValueError(f"{path}: no images listed")
    return out


def read_groundtruth(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(times (n,), positions (n, 3), quaternions (n, 4) as (qx, qy, qz, qw), unit norm)``.

    Raises ``FileNotFoundError`` or ``ValueError`` naming the file, line and field: not 8
    fields, a non-numeric value, timestamps not increasing, a quaternion whose norm is not 1
    within 1e-2 (it is normalized otherwise), fewer than two samples.
    """
    path = Path(path)
    rows = []
    for lineno, vals in _data_lines(path, "ground-truth"):
        where = f"{path} line {lineno}"
        if len(vals) != 8:
            raise ValueError(f"{where}: expected 8 fields ({' '.join(_GT_FIELDS)}), got {len(vals)}")
        row = [_float(v, where, f) for v, f in zip(vals, _GT_FIELDS)]
        if rows and row[0] <= rows[-1][0]:
            raise ValueError(f"{where}: field 'timestamp': expected increasing timestamps, "
                             f"got {vals[0]} after {rows[-1][0]!r}")
        qn = math.sqrt(sum(x * x for x in row[4:]))
        if abs(qn - 1.0) > 1e-2:
            raise ValueError(f"{where}: fields 'qx qy qz qw': expected a unit quaternion, got norm {qn:.6g}")
        rows.append(row)
    if len(rows) < 2:
        raise ValueError(f"{path}: expected at least 2 ground-truth samples, got {len(rows)}")
    a = np.array(rows, np.float64)
    q = a[:, 4:] / np.linalg.norm(a[:, 4:], axis=1, keepdims=True)
    return a[:, 0], a[:, 1:4], q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation of a unit quaternion ``(qx, qy, qz, qw)`` (Hamilton convention)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions at ``u ∈ [0, 1]`` along the shorter arc.

    ``q`` and ``−q`` are the same rotation; ``q1`` is flipped when ``q0 · q1 < 0`` so the
    result turns by the smaller angle. Returns a unit quaternion ``(4,)``.
    """
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    d = float(q0 @ q1)
    if d < 0.0:
        q1, d = -q1, -d
    if d > 1.0 - 1e-12:  # (nearly) equal: linear interpolation is exact to rounding
        q = (1.0 - u) * q0 + u * q1
    else:
        th = math.acos(d)
        q = (math.sin((1.0 - u) * th) * q0 + math.sin(u * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


def interpolate_poses(
    times: np.ndarray, positions: np.ndarray, quaternions: np.ndarray, query: Sequence[float], max_gap: float
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses at ``query`` times from GT samples.

    Args:
      times: ``(n,)`` increasing; positions ``(n, 3)``; quaternions ``(n, 4)`` ``(qx, qy, qz, qw)``.
      query: ``(m,)`` times.
      max_gap: a query between two samples further apart than this (s) gets no pose.
    Returns:
      ``poses (m, 4, 4)`` (identity where invalid) and ``valid (m,)`` bool: False outside
      ``[times[0], times[-1]]`` or across a gap > ``max_gap``. At a sample time the sample itself.
    """
    times = np.asarray(times, np.float64)
    query = np.asarray(query, np.float64).reshape(-1)
    poses = np.tile(np.eye(4), (len(query), 1, 1))
    valid = np.zeros(len(query), bool)
    for i, tq in enumerate(query):
        if not times[0] <= tq <= times[-1]:
            continue
        b = int(np.searchsorted(times, tq, side="left"))  # times[b - 1] < tq <= times[b]
        if times[b] == tq:
            a, u = b, 0.0
        else:
            a = b - 1
            if times[b] - times[a] > max_gap:
                continue
            u = (tq - times[a]) / (times[b] - times[a])
        poses[i, :3, 3] = (1.0 - u) * positions[a] + u * positions[b]
        poses[i, :3, :3] = quaternion_to_rotation(slerp(quaternions[a], quaternions[b], u))
        valid[i] = True
    return poses, valid


def undistort_image(src: str | os.PathLike[str], dst: str | os.PathLike[str], K: np.ndarray, dist: np.ndarray) -> Path:
    """Write ``cv2.undistort(src, K, dist, newCameraMatrix=K)`` to ``dst`` (PNG, atomic) unless it exists."""
    import cv2

    dst = Path(dst)
    if dst.is_file():
        return dst
    img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{src}: cannot read the image")
    K = np.asarray(K, np.float64)
    out = cv2.undistort(img, K, np.asarray(dist, np.float64), None, K)
    ok, buf = cv2.imencode(".png", out)
    if not ok:
        raise ValueError(f"{dst}: PNG encoding failed")
    atomic_write_bytes(dst, buf.tobytes())
    return dst


def _calib_tag(K: np.ndarray, dist: np.ndarray) -> str:
    data = np.concatenate([np.asarray(K, np.float64).ravel(), np.asarray(dist, np.float64).ravel()]).tobytes()
    return hashlib.sha1(data).hexdigest()[:10]


def tum_rgbd_pairs(
    sequence_dir: str | os.PathLike[str],
    cache_dir: str | os.PathLike[str] = "cache",
    camera: str | None = None,
    gaps: Sequence[int] = (1,),
    frames: Iterable[int] | None = None,
    max_gt_gap: float = 0.05,
    min_baseline: float = 0.015,
    max_baseline: float | None = None,
    min_rotation_deg: float = 0.0,
    max_rotation_deg: float | None = None,
) -> list[PairRecord]:
    """Temporal pairs (image k → image k + gap of ``rgb.txt``) of one TUM RGB-D sequence.

    Args:
      sequence_dir: the sequence folder (holding ``rgb.txt``, ``groundtruth.txt``, ``rgb/``).
      cache_dir: undistorted images go to ``<cache_dir>/tum_undistorted/<sequence>/<calib hash>/``.
      camera: ``"freiburg1"`` … (default: from the folder name, :func:`infer_camera`).
      gaps: gaps (≥ 1) in ``rgb.txt`` order; a pair is formed only when both images have a pose.
      frames: first images k (0-based index in ``rgb.txt``; default: all).
      max_gt_gap: see :func:`interpolate_poses` (s).
      min_baseline, max_baseline: keep pairs with ``min ≤ |t| ≤ max`` (m; ``None``: no limit).
      min_rotation_deg, max_rotation_deg: keep pairs whose rotation angle lies in this range.
    Returns:
      records in (frame, gap) order, image paths pointing at the undistorted copies (or the
      originals for freiburg3), F (unit Frobenius norm), ``K1 = K2 = K``, ``R``, ``t``
      (``X_cam2 = R X_cam1 + t``); ``extra`` holds source, sequence, camera, frame, frame2, gap,
      time1, time2 (the timestamps), baseline_m, rot_deg, undistorted.
    Raises:
      FileNotFoundError: rgb.txt, groundtruth.txt or a listed image missing (naming the line).
      ValueError: malformed files (naming file, line and field), a gap < 1, an unknown camera.
    """
    seq = Path(sequence_dir)
    gaps = tuple(int(g) for g in gaps)
    if not gaps or any(g < 1 for g in gaps):
        raise ValueError(f"gaps: expected frame gaps >= 1, got {list(gaps)}")
    cam_name = _camera_key(camera) if camera else infer_camera(seq)
    K, dist = tum_camera(cam_name)
    rgb_path = seq / "rgb.txt"
    images = read_rgb_list(rgb_path)
    for _, fname, lineno in images:
        if not (seq / fname).is_file():
            raise FileNotFoundError(f"{rgb_path} line {lineno}: field 'filename': image not found: {seq / fname}")
    gt_times, gt_pos, gt_q = read_groundtruth(seq / "groundtruth.txt")
    poses, valid = interpolate_poses(gt_times, gt_pos, gt_q, [t for t, _, _ in images], max_gt_gap)
    if not valid.all():
        log.info("tum_rgbd %s: %d of %d images have no ground truth (outside %.3f..%.3f or GT gap > %g s); dropped",
                 seq.name, int((~valid).sum()), len(images), gt_times[0], gt_times[-1], max_gt_gap)
    n = len(images)
    starts = list(range(n)) if frames is None else [int(k) for k in frames]
    bad = [k for k in starts if not 0 <= k < n]
    if bad:
        raise ValueError(f"frames: expected indices in 0..{n - 1} (images of {rgb_path}), got {bad[:10]}")
    distorted = bool(np.any(dist != 0.0))
    out_dir = Path(cache_dir) / "tum_undistorted" / seq.name / _calib_tag(K, dist)

    def image(k: int) -> Path:
        src = seq / images[k][1]
        if not distorted:
            return src.resolve()
        return undistort_image(src, out_dir / (Path(images[k][1]).stem + ".png"), K, dist).resolve()

    out: list[PairRecord] = []
    dropped = 0
    for i in starts:
        for g in gaps:
            j = i + g
            if j >= n or not valid[i] or not valid[j]:
                continue
            T = np.linalg.solve(poses[j], poses[i])  # camera i -> camera j: X_j = T_wj⁻¹ T_wi X_i
            R, t = T[:3, :3].copy(), T[:3, 3].copy()
            base, rot = float(np.linalg.norm(t)), rotation_angle_deg(R)
            if not pose_in_range(base, rot, min_baseline, max_baseline, min_rotation_deg, max_rotation_deg):
                dropped += 1
                continue
            out.append(
                PairRecord(
                    image1=image(i),
                    image2=image(j),
                    F=fundamental_from_pose_np(K, K, R, t, normalize="frobenius"),
                    K1=K,
                    K2=K,
                    R=R,
                    t=t,
                    extra={"source": "tum_rgbd", "sequence": seq.name, "camera": cam_name, "frame": int(i),
                           "frame2": int(j), "gap": int(g), "time1": images[i][0], "time2": images[j][0],
                           "baseline_m": base, "rot_deg": rot, "undistorted": distorted},
                )
            )
    if dropped:
        log.info("tum_rgbd %s: left out %d of %d pairs outside |t| in [%g, %s] m, rotation in [%g, %s] deg",
                 seq.name, dropped, dropped + len(out), min_baseline, max_baseline, min_rotation_deg, max_rotation_deg)
    return out
