"""fmat_jax.data.npgeom against the float64 references of the tests and its jnp twins in fmat_jax.geometry."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from _reference import fundamental_from_pose, maxabs, skew, symmetric_epipolar_sq
from _scenes import project_scene, random_camera_pair
from fmat_jax import geometry as g
from fmat_jax.data import npgeom as N


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def test_skew_is_the_cross_product():
    rng = np.random.default_rng(0)
    for _ in range(5):
        v, u = rng.normal(size=3), rng.normal(size=3)
        S = N.skew_np(v)
        np.testing.assert_array_equal(S, skew(v))
        np.testing.assert_allclose(S @ u, np.cross(v, u), atol=1e-14)
        np.testing.assert_array_equal(S, -S.T)
        np.testing.assert_array_equal(S, np.asarray(g.skew(v)))
    assert N.skew_np([[1], [2], [3]]).dtype == np.float64  # a (3, 1) column and ints are fine


class TestNormalize:
    def test_maxabs(self):
        F = np.array([[1.0, -4.0, 2.0], [0.5, 0.0, 3.0], [-1.0, 2.0, 1.0]])
        np.testing.assert_array_equal(N.normalize_maxabs_np(F), F / 4.0)  # sign kept: max|.| is -4
        np.testing.assert_allclose(N.normalize_maxabs_np(F), np.asarray(g.normalize_maxabs(F)), rtol=1e-15)
        np.testing.assert_array_equal(N.normalize_maxabs_np(-3 * F), -F / 4.0)

    def test_frobenius(self):
        F = np.random.default_rng(1).normal(size=(3, 3))
        Fn = N.normalize_frobenius_np(F)
        assert np.linalg.norm(Fn) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(Fn, np.asarray(g.normalize_frobenius(F)), rtol=1e-14)

    @pytest.mark.parametrize("fn", [N.normalize_maxabs_np, N.normalize_frobenius_np])
    def test_zero_and_nonfinite_unchanged(self, fn):
        z = np.zeros((3, 3), np.float32)
        out = fn(z)
        assert out.dtype == np.float64 and np.all(out == 0)
        bad = np.eye(3)
        bad[0, 1] = np.nan
        np.testing.assert_array_equal(fn(bad), bad)


def test_enforce_rank2_is_the_closest_rank2_matrix():
    rng = np.random.default_rng(2)
    for _ in range(5):
        A = rng.normal(size=(3, 3))
        B = N.enforce_rank2_np(A)
        U, s, Vt = np.linalg.svd(A)
        np.testing.assert_allclose(np.linalg.svd(B, compute_uv=False), [s[0], s[1], 0.0], atol=1e-12)
        assert np.linalg.norm(A - B) == pytest.approx(s[2], rel=1e-12)  # Eckart–Young: the error is σ3
        np.testing.assert_allclose(N.enforce_rank2_np(B), B, atol=1e-12)  # rank 2 stays as it is
        np.testing.assert_allclose(B, np.asarray(g.enforce_rank2(A)), atol=1e-9)


class TestFundamentalFromPose:
    def test_normalizations(self):
        rng = np.random.default_rng(3)
        for _ in range(5):
            K1, K2, R, t = random_camera_pair(rng)
            raw = fundamental_from_pose(K1, K2, R, t)
            F = N.fundamental_from_pose_np(K1, K2, R, t, normalize=None)
            np.testing.assert_allclose(F, raw, rtol=1e-12)
            np.testing.assert_allclose(N.fundamental_from_pose_np(K1, K2, R, t, normalize="maxabs"), maxabs(raw),
                                       rtol=1e-12)
            np.testing.assert_allclose(N.fundamental_from_pose_np(K1, K2, R, t, normalize="frobenius"),
                                       raw / np.linalg.norm(raw), rtol=1e-12)
            np.testing.assert_allclose(F, np.asarray(g.fundamental_from_pose(K1, K2, R, t)), rtol=1e-12)

    def test_points_satisfy_it(self):
        rng = np.random.default_rng(4)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=30)
        F = N.fundamental_from_pose_np(K1, K2, R, t, normalize="maxabs")
        assert symmetric_epipolar_sq(F, p1, p2).max() < 1e-16

    def test_normalize_is_explicit_and_checked(self):
        K = np.eye(3)
        with pytest.raises(TypeError, match="normalize"):
            N.fundamental_from_pose_np(K, K, K, np.ones(3))  # no normalize: no default to fall back on
        with pytest.raises(ValueError, match=r"normalize: expected one of \('maxabs', 'frobenius', None\), got 'l2'"):
            N.fundamental_from_pose_np(K, K, K, np.ones(3), normalize="l2")


def test_fundamental_from_projections():
    rng = np.random.default_rng(5)
    K1, K2, R, t = random_camera_pair(rng)
    P1 = K1 @ np.c_[np.eye(3), np.zeros(3)]
    P2 = K2 @ np.c_[R, t]
    F = N.fundamental_from_projections_np(P1, P2)
    assert np.linalg.norm(F) == pytest.approx(1.0, abs=1e-14)
    raw = fundamental_from_pose(K1, K2, R, t)
    ref = raw / np.linalg.norm(raw)
    assert min(np.abs(F - ref).max(), np.abs(F + ref).max()) < 1e-10
    with pytest.raises(ValueError, match=r"P1, P2: expected shape \(3, 4\), got \(3, 3\) and \(3, 4\)"):
        N.fundamental_from_projections_np(np.eye(3), P2)


class TestSymmetricEpipolarSq:
    def test_matches_reference_and_metrics(self):
        rng = np.random.default_rng(6)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=40, noise=0.7)
        F = fundamental_from_pose(K1, K2, R, t)
        d = N.symmetric_epipolar_sq(F, p1, p2)
        assert d.shape == (40,) and d.dtype == np.float64
        np.testing.assert_allclose(d, symmetric_epipolar_sq(F, p1, p2), rtol=1e-10)
        np.testing.assert_allclose(N.symmetric_epipolar_sq(-250.0 * F, p1, p2), d, rtol=1e-10)  # scale, sign
        from fmat_jax import metrics

        np.testing.assert_allclose(d, np.asarray(metrics.symmetric_epipolar_distance_per_point(F, p1, p2)), rtol=1e-9)

    def test_hand_computed(self):
        F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rectified: y1 = y2
        d = N.symmetric_epipolar_sq(F, np.array([[3.0, 2.0], [5.0, 7.0]]), np.array([[1.0, 2.0], [0.0, 4.0]]))
        np.testing.assert_allclose(d, [0.0, 2 * 3.0**2])  # |y1 - y2| = 3 px from each line

    def test_degenerate_line_is_finite(self):
        d = N.symmetric_epipolar_sq(np.zeros((3, 3)), np.zeros((2, 2)), np.ones((2, 2)))
        assert np.all(np.isfinite(d)) and np.all(d == 0)


class TestSampsonSq:
    def test_matches_metrics_and_hand_computed(self):
        rng = np.random.default_rng(7)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=40, noise=0.7)
        F = fundamental_from_pose(K1, K2, R, t)
        d = N.sampson_sq_np(F, p1, p2)
        assert d.shape == (40,) and d.dtype == np.float64
        from fmat_jax import metrics

        np.testing.assert_allclose(d, np.asarray(metrics.sampson_distance_sq(F, p1, p2)), rtol=1e-9)
        np.testing.assert_allclose(N.sampson_sq_np(-250.0 * F, p1, p2), d, rtol=1e-10)  # scale, sign
        # r²/(a + b) against r²(1/a + 1/b): at most a quarter of the symmetric distance, a quarter when a = b
        sym = N.symmetric_epipolar_sq(F, p1, p2)
        assert np.all(d <= sym / 4 * (1 + 1e-9)) and np.median(d / sym) > 0.2
        Fr = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rectified: y1 = y2
        np.testing.assert_allclose(N.sampson_sq_np(Fr, np.array([[3.0, 2.0]]), np.array([[1.0, 5.0]])), [9.0 / 2])

    def test_degenerate_and_empty_are_finite(self):
        assert np.all(N.sampson_sq_np(np.zeros((3, 3)), np.zeros((2, 2)), np.ones((2, 2))) == 0)
        assert N.sampson_sq_np(np.eye(3), np.zeros((0, 2)), np.zeros((0, 2))).shape == (0,)


class TestResize:
    def test_resize_matrix_and_points(self):
        S = N.resize_matrix_np((640, 480), (320, 120))
        np.testing.assert_allclose(S, np.asarray(g.resize_matrix((640, 480), (320, 120))), rtol=1e-15)
        # pixel centres: the first and last pixel centres map onto the new ones
        np.testing.assert_allclose(N.transform_points_np(S, [[-0.5, -0.5], [639.5, 479.5]]),
                                   [[-0.5, -0.5], [319.5, 119.5]])
        assert N.transform_points_np(S, np.zeros((0, 2))).shape == (0, 2)

    def test_rescale_fundamental_keeps_the_points_on_their_lines(self):
        rng = np.random.default_rng(7)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=30)
        F = fundamental_from_pose(K1, K2, R, t)
        S1, S2 = N.resize_matrix_np((640, 480), (416, 128)), N.resize_matrix_np((640, 480), (200, 100))
        Fs = N.rescale_fundamental_np(F, S1, S2)
        np.testing.assert_allclose(Fs, np.asarray(g.rescale_fundamental(F, S1, S2)), rtol=1e-12)
        q1, q2 = N.transform_points_np(S1, p1), N.transform_points_np(S2, p2)
        assert symmetric_epipolar_sq(Fs, q1, q2).max() < 1e-16
