"""Tests of fmat_jax.data.kitti on a fixture in KITTI raw's exact on-disk layout."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from fmat_jax.data import kitti
from fmat_jax.data.npgeom import fundamental_from_pose_np, symmetric_epipolar_sq

DATE = "2011_09_26"

# calib_cam_to_cam.txt of 2011_09_26 as KITTI ships it. The P_rect_xx, S_rect_xx, calib_time and
# corner_dist values are the real ones; the S_/K_/D_/R_/T_/R_rect_ entries are reproduced from
# memory and may differ from the shipped file in the last digits (they are plausible values with
# the right structure; the loader only relies on R_rect_00 and P_rect_xx).
CAM_TO_CAM = """\
calib_time: 09-Jan-2012 14:00:51
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 \
0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 \
0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 \
7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 \
0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_01: 1.392000e+03 5.120000e+02
K_01: 9.895267e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.878386e+02 2.455590e+02 \
0.000000e+00 0.000000e+00 1.000000e+00
D_01: -3.644661e-01 1.790019e-01 1.148107e-03 -6.298563e-04 -5.314062e-02
R_01: 9.993513e-01 1.860866e-02 -3.083487e-02 -1.887662e-02 9.997863e-01 -8.421873e-03 \
3.067156e-02 8.998467e-03 9.994890e-01
T_01: -5.370000e-01 4.822061e-03 -1.252488e-02
S_rect_01: 1.242000e+03 3.750000e+02
R_rect_01: 9.996878e-01 -8.976826e-03 2.331651e-02 8.876121e-03 9.999508e-01 4.407883e-03 \
-2.335503e-02 -4.199362e-03 9.997184e-01
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 \
0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_02: 1.392000e+03 5.120000e+02
K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 \
0.000000e+00 0.000000e+00 1.000000e+00
D_02: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02
R_02: 9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 -3.413835e-03 \
4.570332e-03 3.389843e-03 9.999838e-01
T_02: 5.956621e-02 2.900141e-04 2.577209e-03
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 \
2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 \
0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_03: 1.392000e+03 5.120000e+02
K_03: 9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 2.242509e+02 \
0.000000e+00 0.000000e+00 1.000000e+00
D_03: -3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02
R_03: 9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 -1.809756e-03 \
2.427880e-02 2.223358e-03 9.997028e-01
T_03: -4.731050e-01 5.551470e-03 -5.250882e-03
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 \
-1.683901e-02 2.415116e-03 9.998553e-01
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 \
0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""

# 2011_09_26 velodyne/IMU calibrations (from memory; plausible values of the right structure)
VELO_TO_CAM = """\
calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 \
9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""
IMU_TO_VELO = """\
calib_time: 25-May-2012 16:47:16
R: 9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 \
2.024406e-03 1.482454e-02 9.998881e-01
T: -8.086759e-01 3.195559e-01 -7.997231e-01
"""

ER = 6378137.0
LAT0, LON0, ALT0 = 49.011212804408, 8.4228850417969, 112.83492279053


def _rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), the OXTS convention of the KITTI devkit."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _oxts_line(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> str:
    """30 OXTS fields for an IMU at (x, y, z) metres from the first frame (inverse Mercator)."""
    s = math.cos(LAT0 * math.pi / 180)
    tx0 = s * LON0 * math.pi * ER / 180
    ty0 = s * ER * math.log(math.tan((90 + LAT0) * math.pi / 360))
    lon = (tx0 + x) * 180 / (math.pi * ER * s)
    lat = math.atan(math.exp((ty0 + y) / (s * ER))) * 360 / math.pi - 90
    vals = [lat, lon, ALT0 + z, roll, pitch, yaw] + [0.1 * i for i in range(19)]
    return " ".join(repr(float(v)) for v in vals) + " 4 10 4 4 0"


# vehicle poses in the world (x, y, z, roll, pitch, yaw): frame 0 at the origin, 2 and 3 equal
POSES = [
    (0.0, 0.0, 0.0, 0.01, -0.02, 0.3),
    (1.2, 0.4, 0.05, 0.015, -0.01, 0.34),
    (2.5, 0.9, 0.02, 0.0, 0.01, 0.42),
    (2.5, 0.9, 0.02, 0.0, 0.01, 0.42),
]


def _write_drive(root: Path, date: str, drive: str, n: int, cam_to_cam: str = CAM_TO_CAM,
                 velo_to_cam: str = VELO_TO_CAM, imu_to_velo: str = IMU_TO_VELO, poses=POSES) -> Path:
    d = root / date
    d.mkdir(parents=True, exist_ok=True)
    (d / "calib_cam_to_cam.txt").write_text(cam_to_cam)
    (d / "calib_velo_to_cam.txt").write_text(velo_to_cam)
    (d / "calib_imu_to_velo.txt").write_text(imu_to_velo)
    dd = d / f"{date}_drive_{drive}_sync"
    rng = np.random.default_rng(int(drive))
    for cam in range(4):
        (dd / f"image_{cam:02d}" / "data").mkdir(parents=True, exist_ok=True)
        for k in range(n):
            img = rng.integers(0, 256, (6, 20) if cam < 2 else (6, 20, 3), dtype=np.uint8)
            assert cv2.imwrite(str(dd / f"image_{cam:02d}" / "data" / f"{k:010d}.png"), img)
    (dd / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    for k in range(n):
        (dd / "oxts" / "data" / f"{k:010d}.txt").write_text(_oxts_line(*poses[k % len(poses)]) + "\n")
    return dd


@pytest.fixture
def kitti_root(tmp_path: Path) -> Path:
    _write_drive(tmp_path, DATE, "0001", 4)
    return tmp_path


def _T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _P_rect(cam: int) -> np.ndarray:
    for line in CAM_TO_CAM.splitlines():
        if line.startswith(f"P_rect_{cam:02d}:"):
            return np.array([float(v) for v in line.split(":")[1].split()]).reshape(3, 4)
    raise KeyError(cam)


def _max_sed(F, x1, x2) -> float:
    return float(np.max(symmetric_epipolar_sq(F, x1, x2)))


def _project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    h = np.c_[X, np.ones(len(X))] @ P.T
    return h[:, :2] / h[:, 2:]


class TestCalibFiles:
    def test_read_calib_file(self, kitti_root):
        c = kitti.read_calib_file(kitti_root / DATE / "calib_cam_to_cam.txt")
        assert c["calib_time"] == "09-Jan-2012 14:00:51"
        assert c["P_rect_02"].shape == (12,) and c["P_rect_02"][3] == pytest.approx(44.85728)
        assert c["corner_dist"][0] == pytest.approx(0.0995)

    def test_read_cam_to_cam_shapes(self, kitti_root):
        c = kitti.read_cam_to_cam(kitti_root / DATE / "calib_cam_to_cam.txt")
        assert c["P_rect_01"].shape == (3, 4) and c["R_rect_00"].shape == (3, 3) and c["K_03"].shape == (3, 3)
        assert c["D_02"].shape == (5,) and c["T_01"].shape == (3,) and c["S_rect_00"].tolist() == [1242, 375]
        assert c["corner_dist"] == pytest.approx(0.0995) and c["calib_time"].startswith("09-Jan")

    def test_missing_and_malformed_keys(self, tmp_path):
        p = tmp_path / "calib_cam_to_cam.txt"
        p.write_text("\n".join(l for l in CAM_TO_CAM.splitlines() if not l.startswith("P_rect_02")))
        with pytest.raises(ValueError, match=r"calib_cam_to_cam.txt: missing key 'P_rect_02'"):
            kitti.read_cam_to_cam(p)
        assert kitti.read_cam_to_cam(p, cams=(0, 1))["P_rect_01"].shape == (3, 4)
        p.write_text(CAM_TO_CAM.replace("T_01: -5.370000e-01 ", "T_01: "))
        with pytest.raises(ValueError, match=r"key 'T_01': expected 3 numbers, got 2 values"):
            kitti.read_cam_to_cam(p)
        p.write_text("P_rect_00 1 2 3\n")
        with pytest.raises(ValueError, match=r"line 1: expected 'KEY: values'"):
            kitti.read_calib_file(p)
        with pytest.raises(FileNotFoundError, match="calibration file not found"):
            kitti.read_calib_file(tmp_path / "none.txt")

    def test_rigid_transforms(self, kitti_root):
        T = kitti.read_velo_to_cam(kitti_root / DATE / "calib_velo_to_cam.txt")
        assert T.shape == (4, 4) and T[0, 1] == pytest.approx(-0.9999714) and T[2, 3] == pytest.approx(-0.2717806)
        T = kitti.read_imu_to_velo(kitti_root / DATE / "calib_imu_to_velo.txt")
        assert T[0, 3] == pytest.approx(-0.8086759) and np.all(T[3] == [0, 0, 0, 1])


class TestStereo:
    def test_rectified_00_01_is_pure_horizontal(self, kitti_root):
        recs = kitti.kitti_stereo_pairs(kitti_root, DATE, 1)
        assert len(recs) == 4
        F = recs[0].F / np.max(np.abs(recs[0].F))
        expected = np.array([[0.0, 0, 0], [0, 0, 1], [0, -1, 0]])
        assert min(np.abs(F - expected).max(), np.abs(F + expected).max()) < 1e-9
        # x2 = x1 shifted by a disparity along x satisfies x2ᵀ F x1 = 0; a vertical shift does not
        x1 = np.array([[100.0, 50.0], [600.0, 200.0], [1200.0, 370.0]])
        for d in (0.0, 5.0, 80.0):
            x2 = x1 - [d, 0.0]
            r = np.sum(np.c_[x2, np.ones(3)] * (np.c_[x1, np.ones(3)] @ F.T), axis=1)
            np.testing.assert_allclose(r, 0.0, atol=1e-9)
        assert _max_sed(F, x1, x1 + [0.0, 1.0]) > 0.5

    def test_paths_pose_and_extra(self, kitti_root):
        r = kitti.kitti_stereo_pairs(kitti_root, DATE, "0001", frames=[2])[0]
        assert r.image1 == (kitti_root / DATE / f"{DATE}_drive_0001_sync/image_00/data/0000000002.png").resolve()
        assert r.image2.parent.parent.name == "image_01"
        assert r.extra == {"source": "kitti_raw", "mode": "stereo", "date": DATE, "drive": f"{DATE}_drive_0001_sync",
                           "frame": 2, "cams": [0, 1]}
        np.testing.assert_allclose(r.t, [-387.5744 / 721.5377, 0, 0], atol=1e-12)  # baseline ≈ 0.537 m
        with pytest.raises(FileNotFoundError, match=r"frames \[9\] not found"):
            kitti.kitti_stereo_pairs(kitti_root, DATE, 1, frames=[9])
        with pytest.raises(FileNotFoundError, match="no images"):
            kitti.kitti_stereo_pairs(kitti_root, DATE, 2)

    @pytest.mark.parametrize("cams", [(0, 1), (2, 3), (0, 2), (3, 1)])
    def test_projection_consistency(self, kitti_root, cams):
        """Points projected with the raw P_rect matrices satisfy the loader's F and pose."""
        r = kitti.kitti_stereo_pairs(kitti_root, DATE, 1, cams=cams, frames=[0])[0]
        rng = np.random.default_rng(0)
        X = np.c_[rng.uniform(-10, 10, 50), rng.uniform(-2, 2, 50), rng.uniform(4, 60, 50)]
        x1, x2 = _project(_P_rect(cams[0]), X), _project(_P_rect(cams[1]), X)
        assert _max_sed(r.F, x1, x2) < 1e-12
        Fp = fundamental_from_pose_np(r.K1, r.K2, r.R, r.t, normalize="frobenius")
        assert min(np.abs(Fp - r.F).max(), np.abs(Fp + r.F).max()) < 1e-9

    def test_matches_geometry_module(self, kitti_root):
        geometry = pytest.importorskip("fmat_jax.geometry")
        c = kitti.read_cam_to_cam(kitti_root / DATE / "calib_cam_to_cam.txt")
        for a, b in [(0, 1), (2, 3), (0, 3)]:
            Fg = np.asarray(geometry.fundamental_from_projections(c[f"P_rect_{a:02d}"], c[f"P_rect_{b:02d}"]),
                            np.float64)
            Fg /= np.linalg.norm(Fg)
            F = kitti.stereo_fundamental(c, a, b)
            assert min(np.abs(Fg - F).max(), np.abs(Fg + F).max()) < 1e-5

    def test_unrectified(self, kitti_root):
        c = kitti.read_cam_to_cam(kitti_root / DATE / "calib_cam_to_cam.txt")
        F = kitti.unrectified_fundamental(c, 0, 1)
        rng = np.random.default_rng(1)
        X0 = np.c_[rng.uniform(-5, 5, 20), rng.uniform(-2, 2, 20), rng.uniform(5, 40, 20)]
        X1 = X0 @ (c["R_01"] @ c["R_00"].T).T + (c["T_01"] - c["R_01"] @ c["R_00"].T @ c["T_00"])
        x1 = _project(np.c_[c["K_00"], np.zeros(3)], X0)
        x2 = _project(np.c_[c["K_01"], np.zeros(3)], X1)
        assert _max_sed(F, x1, x2) < 1e-12


class TestOxtsAndTemporal:
    def test_read_oxts_recovers_poses(self, kitti_root):
        poses = kitti.read_oxts(kitti_root / DATE / f"{DATE}_drive_0001_sync")
        assert len(poses) == 4
        for T, (x, y, z, roll, pitch, yaw) in zip(poses, POSES):
            np.testing.assert_allclose(T[:3, 3], [x, y, z], atol=1e-6)
            np.testing.assert_allclose(T[:3, :3], _rot(roll, pitch, yaw), atol=1e-12)

    def test_oxts_errors(self, kitti_root, tmp_path):
        dd = kitti_root / DATE / f"{DATE}_drive_0001_sync"
        (dd / "oxts" / "data" / "0000000001.txt").write_text("1 2 3\n")
        with pytest.raises(ValueError, match=r"0000000001.txt: expected 30 oxts fields, got 3"):
            kitti.read_oxts(dd)
        (dd / "oxts" / "data" / "0000000001.txt").unlink()
        with pytest.raises(ValueError, match=r"without gaps, missing \[1\]"):
            kitti.read_oxts(dd)
        with pytest.raises(FileNotFoundError, match="no oxts"):
            kitti.read_oxts(tmp_path / "nothing")

    @pytest.mark.parametrize("cam", [0, 1, 2, 3])
    def test_temporal_projection_consistency(self, kitti_root, cam):
        """World points projected with the devkit chain P_rect · R_rect_00 · T_cam_velo · T_velo_imu · T_w_imu⁻¹."""
        recs = kitti.kitti_temporal_pairs(kitti_root, DATE, 1, cam=cam, step=1)
        assert [r.extra["frame"] for r in recs] == [0, 1]  # frames 2 → 3 stand still: left out
        c = kitti.read_calib_file(kitti_root / DATE / "calib_cam_to_cam.txt")
        T_cam_velo = _T(np.array(VELO_TO_CAM.split("R:")[1].split("\n")[0].split(), float).reshape(3, 3),
                        np.array(VELO_TO_CAM.split("T:")[1].split("\n")[0].split(), float))
        T_velo_imu = _T(np.array(IMU_TO_VELO.split("R:")[1].split("\n")[0].split(), float).reshape(3, 3),
                        np.array(IMU_TO_VELO.split("T:")[1].split("\n")[0].split(), float))
        R_rect = np.eye(4)
        R_rect[:3, :3] = c["R_rect_00"].reshape(3, 3)
        rng = np.random.default_rng(2)
        for r in recs:
            k, k2 = r.extra["frame"], r.extra["frame2"]
            # world points in front of the camera at frame k (IMU x forward, y left, z up)
            T_wk = _T(_rot(*POSES[k][3:]), POSES[k][:3])
            X_imu = np.c_[rng.uniform(8, 50, 40), rng.uniform(-10, 10, 40), rng.uniform(-1.5, 3, 40)]
            X_w = np.c_[X_imu, np.ones(40)] @ T_wk.T
            xs = []
            for f in (k, k2):
                T_wf = _T(_rot(*POSES[f][3:]), POSES[f][:3])
                P = _P_rect(cam) @ R_rect @ T_cam_velo @ T_velo_imu @ np.linalg.inv(T_wf)
                h = X_w @ P.T
                xs.append(h[:, :2] / h[:, 2:])
            assert _max_sed(r.F, xs[0], xs[1]) < 1e-8
            assert r.has_pose and np.allclose(r.K1, _P_rect(cam)[:, :3])
            np.testing.assert_allclose(r.R @ r.R.T, np.eye(3), atol=1e-5)

    def test_temporal_simple_known_F(self, tmp_path):
        """Identity-like calibration, vehicle 1.5 m straight forward: R = I, t = (0, 0, -1.5)."""
        fx, cx, cy = 700.0, 600.0, 180.0
        p = f"{fx} 0 {cx} 0 0 {fx} {cy} 0 0 0 1 0"
        cam_to_cam = CAM_TO_CAM
        for line in CAM_TO_CAM.splitlines():
            if line.startswith("P_rect_00") or line.startswith("R_rect_00"):
                cam_to_cam = cam_to_cam.replace(
                    line, line.split(":")[0] + ": " + (p if "P_" in line else "1 0 0 0 1 0 0 0 1"))
        # camera x right = -imu y, camera y down = -imu z, camera z forward = imu x
        velo_to_cam = "R: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n"
        imu_to_velo = "R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n"
        poses = [(0, 0, 0, 0, 0, 0), (1.5, 0, 0, 0, 0, 0)]
        _write_drive(tmp_path, "2011_01_01", "0007", 2, cam_to_cam, velo_to_cam, imu_to_velo, poses)
        (r,) = kitti.kitti_temporal_pairs(tmp_path, "2011_01_01", 7)
        np.testing.assert_allclose(r.R, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(r.t, [0, 0, -1.5], atol=1e-6)
        K = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1]])
        E = np.array([[0, 1.5, 0], [-1.5, 0, 0], [0, 0, 0]])  # [t]x for t = (0, 0, -1.5)
        F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
        F /= np.linalg.norm(F)
        assert min(np.abs(F - r.F).max(), np.abs(F + r.F).max()) < 1e-7
        # forward motion: the epipole is the principal point
        assert np.allclose(np.linalg.svd(r.F)[2][-1][:2] / np.linalg.svd(r.F)[2][-1][2], [cx, cy], atol=1e-3)

    def test_step_and_errors(self, kitti_root):
        recs = kitti.kitti_temporal_pairs(kitti_root, DATE, 1, step=2)
        assert [(r.extra["frame"], r.extra["frame2"]) for r in recs] == [(0, 2), (1, 3)]
        with pytest.raises(ValueError, match="step"):
            kitti.kitti_temporal_pairs(kitti_root, DATE, 1, step=0)
        (kitti_root / DATE / "calib_imu_to_velo.txt").write_text("R: 1 0 0 0 1 0 0 0 1\n")
        with pytest.raises(ValueError, match=r"calib_imu_to_velo.txt: missing key 'T'"):
            kitti.kitti_temporal_pairs(kitti_root, DATE, 1)


def test_kitti_source_splits_by_drive(tmp_path):
    """sources.load_splits('kitti_raw'): whole drives per split, GT matches computed and flagged."""
    ml_collections = pytest.importorskip("ml_collections")
    from fmat_jax.data.sources import load_splits

    for drive, n in (("0001", 4), ("0002", 2), ("0005", 2)):
        _write_drive(tmp_path, DATE, drive, n)
    cfg = ml_collections.ConfigDict(dict(source="kitti_raw", root=str(tmp_path), date=DATE, drives=[1, 2, 5],
                                         mode="stereo", split_fractions=(0.5, 0.25, 0.25),
                                         cache_dir=str(tmp_path / "cache"), progress=False))
    s = load_splits(cfg)
    drives = {k: {r.extra["drive"][-9:-5] for r in v} for k, v in s.items()}
    assert drives == {"train": {"0001"}, "val": {"0002"}, "test": {"0005"}}
    assert all(r.matches is not None and r.matches.is_file() and "gt_matches" in r.extra for v in s.values() for r in v)
    cfg = ml_collections.ConfigDict(dict(cfg.to_dict(), drives={"train": [5], "test": [1]}, num_test=2))
    s = load_splits(cfg)
    assert len(s["train"]) == 2 and s["val"] == [] and [r.extra["frame"] for r in s["test"]] == [0, 3]
    with pytest.raises(ValueError, match="split 'val' is empty"):
        load_splits(cfg, require=("train", "val"))
