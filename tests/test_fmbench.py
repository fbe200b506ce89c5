"""Tests of fmat_jax.data.fmbench on a fixture in FM-Bench's exact layout."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from _reference import fundamental_from_pose, maxabs
from fmat_jax.data.fmbench import read_fmbench
from fmat_jax.data.npgeom import symmetric_epipolar_sq

K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])  # TUM freiburg1


def _pose(seed: int):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=3) * 0.05
    R = cv2.Rodrigues(a)[0]
    t = rng.normal(size=3)
    return R, t / np.linalg.norm(t) * 0.3


def _F(R, t):
    return maxabs(fundamental_from_pose(K, K, R, t))


def _write_dataset(root: Path, pairs: list[tuple[str, int, int, np.ndarray]]) -> Path:
    """pairs: (subset, l, r, F); writes pairs_with_gt.txt, pairs_which_dataset.txt and JPEGs."""
    d = root / "TUM"
    rng = np.random.default_rng(0)
    for subset, l, r, _ in pairs:
        (d / subset / "Images").mkdir(parents=True, exist_ok=True)
        for i in (l, r):
            img = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
            assert cv2.imwrite(str(d / subset / "Images" / f"{i:08d}.jpg"), img)
    with (d / "pairs_with_gt.txt").open("w") as f:
        for _, l, r, F in pairs:
            f.write(f"{l} {r} " + " ".join(f"{v:.15e}" for v in F.ravel()) + "\n")
    (d / "pairs_which_dataset.txt").write_text("".join(f"{s}/\n" for s, *_ in pairs))
    return d


@pytest.fixture
def dataset(tmp_path):
    pairs = [("rgbd_dataset_freiburg1_desk", 1, 12, _F(*_pose(1))),
             ("rgbd_dataset_freiburg1_desk", 5, 31, _F(*_pose(2))),
             ("rgbd_dataset_freiburg2_xyz", 100, 7, _F(*_pose(3)))]
    return _write_dataset(tmp_path, pairs), pairs


def test_reads_pairs(dataset):
    d, pairs = dataset
    recs = read_fmbench(d)
    assert len(recs) == 3
    for rec, (subset, l, r, F) in zip(recs, pairs):
        assert rec.image1 == (d / subset / "Images" / f"{l:08d}.jpg").resolve()
        assert rec.image2 == (d / subset / "Images" / f"{r:08d}.jpg").resolve()
        np.testing.assert_allclose(rec.F, F, rtol=1e-14)  # row-major, as written
        assert rec.extra["subset"] == subset and rec.extra["l"] == l and rec.extra["dataset"] == "TUM"
    assert [r.extra["pair"] for r in recs] == [0, 1, 2]


def test_convention_right_transpose_F_left(dataset):
    """x_rᵀ F x_l = 0: points projected into the left (image 1) and right (image 2) cameras."""
    d, _ = dataset
    R, t = _pose(1)
    rng = np.random.default_rng(5)
    X = np.c_[rng.uniform(-1, 1, 30), rng.uniform(-1, 1, 30), rng.uniform(2, 5, 30)]
    xl = X @ K.T
    xl = xl[:, :2] / xl[:, 2:]
    xr = (X @ R.T + t) @ K.T
    xr = xr[:, :2] / xr[:, 2:]
    rec = read_fmbench(d)[0]
    assert symmetric_epipolar_sq(rec.F, xl, xr).max() < 1e-12
    assert symmetric_epipolar_sq(rec.F.T, xl, xr).max() > 1e-3  # the transpose would be wrong


def test_one_based(dataset):
    d, _ = dataset
    F1 = read_fmbench(d)[0].F  # pretend it is in 1-based (Matlab) pixels
    F0 = read_fmbench(d, one_based=True)[0].F
    rng = np.random.default_rng(0)
    x1 = rng.uniform(0, 600, (10, 2))
    # a 1-based pair (x1 + 1, x2 + 1) satisfying F1 maps to a 0-based pair satisfying F0
    l2 = np.c_[x1 + 1, np.ones(10)] @ F1.T
    xs = rng.uniform(0, 600, 10)
    x2_1b = np.c_[xs, -(l2[:, 0] * xs + l2[:, 2]) / l2[:, 1]]
    assert symmetric_epipolar_sq(F1, x1 + 1, x2_1b).max() < 1e-12
    assert symmetric_epipolar_sq(F0, x1, x2_1b - 1).max() < 1e-12


@pytest.mark.parametrize(
    "gt_line, pattern",
    [
        ("1 12 1 2 3 4 5 6 7 8", r"line 2: expected 11 numbers \(l r F11 … F33\), got 10"),
        ("1 12 1 2 3 4 5 x 7 8 9", r"line 2: non-numeric value"),
        ("1.5 12 1 2 3 4 5 6 7 8 9", r"line 2: image indices must be non-negative integers"),
        ("1 12 0 0 0 0 0 0 0 0 0", r"line 2: F must be finite and not all zero"),
        ("1 12 1 2 3 4 5 6 7 8 nan", r"line 2: F must be finite"),
    ],
)
def test_line_errors(dataset, gt_line, pattern):
    d, _ = dataset
    lines = (d / "pairs_with_gt.txt").read_text().splitlines()
    lines[1] = gt_line
    (d / "pairs_with_gt.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=pattern) as info:
        read_fmbench(d)
    assert "pairs_with_gt.txt" in str(info.value)


def test_file_errors(dataset, tmp_path):
    d, _ = dataset
    with pytest.raises(FileNotFoundError, match="pairs_with_gt.txt"):
        read_fmbench(tmp_path / "nothing")
    (d / "pairs_which_dataset.txt").write_text("rgbd_dataset_freiburg1_desk/\n")
    with pytest.raises(ValueError, match=r"has 3 pairs but .*pairs_which_dataset.txt has 1 lines"):
        read_fmbench(d)
    (d / "pairs_which_dataset.txt").write_text("rgbd_dataset_freiburg1_desk/\n" * 3)
    with pytest.raises(FileNotFoundError, match=r"line 3 \(subset 'rgbd_dataset_freiburg1_desk/'.*00000100.jpg"):
        read_fmbench(d)
    assert len(read_fmbench(d, check_files=False)) == 3
    (d / "pairs_with_gt.txt").write_text("\n")
    with pytest.raises(ValueError, match="no pairs"):
        read_fmbench(d)


def test_fmbench_source_splits_by_subset(dataset, tmp_path):
    ml_collections = pytest.importorskip("ml_collections")
    from fmat_jax.data.sources import load_splits

    d, _ = dataset
    cfg = ml_collections.ConfigDict(dict(source="fmbench", root=str(d.parent), dataset="TUM",
                                         cache_dir=str(tmp_path / "c"), progress=False))
    s = load_splits(cfg)
    assert len(s["test"]) == 3 and s["train"] == [] and s["val"] == []
    assert all(r.extra["gt_matches"] == 0 and r.extra["gt_matches_short"] for r in s["test"])  # noise images
    cfg.split_fractions = (0.5, 0.0, 0.5)
    s = load_splits(cfg)
    assert {r.extra["subset"] for r in s["train"]} == {"rgbd_dataset_freiburg1_desk"}
    assert {r.extra["subset"] for r in s["test"]} == {"rgbd_dataset_freiburg2_xyz"}
