"""fmat_jax.metrics against the protocol's float64 test vectors and independent NumPy references."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from _reference import symmetric_epipolar_sq
from _scenes import np_fundamental, project_scene, random_camera_pair
from fmat_jax import geometry as g
from fmat_jax import metrics as m

VECTORS = Path(__file__).resolve().parents[1].parent / "shared" / "design" / "metric_vectors.json"


@pytest.fixture(autouse=True)
def _float64_strict():
    with jax.enable_x64(True), jax.numpy_rank_promotion("raise"):
        yield


def _cases():
    if not VECTORS.exists():
        pytest.skip(f"protocol test vectors not found at {VECTORS}")
    return json.loads(VECTORS.read_text())["cases"]


def _noisy_pair(seed, noise=0.5, n=40):
    rng = np.random.default_rng(seed)
    K1, K2, R, t = random_camera_pair(rng)
    p1, p2, _ = project_scene(rng, K1, K2, R, t, n=n, noise=noise)
    return np_fundamental(K1, K2, R, t), p1, p2, (K1, K2, R, t)


class TestProtocolVectors:
    def test_mec_med_sampson_mea(self):
        for c in _cases():
            Fg, Fe, p1, p2 = (np.array(c[k], np.float64) for k in ("F_gt", "F_est", "pts1", "pts2"))
            e = c["expected"]
            np.testing.assert_allclose(float(m.epipolar_constraint(Fe, p1, p2)), e["M_EC"], rtol=1e-9)
            np.testing.assert_allclose(float(m.symmetric_epipolar_distance(Fe, p1, p2)), e["M_ED"], rtol=1e-9)
            np.testing.assert_allclose(np.asarray(m.sampson_distance_sq(Fe, p1, p2)), e["sampson"], rtol=1e-7)
            angle, n = m.inlier_epipolar_angle(Fe, Fg, p1, p2)
            assert int(n) == e["EA_inliers"]
            if e["M_EA_deg"] is None:
                assert np.isnan(float(angle))
            else:
                np.testing.assert_allclose(float(angle), e["M_EA_deg"], rtol=1e-6)

    def test_nsgd_monte_carlo(self):
        for i, c in enumerate(_cases()):
            Fg, Fe = np.array(c["F_gt"]), np.array(c["F_est"])
            size = np.array(c["size"], np.float64)
            v = float(m.nsgd(Fg, Fe, size, size, jax.random.PRNGKey(i), num=4000))
            np.testing.assert_allclose(v, c["expected"]["NSGD"], rtol=0.12)


class TestDistances:
    def test_against_numpy(self):
        F, p1, p2, _ = _noisy_pair(0)
        ref = symmetric_epipolar_sq(F, p1, p2)
        np.testing.assert_allclose(np.asarray(m.symmetric_epipolar_distance_per_point(F, p1, p2)), ref, rtol=1e-10)
        np.testing.assert_allclose(float(m.symmetric_epipolar_distance(F, p1, p2)), ref.mean(), rtol=1e-10)
        x1, x2 = np.c_[p1, np.ones(40)], np.c_[p2, np.ones(40)]
        r = np.sum(x2 * (x1 @ F.T), 1)
        l2, l1 = x1 @ F.T, x2 @ F
        samp = r**2 / (l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2)
        np.testing.assert_allclose(np.asarray(m.sampson_distance_sq(F, p1, p2)), samp, rtol=1e-10)
        np.testing.assert_allclose(float(m.epipolar_constraint(F, p1, p2)), np.abs(r).mean() / 1.0, rtol=1e-10)

    def test_hand_computed(self):
        # pure x-translation: F ∝ [[0,0,0],[0,0,-1],[0,1,0]], lines are horizontal rows
        F = np.array([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]])
        p1 = np.array([[10.0, 20.0], [5.0, 7.0]])
        p2 = np.array([[3.0, 23.0], [9.0, 7.0]])  # first is 3 px off its row
        d = np.asarray(m.symmetric_epipolar_distance_per_point(F, p1, p2))
        np.testing.assert_allclose(d, [18.0, 0.0], atol=1e-12)  # 3² in each image
        np.testing.assert_allclose(np.asarray(m.sampson_distance_sq(F, p1, p2)), [4.5, 0.0], atol=1e-12)
        np.testing.assert_allclose(float(m.epipolar_constraint(F, p1, p2)), 1.5, atol=1e-12)

    def test_scale_and_sign_invariance(self):
        F, p1, p2, _ = _noisy_pair(1)
        Fe = F + 1e-6 * np.random.default_rng(0).normal(size=(3, 3))
        for c in (3.7, -1.0, -0.02):
            for fn in (m.symmetric_epipolar_distance, m.epipolar_constraint):
                np.testing.assert_allclose(float(fn(c * Fe, p1, p2)), float(fn(Fe, p1, p2)), rtol=1e-9)
            a0, n0 = m.inlier_epipolar_angle(Fe, F, p1, p2, threshold=1.0)
            a1, n1 = m.inlier_epipolar_angle(c * Fe, -F, p1, p2, threshold=1.0)
            assert int(n0) == int(n1) and int(n0) > 0
            np.testing.assert_allclose(float(a1), float(a0), rtol=1e-7)

    def test_mask_equals_subset(self):
        F, p1, p2, _ = _noisy_pair(2)
        mask = np.r_[np.ones(25), np.zeros(15)]
        for fn in (m.symmetric_epipolar_distance, m.epipolar_constraint):
            np.testing.assert_allclose(float(fn(F, p1, p2, mask)), float(fn(F, p1[:25], p2[:25])), rtol=1e-10)
        # padded garbage must not matter
        p2g = p2.copy()
        p2g[25:] = 1e6
        np.testing.assert_allclose(float(m.symmetric_epipolar_distance(F, p1, p2g, mask)),
                                   float(m.symmetric_epipolar_distance(F, p1[:25], p2[:25])), rtol=1e-10)
        a, n = m.inlier_epipolar_angle(F, F, p1, p2g, mask, threshold=1e9)
        assert int(n) == 25
        # empty mask: finite zero distance, NaN angle
        z = np.zeros(40)
        assert float(m.symmetric_epipolar_distance(F, p1, p2, z)) == 0.0
        assert np.isnan(float(m.inlier_epipolar_angle(F, F, p1, p2, z)[0]))

    def test_gt_has_zero_angle(self):
        F, p1, p2, _ = _noisy_pair(3, noise=0.0)
        a, n = m.inlier_epipolar_angle(F, F, p1, p2)
        assert int(n) == 40 and abs(float(a)) < 1e-5

    def test_jit_vmap_grad(self):
        data = [_noisy_pair(s) for s in range(3)]
        Fs = np.stack([d[0] for d in data])
        P1 = np.stack([d[1] for d in data])
        P2 = np.stack([d[2] for d in data])
        for fn in (m.symmetric_epipolar_distance, m.epipolar_constraint):
            batched = np.asarray(jax.vmap(fn)(Fs, P1, P2))
            loop = np.array([float(fn(F, a, b)) for F, a, b in zip(Fs, P1, P2)])
            np.testing.assert_allclose(batched, loop, rtol=1e-10)
            np.testing.assert_allclose(float(jax.jit(fn)(Fs[0], P1[0], P2[0])), loop[0], rtol=1e-10)
        angle_b, n_b = jax.vmap(lambda F, a, b: m.inlier_epipolar_angle(F + 1e-7, F, a, b, threshold=1.0))(Fs, P1, P2)
        for i in range(3):
            a_i, n_i = m.inlier_epipolar_angle(Fs[i] + 1e-7, Fs[i], P1[i], P2[i], threshold=1.0)
            assert int(n_b[i]) == int(n_i)
            np.testing.assert_allclose(float(angle_b[i]), float(a_i), rtol=1e-8, equal_nan=True)
        F = jnp.asarray(Fs[0])
        # F entries span 1e-6..1: finite differences need a small step
        check_grads(lambda F_: m.symmetric_epipolar_distance(F_, P1[0], P2[0]), (F,), order=1,
                    modes=("fwd", "rev"), atol=1e-4, rtol=1e-4, eps=1e-9)
        check_grads(lambda q: m.symmetric_epipolar_distance(F, P1[0], q), (jnp.asarray(P2[0]),), order=1,
                    modes=("fwd", "rev"), atol=1e-4, rtol=1e-4)
        check_grads(lambda q: m.sampson_distance_sq(F, P1[0], q), (jnp.asarray(P2[0]),), order=1,
                    modes=("fwd", "rev"), atol=1e-4, rtol=1e-4)
        gr = jax.grad(lambda F_: m.inlier_epipolar_angle(F_, F, P1[0], P2[0], threshold=10.0)[0])(F * 1.001 + 1e-6)
        assert np.all(np.isfinite(np.asarray(gr)))

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="pts2: expected shape"):
            m.symmetric_epipolar_distance(np.eye(3), np.zeros((4, 2)), np.zeros((4, 3)))
        with pytest.raises(ValueError, match="pts1 and mask must have the same number"):
            m.epipolar_constraint(np.eye(3), np.zeros((4, 2)), np.zeros((4, 2)), np.ones(5))
        with pytest.raises(ValueError, match="F_gt: expected shape"):
            m.inlier_epipolar_angle(np.eye(3), np.eye(2), np.zeros((4, 2)), np.zeros((4, 2)))


class TestNSGD:
    def test_identity_is_zero_and_wrong_is_large(self):
        F, *_ = _noisy_pair(4)
        size = np.array([640.0, 480.0])
        key = jax.random.PRNGKey(0)
        assert float(m.nsgd(F, F, size, size, key)) < 1e-9
        assert float(m.nsgd(F, -3.0 * F, size, size, key)) < 1e-9
        other, *_ = _noisy_pair(5)
        assert float(m.nsgd(F, other, size, size, key)) > 0.01

    def test_symmetric_in_its_arguments_and_capped(self):
        F, *_ = _noisy_pair(6)
        G, *_ = _noisy_pair(7)
        size = np.array([640.0, 480.0])
        keys = jax.random.split(jax.random.PRNGKey(1), 8)
        ab = np.mean([float(m.nsgd(F, G, size, size, k, num=2000)) for k in keys])
        ba = np.mean([float(m.nsgd(G, F, size, size, k, num=2000)) for k in keys])
        np.testing.assert_allclose(ab, ba, rtol=0.1)
        nan_f = np.full((3, 3), np.nan)
        assert float(m.nsgd(F, nan_f, size, size, keys[0])) == 1.0
        assert 0.0 <= float(m.nsgd(F, np.eye(3), size, size, keys[0])) <= 1.0

    def test_grows_with_error_and_vmaps(self):
        F, *_ = _noisy_pair(8)
        size = np.array([640.0, 480.0])
        rng = np.random.default_rng(0)
        D = rng.normal(size=(3, 3))
        vals = [float(m.nsgd(F, F + e * D * np.abs(F), size, size, jax.random.PRNGKey(2), num=2000))
                for e in (1e-4, 1e-3, 1e-2)]
        assert vals[0] < vals[1] < vals[2]
        Fs = np.stack([F, F + 1e-3 * D * np.abs(F)])
        keys = jax.random.split(jax.random.PRNGKey(3), 2)
        b = np.asarray(jax.vmap(lambda a, k: m.nsgd(F, a, size, size, k))(Fs, keys))
        loop = [float(m.nsgd(F, Fs[i], size, size, keys[i])) for i in range(2)]
        np.testing.assert_allclose(b, loop, rtol=1e-9, atol=1e-12)

    def test_line_clipping(self):
        # a horizontal line y = 10 in a 100×50 box spans x from 0 to 100
        p0, d, t0, t1, valid = m._line_segment_in_box(jnp.array([[0.0, 1.0, -10.0]]), 100.0, 50.0)
        ends = np.asarray(p0 + t0[:, None] * d), np.asarray(p0 + t1[:, None] * d)
        xs = sorted([ends[0][0, 0], ends[1][0, 0]])
        np.testing.assert_allclose(xs, [0.0, 100.0], atol=1e-9)
        assert bool(valid[0])
        _, _, _, _, v2 = m._line_segment_in_box(jnp.array([[0.0, 1.0, -80.0]]), 100.0, 50.0)
        assert not bool(v2[0])


class TestReducersAndPose:
    def test_recall(self):
        v = jnp.array([0.001, 0.03, 0.07, np.nan])
        assert float(m.recall(v, 0.05)) == 0.5
        assert float(m.recall(v, 0.01)) == 0.25
        with pytest.raises(ValueError, match="nsgd_values"):
            m.recall(jnp.zeros((2, 2)))

    def test_aggregate_leaves_out_pairs_without_inliers(self):
        per_pair = {
            "M_EC": np.array([0.1, 0.2, 0.3]),
            "M_ED": np.array([1.0, 2.0, 30.0]),
            "M_EA": np.array([0.5, np.nan, 1.5]),
            "n_inliers": np.array([10, 0, 20]),
            "n_points": np.array([40, 40, 40]),
            "NSGD": np.array([0.001, 0.04, 0.2]),
            "failed": np.array([False, False, True]),
        }
        out = m.aggregate(per_pair)
        assert out["M_EA"] == 1.0 and out["M_EA_median"] == 1.0
        assert out["M_ED"] == 11.0 and out["M_ED_median"] == 2.0
        np.testing.assert_allclose(out["EA_coverage_points"], 30 / 120)
        np.testing.assert_allclose(out["EA_coverage_pairs"], 2 / 3)
        np.testing.assert_allclose(out["recall@0.05"], 2 / 3)
        np.testing.assert_allclose(out["recall@0.01"], 1 / 3)
        assert out["failures"] == 1.0 and out["pairs"] == 3.0
        with pytest.raises(ValueError, match="no pairs"):
            m.aggregate({k: v[:0] for k, v in per_pair.items()})

    def test_pose_error_exact_and_perturbed(self):
        F, p1, p2, (K1, K2, R, t) = _noisy_pair(9, noise=0.0, n=60)
        er, et = m.pose_error_from_fundamental(F, K1, K2, R, t, p1, p2)
        assert er < 1e-4 and et < 1e-3
        er, et = m.pose_error_from_fundamental(-2.0 * F, K1, K2, R, t, p1, p2)
        assert er < 1e-4 and et < 1e-3
        assert m.pose_error_from_fundamental(None, K1, K2, R, t, p1, p2) == (np.inf, np.inf)
        import cv2

        R_off = cv2.Rodrigues(np.array([0.0, np.radians(3.0), 0.0]))[0] @ R
        F_off = np.asarray(g.fundamental_from_pose(K1, K2, R_off, t))
        er, _ = m.pose_error_from_fundamental(F_off, K1, K2, R, t, p1, p2)
        assert 1.0 < er < 6.0

    def test_pose_auc(self):
        out = m.pose_auc([0.0, 0.0, np.inf, np.inf])
        np.testing.assert_allclose(out["auc@5"], 0.5, atol=1e-12)
        # SuperGlue's trapezoid: recall rises linearly from (0°, 0) to (2.5°, 1), then stays 1
        out = m.pose_auc([2.5])
        np.testing.assert_allclose(out["auc@5"], (1.25 + 2.5) / 5, atol=1e-12)
        np.testing.assert_allclose(out["auc@10"], (1.25 + 7.5) / 10, atol=1e-12)
        with pytest.raises(ValueError, match="empty"):
            m.pose_auc([])
