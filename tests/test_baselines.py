"""Tests for fmat_jax.baselines: SIFT + 8-point / RANSAC / MAGSAC++ / LMedS / PoseLib.

The test pair is rendered here with NumPy: a textured piecewise-planar scene (back wall, ground,
a box, a slanted panel; scikit-image textures) seen by two cameras with a known general relative
pose, so F_gt = K⁻ᵀ [t]ₓ R K⁻¹ is exact and not symmetric (an image swap or a transposed F would
show), and the scene is not planar (F is determined by the matches).
"""

from __future__ import annotations

import dataclasses

import cv2
import ml_collections
import numpy as np
import pytest
import skimage.data

from _reference import fundamental_from_pose, symmetric_epipolar_sq
from fmat_jax import baselines
from fmat_jax.baselines import METHODS, ClassicalConfig, estimate, estimate_from_matches

ROBUST = ("sift_ransac", "sift_magsac", "sift_lmeds", "poselib")
SIZE = (320, 240)  # (W, H)


# ----------------------------------------------------------------------------- test scene


def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _planes() -> list[dict]:
    """Textured rectangles X = o + s u + q v, (s, q) in [0, su] x [0, sv] (camera-1 frame, y down)."""
    tex = {n: cv2.GaussianBlur(getattr(skimage.data, n)().astype(np.float32) / 255.0, (0, 0), 0.7)
           for n in ("brick", "gravel", "camera", "grass")}

    def plane(o, u, v, su, sv, name, px_per_m):
        u = np.asarray(u, float) / np.linalg.norm(u)
        v = np.asarray(v, float) / np.linalg.norm(v)
        return dict(o=np.asarray(o, float), u=u, v=v, su=su, sv=sv, tex=tex[name], ppm=px_per_m)

    return [
        plane((-8, -5, 10), (1, 0, 0), (0, 1, 0), 16, 10, "brick", 40),
        plane((-8, 1.5, 1), (1, 0, 0), (0, 0, 1), 16, 10, "gravel", 60),
        plane((-1.6, -0.6, 4), (1, 0, 0), (0, 1, 0), 1.3, 2.1, "camera", 150),
        plane((-0.3, -0.6, 4), (0, 0, 1), (0, 1, 0), 1.2, 2.1, "grass", 150),
        plane((0.9, -1.8, 5.5), (1, 0, 0.8), (0, 1, 0), 2.0, 2.0, "camera", 120),
    ]


def _render(K, R, t, planes):
    """Ray-casts the planes from camera (R, t) (X_cam = R X + t). Returns image (H, W), 3D points."""
    W, H = SIZE
    C = -R.T @ t
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # Rᵀ K⁻¹ x, (H, W, 3)
    best = np.full((H, W), np.inf)
    img = np.full((H, W), 0.5, np.float32)
    X = np.zeros((H, W, 3))
    for p in planes:
        n = np.cross(p["u"], p["v"])
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((p["o"] - C) @ n) / (rays @ n)
        Xp = C + lam[..., None] * rays
        s = (Xp - p["o"]) @ p["u"]
        q = (Xp - p["o"]) @ p["v"]
        hit = (lam > 1e-6) & (s >= 0) & (s <= p["su"]) & (q >= 0) & (q <= p["sv"]) & (lam < best)
        val = cv2.remap(p["tex"], (s * p["ppm"]).astype(np.float32), (q * p["ppm"]).astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        img[hit] = val[hit]
        best[hit] = lam[hit]
        X[hit] = Xp[hit]
    return img, X, np.isfinite(best)


@pytest.fixture(scope="module")
def scene():
    """Two float32 (H, W) views, F_gt (max-abs normalized) and exact GT points (N, 2) in both."""
    W, H = SIZE
    f = 260.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    R = _rot("y", -5.0) @ _rot("x", 2.0) @ _rot("z", 1.0)
    t = np.array([-0.7, 0.08, 0.25])
    planes = _planes()
    img1, X1, hit1 = _render(K, np.eye(3), np.zeros(3), planes)
    img2, _, _ = _render(K, R, t, planes)
    F = fundamental_from_pose(K, K, R, t)
    F /= np.abs(F).max()
    ys, xs = np.mgrid[5:H:12, 5:W:12]
    m = hit1[ys, xs]
    x2 = (X1[ys[m], xs[m]] @ R.T + t) @ K.T
    p1 = np.stack([xs[m], ys[m]], -1).astype(float)
    p2 = x2[:, :2] / x2[:, 2:]
    keep = (x2[:, 2] > 0) & (p2[:, 0] >= 0) & (p2[:, 0] <= W - 1) & (p2[:, 1] >= 0) & (p2[:, 1] <= H - 1)
    return dict(img1=img1, img2=img2, F=F, pts1=p1[keep], pts2=p2[keep])


@pytest.fixture(scope="module")
def sift_results(scene):
    return {m: estimate(m, scene["img1"], scene["img2"]) for m in METHODS}


# ----------------------------------------------------------------------------- tests


def test_scene_is_exact(scene):
    assert len(scene["pts1"]) > 200
    assert symmetric_epipolar_sq(scene["F"], scene["pts1"], scene["pts2"]).max() < 1e-12


def test_methods_listed():
    assert METHODS == ("sift_8point", "sift_ransac", "sift_magsac", "sift_lmeds", "poselib")
    assert "poselib" in baselines.available_methods()  # installed in the test environment


@pytest.mark.parametrize("method", METHODS)
def test_result_fields(sift_results, method):
    r = sift_results[method]
    assert r.ok, r.reason
    assert r.method == method
    assert r.F.shape == (3, 3) and r.F.dtype == np.float64
    np.testing.assert_allclose(np.abs(r.F).max(), 1.0)
    assert r.num_matches == len(r.pts1) == len(r.pts2) == len(r.inlier_mask) >= 50
    assert r.inlier_mask.dtype == bool and r.num_inliers == int(r.inlier_mask.sum())
    assert 8 <= r.num_inliers <= r.num_matches
    assert r.time_ms_features > 0 and r.time_ms_estimate > 0
    np.testing.assert_allclose(r.time_ms, r.time_ms_features + r.time_ms_estimate)


@pytest.mark.parametrize("method", ROBUST)
def test_robust_methods_recover_F(scene, sift_results, method):
    r = sift_results[method]
    d = symmetric_epipolar_sq(r.F, scene["pts1"], scene["pts2"])
    assert np.median(d) < 0.1 and np.mean(d) < 1.0, (np.median(d), np.mean(d))
    assert r.num_inliers < r.num_matches  # the ratio-test matches hold some outliers
    # The transposed F (image roles swapped) must not fit: checks the x2ᵀ F x1 convention.
    assert np.median(symmetric_epipolar_sq(r.F.T, scene["pts1"], scene["pts2"])) > 10.0


def test_eight_point_uses_all_matches_and_is_hurt_by_outliers(scene, sift_results):
    r8 = sift_results["sift_8point"]
    assert r8.inlier_mask.all() and r8.num_inliers == r8.num_matches
    d8 = np.mean(symmetric_epipolar_sq(r8.F, scene["pts1"], scene["pts2"]))
    d_ransac = np.mean(symmetric_epipolar_sq(sift_results["sift_ransac"].F, scene["pts1"], scene["pts2"]))
    assert d8 > 10 * d_ransac


def test_eight_point_exact_on_clean_matches(scene):
    r = estimate_from_matches("sift_8point", scene["pts1"], scene["pts2"])
    assert r.ok and r.time_ms_features == 0.0
    assert symmetric_epipolar_sq(r.F, scene["pts1"], scene["pts2"]).max() < 1e-8
    np.testing.assert_allclose(r.F * np.sign(np.sum(r.F * scene["F"])), scene["F"], atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_deterministic(scene, sift_results, method):
    again = estimate(method, scene["img1"], scene["img2"])
    first = sift_results[method]
    np.testing.assert_array_equal(again.F, first.F)
    np.testing.assert_array_equal(again.inlier_mask, first.inlier_mask)
    np.testing.assert_array_equal(again.pts1, first.pts1)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("blank", [np.zeros((240, 320), np.float32), np.full((240, 320), 128, np.uint8)])
def test_blank_images_fail_gracefully(method, blank):
    r = estimate(method, blank, blank)
    assert not r.ok and r.F is None
    assert "fewer than 8 matches" in r.reason
    assert r.num_matches == 0 and r.num_inliers == 0
    assert r.pts1.shape == (0, 2) and r.inlier_mask.shape == (0,)


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_matches_fail_gracefully(method):
    few = np.arange(14, dtype=float).reshape(7, 2)
    r = estimate_from_matches(method, few, few + 1)
    assert not r.ok and "fewer than 8" in r.reason
    same = np.tile([[10.0, 20.0]], (12, 1))
    r = estimate_from_matches(method, same, same + 1)
    assert not r.ok and r.F is None and r.reason
    line = np.c_[np.linspace(0, 100, 20), np.linspace(0, 50, 20)]
    r = estimate_from_matches(method, line, line + [3.0, 1.0])
    assert not r.ok and r.F is None and r.reason
    assert r.inlier_mask.shape == (20,) and not r.inlier_mask.any()


@pytest.mark.parametrize("method", ROBUST + ("magsac", "ransac"))
def test_robust_estimators_reject_outliers(scene, method):
    rng = np.random.default_rng(1)
    p1, p2 = scene["pts1"], scene["pts2"] + rng.normal(0.0, 0.3, scene["pts2"].shape)
    n_out = int(0.35 * len(p1))
    W, H = SIZE
    q1 = np.concatenate([p1, rng.uniform([0, 0], [W - 1, H - 1], (n_out, 2))])
    q2 = np.concatenate([p2, rng.uniform([0, 0], [W - 1, H - 1], (n_out, 2))])
    is_out = np.r_[np.zeros(len(p1), bool), np.ones(n_out, bool)]
    r = estimate_from_matches(method, q1, q2, ClassicalConfig(ransac_threshold=1.0))
    assert r.ok, r.reason
    assert np.mean(symmetric_epipolar_sq(r.F, scene["pts1"], scene["pts2"])) < 0.5
    assert np.mean(~r.inlier_mask[is_out]) > 0.9  # outliers rejected
    assert np.mean(r.inlier_mask[~is_out]) > 0.9  # inliers kept


def test_eight_point_does_not_reject_outliers(scene):
    rng = np.random.default_rng(1)
    W, H = SIZE
    n_out = int(0.35 * len(scene["pts1"]))
    q1 = np.concatenate([scene["pts1"], rng.uniform([0, 0], [W - 1, H - 1], (n_out, 2))])
    q2 = np.concatenate([scene["pts2"], rng.uniform([0, 0], [W - 1, H - 1], (n_out, 2))])
    r = estimate_from_matches("8point", q1, q2)
    assert r.ok and r.inlier_mask.all()
    assert np.mean(symmetric_epipolar_sq(r.F, scene["pts1"], scene["pts2"])) > 50.0


def test_stacked_solutions_take_the_first():
    F1 = np.array([[0.0, -0.2, 0.1], [0.3, 0.0, -1.0], [-0.1, 0.9, 0.05]])
    U, s, Vt = np.linalg.svd(F1)
    F1 = U @ np.diag([s[0], s[1], 0.0]) @ Vt
    stacked = np.concatenate([F1, 2 * F1 + 1, -F1])
    F, note = baselines._check_model(stacked)
    np.testing.assert_allclose(F, F1 / np.abs(F1).max())
    assert "first of 3" in note
    assert baselines._check_model(None)[0] is None
    assert baselines._check_model(np.zeros((3, 3)))[0] is None
    assert baselines._check_model(np.full((3, 3), np.nan))[0] is None
    assert "rank" in baselines._check_model(np.outer([1.0, 2, 3], [1.0, 0, 1]))[1]
    assert "shape" in baselines._check_model(np.zeros((2, 3)) + 1)[1]


def test_unknown_method_lists_valid_ones(scene):
    with pytest.raises(ValueError, match="sift_ransac"):
        estimate("sift_ransak", scene["img1"], scene["img2"])
    with pytest.raises(ValueError, match="unknown classical method"):
        estimate("ransac", scene["img1"], scene["img2"])  # bare names only for given matches
    with pytest.raises(ValueError, match="poselib"):
        estimate_from_matches("usac", scene["pts1"], scene["pts2"])


def test_bad_points_raise():
    p = np.zeros((10, 2))
    with pytest.raises(ValueError, match="pts1"):
        estimate_from_matches("ransac", np.zeros((10, 3)), p)
    with pytest.raises(ValueError, match="same number"):
        estimate_from_matches("ransac", p, np.zeros((9, 2)))
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="pts2.*non-finite"):
        estimate_from_matches("ransac", p, bad)


def test_config_from_dict_and_configdict():
    assert ClassicalConfig.from_dict({}) == ClassicalConfig()
    cfg = ClassicalConfig.from_dict(ml_collections.ConfigDict({"ratio": 0.7, "seed": 3}))
    assert cfg.ratio == 0.7 and cfg.seed == 3 and cfg.max_iters == 10000
    assert ClassicalConfig.from_dict({"ransac_threshold": "2.5", "max_iters": 100.0}) == ClassicalConfig(
        ransac_threshold=2.5, max_iters=100)
    assert ClassicalConfig.from_dict({"mutual": "true"}).mutual is True
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.ratio = 0.9  # type: ignore[misc]


@pytest.mark.parametrize("bad, match", [
    ({"ratoi": 0.8}, "unknown key.*ratoi"),
    ({"ratio": 1.5}, "ratio"),
    ({"max_iters": 1.5}, "max_iters"),
    ({"max_iters": 0}, "max_iters"),
    ({"confidence": 1.0}, "confidence"),
    ({"ransac_threshold": -1}, "ransac_threshold"),
    ({"mutual": "maybe"}, "mutual"),
    ({"seed": "x"}, "seed"),
])
def test_config_errors(bad, match):
    with pytest.raises(ValueError, match=match):
        ClassicalConfig.from_dict(bad)


def test_estimate_accepts_dict_config_and_rejects_typos(scene):
    r = estimate_from_matches("ransac", scene["pts1"], scene["pts2"], {"ransac_threshold": 0.5})
    assert r.ok
    with pytest.raises(ValueError, match="treshold"):
        estimate_from_matches("ransac", scene["pts1"], scene["pts2"], {"ransac_treshold": 0.5})
