"""Sub-pixel match refinement (fmat_jax.subpixel): against a float64 numpy reference, known shifts
recovered, jit == eager, vmap == loop, degenerate input finite, bad input raising."""

from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmat_jax import subpixel


def _texture(h=64, w=80, seed=0, blur=1.2):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float64), (0, 0), blur)
    return (img - img.min()) / (img.max() - img.min())


def _shifted(img, dx, dy):
    """``out(x, y) = img(x - dx, y - dy)``: content moved by (+dx, +dy), bicubic."""
    M = np.float64([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def _sample_ref(img, x, y):
    h, w = img.shape
    x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    x0, y0 = np.clip(np.floor(x), 0, w - 2).astype(int), np.clip(np.floor(y), 0, h - 2).astype(int)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def _refine_ref(img1, img2, p1, p2, r, search, fine_step, eps=1e-3, edge_moves=False):
    """Plain float64 loops of the same definition."""
    o = np.arange(-r, r + 1)
    gx, gy = np.meshgrid(o, o)

    def zn(v):
        v = v - v.mean()
        return v / (v.std() + eps)

    def para(lft, c0, rgt):
        curv = lft - 2 * c0 + rgt
        return float(np.clip(0.5 * (lft - rgt) / curv, -0.5, 0.5)) if curv < -1e-6 else 0.0

    def peak(t, b, half, step):
        side = 2 * half + 1
        s = np.zeros((side, side))
        for iy in range(side):
            for ix in range(side):
                dx, dy = (ix - half) * step, (iy - half) * step
                s[iy, ix] = np.mean(zn(_sample_ref(img2, b[0] + dx + gx, b[1] + dy + gy).ravel()) * t)
        iy, ix = np.unravel_index(np.argmax(s), s.shape)
        edge = ix in (0, side - 1) or iy in (0, side - 1)
        jy, jx = min(max(iy, 1), side - 2), min(max(ix, 1), side - 2)
        new = b + step * np.array([jx - half + para(s[jy, jx - 1], s[jy, jx], s[jy, jx + 1]),
                                   jy - half + para(s[jy - 1, jx], s[jy, jx], s[jy + 1, jx])])
        if edge_moves and edge:
            new = b + step * np.array([ix - half, iy - half])
        return new, s[iy, ix], edge

    out, scores, valid = [], [], []
    h1, w1 = img1.shape
    h2, w2 = img2.shape
    for a, b in zip(np.float64(p1), np.float64(p2)):
        t = zn(_sample_ref(img1, a[0] + gx, a[1] + gy).ravel())
        new, score, edge = peak(t, b, search, 1.0)
        if fine_step > 0:
            new, score2, _ = peak(t, new, 2, fine_step)
            score = max(score, score2)
        m = r + search
        inside = (r <= a[0] <= w1 - 1 - r and r <= a[1] <= h1 - 1 - r
                  and m <= b[0] <= w2 - 1 - m and m <= b[1] <= h2 - 1 - m)
        ok = inside and not edge
        out.append(new if ok or (edge_moves and inside) else b), scores.append(score), valid.append(ok)
    return np.array(out), np.array(scores), np.array(valid)


@pytest.fixture(scope="module")
def scene():
    img1 = _texture()
    rng = np.random.default_rng(1)
    p1 = np.stack([rng.uniform(12, 68, 30), rng.uniform(12, 52, 30)], -1)
    return img1, p1


@pytest.mark.parametrize("fine_step, edge_moves", [(0.0, False), (0.25, False), (0.0, True)])
def test_matches_the_float64_reference(scene, fine_step, edge_moves):
    img1, p1 = scene
    img2 = _shifted(img1, 1.3, -0.6)
    rng = np.random.default_rng(2)
    p2 = p1 + rng.uniform(-1.5, 1.5, p1.shape) * (2.5 if edge_moves else 1.0)  # some peaks on the edge
    got = jax.device_get(subpixel.refine_matches(img1, img2, p1, p2, radius=4, search=3, fine_step=fine_step,
                                                 edge_moves=edge_moves))
    ref = _refine_ref(img1, img2, p1, p2, 4, 3, fine_step, edge_moves=edge_moves)
    if edge_moves:
        assert 0 < np.sum(~ref[2]) < len(p1)  # the case is exercised
    np.testing.assert_array_equal(got[2], ref[2])
    np.testing.assert_allclose(got[1], ref[1], atol=2e-4)
    np.testing.assert_allclose(got[0], ref[0], atol=2e-3)


@pytest.mark.parametrize("dx, dy", [(0.0, 0.0), (0.3, -0.2), (-1.4, 0.45), (2.25, 1.1)])
def test_recovers_a_known_subpixel_shift(scene, dx, dy):
    """Image 2 = image 1 moved by (dx, dy); from a guess 2 px off (rounded to whole pixels) the
    refined match lands within a few hundredths of a pixel of the truth; one stage (a parabola
    on the whole-pixel grid) is several times worse, which is why the second grid exists."""
    img1, p1 = scene
    img2 = _shifted(img1, dx, dy)
    truth = p1 + [dx, dy]
    guess = np.round(truth + np.float64([1.6, -1.2]))
    new, score, valid = jax.device_get(subpixel.refine_matches(img1, img2, p1, guess, radius=5, search=3))
    assert valid.all() and (score > 0.85).all()
    err = np.linalg.norm(new - truth, axis=1)
    assert np.median(err) < 0.05 and err.max() < 0.1, err
    one_stage = jax.device_get(subpixel.refine_matches(img1, img2, p1, guess, radius=5, search=3, fine_step=0))[0]
    assert np.median(np.linalg.norm(one_stage - truth, axis=1)) > 2 * np.median(err)


def test_jit_equals_eager_and_vmap_equals_loop(scene):
    img1, p1 = scene
    img2 = _shifted(img1, 0.7, 0.4)
    p2 = p1 + 0.5
    def fn(a, b, c, d):
        return subpixel.refine_matches(a, b, c, d, radius=3, search=2)
    eager = fn(img1, img2, p1, p2)
    jitted = jax.jit(fn)(img1, img2, p1, p2)
    for e, j in zip(eager, jitted):
        np.testing.assert_allclose(np.asarray(e, np.float64), np.asarray(j, np.float64), atol=1e-5)
    imgs2 = np.stack([img2, _shifted(img1, -0.5, 1.0)])
    pts2 = np.stack([p2, p1 - 0.25])
    batched = jax.vmap(fn, in_axes=(None, 0, None, 0))(img1, imgs2, p1, pts2)
    for k in range(2):
        loop = fn(img1, imgs2[k], p1, pts2[k])
        for b_, l_ in zip(batched, loop):
            np.testing.assert_allclose(np.asarray(b_[k], np.float64), np.asarray(l_, np.float64), atol=1e-5)


def test_flat_images_and_borders_are_finite_and_invalid():
    flat = np.full((40, 40), 0.5)
    pts = np.float64([[20.0, 20.0], [1.0, 1.0], [39.0, 20.0]])
    new, score, valid = jax.device_get(subpixel.refine_matches(flat, flat, pts, pts, radius=3, search=2))
    assert np.all(np.isfinite(new)) and np.all(np.isfinite(score))
    np.testing.assert_allclose(score, 0.0, atol=1e-6)  # a flat patch has no correlation
    img = _texture(40, 40)
    new, score, valid = jax.device_get(subpixel.refine_matches(img, img, pts, pts, radius=3, search=2))
    assert valid.tolist() == [True, False, False]  # patches leaving an image are not refined
    np.testing.assert_allclose(new[1:], pts[1:])  # ... and stay where they were
    np.testing.assert_allclose(new[0], pts[0], atol=0.03)


def test_gradient_wrt_the_guess_is_finite(scene):
    img1, p1 = scene
    img2 = _shifted(img1, 0.4, 0.2)
    g = jax.grad(lambda p: jnp.sum(subpixel.refine_matches(img1, img2, p1, p, radius=3, search=2)[0]))(
        jnp.asarray(p1 + 0.3, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))


def test_match_gate():
    gate = subpixel.match_gate(jnp.array([0.9, 0.9, 0.5, 0.71]), jnp.array([True, False, True, True]), 0.7)
    np.testing.assert_array_equal(np.asarray(gate), [1.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("args, kwargs, match", [
    ((np.zeros((8, 8, 3)), np.zeros((8, 8)), np.zeros((2, 2)), np.zeros((2, 2))), {}, "gray images"),
    ((np.zeros((8, 8)), np.zeros((8, 8)), np.zeros((2, 2)), np.zeros((3, 2))), {}, "same shape"),
    ((np.zeros((8, 8)), np.zeros((8, 8)), np.zeros((2, 3)), np.zeros((2, 3))), {}, "same shape"),
    ((np.zeros((8, 8)), np.zeros((8, 8)), np.zeros((2, 2)), np.zeros((2, 2))), {"radius": 0}, "radius and search"),
    ((np.zeros((8, 8)), np.zeros((8, 8)), np.zeros((2, 2)), np.zeros((2, 2))), {"search": 0}, "radius and search"),
    ((np.zeros((8, 8)), np.zeros((8, 8)), np.zeros((2, 2)), np.zeros((2, 2))), {"fine_step": 1.0}, "fine_step"),
])
def test_bad_input_raises(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        subpixel.refine_matches(*args, **kwargs)


# -- coarse to fine (refine_matches_pyramid) --------------------------------------------------
def test_downsample2_is_the_2x2_block_mean_with_its_pixel_centres():
    img = np.random.default_rng(3).random((7, 9))
    ref = img[:6, :8].reshape(3, 2, 4, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(np.asarray(subpixel.downsample2(img)), ref, atol=1e-6)
    # a ramp f(x, y) = x: coarse pixel j holds the fine value at x = 2j + 0.5, as the docstring says
    ramp = np.tile(np.arange(10.0), (6, 1))
    np.testing.assert_allclose(np.asarray(subpixel.downsample2(ramp))[0], 2 * np.arange(5) + 0.5, atol=1e-6)
    with pytest.raises(ValueError, match="gray image"):
        subpixel.downsample2(np.zeros((1, 8)))


def test_pyramid_levels():
    assert [subpixel.pyramid_levels(s) for s in (0.5, 1.0, 1.25, 1.99, 2.0, 2.5, 2.83, 3.0, 4.0, 8.5)] == \
        [0, 0, 0, 0, 1, 1, 1, 1, 2, 3]
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="scale > 0"):
            subpixel.pyramid_levels(bad)
    # no more levels than the smaller image allows: coarsest side >= 2 (2r + 2) = 32 for r = 7
    assert [subpixel.pyramid_levels(4.0, min_side=s, radius=7) for s in (480, 128, 127, 64, 63, 20)] == \
        [2, 2, 1, 1, 0, 0]
    img = np.zeros((127, 200))
    pts = np.full((2, 2), 60.0)
    lv = subpixel.pyramid_levels(4.0, min_side=127, radius=7)
    subpixel.refine_matches_pyramid(img, img, pts, pts, levels=lv, radius=7)  # runs at the levels it allows
    with pytest.raises(ValueError, match="too small"):
        subpixel.refine_matches_pyramid(img, img, pts, pts, levels=lv + 1, radius=7)


def test_pyramid_with_no_levels_is_refine_matches(scene):
    img1, p1 = scene
    img2 = _shifted(img1, 1.3, -0.6)
    p2 = p1 + 0.8
    a = subpixel.refine_matches(img1, img2, p1, p2, radius=4, search=3)
    b = subpixel.refine_matches_pyramid(img1, img2, p1, p2, levels=0, radius=4, search=3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("dx, dy", [(7.3, -5.6), (-8.1, 4.4)])
def test_pyramid_recovers_a_shift_beyond_the_search(dx, dy):
    """Matches 9 px off: out of reach of a ±3 px search at full size (peaks on the grid's edge:
    invalid), brought back by one coarse level (reach about ±9 px) to within a tenth of a pixel."""
    img1 = _texture(160, 200, seed=4, blur=2.0)
    img2 = _shifted(img1, dx, dy)
    rng = np.random.default_rng(5)
    p1 = np.stack([rng.uniform(40, 160, 40), rng.uniform(40, 120, 40)], -1)
    truth = p1 + [dx, dy]
    _, _, valid0 = jax.device_get(subpixel.refine_matches(img1, img2, p1, p1, radius=5, search=3))
    assert valid0.mean() < 0.2
    new, score, valid = jax.device_get(jax.jit(lambda *a: subpixel.refine_matches_pyramid(
        *a, levels=1, radius=5, search=3))(img1, img2, p1, p1))
    assert valid.mean() > 0.9 and (score[valid] > 0.85).all()
    err = np.linalg.norm(new - truth, axis=1)[valid]
    assert np.median(err) < 0.05 and err.max() < 0.1, err


def test_pyramid_bad_input_raises():
    img = np.zeros((40, 40))
    pts = np.full((2, 2), 20.0)
    with pytest.raises(ValueError, match="levels must be >= 0"):
        subpixel.refine_matches_pyramid(img, img, pts, pts, levels=-1)
    with pytest.raises(ValueError, match="too small for 2 levels"):
        subpixel.refine_matches_pyramid(img, img, pts, pts, levels=2, radius=5)


def test_padded_size():
    assert [subpixel.padded_size(n) for n in (1, 63, 64, 65, 232, 978, 3072)] == [64, 64, 64, 128, 256, 1024, 4096]
    assert subpixel.padded_size(978, cap=700) == 700 and subpixel.padded_size(3072, cap=3072) == 3072


def test_reestimate_refines_the_weighted_matches_or_keeps_the_network_estimate():
    """The refinement stage of inference on made-up network outputs: image 2 is image 1 moved by a
    known shift and the network's matches are 1 px off. The weighted matches come back to the
    truth, the others keep their position, the weights are the network's times the gate and F is
    :func:`refine_and_fit`'s; with too few weighted or gated matches the network's own estimate
    (the very dict given) is returned."""
    from fmat_jax.inference import InferenceOptions, head_fields
    from fmat_jax.models import default_model_config

    img1 = np.float32(_texture(96, 128, seed=3))
    dx, dy = 1.3, -0.6
    img2 = np.float32(_shifted(np.float64(img1), dx, dy))
    rng = np.random.default_rng(4)
    n = 80
    p1 = np.stack([rng.uniform(16, 112, n), rng.uniform(16, 80, n)], -1)
    truth = p1 + [dx, dy]
    guess = truth + rng.uniform(-1.0, 1.0, truth.shape)
    w_net = np.float32(rng.uniform(0.2, 1.0, n) * (rng.uniform(size=n) > 0.4))
    unrefined = {"F": np.eye(3), "pts1": p1, "pts2": guess, "weights": np.float64(w_net)}
    head = head_fields(default_model_config("sift_pointcn"))
    opts = InferenceOptions(subpix_radius=4, subpix_search=3, subpix_min_score=0.5, subpix_min_matches=8,
                            subpix_levels=0)
    got = subpixel.reestimate(img1, img2, unrefined, w_net, scale1=1.0, scale2=1.0, options=opts, head=head)
    assert got is not unrefined and set(got) == {"F", "pts1", "pts2", "weights"}
    weighted = w_net > 0
    np.testing.assert_array_equal(got["pts1"], p1)
    np.testing.assert_array_equal(got["pts2"][~weighted], np.float32(guess)[~weighted])  # run in float32
    kept = got["weights"] > 0
    assert not np.any(kept & ~weighted) and kept.sum() > 0.9 * weighted.sum()
    err = np.linalg.norm(got["pts2"][kept] - truth[kept], axis=1)
    assert np.median(err) < 0.05 and err.max() < 0.15, err
    _, score, valid = jax.device_get(subpixel.refine_matches(img1, img2, p1, guess, radius=4, search=3))
    np.testing.assert_allclose(got["weights"], w_net * (valid & (score > 0.5)), atol=1e-6)
    idx = np.argsort(-w_net, kind="stable")[:subpixel.padded_size(int(weighted.sum()), cap=n)].astype(np.int32)
    F, _, _ = subpixel.refine_and_fit(img1, img2, np.float32(p1), np.float32(guess), w_net, idx, radius=4, search=3,
                                      min_score=0.5, head=tuple(head.items()), width=128, height=96,
                                      threshold=float(head["consensus_threshold_px"]), levels=0)
    np.testing.assert_allclose(got["F"], np.float64(F) / np.abs(np.float64(F)).max(), atol=1e-6)
    # fallbacks: fewer weighted matches than subpix_min_matches, or fewer passing the gate
    for fewer in (dict(subpix_min_matches=int(weighted.sum()) + 1), dict(subpix_min_score=0.9999)):
        same = subpixel.reestimate(img1, img2, unrefined, w_net, scale1=1.0, scale2=1.0,
                                   options=dataclasses.replace(opts, **fewer), head=head)
        assert same is unrefined, fewer
