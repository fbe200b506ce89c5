"""Tests of fmat_jax.data.manifest: PairRecord, read/write round trip, every validation error."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from _reference import skew
from fmat_jax.data import manifest
from fmat_jax.data.manifest import PairRecord, load_matches, read_manifest, write_manifest

REALDATA_CANDIDATES = [
    Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "pairs.jsonl",
    Path("/work/shared/realdata/pairs.jsonl"),
]

F0 = [[0.0, -1e-3, 0.2], [1e-3, 0.0, -0.5], [-0.2, 0.5, 0.0]]  # [e]x: a rank-2 F (pure translation)


def _png(path: Path, h: int = 6, w: int = 8, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)
    assert cv2.imwrite(str(path), img)
    return path


@pytest.fixture
def pair_dir(tmp_path: Path) -> Path:
    _png(tmp_path / "img" / "a.png", seed=1)
    _png(tmp_path / "img" / "b.png", seed=2)
    pts = np.arange(10, dtype=np.float32).reshape(5, 2)
    np.savez(tmp_path / "img" / "m.npz", points1=pts, points2=pts + 1)
    return tmp_path


def _line(**kw) -> dict:
    obj = {"image1": "img/a.png", "image2": "img/b.png", "F": F0}
    obj.update(kw)
    return {k: v for k, v in obj.items() if v is not None}


def _write_lines(path: Path, objs: list) -> Path:
    with path.open("w") as f:
        for o in objs:
            f.write((o if isinstance(o, str) else json.dumps(o)) + "\n")
    return path


class TestPairRecord:
    def test_converts_and_validates(self, tmp_path):
        r = PairRecord(image1="a.png", image2=tmp_path / "b.png", F=F0, t=[[1.0], [2.0], [3.0]], R=np.eye(3))
        assert isinstance(r.image1, Path) and r.F.dtype == np.float64 and r.t.shape == (3,)
        assert not r.has_pose  # no K
        with pytest.raises(ValueError, match=r"F: expected shape \(3, 3\), got \(2, 2\)"):
            PairRecord(image1="a", image2="b", F=np.eye(2))
        with pytest.raises(ValueError, match="non-zero"):
            PairRecord(image1="a", image2="b", F=np.zeros((3, 3)))
        with pytest.raises(ValueError, match="finite"):
            PairRecord(image1="a", image2="b", F=[[np.nan, 0, 0], [0, 1, 0], [0, 0, 1]])
        with pytest.raises(ValueError, match="R and t"):
            PairRecord(image1="a", image2="b", F=F0, R=np.eye(3))

    def test_frozen(self):
        r = PairRecord(image1="a", image2="b", F=F0)
        with pytest.raises(AttributeError):
            r.F = np.eye(3)  # type: ignore[misc]


class TestRoundTrip:
    def test_write_then_read(self, pair_dir, tmp_path):
        K = np.array([[500.0, 0, 320.1], [0, 501.0, 240.2], [0, 0, 1]])
        t = np.array([0.1, 0.2, 1 / 3])
        F = 123.4 * np.linalg.inv(K).T @ skew(t) @ np.linalg.inv(K)  # the pose's F (R = I), any scale
        recs = [
            PairRecord(image1=pair_dir / "img/a.png", image2=pair_dir / "img/b.png", F=F, K1=K, K2=K,
                       R=np.eye(3), t=[0.1, 0.2, 1 / 3], matches=pair_dir / "img/m.npz",
                       extra={"set": "x", "frame": np.int64(3), "arr": np.arange(3)}),
            PairRecord(image1=pair_dir / "img/b.png", image2=pair_dir / "img/a.png", F=F0),
        ]
        out = write_manifest(tmp_path / "sub" / "pairs.jsonl", recs)
        text = out.read_text()
        assert "../img/a.png" in text and str(pair_dir) not in text  # relative paths
        back = read_manifest(out)
        assert len(back) == 2
        np.testing.assert_array_equal(back[0].F, F)  # exact float64 round trip
        np.testing.assert_array_equal(back[0].K1, K)
        np.testing.assert_array_equal(back[0].t, [0.1, 0.2, 1 / 3])
        assert back[0].image1 == (pair_dir / "img/a.png").resolve()
        assert back[0].matches == (pair_dir / "img/m.npz").resolve()
        assert back[0].extra == {"set": "x", "frame": 3, "arr": [0, 1, 2]}
        assert back[0].has_pose and not back[1].has_pose and back[1].matches is None
        assert [p.name for p in out.parent.iterdir()] == ["pairs.jsonl"]  # no temp file left

    def test_write_is_atomic_on_failure(self, pair_dir, tmp_path):
        path = tmp_path / "pairs.jsonl"
        path.write_text("old\n")
        bad = PairRecord(image1=pair_dir / "img/a.png", image2=pair_dir / "img/b.png", F=F0, extra={"x": object()})
        with pytest.raises(ValueError, match="not JSON-serializable"):
            write_manifest(path, [bad])
        assert path.read_text() == "old\n"
        clash = PairRecord(image1="a", image2="b", F=F0, extra={"F": 1})
        with pytest.raises(ValueError, match="clash"):
            write_manifest(path, [clash])
        assert sorted(p.name for p in tmp_path.iterdir()) == ["img", "pairs.jsonl"]


class TestReadErrors:
    def test_missing_manifest(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="manifest not found"):
            read_manifest(tmp_path / "nope.jsonl")

    def test_blank_lines_skipped(self, pair_dir):
        m = _write_lines(pair_dir / "m.jsonl", [_line(), "", "   ", _line()])
        assert len(read_manifest(m)) == 2

    @pytest.mark.parametrize(
        "bad, exc, pattern",
        [
            ('{"image1": "img/a.png",', ValueError, r"line 2: invalid JSON"),
            ("[1, 2]", ValueError, r"line 2: expected a JSON object, got list"),
            ({"image1": "img/a.png", "F": F0}, ValueError, r"line 2: missing key\(s\) \['image2'\]"),
            (_line(F=[[1, 0], [0, 1]]), ValueError, r"line 2: field F: expected shape \(3, 3\), got \(2, 2\)"),
            (_line(F=[[0, 0, 0]] * 3), ValueError, r"line 2: field F: expected a non-zero matrix"),
            (_line(F="[[1]]"), ValueError, r"line 2: field F"),
            (_line(K1=[[1, 0, 0], [0, 1, 0]]), ValueError, r"line 2: field K1: expected shape \(3, 3\)"),
            (_line(K2=[[1, 0, 0], [0, 1, 0], [0, 0, 1, 2]]), ValueError, r"line 2: field K2"),
            (_line(R=np.eye(3).tolist(), t=[1, 2]), ValueError, r"line 2: field t: expected shape \(3,\), got \(2,\)"),
            (_line(R=np.eye(3).tolist()), ValueError, r"line 2: field R and t: expected both or neither"),
            (_line(image1=""), ValueError, r"line 2: field 'image1': expected a non-empty path"),
            (_line(image2=3), ValueError, r"line 2: field 'image2'"),
            (_line(image1="img/missing.png"), FileNotFoundError,
             r"line 2: field 'image1': file not found: .*missing.png"),
            (_line(matches="img/none.npz"), FileNotFoundError, r"line 2: field 'matches': file not found: .*none.npz"),
        ],
    )
    def test_errors_name_line_and_field(self, pair_dir, bad, exc, pattern):
        m = _write_lines(pair_dir / "m.jsonl", [_line(), bad])
        with pytest.raises(exc, match=pattern) as info:
            read_manifest(m)
        assert "m.jsonl" in str(info.value)

    def test_nan_json_is_rejected(self, pair_dir):
        m = pair_dir / "m.jsonl"
        m.write_text('{"image1": "img/a.png", "image2": "img/b.png", "F": [[NaN, 0, 0], [0, 1, 0], [0, 0, 1]]}\n')
        with pytest.raises(ValueError, match=r"line 1: field F: expected finite"):
            read_manifest(m)

    def test_check_files_off(self, pair_dir):
        m = _write_lines(pair_dir / "m.jsonl", [_line(image1="img/missing.png")])
        assert read_manifest(m, check_files=False)[0].image1.name == "missing.png"

    def test_absolute_paths_kept(self, pair_dir, tmp_path):
        m = _write_lines(tmp_path / "elsewhere.jsonl", [_line(image1=str(pair_dir / "img/a.png"))])
        assert read_manifest(m)[0].image1 == pair_dir / "img/a.png"


class TestLoadMatches:
    def test_loads(self, pair_dir):
        r = PairRecord(image1="a", image2="b", F=F0, matches=pair_dir / "img/m.npz")
        m = load_matches(r)
        assert m["points1"].shape == (5, 2) and np.all(m["points2"] == m["points1"] + 1)
        assert load_matches(pair_dir / "img/m.npz").keys() == m.keys()

    def test_no_matches_and_missing(self, tmp_path):
        with pytest.raises(ValueError, match="has no 'matches'"):
            load_matches(PairRecord(image1="a", image2="b", F=F0))
        with pytest.raises(FileNotFoundError, match="matches file not found"):
            load_matches(tmp_path / "x.npz")

    @pytest.mark.parametrize(
        "arrays, pattern",
        [
            ({"points1": np.zeros((3, 2))}, r"missing array\(s\) \['points2'\]"),
            ({"points1": np.zeros((3, 3)), "points2": np.zeros((3, 2))},
             r"'points1': expected shape \(N, 2\), got \(3, 3\)"),
            ({"points1": np.zeros((3, 2)), "points2": np.zeros((4, 2))}, r"same length, got 3 and 4"),
            ({"points1": np.zeros((3, 2), int), "points2": np.zeros((3, 2))}, r"'points1': expected a float array"),
            ({"points1": np.full((1, 2), np.inf), "points2": np.zeros((1, 2))}, r"'points1': expected finite"),
            ({"points1": np.zeros((3, 2)), "points2": np.zeros((3, 2)), "depth1": np.zeros(2)},
             r"'depth1': expected shape \(3,\)"),
            ({"points1": np.zeros((3, 2)), "points2": np.zeros((3, 2)), "query1": np.zeros((4, 2))},
             r"expected all of query1"),
            ({"points1": np.zeros((3, 2)), "points2": np.zeros((3, 2)), "query1": np.zeros((4, 2)),
              "query2": np.zeros((4, 2)), "query_visible": np.zeros(5)}, r"'query_visible': expected shape \(4,\)"),
        ],
    )
    def test_validation(self, tmp_path, arrays, pattern):
        p = tmp_path / "bad.npz"
        np.savez(p, **arrays)
        with pytest.raises(ValueError, match=pattern) as info:
            load_matches(p)
        assert "bad.npz" in str(info.value)

    def test_never_unpickles(self, tmp_path):
        p = tmp_path / "obj.npz"
        np.savez(p, points1=np.array([{"a": 1}], dtype=object), points2=np.zeros((1, 2)))
        with pytest.raises(ValueError, match=r"obj\.npz: array 'points1' holds Python objects \(pickled data\)"):
            load_matches(p)

    def test_garbage_and_damaged_files_say_what_they_are(self, tmp_path):
        garbage = tmp_path / "garbage.npz"
        garbage.write_bytes(b"not a zip, just bytes")
        with pytest.raises(ValueError, match=r"garbage\.npz: not an \.npz file .*starts with b'not '") as info:
            load_matches(garbage)
        assert "pickle" not in str(info.value)
        good = tmp_path / "good.npz"
        np.savez(good, points1=np.zeros((50, 2)), points2=np.ones((50, 2)))
        data = good.read_bytes()
        (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
        with pytest.raises(ValueError, match=r"cut\.npz: cannot read as \.npz, the file is damaged"):
            load_matches(tmp_path / "cut.npz")
        np.save(tmp_path / "plain.npy", np.zeros(3))
        with pytest.raises(ValueError, match=r"plain\.npy: not an \.npz file"):
            load_matches(tmp_path / "plain.npy")


def _pose_line(**kw) -> dict:
    """A line whose F is the F of its pose (K1, K2, R, t)."""
    K1 = np.array([[500.0, 0, 320.0], [0, 505.0, 240.0], [0, 0, 1]])
    K2 = np.array([[520.0, 0, 310.0], [0, 515.0, 250.0], [0, 0, 1]])
    c, s = np.cos(0.1), np.sin(0.1)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    t = np.array([0.5, 0.1, 0.05])
    F = np.linalg.inv(K2).T @ skew(t) @ R @ np.linalg.inv(K1)
    obj = {"K1": K1.tolist(), "K2": K2.tolist(), "R": R.tolist(), "t": t.tolist(), "F": (F / np.abs(F).max()).tolist()}
    obj.update(kw)
    return _line(**obj)


class TestGeometryChecks:
    def test_consistent_pose_passes_up_to_scale_and_sign(self, pair_dir):
        F = np.array(_pose_line()["F"])
        m = _write_lines(pair_dir / "m.jsonl", [_pose_line(), _pose_line(F=(-3.7 * F).tolist()), _line()])
        recs = read_manifest(m)
        assert len(recs) == 3 and recs[0].has_pose

    @pytest.mark.parametrize(
        "bad, pattern",
        [
            (_pose_line(K1=[[500.0, 0, 320.0], [0, 505.0, 240.0], [0, 0, 0]]),
             r"field K1: expected an invertible intrinsics matrix, got a singular one"),
            (_pose_line(K2=[[-520.0, 0, 310.0], [0, 515.0, 250.0], [0, 0, 1]]),
             r"field K2: expected positive focal lengths K\[0,0\], K\[1,1\], got -520, 515"),
            (_pose_line(R=(1.01 * np.eye(3)).tolist()), r"field R: expected a rotation .*max\|RᵀR - I\| = 0\.0201"),
            (_pose_line(R=np.diag([1.0, 1.0, -1.0]).tolist()), r"field R: expected a rotation .*det R = -1"),
            (_line(F=[[1e-6, 2e-6, 1e-3], [3e-6, -1e-6, 2e-3], [1e-3, -2e-3, 1.0]]),
             r"field F: expected a fundamental matrix of rank 2 .*got sigma3/sigma1 = "),
            (_pose_line(t=[0.0, 0.5, 0.05]), r"field F: expected the fundamental matrix of the pose .*got distance"),
            (_pose_line(t=[0.0, 0.0, 0.0]), r"field t: expected a non-zero translation"),
        ],
    )
    def test_bad_geometry_names_line_and_field(self, pair_dir, bad, pattern):
        m = _write_lines(pair_dir / "m.jsonl", [_pose_line(), bad])
        with pytest.raises(ValueError, match=r"m\.jsonl line 2: " + pattern):
            read_manifest(m)
        assert len(read_manifest(m, check_geometry_=False)) == 2  # inspectable without the checks

    def test_rank_residual_is_unit_free(self):
        rng = np.random.default_rng(0)
        for _ in range(20):
            K = np.array([[rng.uniform(100, 3000), 0, rng.uniform(0, 2000)],
                          [0, rng.uniform(100, 3000), rng.uniform(0, 2000)], [0, 0, 1]])
            R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            R *= np.sign(np.linalg.det(R))
            F = np.linalg.inv(K).T @ skew(rng.normal(size=3)) @ R @ np.linalg.inv(K)
            assert manifest.f_rank2_residual(F) < 1e-12
            assert manifest.f_rank2_residual(F + 1e-3 * np.linalg.norm(F) * rng.normal(size=(3, 3))) > 1e-5
            # the same geometry with the images resized by a (pixel coordinates times a)
            a = rng.uniform(0.1, 10)
            S = np.diag([1 / a, 1 / a, 1.0])
            assert manifest.f_rank2_residual(S @ F @ S) < 1e-12
            # a rank-3 matrix of pixel scale: the raw sigma3/sigma1 is tiny, the residual is not
            G = np.linalg.inv(K).T @ rng.normal(size=(3, 3)) @ np.linalg.inv(K)
            sv = np.linalg.svd(G, compute_uv=False)
            assert manifest.f_rank2_residual(G) > 100 * sv[2] / sv[0] and manifest.f_rank2_residual(G) > 1e-3


REALDATA_DIR = next((p.parent for p in REALDATA_CANDIDATES if p.is_file()), None)


@pytest.mark.skipif(REALDATA_DIR is None, reason="shared/realdata not present")
@pytest.mark.parametrize("name", ["pairs", "kitti_train", "kitti_val", "kitti_test", "tum_train", "tum_val",
                                  "tum_test", "photos_train"])
def test_every_realdata_manifest_passes_the_geometry_checks(name):
    path = REALDATA_DIR / f"{name}.jsonl"
    if not path.is_file():
        pytest.skip(f"{path} not present")
    recs = read_manifest(path, check_files=False)
    assert recs and all(r.has_pose for r in recs)
    # with a margin: the checks would pass at 100x tighter tolerances
    assert max(manifest.f_rank2_residual(r.F) for r in recs) < manifest.F_RANK_TOL / 100
    assert max(manifest.f_pose_distance(r.F, r.K1, r.K2, r.R, r.t) for r in recs) < manifest.F_POSE_TOL / 100


def test_realdata_manifest_loads():
    path = next((p for p in REALDATA_CANDIDATES if p.is_file()), None)
    if path is None:
        pytest.skip("shared/realdata/pairs.jsonl not present")
    recs = read_manifest(path)
    assert len(recs) == 30
    assert all(r.has_pose and r.image1.is_file() and r.image2.is_file() for r in recs)
    assert {r.extra["set"] for r in recs} == {"strecha_fountain_p11", "middlebury_temple_sr"}
    for r in recs:  # the stored F is the one of the stored pose (up to scale and sign)
        t_x = np.array([[0, -r.t[2], r.t[1]], [r.t[2], 0, -r.t[0]], [-r.t[1], r.t[0], 0]])
        Fp = np.linalg.inv(r.K2).T @ t_x @ r.R @ np.linalg.inv(r.K1)
        a, b = r.F / np.linalg.norm(r.F), Fp / np.linalg.norm(Fp)
        assert min(np.abs(a - b).max(), np.abs(a + b).max()) < 1e-4
    assert os.path.isabs(recs[0].image1)
