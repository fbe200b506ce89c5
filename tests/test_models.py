"""Tests of fmat_jax.models: shapes, rank-2 F, finiteness, per-pair independence, building blocks.

All models use the tiny configs at image size (32, 96) (48 keypoints/cells for E2E).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from fmat_jax import models
from fmat_jax.models import layers

H, W, B, M = 32, 96, 2, 24
N_GRID = (H // 8) * (W // 8)

# (id, model name, config overrides)
CASES = [
    ("e2e_w8pt", "e2e", {}),
    ("e2e_fc", "e2e", {"head": "fc"}),
    ("deepf", "deepf", {}),
    ("sift_pointcn", "sift_pointcn", {}),
]
CORR_KEYS = {"pts1", "pts2", "logits", "weights", "conf"}
E2E_KEYS = CORR_KEYS | {"match_logits", "cell_xy", "pts2_coarse", "cell_pos", "weights_final"}


@pytest.fixture(autouse=True)
def _strict_rank_promotion():
    with jax.numpy_rank_promotion("raise"):
        yield


def _textured_images(rng: np.random.Generator, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Random smooth-ish texture and a shifted copy, ``(b, H, W)`` in [0, 1]."""
    base = rng.random((b, H, W + 8)).astype(np.float32)
    base = 0.5 * (base + np.roll(base, 1, axis=2))
    return base[:, :, 4 : 4 + W].copy(), base[:, :, 2 : 2 + W].copy()


def _inputs(name: str, seed: int = 0, b: int = B) -> dict[str, jax.Array]:
    rng = np.random.default_rng(seed)
    im1, im2 = _textured_images(rng, b)
    inputs = {"image1": jnp.asarray(im1), "image2": jnp.asarray(im2)}
    if name == "sift_pointcn":
        # exact matches of a random calibrated pair plus 4 outliers (a well-conditioned 8-point)
        p1, p2 = np.zeros((b, M, 2)), np.zeros((b, M, 2))
        for n in range(b):
            p1[n], p2[n] = _exact_matches(rng, M)
        p2[:, :4] += rng.normal(0, 10.0, (b, 4, 2))
        inputs["sift1"] = jnp.asarray(p1, jnp.float32)
        inputs["sift2"] = jnp.asarray(p2, jnp.float32)
        mask = np.ones((b, M), np.float32)
        mask[:, -5:] = 0.0  # padding
        inputs["sift_mask"] = jnp.asarray(mask)
    return inputs


def _scalar(out: dict[str, jax.Array]) -> jax.Array:
    """A scalar touching every differentiable output."""
    total = jnp.sum(out["F"] * jnp.arange(9.0).reshape(1, 3, 3))
    for key in ("pts2", "pts2_coarse", "logits", "weights", "conf", "match_logits"):
        if key in out:
            total = total + 1e-2 * jnp.mean(jnp.sin(out[key]))
    return total


class _Built:
    def __init__(self, name: str, overrides: dict):
        self.name = name
        self.model = models.build_model(models.tiny_model_config(name, **overrides))
        self.params = models.init_params(self.model, jax.random.key(0), (H, W), num_sift=M)
        self.apply = jax.jit(lambda p, x: self.model.apply({"params": p}, x))
        self.grad = jax.jit(jax.grad(lambda p, x: _scalar(self.model.apply({"params": p}, x))))


_BUILT: dict[str, _Built] = {}


@pytest.fixture(params=CASES, ids=[c[0] for c in CASES])
def built(request) -> _Built:
    case_id, name, overrides = request.param
    if case_id not in _BUILT:
        _BUILT[case_id] = _Built(name, overrides)
    return _BUILT[case_id]


def _finite_tree(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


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
        assert float(jnp.min(out["weights"])) >= 0.0
        assert 0.0 <= float(jnp.min(out["conf"])) and float(jnp.max(out["conf"])) <= 1.0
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
            assert float(jnp.max(jnp.abs(out["weights"][:, -5:]))) == 0.0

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
        assert any(float(jnp.max(jnp.abs(x))) > 0 for x in jax.tree.leaves(g))

    def test_black_images_finite(self, built):
        inputs = _inputs(built.name)
        inputs["image1"] = jnp.zeros_like(inputs["image1"])
        inputs["image2"] = jnp.zeros_like(inputs["image2"])
        assert _finite_tree(built.apply(built.params, inputs))
        assert _finite_tree(built.grad(built.params, inputs))

    def test_pairs_are_independent(self, built):
        a = _inputs(built.name, seed=1)
        b = _inputs(built.name, seed=2)
        mixed = {k: v.at[1].set(b[k][1]) for k, v in a.items()}
        out_a, out_m = built.apply(built.params, a), built.apply(built.params, mixed)
        for key, val in out_a.items():
            if key == "cell_xy":
                continue
            np.testing.assert_allclose(out_m[key][0], val[0], rtol=1e-5, atol=1e-6, err_msg=key)
        assert not np.allclose(out_m["F"][1], out_a["F"][1], atol=1e-4)

    def test_jit_matches_eager(self, built):
        inputs = _inputs(built.name, seed=4)
        eager = built.model.apply({"params": built.params}, inputs)
        jitted = built.apply(built.params, inputs)
        for key in eager:
            np.testing.assert_allclose(jitted[key], eager[key], rtol=2e-4, atol=2e-5, err_msg=key)

    def test_only_params_collection(self, built):
        variables = built.model.init(jax.random.key(1), _inputs(built.name))
        assert set(variables) == {"params"}


def test_sift_all_masked_finite():
    built = _BUILT.get("sift_pointcn") or _Built("sift_pointcn", {})
    inputs = _inputs("sift_pointcn")
    inputs["sift_mask"] = jnp.zeros_like(inputs["sift_mask"])
    out = built.apply(built.params, inputs)
    assert _finite_tree(out)
    assert float(jnp.max(out["weights"])) == 0.0
    assert _finite_tree(built.grad(built.params, inputs))


def test_query1_replaces_grid():
    built = _BUILT.get("e2e_w8pt") or _Built("e2e", {})
    rng = np.random.default_rng(5)
    q = jnp.asarray(rng.random((B, 7, 2)) * [W - 1, H - 1], jnp.float32)
    inputs = {**_inputs("e2e"), "query1": q}
    out = built.model.apply({"params": built.params}, inputs)
    np.testing.assert_array_equal(out["pts1"], q)
    assert out["pts2"].shape == (B, 7, 2)
    assert out["match_logits"].shape == (B, 7, N_GRID)
    assert out["logits"].shape == (B, 7)
    assert _finite_tree(out)
    # a query at a grid point gets the grid keypoint's coarse match
    grid_out = built.apply(built.params, _inputs("e2e"))
    q_grid = jnp.broadcast_to(grid_out["cell_xy"][5:6], (B, 1, 2))
    out1 = built.model.apply({"params": built.params}, {**_inputs("e2e"), "query1": q_grid})
    np.testing.assert_allclose(out1["match_logits"][:, 0], grid_out["match_logits"][:, 5], rtol=1e-4, atol=1e-5)


def test_fc_head_rejects_query_count():
    built = _BUILT.get("e2e_fc") or _Built("e2e", {"head": "fc"})
    inputs = {**_inputs("e2e"), "query1": jnp.zeros((B, 7, 2))}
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
        models.init_params(model, jax.random.key(0), (30, 96))
    with pytest.raises(ValueError, match="head"):
        models.init_params(models.build_model(models.tiny_model_config("e2e", head="mlp")), jax.random.key(0), (H, W))
    with pytest.raises(ValueError, match="sift1"):
        sp = models.build_model(models.tiny_model_config("sift_pointcn"))
        sp.init(jax.random.key(0), _inputs("e2e"))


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
    got = layers.location_aware_max_pool(jnp.asarray(x), 4, (16, 24))
    np.testing.assert_allclose(got, _np_lap(x, 4, (16, 24)), rtol=1e-6, atol=1e-6)
    # gradient reaches exactly the arg-max elements
    g = jax.grad(lambda v: jnp.sum(layers.location_aware_max_pool(v, 4, (16, 24))))(jnp.asarray(x))
    assert float(jnp.sum(g)) == pytest.approx(2 * 2 * 3 * 3)
    assert set(np.unique(np.asarray(g))) <= {0.0, 1.0}


def test_soft_location_pool_sharp_score():
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(1, 4, 4, 5)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
    score = np.zeros((1, 4, 4), np.float32)
    peaks = {(0, 0): (1, 0), (0, 1): (0, 3), (1, 0): (3, 1), (1, 1): (2, 2)}  # cell -> element
    for (ci, cj), (i, j) in peaks.items():
        score[0, i, j] = 50.0
    pooled, pos = layers.soft_location_pool(jnp.asarray(desc), jnp.asarray(score), stride=4)
    assert pooled.shape == (1, 2, 2, 5) and pos.shape == (1, 2, 2, 2)
    for (ci, cj), (i, j) in peaks.items():
        np.testing.assert_allclose(pos[0, ci, cj], [4 * j + 1.5, 4 * i + 1.5], atol=1e-4)
        np.testing.assert_allclose(pooled[0, ci, cj], desc[0, i, j], atol=1e-4)
    # flat score: the position is the window centre (the stride-8 cell centre)
    _, pos0 = layers.soft_location_pool(jnp.asarray(desc), jnp.zeros((1, 4, 4)), stride=4)
    np.testing.assert_allclose(pos0[0, 1, 0], [3.5, 11.5], atol=1e-5)


def test_context_norm_per_pair():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(3, 50, 4)) * [1.0, 10.0, 0.1, 3.0] + [5.0, -2.0, 0.0, 1.0], jnp.float32)
    y = np.asarray(layers.context_norm(x, eps=0.0))
    np.testing.assert_allclose(y.mean(axis=1), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(axis=1), 1.0, atol=1e-4)
    # pair 2 scaled and shifted: pairs 0, 1 unchanged, pair 2 normalizes to the same values
    x2 = x.at[2].set(x[2] * 100.0 + 7.0)
    y2 = np.asarray(layers.context_norm(x2, eps=0.0))
    np.testing.assert_allclose(y2[:2], y[:2], atol=1e-6)
    np.testing.assert_allclose(y2[2], y[2], atol=1e-4)
    # mask: statistics from the valid points only, so padding values do not matter
    mask = jnp.asarray(np.arange(50)[None, :] < np.array([[50], [30], [10]]), jnp.float32)
    xp = jnp.where(mask[..., None] > 0, x, 1e3)
    ym = np.asarray(layers.context_norm(xp, mask, eps=0.0))
    for n, k in enumerate([50, 30, 10]):
        np.testing.assert_allclose(ym[n, :k].mean(axis=0), 0.0, atol=1e-4)
        np.testing.assert_allclose(ym[n, :k].std(axis=0), 1.0, atol=1e-3)


def test_pointcn_permutation_equivariant():
    pc = layers.PointCN(channels=16, blocks=2)
    x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 20, 5)), jnp.float32)
    p = pc.init(jax.random.key(0), x)
    perm = np.random.default_rng(4).permutation(20)
    np.testing.assert_allclose(pc.apply(p, x[:, perm]), pc.apply(p, x)[:, perm], rtol=1e-5, atol=1e-5)


def test_soft_argmax_sharp_peak():
    pos = layers.feature_positions(6, 9, 4)
    logits = jnp.full((54,), -1e3).at[23].set(0.0)
    np.testing.assert_allclose(layers.soft_argmax(logits, pos), pos[23], atol=1e-4)
    np.testing.assert_allclose(pos[23], [4 * 5 + 1.5, 4 * 2 + 1.5])
    # batched positions and a two-point peak halfway
    logits2 = jnp.full((2, 54), -1e3).at[:, 23].set(0.0).at[1, 24].set(0.0)
    got = layers.soft_argmax(logits2, jnp.broadcast_to(pos, (2, 54, 2)))
    np.testing.assert_allclose(got, [pos[23], 0.5 * (pos[23] + pos[24])], atol=1e-4)


def test_bilinear_sample():
    fmap = jnp.asarray(np.random.default_rng(5).normal(size=(4, 5, 3)), jnp.float32)
    uv = jnp.array([[0.0, 0.0], [4.0, 3.0], [1.5, 2.0], [2.25, 0.5], [-3.0, 10.0]])
    got = layers.bilinear_sample(fmap, uv)
    np.testing.assert_allclose(got[0], fmap[0, 0], atol=1e-6)
    np.testing.assert_allclose(got[1], fmap[3, 4], atol=1e-6)
    np.testing.assert_allclose(got[2], 0.5 * (fmap[2, 1] + fmap[2, 2]), atol=1e-6)
    want = 0.5 * (0.75 * fmap[0, 2] + 0.25 * fmap[0, 3]) + 0.5 * (0.75 * fmap[1, 2] + 0.25 * fmap[1, 3])
    np.testing.assert_allclose(got[3], want, atol=1e-6)
    np.testing.assert_allclose(got[4], fmap[3, 0], atol=1e-6)  # clamped


def test_window_correlation_matches_full_volume():
    rng = np.random.default_rng(6)
    fmap = jnp.asarray(rng.normal(size=(6, 8, 4)), jnp.float32)
    desc = jnp.asarray(rng.normal(size=(5, 4)), jnp.float32)
    uv = jnp.array([[3.3, 2.6], [0.0, 0.0], [7.0, 5.0], [6.8, 0.4], [1.0, 4.5]])
    vals, uv_k = layers.window_correlation(desc, fmap, uv, radius=2)
    assert vals.shape == (5, 25) and uv_k.shape == (5, 25, 2)
    # reference: bilinear sampling of each descriptor's full correlation map at uv_k
    full = jnp.einsum("nd,hwd->nhw", desc, fmap)
    for n in range(5):
        ref = layers.bilinear_sample(full[n][..., None], uv_k[n])[:, 0]
        np.testing.assert_allclose(vals[n], ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(uv_k[0, 12], uv[0], atol=1e-6)  # centre of the window
    np.testing.assert_allclose(uv_k[0, 13], uv[0] + jnp.array([1.0, 0.0]), atol=1e-6)
    g = jax.grad(lambda u: jnp.sum(layers.window_correlation(desc, fmap, u, 2)[0] ** 2))(uv)
    assert _finite_tree(g) and float(jnp.abs(g[0]).sum()) > 0


def test_standardize_images():
    imgs = jnp.stack([jnp.zeros((H, W)), jnp.linspace(0, 1, H * W).reshape(H, W)])
    out = layers.standardize_images(imgs)
    assert out.shape == (2, H, W, 1)
    assert float(jnp.max(jnp.abs(out[0]))) == 0.0
    assert abs(float(jnp.mean(out[1]))) < 1e-5 and abs(float(jnp.std(out[1])) - 1.0) < 1e-3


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
    T = np.asarray(layers.normalization_matrix(W, H), np.float64)
    Fn = np.linalg.inv(T).T @ F @ np.linalg.inv(T)
    # [f1, f2, α, β] with f3 = α f1 + β f2 (least squares, exact for rank 2)
    ab = np.linalg.lstsq(Fn[:, :2], Fn[:, 2], rcond=None)[0]
    params = np.concatenate([Fn[:, 0], Fn[:, 1], ab])[None].astype(np.float32)
    got = np.asarray(layers.fc_head_to_pixels(jnp.asarray(params), W, H)[0], np.float64)
    want = F / np.abs(F).max()
    np.testing.assert_allclose(got * np.sign(np.sum(got * want)), want, atol=1e-4)
    # normalization_matrix maps the pixel area onto [-1, 1]
    np.testing.assert_allclose(layers.normalize_points(jnp.array([[-0.5, -0.5], [W - 0.5, H - 0.5]]), W, H), [[-1, -1], [1, 1]], atol=1e-6)


def test_fc_head_init_is_forward_motion():
    head = layers.FCHead((8,))
    x = jnp.ones((1, 10))
    out = head.apply(head.init(jax.random.key(0), x), x)
    np.testing.assert_allclose(out[0], layers.FC_INIT_PARAMS, atol=1e-1)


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
    Fh, wf = layers.weighted_eight_point_head(
        jnp.asarray(p1[None], jnp.float32), jnp.asarray(p2_noisy[None], jnp.float32), jnp.asarray(w),
        width=W, height=H, reweight_iters=2, reweight_sigma=0.01,
    )
    got = np.asarray(Fh[0], np.float64)
    want = F / np.abs(F).max()
    np.testing.assert_allclose(got * np.sign(np.sum(got * want)), want, atol=2e-3)
    assert wf.shape == (1, n) and float(jnp.max(wf[0, :5])) == 0.0
    assert float(jnp.min(wf[0, 5:])) > 0.5  # inliers keep most of their weight


def test_sampson_distance_hand_computed():
    F = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rectified stereo: y2 = y1
    p1 = jnp.array([[10.0, 5.0], [3.0, 2.0]])
    p2 = jnp.array([[4.0, 5.0], [3.0, 4.0]])
    # residual y1 - y2, gradient norm sqrt(2): distance |y1 - y2| / sqrt(2)
    np.testing.assert_allclose(layers.sampson_distance(F, p1, p2), [0.0, 2.0 / np.sqrt(2.0)], atol=1e-5)
