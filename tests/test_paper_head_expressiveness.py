"""tools/paper_head_expressiveness.py and its fc_head_sets, fc_head_layers: the bounded fit, virtual
points and a set's rows."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from tools import fc_head_layers, fc_head_sets
from tools import paper_head_expressiveness as phe


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def _grid_min(Fn, layer, bound, n=401):
    """Brute force of ``min |F_n m̂|`` over the box (float64 reference of ``Layer.best_m``)."""
    i, j = layer.free
    a, b = np.meshgrid(np.linspace(-bound, bound, n), np.linspace(-bound, bound, n))
    m = np.zeros((3, a.size))
    m[i], m[j], m[layer.pivot] = a.ravel(), b.ravel(), -1.0
    A = Fn.T if layer.transpose else Fn
    return np.min(np.linalg.norm(A @ m, axis=0) / np.linalg.norm(m, axis=0))


@pytest.mark.parametrize("name", sorted(fc_head_layers.LAYERS))
def test_best_m_is_the_box_minimum(name):
    layer = fc_head_layers.LAYERS[name]
    rng = np.random.default_rng(0)
    for bound in (0.3, 1.0, 10.0):
        for _ in range(3):
            Fn = rng.normal(size=(3, 2)) @ rng.normal(size=(2, 3))
            Fn /= np.abs(Fn).max()
            r, m = layer.best_m(Fn, bound)
            assert abs(m[layer.pivot] + 1.0) < 1e-12 and np.abs(np.delete(m, layer.pivot)).max() <= bound + 1e-9
            ref = _grid_min(Fn, layer, bound)
            # never above the grid's minimum, and below it by at most the residual's change over a grid step
            step = 2 * bound / 400
            assert ref - 2 * np.linalg.norm(Fn, 2) * step - 1e-9 <= r <= ref + 1e-9, (bound, r, ref)
            # the fit has null vector m and distance r
            Fm = layer.fit(Fn, m)
            np.testing.assert_allclose(np.linalg.norm(Fm - Fn), r, atol=1e-12)
            np.testing.assert_allclose((Fm.T if layer.transpose else Fm) @ m, 0.0, atol=1e-12)
            np.testing.assert_allclose(layer.build(layer.params_of(Fm, m)), Fm, atol=1e-12)


def test_stereo_pairs():
    """Synthetic stereo: the paper layer needs |α| in the hundreds; pivot1 and svd are exact."""
    pairs = fc_head_sets.load_synthetic("kitti_stereo", "test", 3, None)
    rng = np.random.default_rng(0)
    for p in pairs:
        fc_head_sets.virtual_points(p, rng)
        x1 = np.c_[p.pts1, np.ones(len(p.pts1))]
        x2 = np.c_[p.pts2, np.ones(len(p.pts2))]
        lines = x1 @ p.F.T
        dist = np.abs(np.sum(x2 * lines, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)
        assert len(p.pts1) > 100 and dist.max() < 1e-6  # on the GT epipolar lines
        w, h = p.size2
        assert np.all((p.pts2 >= -1e-6) & (p.pts2 <= np.array([w - 1, h - 1]) + 1e-6))
    prior = fc_head_layers.prior_head_F(fc_head_sets.load_synthetic("kitti_stereo", "train", 5, None))
    assert fc_head_layers.prior_pivot(prior) == 0
    rows = {r.layer: r for r in phe.evaluate_set("s", pairs, prior, 1.0, refine=False)}
    assert set(rows) == {"paper", "transposed", "pivot1 (prior pivot)", "svd"}
    assert np.all(rows["paper"].coef > 50) and np.all(rows["paper"].residual > 0.5)
    assert np.all(rows["pivot1 (prior pivot)"].coef < 0.1) and np.all(rows["pivot1 (prior pivot)"].residual < 1e-8)
    assert np.all(rows["svd"].residual < 1e-12) and np.all(rows["svd"].med < 1e-12)
    assert np.all(rows["paper"].med > 1.0)


def test_refine_keeps_the_bound_and_lowers_med():
    pairs = fc_head_sets.load_synthetic("kitti_stereo", "test", 1, None)
    fc_head_sets.virtual_points(pairs[0], np.random.default_rng(1))
    p, layer = pairs[0], fc_head_layers.LAYERS["paper"]
    Fn = fc_head_sets.head_F(p)
    _, m = layer.best_m(Fn, 1.0)
    F0 = layer.fit(Fn, m)
    F1 = fc_head_layers.refine_med(p, layer, Fn, m, 1.0)
    assert fc_head_sets.m_ed(p, fc_head_sets.pixel_F(p, F1)) <= fc_head_sets.m_ed(p, fc_head_sets.pixel_F(p, F0))
    n = np.linalg.svd(F1)[2][2]
    assert max(abs(n[0]), abs(n[1])) / abs(n[2]) <= 1.0 + 1e-6  # still |α|, |β| <= 1


def test_descent_in_normalized_coordinates_reaches_the_gt_where_pixels_stall():
    """The diagnosis of docs/NOTES.md ("F heads"): the paper's layer from its default start, its outputs
    descended with the paper loss, on forward-motion pairs; L1/L2 in [-1, 1] coordinates reach the GT F,
    in pixels they do not move the entries that decide the epipolar lines."""
    pairs = fc_head_sets.load_synthetic("kitti_odometry", "test", 4, None)
    prior_pairs = fc_head_sets.load_synthetic("kitti_odometry", "train", 8, None)
    rng = np.random.default_rng(0)
    for p in pairs:
        fc_head_sets.virtual_points(p, rng)
    prior_n = phe.prior_head_F(prior_pairs)
    pix, _ = phe.descent(pairs, prior_n, "paper", "default", 300, num_points=50, f_frame="pixels")
    norm, _ = phe.descent(pairs, prior_n, "paper", "default", 300, num_points=50, f_frame="normalized")
    assert np.all(np.isfinite(pix)) and np.all(np.isfinite(norm))
    assert np.median(norm) < 1.0 < np.median(pix), (norm, pix)
