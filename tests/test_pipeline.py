"""Tests of SIFT features, GT matches, the example/batch pipeline and config sources."""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from _reference import skew
from fmat_jax.data import batching, examples
from fmat_jax.data import gt_matches as gtm
from fmat_jax.data.features import read_gray, sift_matches, to_uint8_gray
from fmat_jax.data.manifest import PairRecord, load_matches, read_manifest, write_manifest
from fmat_jax.data.npgeom import rescale_fundamental_np, resize_matrix_np, symmetric_epipolar_sq

REALDATA = [Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "pairs.jsonl",
            Path("/work/shared/realdata/pairs.jsonl")]


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """Multi-scale smooth noise, uint8: plenty of distinctive SIFT features."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for s in (3, 6, 12, 24):
        n = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC) * s
    img -= img.min()
    return (img / img.max() * 255).astype(np.uint8)


def _apply_h(H, p):
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:]


A = np.deg2rad(6.0)
HOMOG = np.array([[0.95 * np.cos(A), -0.95 * np.sin(A), 20.0],
                  [0.95 * np.sin(A), 0.95 * np.cos(A), -5.0],
                  [1e-5, 2e-5, 1.0]])


def homography_pair(h=180, w=240, outliers=False):
    """img2 = img1 warped by HOMOG; with ``outliers`` an unrelated patch sits at different places."""
    img1 = texture(h, w, 0)
    img2 = cv2.warpPerspective(img1, HOMOG, (w, h), flags=cv2.INTER_LINEAR)
    if outliers:
        patch = texture(50, 70, 7)
        img1[10:60, 150:220] = patch
        img2[115:165, 10:80] = patch
    return img1, img2


# ----------------------------------------------------------------------------- features


class TestSiftMatches:
    def test_homography_pair(self):
        img1, img2 = homography_pair(240, 320)
        p1, p2, score = sift_matches(img1, img2)
        assert p1.shape == p2.shape == (len(score), 2) and p1.dtype == np.float64
        assert len(score) > 100
        err = np.linalg.norm(_apply_h(HOMOG, p1) - p2, axis=1)
        assert np.median(err) < 0.3 and np.mean(err < 1.5) > 0.95
        assert np.all(np.diff(score) >= 0) and np.all(score < 0.8)

    def test_deterministic_and_input_types(self):
        img1, img2 = homography_pair()
        a = sift_matches(img1, img2)
        b = sift_matches(img1, img2)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        f = sift_matches(img1.astype(np.float32) / 255.0, np.dstack([img2] * 3))  # float gray, BGR colour
        for x, y in zip(a, f):
            np.testing.assert_array_equal(x, y)

    def test_options(self):
        img1, img2 = homography_pair()
        n = len(sift_matches(img1, img2)[2])
        assert len(sift_matches(img1, img2, ratio=0.5)[2]) < n
        assert len(sift_matches(img1, img2, mutual=True)[2]) <= n
        assert len(sift_matches(img1, img2, max_features=50)[2]) <= 50
        p1, p2, s = sift_matches(np.zeros((40, 40), np.uint8), img2)
        assert p1.shape == (0, 2) and s.shape == (0,)
        with pytest.raises(ValueError, match="ratio"):
            sift_matches(img1, img2, ratio=0.0)
        with pytest.raises(ValueError, match=r"float images must lie in \[0, 1\]"):
            to_uint8_gray(np.full((4, 4), 2.0))

    def test_read_gray(self, tmp_path):
        bgr = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / "c.png"), bgr)
        g = read_gray(tmp_path / "c.png")
        assert g.shape == (5, 7) and g.dtype == np.uint8
        np.testing.assert_array_equal(g, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
        cv2.imwrite(str(tmp_path / "d.png"), (bgr[:, :, 0].astype(np.uint16) * 257))
        assert read_gray(tmp_path / "d.png").dtype == np.uint16
        with pytest.raises(FileNotFoundError, match="nope.png"):
            read_gray(tmp_path / "nope.png")
        (tmp_path / "bad.png").write_bytes(b"garbage")
        with pytest.raises(ValueError, match="cannot decode image: .*bad.png"):
            read_gray(tmp_path / "bad.png")


# ----------------------------------------------------------------------------- GT matches


@pytest.fixture
def homography_record(tmp_path):
    img1, img2 = homography_pair(outliers=True)
    cv2.imwrite(str(tmp_path / "h1.png"), img1)
    cv2.imwrite(str(tmp_path / "h2.png"), img2)
    F = skew([1000.0, 50.0, 1.0]) @ HOMOG  # any F = [e']x H is compatible with the homography
    return PairRecord(image1=tmp_path / "h1.png", image2=tmp_path / "h2.png", F=F, extra={"k": 1})


class TestGtMatches:
    def test_keeps_only_epipolar_consistent(self, homography_record):
        rec = homography_record
        p1, p2, _ = sift_matches(read_gray(rec.image1), read_gray(rec.image2))
        in_patch = (p2[:, 0] < 80) & (p2[:, 1] > 115)
        assert in_patch.sum() >= 5  # the fixture does produce outliers
        m = gtm.gt_matches_for_pair(rec, threshold=0.1, num=1000)
        d = symmetric_epipolar_sq(rec.F, m["points1"].astype(float), m["points2"].astype(float))
        assert len(d) > 40 and np.all(d < 0.1 + 1e-4)
        assert int(m["num_consistent"]) == len(d) == int(np.sum(symmetric_epipolar_sq(rec.F, p1, p2) < 0.1))
        assert not np.any((m["points2"][:, 0] < 80) & (m["points2"][:, 1] > 115))
        # with the right homography the kept points are true correspondences
        assert np.median(np.linalg.norm(_apply_h(HOMOG, m["points1"].astype(float)) - m["points2"], axis=1)) < 0.3

    def test_sampling_is_seeded(self, homography_record):
        a = gtm.gt_matches_for_pair(homography_record, num=10, seed=0)
        b = gtm.gt_matches_for_pair(homography_record, num=10, seed=0)
        c = gtm.gt_matches_for_pair(homography_record, num=10, seed=1)
        assert a["points1"].shape == (10, 2) and a["points1"].dtype == np.float32
        np.testing.assert_array_equal(a["points1"], b["points1"])
        assert not np.array_equal(a["points1"], c["points1"])

    def test_ensure_caches_and_flags(self, homography_record, tmp_path, monkeypatch, caplog):
        rec = homography_record
        with_matches = PairRecord(image1=rec.image1, image2=rec.image2, F=rec.F, matches=tmp_path / "given.npz")
        cache = tmp_path / "cache"
        out = gtm.ensure_gt_matches([rec, with_matches], cache, num=20, progress=False)
        assert out[1] is with_matches and out[0] is not rec and rec.matches is None
        assert out[0].matches.parent == cache and out[0].extra == {"k": 1, "gt_matches": 20}
        with np.load(out[0].matches, allow_pickle=False) as z:
            assert z["points1"].shape == (20, 2) and z["points1"].dtype == np.float32
        assert [p.suffix for p in cache.iterdir()] == [".npz"]  # no temp files left
        first = load_matches(out[0])

        def boom(*a, **k):
            raise AssertionError("recomputed despite the cache")

        monkeypatch.setattr(gtm, "gt_matches_for_pair", boom)
        again = gtm.ensure_gt_matches([rec], cache, num=20, progress=False)
        assert again[0].matches == out[0].matches
        np.testing.assert_array_equal(load_matches(again[0])["points1"], first["points1"])
        monkeypatch.undo()
        # too few: kept, flagged, warned; a different threshold is a different cache entry
        with caplog.at_level(logging.WARNING, logger="fmat_jax.data.gt_matches"):
            few = gtm.ensure_gt_matches([rec], cache, threshold=1e-12, num=20, progress=False)
        assert few[0].matches != out[0].matches and few[0].extra["gt_matches_short"]
        assert few[0].extra["gt_matches"] < 20 and "fewer than 20" in caplog.text and "h1.png" in caplog.text

    def test_workers_same_result(self, homography_record, tmp_path):
        rec = homography_record
        swapped = PairRecord(image1=rec.image2, image2=rec.image1, F=rec.F.T)
        a = gtm.ensure_gt_matches([rec, swapped], tmp_path / "a", num=15, progress=False)
        b = gtm.ensure_gt_matches([rec, swapped], tmp_path / "b", num=15, progress=False, workers=2)
        for x, y in zip(a, b):
            assert x.matches.name == y.matches.name and x.extra == y.extra
            np.testing.assert_array_equal(load_matches(x)["points2"], load_matches(y)["points2"])

    def test_corrupt_cache_is_recomputed(self, homography_record, tmp_path):
        cache = tmp_path / "cache"
        p = gtm.cache_path(homography_record, cache, num=5)
        cache.mkdir()
        p.write_bytes(b"half-written")
        out = gtm.ensure_gt_matches([homography_record], cache, num=5, progress=False)
        assert out[0].matches == p and load_matches(p)["points1"].shape == (5, 2)

    def test_realdata_pair(self, tmp_path):
        path = next((p for p in REALDATA if p.is_file()), None)
        if path is None:
            pytest.skip("shared/realdata not present")
        rec = next(r for r in read_manifest(path) if r.extra["set"] == "middlebury_temple_sr")
        (out,) = gtm.ensure_gt_matches([rec], tmp_path, progress=False)
        m = load_matches(out)
        assert m["points1"].shape == (40, 2) and int(m["num_consistent"]) >= 40
        assert np.all(symmetric_epipolar_sq(rec.F, m["points1"], m["points2"]) < 0.1 + 1e-3)


# ----------------------------------------------------------------------------- examples

K1 = np.array([[60.0, 0.0, 31.5], [0.0, 58.0, 24.0], [0.0, 0.0, 1.0]])
K2 = np.array([[75.0, 0.0, 40.0], [0.0, 74.0, 29.5], [0.0, 0.0, 1.0]])


def _scene(n: int, seed: int = 0):
    """Calibrated pair: image 1 is 64×48, image 2 is 80×60; exact correspondences."""
    rng = np.random.default_rng(seed)
    R = cv2.Rodrigues(np.array([0.02, -0.1, 0.03]))[0]
    t = np.array([0.5, 0.05, 0.1])
    X = np.c_[rng.uniform(-1, 1, n), rng.uniform(-0.7, 0.7, n), rng.uniform(3, 6, n)]
    x1 = X @ K1.T
    x2 = (X @ R.T + t) @ K2.T
    return R, t, x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:]


def _make_record(d: Path, name: str, n: int = 30, nq: int = 0, seed: int = 0, color=False) -> PairRecord:
    R, t, p1, p2 = _scene(n, seed)
    rng = np.random.default_rng(seed)
    im1 = rng.integers(0, 256, (48, 64, 3) if color else (48, 64), dtype=np.uint8)
    im2 = rng.integers(0, 256, (60, 80), dtype=np.uint8)
    d.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / f"{name}_1.png"), im1)
    cv2.imwrite(str(d / f"{name}_2.png"), im2)
    arrays = dict(points1=p1.astype(np.float32), points2=p2.astype(np.float32))
    if nq:
        _, _, q1, q2 = _scene(nq, seed + 100)
        arrays.update(query1=q1, query2=q2, query_visible=(np.arange(nq) % 3 != 0).astype(np.float32))
    np.savez(d / f"{name}.npz", **arrays)
    F = np.linalg.inv(K2).T @ skew(t) @ R @ np.linalg.inv(K1)
    return PairRecord(image1=d / f"{name}_1.png", image2=d / f"{name}_2.png", F=F, K1=K1, K2=K2, R=R, t=t,
                      matches=d / f"{name}.npz")


@pytest.fixture
def record(tmp_path):
    return _make_record(tmp_path, "p", n=30, nq=12, color=True)


class TestLoadExample:
    def test_shapes_and_dtypes(self, record):
        ex = examples.load_example(record, image_size=(32, 48), num_points=40, num_query=8, index=7)
        expect = {"image1": (32, 48), "image2": (32, 48), "F": (3, 3), "points1": (40, 2), "points2": (40, 2),
                  "points_mask": (40,), "query1": (8, 2), "query2": (8, 2), "query_visible": (8,), "query_mask": (8,),
                  "query_known": (8,),
                  "K1": (3, 3), "K2": (3, 3), "R": (3, 3), "t": (3,), "has_pose": (), "size1": (2,), "size2": (2,),
                  "index": ()}
        assert {k: v.shape for k, v in ex.items()} == expect
        assert all(ex[k].dtype == np.float32 for k in expect if k != "index") and ex["index"].dtype == np.int32
        assert 0.0 <= ex["image1"].min() and ex["image1"].max() <= 1.0
        assert ex["size1"].tolist() == [64, 48] and ex["size2"].tolist() == [80, 60] and int(ex["index"]) == 7
        assert np.abs(ex["F"]).max() == pytest.approx(1.0) and ex["has_pose"] == 1.0

    def test_rescaled_geometry_is_consistent(self, record):
        ex = examples.load_example(record, image_size=(32, 48), num_points=30)
        m = ex["points_mask"] > 0
        d = symmetric_epipolar_sq(ex["F"].astype(float), ex["points1"][m].astype(float), ex["points2"][m].astype(float))
        assert m.sum() == 30 and d.max() < 1e-6
        # the stored F in native pixels would be far off in the resized frame
        assert symmetric_epipolar_sq(record.F, ex["points1"][m], ex["points2"][m]).max() > 1.0
        # explicit pixel map: x' = (x + 0.5) W'/W - 0.5
        native = load_matches(record)
        np.testing.assert_allclose(ex["points1"][0], (native["points1"][0] + 0.5) * [48 / 64, 32 / 48] - 0.5, rtol=1e-6)
        np.testing.assert_allclose(ex["points2"][0], (native["points2"][0] + 0.5) * [48 / 80, 32 / 60] - 0.5, rtol=1e-6)
        # rescaled K, R, t give the same F
        Fk = np.linalg.inv(ex["K2"].astype(float)).T @ skew(ex["t"]) @ ex["R"] @ np.linalg.inv(ex["K1"].astype(float))
        Fk /= np.abs(Fk).max()
        assert min(np.abs(Fk - ex["F"]).max(), np.abs(Fk + ex["F"]).max()) < 1e-5

    def test_matches_geometry_module(self):
        geometry = pytest.importorskip("fmat_jax.geometry")
        F = np.random.default_rng(0).normal(size=(3, 3))
        S1 = resize_matrix_np((1242, 375), (416, 128))
        S2 = resize_matrix_np((640, 480), (416, 128))
        np.testing.assert_allclose(S1, np.asarray(geometry.resize_matrix((1242, 375), (416, 128))), rtol=1e-6)
        np.testing.assert_allclose(rescale_fundamental_np(F, S1, S2),
                                   np.asarray(geometry.rescale_fundamental(F, S1, S2)), rtol=1e-4, atol=1e-6)

    def test_images_resized_with_inter_area(self, record):
        ex = examples.load_example(record, image_size=(24, 32), num_points=4)
        g = cv2.cvtColor(cv2.imread(str(record.image1)), cv2.COLOR_BGR2GRAY).astype(np.float32) / 255
        np.testing.assert_allclose(ex["image1"], cv2.resize(g, (32, 24), interpolation=cv2.INTER_AREA), atol=1e-6)
        same = examples.load_example(record, image_size=(48, 64), num_points=4)  # native size: untouched
        np.testing.assert_allclose(same["image1"], g, atol=1e-7)

    def test_padding_sampling_and_masks(self, record):
        full = examples.load_example(record, (32, 48), num_points=50, num_query=20)
        assert full["points_mask"].sum() == 30 and np.all(full["points1"][30:] == 0)
        assert np.all(full["points_mask"][30:] == 0)
        assert full["query_mask"].sum() == 12 and full["query_visible"].sum() == 8
        first = examples.load_example(record, (32, 48), num_points=10)
        np.testing.assert_array_equal(first["points1"], full["points1"][:10])  # rng=None: stored order
        r1 = examples.load_example(record, (32, 48), num_points=10, rng=np.random.default_rng(3))
        r2 = examples.load_example(record, (32, 48), num_points=10, rng=np.random.default_rng(3))
        np.testing.assert_array_equal(r1["points1"], r2["points1"])
        assert r1["points_mask"].sum() == 10 and not np.array_equal(r1["points1"], first["points1"])
        rows = {tuple(p) for p in full["points1"][:30]}
        assert all(tuple(p) in rows for p in r1["points1"])  # a subset of the GT points, pairs intact
        idx = [np.flatnonzero((full["points1"] == p).all(1))[0] for p in r1["points1"]]
        np.testing.assert_array_equal(r1["points2"], full["points2"][idx])

    def test_no_matches_no_pose(self, record):
        bare = PairRecord(image1=record.image1, image2=record.image2, F=record.F)
        ex = examples.load_example(bare, (32, 48), num_points=5, num_query=3)
        assert ex["points_mask"].sum() == 0 and ex["query_mask"].sum() == 0 and ex["has_pose"] == 0
        np.testing.assert_array_equal(ex["K1"], np.eye(3))

    def test_sift_keys(self, tmp_path):
        img1, img2 = homography_pair()
        cv2.imwrite(str(tmp_path / "a.png"), img1)
        cv2.imwrite(str(tmp_path / "b.png"), img2)
        rec = PairRecord(image1=tmp_path / "a.png", image2=tmp_path / "b.png", F=skew([1000.0, 50.0, 1.0]) @ HOMOG)
        ex = examples.load_example(rec, (90, 120), num_points=4, sift_matches=True, num_sift=64)
        assert ex["sift1"].shape == (64, 2) and ex["sift_mask"].sum() == 64
        S = resize_matrix_np((240, 180), (120, 90))
        Hs = S @ HOMOG @ np.linalg.inv(S)
        err = np.linalg.norm(_apply_h(Hs, ex["sift1"].astype(float)) - ex["sift2"], axis=1)
        assert np.median(err) < 0.3
        assert "sift1" not in examples.load_example(rec, (90, 120), num_points=4)

    def test_load_native(self, record):
        nat = examples.load_native(record)
        assert nat["image1"].shape == (48, 64) and nat["image1"].dtype == np.uint8 and nat["image2"].shape == (60, 80)
        np.testing.assert_array_equal(nat["F"], record.F)
        assert nat["points1"].shape == (30, 2) and nat["points1"].dtype == np.float64 and nat["size2"] == (80, 60)
        assert symmetric_epipolar_sq(nat["F"], nat["points1"], nat["points2"]).max() < 1e-6

    def test_errors(self, record, tmp_path):
        with pytest.raises(ValueError, match=r"different sizes .*p_1.png is \(64, 48\), .*p_2.png is \(80, 60\)"):
            examples.load_example(record, (32, 48), num_points=4, require_same_size=True)
        missing = PairRecord(image1=tmp_path / "gone.png", image2=record.image2, F=record.F)
        with pytest.raises(FileNotFoundError, match="gone.png"):
            examples.load_example(missing, (32, 48), num_points=4)
        (tmp_path / "broken.png").write_bytes(b"\x89PNG broken")
        broken = PairRecord(image1=record.image1, image2=tmp_path / "broken.png", F=record.F)
        with pytest.raises(ValueError, match="broken.png"):
            examples.load_example(broken, (32, 48), num_points=4)
        with pytest.raises(ValueError, match="image_size"):
            examples.load_example(record, (0, 48), num_points=4)


# ----------------------------------------------------------------------------- batches


@pytest.fixture
def split(tmp_path):
    return [_make_record(tmp_path, f"r{i}", n=10 + i, nq=4, seed=i) for i in range(10)]


def _it(records, **kw):
    base = dict(batch_size=4, image_size=(12, 16), num_points=8, num_query=4, seed=5)
    base.update(kw)
    return batching.BatchIterator(records, **base)


def _collect(it, n):
    out = []
    with it:
        for _ in range(n):
            out.append(next(it))
    return out


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


class TestBatchIterator:
    def test_epochs_and_shapes(self, split):
        batches = _collect(_it(split), 6)  # 2 steps per epoch (drop remainder of 10 / 4)
        assert batches[0]["image1"].shape == (4, 12, 16) and batches[0]["F"].shape == (4, 3, 3)
        assert batches[0]["index"].dtype == np.int32 and batches[0]["valid"].tolist() == [1, 1, 1, 1]
        for e in range(3):
            idx = np.concatenate([batches[2 * e]["index"], batches[2 * e + 1]["index"]])
            assert len(set(idx.tolist())) == 8  # no repeats within an epoch
        orders = [tuple(np.concatenate([batches[2 * e]["index"], batches[2 * e + 1]["index"]])) for e in range(3)]
        assert len(set(orders)) == 3  # reshuffled every epoch
        b0 = batches[0]
        for j in range(4):  # each row is the example of its own record
            rec = split[int(b0["index"][j])]
            n = len(load_matches(rec)["points1"])
            assert b0["points_mask"][j].sum() == min(n, 8)

    def test_resume_is_identical(self, split):
        full = _collect(_it(split), 7)
        resumed = _collect(_it(split, start_step=3), 4)
        _assert_batches_equal(full[3:], resumed)
        it = _it(split, cache_mb=0)
        _assert_batches_equal(full[3:], [it.batch_at(s) for s in range(3, 7)])  # no cache: same values
        other = _collect(_it(split, seed=6), 1)
        assert not np.array_equal(other[0]["index"], full[0]["index"]) or not np.array_equal(
            other[0]["points1"], full[0]["points1"])

    def test_cache_bound(self, split):
        it = _it(split, cache_mb=1e-3)  # ~1 kB: nothing fits (each pair is ~3 kB)
        it.batch_at(0)
        assert len(it.cache) == 0
        it = _it(split, cache_mb=64)
        it.batch_at(0)
        it.batch_at(2)  # epoch 1 revisits the records of epoch 0
        assert len(it.cache) >= 4 and it.cache.hits >= 1
        shared = examples.ExampleCache(64)  # shared across iterators: the second one only hits
        a = _it(split, shuffle=False, drop_remainder=False, cache=shared)
        first = list(a)
        misses = shared.misses
        b = _it(split, shuffle=False, drop_remainder=False, cache=shared)
        _assert_batches_equal(first, list(b))
        assert shared.misses == misses and shared.hits >= 10
        c = _it(split, shuffle=False, drop_remainder=False, cache=shared, image_size=(8, 8))
        assert next(c)["image1"].shape == (4, 8, 8) and shared.misses > misses  # other settings, other keys
        c.close()

    def test_process_slices_cover_global_batch_once(self, split):
        g = _it(split, batch_size=4)
        parts = [_it(split, batch_size=4, process_index=p, process_count=2) for p in range(2)]
        for step in range(5):
            glob = g.batch_at(step)
            locs = [p.batch_at(step) for p in parts]
            assert all(len(l["index"]) == 2 for l in locs)
            np.testing.assert_array_equal(np.concatenate([l["index"] for l in locs]), glob["index"])
            np.testing.assert_array_equal(np.concatenate([l["points1"] for l in locs]), glob["points1"])
        with pytest.raises(ValueError, match="divisible by process_count"):
            _it(split, batch_size=3, process_count=2)

    def test_eval_mode_covers_split_once(self, split):
        it = _it(split, shuffle=False, drop_remainder=False)
        assert len(it) == 3 and not it.sample_points
        batches = list(it)
        assert len(batches) == 3
        idx = np.concatenate([b["index"][b["valid"] > 0] for b in batches])
        np.testing.assert_array_equal(idx, np.arange(10))
        assert batches[-1]["valid"].tolist() == [1, 1, 0, 0] and batches[-1]["image1"].shape[0] == 4
        assert it._thread is not None and not it._thread.is_alive()

    def test_worker_exception_propagates(self, split, tmp_path):
        it = _it(split, shuffle=False, drop_remainder=False)
        split[6].image2.unlink()  # in the second batch
        next(it)
        with pytest.raises(FileNotFoundError, match=r"r6_2.png.*pair 6"):
            next(it)
        assert not it._thread.is_alive()
        with pytest.raises(StopIteration):
            next(it)

    def test_early_close_stops_thread(self, split):
        it = _it(split, prefetch=2)
        next(it)
        t = it._thread
        it.close()
        assert not t.is_alive()
        assert not any(th.name.startswith("fmat-batches") and th.is_alive() for th in threading.enumerate())

    def test_workers_same_result(self, split):
        _assert_batches_equal([_it(split).batch_at(1)], [_it(split, num_workers=2).batch_at(1)])

    def test_errors(self, split):
        with pytest.raises(ValueError, match="split 'train' is empty"):
            _it([], name="train")
        with pytest.raises(ValueError, match="fewer than batch_size"):
            _it(split[:3])
        assert len(list(_it(split[:3], shuffle=False, drop_remainder=False))) == 1
        with pytest.raises(TypeError, match="repeats forever"):
            len(_it(split))

    def test_example_options(self, split):
        """The example-building arguments are one frozen, validated ExampleOptions; an example built
        from it by hand is the iterator's row."""
        it = _it(split, num_query=4, roll_deg=10.0, photometric=0.5, shuffle=False)
        opts = it.options
        assert opts == batching.ExampleOptions(image_size=[12, 16], num_points=8, num_query=4, roll_deg=10,
                                               photometric=0.5)
        assert opts.image_size == (12, 16) and isinstance(opts.roll_deg, float) and it.roll_deg == 10.0
        with pytest.raises(dataclasses.FrozenInstanceError):
            opts.num_points = 3
        idx, _ = it.global_indices(1)
        ex = opts.example(opts.prepare(split[idx[2]]), it.seed, 1, 2, idx[2], it.sample_points)
        batch = it.batch_at(1)
        for k, v in ex.items():
            np.testing.assert_array_equal(batch[k][2], v, err_msg=k)
        for bad, msg in ((dict(image_size=(0, 16)), "image_size"), (dict(photometric=1.5), "photometric"),
                         (dict(sparse_query_fraction=-0.1), "sparse_query_fraction"),
                         (dict(roll_deg=float("inf")), "roll_deg")):
            with pytest.raises(ValueError, match=msg):
                batching.ExampleOptions(**{"image_size": (12, 16), "num_points": 8, **bad})


def test_shard_batch(split):
    jax = pytest.importorskip("jax")
    b = _it(split).batch_at(0)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    out = batching.shard_batch(b, sh)
    assert out.keys() == b.keys()
    np.testing.assert_array_equal(np.asarray(out["points1"]), b["points1"])
    assert isinstance(out["F"], jax.Array)


class TestRollCamera2:
    """The roll augmentation makes an exact new pair: F, points, queries and pose all follow."""

    @staticmethod
    def _prepared(record, smooth=True):
        p = examples.prepare_pair(record, (48, 64))
        if smooth:  # a smooth image 2, so that bilinear resampling can be checked pixel-wise
            p["image2"] = texture(48, 64, 3).astype(np.float32) / 255.0
        return p

    @staticmethod
    def _sym(F, a, b):
        return symmetric_epipolar_sq(np.asarray(F, float), np.asarray(a, float), np.asarray(b, float))

    @pytest.mark.parametrize("angle", [-25.0, 7.5, 90.0])
    def test_exact_geometry(self, record, angle):
        p = self._prepared(record)
        r = examples.roll_camera2(p, angle)
        assert len(r["points1"]) == len(r["points2"]) > 0
        assert self._sym(r["F"], r["points1"], r["points2"]).max() < 1e-8  # the points satisfy the new F
        assert np.abs(r["F"]).max() == pytest.approx(1.0)
        # the new pose gives the new F (K1, K2 unchanged); R' = Rz R is still a rotation
        Fk = np.linalg.inv(r["K2"]).T @ skew(r["t"]) @ r["R"] @ np.linalg.inv(r["K1"])
        Fk /= np.abs(Fk).max()
        assert min(np.abs(Fk - r["F"]).max(), np.abs(Fk + r["F"]).max()) < 1e-9
        np.testing.assert_allclose(r["R"] @ r["R"].T, np.eye(3), atol=1e-12)
        np.testing.assert_array_equal(r["image1"], p["image1"])
        # kept image-2 points are inside the image; image 1's points are a subset, in order
        x, y = r["points2"][:, 0], r["points2"][:, 1]
        assert (x >= -0.5).all() and (x < 63.5).all() and (y >= -0.5).all() and (y < 47.5).all()
        rows = [np.flatnonzero((p["points1"] == q).all(1))[0] for q in r["points1"]]
        assert rows == sorted(rows)
        # the image moved with the points: image 2 at the old point = new image 2 at the new point
        c, s = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
        Hm = r["K2"] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.linalg.inv(r["K2"])
        np.testing.assert_allclose(r["points2"], _apply_h(Hm, p["points2"][rows]), atol=1e-9)
        inner = (x > 2) & (x < 61) & (y > 2) & (y < 45)
        inner &= ((p["points2"][rows] > 2) & (p["points2"][rows] < [61, 45])).all(1)
        sample = lambda img, q: cv2.remap(img, q[:, :1].astype(np.float32), q[:, 1:].astype(np.float32),  # noqa: E731
                                          cv2.INTER_LINEAR)[:, 0]
        assert inner.sum() >= 3
        if inner.any():
            np.testing.assert_allclose(sample(r["image2"], r["points2"][inner]),
                                       sample(p["image2"], p["points2"][rows][inner]), atol=0.03)

    def test_zero_and_inverse(self, record):
        p = self._prepared(record)
        same = examples.roll_camera2(p, 0.0)
        for k in p:
            assert same[k] is p[k]
        before = {k: np.copy(v) for k, v in p.items() if isinstance(v, np.ndarray)}
        back = examples.roll_camera2(examples.roll_camera2(p, 12.0), -12.0)
        np.testing.assert_allclose(back["F"], p["F"], atol=1e-12)
        np.testing.assert_allclose(back["R"], p["R"], atol=1e-12)
        for k, v in before.items():  # the input (a cached example) was not modified
            np.testing.assert_array_equal(p[k], v, err_msg=k)

    def test_without_intrinsics_rolls_about_the_centre(self, record):
        p = self._prepared(record)
        p.update(K1=None, K2=None, R=None, t=None, has_pose=False)
        r = examples.roll_camera2(p, 30.0)
        assert self._sym(r["F"], r["points1"], r["points2"]).max() < 1e-8
        assert r["R"] is None and r["t"] is None
        # the image centre is the fixed point of the roll; a point right of it goes down (clockwise)
        p.update(points1=np.zeros((2, 2)), points2=np.array([[31.5, 23.5], [41.5, 23.5]]))
        r = examples.roll_camera2(p, 90.0)
        np.testing.assert_allclose(r["points2"], [[31.5, 23.5], [31.5, 33.5]], atol=1e-9)

    def test_points_leaving_the_image(self, record):
        p = self._prepared(record)
        p["points1"] = np.array([[10.0, 10.0], [20.0, 20.0]])
        p["points2"] = np.array([[31.5, 23.5], [1.0, 1.0]])  # the principal point stays; a corner leaves
        p["query1"] = p["points1"].copy()
        p["query2"] = p["points2"].copy()
        p["query_visible"] = np.array([1.0, 1.0])
        p["K2"] = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
        r = examples.roll_camera2(p, 45.0)
        np.testing.assert_allclose(r["points2"], [[31.5, 23.5]], atol=1e-9)
        np.testing.assert_array_equal(r["points1"], [[10.0, 10.0]])
        assert r["query_visible"].tolist() == [1.0, 0.0] and len(r["query2"]) == 2

    def test_batches(self, split):
        plain = _it(split).batch_at(2)
        rolled = _it(split, roll_deg=20.0).batch_at(2)
        np.testing.assert_array_equal(rolled["image1"], plain["image1"])
        np.testing.assert_array_equal(rolled["index"], plain["index"])
        assert not np.allclose(rolled["F"], plain["F"]) and not np.allclose(rolled["image2"], plain["image2"])
        for j in range(4):  # every example is still an exact pair
            m = rolled["points_mask"][j] > 0
            assert m.any() and self._sym(rolled["F"][j], rolled["points1"][j][m], rolled["points2"][j][m]).max() < 1e-6
        # a pure function of (seed, step): a second iterator and a resumed one give the same batch
        np.testing.assert_array_equal(_it(split, roll_deg=20.0).batch_at(2)["image2"], rolled["image2"])
        _assert_batches_equal(_collect(_it(split, roll_deg=20.0), 4)[2:],
                              _collect(_it(split, roll_deg=20.0, start_step=2), 2))
        _assert_batches_equal([_it(split, roll_deg=0.0).batch_at(2)], [plain])
        for bad in (-1.0, float("nan"), 181.0):
            with pytest.raises(ValueError, match=r"roll_deg \(data.augment_roll_deg\): expected degrees in \[0, 180\]"):
                _it(split, roll_deg=bad)


# ----------------------------------------------------------------------------- sources


class TestSources:
    def test_manifest_source(self, split, tmp_path):
        ml_collections = pytest.importorskip("ml_collections")
        from fmat_jax.data.sources import load_splits

        write_manifest(tmp_path / "train.jsonl", split[:6])
        bare = [PairRecord(image1=r.image1, image2=r.image2, F=r.F) for r in split[6:]]
        write_manifest(tmp_path / "test.jsonl", bare)
        cfg = ml_collections.ConfigDict(dict(source="manifest", manifest_train=str(tmp_path / "train.jsonl"),
                                             manifest_val="", manifest_test=str(tmp_path / "test.jsonl"),
                                             cache_dir=str(tmp_path / "cache"), num_train=4, progress=False))
        s = load_splits(cfg, require=("train",))
        assert len(s["train"]) == 4 and s["val"] == [] and len(s["test"]) == 4
        assert [r.matches.name for r in s["train"]] == ["r0.npz", "r2.npz", "r3.npz", "r5.npz"]  # evenly spaced
        assert all(r.matches.parent == tmp_path / "cache" / "gt_matches" for r in s["test"])  # computed
        with pytest.raises(ValueError, match="split 'val' is empty but required"):
            load_splits(cfg, require=("train", "val"))

    def test_unknown_source(self):
        from fmat_jax.data.sources import load_splits

        with pytest.raises(ValueError, match=r"expected one of \['synthetic', 'manifest', 'kitti_raw', 'fmbench', "
                                             r"'kitti_odometry', 'tum_rgbd'\], got 'kity'"):
            load_splits({"source": "kity"})
        with pytest.raises(ValueError, match="data.root"):
            load_splits({"source": "kitti_raw"})

    def test_synthetic_source(self, tmp_path):
        pytest.importorskip("fmat_jax.data.render")
        synthetic = pytest.importorskip("fmat_jax.data.synthetic")
        from fmat_jax.data.sources import load_splits

        preset = next(iter(synthetic.PRESETS))
        cfg = dict(source="synthetic", preset=preset, seed=0, num_train=2, num_val=1, num_test=1,
                   image_scale=0.25, cache_dir=str(tmp_path), progress=False)
        s = load_splits(cfg, require=("train", "val", "test"))
        assert [len(s[k]) for k in ("train", "val", "test")] == [2, 1, 1]
        ex = examples.load_example(s["train"][0], (32, 96), num_points=16, num_query=8)
        m = ex["points_mask"] > 0
        assert m.sum() > 0
        d = symmetric_epipolar_sq(ex["F"].astype(float), ex["points1"][m].astype(float), ex["points2"][m].astype(float))
        assert np.median(d) < 1e-3

    def test_mixed_synthetic_presets(self, tmp_path):
        """``preset = "a+b"``: each split takes half its pairs from each preset, interleaved, and
        they are the first pairs of each preset's own set."""
        pytest.importorskip("fmat_jax.data.render")
        from fmat_jax.data.sources import load_splits, synthetic_presets

        base = dict(source="synthetic", seed=0, image_scale=0.1, cache_dir=str(tmp_path), progress=False)
        mixed = load_splits(dict(base, preset="tum_indoor + walkaround", num_train=3, num_val=2, num_test=0))
        assert [len(mixed[k]) for k in ("train", "val", "test")] == [3, 2, 0]
        assert [r.extra["preset"] for r in mixed["train"]] == ["tum_indoor", "walkaround", "tum_indoor"]
        assert [r.extra["index"] for r in mixed["train"]] == [0, 0, 1]
        single = load_splits(dict(base, preset="walkaround", num_train=1, num_val=1, num_test=0))
        np.testing.assert_array_equal(single["train"][0].F, mixed["train"][1].F)
        np.testing.assert_array_equal(single["val"][0].F, mixed["val"][1].F)
        assert synthetic_presets("kitti_stereo") == ["kitti_stereo"]
        for bad in ("tum_indoor+", "walkaround+walkaround", "walkaround+kitti"):
            with pytest.raises(ValueError, match="data.preset"):
                synthetic_presets(bad)
