"""KITTI odometry readers (Geiger et al., CVPR 2012) for the files exactly as KITTI ships them.

Layout under ``root`` (``data_odometry_gray`` + ``data_odometry_calib`` + ``data_odometry_poses``)::

    sequences/NN/image_0/<6 digits>.png   rectified left grey images (image_1: right grey;
                                          image_2 / image_3: colour, from data_odometry_color)
    sequences/NN/calib.txt                P0: … P3: (12 numbers each, 3×4 row-major), Tr: (12)
    sequences/NN/times.txt                one time (s) per frame
    poses/NN.txt                          one 3×4 row-major pose per frame (12 numbers a line)

``Pc`` projects points of the (rectified) camera-0 frame into camera ``c``: ``Pc = K [I | b_c]``
with ``K = Pc[:, :3]``, ``b_c = K⁻¹ Pc[:, 3]``, so ``X_cam_c = X_cam0 + b_c``; for the right grey
camera ``b_1 = (P1[0,3]/P1[0,0], 0, 0) = (−b, 0, 0)`` with the baseline ``b = −P1[0,3]/P1[0,0]``
(0.537 m). The pose of frame ``k`` maps camera-0 coordinates of frame ``k`` to the world (the
camera-0 frame of frame 0): ``X_w = T_k X_cam0(k)``.

Three kinds of pairs (image 1 in camera ``a`` at frame ``i``, image 2 in camera ``c`` at frame
``j``), all with ``X_cam2 = R X_cam1 + t`` and ``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` (H&Z eq. 9.12, unit
Frobenius norm, ``x2ᵀ F x1 = 0`` in pixels):

* **temporal**: one camera, frames ``k → k + gap``;
* **cross**: left camera at ``k`` → right camera at ``k + gap`` (``t = t_temporal − (b, 0, 0)``
  for the grey pair);
* **stereo**: left → right at the same frame (``R = I``, ``t = b_right − b_left = (−b, 0, 0)``
  from the calibration alone).

With ``T = T_j⁻¹ T_i`` (camera 0, frame i → frame j): ``R = T[:3, :3]`` and
``t = T[:3, 3] − R b_a + b_c``.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from fmat_jax.data.manifest import PairRecord
from fmat_jax.data.npgeom import fundamental_from_pose_np

__all__ = [
    "MODES",
    "read_odometry_calib",
    "read_poses",
    "read_times",
    "camera_from_projection",
    "sequence_name",
    "sequence_dir",
    "relative_pose",
    "rotation_angle_deg",
    "kitti_odometry_pairs",
]

log = logging.getLogger(__name__)

MODES = ("temporal", "cross", "stereo")
_CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")


def _numbers(text: str, where: str, field: str, count: int | None = None) -> list[float]:
    vals = text.split()
    if count is not None and len(vals) != count:
        raise ValueError(f"{where}: field '{field}': expected {count} numbers, got {len(vals)}")
    out = []
    for i, v in enumerate(vals):
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"{where}: field '{field}' value {i + 1}: expected a number, got {v!r}") from None
        if not math.isfinite(x):
            raise ValueError(f"{where}: field '{field}' value {i + 1}: expected a finite number, got {v!r}")
        out.append(x)
    return out


def read_odometry_calib(path: str | os.PathLike[str], require: Sequence[str] = ("P0", "P1")) -> dict[str, np.ndarray]:
    """Read a KITTI odometry ``calib.txt`` (``P0: …`` to ``P3: …``, ``Tr: …``, 12 numbers each).

    Args:
      path: the file.
      require: keys that must be present (``P0`` and ``P1`` by default).
    Returns:
      every ``KEY`` of the file as a ``(3, 4)`` float64 array (row-major).
    Raises:
      FileNotFoundError: no such file.
      ValueError: naming the file, line and field: a line without ``:``, a value that is not
        12 finite numbers, a repeated key, or a required key missing.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI odometry calibration file not found: {path}")
    out: dict[str, np.ndarray] = {}
    with path.open("r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            line = line.strip()
            if not line:
                continue
            where = f"{path} line {lineno}"
            if ":" not in line:
                raise ValueError(f"{where}: expected 'KEY: 12 numbers' (KEY among {list(_CALIB_KEYS)}), got {line!r}")
            key, value = (s.strip() for s in line.split(":", 1))
            if key in out:
                raise ValueError(f"{where}: field '{key}': repeated key")
            out[key] = np.array(_numbers(value, where, key, 12), np.float64).reshape(3, 4)
    missing = [k for k in require if k not in out]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}; found {sorted(out)}")
    return out


def read_poses(path: str | os.PathLike[str], *, orthonormal_tol: float = 1e-3) -> np.ndarray:
    """Camera-0-to-world poses ``(n, 4, 4)`` from ``poses/NN.txt`` (12 numbers a line, ``[R | t]``).

    Raises:
      FileNotFoundError: no such file.
      ValueError: naming the file, line and field: not 12 finite numbers, a rotation part that
        is not orthonormal within ``orthonormal_tol`` (max-abs of ``RᵀR − I``), an empty file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI odometry poses file not found: {path}")
    poses = []
    with path.open("r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{path} line {lineno}"
            T = np.eye(4)
            T[:3] = np.array(_numbers(line, where, "pose", 12)).reshape(3, 4)
            err = float(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max())
            if err > orthonormal_tol:
                raise ValueError(
                    f"{where}: field 'pose': rotation part not orthonormal "
                    f"(max |RᵀR − I| = {err:.3g} > {orthonormal_tol})"
                )
            poses.append(T)
    if not poses:
        raise ValueError(f"{path}: no poses")
    return np.stack(poses)


def read_times(path: str | os.PathLike[str]) -> np.ndarray:
    """Frame times ``(n,)`` (s) from ``times.txt`` (one number a line, non-decreasing)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI odometry times file not found: {path}")
    times = []
    with path.open("r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{path} line {lineno}"
            (t,) = _numbers(line, where, "time", 1)
            if times and t < times[-1]:
                raise ValueError(f"{where}: field 'time': expected non-decreasing times, got {t!r} after {times[-1]!r}")
            times.append(t)
    if not times:
        raise ValueError(f"{path}: no times")
    return np.array(times, np.float64)


def camera_from_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), b (3,))`` of a rectified camera: ``P = K [I | b]``, ``X_cam = X_cam0 + b``."""
    P = np.asarray(P, np.float64).reshape(3, 4)
    K = P[:, :3].copy()
    return K, np.linalg.solve(K, P[:, 3])


def sequence_name(sequence: int | str) -> str:
    """``"NN"`` for a sequence number (``1``, ``"1"``, ``"01"`` → ``"01"``); other strings as given."""
    if isinstance(sequence, (int, np.integer)) or (isinstance(sequence, str) and sequence.isdigit()):
        return f"{int(sequence):02d}"
    return str(sequence)


def sequence_dir(root: str | os.PathLike[str], sequence: int | str) -> Path:
    """``<root>/sequences/NN``."""
    return Path(root) / "sequences" / sequence_name(sequence)


def relative_pose(T_i: np.ndarray, T_j: np.ndarray, b_a: np.ndarray, b_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``X_cam_c(j) = R X_cam_a(i) + t`` from camera-0 poses ``T_i``, ``T_j`` (4, 4)
    and camera offsets ``b_a``, ``b_c`` (3,) of :func:`camera_from_projection`."""
    T = np.linalg.solve(T_j, T_i)
    R = T[:3, :3]
    return R.copy(), T[:3, 3] - R @ np.asarray(b_a, np.float64) + np.asarray(b_c, np.float64)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of ``R`` (3, 3) in degrees, ``arccos((tr R − 1) / 2)``."""
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def pose_in_range(base: float, rot: float, min_baseline: float, max_baseline: float | None,
                  min_rotation_deg: float, max_rotation_deg: float | None) -> bool:
    """Whether a relative pose of baseline ``base`` = ``|t|`` and rotation ``rot`` (degrees,
    :func:`rotation_angle_deg`) passes the loaders' filters (``None``: no upper limit)."""
    return not (base < min_baseline or (max_baseline is not None and base > max_baseline)
                or rot < min_rotation_deg or (max_rotation_deg is not None and rot > max_rotation_deg))


def _image_files(folder: Path) -> dict[int, Path]:
    pat = re.compile(r"^(\d{6})\.png$")
    out = {}
    if folder.is_dir():
        for p in folder.iterdir():
            m = pat.match(p.name)
            if m:
                out[int(m.group(1))] = p
    return out


def _candidates(modes: tuple[str, ...], starts: list[int], gaps: tuple[int, ...], n: int, cam: int,
                cams: tuple[int, int]):
    """``(mode, frame1, frame2, gap, cam1, cam2)`` of every candidate pair, in the order (mode, frame, gap)."""
    for mode in modes:
        if mode == "stereo":
            for k in starts:
                yield mode, k, k, 0, cams[0], cams[1]
        else:
            c1, c2 = (cam, cam) if mode == "temporal" else cams
            for k in starts:
                for g in gaps:
                    if k + g < n:
                        yield mode, k, k + g, g, c1, c2


def kitti_odometry_pairs(
    root: str | os.PathLike[str],
    sequence: int | str,
    modes: Sequence[str] = ("temporal",),
    gaps: Sequence[int] = (1,),
    cam: int = 0,
    cams: tuple[int, int] = (0, 1),
    frames: Iterable[int] | None = None,
    min_baseline: float = 0.015,
    max_baseline: float | None = None,
    min_rotation_deg: float = 0.0,
    max_rotation_deg: float | None = None,
) -> list[PairRecord]:
    """Pairs of one KITTI odometry sequence (see the module docstring for the geometry).

    Args:
      root: the odometry root (holding ``sequences/`` and ``poses/``).
      sequence: e.g. ``1`` or ``"01"``.
      modes: any of ``"temporal"`` (camera ``cam``, frames k → k + gap), ``"cross"``
        (``cams[0]`` at k → ``cams[1]`` at k + gap) and ``"stereo"`` (``cams[0]`` → ``cams[1]``
        at k).
      gaps: frame gaps (≥ 1) of temporal and cross pairs.
      cam: camera of temporal pairs (0, 1 grey; 2, 3 colour).
      cams: (left, right) cameras of cross and stereo pairs.
      frames: first frames k to use (default: every frame with a pose).
      min_baseline, max_baseline: keep pairs with ``min ≤ |t| ≤ max`` (m; ``None``: no upper
        limit). A pair with nearly no camera motion has no defined F.
      min_rotation_deg, max_rotation_deg: keep pairs whose rotation angle lies in this range.
    Returns:
      records in the order (mode, frame, gap) with F (unit Frobenius norm), ``K1``, ``K2``,
      ``R``, ``t``; ``extra`` holds source, mode, sequence, frame, frame2, cam1, cam2, gap,
      time1, time2 (s, from times.txt), baseline_m (``|t|``) and rot_deg. Pairs whose images
      are missing are skipped; pairs left out by the filters are counted in a log line.
    Raises:
      FileNotFoundError: calib.txt, times.txt, poses/NN.txt or every image of a camera missing.
      ValueError: an unknown mode, a gap < 1, malformed files (naming file, line and field),
        times.txt and the poses file of different lengths.
    """
    modes = tuple(modes)
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"modes: expected a non-empty subset of {list(MODES)}, got {list(modes)}")
    gaps = tuple(int(g) for g in gaps)
    if any(g < 1 for g in gaps) or (not gaps and set(modes) - {"stereo"}):
        raise ValueError(f"gaps: expected frame gaps >= 1, got {list(gaps)}")
    name = sequence_name(sequence)
    sdir = sequence_dir(root, name)
    used = sorted({cam} if modes == ("temporal",) else set(cams) | ({cam} if "temporal" in modes else set()))
    calib_path = sdir / "calib.txt"
    calib = read_odometry_calib(calib_path, require=[f"P{c}" for c in used])
    poses_path = Path(root) / "poses" / f"{name}.txt"
    poses = read_poses(poses_path)
    times_path = sdir / "times.txt"
    times = read_times(times_path)
    if len(times) != len(poses):
        raise ValueError(f"{times_path} has {len(times)} times but {poses_path} has {len(poses)} poses; expected equal")
    cameras = {c: camera_from_projection(calib[f"P{c}"]) for c in used}
    files = {}
    for c in used:
        files[c] = _image_files(sdir / f"image_{c}")
        if not files[c]:
            raise FileNotFoundError(f"{sdir}: no images (%06d.png) in image_{c}")
    n = len(poses)
    starts = list(range(n)) if frames is None else [int(k) for k in frames]
    bad_frames = [k for k in starts if not 0 <= k < n]
    if bad_frames:
        raise ValueError(f"frames: expected frame numbers in 0..{n - 1} (poses in {poses_path}), got {bad_frames[:10]}")

    out: list[PairRecord] = []
    dropped = 0
    for mode, i, j, g, c1, c2 in _candidates(modes, starts, gaps, n, cam, cams):
        if i not in files[c1] or j not in files[c2]:
            continue
        (K1, b1), (K2, b2) = cameras[c1], cameras[c2]
        if i == j:  # stereo: the calibration alone, exactly
            R, t = np.eye(3), b2 - b1
        else:
            R, t = relative_pose(poses[i], poses[j], b1, b2)
        base, rot = float(np.linalg.norm(t)), rotation_angle_deg(R)
        if not pose_in_range(base, rot, min_baseline, max_baseline, min_rotation_deg, max_rotation_deg):
            dropped += 1
            continue
        out.append(
            PairRecord(
                image1=files[c1][i].resolve(),
                image2=files[c2][j].resolve(),
                F=fundamental_from_pose_np(K1, K2, R, t, normalize="frobenius"),
                K1=K1,
                K2=K2,
                R=R,
                t=t,
                extra={"source": "kitti_odometry", "mode": mode, "sequence": name, "frame": int(i), "frame2": int(j),
                       "cam1": int(c1), "cam2": int(c2), "gap": int(g), "time1": float(times[i]),
                       "time2": float(times[j]), "baseline_m": base, "rot_deg": rot},
            )
        )
    if dropped:
        log.info("kitti_odometry %s: left out %d of %d pairs outside |t| in [%g, %s] m, rotation in [%g, %s] deg",
                 name, dropped, dropped + len(out), min_baseline, max_baseline, min_rotation_deg, max_rotation_deg)
    return out
