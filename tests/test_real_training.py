"""Training on real manifests: sparse matcher targets, the synthetic mix, photometric jitter, configs."""

from __future__ import annotations

import json
import sys

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ROOT, make_tiny_config
from fmat_jax import losses
from fmat_jax.data import batching, examples, sources
from fmat_jax.data import gt_matches as gtm
from fmat_jax.data.manifest import PairRecord, load_matches, write_manifest
from fmat_jax.data.npgeom import resize_matrix_np, symmetric_epipolar_sq

sys.path.insert(0, str(ROOT / "tests"))
from _reference import skew  # noqa: E402
from test_pipeline import HOMOG, _apply_h, homography_pair  # noqa: E402


@pytest.fixture
def real_record(tmp_path):
    img1, img2 = homography_pair(outliers=True)
    cv2.imwrite(str(tmp_path / "h1.png"), img1)
    cv2.imwrite(str(tmp_path / "h2.png"), img2)
    F = skew([1000.0, 50.0, 1.0]) @ HOMOG
    return PairRecord(image1=tmp_path / "h1.png", image2=tmp_path / "h2.png", F=F)


class TestSparseTargets:
    def test_queries_are_verified_matches(self, real_record):
        m = gtm.gt_matches_for_pair(real_record, num=10, num_query=40, query_threshold=1.0)
        q1, q2 = m["query1"].astype(float), m["query2"].astype(float)
        assert q1.shape == (40, 2) and m["query_visible"].shape == (40,) and bool(m["query_sparse"])
        assert np.all(symmetric_epipolar_sq(real_record.F, q1, q2) < 1.0)
        # they are true correspondences (the pair is a homography)
        assert np.median(np.linalg.norm(_apply_h(HOMOG, q1) - q2, axis=1)) < 0.5
        # the metric points are unchanged by asking for queries
        plain = gtm.gt_matches_for_pair(real_record, num=10)
        np.testing.assert_array_equal(plain["points1"], m["points1"])
        assert "query1" not in plain

    def test_cache_key_and_roundtrip(self, real_record, tmp_path):
        a = gtm.ensure_gt_matches([real_record], tmp_path / "c", num=10, progress=False)
        b = gtm.ensure_gt_matches([real_record], tmp_path / "c", num=10, num_query=32, progress=False)
        assert a[0].matches != b[0].matches  # queries are a different cache entry
        assert "query1" not in load_matches(a[0]) and load_matches(b[0])["query1"].shape == (32, 2)

    def test_example_fills_queries(self, real_record, tmp_path):
        rec = gtm.ensure_gt_matches([real_record], tmp_path / "c", num=10, num_query=40, progress=False)[0]
        ex = examples.load_example(rec, (96, 128), 10, num_query=60, rng=np.random.default_rng(0))
        known, mask = ex["query_known"], ex["query_mask"]
        assert ex["query1"].shape == (60, 2) and np.all(mask == 1)  # no padding: every query is real
        assert known.sum() == 30  # sparse_query_fraction 0.5 of 60, of the 40 available
        assert np.all(ex["query_visible"][known == 1] == 1) and np.all(ex["query_visible"][known == 0] == 0)
        filler = ex["query1"][known == 0]
        assert np.all((filler >= 0) & (filler <= [127, 95]))
        assert len(np.unique(filler[:, 0])) == len(filler)  # drawn, not repeated
        # known targets are the verified matches mapped to the model input
        S1 = resize_matrix_np((240, 180), (128, 96))
        S2 = S1
        H_in = S2 @ HOMOG @ np.linalg.inv(S1)
        kq1, kq2 = ex["query1"][known == 1].astype(float), ex["query2"][known == 1].astype(float)
        assert np.median(np.linalg.norm(_apply_h(H_in, kq1) - kq2, axis=1)) < 0.5
        # fraction 1: as many known as exist, the rest filler; fraction 0: filler only
        ex1 = examples.load_example(rec, (96, 128), 10, num_query=60)
        full = examples.finalize_example(examples.prepare_pair(rec, (96, 128)), 10, 60, sparse_query_fraction=1.0)
        assert full["query_known"].sum() == 40 and ex1["query_known"].sum() == 30
        none = examples.finalize_example(examples.prepare_pair(rec, (96, 128)), 10, 60, sparse_query_fraction=0.0)
        assert none["query_known"].sum() == 0 and np.all(none["query_mask"] == 1)
        with pytest.raises(ValueError, match="sparse_query_fraction"):
            examples.finalize_example(examples.prepare_pair(rec, (96, 128)), 10, 60, sparse_query_fraction=1.5)

    def test_dense_targets_unchanged(self, tiny_config):
        from fmat_jax.data.sources import load_splits

        rec = load_splits(tiny_config.data)["train"][0]
        ex = examples.load_example(rec, (32, 96), 16, num_query=64)
        np.testing.assert_array_equal(ex["query_known"], ex["query_mask"])


class TestLossWithUnknownTargets:
    def _pair(self):
        F = jnp.asarray(np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], np.float32))  # rectified: same row
        pts1 = jnp.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
        pts2 = jnp.array([[12.0, 20.0], [90.0, 47.0], [70.0, 60.0]])  # on the line, off it, on it
        target2 = jnp.array([[12.0, 20.0], [35.0, 40.0], [0.0, 0.0]])
        return F, pts1, pts2, target2

    def test_labels(self):
        F, pts1, pts2, target2 = self._pair()
        valid = jnp.array([1.0, 1.0, 0.0])
        dense = losses.inlier_labels(pts1, pts2, F, 2.0, target2, valid)
        np.testing.assert_array_equal(dense, [1, 0, 0])
        known = jnp.array([1.0, 1.0, 0.0])
        mixed = losses.inlier_labels(pts1, pts2, F, 2.0, target2, valid, known)
        np.testing.assert_array_equal(mixed, [1, 0, 1])  # the unknown one: on its epipolar line
        np.testing.assert_array_equal(losses.inlier_labels(pts1, pts2, F, 2.0, target2, valid, jnp.ones(3)), dense)

    def test_unknown_targets_do_not_supervise_the_matcher(self):
        rng = np.random.default_rng(0)
        B, N, C = 2, 6, 5
        out = {"F": jnp.asarray(np.tile(np.eye(3), (B, 1, 1)), jnp.float32),
               "pts1": jnp.asarray(rng.uniform(0, 50, (B, N, 2)), jnp.float32),
               "pts2": jnp.asarray(rng.uniform(0, 50, (B, N, 2)), jnp.float32),
               "logits": jnp.asarray(rng.normal(size=(B, N)), jnp.float32),
               "match_logits": jnp.asarray(rng.normal(size=(B, N, C)), jnp.float32),
               "cell_xy": jnp.asarray(rng.uniform(0, 50, (C, 2)), jnp.float32)}
        batch = {"F": out["F"], "points1": out["pts1"], "points2": out["pts2"], "points_mask": jnp.ones((B, N)),
                 "query1": out["pts1"], "query2": jnp.asarray(rng.uniform(0, 50, (B, N, 2)), jnp.float32),
                 "query_visible": jnp.ones((B, N)), "query_mask": jnp.ones((B, N)),
                 "query_known": jnp.asarray(np.r_[np.ones(3), np.zeros(3)][None].repeat(B, 0), jnp.float32)}
        cfg = {"match_ce": 1.0, "match_l1": 1.0}
        _, t = losses.batch_loss(out, batch, cfg)
        # moving the targets of the unknown queries changes nothing
        moved = dict(batch, query2=batch["query2"].at[:, 3:].add(17.0))
        _, t2 = losses.batch_loss(out, moved, cfg)
        for k in ("match_ce", "match_l1"):
            np.testing.assert_allclose(t[k], t2[k], rtol=1e-6)
        # ... but it does for the known ones, and without query_known every query counts
        _, t3 = losses.batch_loss(out, dict(batch, query2=batch["query2"].at[:, :3].add(17.0)), cfg)
        assert abs(float(t3["match_l1"]) - float(t["match_l1"])) > 1e-3
        no_known = {k: v for k, v in batch.items() if k != "query_known"}
        _, t4 = losses.batch_loss(out, dict(no_known, query2=moved["query2"]), cfg)
        assert abs(float(t4["match_l1"]) - float(t2["match_l1"])) > 1e-3


class TestPhotometricJitter:
    def test_range_determinism_and_strength(self):
        img = np.random.default_rng(0).uniform(0, 1, (40, 60)).astype(np.float32)
        a = examples.photometric_jitter(img, np.random.default_rng(3), 1.0)
        b = examples.photometric_jitter(img, np.random.default_rng(3), 1.0)
        np.testing.assert_array_equal(a, b)
        assert a.dtype == np.float32 and a.shape == img.shape and a.min() >= 0 and a.max() <= 1
        assert np.abs(a - img).mean() > 1e-3
        np.testing.assert_array_equal(examples.photometric_jitter(img, np.random.default_rng(3), 0.0), img)
        weak = [np.abs(examples.photometric_jitter(img, np.random.default_rng(s), 0.1) - img).mean() for s in range(20)]
        strong = [np.abs(examples.photometric_jitter(img, np.random.default_rng(s), 1.0) - img).mean()
                  for s in range(20)]
        assert np.mean(weak) < np.mean(strong)
        with pytest.raises(ValueError, match="augment_photometric"):
            examples.photometric_jitter(img, np.random.default_rng(0), 2.0)

    def test_batches_jittered_geometry_kept(self, tiny_config):
        from fmat_jax.data.sources import load_splits

        recs = load_splits(tiny_config.data)["train"]
        kw = dict(batch_size=4, image_size=(32, 96), num_points=16, num_query=64, cache_mb=0, prefetch=1)
        plain = batching.BatchIterator(recs, **kw).batch_at(0)
        jit1 = batching.BatchIterator(recs, photometric=1.0, **kw).batch_at(0)
        jit2 = batching.BatchIterator(recs, photometric=1.0, **kw).batch_at(0)
        np.testing.assert_array_equal(jit1["image1"], jit2["image1"])  # a pure function of (seed, step)
        assert np.abs(jit1["image1"] - plain["image1"]).mean() > 1e-3
        for k in ("F", "points1", "points2", "query1", "query2"):
            np.testing.assert_array_equal(jit1[k], plain[k])
        with pytest.raises(ValueError, match="augment_photometric"):
            batching.BatchIterator(recs, photometric=-0.1, **kw)


class TestManifestSource:
    def _manifest(self, tmp_path, real_record, name):
        path = tmp_path / name
        write_manifest(path, [real_record] * 3)
        return path

    def test_several_manifests_and_train_queries(self, tmp_path, real_record):
        a = self._manifest(tmp_path, real_record, "a.jsonl")
        b = self._manifest(tmp_path, real_record, "b.jsonl")
        assert sources.manifest_paths(f"{a}+{b}") == [str(a), str(b)]
        assert sources.manifest_paths(str(a)) == [str(a)] and sources.manifest_paths("") == []
        with pytest.raises(ValueError, match="joined by"):
            sources.manifest_paths(f"{a}++{b}")
        cfg = {"source": "manifest", "manifest_train": f"{a}+{b}", "manifest_test": str(a),
               "cache_dir": str(tmp_path / "c"), "num_query": 16, "progress": False}
        s = sources.load_splits(cfg)
        assert len(s["train"]) == 6 and len(s["test"]) == 3 and s["val"] == []
        assert load_matches(s["train"][0])["query1"].shape == (16, 2)
        assert "query1" not in load_matches(s["test"][0])  # evaluation pairs: metric points only

    def test_synthetic_mix(self, tmp_path, real_record, tiny_cache):
        a = self._manifest(tmp_path, real_record, "a.jsonl")
        cfg = make_tiny_config(tiny_cache).data
        cfg.source = "manifest"
        cfg.manifest_train = str(a)
        cfg.manifest_val = str(a)
        cfg.mix_preset = "kitti_stereo"
        cfg.mix_fraction = 0.25
        s = sources.load_splits(cfg)
        assert len(s["train"]) == 4 and len(s["val"]) == 3  # 3 real + round(3 * 0.25 / 0.75) = 1 synthetic
        assert "query1" in load_matches(s["train"][-1]) and "query_sparse" not in load_matches(s["train"][-1])
        cfg.mix_fraction = 1.0
        with pytest.raises(ValueError, match="mix_fraction"):
            sources.load_splits(cfg)


def test_real_configs_point_at_the_manifests():
    from configs import e2e_kitti_real, e2e_tum_real, sift_pointcn_kitti_real

    for mod, name in ((e2e_kitti_real, "kitti"), (e2e_tum_real, "tum"), (sift_pointcn_kitti_real, "kitti")):
        c = mod.get_config()
        assert c.data.source == "manifest"
        for split in ("train", "val", "test"):
            assert c.data[f"manifest_{split}"].endswith(f"{name}_{split}.jsonl")
        h, w = c.data.image_size
        assert h % 8 == 0 and w % 8 == 0
    assert e2e_kitti_real.get_config().train.init_from == "runs/quickstart"
    assert json.dumps(e2e_tum_real.get_config().to_dict())  # serializable as a run's config.json
