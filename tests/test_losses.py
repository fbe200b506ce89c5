"""fmat_jax.losses: each term against a NumPy reference, sign invariance, switches, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _scenes import np_fundamental, project_scene, random_camera_pair
from fmat_jax import losses as L


@pytest.fixture(autouse=True)
def _float64_strict():
    with jax.enable_x64(True), jax.numpy_rank_promotion("raise"):
        yield


def _pair(seed=0, n=20, noise=0.3):
    rng = np.random.default_rng(seed)
    K1, K2, R, t = random_camera_pair(rng)
    p1, p2, _ = project_scene(rng, K1, K2, R, t, n=n, noise=noise)
    return np_fundamental(K1, K2, R, t), p1, p2


class TestFmatrixTerms:
    def test_zero_at_gt_for_any_scale_and_sign(self):
        F, *_ = _pair()
        for c in (1.0, -1.0, 5.0, -0.01):
            l1, l2 = L.fmatrix_l1_l2(c * F, F)
            assert float(l1) < 1e-12 and float(l2) < 1e-12

    def test_hand_value_and_sign_choice(self):
        F_gt = np.array([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]])
        F = np.array([[0.0, 0, 0.5], [0, 0, 1], [0, -1, 0]])  # ≈ −F_gt with one extra entry
        l1, l2 = L.fmatrix_l1_l2(F, F_gt)
        np.testing.assert_allclose([float(l1), float(l2)], [0.5, 0.25])

    def test_epipolar_term_numpy(self):
        F, p1, p2 = _pair(1)
        mask = np.r_[np.ones(15), np.zeros(5)]
        Fn = F / np.abs(F).max()
        r = np.einsum("ni,ij,nj->n", np.c_[p2, np.ones(20)], Fn, np.c_[p1, np.ones(20)])
        np.testing.assert_allclose(float(L.epipolar_term(3.0 * F, p1, p2, mask)), np.abs(r[:15]).mean(), rtol=1e-10)

    def test_normalized_frame_numpy(self):
        # T maps the pixel area [-0.5, W - 0.5] x [-0.5, H - 0.5] onto [-1, 1]^2; the F of those coordinates
        # is T^-T F T^-1, and x2_n^T F_n x1_n = x2^T F x1 for every pair of points
        F, p1, p2 = _pair(3, noise=0.0)
        W, H = 640.0, 480.0
        T = np.array([[2 / W, 0, 1 / W - 1], [0, 2 / H, 1 / H - 1], [0, 0, 1]])
        Ti = np.linalg.inv(T)
        Fn = np.asarray(L.to_normalized_frame(jnp.asarray(F), W, H))
        np.testing.assert_allclose(Fn, Ti.T @ F @ Ti, rtol=1e-10, atol=1e-14)
        corners = np.array([[-0.5, -0.5, 1.0], [W - 0.5, H - 0.5, 1.0]])
        np.testing.assert_allclose((T @ corners.T).T[:, :2], [[-1, -1], [1, 1]], atol=1e-12)
        x1, x2 = np.c_[p1, np.ones(20)], np.c_[p2, np.ones(20)]
        r = np.einsum("ni,ij,nj->n", x2, F, x1)
        rn = np.einsum("ni,ij,nj->n", (T @ x2.T).T, Fn, (T @ x1.T).T)
        np.testing.assert_allclose(rn, r, rtol=1e-8, atol=1e-12)

    def test_geometric_term_clamps(self):
        F, p1, p2 = _pair(2, noise=0.0)
        mask = np.ones(20)
        assert float(L.geometric_term(F, p1, p2, mask, 10.0)) < 1e-3
        far = p2 + np.array([0.0, 500.0])
        assert abs(float(L.geometric_term(F, p1, far, mask, 10.0)) - 10.0) < 1e-6


class TestMatcherTerms:
    def test_cross_entropy(self):
        cells = np.array([[3.5, 3.5], [11.5, 3.5], [3.5, 11.5], [11.5, 11.5]])
        target = np.array([[12.0, 10.0], [2.0, 1.0]])  # nearest cells 3 and 0
        peaked = np.full((2, 4), -20.0)
        peaked[0, 3] = peaked[1, 0] = 20.0
        assert float(L.match_cross_entropy(peaked, cells, target, np.ones(2))) < 1e-10
        uniform = np.zeros((2, 4))
        np.testing.assert_allclose(float(L.match_cross_entropy(uniform, cells, target, np.ones(2))), np.log(4))
        # invalid targets are ignored
        wrong = peaked[:, ::-1].copy()
        v = float(L.match_cross_entropy(np.stack([peaked[0], wrong[1]]), cells, target, np.array([1.0, 0.0])))
        assert v < 1e-10

    def test_match_l1_clamped(self):
        pred = np.array([[0.0, 0.0], [1.0, 1.0]])
        tgt = np.array([[3.0, 4.0], [101.0, 1.0]])
        np.testing.assert_allclose(float(L.match_l1(pred, tgt, np.ones(2), 8.0)), (7.0 + 8.0) / 2)

    def test_match_epipolar_distance_from_the_gt_line_clamped(self):
        F, p1, p2 = _pair(4, noise=0.0)
        mask = np.ones(20)
        assert float(L.match_epipolar(p1, p2, 5.0 * F, mask, 2.0)) < 1e-8  # on the lines, any scale of F_gt
        x1 = np.c_[p1, np.ones(20)]
        line = x1 @ F.T
        normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
        off = np.r_[np.full(10, 0.5), np.full(10, 7.0)]  # across the line: 0.5 px, then 7 px (clamped to 2)
        got = float(L.match_epipolar(p1, p2 + off[:, None] * normal, F, mask, 2.0))
        np.testing.assert_allclose(got, (10 * 0.5 + 10 * 2.0) / 20, rtol=1e-6)
        along = np.c_[-normal[:, 1], normal[:, 0]]  # along the line: no distance
        assert float(L.match_epipolar(p1, p2 + 3.0 * along, F, mask, 2.0)) < 1e-6
        np.testing.assert_allclose(float(L.match_epipolar(p1, p2 + off[:, None] * normal, F,
                                                          np.r_[np.ones(10), np.zeros(10)], 2.0)), 0.5, rtol=1e-6)

    def test_inlier_labels_and_bce(self):
        F, p1, p2 = _pair(3, noise=0.0)
        p2_bad = p2.copy()
        p2_bad[10:] += np.array([0.0, 40.0])
        lab = np.asarray(L.inlier_labels(p1, p2_bad, F, 2.0))
        np.testing.assert_array_equal(lab, np.r_[np.ones(10), np.zeros(10)])
        lab_dense = np.asarray(L.inlier_labels(p1, p2_bad, F, 2.0, p2, np.r_[np.ones(5), np.zeros(15)]))
        np.testing.assert_array_equal(lab_dense, np.r_[np.ones(5), np.zeros(15)])
        logits_good = np.where(lab > 0, 10.0, -10.0)
        assert float(L.inlier_bce(logits_good, lab, np.ones(20))) < 1e-3
        assert float(L.inlier_bce(-logits_good, lab, np.ones(20))) > 5.0
        # class balance: the mean of the two class means
        np.testing.assert_allclose(float(L.inlier_bce(np.zeros(20), lab, np.ones(20))), np.log(2))


class TestBatchLoss:
    def _batch(self):
        F, p1, p2 = _pair(4)
        mask = np.ones(20)
        batch = {"F": F[None], "points1": p1[None], "points2": p2[None], "points_mask": mask[None]}
        return F, batch

    def test_weights_and_switches(self):
        F, batch = self._batch()
        F_est = F + 1e-3 * np.random.default_rng(0).normal(size=(3, 3))
        out = {"F": F_est[None]}
        loss, terms = L.batch_loss(out, batch, {})
        want = 0.1 * terms["l1"] + 0.01 * terms["l2"] + 0.001 * terms["epipolar"]
        np.testing.assert_allclose(float(loss), float(want), rtol=1e-12)
        loss0, _ = L.batch_loss(out, batch, {"epipolar": 0.0})
        np.testing.assert_allclose(float(loss0), float(0.1 * terms["l1"] + 0.01 * terms["l2"]), rtol=1e-12)
        loss_g, _ = L.batch_loss(out, batch, {"geometric": 1.0})
        np.testing.assert_allclose(float(loss_g), float(want + terms["geometric"]), rtol=1e-12)
        # F terms gated off before f_loss_start
        early, _ = L.batch_loss(out, batch, {"f_loss_start": 0.5}, progress=0.1)
        late, _ = L.batch_loss(out, batch, {"f_loss_start": 0.5}, progress=0.6)
        assert float(early) == 0.0 and float(late) == pytest.approx(float(want))

    def test_normalized_frame_compares_the_unit_coordinate_F(self):
        F, batch = self._batch()
        H, W = 48, 64
        batch = {**batch, "image1": np.zeros((1, H, W))}
        F_est = F + 1e-3 * np.random.default_rng(1).normal(size=(3, 3)) * np.abs(F)
        _, terms = L.batch_loss({"F": F_est[None]}, batch, {"f_frame": "normalized"})
        l1, l2 = L.fmatrix_l1_l2(L.to_normalized_frame(F_est, W, H), L.to_normalized_frame(F, W, H))
        np.testing.assert_allclose([float(terms["l1"]), float(terms["l2"])], [float(l1), float(l2)], rtol=1e-12)
        _, pix = L.batch_loss({"F": F_est[None]}, batch, {})
        assert abs(float(pix["l1"]) - float(l1)) > 1e-6  # a different comparison, not the pixel one
        # the l_e and geometric terms stay in pixels
        np.testing.assert_allclose(float(terms["epipolar"]), float(pix["epipolar"]), rtol=1e-12)
        # zero at the GT, for any scale and sign
        _, at_gt = L.batch_loss({"F": -3.0 * F[None]}, batch, {"f_frame": "normalized"})
        assert float(at_gt["l1"]) < 1e-10
        # the upper-left entries, nearly invisible to the pixel frame, are seen in the normalized one
        dF = np.zeros((3, 3))
        dF[0, 0] = 1e-3 * np.abs(F).max() / W**2
        _, a = L.batch_loss({"F": (F + dF)[None]}, batch, {})
        _, b = L.batch_loss({"F": (F + dF)[None]}, batch, {"f_frame": "normalized"})
        assert float(b["l1"]) > 100 * float(a["l1"])

    def test_pass_gamma_adds_the_earlier_passes_f_loss(self):
        """loss.pass_gamma: each earlier pass k of K is weighted pass_gamma^(K-1-k), its F loss the same
        weighted l1 + l2 + l_e (+ geometric) as the last pass's; 0 leaves F_passes unread."""
        F, batch = self._batch()
        rng = np.random.default_rng(2)
        passes = np.stack([F + s * rng.normal(size=(3, 3)) * np.abs(F) for s in (3e-2, 1e-2, 3e-3)])  # (K=3, 3, 3)
        out = {"F": passes[-1][None], "F_passes": passes[None]}
        cfg = {"geometric": 0.5}
        single = [float(L.batch_loss({"F": f[None]}, batch, cfg)[0]) for f in passes]
        loss, terms = L.batch_loss(out, batch, {**cfg, "pass_gamma": 0.8})
        np.testing.assert_allclose(float(loss), single[2] + 0.8 * single[1] + 0.64 * single[0], rtol=1e-10)
        np.testing.assert_allclose(float(terms["earlier_passes"]), 0.8 * single[1] + 0.64 * single[0], rtol=1e-10)
        off, off_terms = L.batch_loss(out, batch, cfg)
        np.testing.assert_allclose(float(off), single[2], rtol=1e-12)
        assert "earlier_passes" not in off_terms
        # gated by f_loss_start with the other F terms
        assert float(L.batch_loss(out, batch, {"pass_gamma": 0.8, "f_loss_start": 0.5}, progress=0.1)[0]) == 0.0
        # the gradient reaches every pass
        g = jax.grad(lambda fp: L.batch_loss({"F": fp[:, -1], "F_passes": fp}, batch, {"pass_gamma": 0.8})[0])(
            jnp.asarray(passes[None]))
        assert np.all(np.abs(np.asarray(g)).reshape(3, -1).max(1) > 0) and np.all(np.isfinite(np.asarray(g)))
        with pytest.raises(ValueError, match=r"loss.pass_gamma: expected a number >= 0"):
            L.batch_loss(out, batch, {"pass_gamma": -0.5})

    def test_normalized_frame_bad_input(self):
        F, batch = self._batch()
        with pytest.raises(ValueError, match="loss.f_frame: expected one of"):
            L.batch_loss({"F": F[None]}, batch, {"f_frame": "unit"})
        with pytest.raises(ValueError, match="needs the batch's image1"):
            L.batch_loss({"F": F[None]}, batch, {"f_frame": "normalized"})

    def test_unknown_field(self):
        F, batch = self._batch()
        with pytest.raises(ValueError, match="unknown fields.*'gamma'"):
            L.batch_loss({"F": F[None]}, batch, {"gamma": 1.0})

    def test_finite_gradient_even_for_zero_prediction(self):
        F, batch = self._batch()

        def f(Fp):
            return L.batch_loss({"F": Fp}, batch, {"geometric": 0.1})[0]

        for Fp in (F[None] * 1.01, np.zeros((1, 3, 3))):
            g = jax.grad(f)(jnp.asarray(Fp))
            assert np.all(np.isfinite(np.asarray(g)))
        batch_n = {**batch, "image1": np.zeros((1, 48, 64))}
        for Fp in (F[None] * 1.01, np.zeros((1, 3, 3))):
            g = jax.grad(lambda Fp: L.batch_loss({"F": Fp}, batch_n, {"f_frame": "normalized"})[0])(jnp.asarray(Fp))
            assert np.all(np.isfinite(np.asarray(g)))
