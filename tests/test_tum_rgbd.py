"""Tests of fmat_jax.data.tum_rgbd on fixtures in TUM RGB-D's exact on-disk layout."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fmat_jax.data import tum_rgbd as tum
from fmat_jax.data.npgeom import symmetric_epipolar_sq

RGB_HEADER = "# color images\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp filename\n"
GT_HEADER = "# ground truth trajectory\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp tx ty tz qx qy qz qw\n"

T0 = 1305031102.0
P0 = np.array([1.3563, 0.6305, 1.6380])
V = np.array([0.35, 0.05, -0.12])  # m/s
R0 = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
AXIS = np.array([0.2, 1.0, 0.1]) / np.linalg.norm([0.2, 1.0, 0.1])
OMEGA = 0.6  # rad/s


def pose(t: float) -> np.ndarray:
    """Camera-to-world pose at time ``t``: constant velocity, constant angular velocity about ``AXIS``."""
    T = np.eye(4)
    T[:3, :3] = R0 @ Rotation.from_rotvec(AXIS * OMEGA * (t - T0)).as_matrix()
    T[:3, 3] = P0 + V * (t - T0)
    return T


def gt_line(ts: str, flip: bool = False) -> str:
    T = pose(float(ts))
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # (qx, qy, qz, qw)
    q = -q if flip else q
    return f"{ts} " + " ".join(repr(float(v)) for v in (*T[:3, 3], *q)) + "\n"


def write_sequence(root: Path, name: str, image_times: list[str], gt_times: list[str], size=(8, 10),
                   images: dict[str, np.ndarray] | None = None, flip_odd: bool = True) -> Path:
    """A sequence folder: rgb.txt, rgb/<ts>.png, groundtruth.txt (odd samples with the quaternion's
    other sign, as TUM files carry both hemispheres)."""
    seq = root / name
    (seq / "rgb").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for ts in image_times:
        img = images[ts] if images else rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        assert cv2.imwrite(str(seq / "rgb" / f"{ts}.png"), img)
    (seq / "rgb.txt").write_text(RGB_HEADER + "".join(f"{ts} rgb/{ts}.png\n" for ts in image_times))
    (seq / "groundtruth.txt").write_text(GT_HEADER + "".join(gt_line(ts, flip_odd and k % 2 == 1)
                                                             for k, ts in enumerate(gt_times)))
    return seq


def image_times(n: int, start: float = 0.02) -> list[str]:
    return [f"{T0 + start + k / 30.0:.6f}" for k in range(n)]


def gt_times(t_from: float, t_to: float, skip: tuple[float, float] | None = None) -> list[str]:
    out = []
    for k in range(int(round((t_to - t_from) / 0.01)) + 1):
        t = t_from + 0.01 * k
        if skip is None or not skip[0] < t < skip[1]:
            out.append(f"{T0 + t:.4f}")
    return out


@pytest.fixture
def fr3(tmp_path) -> Path:
    """freiburg3 (no distortion): 12 images at 30 Hz, GT at 100 Hz covering images 1..10."""
    return write_sequence(tmp_path, "rgbd_dataset_freiburg3_long_office_household", image_times(12),
                          gt_times(0.05, 0.36))


def _rel(Ti: np.ndarray, Tj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.linalg.inv(Tj) @ Ti
    return T[:3, :3], T[:3, 3]


class TestFiles:
    def test_read_rgb_list(self, fr3):
        imgs = tum.read_rgb_list(fr3 / "rgb.txt")
        assert len(imgs) == 12 and imgs[0][1] == f"rgb/{image_times(1)[0]}.png" and imgs[0][2] == 4  # after 3 comments
        assert imgs[3][0] == float(image_times(12)[3])

    def test_read_groundtruth(self, fr3):
        t, p, q = tum.read_groundtruth(fr3 / "groundtruth.txt")
        assert t.shape == (32,) and p.shape == (32, 3) and q.shape == (32, 4)
        np.testing.assert_allclose(p[0], P0 + V * 0.05, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)

    @pytest.mark.parametrize("body, match", [
        ("1305031102.1 rgb/a.png extra\n", r"rgb.txt line 4: expected 2 fields \(timestamp filename\), got 3"),
        ("13050311x2.1 rgb/a.png\n", r"rgb.txt line 4: field 'timestamp': expected a number, got '13050311x2.1'"),
        ("1305031102.2 rgb/a.png\n1305031102.1 rgb/b.png\n", r"rgb.txt line 5: field 'timestamp': expected increasing"),
        ("", r"rgb.txt: no images listed"),
    ])
    def test_rgb_list_errors(self, tmp_path, body, match):
        p = tmp_path / "rgb.txt"
        p.write_text(RGB_HEADER + body)
        with pytest.raises(ValueError, match=match):
            tum.read_rgb_list(p)

    @pytest.mark.parametrize("body, match", [
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n",
         r"groundtruth.txt line 5: expected 8 fields \(timestamp tx ty tz qx qy qz qw\), got 7"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 z 0 0 0 1\n", r"groundtruth.txt line 5: field 'tz': expected a number, got 'z'"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 0.5\n",
         r"line 5: fields 'qx qy qz qw': expected a unit quaternion, got norm 0.5"),
        ("1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n", r"line 5: field 'timestamp': expected increasing"),
        ("1.0 0 0 0 0 0 0 1\n", r"expected at least 2 ground-truth samples, got 1"),
    ])
    def test_groundtruth_errors(self, tmp_path, body, match):
        p = tmp_path / "groundtruth.txt"
        p.write_text(GT_HEADER + body)
        with pytest.raises(ValueError, match=match):
            tum.read_groundtruth(p)

    def test_missing_files(self, fr3, tmp_path):
        with pytest.raises(FileNotFoundError, match="ground-truth file not found"):
            tum.read_groundtruth(tmp_path / "groundtruth.txt")
        (fr3 / "rgb" / f"{image_times(12)[5]}.png").unlink()
        with pytest.raises(FileNotFoundError, match=r"rgb.txt line 9: field 'filename': image not found: .*\.png"):
            tum.tum_rgbd_pairs(fr3, cache_dir=tmp_path / "cache")

    def test_cameras(self, tmp_path):
        K, d = tum.tum_camera("freiburg2")
        np.testing.assert_allclose(K, [[520.9, 0, 325.1], [0, 521.0, 249.7], [0, 0, 1]], atol=0)
        np.testing.assert_allclose(d, [0.2312, -0.7849, -0.0033, -0.0001, 0.9172], atol=0)
        assert not tum.tum_camera("fr3")[1].any() and tum.tum_camera("fr1")[0][1, 2] == 255.3
        assert tum.infer_camera(tmp_path / "rgbd_dataset_freiburg1_desk") == "freiburg1"
        assert tum.infer_camera("rgbd_dataset_freiburg2_pioneer_360") == "freiburg2"
        with pytest.raises(ValueError, match=r"cannot infer the camera from the folder name 'desk'"):
            tum.infer_camera("desk")
        with pytest.raises(ValueError, match=r"camera: expected one of \['freiburg1', 'freiburg2', 'freiburg3'\]"):
            tum.tum_camera("freiburg4")


class TestInterpolation:
    def test_quaternion_convention(self):
        for rv in ([0.1, 0.2, -0.3], [2.0, -1.0, 0.5], [0.0, 0.0, 3.1]):
            q = Rotation.from_rotvec(rv).as_quat()
            np.testing.assert_allclose(tum.quaternion_to_rotation(q), Rotation.from_quat(q).as_matrix(), atol=1e-15)
            np.testing.assert_allclose(tum.quaternion_to_rotation(-q), Rotation.from_quat(q).as_matrix(), atol=1e-15)

    def test_slerp_takes_the_short_arc(self):
        qa = Rotation.from_rotvec([0.0, 0.0, 0.2]).as_quat()
        qb = Rotation.from_rotvec([0.0, 0.0, 0.6]).as_quat()
        for u in (0.0, 0.25, 0.5, 1.0):
            expected = Rotation.from_rotvec([0.0, 0.0, 0.2 + 0.4 * u]).as_matrix()
            for q1 in (qb, -qb):  # the same rotation; -qb lies in the other hemisphere
                q = tum.slerp(qa, q1, u)
                assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
                np.testing.assert_allclose(tum.quaternion_to_rotation(q), expected, atol=1e-14)
        # without the flip the arc from qa to -qb turns the long way (by 2π − 0.4 about z)
        d = float(qa @ -qb)
        th = math.acos(d)
        long = (math.sin(0.5 * th) * qa + math.sin(0.5 * th) * -qb) / math.sin(th)
        assert not np.allclose(tum.quaternion_to_rotation(long), Rotation.from_rotvec([0, 0, 0.4]).as_matrix(),
                               atol=1e-3)

    def test_exact_on_known_trajectory(self, fr3):
        """Linear t and SLERP q are exact for constant (angular) velocity, across hemisphere flips."""
        t, p, q = tum.read_groundtruth(fr3 / "groundtruth.txt")
        assert (np.sum(q[:-1] * q[1:], axis=1) < 0).all()  # every other sample stored with the other sign
        query = [float(s) for s in image_times(12)] + [t[0], t[-1], t[7]]
        poses, valid = tum.interpolate_poses(t, p, q, query, max_gap=0.05)
        assert valid.tolist() == [False] + [True] * 10 + [False] + [True] * 3  # images 0 and 11 outside the GT
        for T, tq, ok in zip(poses, query, valid):
            if ok:
                np.testing.assert_allclose(T, pose(tq), atol=1e-12)

    def test_gap_drops_images(self, tmp_path, caplog):
        seq = write_sequence(tmp_path, "rgbd_dataset_freiburg3_x", image_times(12),
                             gt_times(0.0, 0.4, skip=(0.16, 0.26)))
        t, p, q = tum.read_groundtruth(seq / "groundtruth.txt")
        qt = [float(s) for s in image_times(12)]  # 0.02 + k/30: images 5..7 (0.187, 0.22, 0.253) lie in the gap
        valid = tum.interpolate_poses(t, p, q, qt, max_gap=0.05)[1]
        assert np.flatnonzero(~valid).tolist() == [5, 6, 7]
        assert tum.interpolate_poses(t, p, q, qt, max_gap=0.2)[1].all()
        with caplog.at_level(logging.INFO, logger="fmat_jax.data.tum_rgbd"):
            recs = tum.tum_rgbd_pairs(seq, cache_dir=tmp_path / "c", gaps=(1, 3), min_baseline=0.0)
        assert "3 of 12 images have no ground truth" in caplog.text
        pairs = [(r.extra["frame"], r.extra["frame2"]) for r in recs]
        assert pairs == [(i, j) for i in range(12) for j in (i + 1, i + 3) if j < 12 and not {i, j} & {5, 6, 7}]


class TestPairs:
    def test_projection_consistency(self, fr3, tmp_path):
        """Points projected with K and the true poses satisfy every pair's F; (R, t) is the true motion."""
        recs = tum.tum_rgbd_pairs(fr3, cache_dir=tmp_path / "cache", gaps=(1, 2, 5), min_baseline=0.0)
        assert len(recs) == 9 + 8 + 5
        K = tum.tum_camera("freiburg3")[0]
        ts = [float(s) for s in image_times(12)]
        rng = np.random.default_rng(3)
        for r in recs:
            i, j = r.extra["frame"], r.extra["frame2"]
            assert r.extra["time1"] == ts[i] and r.extra["time2"] == ts[j] and r.extra["gap"] == j - i
            Ti, Tj = pose(ts[i]), pose(ts[j])
            R, t = _rel(Ti, Tj)
            np.testing.assert_allclose(r.R, R, atol=1e-12)
            np.testing.assert_allclose(r.t, t, atol=1e-12)
            Xc = np.c_[rng.uniform(-1, 1, 40), rng.uniform(-0.8, 0.8, 40), rng.uniform(1, 4, 40)]
            Xw = Xc @ Ti[:3, :3].T + Ti[:3, 3]
            X2 = (Xw - Tj[:3, 3]) @ Tj[:3, :3]  # world -> camera j: R_jᵀ (X − c_j)
            h1, h2 = Xc @ K.T, X2 @ K.T
            x1, x2 = h1[:, :2] / h1[:, 2:], h2[:, :2] / h2[:, 2:]
            assert np.max(symmetric_epipolar_sq(r.F, x1, x2)) < 1e-9
            assert r.extra["baseline_m"] == pytest.approx(np.linalg.norm(t), abs=1e-12)
            assert r.extra["rot_deg"] == pytest.approx(math.degrees(OMEGA * (ts[j] - ts[i])), abs=1e-6)
        r = recs[0]
        assert r.image1 == (fr3 / "rgb" / f"{image_times(12)[1]}.png").resolve()  # no distortion: the original
        assert r.extra["camera"] == "freiburg3" and r.extra["undistorted"] is False and r.extra["source"] == "tum_rgbd"
        assert not (tmp_path / "cache").exists()

    def test_filters(self, fr3, tmp_path):
        def pairs(**kw):
            kw.setdefault("gaps", (1, 2, 5))
            return [(r.extra["frame"], r.extra["frame2"])
                    for r in tum.tum_rgbd_pairs(fr3, cache_dir=tmp_path / "c", **kw)]

        ts = [float(s) for s in image_times(12)]
        every = [(i, j) for i in range(1, 11) for j in (i + 1, i + 2, i + 5) if j <= 10]
        base = {p: float(np.linalg.norm(V)) * (ts[p[1]] - ts[p[0]]) for p in every}  # |t| = |Δc|
        rot = {p: math.degrees(OMEGA * (ts[p[1]] - ts[p[0]])) for p in every}
        assert pairs(min_baseline=0.0) == every
        assert pairs() == [p for p in every if base[p] >= 0.015]  # the default drops |t| < 1.5 cm: gap 1
        assert pairs(min_baseline=0.0, max_baseline=0.03) == [p for p in every if base[p] <= 0.03]
        assert (pairs(min_baseline=0.0, min_rotation_deg=3.0, max_rotation_deg=6.0)
                == [p for p in every if 3 <= rot[p] <= 6])
        assert pairs(min_baseline=0.0, frames=[2, 3]) == [(2, 3), (2, 4), (2, 7), (3, 4), (3, 5), (3, 8)]
        with pytest.raises(ValueError, match=r"gaps: expected frame gaps >= 1, got \[0\]"):
            pairs(gaps=(0,))
        with pytest.raises(ValueError, match=r"frames: expected indices in 0..11"):
            pairs(frames=[12])


def _blob_image(centres: np.ndarray, shape=(480, 640), sigma: float = 1.6) -> np.ndarray:
    yy, xx = np.mgrid[: shape[0], : shape[1]].astype(np.float64)
    img = np.full(shape, 20.0)
    for x, y in centres:
        img += 200.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    return np.repeat(np.clip(np.round(img), 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(img: np.ndarray, x: float, y: float, r: int = 6) -> np.ndarray:
    g = img[..., 0].astype(np.float64)
    xi, yi = int(round(x)), int(round(y))
    w = np.clip(g[yi - r: yi + r + 1, xi - r: xi + r + 1] - 20.0, 0, None)
    yy, xx = np.mgrid[yi - r: yi + r + 1, xi - r: xi + r + 1]
    return np.array([np.sum(w * xx), np.sum(w * yy)]) / np.sum(w)


def test_distorted_camera_images_are_undistorted(tmp_path):
    """freiburg1: the records point at cv2.undistort'ed copies in which the scene points sit at
    their pinhole projections with the same K, so they satisfy F; the raw images do not."""
    K, dist = tum.tum_camera("freiburg1")
    ts = [f"{T0 + 0.1:.6f}", f"{T0 + 0.3:.6f}"]  # 0.2 s apart: 6.9° and 7.5 cm
    Ti, Tj = pose(float(ts[0])), pose(float(ts[1]))
    gx, gy = np.meshgrid(np.linspace(-0.45, 0.45, 7), np.linspace(-0.33, 0.33, 5))
    Xc = np.c_[gx.ravel() * 2.0, gy.ravel() * 2.0, np.full(gx.size, 2.0)] * np.linspace(1.0, 1.3, gx.size)[:, None]
    Xw = Xc @ Ti[:3, :3].T + Ti[:3, 3]
    X2 = (Xw - Tj[:3, 3]) @ Tj[:3, :3]
    h2 = X2 @ K.T
    inside = np.all((h2[:, :2] / h2[:, 2:] > 20) & (h2[:, :2] / h2[:, 2:] < [620, 460]), axis=1)
    assert inside.sum() >= 25
    Xc, X2 = Xc[inside], X2[inside]
    ideal, distorted, images = [], [], {}
    for ts_k, X in zip(ts, (Xc, X2)):
        h = X @ K.T
        ideal.append(h[:, :2] / h[:, 2:])
        d = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
        distorted.append(d)
        images[ts_k] = _blob_image(d)
    seq = write_sequence(tmp_path, "rgbd_dataset_freiburg1_xyz", ts, gt_times(0.05, 0.35), images=images)
    cache = tmp_path / "cache"
    (r,) = tum.tum_rgbd_pairs(seq, cache_dir=cache, min_baseline=0.0)
    assert r.extra["undistorted"] is True and r.extra["camera"] == "freiburg1"
    for p, ts_k in ((r.image1, ts[0]), (r.image2, ts[1])):
        assert p.is_relative_to(cache.resolve() / "tum_undistorted" / seq.name) and p.name == f"{ts_k}.png"
        np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED),
                                      cv2.undistort(images[ts_k], K, dist, None, K))  # lossless PNG
    np.testing.assert_allclose(r.K1, K, atol=0)
    # F holds for the ideal (undistorted) points, not for the raw distorted ones
    assert np.max(symmetric_epipolar_sq(r.F, ideal[0], ideal[1])) < 1e-9
    assert np.max(np.abs(distorted[0] - ideal[0])) > 5.0
    assert np.max(symmetric_epipolar_sq(r.F, distorted[0], distorted[1])) > 1.0
    # the blobs of the undistorted images sit at the ideal points
    und = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (r.image1, r.image2)]
    found = [np.array([_centroid(img, x, y) for x, y in pts]) for img, pts in zip(und, ideal)]
    assert np.max(np.abs(found[0] - ideal[0])) < 0.2 and np.max(np.abs(found[1] - ideal[1])) < 0.2
    assert np.median(symmetric_epipolar_sq(r.F, found[0], found[1])) < 0.02
    # written once: a second call reuses the cached files
    mtime = r.image1.stat().st_mtime_ns
    (r2,) = tum.tum_rgbd_pairs(seq, cache_dir=cache, min_baseline=0.0)
    assert r2.image1 == r.image1 and r2.image1.stat().st_mtime_ns == mtime
    assert not list(cache.rglob("*.tmp"))


def test_source_splits(tmp_path):
    """load_splits('tum_rgbd'): sequence folders under root, split in time, GT matches computed."""
    ml_collections = pytest.importorskip("ml_collections")
    from fmat_jax.data.sources import load_splits

    name = "rgbd_dataset_freiburg3_long_office_household"
    write_sequence(tmp_path / "tum", name, image_times(12), gt_times(0.0, 0.4))
    cfg = ml_collections.ConfigDict(dict(source="tum_rgbd", root=str(tmp_path / "tum"), sequences=(name,),
                                         frame_gaps=(1,), min_baseline=0.0, max_baseline=0.0, max_rotation_deg=0.0,
                                         split_fractions=(0.5, 0.25, 0.25), cache_dir=str(tmp_path / "cache"),
                                         progress=False))
    s = load_splits(cfg)
    # 11 pairs over 0.02 … 0.387 s: cuts at 0.203 s and 0.295 s
    assert {k: [r.extra["frame"] for r in v] for k, v in s.items()} == {"train": [0, 1, 2, 3, 4], "val": [6, 7],
                                                                      "test": [9, 10]}
    assert all(r.matches is not None and r.matches.is_file() for v in s.values() for r in v)
    cfg = ml_collections.ConfigDict(dict(cfg.to_dict(), sequences=(), sequences_test=(name,), camera="freiburg3",
                                         max_rotation_deg=2.0))
    s = load_splits(cfg)
    assert s["train"] == [] and len(s["test"]) == 11
    cfg.max_rotation_deg = 1.0  # 30 Hz at 0.6 rad/s: 1.15° between frames
    assert load_splits(cfg)["test"] == []
