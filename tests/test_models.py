"""Tests of fmat_jax.models: shapes, rank-2 F, finiteness, per-pair independence, building blocks.

All models use the tiny configs at image size (32, 96) (48 keypoints/cells for E2E).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from fmat_jax import geometry, models
from fmat_jax.models import coords, encoder, fc_head, fine, pointcn, sampling, w8pt_head

H, W, B, M = 32, 96, 2, 24
N_GRID = (H // 8) * (W // 8)

# (id, model name, config overrides)
CASES = [
    ("e2e_w8pt", "e2e", {}),
    ("e2e_fine", "e2e", {"fine_window": 3}),
    ("e2e_fc", "e2e", {"head": "fc"}),
    ("e2e_fc_svd", "e2e", {"head": "fc", "fc_parametrization": "svd"}),
    ("deepf", "deepf", {}),
    ("sift_pointcn", "sift_pointcn", {}),
]
CORR_KEYS = {"pts1", "pts2", "logits", "weights", "conf"}
E2E_KEYS = CORR_KEYS | {"match_logits", "cell_xy", "pts2_coarse", "pts2_stride4", "cell_pos", "weights_final"}


@pytest.fixture(autouse=True)
def _strict_rank_promotion():
    with jax.numpy_rank_promotion("raise"):
        yield


def _textured_images(rng: np.random.Generator, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Random smooth-ish texture and a shifted copy, ``(b, H, W)`` in [0, 1]."""
    base = rng.random((b, H, W + 8)).astype(np.float32)
    base = 0.5 * (base + np.roll(base, 1, axis=2))
    return base[:, :, 4 : 4 + W].copy(), base[:, :, 2 : 2 + W].copy()


def _inputs(name: str, seed: int = 0, b: int = B) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    im1, im2 = _textured_images(rng, b)
    inputs = {"image1": im1, "image2": im2}
    if name == "sift_pointcn":
        # exact matches of a random calibrated pair plus 4 outliers (a well-conditioned 8-point)
        p1, p2 = np.zeros((b, M, 2)), np.zeros((b, M, 2))
        for n in range(b):
            p1[n], p2[n] = _exact_matches(rng, M)
        p2[:, :4] += rng.normal(0, 10.0, (b, 4, 2))
        inputs["sift1"] = p1.astype(np.float32)
        inputs["sift2"] = p2.astype(np.float32)
        mask = np.ones((b, M), np.float32)
        mask[:, -5:] = 0.0  # padding
        inputs["sift_mask"] = mask
    return inputs


def _scalar(out: dict[str, jax.Array]) -> jax.Array:
    """A scalar touching every differentiable output."""
    total = jnp.sum(out["F"] * jnp.arange(9.0).reshape(1, 3, 3))
    for key in ("pts2", "pts2_coarse", "logits", "weights", "conf", "match_logits"):
        if key in out:
            total = total + 1e-2 * jnp.mean(jnp.sin(out[key]))
    return total


# unoptimized XLA code compiles ~2x faster; compile time dominates these tiny models
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def _jit(fn=None, **kwargs):
    """``jax.jit`` with :data:`FAST_COMPILE` (usable as a decorator)."""
    if fn is None:
        return lambda f: _jit(f, **kwargs)
    return jax.jit(fn, compiler_options=FAST_COMPILE, **kwargs)


def _key(seed: int = 0) -> jax.Array:
    # the "rbg" generator compiles ~3x faster than threefry on CPU (init dominates test time)
    return jax.random.key(seed, impl="rbg")


class _Built:
    """A tiny model, its params and one jitted function giving (outputs, grads of _scalar)."""

    def __init__(self, name: str, overrides: dict):
        self.name = name
        self.model = models.build_model(models.tiny_model_config(name, **overrides))
        self.params = models.init_params(self.model, _key(), (H, W), num_sift=M, compiler_options=FAST_COMPILE)

        def loss(p, x):
            out = self.model.apply({"params": p}, x)
            return _scalar(out), out

        self.run = _jit(lambda p, x: jax.grad(loss, has_aux=True)(p, x)[::-1])

    def apply(self, params, inputs):
        return self.run(params, inputs)[0]

    def grad(self, params, inputs):
        return self.run(params, inputs)[1]


_BUILT: dict[str, _Built] = {}


@pytest.fixture(params=CASES, ids=[c[0] for c in CASES])
def built(request) -> _Built:
    case_id, name, overrides = request.param
    if case_id not in _BUILT:
        _BUILT[case_id] = _Built(name, overrides)
    return _BUILT[case_id]


def _finite_tree(tree) -> bool:
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree))


# ---------------------------------------------------------------------------------------------
# whole models


class TestModels:
    def test_keys_and_shapes(self, built):
        out = built.apply(built.params, _inputs(built.name))
        assert out["F"].shape == (B, 3, 3)
        if built.name == "deepf":
            assert set(out) == {"F"}
            return
        n = M if built.name == "sift_pointcn" else N_GRID
        assert CORR_KEYS <= set(out)
        for key in ("pts1", "pts2"):
            assert out[key].shape == (B, n, 2)
        for key in ("logits", "weights", "conf"):
            assert out[key].shape == (B, n)
        assert np.min(out["weights"]) >= 0.0
        assert 0.0 <= np.min(out["conf"]) and np.max(out["conf"]) <= 1.0
        if built.name == "e2e":
            assert E2E_KEYS <= set(out)
            assert out["match_logits"].shape == (B, n, N_GRID)
            assert out["cell_xy"].shape == (N_GRID, 2)
            assert out["cell_pos"].shape == (B, N_GRID, 2)
            assert out["pts2_coarse"].shape == (B, n, 2)
            np.testing.assert_allclose(out["pts1"][0], out["cell_xy"])
            np.testing.assert_allclose(out["cell_xy"][:3], [[3.5, 3.5], [11.5, 3.5], [19.5, 3.5]])
            # matches and LAP positions lie inside the image
            for key in ("pts2", "pts2_coarse", "cell_pos"):
                p = np.asarray(out[key])
                assert p[..., 0].min() >= 0 and p[..., 0].max() <= W - 1, key
                assert p[..., 1].min() >= 0 and p[..., 1].max() <= H - 1, key
        if built.name == "sift_pointcn":
            inputs = _inputs(built.name)
            np.testing.assert_array_equal(out["pts1"], inputs["sift1"])
            np.testing.assert_array_equal(out["conf"], inputs["sift_mask"])
            assert np.abs(np.asarray(out["weights"])[:, -5:]).max() == 0.0

    def test_F_rank2_maxabs_finite(self, built):
        F = np.asarray(built.apply(built.params, _inputs(built.name, seed=3))["F"], np.float64)
        assert np.all(np.isfinite(F))
        np.testing.assert_allclose(np.abs(F).max(axis=(1, 2)), 1.0, atol=1e-6)
        s = np.linalg.svd(F, compute_uv=False)
        assert np.all(s[:, 2] / s[:, 0] < 1e-5), s
        assert np.all(s[:, 1] / s[:, 0] > 1e-9), s  # not degenerate rank 1

    def test_finite_gradients(self, built):
        g = built.grad(built.params, _inputs(built.name))
        assert _finite_tree(g)
        assert any(np.abs(np.asarray(x)).max() > 0 for x in jax.tree.leaves(g))

    def test_black_images_finite(self, built):
        inputs = _inputs(built.name)
        inputs["image1"] = np.zeros((B, H, W), np.float32)
        inputs["image2"] = np.zeros((B, H, W), np.float32)
        assert _finite_tree(built.apply(built.params, inputs))
        assert _finite_tree(built.grad(built.params, inputs))

    def test_pairs_are_independent(self, built):
        a = _inputs(built.name, seed=1)
        b = _inputs(built.name, seed=2)
        mixed = {k: np.concatenate([a[k][:1], b[k][1:]]) for k in a}
        out_a, out_m = built.apply(built.params, a), built.apply(built.params, mixed)
        for key, val in out_a.items():
            if key == "cell_xy":
                continue
            np.testing.assert_allclose(out_m[key][0], val[0], rtol=1e-5, atol=1e-6, err_msg=key)
        assert not np.allclose(out_m["F"][1], out_a["F"][1], atol=1e-4)

    def test_jit_matches_eager(self, built):
        if built.name == "e2e":
            pytest.skip("op-by-op E2E takes ~10 s: test_e2e_jit_matches_eager (slow)")
        _check_jit_matches_eager(built)

    def test_only_params_collection(self, built):
        variables = jax.eval_shape(built.model.init, _key(1), _inputs(built.name))
        assert set(variables) == {"params"}
        assert jax.tree.structure(variables["params"]) == jax.tree.structure(built.params)


def _check_jit_matches_eager(built: _Built) -> None:
    inputs = _inputs(built.name, seed=4)
    eager = built.model.apply({"params": built.params}, inputs)
    jitted = built.apply(built.params, inputs)
    for key in eager:
        # F (and the weights derived from its residuals): float32 eigen-solver noise, max|F| = 1
        atol = 2e-4 if key in ("F", "weights_final") else 2e-5
        np.testing.assert_allclose(jitted[key], eager[key], rtol=2e-4, atol=atol, err_msg=key)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["e2e_w8pt", "e2e_fc"])
def test_e2e_jit_matches_eager(case):
    overrides = {"head": "fc"} if case == "e2e_fc" else {}
    _check_jit_matches_eager(_BUILT.get(case) or _Built("e2e", overrides))


def test_sift_all_masked_finite():
    built = _BUILT.get("sift_pointcn") or _Built("sift_pointcn", {})
    inputs = _inputs("sift_pointcn")
    inputs["sift_mask"] = np.zeros((B, M), np.float32)
    out = built.apply(built.params, inputs)
    assert _finite_tree(out)
    assert np.max(out["weights"]) == 0.0
    assert _finite_tree(built.grad(built.params, inputs))


def test_query1_replaces_grid():
    built = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    rng = np.random.default_rng(5)
    grid = np.asarray(coords.feature_positions(H // 8, W // 8, 8))
    # 7 random queries and, last, the grid point 5: it must get the grid keypoint's match logits
    q = np.concatenate([rng.random((B, 7, 2)) * [W - 1, H - 1], np.broadcast_to(grid[5], (B, 1, 2))], axis=1)
    q = q.astype(np.float32)
    fwd = _jit(lambda p, x: built.model.apply({"params": p}, x))
    out = fwd(built.params, {**_inputs("e2e"), "query1": q})
    np.testing.assert_array_equal(out["pts1"], q)
    assert out["pts2"].shape == (B, 8, 2) and out["pts2_coarse"].shape == (B, 8, 2)
    assert out["match_logits"].shape == (B, 8, N_GRID)
    assert out["logits"].shape == (B, 8) and out["weights"].shape == (B, 8)
    assert _finite_tree(out)
    grid_out = built.apply(built.params, _inputs("e2e"))
    np.testing.assert_allclose(out["match_logits"][:, 7], grid_out["match_logits"][:, 5], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out["pts2_coarse"][:, 7], grid_out["pts2_coarse"][:, 5], rtol=1e-4, atol=1e-4)


def test_untrained_matcher_finds_cell_shifts():
    """Coordinate conventions end to end: texture shifted by 0 and by one cell (8 px)."""
    built = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    base = np.random.default_rng(10).random((H, W + 8)).astype(np.float32)
    base = 0.5 * (base + np.roll(base, 1, axis=1))
    im1, im2 = base[:, 8:], base[:, :W]  # pair 0: x2 = x1 + 8; pair 1: identical images
    inputs = {"image1": np.stack([im1, im1]), "image2": np.stack([im2, im1])}
    params = {**built.params, "corr_log_inv_temp": jnp.log(50.0)}
    out = built.apply(params, inputs)
    for b, shift in ((0, 8.0), (1, 0.0)):
        p1 = np.asarray(out["pts1"][b])
        valid = p1[:, 0] + shift < W
        true = np.asarray(models.e2e.cell_index(p1 + [shift, 0.0], H, W))
        best = np.argmax(np.asarray(out["match_logits"][b]), axis=-1)
        assert (best == true)[valid].mean() > 0.75, (b, (best == true)[valid].mean())
    # a very sharp softmax: the coarse match is the LAP position of the best cell
    sharp = built.apply({**built.params, "corr_log_inv_temp": jnp.log(1e4)}, inputs)
    best = np.argmax(np.asarray(sharp["match_logits"]), axis=-1)
    want = np.take_along_axis(np.asarray(sharp["cell_pos"]), best[..., None], axis=1)
    close = np.abs(np.asarray(sharp["pts2_coarse"]) - want).max(axis=-1) < 0.05
    assert close.mean() > 0.95  # (up to near-ties between two cells)
    # LAP positions stay inside their cells
    d = np.abs(np.asarray(sharp["cell_pos"]) - np.asarray(sharp["cell_xy"])[None])
    assert d.max() <= 2.0 + 1e-4


def test_cell_index_matches_nearest_cell_centre():
    rng = np.random.default_rng(9)
    pts = (rng.random((200, 2)) * [W, H] - 0.5).astype(np.float32)  # the whole pixel area
    idx = np.asarray(models.e2e.cell_index(pts, H, W))
    centres = np.asarray(coords.feature_positions(H // 8, W // 8, 8))
    # the cell holding a point is the one whose centre is nearest in the max-norm
    nearest = np.argmin(np.abs(pts[:, None, :] - centres[None]).max(axis=-1), axis=1)
    np.testing.assert_array_equal(idx, nearest)


def test_fc_head_rejects_query_count():
    built = _BUILT.get("e2e_fc") or _Built("e2e", {"head": "fc"})
    inputs = {**_inputs("e2e"), "query1": np.zeros((B, 7, 2), np.float32)}
    with pytest.raises(ValueError, match="fc head"):
        built.model.apply({"params": built.params}, inputs)


def test_unknown_model_name():
    with pytest.raises(ValueError, match="deepf.*e2e.*sift_pointcn"):
        models.build_model(ml_collections.ConfigDict({"name": "resnet"}))
    with pytest.raises(ValueError, match="unknown model"):
        models.default_model_config("resnet")


def test_unknown_field_and_bad_inputs():
    cfg = models.default_model_config("e2e")
    cfg.encoder_chanels = (8, 8, 8)  # typo
    with pytest.raises(ValueError, match="encoder_chanels"):
        models.build_model(cfg)
    model = models.build_model(models.tiny_model_config("e2e"))
    with pytest.raises(ValueError, match="multiples of 8"):
        jax.eval_shape(model.init, _key(), models.dummy_inputs(model, (30, 96)))
    bad_head = models.build_model(models.tiny_model_config("e2e", head="mlp"))
    with pytest.raises(ValueError, match="head"):
        jax.eval_shape(bad_head.init, _key(), models.dummy_inputs(bad_head, (H, W)))
    sp = models.build_model(models.tiny_model_config("sift_pointcn"))
    with pytest.raises(ValueError, match="sift1"):
        jax.eval_shape(sp.init, _key(), _inputs("e2e"))


def test_default_configs_build():
    for name in models.MODELS:
        cfg = models.default_model_config(name)
        assert cfg.name == name
        assert isinstance(models.build_model(cfg), models.MODELS[name][0])


# ---------------------------------------------------------------------------------------------
# building blocks


def _np_lap(x: np.ndarray, stride: int, size: tuple[int, int]) -> np.ndarray:
    """Loop reference of DeepF's location aware pooling."""
    b, h, w, c = x.shape
    hh, ww = size
    out = np.zeros((b, h // 2, w // 2, 3 * c), np.float32)
    for n in range(b):
        for i in range(h // 2):
            for j in range(w // 2):
                for ch in range(c):
                    win = x[n, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2, ch]
                    di, dj = np.unravel_index(np.argmax(win), (2, 2))
                    px = stride * (2 * j + dj) + (stride - 1) / 2
                    py = stride * (2 * i + di) + (stride - 1) / 2
                    out[n, i, j, ch] = win[di, dj]
                    out[n, i, j, c + ch] = (px + 0.5) * 2 / ww - 1
                    out[n, i, j, 2 * c + ch] = (py + 0.5) * 2 / hh - 1
    return out


def test_location_aware_max_pool_matches_numpy():
    x = np.random.default_rng(0).normal(size=(2, 4, 6, 3)).astype(np.float32)

    @_jit
    def run(v):
        lap = lambda u: encoder.location_aware_max_pool(u, 4, (16, 24))  # noqa: E731
        return lap(v), jax.grad(lambda u: jnp.sum(lap(u)))(v)

    got, g = map(np.asarray, run(x))
    np.testing.assert_allclose(got, _np_lap(x, 4, (16, 24)), rtol=1e-6, atol=1e-6)
    # the gradient reaches exactly the arg-max elements (value channels only; positions are constants)
    assert g.sum() == pytest.approx(2 * 2 * 3 * 3)
    assert set(np.unique(g)) <= {0.0, 1.0}


def test_soft_location_pool_sharp_score():
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(1, 4, 4, 5)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
    score = np.zeros((2, 4, 4), np.float32)  # example 0: sharp peaks, example 1: flat
    peaks = {(0, 0): (1, 0), (0, 1): (0, 3), (1, 0): (3, 1), (1, 1): (2, 2)}  # cell -> element
    for i, j in peaks.values():
        score[0, i, j] = 50.0
    pooled, pos = map(np.asarray, _jit(encoder.soft_location_pool, static_argnums=2)(np.repeat(desc, 2, 0), score, 4))
    assert pooled.shape == (2, 2, 2, 5) and pos.shape == (2, 2, 2, 2)
    for (ci, cj), (i, j) in peaks.items():
        np.testing.assert_allclose(pos[0, ci, cj], [4 * j + 1.5, 4 * i + 1.5], atol=1e-4)
        np.testing.assert_allclose(pooled[0, ci, cj], desc[0, i, j], atol=1e-4)
    # flat score: the position is the window centre (the stride-8 cell centre)
    np.testing.assert_allclose(pos[1, 1, 0], [3.5, 11.5], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(pooled[1], axis=-1), 1.0, atol=1e-5)


def test_context_norm_per_pair():
    rng = np.random.default_rng(2)
    x = (rng.normal(size=(3, 50, 4)) * [1.0, 10.0, 0.1, 3.0] + [5.0, -2.0, 0.0, 1.0]).astype(np.float32)
    x2 = x.copy()
    x2[2] = x[2] * 100.0 + 7.0  # pair 2 scaled and shifted
    mask = (np.arange(50)[None, :] < np.array([[50], [30], [10]])).astype(np.float32)
    xp = np.where(mask[..., None] > 0, x, 1e3).astype(np.float32)  # padding values must not matter
    cn = _jit(lambda v, m=None: pointcn.context_norm(v, m, eps=0.0))
    y, y2, ym = np.asarray(cn(x)), np.asarray(cn(x2)), np.asarray(cn(xp, mask))
    np.testing.assert_allclose(y.mean(axis=1), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(axis=1), 1.0, atol=1e-4)
    np.testing.assert_allclose(y2[:2], y[:2], atol=1e-6)  # other pairs unchanged
    np.testing.assert_allclose(y2[2], y[2], atol=1e-4)  # affine-invariant per pair
    for n, k in enumerate([50, 30, 10]):
        np.testing.assert_allclose(ym[n, :k].mean(axis=0), 0.0, atol=1e-4)
        np.testing.assert_allclose(ym[n, :k].std(axis=0), 1.0, atol=1e-3)
        np.testing.assert_allclose(ym[n, :k], cn(x[n : n + 1, :k])[0], atol=1e-4)


def test_pointcn_permutation_equivariant():
    pc = pointcn.PointCN(channels=16, blocks=2)
    x = np.random.default_rng(3).normal(size=(2, 20, 5)).astype(np.float32)
    perm = np.random.default_rng(4).permutation(20)
    p = _jit(pc.init)(_key(), x)
    fwd = _jit(pc.apply)
    np.testing.assert_allclose(fwd(p, x[:, perm]), np.asarray(fwd(p, x))[:, perm], rtol=1e-5, atol=1e-5)


def test_soft_argmax_sharp_peak():
    pos = np.asarray(coords.feature_positions(6, 9, 4))
    np.testing.assert_allclose(pos[23], [4 * 5 + 1.5, 4 * 2 + 1.5])
    logits = np.full((2, 54), -1e3, np.float32)
    logits[:, 23] = 0.0
    logits[1, 24] = 0.0  # a two-point peak: halfway
    @_jit
    def run(lg, p):
        return sampling.soft_argmax(lg, p), sampling.soft_argmax(lg, jnp.broadcast_to(p, (2, 54, 2)))

    shared, batched = run(logits, pos)
    want = [pos[23], 0.5 * (pos[23] + pos[24])]
    np.testing.assert_allclose(shared, want, atol=1e-4)
    np.testing.assert_allclose(batched, want, atol=1e-4)


def test_bilinear_sample():
    fmap = np.random.default_rng(5).normal(size=(4, 5, 3)).astype(np.float32)
    uv = np.array([[0.0, 0.0], [4.0, 3.0], [1.5, 2.0], [2.25, 0.5], [-3.0, 10.0]], np.float32)
    got = np.asarray(_jit(sampling.bilinear_sample)(fmap, uv))
    np.testing.assert_allclose(got[0], fmap[0, 0], atol=1e-6)
    np.testing.assert_allclose(got[1], fmap[3, 4], atol=1e-6)
    np.testing.assert_allclose(got[2], 0.5 * (fmap[2, 1] + fmap[2, 2]), atol=1e-6)
    want = 0.5 * (0.75 * fmap[0, 2] + 0.25 * fmap[0, 3]) + 0.5 * (0.75 * fmap[1, 2] + 0.25 * fmap[1, 3])
    np.testing.assert_allclose(got[3], want, atol=1e-6)
    np.testing.assert_allclose(got[4], fmap[3, 0], atol=1e-6)  # clamped


def test_sample_unit_is_the_normalized_bilinear_sample():
    fmap = np.random.default_rng(7).normal(size=(4, 5, 3))
    uv = np.array([[0.3, 0.0], [2.5, 1.75], [4.0, 3.0]])
    got = np.asarray(_jit(sampling.sample_unit)(fmap.astype(np.float32), uv.astype(np.float32)))
    with jax.enable_x64(True):  # float64 reference
        raw = np.asarray(sampling.bilinear_sample(jnp.asarray(fmap), jnp.asarray(uv)))
    np.testing.assert_allclose(got, raw / np.linalg.norm(raw, axis=-1, keepdims=True), atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-5)


def test_unit_normalize_of_zero_is_zero_with_finite_gradient():
    x = jnp.zeros((2, 4), jnp.float32)
    np.testing.assert_array_equal(np.asarray(sampling.unit_normalize(x)), 0.0)
    g = jax.grad(lambda v: jnp.sum(sampling.unit_normalize(v) ** 2))(x)
    assert np.all(np.isfinite(np.asarray(g)))


def test_window_correlation_matches_full_volume():
    rng = np.random.default_rng(6)
    fmap = rng.normal(size=(6, 8, 4)).astype(np.float32)
    desc = rng.normal(size=(5, 4)).astype(np.float32)
    uv = np.array([[3.3, 2.6], [0.0, 0.0], [7.0, 5.0], [6.8, 0.4], [1.0, 4.5]], np.float32)

    @_jit
    def run(d, f, u):
        vals, uv_k = sampling.window_correlation(d, f, u, 2)
        # reference: bilinear sampling of each descriptor's full correlation map at uv_k
        full = jnp.einsum("nd,hwd->nhw", d, f)[..., None]
        ref = jax.vmap(sampling.bilinear_sample)(full, uv_k)[..., 0]
        g = jax.grad(lambda v: jnp.sum(sampling.window_correlation(d, f, v, 2)[0] ** 2))(u)
        return vals, uv_k, ref, g

    vals, uv_k, ref, g = map(np.asarray, run(desc, fmap, uv))
    assert vals.shape == (5, 25) and uv_k.shape == (5, 25, 2)
    np.testing.assert_allclose(vals, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(uv_k[0, 12], uv[0], atol=1e-6)  # centre of the window
    np.testing.assert_allclose(uv_k[0, 13], uv[0] + [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(uv_k[0, 7], uv[0] - [0.0, 1.0], atol=1e-6)
    assert np.all(np.isfinite(g)) and np.abs(g[0]).sum() > 0


def test_standardize_images():
    imgs = np.stack([np.zeros((H, W)), np.linspace(0, 1, H * W).reshape(H, W)]).astype(np.float32)
    out = np.asarray(_jit(coords.standardize_images)(imgs))
    assert out.shape == (2, H, W, 1)
    assert np.abs(out[0]).max() == 0.0
    assert abs(out[1].mean()) < 1e-5 and abs(out[1].std() - 1.0) < 1e-3


def _random_F(rng: np.random.Generator):
    """A random calibrated pair: ``(F, K, R, t)`` in float64 (``F = K⁻ᵀ [t]ₓ R K⁻¹``)."""
    K = np.array([[80.0, 0, W / 2], [0, 80.0, H / 2], [0, 0, 1]])
    a = rng.normal(size=3) * 0.1
    theta = np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) / theta
    R = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k  # Rodrigues
    t = rng.normal(size=3)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    return Kinv.T @ tx @ R @ Kinv, K, R, t


def test_fc_head_to_pixels_denormalizes():
    F, *_ = _random_F(np.random.default_rng(7))
    T = np.asarray(coords.normalization_matrix(W, H), np.float64)
    Fn = np.linalg.inv(T).T @ F @ np.linalg.inv(T)
    # [f1, f2, α, β] with f3 = α f1 + β f2 (least squares, exact for rank 2)
    ab = np.linalg.lstsq(Fn[:, :2], Fn[:, 2], rcond=None)[0]
    params = np.concatenate([Fn[:, 0], Fn[:, 1], ab])[None].astype(np.float32)
    got = np.asarray(_jit(fc_head.fc_head_to_pixels, static_argnums=(1, 2))(params, W, H)[0], np.float64)
    want = F / np.abs(F).max()
    np.testing.assert_allclose(got * np.sign(np.sum(got * want)), want, atol=1e-4)
    # normalize_points maps the pixel area onto [-1, 1], as T does
    corners = np.array([[-0.5, -0.5], [W - 0.5, H - 0.5]], np.float32)
    np.testing.assert_allclose(coords.normalize_points(corners, W, H), [[-1, -1], [1, 1]], atol=1e-6)
    np.testing.assert_allclose((T @ np.c_[corners, np.ones(2)].T)[:2].T, [[-1, -1], [1, 1]], atol=1e-6)


def test_fc_head_init_is_forward_motion():
    head = fc_head.FCHead((8,))
    x = np.ones((1, 10), np.float32)
    out = _jit(lambda k, v: head.apply(head.init(k, v), v))(_key(), x)
    np.testing.assert_allclose(out[0], fc_head.FC_INIT_PARAMS, atol=1e-1)
    F = np.asarray(fc_head.fc_head_to_pixels(out, W, H)[0], np.float64)
    s = np.linalg.svd(F, compute_uv=False)
    assert np.all(np.isfinite(F)) and s[2] / s[0] < 1e-5 and s[1] / s[0] > 1e-3


def _pixel_F(t, rot=(0.002, -0.001, 0.003)) -> np.ndarray:
    """F in model-input pixels (W, H) of a camera pair with translation ``t``, max-abs normalized."""
    K = np.array([[60.0, 0.0, W / 2 - 1.0], [0.0, 60.0, H / 2 + 0.5], [0.0, 0.0, 1.0]])
    a = np.asarray(rot, np.float64)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    R = np.eye(3) + k + 0.5 * k @ k
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)
    return F / np.abs(F).max()


F_NEAR_STEREO = _pixel_F((-0.54, 0.002, 0.004))  # epipole ~140 image half-widths away
F_FORWARD = _pixel_F((0.05, -0.02, -1.0))


def _same_F(a, b) -> float:
    """max-entry difference of two max-abs normalized F's over the better sign."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


def test_fc_options_default_to_paper():
    for name in ("e2e", "deepf"):
        cfg = models.default_model_config(name)
        assert cfg.fc_parametrization == "paper" and tuple(cfg.fc_init_F) == ()
    built = _BUILT.get("e2e_fc") or _Built("e2e", {"head": "fc"})
    out = built.params["fc_head"]["params_out"]
    assert out["kernel"].shape == (16, 8)  # tiny fc_hidden[-1] → [f1, f2, α, β]: checkpoints unchanged
    np.testing.assert_array_equal(np.asarray(out["bias"]), np.asarray(fc_head.FC_INIT_PARAMS, np.float32))


def test_fc_default_inits_are_cross_product_matrices():
    from fmat_jax import geometry

    axis = {"paper": 2, "transposed": 2, "svd": 2, "pivot1": 0, "pivot2": 1}
    assert set(axis) == set(geometry.FC_PARAMETRIZATIONS) == set(fc_head.FC_INIT_PARAMS_BY_PARAMETRIZATION)
    for name, k in axis.items():
        p = np.asarray(fc_head.FC_INIT_PARAMS_BY_PARAMETRIZATION[name], np.float64)
        assert p.shape == (geometry.FC_PARAMETRIZATIONS[name],)
        want = np.asarray(geometry.skew(np.eye(3)[k]))
        np.testing.assert_array_equal(np.asarray(geometry.reconstruct_fc(p, name)), want)
        if name != "svd":
            assert np.all(p[6:8] == 0.0)  # the dependent vector starts as zero: α = β = 0


@pytest.mark.parametrize("name,F", [("svd", F_NEAR_STEREO), ("pivot1", F_NEAR_STEREO), ("paper", F_NEAR_STEREO),
                                    ("paper", F_FORWARD), ("transposed", F_FORWARD), ("svd", F_FORWARD)])
def test_fc_head_starts_at_init_F(name, F):
    init = fc_head.fc_init_params(F.ravel(), name, W, H)
    head = fc_head.FCHead((8,), name, init)
    x = np.zeros((1, 10), np.float32)  # hidden ReLUs are 0: the output is the bias
    params = head.init(_key(), x)
    out = head.apply(params, x)
    np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(init, np.float32))
    got = np.asarray(fc_head.fc_head_to_pixels(out, W, H, name)[0], np.float64)
    assert _same_F(got, F) < 1e-4 and np.sum(got * F) > 0  # the same F, with its sign
    # a default start is elsewhere (so the check above can fail)
    dflt = fc_head.FCHead((8,), name).apply(fc_head.FCHead((8,), name).init(_key(), x), x)
    assert _same_F(fc_head.fc_head_to_pixels(dflt, W, H, name)[0], F) > 0.2


@pytest.mark.parametrize("name,overrides", [("e2e", {"head": "fc"}), ("deepf", {})])
def test_untrained_model_outputs_fc_init_F(name, overrides):
    """The untrained network (small last-layer kernel, real inputs) starts within 0.1 of fc_init_F."""
    inputs = _inputs(name)
    for par in ("svd", "pivot1"):
        cfg = models.tiny_model_config(name, fc_parametrization=par, fc_init_F=tuple(F_NEAR_STEREO.ravel()),
                                       **overrides)
        model = models.build_model(cfg)
        params = models.init_params(model, _key(), (H, W), compiler_options=FAST_COMPILE)
        F = np.asarray(_jit(model.apply)({"params": params}, inputs)["F"])
        for b in range(B):
            assert _same_F(F[b], F_NEAR_STEREO) < 0.1, (par, F[b])


def test_fc_options_bad_values():
    def init_shape(**kw):
        model = models.build_model(models.tiny_model_config("e2e", head="fc", **kw))
        return jax.eval_shape(model.init, _key(), models.dummy_inputs(model, (H, W)))

    stereo = (0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0)  # exactly rectified: epipoles at infinity
    with pytest.raises(ValueError, match=r"model.fc_init_F: the 'paper' reconstruction layer cannot start at this F"):
        init_shape(fc_init_F=stereo)
    shapes = init_shape(fc_init_F=stereo, fc_parametrization="svd")
    assert shapes["params"]["fc_head"]["params_out"]["bias"].shape == (13,)
    with pytest.raises(ValueError, match=r"model.fc_init_F: expected \(\) or 9 numbers"):
        init_shape(fc_init_F=(1.0,) * 8)
    with pytest.raises(ValueError, match=r"model.fc_init_F: expected 9 finite numbers, not all zero"):
        init_shape(fc_init_F=(0.0,) * 9)
    with pytest.raises(ValueError, match=r"model.fc_parametrization: expected one of .*got 'rows'"):
        init_shape(fc_parametrization="rows")
    deepf = models.build_model(models.tiny_model_config("deepf", fc_parametrization="rows"))
    with pytest.raises(ValueError, match=r"model.fc_parametrization"):
        jax.eval_shape(deepf.init, _key(), models.dummy_inputs(deepf, (H, W)))


def _exact_matches(rng: np.random.Generator, n: int, pose=None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` exact correspondences of a random calibrated pair (depths 3–8 before camera 1)."""
    _, K, R, t = pose if pose is not None else _random_F(rng)
    p1 = rng.random((n, 2)) * [W - 1, H - 1]
    X = np.linalg.inv(K) @ np.c_[p1, np.ones(n)].T * rng.uniform(3, 8, n)
    x2 = K @ (R @ X + t[:, None])
    return p1, (x2[:2] / x2[2]).T


def test_weighted_eight_point_head_recovers_F():
    rng = np.random.default_rng(8)
    pose = _random_F(rng)
    F = pose[0]
    n = 40
    p1, p2 = _exact_matches(rng, n, pose)
    w = np.ones((1, n), np.float32)
    w[0, :5] = 0.0
    p2_noisy = p2.copy()
    p2_noisy[:5] += 15.0  # outliers with weight 0
    def head_fn(a, b, c):
        return w8pt_head.weighted_eight_point_head(a, b, c, width=W, height=H, reweight_iters=2)

    head = _jit(head_fn)
    Fh, wf = head(p1[None].astype(np.float32), p2_noisy[None].astype(np.float32), w)
    got = np.asarray(Fh[0], np.float64)
    want = F / np.abs(F).max()
    np.testing.assert_allclose(got * np.sign(np.sum(got * want)), want, atol=2e-3)
    wf = np.asarray(wf)
    assert wf.shape == (1, n) and wf[0, :5].max() == 0.0
    assert wf[0, 5:].min() > 0.5  # inliers keep most of their weight
    # gradients w.r.t. the weights stay finite, also for all-zero weights
    grad = _jit(jax.grad(lambda c, a, b: jnp.sum(head_fn(a, b, c)[0] * np.arange(9.0).reshape(1, 3, 3))))
    for weights in (w, np.zeros_like(w)):
        g = np.asarray(grad(weights, p1[None].astype(np.float32), p2_noisy[None].astype(np.float32)))
        assert np.all(np.isfinite(g))


def test_consensus_head_ignores_outliers_the_8_point_takes():
    """A third of the matches wrong, all with weight 1: the 8-point head is off, the consensus head is not."""
    rng = np.random.default_rng(9)
    pose = _random_F(rng)
    n, k = 90, 30
    p1, p2 = _exact_matches(rng, n, pose)
    p2_bad = p2.copy()
    p2_bad[:k] = rng.uniform(0, [W, H], (k, 2))
    w = np.ones((2, n), np.float32)
    args = (np.stack([p1, p1]).astype(np.float32), np.stack([p2_bad, p2_bad]).astype(np.float32), w)

    def inlier_residual(Fh):  # pixels, on the right matches
        return np.median(np.asarray(geometry.sampson_residual(jnp.asarray(Fh), p1[k:], p2[k:])))

    plain = _jit(lambda a, b, c: w8pt_head.weighted_eight_point_head(a, b, c, width=W, height=H, reweight_iters=0))
    cons = _jit(lambda a, b, c: w8pt_head.weighted_eight_point_head(
        a, b, c, width=W, height=H, consensus_hypotheses=128, consensus_threshold_px=1.0))
    assert inlier_residual(plain(*args)[0][0]) > 1.0
    Fc, wf = cons(*args)
    # each pair of the batch has its own sampling key; both find the geometry
    assert inlier_residual(Fc[0]) < 0.1 and inlier_residual(Fc[1]) < 0.1
    # the final weights keep the right matches and drop most wrong ones (some lie near a line by chance)
    wf = np.asarray(wf)
    assert wf.shape == (2, n) and wf[:, k:].min() > 0.8 and np.mean(wf[:, :k] > 0) < 0.25


def test_consensus_seed_draws_other_minimal_sets():
    """``consensus_seed`` 0 is the default draw; another seed draws other sets (one set, no refit:
    F is that set's 8-point, so a different F shows a different draw); a bad seed is refused."""
    rng = np.random.default_rng(3)
    p1, p2 = _exact_matches(rng, 60, _random_F(rng))
    p2 = p2 + rng.normal(0, 0.5, p2.shape)  # noisy, so every minimal set gives its own F
    args = (p1[None].astype(np.float32), p2[None].astype(np.float32), np.ones((1, 60), np.float32))
    one = dict(width=W, height=H, consensus_hypotheses=1, consensus_top=1, consensus_refine_iters=0)
    F = {s: np.asarray(w8pt_head.weighted_eight_point_head(*args, **one, consensus_seed=s)[0][0]) for s in (0, 1, 2)}
    np.testing.assert_array_equal(np.asarray(w8pt_head.weighted_eight_point_head(*args, **one)[0][0]), F[0])

    def diff(a, b):  # up to sign
        return min(np.abs(a - b).max(), np.abs(a + b).max())

    assert diff(F[0], F[1]) > 1e-3 and diff(F[0], F[2]) > 1e-3 and diff(F[1], F[2]) > 1e-3
    for bad in (-1, 1.5, True, "0"):
        with pytest.raises(ValueError, match="consensus_seed: expected an integer >= 0"):
            w8pt_head.weighted_eight_point_head(*args, **one, consensus_seed=bad)


def test_consensus_head_in_the_models():
    """E2E and SIFT+PointCN take the consensus fields; an fc head with them is refused."""
    for name in ("e2e", "sift_pointcn"):
        model = models.build_model(models.tiny_model_config(name, consensus_hypotheses=8, consensus_top=2,
                                                            consensus_refine_iters=1))
        params = models.init_params(model, _key(), (H, W), num_sift=M, compiler_options=FAST_COMPILE)
        out = _jit(model.apply)({"params": params}, _inputs(name))
        assert out["F"].shape == (B, 3, 3) and _finite_tree(out["F"])
        np.testing.assert_allclose(np.abs(np.asarray(out["F"])).max(axis=(1, 2)), 1.0, atol=1e-5)
    fc = models.build_model(models.tiny_model_config("e2e", head="fc", consensus_hypotheses=8))
    with pytest.raises(ValueError, match="consensus_hypotheses.*needs head='w8pt'"):
        jax.eval_shape(fc.init, _key(), models.dummy_inputs(fc, (H, W)))


def test_w8pt_head_fields_declared_once():
    """The head fields of E2E / SIFT+PointCN, their configs and weighted_eight_point_head agree."""
    import dataclasses
    import inspect

    sig = inspect.signature(w8pt_head.weighted_eight_point_head).parameters
    assert {k: sig[k].default for k in w8pt_head.W8PT_HEAD_FIELDS} == w8pt_head.W8PT_HEAD_DEFAULTS
    for name in ("e2e", "sift_pointcn"):
        cls = models.MODELS[name][0]
        assert issubclass(cls, w8pt_head.W8ptHeadFields)
        fields = {f.name: f.default for f in dataclasses.fields(cls)}
        assert {k: fields[k] for k in w8pt_head.W8PT_HEAD_FIELDS} == w8pt_head.W8PT_HEAD_DEFAULTS
        cfg = models.default_model_config(name)
        assert {k: cfg[k] for k in w8pt_head.W8PT_HEAD_FIELDS} == w8pt_head.W8PT_HEAD_DEFAULTS
    # a field reaches the head: one round of reweighting vs none changes F
    model0 = models.build_model(models.tiny_model_config("sift_pointcn"))
    model1 = models.build_model(models.tiny_model_config("sift_pointcn", reweight_iters=1))
    params = models.init_params(model0, _key(), (H, W), num_sift=M, compiler_options=FAST_COMPILE)
    F0 = _jit(model0.apply)({"params": params}, _inputs("sift_pointcn"))["F"]
    F1 = _jit(model1.apply)({"params": params}, _inputs("sift_pointcn"))["F"]
    assert not np.allclose(np.asarray(F0), np.asarray(F1), atol=1e-6)


def _np_residuals(F, p1, p2, clip=10.0):
    """Float64 reference of e2e.epipolar_residuals for one pair: signed distance in pixels of ``p2`` ``(N, 2)``
    from the lines ``F x1``, clipped to ``±clip``."""
    line = np.concatenate([p1, np.ones((len(p1), 1))], 1) @ np.asarray(F, np.float64).T
    r = np.sum(np.concatenate([p2, np.ones((len(p2), 1))], 1) * line, 1) / np.linalg.norm(line[:, :2], axis=1)
    return np.clip(r, -clip, clip)


def test_prior_residuals_against_numpy():
    """fc_input='prior_residual': signed point-line distances in pixels under F0, float64 reference."""
    from fmat_jax.models import e2e

    rng = np.random.default_rng(3)
    F0 = F_FORWARD.astype(np.float64)
    p1 = rng.random((2, 30, 2)) * [W - 1, H - 1]
    p2 = p1 + rng.normal(0, 2, p1.shape)
    p2[:, :5] += 40.0  # a few gross outliers: beyond the clip
    got = np.asarray(e2e.prior_residuals(tuple(F0.ravel()), jnp.asarray(p1, jnp.float32), jnp.asarray(p2, jnp.float32)))
    Fn = F0 / np.abs(F0).max()
    want = np.stack([_np_residuals(Fn, a, b) for a, b in zip(p1, p2)])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert np.any(np.abs(want) == 10) and np.any(np.abs(want) < 10)  # both sides of the clip exercised
    # scale and sign of F0 do not change the distances' magnitudes
    neg = np.asarray(e2e.prior_residuals(tuple((-3.0 * F0).ravel()), jnp.asarray(p1, jnp.float32),
                                         jnp.asarray(p2, jnp.float32)))
    np.testing.assert_allclose(np.abs(neg), np.abs(got), rtol=1e-4, atol=1e-4)
    # another cap (model.fc_residual_clip_px), and one F per pair (the later passes of fc_iterations)
    wide = np.asarray(e2e.prior_residuals(tuple(F0.ravel()), jnp.asarray(p1, jnp.float32), jnp.asarray(p2, jnp.float32),
                                          clip_px=25.0))
    np.testing.assert_allclose(wide, np.stack([_np_residuals(Fn, a, b, 25.0) for a, b in zip(p1, p2)]),
                               rtol=1e-4, atol=1e-4)
    per_pair = np.asarray(e2e.epipolar_residuals(jnp.asarray(np.stack([Fn, -2.0 * Fn]), jnp.float32),
                                                 jnp.asarray(p1, jnp.float32), jnp.asarray(p2, jnp.float32)))
    np.testing.assert_allclose(np.abs(per_pair), np.abs(want), rtol=1e-4, atol=1e-4)


def test_fc_input_prior_residual_widens_the_flatten_and_needs_a_prior():
    def params(**kw):
        model = models.build_model(models.tiny_model_config("e2e", head="fc", **kw))
        return jax.eval_shape(model.init, _key(), models.dummy_inputs(model, (H, W)))["params"]

    plain = params(fc_init_F=tuple(F_FORWARD.ravel()))
    res = params(fc_init_F=tuple(F_FORWARD.ravel()), fc_input="prior_residual")
    n = (H // 8) * (W // 8)
    first = sorted(k for k in plain["fc_head"] if k != "params_out")[0]
    assert plain["fc_head"][first]["kernel"].shape[0] == 5 * n
    assert res["fc_head"][first]["kernel"].shape[0] == 6 * n
    with pytest.raises(ValueError, match=r"model.fc_input='prior_residual' needs model.fc_init_F"):
        params(fc_input="prior_residual")
    with pytest.raises(ValueError, match=r"model.fc_input: expected one of"):
        params(fc_init_F=tuple(F_FORWARD.ravel()), fc_input="residual")


def test_fc_iterations_reapply_the_head_under_the_last_passes_f():
    """fc_iterations=K: the same layers K times, pass k reading the residuals under pass k-1's F and adding its
    output less the start to pass k-1's parameters; against a float64 NumPy loop over the model's own
    matches, weights and fc parameters (the last layer scaled up so the passes differ)."""
    F0 = tuple(F_FORWARD.ravel())
    cfg = dict(head="fc", fc_init_F=F0, fc_input="prior_residual")
    one = models.build_model(models.tiny_model_config("e2e", **cfg))
    three = models.build_model(models.tiny_model_config("e2e", fc_iterations=3, **cfg))
    inputs = _inputs("e2e")
    variables = one.init(_key(), inputs)
    head = dict(variables["params"]["fc_head"])
    head["params_out"] = {**head["params_out"], "kernel": head["params_out"]["kernel"] * 300.0}
    variables = {**variables, "params": {**variables["params"], "fc_head": head}}
    out1, out3 = one.apply(variables, inputs), three.apply(variables, inputs)
    init = np.asarray(fc_head.fc_init_params(F0, "paper", W, H), np.float64)

    def dense(x, k):
        return x @ np.asarray(head[k]["kernel"], np.float64) + np.asarray(head[k]["bias"], np.float64)

    def mlp(x):
        for k in sorted(k for k in head if k != "params_out"):
            x = np.maximum(dense(x, k), 0)
        return dense(x, "params_out")

    p1, p2 = np.asarray(out3["pts1"], np.float64), np.asarray(out3["pts2"], np.float64)
    w = np.asarray(out3["weights"], np.float64)
    for i in range(B):
        n1 = np.asarray(coords.normalize_points(jnp.asarray(p1[i]), W, H), np.float64)
        n2 = np.asarray(coords.normalize_points(jnp.asarray(p2[i]), W, H), np.float64)
        F, theta, Fs = F_FORWARD, init, []
        for _ in range(3):
            x = np.concatenate([n1, n2, w[i][:, None], (w[i] * _np_residuals(F, p1[i], p2[i]) / 10)[:, None]], 1)
            theta = theta + mlp(x.reshape(-1)) - init
            F = np.asarray(fc_head.fc_head_to_pixels(jnp.asarray(theta[None], jnp.float32), W, H)[0], np.float64)
            Fs.append(F)
        assert _same_F(Fs[0], np.asarray(out1["F"][i])) < 1e-4
        assert _same_F(Fs[2], np.asarray(out3["F"][i])) < 1e-3
        assert _same_F(Fs[0], Fs[2]) > 1e-3  # the passes do move the estimate
        for k in range(3):  # every pass's F is an output (the loss's pass_gamma reads them)
            assert _same_F(Fs[k], np.asarray(out3["F_passes"][i, k])) < 1e-3
    assert out3["F_passes"].shape == (B, 3, 3, 3) and "F_passes" not in out1
    np.testing.assert_array_equal(np.asarray(out3["F_passes"][:, -1]), np.asarray(out3["F"]))
    assert _finite_tree(jax.grad(lambda v: _scalar(three.apply(v, inputs)))(variables))
    with pytest.raises(ValueError, match=r"model.fc_iterations=2 needs model.fc_input='prior_residual'"):
        models.build_model(models.tiny_model_config("e2e", head="fc", fc_iterations=2)).init(_key(), inputs)
    with pytest.raises(ValueError, match=r"model.fc_iterations: expected an integer >= 1"):
        models.build_model(models.tiny_model_config("e2e", fc_iterations=0, **cfg)).init(_key(), inputs)
    with pytest.raises(ValueError, match=r"model.fc_residual_clip_px: expected a number > 0"):
        models.build_model(models.tiny_model_config("e2e", fc_residual_clip_px=0.0, **cfg)).init(_key(), inputs)


def _np_fine_match(f1, f2, p1, p2, radius, s):
    """NumPy loop reference of models.fine.fine_match (float64, bilinear, border clamped)."""
    def sample(fmap, x, y):  # pixel -> stride-2 feature coordinates, bilinear, clamped
        h, w, _ = fmap.shape
        u = np.clip((x - 0.5) / 2, 0, w - 1)
        v = np.clip((y - 0.5) / 2, 0, h - 1)
        u0, v0 = min(int(np.floor(u)), max(w - 2, 0)), min(int(np.floor(v)), max(h - 2, 0))
        fu, fv = u - u0, v - v0
        return ((1 - fu) * (1 - fv) * fmap[v0, u0] + fu * (1 - fv) * fmap[v0, u0 + 1]
                + (1 - fu) * fv * fmap[v0 + 1, u0] + fu * fv * fmap[v0 + 1, u0 + 1])
    out = np.zeros_like(p2)
    for n in range(len(p1)):
        d = sample(f1, *p1[n])
        d = d / np.linalg.norm(d)
        pos, val = [], []
        for b in range(-radius, radius + 1):
            for a in range(-radius, radius + 1):
                x, y = p2[n, 0] + 2 * a, p2[n, 1] + 2 * b
                pos.append((x, y))
                val.append(s * d @ sample(f2, x, y))  # the correlation map is interpolated, not f2
        wts = np.exp(np.array(val) - max(val))
        out[n] = (wts / wts.sum()) @ np.array(pos)
    return out


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_fine_match_against_numpy_and_sharp_recovery():
    """The fine stage's soft-argmax equals a float64 loop (away from the border) and, with a sharp
    softmax on identical maps, moves a match displaced by whole stride-2 steps back onto m."""
    rng = np.random.default_rng(0)
    fmap = _unit(rng.normal(size=(16, 24, 8)))
    fmap2 = _unit(fmap + 0.3 * rng.normal(size=fmap.shape))
    p1 = np.array([[20.3, 11.7], [30.0, 15.5], [12.9, 20.2]])
    p2 = p1 + np.array([[1.3, -0.6], [4.0, 2.0], [-2.0, 0.0]])
    with jax.enable_x64(True):
        got = np.asarray(fine.fine_match(jnp.asarray(fmap), jnp.asarray(fmap2), jnp.asarray(p1), jnp.asarray(p2),
                                         2, jnp.asarray(7.0)))
    np.testing.assert_allclose(got, _np_fine_match(fmap, fmap2, p1, p2, 2, 7.0), atol=1e-9)
    sharp = np.asarray(fine.fine_match(jnp.asarray(fmap, jnp.float32), jnp.asarray(fmap, jnp.float32),
                                       jnp.asarray(p1[1:], jnp.float32), jnp.asarray(p2[1:], jnp.float32), 2,
                                       jnp.asarray(1000.0)))
    np.testing.assert_allclose(sharp, p1[1:], atol=1e-3)
    # a flat softmax returns the window's centre: the stage starts close to the identity when cold
    flat = np.asarray(fine.fine_match(jnp.asarray(fmap, jnp.float32), jnp.asarray(fmap2, jnp.float32),
                                      jnp.asarray(p1, jnp.float32), jnp.asarray(p2, jnp.float32), 2,
                                      jnp.asarray(0.0)))
    np.testing.assert_allclose(flat, p2, atol=1e-4)


def test_fine_stage_replaces_pts2_and_is_off_by_default():
    """With fine_window = 0 pts2 is the stride-4 match; with it on, the fine stage moves pts2 and
    leaves the matcher before it (pts2_stride4, pts2_coarse) as it was."""
    assert models.default_model_config("e2e").fine_window == 0
    off = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    on = _BUILT.get("e2e_fine") or _Built("e2e", {"fine_window": 3})
    inputs = _inputs("e2e", seed=2)
    out_off = off.apply(off.params, inputs)
    np.testing.assert_array_equal(out_off["pts2"], out_off["pts2_stride4"])
    shared = {k: v for k, v in on.params.items() if k in off.params}
    assert set(on.params) - set(shared) == {"fine", "fine_log_inv_temp"}
    out_on = on.apply({**on.params, **{k: off.params[k] for k in shared}}, inputs)
    np.testing.assert_allclose(out_on["pts2_stride4"], out_off["pts2"], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(out_on["pts2_coarse"], out_off["pts2_coarse"], rtol=1e-5, atol=1e-4)
    shift = np.abs(np.asarray(out_on["pts2"]) - np.asarray(out_on["pts2_stride4"]))
    assert shift.max() > 1e-3 and shift.max() <= 2 * 1 + 1e-3  # inside the ±2r px window (r = 1)
    for bad in (2, -1):
        with pytest.raises(ValueError, match="model.fine_window"):
            models.build_model(models.tiny_model_config("e2e", fine_window=bad)).init(
                _key(), models.dummy_inputs(off.model, (H, W)))


def _peak_numpy(logits, positions, cols):
    """float64 reference of e2e.peak_soft_argmax for one (N, C) / (C, 2) example."""
    out = np.zeros((logits.shape[0], 2))
    rows = np.arange(logits.shape[1]) // cols
    cs = np.arange(logits.shape[1]) % cols
    for n, row in enumerate(logits.astype(np.float64)):
        k = int(np.argmax(row))
        near = (np.abs(rows - k // cols) <= 1) & (np.abs(cs - k % cols) <= 1)
        p = np.where(near, np.exp(row - row.max()), 0.0)
        out[n] = (p / p.sum()) @ positions.astype(np.float64)
    return out


def test_peak_soft_argmax_against_numpy_and_a_second_mode():
    """The 3x3-cell soft-argmax around the best cell against a float64 loop; two far modes pull the
    full expectation between them, not it; jit == eager, the batch == the per-example loop, finite gradients."""
    rows, cols = 4, 6
    rng = np.random.default_rng(3)
    pos = np.asarray(coords.feature_positions(rows, cols, 8), np.float32)
    logits = rng.normal(size=(2, 5, rows * cols)).astype(np.float32) * 3
    logits[0, 0] = -30.0
    logits[0, 0, 0], logits[0, 0, rows * cols - 1] = 10.0, 9.5  # opposite corners
    positions = np.stack([pos, pos + 1.0])
    got = np.asarray(models.e2e.peak_soft_argmax(jnp.asarray(logits), jnp.asarray(positions), cols))
    for b in range(2):
        np.testing.assert_allclose(got[b], _peak_numpy(logits[b], positions[b], cols), rtol=1e-5, atol=1e-4)
    full = np.einsum("nc,cd->nd", np.asarray(jax.nn.softmax(logits[0], -1)), pos)
    np.testing.assert_allclose(got[0, 0], pos[0], atol=1e-3)  # the stronger mode alone
    assert np.abs(full[0] - pos[0]).max() > 10  # the expectation sits between the two
    jitted = jax.jit(models.e2e.peak_soft_argmax, static_argnums=2)(logits, positions, cols)
    np.testing.assert_allclose(jitted, got, rtol=1e-6, atol=1e-5)
    g = jax.grad(lambda lg, p: models.e2e.peak_soft_argmax(lg, p, cols).sum(), argnums=(0, 1))(
        jnp.asarray(logits), jnp.asarray(positions))
    assert all(np.isfinite(np.asarray(x)).all() for x in g)
    assert np.asarray(g[0])[0, 0, rows * cols - 1] == 0.0  # a cell outside the 3x3 has no say


def test_coarse_readout_peak_in_the_model():
    """coarse_readout='peak' changes only pts2_coarse's read-out (same parameters, finite output);
    a sharp softmax gives the same match either way; a bad value is refused naming the field."""
    built = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    assert models.default_model_config("e2e").coarse_readout == "expectation"
    peak = models.build_model(models.tiny_model_config("e2e", coarse_readout="peak"))
    inputs = _inputs("e2e", seed=4)
    out_p = peak.apply({"params": built.params}, inputs)
    out_e = built.apply(built.params, inputs)
    np.testing.assert_allclose(out_p["match_logits"], out_e["match_logits"], rtol=1e-5, atol=1e-5)
    assert all(np.isfinite(np.asarray(out_p[k])).all() for k in ("F", "pts2", "pts2_coarse"))
    logits = np.asarray(out_p["match_logits"])
    want = models.e2e.peak_soft_argmax(jnp.asarray(logits), out_p["cell_pos"], W // 8)
    np.testing.assert_allclose(out_p["pts2_coarse"], want, rtol=1e-5, atol=1e-4)
    sharp = {**built.params, "corr_log_inv_temp": jnp.log(1e4)}
    d = np.abs(np.asarray(peak.apply({"params": sharp}, inputs)["pts2_coarse"])
               - np.asarray(built.apply(sharp, inputs)["pts2_coarse"])).max(axis=-1)
    assert (d < 0.05).mean() > 0.9  # (up to near-ties between far cells, which the two read differently)
    with pytest.raises(ValueError, match="model.coarse_readout: expected one of"):
        models.build_model(models.tiny_model_config("e2e", coarse_readout="argmax")).init(
            _key(), models.dummy_inputs(built.model, (H, W)))


def test_cycle_check_matches_back_with_the_same_matcher():
    """cycle_check_px > 0: ``cycle_err`` is the distance from each keypoint to its match matched back by
    the same network with the images swapped (the plain model on (image2, image1) queried at pts2: its
    stride-4 match); weights are the plain ones zeroed where it exceeds the threshold (a huge threshold
    changes nothing), F stays finite with finite gradients; a negative threshold is refused."""
    built = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    inputs = _inputs("e2e", seed=5)
    plain = built.apply(built.params, inputs)
    assert "cycle_err" not in plain and models.default_model_config("e2e").cycle_check_px == 0.0
    swapped = built.apply(built.params, {"image1": inputs["image2"], "image2": inputs["image1"],
                                         "query1": np.asarray(plain["pts2"])})
    want = np.linalg.norm(np.asarray(swapped["pts2_stride4"], np.float64) - np.asarray(plain["pts1"]), axis=-1)

    def run(tau, params=built.params):
        return models.build_model(models.tiny_model_config("e2e", cycle_check_px=tau)).apply({"params": params},
                                                                                            inputs)

    loose, off = run(1e6), run(0.0)  # (both eager: the same float32 ops up to the check)
    assert "cycle_err" not in off
    np.testing.assert_allclose(loose["cycle_err"], want, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(loose["weights"], off["weights"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(loose["F"], off["F"], rtol=1e-5, atol=1e-6)
    tau = float(np.median(want))
    tight = run(tau)
    keep = want <= tau
    assert 0 < keep.mean() < 1
    sure = np.abs(want - tau) > 1e-2  # (away from the threshold, where float32 could flip the test)
    np.testing.assert_allclose(np.asarray(tight["weights"])[sure], (np.asarray(off["weights"]) * keep)[sure],
                               rtol=1e-6, atol=1e-7)
    assert np.isfinite(np.asarray(tight["F"])).all()
    g = jax.grad(lambda p: jnp.sum(run(tau, p)["F"] ** 2))(built.params)
    assert _finite_tree(g)
    with pytest.raises(ValueError, match=r"model.cycle_check_px: expected a number >= 0"):
        models.build_model(models.tiny_model_config("e2e", cycle_check_px=-1.0)).init(
            _key(), models.dummy_inputs(built.model, (H, W)))


def _line_distance_numpy(F, pts1, pts2):
    """float64 loop: distance of each pts2 point from each epipolar line F x1 (H&Z 9.2.4)."""
    out = np.zeros((len(pts1), len(pts2)))
    for n, p in enumerate(pts1):
        line = np.asarray(F, np.float64) @ np.array([p[0], p[1], 1.0])
        for c, q in enumerate(pts2):
            out[n, c] = abs(line @ np.array([q[0], q[1], 1.0])) / np.hypot(line[0], line[1])
    return out


def test_epipolar_line_distance_against_numpy():
    """Against a float64 loop, scale and sign free; jit == eager; a line with a zero normal is far, not NaN."""
    rng = np.random.default_rng(7)
    F = rng.normal(size=(2, 3, 3))
    F[:, 2, 2] += 3.0
    p1 = rng.uniform(0, 96, size=(2, 5, 2)).astype(np.float32)
    p2 = rng.uniform(0, 96, size=(2, 7, 2)).astype(np.float32)
    d = np.asarray(models.e2e.epipolar_line_distance(jnp.asarray(F, jnp.float32), p1, p2))
    for b in range(2):
        np.testing.assert_allclose(d[b], _line_distance_numpy(F[b], p1[b], p2[b]), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(models.e2e.epipolar_line_distance(jnp.asarray(-3.0 * F, jnp.float32), p1, p2), d,
                               rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(jax.jit(models.e2e.epipolar_line_distance)(jnp.asarray(F, jnp.float32), p1, p2), d,
                               rtol=1e-5, atol=1e-4)
    flat = np.zeros((1, 3, 3), np.float32)
    flat[0, 2, 2] = 1.0  # F x1 = (0, 0, 1): the line at infinity
    far = np.asarray(models.e2e.epipolar_line_distance(jnp.asarray(flat), p1[:1], p2[:1]))
    assert np.isfinite(far).all() and far.min() > 1e6


def test_guided_matching_restricts_the_coarse_softmax_to_the_band():
    """guide_band_px > 0 with a guide_F: each coarse arg-max lies within the band of its keypoint's line
    (where a cell does), ``conf`` is the unguided one, ``guide_dist`` the final match's distance; without
    guide_F, or with a band wider than the image, the model is the plain one; finite F and gradients;
    a bad guide_F shape and a negative band are refused naming the field."""
    built = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    inputs = _inputs("e2e", seed=6)
    plain = built.apply(built.params, inputs)
    rng = np.random.default_rng(8)
    u, _, vt = np.linalg.svd(rng.normal(size=(B, 3, 3)))
    guide = (u @ np.diag([1.0, 0.02, 0.0]) @ vt).astype(np.float32)  # rank 2, lines across the image
    guide_in = {**inputs, "guide_F": guide}

    def run(band, params=built.params, batch=guide_in):
        model = models.build_model(models.tiny_model_config("e2e", guide_band_px=band))
        return model.apply({"params": params}, batch)

    assert models.default_model_config("e2e").guide_band_px == 0.0
    for out in (run(4.0, batch=inputs), run(0.0)):  # no guide, or the band off: the plain model
        assert "guide_dist" not in out
        np.testing.assert_allclose(out["F"], plain["F"], rtol=1e-5, atol=1e-6)
    wide = run(1e6)
    np.testing.assert_allclose(wide["match_logits"], plain["match_logits"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(wide["pts2"], plain["pts2"], rtol=1e-5, atol=1e-4)
    band = 6.0
    tight = run(band)
    np.testing.assert_allclose(tight["conf"], plain["conf"], rtol=1e-5, atol=1e-6)
    d = np.stack([_line_distance_numpy(guide[b], np.asarray(plain["pts1"][b]), np.asarray(plain["cell_pos"][b]))
                  for b in range(B)])  # (B, N, C)
    k = np.asarray(jnp.argmax(tight["match_logits"], axis=-1))
    has = (d <= band - 1e-3).any(axis=-1)
    assert has.mean() > 0.5
    d_best = np.take_along_axis(d, k[..., None], axis=-1)[..., 0]
    assert (d_best[has] <= band + 1e-3).all()
    moved = np.take_along_axis(d, np.asarray(jnp.argmax(plain["match_logits"], axis=-1))[..., None], -1)[..., 0]
    assert (moved[has] > band).any()  # (the guide changed some matches)
    want = np.stack([np.diag(_line_distance_numpy(guide[b], np.asarray(tight["pts1"][b]),
                                                  np.asarray(tight["pts2"][b]))) for b in range(B)])
    np.testing.assert_allclose(tight["guide_dist"], want, rtol=1e-3, atol=1e-2)
    assert np.isfinite(np.asarray(tight["F"])).all()
    assert _finite_tree(jax.grad(lambda p: jnp.sum(run(band, p)["F"] ** 2))(built.params))
    with pytest.raises(ValueError, match=r"inputs\['guide_F'\]: expected shape \(2, 3, 3\)"):
        run(band, batch={**inputs, "guide_F": guide[0]})
    with pytest.raises(ValueError, match=r"model.guide_band_px: expected a number >= 0"):
        run(-1.0)
