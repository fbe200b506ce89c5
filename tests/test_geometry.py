"""fmat_jax.geometry against float64 NumPy/OpenCV references (kornia-style: a class per function)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from _scenes import np_fundamental, project_scene, random_camera_pair, same_up_to_scale
from fmat_jax import geometry as g


@pytest.fixture(autouse=True)
def _float64_strict():
    with jax.enable_x64(True), jax.numpy_rank_promotion("raise"):
        yield


def _degenerate(case, p1, p2):
    """``(p1, p2, w)``: the correspondences made degenerate in the way ``case`` names, and their weights."""
    n = len(p1)
    w = np.ones(n)
    if case == "zero_weights":
        w = np.zeros(n)
    elif case == "few_weights":
        w = np.r_[np.ones(5), np.zeros(n - 5)]
    elif case == "collinear":
        s = np.linspace(0, 1, n)[:, None]
        p1 = np.array([10.0, 20.0]) + s * np.array([300.0, 100.0])
        p2 = np.array([15.0, 25.0]) + s * np.array([280.0, 90.0])
    elif case == "duplicated":
        p1, p2 = np.repeat(p1[:1], n, axis=0), np.repeat(p2[:1], n, axis=0)
    elif case == "single_point":
        w = np.r_[1.0, np.zeros(n - 1)]
    return p1, p2, w


def _residual(F, pts1, pts2):
    x1 = np.c_[pts1, np.ones(len(pts1))]
    x2 = np.c_[pts2, np.ones(len(pts2))]
    return np.einsum("ni,ij,nj->n", x2, np.asarray(F) / np.abs(F).max(), x1)


class TestSkew:
    def test_cross_product(self):
        rng = np.random.default_rng(0)
        v, u = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(np.asarray(g.skew(v)) @ u, np.cross(v, u), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(g.skew(v)), -np.asarray(g.skew(v)).T)

    def test_bad_shape(self):
        with pytest.raises(ValueError, match=r"v: expected shape \(3\), got \(4,\)"):
            g.skew(jnp.zeros(4))


class TestFundamentalFromPose:
    def test_matches_numpy_reference_and_points(self):
        rng = np.random.default_rng(1)
        for _ in range(5):
            K1, K2, R, t = random_camera_pair(rng)
            F = np.asarray(g.normalize_maxabs(g.fundamental_from_pose(K1, K2, R, t)))
            assert same_up_to_scale(F, np_fundamental(K1, K2, R, t)) < 1e-12
            pts1, pts2, _ = project_scene(rng, K1, K2, R, t)
            assert np.abs(_residual(F, pts1, pts2)).max() < 1e-10

    def test_agrees_with_projections(self):
        rng = np.random.default_rng(2)
        for forward in (False, True):
            K1, K2, R, t = random_camera_pair(rng, forward=forward)
            P1 = K1 @ np.c_[np.eye(3), np.zeros(3)]
            P2 = K2 @ np.c_[R, t]
            Fa = g.fundamental_from_pose(K1, K2, R, t)
            Fb = g.fundamental_from_projections(P1, P2)
            assert same_up_to_scale(Fa, Fb) < 1e-10
            # independent reference: [e2]x P2 P1^+ with e2 = P2 C1 (H&Z eq. 9.1)
            C1 = np.linalg.svd(P1)[2][-1]
            e2 = P2 @ C1
            ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
            assert same_up_to_scale(Fb, ex @ P2 @ np.linalg.pinv(P1)) < 1e-10
            pts1, pts2, _ = project_scene(rng, K1, K2, R, t)
            assert np.abs(_residual(np.asarray(Fb), pts1, pts2)).max() < 1e-10

    def test_general_projections(self):
        # cameras not of the form K[I|0]: both formulas still agree
        rng = np.random.default_rng(3)
        P1, P2 = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
        X = np.c_[rng.normal(size=(20, 3)), np.ones(20)]
        x1 = X @ P1.T
        x2 = X @ P2.T
        F = np.asarray(g.fundamental_from_projections(P1, P2))
        r = np.einsum("ni,ij,nj->n", x2 / np.linalg.norm(x2, axis=1, keepdims=True), F / np.abs(F).max(),
                      x1 / np.linalg.norm(x1, axis=1, keepdims=True))
        assert np.abs(r).max() < 1e-10

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="t: expected shape"):
            g.fundamental_from_pose(np.eye(3), np.eye(3), np.eye(3), np.zeros((3, 1)))
        with pytest.raises(ValueError, match="P2: expected shape"):
            g.fundamental_from_projections(np.zeros((3, 4)), np.zeros((4, 4)))


class TestNormalize:
    def test_maxabs_and_frobenius(self):
        F = np.array([[1.0, -4.0, 2.0], [0.5, 0.0, 3.0], [1.0, 1.0, -2.0]])
        np.testing.assert_allclose(np.asarray(g.normalize_maxabs(F)), F / 4.0)
        np.testing.assert_allclose(np.asarray(g.normalize_frobenius(F)), F / np.linalg.norm(F))

    def test_zero_is_finite(self):
        z = jnp.zeros((3, 3))
        assert np.all(np.asarray(g.normalize_maxabs(z)) == 0)
        assert np.all(np.asarray(g.normalize_frobenius(z)) == 0)
        gr = jax.grad(lambda F: g.normalize_frobenius(F).sum())(z)
        assert np.all(np.isfinite(np.asarray(gr)))

    def test_align_sign(self):
        F = np.arange(9.0).reshape(3, 3)
        np.testing.assert_allclose(np.asarray(g.align_sign(-F, F)), F)
        np.testing.assert_allclose(np.asarray(g.align_sign(F, F)), F)


class TestReconstructRank2:
    def test_columns_and_rank(self):
        rng = np.random.default_rng(4)
        for _ in range(10):
            p = rng.normal(size=8)
            F = np.asarray(g.reconstruct_rank2(p))
            np.testing.assert_allclose(F[:, 0], p[0:3])
            np.testing.assert_allclose(F[:, 1], p[3:6])
            np.testing.assert_allclose(F[:, 2], p[6] * p[0:3] + p[7] * p[3:6], rtol=1e-12)
            s = np.linalg.svd(F, compute_uv=False)
            assert s[2] / s[0] < 1e-12

    def test_gradients(self):
        p = jnp.asarray(np.random.default_rng(5).normal(size=8))
        check_grads(g.reconstruct_rank2, (p,), order=2, modes=("fwd", "rev"))

    def test_bad_shape(self):
        with pytest.raises(ValueError, match=r"params: expected shape \(8\)"):
            g.reconstruct_rank2(jnp.zeros(9))


# rectified stereo (x2ᵀ F x1 = y1 − y2): both epipoles at infinity along x, first column zero
_STEREO = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _up_to_scale_error(F, ref):
    """max |F/|F| ∓ ref/|ref|| over the better sign (Frobenius-normalized, float64)."""
    a, b = np.asarray(F, np.float64), np.asarray(ref, np.float64)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return min(np.abs(a - b).max(), np.abs(a + b).max())


def _random_rank2(rng):
    return rng.normal(size=(3, 2)) @ rng.normal(size=(2, 3))


class TestReconstructFC:
    NAMES = sorted(g.FC_PARAMETRIZATIONS)

    def _params(self, rng, name):
        return rng.normal(size=g.FC_PARAMETRIZATIONS[name])

    @pytest.mark.parametrize("name", NAMES)
    def test_rank2_by_construction(self, name):
        rng = np.random.default_rng(21)
        for _ in range(20):
            s = np.linalg.svd(np.asarray(g.reconstruct_fc(self._params(rng, name), name)), compute_uv=False)
            assert s[2] <= 1e-12 * s[0]

    def test_paper_is_the_literal_layer(self):
        rng = np.random.default_rng(22)
        for _ in range(5):
            p = rng.normal(size=8)
            ref = np.asarray(g.reconstruct_rank2(p))
            np.testing.assert_array_equal(np.asarray(g.reconstruct_fc(p, "paper")), ref)
            np.testing.assert_array_equal(np.asarray(g.reconstruct_fc(p)), ref)
            np.testing.assert_array_equal(np.asarray(g.reconstruct_rank2_pivoted(p, 2)), ref)
            np.testing.assert_array_equal(np.asarray(g.reconstruct_fc(p, "transposed")), ref.T)

    def test_pivot_columns(self):
        p = np.random.default_rng(23).normal(size=8)
        g1, g2, a, b = p[0:3], p[3:6], p[6], p[7]
        F1 = np.asarray(g.reconstruct_fc(p, "pivot1"))
        np.testing.assert_allclose(F1[:, 1], g1, rtol=0, atol=0)
        np.testing.assert_allclose(F1[:, 2], g2, rtol=0, atol=0)
        np.testing.assert_allclose(F1[:, 0], a * g1 + b * g2, rtol=1e-14)
        F2 = np.asarray(g.reconstruct_fc(p, "pivot2"))
        np.testing.assert_allclose(F2[:, [0, 2]], np.c_[g1, g2], rtol=0, atol=0)
        np.testing.assert_allclose(F2[:, 1], a * g1 + b * g2, rtol=1e-14)

    def test_svd_layer_matches_numpy(self):
        """U diag(1, s, 0) Vᵀ with U, V from a float64 NumPy Gram–Schmidt of the 6-D inputs."""
        rng = np.random.default_rng(24)

        def gs(v):
            b1 = v[0:3] / np.linalg.norm(v[0:3])
            b2 = v[3:6] - (b1 @ v[3:6]) * b1
            return np.c_[b1, b2 / np.linalg.norm(b2)]

        for _ in range(5):
            p = rng.normal(size=13)
            U, V = gs(p[0:6]), gs(p[6:12])
            np.testing.assert_allclose(np.asarray(g.orthonormal_pair_from_6d(p[0:6])), U, rtol=1e-12, atol=1e-14)
            want = U @ np.diag([1.0, p[12]]) @ V.T
            np.testing.assert_allclose(np.asarray(g.reconstruct_fc(p, "svd")), want, rtol=1e-12, atol=1e-14)
            s = np.linalg.svd(want, compute_uv=False)
            np.testing.assert_allclose(s[:2], sorted([1.0, abs(p[12])], reverse=True), rtol=1e-12)

    @pytest.mark.parametrize("name", NAMES)
    def test_gradients(self, name):
        p = jnp.asarray(self._params(np.random.default_rng(25), name))
        # second order for the polynomial layers; first order (cheaper to trace) for the normalizations of svd
        check_grads(lambda q: g.reconstruct_fc(q, name), (p,), order=1 if name == "svd" else 2, modes=("fwd", "rev"))

    @pytest.mark.parametrize("name", NAMES)
    def test_finite_gradients_at_degenerate_input(self, name):
        n = g.FC_PARAMETRIZATIONS[name]
        v = np.random.default_rng(26).normal(size=3)
        cases = [np.zeros(n), np.r_[v, v, np.zeros(n - 6)]]  # zeros; equal first two vectors
        if name == "svd":
            cases += [np.r_[np.zeros(3), v, v, 2 * v, 0.5],  # zero first vector of U, parallel ones of V
                      np.r_[v, -3 * v, np.zeros(6), 1.0]]
        weights = jnp.arange(9.0).reshape(3, 3) + 1.0
        for p in cases:
            F = g.reconstruct_fc(jnp.asarray(p), name)
            gr = jax.grad(lambda q: jnp.sum(weights * g.reconstruct_fc(q, name)))(jnp.asarray(p))
            assert np.all(np.isfinite(np.asarray(F))) and np.all(np.isfinite(np.asarray(gr))), p

    @pytest.mark.parametrize("name", NAMES)
    def test_jit_and_vmap(self, name):
        rng = np.random.default_rng(27)
        P = np.stack([self._params(rng, name) for _ in range(4)])
        eager = np.stack([np.asarray(g.reconstruct_fc(p, name)) for p in P])
        jitted = jax.jit(g.reconstruct_fc, static_argnums=1)
        np.testing.assert_allclose(np.stack([np.asarray(jitted(p, name)) for p in P]), eager, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(jax.vmap(lambda p: g.reconstruct_fc(p, name))(P)), eager, rtol=1e-12)

    @pytest.mark.parametrize("name", NAMES)
    def test_inverse_represents_random_rank2(self, name):
        """Closed form: every generic rank-2 matrix, to 1e-6 (up to scale), by every layer."""
        rng = np.random.default_rng(28)
        for _ in range(20):
            A = _random_rank2(rng)
            p = g.fc_params_from_fundamental(A, name)
            got = np.asarray(g.reconstruct_fc(p, name))
            assert _up_to_scale_error(got, A) < 1e-6
            assert np.sum(got * A) > 0  # same sign

    def test_rectified_stereo(self):
        """pivot1 and svd express rectified stereo with small parameters; paper, transposed and pivot2 cannot."""
        for name in ("pivot1", "svd"):
            p = np.asarray(g.fc_params_from_fundamental(_STEREO, name))
            assert np.all(np.isfinite(p)) and np.abs(p).max() <= 1.0 + 1e-12
            assert _up_to_scale_error(g.reconstruct_fc(p, name), _STEREO) < 1e-6
        np.testing.assert_allclose(np.asarray(g.fc_params_from_fundamental(_STEREO, "pivot1"))[6:], 0.0, atol=1e-15)
        for name in ("paper", "transposed", "pivot2"):
            assert not np.all(np.isfinite(np.asarray(g.fc_params_from_fundamental(_STEREO, name))))

    def test_paper_coefficients_are_the_epipole(self):
        """In the paper's layer (−α, −β) is the epipole of image 1: far epipole, large coefficients."""
        rng = np.random.default_rng(29)
        for dist in (2.0, 50.0, 1e3):
            e = np.r_[dist * np.array([np.cos(0.3), np.sin(0.3)]), 1.0]  # epipole of image 1 (F e = 0)
            F = g.skew(rng.normal(size=3)) @ g.skew(e)  # any F with F e = 0
            p = np.asarray(g.fc_params_from_fundamental(np.asarray(F), "paper"))
            np.testing.assert_allclose(-p[6:8], e[:2], rtol=1e-9)
        # with |α|, |β| <= 10 the paper's layer is exact for the epipole 2 away and off by ~1/10 for the
        # one 1e3 away (the closest F with F m = 0, m = (α, β, −1), is F (I − m̂ m̂ᵀ); its residual is |F m̂|)
        a, b = np.meshgrid(np.linspace(-10.0, 10.0, 401), np.linspace(-10.0, 10.0, 401))
        m = np.stack([a.ravel(), b.ravel(), -np.ones(a.size)])  # (3, K)
        for dist, lo, hi in ((2.0, 0.0, 1e-3), (1e3, 0.05, 0.1)):
            Fs = np.asarray(g.skew(np.array([0.0, 0.0, 1.0])) @ g.skew(np.array([dist, 0.0, 1.0])))
            best = np.min(np.linalg.norm(Fs @ m, axis=0) / np.linalg.norm(m, axis=0)) / np.linalg.norm(Fs)
            assert lo <= best < hi, (dist, best)

    def test_bad_input(self):
        with pytest.raises(ValueError, match=r"parametrization: expected one of .*got 'rows'"):
            g.reconstruct_fc(jnp.zeros(8), "rows")
        with pytest.raises(ValueError, match=r"params: expected shape \(13\), got \(8,\)"):
            g.reconstruct_fc(jnp.zeros(8), "svd")
        with pytest.raises(ValueError, match=r"pivot: expected 0, 1 or 2, got 3"):
            g.reconstruct_rank2_pivoted(jnp.zeros(8), 3)
        with pytest.raises(ValueError, match=r"F: expected shape \(3, 3\)"):
            g.fc_params_from_fundamental(jnp.zeros(9), "paper")
        with pytest.raises(ValueError, match=r"v: expected shape \(6\)"):
            g.orthonormal_pair_from_6d(jnp.zeros(5))


class TestEnforceRank2:
    def test_matches_svd_projection(self):
        rng = np.random.default_rng(6)
        for _ in range(10):
            F = rng.normal(size=(3, 3))
            U, s, Vt = np.linalg.svd(F)
            ref = U @ np.diag([s[0], s[1], 0.0]) @ Vt
            np.testing.assert_allclose(np.asarray(g.enforce_rank2(F)), ref, atol=1e-12)

    def test_rank2_input_unchanged_and_finite_grad(self):
        F = np.asarray(g.reconstruct_rank2(jnp.asarray(np.random.default_rng(7).normal(size=8))))
        np.testing.assert_allclose(np.asarray(g.enforce_rank2(F)), F, atol=1e-12)
        # repeated singular values (identity, zero): plain SVD gradients are NaN here
        for M in (np.eye(3), np.zeros((3, 3)), np.diag([1.0, 1.0, 0.0])):
            gr = jax.grad(lambda A: jnp.sum(g.enforce_rank2(A) ** 2))(jnp.asarray(M))
            assert np.all(np.isfinite(np.asarray(gr)))

    def test_gradients_generic(self):
        F = jnp.asarray(np.random.default_rng(8).normal(size=(3, 3)))
        check_grads(g.enforce_rank2, (F,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)


class TestSmallestEigenvector:
    def test_value_and_gradient(self):
        rng = np.random.default_rng(9)
        B = rng.normal(size=(5, 5))
        A = jnp.asarray(B @ B.T)
        v = np.asarray(g.smallest_eigenvector(A))
        w, V = np.linalg.eigh(np.asarray(A))
        assert same_up_to_scale(v, V[:, 0]) < 1e-10
        check_grads(g.smallest_eigenvector, (A,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)

    def test_repeated_eigenvalues_finite_gradient(self):
        for A in (jnp.eye(4), jnp.zeros((4, 4)), jnp.diag(jnp.array([0.0, 0.0, 1.0, 2.0]))):
            gr = jax.grad(lambda M: g.smallest_eigenvector(M)[0])(A)
            assert np.all(np.isfinite(np.asarray(gr)))


class TestHartleyNormalize:
    def test_unweighted_properties(self):
        rng = np.random.default_rng(10)
        pts = rng.uniform(0, 640, (50, 2))
        pn, T = g.hartley_normalize(pts)
        pn = np.asarray(pn)
        np.testing.assert_allclose(pn.mean(0), 0.0, atol=1e-10)
        np.testing.assert_allclose(np.linalg.norm(pn, axis=1).mean(), np.sqrt(2), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(g.transform_points(T, pts)), pn, atol=1e-10)

    def test_weights_select_points(self):
        rng = np.random.default_rng(11)
        pts = rng.uniform(0, 640, (20, 2))
        w = np.r_[np.ones(10), np.zeros(10)]
        _, Tw = g.hartley_normalize(pts, w)
        _, Tsub = g.hartley_normalize(pts[:10])
        np.testing.assert_allclose(np.asarray(Tw), np.asarray(Tsub), rtol=1e-6)

    def test_degenerate_finite(self):
        pts = np.full((8, 2), 3.0)
        for w in (np.ones(8), np.zeros(8)):
            pn, T = g.hartley_normalize(pts, w)
            assert np.all(np.isfinite(np.asarray(T))) and np.all(np.isfinite(np.asarray(pn)))

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="pts: expected shape"):
            g.hartley_normalize(jnp.zeros((5, 3)))
        with pytest.raises(ValueError, match="same number of points"):
            g.hartley_normalize(jnp.zeros((5, 2)), jnp.ones(4))


class TestWeightedEightPoint:
    def test_noiseless_recovers_gt(self):
        rng = np.random.default_rng(12)
        for forward in (False, True):
            K1, K2, R, t = random_camera_pair(rng, forward=forward)
            pts1, pts2, _ = project_scene(rng, K1, K2, R, t, n=40)
            F = g.weighted_eight_point(pts1, pts2, np.ones(40))
            assert same_up_to_scale(F, np_fundamental(K1, K2, R, t)) < 1e-8
            assert abs(np.abs(np.asarray(F)).max() - 1.0) < 1e-12

    def test_agrees_with_opencv_on_noisy_points(self):
        rng = np.random.default_rng(13)
        for _ in range(3):
            K1, K2, R, t = random_camera_pair(rng)
            pts1, pts2, _ = project_scene(rng, K1, K2, R, t, n=100, noise=0.5)
            F = np.asarray(g.weighted_eight_point(pts1, pts2, np.ones(100)))
            Fcv, _ = cv2.findFundamentalMat(pts1, pts2, cv2.FM_8POINT)
            assert same_up_to_scale(F, Fcv) < 1e-6
            assert np.linalg.svd(F, compute_uv=False)[2] < 1e-10

    def test_weights_ignore_outliers(self):
        rng = np.random.default_rng(14)
        K1, K2, R, t = random_camera_pair(rng)
        pts1, pts2, _ = project_scene(rng, K1, K2, R, t, n=60)
        pts2_bad = pts2.copy()
        pts2_bad[40:] = rng.uniform(0, 640, (20, 2))
        w = np.r_[np.ones(40), np.zeros(20)]
        F = g.weighted_eight_point(pts1, pts2_bad, w)
        assert same_up_to_scale(F, np_fundamental(K1, K2, R, t)) < 1e-8
        F_bad = g.weighted_eight_point(pts1, pts2_bad, np.ones(60))
        assert same_up_to_scale(F_bad, np_fundamental(K1, K2, R, t)) > 1e-3
        # scaling all weights changes nothing
        F2 = g.weighted_eight_point(pts1, pts2_bad, 7.5 * w)
        np.testing.assert_allclose(np.asarray(F2), np.asarray(F), atol=1e-10)

    def test_rank2_switch(self):
        rng = np.random.default_rng(15)
        K1, K2, R, t = random_camera_pair(rng)
        pts1, pts2, _ = project_scene(rng, K1, K2, R, t, n=30, noise=1.0)
        F = np.asarray(g.weighted_eight_point(pts1, pts2, np.ones(30), rank2=False))
        assert np.linalg.svd(F, compute_uv=False)[2] > 1e-8

    def test_jit_equals_eager_and_vmap_equals_loop(self):
        rng = np.random.default_rng(16)
        data = []
        for _ in range(3):
            K1, K2, R, t = random_camera_pair(rng)
            p1, p2, _ = project_scene(rng, K1, K2, R, t, n=32, noise=0.3)
            data.append((p1, p2, rng.uniform(0.1, 1.0, 32)))
        P1, P2, W = (np.stack(x) for x in zip(*data))
        batched = np.asarray(jax.vmap(g.weighted_eight_point)(P1, P2, W))
        jitted = jax.jit(g.weighted_eight_point)
        for i, (p1, p2, w) in enumerate(data):
            eager = np.asarray(g.weighted_eight_point(p1, p2, w))
            np.testing.assert_allclose(np.asarray(jitted(p1, p2, w)), eager, atol=1e-10)
            np.testing.assert_allclose(batched[i], eager, atol=1e-10)

    def test_gradients(self):
        rng = np.random.default_rng(17)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=16, noise=0.5)
        w = rng.uniform(0.2, 1.0, 16)

        def f(w_):
            return g.weighted_eight_point(jnp.asarray(p1), jnp.asarray(p2), w_)

        check_grads(f, (jnp.asarray(w),), order=1, modes=("fwd", "rev"), atol=1e-4, rtol=1e-4)

        def f2(q):
            return g.weighted_eight_point(jnp.asarray(p1), q, jnp.asarray(w))

        check_grads(f2, (jnp.asarray(p2),), order=1, modes=("fwd", "rev"), atol=1e-4, rtol=1e-4)

    @pytest.mark.parametrize("case", ["zero_weights", "few_weights", "collinear", "duplicated", "single_point"])
    def test_degenerate_finite_value_and_gradient(self, case):
        rng = np.random.default_rng(18)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, w = _degenerate(case, *project_scene(rng, K1, K2, R, t, n=20)[:2])

        def loss(p1_, p2_, w_):
            return jnp.sum(g.weighted_eight_point(p1_, p2_, w_) ** 2)

        val = loss(p1, p2, w)
        grads = jax.grad(loss, argnums=(0, 1, 2))(jnp.asarray(p1), jnp.asarray(p2), jnp.asarray(w))
        assert np.isfinite(float(val))
        for gr in grads:
            assert np.all(np.isfinite(np.asarray(gr))), case

    def test_float32_finite(self):
        with jax.enable_x64(False):
            rng = np.random.default_rng(19)
            K1, K2, R, t = random_camera_pair(rng)
            p1, p2, _ = project_scene(rng, K1, K2, R, t, n=40, noise=0.5)
            p1, p2 = p1.astype(np.float32), p2.astype(np.float32)
            F = g.weighted_eight_point(p1, p2, np.ones(40, np.float32))
            assert F.dtype == jnp.float32
            assert same_up_to_scale(F, np_fundamental(K1, K2, R, t)) < 0.05

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="weights: expected shape"):
            g.weighted_eight_point(jnp.zeros((8, 2)), jnp.zeros((8, 2)), jnp.ones((8, 1)))
        with pytest.raises(ValueError, match="pts1 and pts2 must have the same number"):
            g.weighted_eight_point(jnp.zeros((8, 2)), jnp.zeros((9, 2)), jnp.ones(8))


class TestSampsonResidual:
    def test_hand_computed(self):
        F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], np.float32)  # rectified: y2 = y1
        p1 = np.array([[10.0, 5.0], [3.0, 2.0]], np.float32)
        p2 = np.array([[4.0, 5.0], [3.0, 4.0]], np.float32)
        # residual y1 - y2, gradient norm sqrt(2): distance |y1 - y2| / sqrt(2)
        np.testing.assert_allclose(jax.jit(g.sampson_residual)(F, p1, p2), [0.0, 2.0 / np.sqrt(2.0)], atol=1e-5)

    def test_against_numpy(self):
        rng = np.random.default_rng(40)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=30, noise=2.0)
        F = np_fundamental(K1, K2, R, t)
        x1, x2 = np.c_[p1, np.ones(30)], np.c_[p2, np.ones(30)]
        l2, l1 = x1 @ F.T, x2 @ F
        ref = np.abs(np.sum(x2 * l2, 1)) / np.sqrt(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2)
        np.testing.assert_allclose(np.asarray(g.sampson_residual(F, p1, p2)), ref, rtol=1e-8, atol=1e-5)
        # scale and sign of F change nothing
        np.testing.assert_allclose(np.asarray(g.sampson_residual(-3.0 * F, p1, p2)), ref, rtol=1e-8, atol=1e-5)

    def test_finite_gradient_at_zero_residual_and_zero_F(self):
        rng = np.random.default_rng(41)
        K1, K2, R, t = random_camera_pair(rng)
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=10)
        F = jnp.asarray(np_fundamental(K1, K2, R, t))
        for F_ in (F, jnp.zeros((3, 3))):
            gr = jax.grad(lambda f: jnp.sum(g.sampson_residual(f, p1, p2)))(F_)
            assert np.all(np.isfinite(np.asarray(gr)))


def _outlier_scene(rng, n=200, outliers=0.5, noise=0.0, forward=False):
    K1, K2, R, t = random_camera_pair(rng, forward=forward)
    p1, p2, _ = project_scene(rng, K1, K2, R, t, n=n, noise=noise)
    k = int(n * outliers)
    p2 = p2.copy()
    p2[:k] = rng.uniform(0, 640, (k, 2))
    inlier = np.r_[np.zeros(k, bool), np.ones(n - k, bool)]
    return p1, p2, inlier, np_fundamental(K1, K2, R, t)


@jax.jit
def _consensus_value_and_grad(p1, p2, w):
    def loss(p1_, p2_, w_):
        return jnp.sum(g.consensus_eight_point(p1_, p2_, w_, jax.random.PRNGKey(5), hypotheses=16, top=2)[0] ** 2)

    return jax.value_and_grad(loss, argnums=(0, 1, 2))(p1, p2, w)


class TestConsensusEightPoint:
    def test_recovers_gt_through_half_outliers_where_the_8_point_fails(self):
        rng = np.random.default_rng(42)
        for forward in (False, True):
            p1, p2, inlier, F_gt = _outlier_scene(rng, forward=forward)
            w = np.ones(len(p1))
            F, w_final = g.consensus_eight_point(p1, p2, w, jax.random.PRNGKey(0), hypotheses=512, threshold=1.0)
            assert same_up_to_scale(F, F_gt) < 1e-6, forward
            F_plain = g.weighted_eight_point(p1, p2, w)  # the plain 8-point fails: inliers pixels off
            assert np.median(np.asarray(g.sampson_residual(F_plain, p1[inlier], p2[inlier]))) > 1.0
            assert np.max(np.asarray(g.sampson_residual(F, p1[inlier], p2[inlier]))) < 1e-5
            # the final weights keep the inliers and drop the outliers
            w_final = np.asarray(w_final)
            assert np.all(w_final[inlier] > 0.99) and np.mean(w_final[~inlier] > 0) < 0.05

    def test_agrees_with_opencv_ransac_on_noisy_points(self):
        rng = np.random.default_rng(43)
        p1, p2, inlier, F_gt = _outlier_scene(rng, n=300, outliers=0.4, noise=0.5)
        F = np.asarray(g.consensus_eight_point(p1, p2, np.ones(300), jax.random.PRNGKey(1), hypotheses=512,
                                               threshold=1.5)[0])
        Fcv, _ = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, 1.0, 0.999, 10000)
        d_ours = np.median(np.asarray(g.sampson_residual(F, p1[inlier], p2[inlier])))
        d_cv = np.median(np.asarray(g.sampson_residual(Fcv, p1[inlier], p2[inlier])))
        assert d_ours < 1.0 and d_ours < 1.5 * d_cv + 0.05, (d_ours, d_cv)

    def test_weights_guide_the_sampling(self):
        """80% outliers: uniform sampling with 64 sets misses, weights on the inliers find F."""
        rng = np.random.default_rng(44)
        p1, p2, inlier, F_gt = _outlier_scene(rng, n=200, outliers=0.8)
        key = jax.random.PRNGKey(2)
        F_u, _ = g.consensus_eight_point(p1, p2, np.ones(200), key, hypotheses=64, threshold=1.0, refine_iters=0)
        F_w, _ = g.consensus_eight_point(p1, p2, np.where(inlier, 1.0, 0.05), key, hypotheses=64, threshold=1.0)
        assert same_up_to_scale(F_u, F_gt) > 1e-3
        assert same_up_to_scale(F_w, F_gt) < 1e-6

    def test_fixed_key_is_deterministic_and_jit_vmap_agree(self):
        rng = np.random.default_rng(45)
        data = [_outlier_scene(rng, n=64, outliers=0.3, noise=0.3)[:2] for _ in range(3)]
        P1, P2 = (np.stack(x) for x in zip(*data))
        W = rng.uniform(0.2, 1.0, (3, 64))
        keys = jax.random.split(jax.random.PRNGKey(3), 3)

        def f(a, b, w, k):
            return g.consensus_eight_point(a, b, w, k, hypotheses=16, top=2, refine_iters=1)[0]

        batched = np.asarray(jax.vmap(f)(P1, P2, W, keys))
        jitted = jax.jit(f)
        eager = np.asarray(f(P1[0], P2[0], W[0], keys[0]))  # op by op: slow, once
        np.testing.assert_allclose(np.asarray(jitted(P1[0], P2[0], W[0], keys[0])), eager, atol=1e-10)
        for i in range(3):
            one = np.asarray(jitted(P1[i], P2[i], W[i], keys[i]))
            np.testing.assert_array_equal(np.asarray(jitted(P1[i], P2[i], W[i], keys[i])), one)
            np.testing.assert_allclose(batched[i], one, atol=1e-10)

    def test_gradient_through_the_refit(self):
        """Noise-free inliers, far outliers: the chosen set is locally constant, so finite differences apply."""
        rng = np.random.default_rng(46)
        p1, p2, inlier, _ = _outlier_scene(rng, n=40, outliers=0.25, noise=0.2)
        w = rng.uniform(0.5, 1.0, 40)
        key = jax.random.PRNGKey(4)
        f = jax.jit(lambda q, w_: g.consensus_eight_point(jnp.asarray(p1), q, w_, key, hypotheses=64, threshold=3.0,
                                                          refine_iters=2)[0])
        check_grads(lambda w_: f(jnp.asarray(p2), w_), (jnp.asarray(w),), order=1, modes=("rev",), atol=1e-4, rtol=1e-3)
        check_grads(lambda q: f(q, jnp.asarray(w)), (jnp.asarray(p2),), order=1, modes=("rev",), atol=1e-4, rtol=1e-3)

    @pytest.mark.parametrize("case", ["zero_weights", "few_weights", "collinear", "duplicated"])
    def test_degenerate_finite_value_and_gradient(self, case):
        rng = np.random.default_rng(47)
        p1, p2, w = _degenerate(case, *_outlier_scene(rng, n=20, outliers=0.0)[:2])

        val, grads = _consensus_value_and_grad(jnp.asarray(p1), jnp.asarray(p2), jnp.asarray(w))
        assert np.isfinite(float(val))
        for gr in grads:
            assert np.all(np.isfinite(np.asarray(gr))), case

    def test_bad_input(self):
        key = jax.random.PRNGKey(0)
        with pytest.raises(ValueError, match="at least 8 correspondences, got 7"):
            g.consensus_eight_point(jnp.zeros((7, 2)), jnp.zeros((7, 2)), jnp.ones(7), key)
        with pytest.raises(ValueError, match="top <= hypotheses"):
            g.consensus_eight_point(jnp.zeros((8, 2)), jnp.zeros((8, 2)), jnp.ones(8), key, hypotheses=4, top=8)
        with pytest.raises(ValueError, match="threshold must be > 0"):
            g.consensus_eight_point(jnp.zeros((8, 2)), jnp.zeros((8, 2)), jnp.ones(8), key, threshold=0.0)
        with pytest.raises(ValueError, match="weights: expected shape"):
            g.consensus_eight_point(jnp.zeros((8, 2)), jnp.zeros((8, 2)), jnp.ones((8, 1)), key)


class TestEpipolarLinesAndRescale:
    def test_lines_contain_points(self):
        rng = np.random.default_rng(20)
        K1, K2, R, t = random_camera_pair(rng)
        F = np.asarray(g.fundamental_from_pose(K1, K2, R, t))
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=10)
        l2 = np.asarray(g.epipolar_lines(F, p1))
        l1 = np.asarray(g.epipolar_lines(F.T, p2))
        d2 = np.abs(np.sum(l2 * np.c_[p2, np.ones(10)], 1)) / np.linalg.norm(l2[:, :2], axis=1)
        d1 = np.abs(np.sum(l1 * np.c_[p1, np.ones(10)], 1)) / np.linalg.norm(l1[:, :2], axis=1)
        assert d2.max() < 1e-8 and d1.max() < 1e-8

    def test_resize_matrix_matches_cv2_pixel_centres(self):
        S = np.asarray(g.resize_matrix((640, 480), (320, 120)))
        # pixel (0,0) of the small image covers the centre of the 2x4 block of the big one
        np.testing.assert_allclose(S @ np.array([0.5, 1.5, 1.0]), [0.0, 0.0, 1.0], atol=1e-12)
        img = np.zeros((480, 640), np.float32)
        img[200:204, 300:302] = 1.0  # a blob centred at (300.5, 201.5)
        small = cv2.resize(img, (320, 120), interpolation=cv2.INTER_AREA)
        ys, xs = np.nonzero(small)
        c = np.array([np.average(xs, weights=small[ys, xs]), np.average(ys, weights=small[ys, xs])])
        np.testing.assert_allclose(c, (S @ np.array([300.5, 201.5, 1.0]))[:2], atol=1e-6)

    def test_rescale_keeps_correspondences(self):
        rng = np.random.default_rng(21)
        K1, K2, R, t = random_camera_pair(rng)
        F = np.asarray(g.fundamental_from_pose(K1, K2, R, t))
        p1, p2, _ = project_scene(rng, K1, K2, R, t, n=15)
        S1 = np.asarray(g.resize_matrix((640, 480), (416, 128)))
        S2 = np.asarray(g.resize_matrix((640, 480), (200, 100)))
        Fs = np.asarray(g.rescale_fundamental(F, S1, S2))
        q1 = np.asarray(g.transform_points(S1, p1))
        q2 = np.asarray(g.transform_points(S2, p2))
        assert np.abs(_residual(Fs, q1, q2)).max() < 1e-10
        # and the rescaled F equals the F of the rescaled intrinsics (pure scaling part)
        back = np.asarray(g.rescale_fundamental(Fs, np.linalg.inv(S1), np.linalg.inv(S2)))
        assert same_up_to_scale(back, F) < 1e-12

    def test_essential(self):
        rng = np.random.default_rng(22)
        K1, K2, R, t = random_camera_pair(rng)
        F = g.fundamental_from_pose(K1, K2, R, t)
        E = np.asarray(g.essential_from_fundamental(F, K1, K2))
        tx = np.asarray(g.skew(t))
        assert same_up_to_scale(E, tx @ R) < 1e-10


def _to_unit_np(W, H):  # x_n = (2x + 1)/W - 1
    return np.array([[2.0 / W, 0.0, 1.0 / W - 1.0], [0.0, 2.0 / H, 1.0 / H - 1.0], [0.0, 0.0, 1.0]])


def test_singular_value_ratio_against_numpy():
    """σ₂/σ₁ of T₂⁻ᵀ F T₁⁻¹ (float64 numpy reference), for the true F of random camera pairs and a
    constructed ratio; invariant to scale and sign; jit == eager; vmap == loop."""
    rng = np.random.default_rng(11)
    Fs = []
    for _ in range(4):
        K1, K2, R, t = random_camera_pair(rng)
        Fs.append(np_fundamental(K1, K2, R, t))
    U, _, Vt = np.linalg.svd(rng.normal(size=(3, 3)))
    Fs.append(_to_unit_np(320, 240).T @ (U @ np.diag([2.0, 0.5, 0.0]) @ Vt) @ _to_unit_np(640, 480))
    size1, size2 = np.array([640.0, 480.0]), np.array([320.0, 240.0])
    for F in Fs:
        s = np.linalg.svd(np.linalg.inv(_to_unit_np(320, 240)).T @ F @ np.linalg.inv(_to_unit_np(640, 480)),
                          compute_uv=False)
        got = g.singular_value_ratio(F, size1, size2)
        np.testing.assert_allclose(got, s[1] / s[0], rtol=1e-10)
        np.testing.assert_allclose(g.singular_value_ratio(-7.5 * F, size1, size2), got, rtol=1e-10)
        np.testing.assert_allclose(jax.jit(g.singular_value_ratio)(F, size1, size2), got, rtol=1e-10)
    np.testing.assert_allclose(g.singular_value_ratio(Fs[-1], size1, size2), 0.25, rtol=1e-10)
    batched = jax.vmap(g.singular_value_ratio, in_axes=(0, None, None))(np.stack(Fs), size1, size2)
    np.testing.assert_allclose(batched, [g.singular_value_ratio(F, size1, size2) for F in Fs], rtol=1e-12)


def test_singular_value_ratio_degenerate_and_bad_input():
    size = np.array([640.0, 480.0])
    rank1 = np.outer([0.0, 0.0, 1.0], [0.0, 0.0061, -1.0])  # lines that hardly depend on the point
    assert float(g.singular_value_ratio(rank1, size, size)) < 1e-12
    assert float(g.singular_value_ratio(np.zeros((3, 3)), size, size)) == 0.0
    with pytest.raises(ValueError, match="F"):
        g.singular_value_ratio(np.eye(2), size, size)
    with pytest.raises(ValueError, match="size1"):
        g.singular_value_ratio(np.eye(3), np.array([640.0]), size)


def test_point_line_distance_against_numpy():
    """Against float64 numpy; the same for a rescaled or negated line; jit == eager; a zero-normal line finite."""
    rng = np.random.default_rng(11)
    pts = rng.uniform(0, 100, size=(6, 2))
    lines = rng.normal(size=(6, 3))
    want = np.abs(pts[:, 0] * lines[:, 0] + pts[:, 1] * lines[:, 1] + lines[:, 2]) / np.hypot(lines[:, 0], lines[:, 1])
    got = g.point_line_distance(jnp.asarray(pts), jnp.asarray(lines))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    np.testing.assert_allclose(g.point_line_distance(jnp.asarray(pts), -4.0 * jnp.asarray(lines)), want, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(g.point_line_distance)(pts, lines), got, rtol=1e-6)
    flat = np.zeros((1, 3))
    flat[0, 2] = 1.0
    assert np.isfinite(np.asarray(g.point_line_distance(jnp.asarray(pts[:1]), jnp.asarray(flat)))).all()
