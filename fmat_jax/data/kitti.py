"""KITTI raw readers (Geiger et al., IJRR 2013) for the files exactly as KITTI ships them.

Layout under ``root``::

    <date>/calib_cam_to_cam.txt     calib_time, corner_dist, S/K/D/R/T/S_rect/R_rect/P_rect_xx
    <date>/calib_imu_to_velo.txt    R (9), T (3): X_velo = R X_imu + T
    <date>/calib_velo_to_cam.txt    R (9), T (3): X_cam00(unrectified) = R X_velo + T
    <date>/<date>_drive_<nnnn>_sync/image_0X/data/<10 digits>.png   rectified images
    <date>/<date>_drive_<nnnn>_sync/oxts/data/<10 digits>.txt       30 GPS/IMU fields

Rectified camera ``xx`` projects points of the rectified camera-00 frame with
``P_rect_xx = K_xx [I | b_xx]`` (``K_xx = P_rect_xx[:, :3]``, ``b_xx = K_xx⁻¹ P_rect_xx[:, 3]``;
for 00–03 ``b`` is essentially ``(P[0,3]/fx, 0, 0)``: camera xx's centre sits ``-P[0,3]/fx``
along x). Hence ``X_rect_xx = X_rect_00 + b_xx`` and ``X_rect_00 = R_rect_00 T_cam_velo X_velo``
(the devkit's / pykitti's chain).

Two kinds of pairs:

* **stereo** (frames of two cameras at the same instant): ``F = [e']ₓ P' P⁺`` with
  ``e' = P' C``, ``C`` the null vector of ``P`` (H&Z eq. 9.1). Every pair of one calibration
  date shares this F (for 00/01: ``±[[0,0,0],[0,0,1],[0,-1,0]]`` max-abs normalized).
* **temporal** (frames k and k+d of one camera, poses from oxts): ``F = K⁻ᵀ [t]ₓ R K⁻¹`` with
  the relative pose of the rectified camera between the two frames.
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
from fmat_jax.data.npgeom import fundamental_from_pose_np, fundamental_from_projections_np

__all__ = [
    "read_calib_file",
    "read_cam_to_cam",
    "read_rigid_transform",
    "read_imu_to_velo",
    "read_velo_to_cam",
    "stereo_fundamental",
    "rectified_camera",
    "unrectified_fundamental",
    "oxts_to_poses",
    "read_oxts",
    "T_cam_imu",
    "drive_dir",
    "kitti_stereo_pairs",
    "kitti_temporal_pairs",
]

log = logging.getLogger(__name__)

_EARTH_RADIUS = 6378137.0  # WGS84 equatorial radius (m), as in the KITTI devkit
_OXTS_FIELDS = 30

#: length of each cam_to_cam entry per camera, and the shape it is returned in
_CAM_FIELDS: dict[str, tuple[int, tuple[int, ...]]] = {
    "S": (2, (2,)),
    "K": (9, (3, 3)),
    "D": (5, (5,)),
    "R": (9, (3, 3)),
    "T": (3, (3,)),
    "S_rect": (2, (2,)),
    "R_rect": (9, (3, 3)),
    "P_rect": (12, (3, 4)),
}


def read_calib_file(path: str | os.PathLike[str]) -> dict[str, np.ndarray | str]:
    """Read a KITTI calibration text file (``KEY: v v v`` per line).

    Numeric values become float64 1-D arrays; a value that is not all numbers
    (``calib_time: 09-Jan-2012 14:00:51``) is kept as the stripped string. Blank lines are
    skipped. Raises ``FileNotFoundError`` or ``ValueError`` (a line without ``:``, with its
    number).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI calibration file not found: {path}")
    out: dict[str, np.ndarray | str] = {}
    with path.open("r", encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            line = line.strip()
            if not line:
                continue
            if ":" not in line:
                raise ValueError(f"{path} line {lineno}: expected 'KEY: values', got {line!r}")
            key, value = line.split(":", 1)
            key, value = key.strip(), value.strip()
            try:
                out[key] = np.array([float(v) for v in value.split()], dtype=np.float64)
            except ValueError:
                out[key] = value
    return out


def _numeric(calib: dict, key: str, size: int, path: object) -> np.ndarray:
    if key not in calib:
        raise ValueError(f"{path}: missing key '{key}' (found {sorted(calib)})")
    v = calib[key]
    if isinstance(v, str) or v.size != size:
        got = repr(v) if isinstance(v, str) else f"{v.size} values"
        raise ValueError(f"{path}: key '{key}': expected {size} numbers, got {got}")
    return v


def read_cam_to_cam(path: str | os.PathLike[str], cams: Sequence[int] = (0, 1, 2, 3)) -> dict[str, object]:
    """Read and validate ``calib_cam_to_cam.txt``.

    Args:
      path: the file.
      cams: cameras whose entries must be present (all four by default, as KITTI ships them).
    Returns:
      the file's entries, numeric ones reshaped: ``S_xx``, ``S_rect_xx`` (2,), ``K_xx``,
      ``R_xx``, ``R_rect_xx`` (3, 3), ``D_xx`` (5,), ``T_xx`` (3,), ``P_rect_xx`` (3, 4);
      ``calib_time`` (str) and ``corner_dist`` (float) when present.
    Raises:
      ValueError naming the file and the missing or malformed key.
    """
    raw = read_calib_file(path)
    out: dict[str, object] = dict(raw)
    for cam in cams:
        for field, (size, shape) in _CAM_FIELDS.items():
            key = f"{field}_{cam:02d}"
            out[key] = _numeric(raw, key, size, path).reshape(shape)
    if "corner_dist" in raw and not isinstance(raw["corner_dist"], str):
        out["corner_dist"] = float(np.asarray(raw["corner_dist"]).ravel()[0])
    return out


def read_rigid_transform(path: str | os.PathLike[str]) -> np.ndarray:
    """``(4, 4)`` transform from a KITTI file with ``R: r11 … r33`` and ``T: t1 t2 t3`` lines."""
    calib = read_calib_file(path)
    T = np.eye(4)
    T[:3, :3] = _numeric(calib, "R", 9, path).reshape(3, 3)
    T[:3, 3] = _numeric(calib, "T", 3, path)
    return T


def read_imu_to_velo(path: str | os.PathLike[str]) -> np.ndarray:
    """``T_velo_imu`` (4, 4) from ``calib_imu_to_velo.txt``: ``X_velo = T X_imu``."""
    return read_rigid_transform(path)


def read_velo_to_cam(path: str | os.PathLike[str]) -> np.ndarray:
    """``T_cam_velo`` (4, 4) from ``calib_velo_to_cam.txt``: ``X_cam00 = T X_velo`` (unrectified cam 00)."""
    return read_rigid_transform(path)


def rectified_camera(calib: dict, cam: int) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), b (3,))`` of rectified camera ``cam``: ``P_rect = K [I | b]``, ``X_cam = X_rect00 + b``."""
    P = np.asarray(calib[f"P_rect_{cam:02d}"], np.float64).reshape(3, 4)
    K = P[:, :3].copy()
    return K, np.linalg.solve(K, P[:, 3])


def stereo_fundamental(calib: dict, cam_left: int = 0, cam_right: int = 1) -> np.ndarray:
    """F between rectified cameras ``cam_left`` (image 1) and ``cam_right`` (image 2).

    ``F = [e']ₓ P' P⁺``, ``e' = P' C`` (H&Z eq. 9.1) from ``P_rect_xx``; unit Frobenius norm.
    """
    P = np.asarray(calib[f"P_rect_{cam_left:02d}"]).reshape(3, 4)
    P2 = np.asarray(calib[f"P_rect_{cam_right:02d}"]).reshape(3, 4)
    return fundamental_from_projections_np(P, P2)


def unrectified_fundamental(calib: dict, cam_i: int, cam_j: int) -> np.ndarray:
    """F between the *unrectified* (distorted, ``_extract``) cameras i → j, ignoring distortion.

    ``R = R_j R_iᵀ``, ``t = T_j − R T_i``, ``F = K_j⁻ᵀ [t]ₓ R K_i⁻¹`` (unit Frobenius norm).
    """
    Ri, Rj = (np.asarray(calib[f"R_{c:02d}"]).reshape(3, 3) for c in (cam_i, cam_j))
    Ti, Tj = (np.asarray(calib[f"T_{c:02d}"]).reshape(3) for c in (cam_i, cam_j))
    R = Rj @ Ri.T
    t = Tj - R @ Ti
    Ki, Kj = (np.asarray(calib[f"K_{c:02d}"]).reshape(3, 3) for c in (cam_i, cam_j))
    return fundamental_from_pose_np(Ki, Kj, R, t, normalize="frobenius")


def _rotx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _roty(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rotz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def oxts_to_poses(packets: np.ndarray) -> list[np.ndarray]:
    """OXTS packets ``(n, ≥6)`` (lat, lon, alt, roll, pitch, yaw, …) → ``T_w_imu`` (4, 4) each.

    The KITTI devkit's ``convertOxtsToPose`` / pykitti conversion: Mercator projection with the
    scale ``cos(lat₀)`` of the first frame, ``tx = s·lon·π·r/180``,
    ``ty = s·r·ln(tan((90 + lat)·π/360))``, ``tz = alt``, ``R = Rz(yaw) Ry(pitch) Rx(roll)``,
    translation relative to the first frame (so frame 0 sits at the origin).
    """
    packets = np.asarray(packets, np.float64)
    if packets.ndim != 2 or packets.shape[1] < 6 or len(packets) == 0:
        raise ValueError(f"packets: expected shape (n >= 1, 30), got {packets.shape}")
    scale = math.cos(packets[0, 0] * math.pi / 180.0)
    poses = []
    origin = None
    for lat, lon, alt, roll, pitch, yaw in packets[:, :6]:
        tx = scale * lon * math.pi * _EARTH_RADIUS / 180.0
        ty = scale * _EARTH_RADIUS * math.log(math.tan((90.0 + lat) * math.pi / 360.0))
        t = np.array([tx, ty, alt])
        if origin is None:
            origin = t
        T = np.eye(4)
        T[:3, :3] = _rotz(yaw) @ _roty(pitch) @ _rotx(roll)
        T[:3, 3] = t - origin
        poses.append(T)
    return poses


def _frame_files(folder: Path, suffix: str) -> dict[int, Path]:
    pat = re.compile(r"^(\d{10})" + re.escape(suffix) + "$")
    out = {}
    if folder.is_dir():
        for p in folder.iterdir():
            m = pat.match(p.name)
            if m:
                out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def read_oxts(drive: str | os.PathLike[str]) -> list[np.ndarray]:
    """``T_w_imu`` (4, 4) per frame, in frame order, from ``<drive>/oxts/data/%010d.txt``.

    Every file must hold one line of 30 numbers; frames must be numbered 0..n-1 without gaps.
    Raises ``FileNotFoundError`` (no oxts) or ``ValueError`` naming the file.
    """
    folder = Path(drive) / "oxts" / "data"
    files = _frame_files(folder, ".txt")
    if not files:
        raise FileNotFoundError(f"no oxts files (%010d.txt) in {folder}")
    frames = list(files)
    if frames != list(range(len(frames))):
        missing = sorted(set(range(frames[-1] + 1)) - set(frames))[:10]
        raise ValueError(f"{folder}: expected frames 0..{frames[-1]} without gaps, missing {missing}")
    packets = []
    for p in files.values():
        vals = p.read_text().split()
        if len(vals) != _OXTS_FIELDS:
            raise ValueError(f"{p}: expected {_OXTS_FIELDS} oxts fields, got {len(vals)}")
        try:
            packets.append([float(v) for v in vals])
        except ValueError as e:
            raise ValueError(f"{p}: non-numeric oxts field ({e})") from None
    return oxts_to_poses(np.array(packets))


def T_cam_imu(calib: dict, T_velo_imu: np.ndarray, T_cam_velo: np.ndarray, cam: int) -> np.ndarray:
    """``(4, 4)`` map from IMU coordinates to rectified camera ``cam`` coordinates.

    ``X_cam = B_cam · R_rect_00 · T_cam_velo · T_velo_imu · X_imu`` with ``B_cam`` the
    translation ``b`` of :func:`rectified_camera`.
    """
    R_rect = np.eye(4)
    R_rect[:3, :3] = np.asarray(calib["R_rect_00"]).reshape(3, 3)
    B = np.eye(4)
    B[:3, 3] = rectified_camera(calib, cam)[1]
    return B @ R_rect @ T_cam_velo @ T_velo_imu


def drive_dir(root: str | os.PathLike[str], date: str, drive: int | str) -> Path:
    """``<root>/<date>/<date>_drive_<nnnn>_sync``."""
    d = f"{int(drive):04d}" if not isinstance(drive, str) or drive.isdigit() else drive
    return Path(root) / date / f"{date}_drive_{d}_sync"


def _select_frames(available: Iterable[int], frames: Iterable[int] | None, folder: Path) -> list[int]:
    available = list(available)
    if frames is None:
        return available
    frames = [int(f) for f in frames]
    missing = sorted(set(frames) - set(available))
    if missing:
        raise FileNotFoundError(f"{folder}: frames {missing[:10]} not found")
    return frames


def kitti_stereo_pairs(
    root: str | os.PathLike[str],
    date: str,
    drive: int | str,
    cams: tuple[int, int] = (0, 1),
    frames: Iterable[int] | None = None,
) -> list[PairRecord]:
    """Stereo pairs (image1 from ``cams[0]``, image2 from ``cams[1]``) of one ``_sync`` drive.

    Args:
      root: KITTI raw root (holding ``<date>/``).
      date: e.g. ``"2011_09_26"``; drive: e.g. ``1`` or ``"0001"``.
      cams: rectified cameras (0, 1 gray; 2, 3 colour).
      frames: frame numbers (default: every frame present for both cameras).
    Returns:
      one record per frame with F (unit Frobenius norm), ``K1``/``K2`` from ``P_rect``,
      ``R = I``, ``t = b_right − b_left``; ``extra`` names source, date, drive, frame, cams.
    """
    calib = read_cam_to_cam(Path(root) / date / "calib_cam_to_cam.txt", cams=sorted(set(cams)))
    ddir = drive_dir(root, date, drive)
    c1, c2 = cams
    files1 = _frame_files(ddir / f"image_{c1:02d}" / "data", ".png")
    files2 = _frame_files(ddir / f"image_{c2:02d}" / "data", ".png")
    if not files1 or not files2:
        raise FileNotFoundError(f"{ddir}: no images in image_{c1:02d}/data or image_{c2:02d}/data")
    both = [f for f in files1 if f in files2]
    sel = _select_frames(both, frames, ddir)
    F = stereo_fundamental(calib, c1, c2)
    K1, b1 = rectified_camera(calib, c1)
    K2, b2 = rectified_camera(calib, c2)
    out = []
    for f in sel:
        out.append(
            PairRecord(
                image1=files1[f].resolve(),
                image2=files2[f].resolve(),
                F=F,
                K1=K1,
                K2=K2,
                R=np.eye(3),
                t=b2 - b1,
                extra={"source": "kitti_raw", "mode": "stereo", "date": date, "drive": ddir.name,
                       "frame": int(f), "cams": [int(c1), int(c2)]},
            )
        )
    return out


def kitti_temporal_pairs(
    root: str | os.PathLike[str],
    date: str,
    drive: int | str,
    cam: int = 0,
    step: int = 1,
    frames: Iterable[int] | None = None,
    min_translation: float = 0.05,
) -> list[PairRecord]:
    """Temporal pairs (frame k → frame k+step) of one rectified camera, poses from oxts.

    The relative pose of the camera is ``T = T_cam_imu · T_w_imu[k+step]⁻¹ · T_w_imu[k] ·
    T_cam_imu⁻¹`` (``X_cam(k+step) = R X_cam(k) + t``) and ``F = K⁻ᵀ [t]ₓ R K⁻¹`` with
    ``K = P_rect_xx[:, :3]``.

    Args:
      root, date, drive: as :func:`kitti_stereo_pairs`.
      cam: rectified camera 0..3.
      step: frame gap d.
      frames: first frames k (default: every k with images and oxts for k and k+step).
      min_translation: pairs whose camera moved less than this (m) have no defined F (pure
        rotation / standing still) and are left out; their count is logged.
    Returns:
      records with F (unit Frobenius norm), ``K1 = K2 = K``, ``R``, ``t``; ``extra`` names
      source, date, drive, frame, frame2, cam, step.
    """
    if step < 1:
        raise ValueError(f"step: expected >= 1, got {step}")
    base = Path(root) / date
    calib = read_cam_to_cam(base / "calib_cam_to_cam.txt", cams=sorted({0, cam}))
    T_velo_imu = read_imu_to_velo(base / "calib_imu_to_velo.txt")
    T_cam_velo = read_velo_to_cam(base / "calib_velo_to_cam.txt")
    ddir = drive_dir(root, date, drive)
    poses = read_oxts(ddir)
    files = _frame_files(ddir / f"image_{cam:02d}" / "data", ".png")
    if not files:
        raise FileNotFoundError(f"{ddir}: no images in image_{cam:02d}/data")
    ok = [k for k in files if k + step in files and k + step < len(poses)]
    sel = _select_frames(ok, frames, ddir)
    Tci = T_cam_imu(calib, T_velo_imu, T_cam_velo, cam)
    Tic = np.linalg.inv(Tci)
    K = rectified_camera(calib, cam)[0]
    out = []
    skipped = 0
    for k in sel:
        T = Tci @ np.linalg.inv(poses[k + step]) @ poses[k] @ Tic
        R, t = T[:3, :3], T[:3, 3]
        if np.linalg.norm(t) < min_translation:
            skipped += 1
            continue
        out.append(
            PairRecord(
                image1=files[k].resolve(),
                image2=files[k + step].resolve(),
                F=fundamental_from_pose_np(K, K, R, t, normalize="frobenius"),
                K1=K,
                K2=K,
                R=R,
                t=t,
                extra={"source": "kitti_raw", "mode": "temporal", "date": date, "drive": ddir.name,
                       "frame": int(k), "frame2": int(k + step), "cam": int(cam), "step": int(step)},
            )
        )
    if skipped:
        log.info("%s: left out %d of %d temporal pairs with camera motion < %g m",
                 ddir.name, skipped, len(sel), min_translation)
    return out
