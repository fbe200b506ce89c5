"""Tests of fmat_jax.data.kitti_odometry on a fixture in KITTI odometry's exact on-disk layout."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from fmat_jax.data import kitti_odometry as ko
from fmat_jax.data.npgeom import symmetric_epipolar_sq

# calib.txt of sequences 00-02 as KITTI ships it (P0, P1 as in the shipped file; P2, P3, Tr
# reproduced from memory: plausible values of the right structure, P2/P3 with the non-zero second
# and third entries of the last column that make the colour cameras' offsets not purely along x)
CALIB = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 \
0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 \
0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 \
0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 \
0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 \
0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 \
0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 \
0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 \
0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 \
-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 \
9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""
FX = 718.856
BASELINE = 386.1448 / FX  # 0.537166 m


def _P(cam: int) -> np.ndarray:
    line = CALIB.splitlines()[cam]
    return np.array([float(v) for v in line.split(":")[1].split()]).reshape(3, 4)


def _roty(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])


def _rotx(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]])


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# camera-0-to-world poses (camera x right, y down, z forward): heading (deg about y), pitch (deg
# about x), position. Frame 3 repeats frame 2 (the car stands still).
TRAJ = [(0.0, 0.0, (0.0, 0.0, 0.0)), (2.0, 0.3, (0.05, -0.02, 1.0)), (12.0, -0.5, (0.2, 0.01, 2.0)),
        (12.0, -0.5, (0.2, 0.01, 2.0)), (13.0, 0.0, (0.3, 0.0, 2.5))]
POSES = [_T(_roty(h) @ _rotx(p), c) for h, p, c in TRAJ]
TIMES = [0.0, 0.103, 0.207, 0.311, 0.415]


def _write_sequence(root: Path, seq: str = "01", poses=POSES, times=TIMES, calib: str = CALIB,
                    cams=(0, 1, 2, 3)) -> Path:
    s = root / "sequences" / seq
    rng = np.random.default_rng(int(seq) if seq.isdigit() else 0)
    for c in cams:
        (s / f"image_{c}").mkdir(parents=True, exist_ok=True)
        for k in range(len(poses)):
            img = rng.integers(0, 256, (6, 20) if c < 2 else (6, 20, 3), dtype=np.uint8)
            assert cv2.imwrite(str(s / f"image_{c}" / f"{k:06d}.png"), img)
    (s / "calib.txt").write_text(calib)
    (s / "times.txt").write_text("".join(f"{t:e}\n" for t in times))  # KITTI writes e.g. 1.036900e-01
    (root / "poses").mkdir(parents=True, exist_ok=True)
    (root / "poses" / f"{seq}.txt").write_text(
        "".join(" ".join(repr(float(v)) for v in T[:3].ravel()) + "\n" for T in poses))
    return s


@pytest.fixture
def root(tmp_path: Path) -> Path:
    _write_sequence(tmp_path)
    return tmp_path


def _world_points(T_w0: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Points 5–60 m in front of camera 0 at the pose ``T_w0``, homogeneous world coordinates (n, 4)."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-8, 8, n), rng.uniform(-2, 2, n), rng.uniform(5, 60, n), np.ones(n)]
    return X @ T_w0.T


def _project(P: np.ndarray, T_w0: np.ndarray, Xw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depths of world points in the camera with projection ``P`` (of camera-0 coordinates)."""
    h = (Xw @ np.linalg.inv(T_w0).T) @ P.T
    return h[:, :2] / h[:, 2:], h[:, 2]


class TestFiles:
    def test_read_calib(self, root):
        c = ko.read_odometry_calib(root / "sequences/01/calib.txt")
        assert sorted(c) == ["P0", "P1", "P2", "P3", "Tr"] and all(v.shape == (3, 4) for v in c.values())
        assert c["P1"][0, 3] == pytest.approx(-386.1448) and c["Tr"][2, 3] == pytest.approx(-0.2921968648686)
        K, b = ko.camera_from_projection(c["P1"])
        np.testing.assert_allclose(K, _P(0)[:, :3], atol=0)
        np.testing.assert_allclose(b, [-BASELINE, 0, 0], atol=1e-15)
        K2, b2 = ko.camera_from_projection(c["P2"])
        np.testing.assert_allclose(K2 @ b2, _P(2)[:, 3], atol=1e-12)

    @pytest.mark.parametrize("text, match", [
        (CALIB.replace("P1: 7.188560000000e+02 ", "P1: "),
         r"calib.txt line 2: field 'P1': expected 12 numbers, got 11"),
        (CALIB.replace("P1: 7.188560000000e+02 0.0", "P1: 7.188560000000e+02 x.0"),
         r"line 2: field 'P1' value 2: expected a number, got 'x.000000000000e\+00'"),
        (CALIB.replace("P2:", "P2"), r"line 3: expected 'KEY: 12 numbers'"),
        (CALIB + CALIB.splitlines()[0] + "\n", r"line 6: field 'P0': repeated key"),
        ("\n".join(l for l in CALIB.splitlines() if not l.startswith("P1")), r"calib.txt: missing key\(s\) \['P1'\]"),
    ])
    def test_calib_errors(self, tmp_path, text, match):
        p = tmp_path / "calib.txt"
        p.write_text(text)
        with pytest.raises(ValueError, match=match):
            ko.read_odometry_calib(p)

    def test_read_poses_and_times(self, root, tmp_path):
        P = ko.read_poses(root / "poses/01.txt")
        assert P.shape == (5, 4, 4)
        np.testing.assert_allclose(P, np.stack(POSES), atol=0)
        np.testing.assert_allclose(ko.read_times(root / "sequences/01/times.txt"), TIMES, atol=0)
        p = tmp_path / "poses.txt"
        # a poses file with a leading time column (13 numbers), as some copies carry
        p.write_text("0 1 0 0 0 0 1 0 0 0 0 1 0\n")
        with pytest.raises(ValueError, match=r"poses.txt line 1: field 'pose': expected 12 numbers, got 13"):
            ko.read_poses(p)
        p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1.1 0\n")
        with pytest.raises(ValueError, match=r"line 3: field 'pose': rotation part not orthonormal"):
            ko.read_poses(p)
        p.write_text("1 0 0 0 0 1 0 0 0 0 1 nan\n")
        with pytest.raises(ValueError, match=r"line 1: field 'pose' value 12: expected a finite number"):
            ko.read_poses(p)
        p.write_text("0.0\n0.2\n0.1\n")
        with pytest.raises(ValueError, match=r"line 3: field 'time': expected non-decreasing"):
            ko.read_times(p)
        with pytest.raises(FileNotFoundError, match="poses file not found"):
            ko.read_poses(tmp_path / "none.txt")


class TestPairs:
    @pytest.mark.parametrize("mode, cam, cams", [("temporal", 0, (0, 1)), ("temporal", 1, (0, 1)),
                                                 ("temporal", 2, (0, 1)), ("cross", 0, (0, 1)), ("cross", 0, (2, 3)),
                                                 ("stereo", 0, (0, 1)), ("stereo", 0, (2, 3)), ("cross", 0, (1, 0))])
    def test_projection_consistency(self, root, mode, cam, cams):
        """World points projected with the raw P matrices and poses satisfy F and (R, t) of every pair."""
        recs = ko.kitti_odometry_pairs(root, 1, modes=(mode,), gaps=(1, 2), cam=cam, cams=cams, min_baseline=0.0)
        assert recs
        for r in recs:
            i, j = r.extra["frame"], r.extra["frame2"]
            c1, c2 = r.extra["cam1"], r.extra["cam2"]
            assert (c1, c2) == ((cam, cam) if mode == "temporal" else cams)
            Xw = _world_points(POSES[i], 50, seed=i + 10 * j)
            x1, z1 = _project(_P(c1), POSES[i], Xw)
            x2, _ = _project(_P(c2), POSES[j], Xw)
            assert np.max(symmetric_epipolar_sq(r.F, x1, x2)) < 1e-9
            # X_cam2 = R X_cam1 + t, with X_cam1 back-projected from pixel 1 and its depth
            X1 = z1[:, None] * (np.c_[x1, np.ones(len(x1))] @ np.linalg.inv(r.K1).T)
            h2 = (X1 @ r.R.T + r.t) @ r.K2.T
            np.testing.assert_allclose(h2[:, :2] / h2[:, 2:], x2, atol=1e-8)
            assert np.linalg.norm(r.F) == pytest.approx(1.0)
            assert r.extra["baseline_m"] == pytest.approx(np.linalg.norm(r.t))
            assert r.image1 == (root / f"sequences/01/image_{c1}/{i:06d}.png").resolve()
            assert r.image2 == (root / f"sequences/01/image_{c2}/{j:06d}.png").resolve()

    def test_stereo_and_cross_conventions(self, root):
        """Stereo: R = I, t = (−b, 0, 0), F ∝ [[0,0,0],[0,0,1],[0,−1,0]]; cross: t_temporal − (b, 0, 0)."""
        recs = ko.kitti_odometry_pairs(root, "01", modes=("temporal", "cross", "stereo"), gaps=(1,), min_baseline=0.0)
        by = {(r.extra["mode"], r.extra["frame"], r.extra["frame2"]): r for r in recs}
        assert [m for m, *_ in by] == ["temporal"] * 4 + ["cross"] * 4 + ["stereo"] * 5  # mode, frame order
        for k in range(5):
            s = by[("stereo", k, k)]
            np.testing.assert_allclose(s.R, np.eye(3), atol=0)
            np.testing.assert_allclose(s.t, [-BASELINE, 0, 0], atol=1e-15)
            F = s.F / np.abs(s.F).max()
            E = np.array([[0.0, 0, 0], [0, 0, 1], [0, -1, 0]])
            assert min(np.abs(F - E).max(), np.abs(F + E).max()) < 1e-12
            assert s.extra["gap"] == 0 and s.extra["rot_deg"] == 0.0
        for k in range(4):
            t, c = by[("temporal", k, k + 1)], by[("cross", k, k + 1)]
            np.testing.assert_allclose(c.R, t.R, atol=0)
            np.testing.assert_allclose(c.t, t.t - [BASELINE, 0, 0], atol=1e-14)
        # the relative pose of the camera-to-world poses, T_j⁻¹ T_i
        r = by[("temporal", 0, 1)]
        np.testing.assert_allclose(r.R, POSES[1][:3, :3].T, atol=1e-15)
        np.testing.assert_allclose(r.t, -POSES[1][:3, :3].T @ POSES[1][:3, 3], atol=1e-15)
        extra = dict(r.extra)
        rot = extra.pop("rot_deg")
        assert extra == {"source": "kitti_odometry", "mode": "temporal", "sequence": "01", "frame": 0, "frame2": 1,
                         "cam1": 0, "cam2": 0, "gap": 1, "time1": 0.0, "time2": 0.103,
                         "baseline_m": pytest.approx(math.sqrt(0.05**2 + 0.02**2 + 1.0))}
        assert rot == pytest.approx(math.degrees(math.acos((np.trace(POSES[1][:3, :3]) - 1) / 2)))

    def test_filters(self, root, caplog):
        def pairs(**kw):
            recs = ko.kitti_odometry_pairs(root, 1, modes=("temporal",), gaps=(1, 2), **kw)
            return [(r.extra["frame"], r.extra["frame2"]) for r in recs]

        everything = [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
        assert pairs(min_baseline=0.0) == everything
        with caplog.at_level(logging.INFO, logger="fmat_jax.data.kitti_odometry"):
            assert pairs() == [p for p in everything if p != (2, 3)]  # standing still: |t| = 0
        assert "left out 1 of 7 pairs" in caplog.text
        base = {p: np.linalg.norm(POSES[p[0]][:3, 3] - POSES[p[1]][:3, 3]) for p in everything}
        assert pairs(min_baseline=0.9) == [p for p in everything if base[p] >= 0.9]
        assert pairs(min_baseline=0.0, max_baseline=1.1) == [p for p in everything if base[p] <= 1.1]
        # rotations: (0,1) ≈ 2°, (1,2) (1,3) ≈ 10°, (0,2) ≈ 12°, (2,4) (3,4) ≈ 1°, (2,3) 0°
        assert pairs(min_baseline=0.0, min_rotation_deg=5.0) == [(0, 2), (1, 2), (1, 3)]
        assert pairs(min_baseline=0.0, max_rotation_deg=5.0) == [(0, 1), (2, 3), (2, 4), (3, 4)]
        assert pairs(frames=[1], min_baseline=0.0) == [(1, 2), (1, 3)]

    def test_missing_inputs(self, root, tmp_path):
        s = root / "sequences/01"
        (s / "image_1" / "000002.png").unlink()
        recs = ko.kitti_odometry_pairs(root, 1, modes=("cross", "stereo"), gaps=(1,), min_baseline=0.0)
        assert [(r.extra["mode"], r.extra["frame"]) for r in recs] == [("cross", 0), ("cross", 2), ("cross", 3),
                                                                        ("stereo", 0), ("stereo", 1), ("stereo", 3),
                                                                        ("stereo", 4)]
        _write_sequence(tmp_path, "04", cams=(0, 1))
        with pytest.raises(FileNotFoundError, match=r"no images \(%06d.png\) in image_3"):
            ko.kitti_odometry_pairs(tmp_path, 4, modes=("stereo",), cams=(0, 3))
        (root / "poses" / "01.txt").unlink()
        with pytest.raises(FileNotFoundError, match=r"poses file not found: .*poses/01.txt"):
            ko.kitti_odometry_pairs(root, 1)
        _write_sequence(tmp_path, "05", times=TIMES[:4])
        with pytest.raises(ValueError, match=r"times.txt has 4 times but .*05.txt has 5 poses"):
            ko.kitti_odometry_pairs(tmp_path, 5)
        _write_sequence(tmp_path, "06", calib="\n".join(CALIB.splitlines()[:2]))
        assert ko.kitti_odometry_pairs(tmp_path, 6, modes=("stereo",))  # P2..Tr are not needed for 0/1
        with pytest.raises(ValueError, match=r"calib.txt: missing key\(s\) \['P2'\]"):
            ko.kitti_odometry_pairs(tmp_path, 6, cam=2)

    def test_bad_arguments(self, root):
        with pytest.raises(ValueError,
                           match=r"modes: expected a non-empty subset of \['temporal', 'cross', 'stereo'\]"):
            ko.kitti_odometry_pairs(root, 1, modes=("forward",))
        with pytest.raises(ValueError, match=r"gaps: expected frame gaps >= 1, got \[0\]"):
            ko.kitti_odometry_pairs(root, 1, gaps=(0,))
        with pytest.raises(ValueError, match=r"frames: expected frame numbers in 0..4"):
            ko.kitti_odometry_pairs(root, 1, frames=[7])


def _cfg(tmp_path, **kw):
    ml_collections = pytest.importorskip("ml_collections")
    base = dict(source="kitti_odometry", root=str(tmp_path), mode="temporal", min_baseline=0.0,
                cache_dir=str(tmp_path / "cache"), progress=False)
    return ml_collections.ConfigDict(dict(base, **kw))


def test_source_whole_sequences(tmp_path):
    """load_splits('kitti_odometry') with sequences_<split>: whole sequences, GT matches computed."""
    from fmat_jax.data.sources import load_splits

    for seq in ("00", "02", "07"):
        _write_sequence(tmp_path, seq, cams=(0, 1))
    s = load_splits(_cfg(tmp_path, sequences_train=("00", "02"), sequences_test=(7,), mode="temporal+stereo",
                         frame_gaps=(1,)))
    assert {k: sorted({r.extra["sequence"] for r in v}) for k, v in s.items()} == {"train": ["00", "02"], "val": [],
                                                                                  "test": ["07"]}
    assert len(s["test"]) == 4 + 5 and {r.extra["mode"] for r in s["test"]} == {"temporal", "stereo"}
    assert all(r.matches is not None and r.matches.is_file() for v in s.values() for r in v)
    s = load_splits(_cfg(tmp_path, sequences={"val": ["02"]}, step=2))  # a dict, and frame_gaps () → (step,)
    assert s["train"] == [] and [(r.extra["frame"], r.extra["frame2"]) for r in s["val"]] == [(0, 2), (1, 3), (2, 4)]
    with pytest.raises(ValueError, match=r"data.sequences and data.sequences_<split>: expected one of the two"):
        load_splits(_cfg(tmp_path, sequences=("00",), sequences_val=("02",)))
    with pytest.raises(ValueError, match=r"data.mode: expected distinct modes among \['temporal', 'cross', 'stereo'\] "
                                         r"joined by '\+', got 'temporal\+forward'"):
        load_splits(_cfg(tmp_path, sequences=("00",), mode="temporal+forward"))


def test_source_split_by_time(tmp_path):
    """A list of sequences: each cut in time at split_fractions, pairs across a cut left out."""
    from fmat_jax.data.sources import load_splits

    poses = [_T(np.eye(3), (0.0, 0.0, 1.0 * k)) for k in range(10)]
    _write_sequence(tmp_path, "03", poses=poses, times=[0.1 * k for k in range(10)], cams=(0,))
    cfg = _cfg(tmp_path, sequences=(3,), split_fractions=(0.6, 0.2, 0.2), frame_gaps=(1,))
    s = load_splits(cfg)
    # cuts at 0.54 s and 0.72 s: frames 0–5 train, 6–7 val, 8–9 test
    assert ({k: [r.extra["frame"] for r in v] for k, v in s.items()}
            == {"train": [0, 1, 2, 3, 4], "val": [6], "test": [8]})
    cfg.split_margin_s = 0.1  # frames 6 (0.06 s after the cut) and 8 (0.08 s) belong to no split
    s = load_splits(cfg)
    assert {k: [r.extra["frame"] for r in v] for k, v in s.items()} == {"train": [0, 1, 2, 3, 4], "val": [], "test": []}
    with pytest.raises(ValueError, match=r"data.sequences \(or data.sequences_train / _val / _test\): required"):
        load_splits(_cfg(tmp_path))
