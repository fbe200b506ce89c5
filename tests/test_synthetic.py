"""Tests of the synthetic stereo world (fmat_jax.data.synthetic, .textures, .render).

Fast tests render at image_scale 0.1-0.5; the native-resolution SIFT check is marked slow.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from _reference import symmetric_epipolar_sq
from conftest import load_script
from fmat_jax.data import render as R_
from fmat_jax.data import synthetic as S
from fmat_jax.data import textures as T
from fmat_jax.data.manifest import load_matches, read_manifest
from fmat_jax.data.npgeom import resize_matrix_np
from fmat_jax.data.synthetic import cameras, scenes
from fmat_jax.data.synthetic import pairs as SP

PRESET_NAMES = sorted(S.PRESETS)
# how much F varies over a set of pairs, as benchmarks/bench_synthetic.py reports it
f_variation = load_script("benchmarks/bench_synthetic.py", "bench_synthetic").f_variation
SMALL = 0.25


def _bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    m = pts.astype(np.float32)
    return cv2.remap(img.astype(np.float32), m[:, None, 0].copy(), m[:, None, 1].copy(), cv2.INTER_LINEAR)[:, 0]


@pytest.fixture(scope="module")
def pairs() -> dict[str, dict]:
    """One small pair per preset (with depth maps), rendered once."""
    return {
        name: S.render_pair(name, 7, 3, image_scale=SMALL, max_points=500, num_queries=1000, return_depth=True)
        for name in PRESET_NAMES
    }


class TestRenderPair:
    def test_deterministic(self):
        a = S.render_pair("tum_indoor", 11, 5, image_scale=0.2, max_points=200, num_queries=300)
        b = S.render_pair("tum_indoor", 11, 5, image_scale=0.2, max_points=200, num_queries=300)
        c = S.render_pair("tum_indoor", 11, 6, image_scale=0.2, max_points=200, num_queries=300)
        for k, v in a.items():
            if isinstance(v, np.ndarray):
                assert v.dtype == b[k].dtype and np.array_equal(v, b[k]), k
            else:
                assert v == b[k], k
        assert not np.array_equal(a["image1"], c["image1"])
        assert not np.allclose(a["F"], c["F"])

    @pytest.mark.parametrize("name", PRESET_NAMES)
    def test_shapes_and_dtypes(self, pairs, name):
        p = pairs[name]
        pre = S.PRESETS[name]
        W, H = round(pre.width * SMALL), round(pre.height * SMALL)
        assert p["size"] == (W, H)
        for k in ("image1", "image2"):
            assert p[k].shape == (H, W) and p[k].dtype == np.uint8
            assert p[k].std() > 5, f"{k} has almost no texture"
        for k, shape in (("K1", (3, 3)), ("K2", (3, 3)), ("R", (3, 3)), ("t", (3,)), ("F", (3, 3))):
            assert p[k].shape == shape and p[k].dtype == np.float64, k
        assert np.isclose(np.abs(p["F"]).max(), 1.0)
        np.testing.assert_allclose(p["R"] @ p["R"].T, np.eye(3), atol=1e-12)
        n = len(p["points1"])
        assert n == 500  # the overlap is large in every preset
        assert p["points1"].shape == p["points2"].shape == (n, 2) and p["depth1"].shape == (n,)
        assert p["query1"].shape == p["query2"].shape == (1000, 2)
        assert p["query_visible"].shape == (1000,) and p["query_visible"].dtype == bool
        for k in ("points1", "points2"):
            x = p[k]
            assert np.all((x >= 0).all(1) & (x[:, 0] <= W - 1) & (x[:, 1] <= H - 1)), k
        assert np.all(np.isfinite(p["depth_map1"])), "a pixel of image 1 sees no surface"
        assert np.all(p["depth1"] > 0)

    @pytest.mark.parametrize("name", PRESET_NAMES)
    def test_gt_correspondences_are_exact(self, pairs, name):
        p = pairs[name]
        sed = symmetric_epipolar_sq(p["F"], p["points1"], p["points2"])
        assert sed.max() < 1e-6, sed.max()
        # points2 = projection of the depth1-backprojected points1
        X1 = p["depth1"][:, None] * (np.c_[p["points1"], np.ones(len(p["points1"]))] @ np.linalg.inv(p["K1"]).T)
        x2 = (X1 @ p["R"].T + p["t"]) @ p["K2"].T
        np.testing.assert_allclose(x2[:, :2] / x2[:, 2:], p["points2"], atol=1e-8)
        # the dense z-buffer agrees with the exact depth at the nearest pixel centre (away from edges)
        ij = np.rint(p["points1"]).astype(int)
        zmap = p["depth_map1"][ij[:, 1], ij[:, 0]]
        assert np.median(np.abs(zmap / p["depth1"] - 1)) < 0.01
        # visible queries are exact correspondences too
        v = p["query_visible"]
        assert symmetric_epipolar_sq(p["F"], p["query1"][v], p["query2"][v]).max() < 1e-6

    @pytest.mark.parametrize("name", PRESET_NAMES)
    def test_images_agree_with_gt(self, pairs, name):
        """Intensities at GT correspondences correlate (photometric changes are image-space only)."""
        p = pairs[name]
        a = _bilinear(cv2.GaussianBlur(p["image1"], (0, 0), 1.0), p["points1"])
        b = _bilinear(cv2.GaussianBlur(p["image2"], (0, 0), 1.0), p["points2"])
        corr = np.corrcoef(a, b)[0, 1]
        shuffled = np.corrcoef(a, np.random.default_rng(0).permutation(b))[0, 1]
        assert corr > 0.8, corr
        assert abs(shuffled) < 0.3
        # sub-pixel: shifting the GT points of image 2 by half a pixel only lowers the correlation
        g2 = cv2.GaussianBlur(p["image2"], (0, 0), 1.0)
        for d in ((0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5), (0.5, 0.5), (-0.5, -0.5)):
            shifted = np.corrcoef(a, _bilinear(g2, p["points2"] + np.array(d)))[0, 1]
            assert shifted < corr, (d, shifted, corr)

    @pytest.mark.parametrize("name", PRESET_NAMES)
    def test_query_visibility_matches_zbuffer(self, pairs, name):
        """Exact ray-cast visibility agrees with the rendered z-buffer of image 2."""
        p = pairs[name]
        W, H = p["size"]
        q1, q2, vis = p["query1"], p["query2"], p["query_visible"]
        inb = (q2[:, 0] >= 0) & (q2[:, 0] <= W - 1) & (q2[:, 1] >= 0) & (q2[:, 1] <= H - 1)
        assert vis.sum() > 0.3 * len(vis)
        assert not np.any(vis & ~inb)  # visible => in bounds of image 2
        # depth of each in-bounds query in camera 2, triangulated from (query1, query2)
        z2 = _depth_in_camera2(p, q1[inb], q2[inb])
        assert np.all(z2 > 0)
        ij = np.rint(q2[inb]).astype(int)
        rel = p["depth_map2"][ij[:, 1], ij[:, 0]] / z2 - 1.0
        v = vis[inb]
        # visible: the z-buffer sees the same surface at the nearest pixel centre (except at edges)
        assert np.mean(np.abs(rel[v]) < 0.05) > 0.9
        # occluded: the z-buffer holds something clearly closer
        if (~v).sum() >= 10:
            assert np.mean(rel[~v] < -0.01) > 0.8

    def test_occluder_hides_point(self):
        """Constructed scene: a wall at z = 10 and a small box at z = 5; camera 2 one metre to the
        right. The wall point behind the box as seen from camera 2 is not visible; a wall point
        beside it and a point on the box's front face are."""
        rng = np.random.default_rng(0)
        sc = scenes.Scene()
        sc.add(rng, (-50, -50, 10.0), (1, 0, 0), (0, 1, 0), (100, 100), (0, 0, -1), closed=False,
               tex_size_m=(1, 2), num_textures=1, backdrop=True)
        sc.add_box(rng, (0.5, 0.0, 5.0), (0.4, 0.4, 0.4), 0.0, tex_size_m=(1, 2), num_textures=1)
        q1 = sc.arrays()
        K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
        R = np.eye(3)
        t = np.array([-1.0, 0.0, 0.0])  # camera 2 centre at (1, 0, 0)
        q2 = scenes.transform_quads(q1, R, t)
        # (0, 0, 10): the segment from camera 2 to it passes the box centre (0.5, 0, 5)
        X = np.array([[0.0, 0.0, 10.0], [-3.0, 0.0, 10.0], [0.5, 0.0, 4.8]])
        x = X @ K.T
        pts1 = x[:, :2] / x[:, 2:]
        z1, pts2, z2, vis = SP.transfer(q1, q2, K, K, R, t, pts1, (100, 100), (None, None))
        np.testing.assert_allclose(z1, X[:, 2], rtol=1e-12)
        np.testing.assert_allclose(z2, X[:, 2], rtol=1e-12)
        x2 = (X + t) @ K.T
        np.testing.assert_allclose(pts2, x2[:, :2] / x2[:, 2:], atol=1e-9)
        assert vis.tolist() == [False, True, True]

    def test_backdrop_is_behind_everything(self):
        """The renderer fills only empty pixels with the backdrop; that is exact only if every other
        quad lies in front of it (the exact ray cast does not rely on this)."""
        pre = S.PRESETS["kitti_odometry"]
        for i in range(30):
            q = scenes.street_scene(pre, np.random.default_rng(i), 10)[0].arrays()
            corners = np.concatenate([q["O"], q["O"] + q["ext"][:, :1] * q["U"],
                                      q["O"] + q["ext"][:, 1:] * q["V"],
                                      q["O"] + q["ext"][:, :1] * q["U"] + q["ext"][:, 1:] * q["V"]])
            back = np.repeat(q["backdrop"][None], 4, 0).ravel()
            assert back.sum() == 4
            assert corners[~back, 2].max() < corners[back, 2].min() - 0.5

    def test_kitti_stereo_f_varies_across_drives_only(self):
        pre = S.PRESETS["kitti_stereo"]
        within = [S.pair_geometry(pre, 0, i)["F"] for i in range(pre.pairs_per_drive)]
        assert all(np.array_equal(within[0], F) for F in within)  # one calibration per drive
        across = f_variation([S.pair_geometry(pre, 0, d * pre.pairs_per_drive)["F"] for d in range(20)], pre.size)
        # not one constant matrix, but only a few pixels of epipolar disagreement between drives
        assert 0.5 < across["gap_px_mean"] < 10.0, across
        g = S.pair_geometry(pre, 0, 0)
        np.testing.assert_allclose(g["R"], np.eye(3), atol=np.deg2rad(0.31))
        assert abs(g["t"][0] + 0.54) < 0.54 * 0.021 and np.abs(g["t"][1:]).max() < 0.01
        assert abs(g["K1"][0, 0] / 721.5 - 1) <= 0.0101 and np.allclose(g["K1"][1, 1], g["K1"][0, 0])

    def test_kitti_odometry_f_varies_a_lot(self):
        pre = S.PRESETS["kitti_odometry"]
        odo = f_variation([S.pair_geometry(pre, 0, i)["F"] for i in range(20)], pre.size)
        stereo = f_variation([S.pair_geometry("kitti_stereo", 0, 20 * d)["F"] for d in range(20)], pre.size)
        assert odo["gap_px_mean"] > 30.0 and odo["gap_px_mean"] > 10 * stereo["gap_px_mean"], (odo, stereo)
        g = S.pair_geometry(pre, 0, 0)
        C2 = -g["R"].T @ g["t"]
        assert 0.3 <= np.linalg.norm(C2) <= 2.1 and C2[2] > 0.29 and np.allclose(g["K1"], g["K2"])

    def test_render_pair_matches_pair_geometry_and_geometry_module(self):
        geometry = pytest.importorskip("fmat_jax.geometry")
        p = S.render_pair("kitti_odometry", 2, 9, image_scale=0.1, max_points=10, num_queries=10)
        g = S.pair_geometry("kitti_odometry", 2, 9, image_scale=0.1)
        for k in ("K1", "K2", "R", "t", "F"):
            np.testing.assert_array_equal(p[k], g[k])
        F = np.asarray(geometry.normalize_maxabs(geometry.fundamental_from_pose(p["K1"], p["K2"], p["R"], p["t"])))
        F = F * np.sign(np.sum(F * p["F"]))
        np.testing.assert_allclose(F, p["F"], atol=1e-5)

    def test_image_scale_maps_k_and_f(self):
        pre = S.PRESETS["tum_indoor"]
        full = S.pair_geometry(pre, 4, 1, image_scale=1.0)
        half = S.pair_geometry(pre, 4, 1, image_scale=0.5)
        Sm = resize_matrix_np(pre.size, half["size"])
        np.testing.assert_allclose(half["K1"], Sm @ full["K1"], atol=1e-12)
        F = np.linalg.inv(Sm).T @ full["F"] @ np.linalg.inv(Sm)
        np.testing.assert_allclose(F / np.abs(F).max(), half["F"], atol=1e-12)
        np.testing.assert_array_equal(full["R"], half["R"])

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="kitti_stereo"):
            S.render_pair("kitti", 0, 0)
        with pytest.raises(ValueError, match="texture_split"):
            S.render_pair("tum_indoor", 0, 0, "holdout", image_scale=0.1)
        with pytest.raises(ValueError, match="seed"):
            S.render_pair("tum_indoor", -1, 0, image_scale=0.1)
        with pytest.raises(ValueError, match="image_scale"):
            S.render_pair("tum_indoor", 0, 0, image_scale=0.0)

    def test_walkaround_cameras_fixate_one_point(self):
        """Orbit motion: camera 2 stands at ~the same distance from the point camera 1 fixates, sees
        it near its principal point (within the aiming error), after walking 3-25° about it; the
        camera changes per drive, and F varies a lot from pair to pair."""
        pre = S.PRESETS["walkaround"]
        angles = []
        for i in range(40):
            g = S.pair_geometry(pre, 3, i)
            o = cameras.orbit_draw(pre, cameras.pair_rngs(pre, 3, i)["pose"])
            d = o["distance"]
            T2 = g["R"] @ np.array([0.0, 0.0, d]) + g["t"]  # the fixated point in camera 2
            assert abs(T2[2] / d - o["radial"]) < 0.06, (T2, d, o["radial"])
            # off-axis angle of the point in camera 2: the aiming error plus the lift's parallax
            off = np.degrees(np.arctan2(np.hypot(T2[0], T2[1]), T2[2]))
            assert off <= pre.orbit_aim + np.degrees(np.arctan(pre.orbit_lift / 0.85)) + 1e-9, off
            angles.append(np.degrees(np.arccos(np.clip((np.trace(g["R"]) - 1) / 2, -1, 1))))
            np.testing.assert_array_equal(g["K1"], g["K2"])
        angles = np.array(angles)
        assert angles.min() > pre.orbit_angle[0] - pre.orbit_aim - 1e-9
        assert angles.max() < pre.orbit_angle[1] + pre.orbit_aim + 1e-9 and angles.max() > 15.0
        focals = {S.pair_geometry(pre, 3, k * pre.pairs_per_drive)["K1"][0, 0] for k in range(10)}
        assert max(focals) / min(focals) > 1.3  # a different camera per drive
        var = f_variation([S.pair_geometry(pre, 3, i)["F"] for i in range(20)], pre.size)
        assert var["gap_px_mean"] > 30.0, var

    def test_walkaround_scene_keeps_clear_of_both_cameras(self):
        """Nothing of the object scene comes closer than 0.2 d to either camera (d: distance to the
        fixated point): the z-buffers of both views, rendered small, never hold a nearer surface,
        and image 1 sees a surface at every pixel."""
        pre = S.PRESETS["walkaround"]
        for i in range(12):
            p = S.render_pair(pre, 5, i, image_scale=0.1, max_points=20, num_queries=50, return_depth=True)
            d = cameras.orbit_draw(pre, cameras.pair_rngs(pre, 5, i)["pose"])["distance"]
            assert np.all(np.isfinite(p["depth_map1"]))
            assert p["depth_map1"].min() > 0.2 * d, (i, p["depth_map1"].min(), d)
            assert np.nanmin(p["depth_map2"]) > 0.2 * d, (i, np.nanmin(p["depth_map2"]), d)

    def test_object_scene_goes_with_orbit_motion(self):
        with pytest.raises(ValueError, match="go together"):
            S.Preset(name="bad", width=64, height=48, focal=50.0, scene="object", motion="handheld")
        with pytest.raises(ValueError, match="go together"):
            S.Preset(name="bad", width=64, height=48, focal=50.0, scene="room", motion="orbit")
        with pytest.raises(ValueError, match="orbit_angle"):
            S.Preset(name="bad", width=64, height=48, focal=50.0, scene="object", motion="orbit",
                     orbit_angle=(10.0, 5.0))

    def test_describe_preset(self):
        text = S.describe_preset("kitti_stereo")
        assert "baseline = 0.54" in text and "1242" in text


def _depth_in_camera2(p: dict, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Depth in camera 2 of the 3D points on the rays of ``x1`` that project to ``x2``.

    With ``a = K2 R K1⁻¹ x̃1`` and ``b = K2 t``, ``x2 = (z1 a + b)_xy / (z1 a + b)_z``, linear in the
    depth ``z1`` of camera 1 (least squares over both coordinates)."""
    r1 = np.c_[x1, np.ones(len(x1))] @ np.linalg.inv(p["K1"]).T
    a = r1 @ (p["K2"] @ p["R"]).T
    b = p["K2"] @ p["t"]
    num = x2 * b[2] - b[:2]  # (N, 2)
    den = a[:, :2] - x2 * a[:, 2:3]
    z1 = np.sum(num * den, axis=1) / np.sum(den * den, axis=1)
    return z1 * (r1 @ p["R"][2]) + p["t"][2]


class TestFVariation:
    """benchmarks/bench_synthetic.py's spread of F over a set of pairs."""

    @staticmethod
    def _rectified(dy: float) -> np.ndarray:
        """F of a rectified pair whose rows are shifted by ``dy`` px: ``y2 = y1 + dy``."""
        return np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, -dy]])

    def test_the_same_geometry_has_no_spread(self):
        F = S.pair_geometry("kitti_odometry", 0, 3)["F"]
        v = f_variation([F, -2.5 * F, {"F": 0.1 * F}], size=(1242, 375))  # scale and sign are not geometry
        assert v["num"] == 3.0
        for k in ("mean_dist", "max_dist", "max_pairwise", "entry_std", "gap_px_mean", "gap_px_max"):
            assert v[k] < 1e-9, (k, v)

    def test_gap_is_the_pixel_shift_of_the_epipolar_lines(self):
        v = f_variation([self._rectified(0.0), self._rectified(3.0), -self._rectified(1.0)], size=(640, 480))
        np.testing.assert_allclose([v["gap_px_mean"], v["gap_px_max"]], [2.0, 3.0], rtol=1e-12)
        assert v["max_pairwise"] > 0 and "gap_px_mean" not in f_variation([self._rectified(1.0)])

    def test_bad_input(self):
        with pytest.raises(ValueError, match=r"expected F of shape \(3, 3\), got \(2, 3\)"):
            f_variation([np.ones((2, 3))])
        with pytest.raises(ValueError, match="at least one record"):
            f_variation([])


class TestTextures:
    def test_pools_are_disjoint(self):
        names = {s: {t.name for t in T.texture_pool(s)} for s in ("train", "val", "test")}
        assert not names["train"] & names["test"]
        assert not names["train"] & names["val"]
        assert not names["val"] & names["test"]
        photos = [set(T.PHOTO_SPLITS[s]) for s in ("train", "val", "test")]
        assert not (photos[0] & photos[1] or photos[0] & photos[2] or photos[1] & photos[2])

    def test_pyramid_levels(self):
        tex = T.texture_pool("val")[0]
        assert len(tex.levels) == T.NUM_LEVELS
        for lvl, img in enumerate(tex.levels):
            assert img.shape == (T.TEXTURE_SIZE >> lvl,) * 2 and img.dtype == np.float32
        assert abs(tex.levels[0].mean() - tex.levels[3].mean()) < 0.02

    def test_procedural_deterministic(self):
        a = T.procedural_texture("bricks", 5, 64)
        assert np.array_equal(a, T.procedural_texture("bricks", 5, 64))
        assert not np.array_equal(a, T.procedural_texture("bricks", 6, 64))
        with pytest.raises(ValueError, match="kind"):
            T.procedural_texture("marble", 0)


class TestRichTextures:
    """The photograph-like ``"rich"`` texture set and the ``*_rich`` presets."""

    @pytest.fixture(scope="class")
    @classmethod  # pytest 9 deprecates class-scoped fixtures as instance methods
    def photos(cls):
        return [cv2.resize(T._load_photo(n), (64, 64), interpolation=cv2.INTER_AREA) for n in T.PHOTO_SPLITS["val"]]

    @pytest.mark.parametrize("kind", T.RICH_KINDS)
    def test_valid_and_deterministic(self, kind, photos):
        a = T.rich_texture(kind, 3, photos, 64)
        assert a.shape == (64, 64) and a.dtype == np.float32
        assert a.min() >= 0.0 and a.max() <= 1.0
        assert abs(a.mean() - 0.5) < 0.03 and 0.12 < a.std() < 0.2
        assert np.array_equal(a, T.rich_texture(kind, 3, photos, 64))
        assert not np.array_equal(a, T.rich_texture(kind, 4, photos, 64))

    @pytest.mark.parametrize("kind", [k for k in T.RICH_KINDS if k != "collage"])
    def test_periodic_kinds_tile(self, kind, photos):
        """Across the wrap seam the texture changes no more than between neighbouring columns
        (rows) inside it; a texture cut from a larger one would jump there."""
        a = T.rich_texture(kind, 7, photos, 128).astype(np.float64)
        inner_x = np.mean(np.abs(np.diff(a, axis=1)))
        inner_y = np.mean(np.abs(np.diff(a, axis=0)))
        assert np.mean(np.abs(a[:, 0] - a[:, -1])) < 1.35 * inner_x
        assert np.mean(np.abs(a[0] - a[-1])) < 1.35 * inner_y
        cut = a[:, :100]  # the control: a non-periodic crop jumps at its seam
        assert np.mean(np.abs(cut[:, 0] - cut[:, -1])) > 1.35 * inner_x

    @pytest.mark.parametrize("kind", [k for k in T.RICH_KINDS if k != "collage"])
    def test_no_line_along_the_tile_border(self, kind, photos):
        """No straight line where the tile wraps (e.g. a joint drawn where a stone is cut by the
        border): after a high-pass, the border rows and columns are as bright on average as the
        others. (A first version of the cobbles, which gave each copy of a seed its own stone,
        had z = 2.7-6.7 here; the kinds now reach at most 2.05.)"""
        a = T.rich_texture(kind, 8, photos, 256).astype(np.float64)
        hp = a - T._wrap_blur(a.astype(np.float32), 3.0)
        for prof in (hp.mean(axis=0), hp.mean(axis=1)):
            z = np.abs(prof[[0, -1]] - prof.mean()) / prof.std()
            assert z.max() < 2.5, z

    def test_bad_input(self, photos):
        with pytest.raises(ValueError, match="rich texture kind"):
            T.rich_texture("marble", 0, photos)
        with pytest.raises(ValueError, match="collage.*photo"):
            T.rich_texture("collage", 0, [])
        with pytest.raises(ValueError, match="texture_set"):
            T.texture_pool("val", "fancy")
        with pytest.raises(ValueError, match="texture_set"):
            dataclasses.replace(S.PRESETS["tum_indoor"], texture_set="fancy")

    def test_rich_pool_extends_the_base_pool(self):
        base = [t.name for t in T.texture_pool("val")]
        rich = T.texture_pool("val", "rich")
        names = [t.name for t in rich]
        assert names[: len(base)] == base
        extra = names[len(base):]
        assert extra[: len(T.PHOTO_SPLITS["val"])] == [f"photo_zoom:{n}" for n in T.PHOTO_SPLITS["val"]]
        assert sorted({n.split(":")[0] for n in extra[len(T.PHOTO_SPLITS["val"]):]}) == sorted(T.RICH_KINDS)
        for t in rich[len(base):]:
            assert t.periodic == (not t.name.startswith(("collage", "photo_zoom")))
            assert len(t.levels) == T.NUM_LEVELS and t.levels[0].shape == (T.TEXTURE_SIZE,) * 2
        # the rich additions of the three splits are disjoint too (split-specific seeds and photos)
        seen = {s: {t.name for t in T.texture_pool(s, "rich")} - {t.name for t in T.texture_pool(s)}
                for s in ("val", "test")}
        assert not seen["val"] & seen["test"]

    @pytest.mark.parametrize("name", ["tum_indoor", "walkaround"])
    def test_rich_preset_keeps_the_geometry(self, name):
        rich = S.get_preset(f"{name}_rich")
        assert rich.texture_set == "rich" and S.get_preset(name).texture_set == "base"
        g0, g1 = S.pair_geometry(name, 4, 2), S.pair_geometry(rich, 4, 2)
        for k in ("K1", "K2", "R", "t", "F"):
            np.testing.assert_array_equal(g0[k], g1[k])
        a = S.render_pair(name, 4, 2, "val", image_scale=0.2, max_points=50, num_queries=50)
        b = S.render_pair(rich, 4, 2, "val", image_scale=0.2, max_points=50, num_queries=50)
        assert b["preset"] == f"{name}_rich"
        assert not np.array_equal(a["image1"], b["image1"])  # different textures on the surfaces
        assert symmetric_epipolar_sq(b["F"], b["points1"], b["points2"]).max() < 1e-6


class TestCrossPairs:
    """``Preset.cross_prob``: KITTI's ``cross`` pairs (left camera at k -> the rig's right camera at
    k + gap) in the forward-motion world, and the ``kitti_odometry_cross`` preset."""

    @staticmethod
    def _centre(g):
        return -g["R"].T @ g["t"]  # camera 2's centre in camera 1's frame

    def test_cross_pairs_are_the_base_pairs_with_the_right_camera(self):
        cross = S.get_preset("kitti_odometry_cross")
        assert cross.cross_prob == 0.5 and S.get_preset("kitti_odometry").cross_prob == 0.0
        flags = []
        for i in range(60):
            g0, g1 = S.pair_geometry("kitti_odometry", 1, i), S.pair_geometry(cross, 1, i)
            assert not g0["cross"]
            flags.append(g1["cross"])
            np.testing.assert_array_equal(g0["K1"], g1["K1"])
            if not g1["cross"]:
                for k in ("K2", "R", "t", "F"):
                    np.testing.assert_array_equal(g0[k], g1[k])
                continue
            # camera 2 moved sideways by the rig's baseline in the moved camera's own frame
            offset = g0["R"] @ (self._centre(g1) - self._centre(g0))  # in camera 2's (base) axes
            assert 0.52 < offset[0] < 0.56 and np.abs(offset[1:]).max() < 0.006
            angle = np.degrees(np.arccos(np.clip((np.trace(g1["R"] @ g0["R"].T) - 1) / 2, -1, 1)))
            assert angle <= cross.rig_rotation + 1e-9
            assert np.abs(g1["K2"] - g1["K1"]).max() > 0  # the right camera's own intrinsics
            assert np.abs(g1["K2"] - g1["K1"]).max() < 0.01 * cross.focal
        assert 18 <= sum(flags) <= 42  # about half of 60

    def test_rendered_cross_pair_is_exact(self):
        i = next(i for i in range(20) if S.pair_geometry("kitti_odometry_cross", 0, i)["cross"])
        b = S.render_pair("kitti_odometry_cross", 0, i, "val", image_scale=0.25, max_points=200, num_queries=50)
        assert len(b["points1"]) > 50
        assert symmetric_epipolar_sq(b["F"], b["points1"], b["points2"]).max() < 1e-6

    def test_kind_in_the_rendered_manifest(self, tmp_path):
        """The set's manifest names each pair's kind as KITTI's test manifest does, so
        ``scripts/by_kind.py`` splits a synthetic table the same way."""
        kinds = [S.pair_kind("kitti_odometry_cross", 2, i) for i in range(12)]
        assert set(kinds) == {"temporal", "cross"}
        assert [k == "cross" for k in kinds] == [S.pair_geometry("kitti_odometry_cross", 2, i)["cross"]
                                                 for i in range(12)]
        assert S.pair_kind("kitti_stereo", 2, 0) == "stereo" and S.pair_kind("tum_indoor", 2, 0) == "handheld"
        assert {S.pair_kind("kitti_odometry", 2, i) for i in range(12)} == {"temporal"}
        i = kinds.index("cross")
        manifest = R_.render_set("kitti_odometry_cross", i + 1, 2, tmp_path / "set", texture_split="val",
                                 image_scale=0.1, progress=False, max_points=20, num_queries=20, workers=1)
        lines = [json.loads(x) for x in manifest.read_text().splitlines()]
        assert [x["kind"] for x in lines] == kinds[: i + 1]

    def test_bad_cross_prob(self):
        base = S.PRESETS["kitti_odometry"]
        with pytest.raises(ValueError, match="cross_prob"):
            dataclasses.replace(base, cross_prob=1.5)
        with pytest.raises(ValueError, match="cross_prob.*'stereo'"):
            dataclasses.replace(S.PRESETS["kitti_stereo"], cross_prob=0.5)


class TestRenderSet:
    def test_manifest_round_trip(self, tmp_path):
        out = tmp_path / "set"
        manifest = R_.render_set("tum_indoor", 3, 4, out, texture_split="val", image_scale=0.15, progress=False,
                                 max_points=100, num_queries=200)
        assert manifest == out / "pairs.jsonl"
        lines = [json.loads(x) for x in manifest.read_text().splitlines()]
        assert len(lines) == 3 and lines[1]["index"] == 1 and lines[1]["preset"] == "tum_indoor"
        recs = read_manifest(manifest)
        assert R_.is_complete(out, preset="tum_indoor", num=3, seed=4, texture_split="val", image_scale=0.15)
        assert not R_.is_complete(out, num=4)
        assert not R_.is_complete(out, image_scale=0.3)
        with pytest.raises(ValueError, match="unknown"):
            R_.is_complete(out, scale=0.15)
        for i, rec in enumerate(recs):
            ref = S.render_pair("tum_indoor", 4, i, "val", image_scale=0.15, max_points=100, num_queries=200)
            np.testing.assert_array_equal(cv2.imread(str(rec.image1), cv2.IMREAD_UNCHANGED), ref["image1"])
            np.testing.assert_array_equal(cv2.imread(str(rec.image2), cv2.IMREAD_UNCHANGED), ref["image2"])
            np.testing.assert_array_equal(rec.F, ref["F"])
            np.testing.assert_array_equal(rec.K1, ref["K1"])
            np.testing.assert_array_equal(rec.t, ref["t"])
            assert rec.extra["drive"] == ref["drive"] and rec.extra["texture_split"] == "val"
            m = load_matches(rec)
            with np.load(rec.matches, allow_pickle=False) as z:
                assert z["points1"].dtype == np.float32
            for k in ("points1", "points2", "depth1", "query1", "query2"):
                assert m[k].dtype == np.float32
                np.testing.assert_allclose(m[k], ref[k], rtol=1e-6, atol=1e-3)
            np.testing.assert_array_equal(m["query_visible"], ref["query_visible"].astype(np.float32))

    def test_resume_after_interruption(self, tmp_path):
        out = tmp_path / "set"
        kw = dict(texture_split="train", image_scale=0.1, progress=False, max_points=50, num_queries=50)
        manifest = R_.render_set("kitti_stereo", 3, 1, out, **kw)
        text = manifest.read_text()
        before = {p.name: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
        kept = out / "matches" / "000000.npz"
        os.utime(kept, (1_000_000, 1_000_000))
        for p in (out / "images" / "000001_1.png", out / "images" / "000001_2.png", out / "matches" / "000001.npz",
                  manifest):
            p.unlink()
        assert not R_.is_complete(out, num=3)
        (out / "images" / "000002_2.png").write_bytes(b"truncated")  # a corrupt file is re-rendered
        R_.render_set("kitti_stereo", 3, 1, out, **kw)
        assert manifest.read_text() == text
        after = {p.name: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
        assert after == before
        assert kept.stat().st_mtime == 1_000_000  # pair 0 was not rendered again
        assert not list(out.rglob("*.tmp"))
        # a complete set is reused as it is
        R_.render_set("kitti_stereo", 3, 1, out, **kw)
        assert kept.stat().st_mtime == 1_000_000

    def test_workers_give_the_same_files(self, tmp_path):
        kw = dict(texture_split="test", image_scale=0.1, progress=False, max_points=30, num_queries=30)
        serial = R_.render_set("tum_indoor", 3, 8, tmp_path / "a", **kw)
        parallel = R_.render_set("tum_indoor", 3, 8, tmp_path / "b", workers=2, **kw)
        assert serial.read_text() == parallel.read_text()
        for sub in ("images", "matches"):
            for f in sorted((tmp_path / "a" / sub).iterdir()):
                assert f.read_bytes() == (tmp_path / "b" / sub / f.name).read_bytes(), f.name

    def test_render_splits(self, tmp_path):
        out = R_.render_splits("kitti_odometry", 2, tmp_path, sizes=(2, 0, 1), image_scale=0.1, progress=False)
        assert set(out) == {"train", "test"}
        assert out["train"] == tmp_path / "kitti_odometry_s2_x0.1" / "train" / "pairs.jsonl"
        tr, te = read_manifest(out["train"]), read_manifest(out["test"])
        assert len(tr) == 2 and len(te) == 1
        assert tr[0].extra["seed"] != te[0].extra["seed"]
        assert tr[0].extra["texture_split"] == "train" and te[0].extra["texture_split"] == "test"
        assert not np.allclose(tr[0].F, te[0].F)
        mtime = out["train"].stat().st_mtime_ns
        R_.render_splits("kitti_odometry", 2, tmp_path, sizes=(2, 0, 1), image_scale=0.1, progress=False)
        assert out["train"].stat().st_mtime_ns == mtime

    def test_cli(self, tmp_path):
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        cmd = [sys.executable, "-m", "fmat_jax.data.render", "--preset", "tum_indoor", "--num", "1", "--seed", "3",
               "--out", str(tmp_path / "cli"), "--scale", "0.1", "--no-progress", "--max-points", "20",
               "--num-queries", "20"]
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
        assert res.returncode == 0, res.stderr
        assert len(read_manifest(tmp_path / "cli" / "pairs.jsonl")) == 1
        bad = subprocess.run(cmd[:4] + ["nope"] + cmd[5:], capture_output=True, text=True, env=env, timeout=120)
        assert bad.returncode == 2 and "invalid choice" in bad.stderr and "kitti_stereo" in bad.stderr


def _sift_check(pair: dict) -> tuple[int, float]:
    """SIFT + ratio test 0.8 + RANSAC: (number of matches, NSGD of the estimate against F_gt)."""
    metrics = pytest.importorskip("fmat_jax.metrics")
    import jax

    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(pair["image1"], None)
    k2, d2 = sift.detectAndCompute(pair["image2"], None)
    knn = cv2.BFMatcher().knnMatch(d1, d2, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    p1 = np.float64([k1[g.queryIdx].pt for g in good])
    p2 = np.float64([k2[g.trainIdx].pt for g in good])
    if len(good) < 8:
        return len(good), 1.0
    F, _ = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, 1.0, 0.999, 10000)
    if F is None:
        return len(good), 1.0
    size = np.array(pair["size"], np.float64)
    nsgd = float(metrics.nsgd(pair["F"], F[:3], size, size, jax.random.PRNGKey(0)))
    return len(good), nsgd


def test_sift_recovers_f_small():
    """A sceptic's check: an off-the-shelf pipeline finds many matches and recovers F_gt."""
    res = [_sift_check(S.render_pair("kitti_odometry", 5, i, "test", image_scale=0.5, max_points=10,
                                     num_queries=10)) for i in (0, 1)]
    assert all(n > 100 for n, _ in res), res
    assert np.median([e for _, e in res]) < 0.05, res


@pytest.mark.slow
@pytest.mark.parametrize("name", ["kitti_stereo", "kitti_odometry"])
def test_sift_recovers_f_native(name):
    """Native resolution, street presets: many matches everywhere, F recovered well."""
    res = [_sift_check(S.render_pair(name, 5, i, "test", max_points=10, num_queries=10)) for i in range(6)]
    print(name, res)
    assert all(n > 100 for n, _ in res), res
    assert np.median([e for _, e in res]) < 0.02, res


@pytest.mark.slow
def test_sift_on_tum_indoor_is_hard_but_possible():
    """The indoor preset is meant to be hard (weak texture, motion blur, large rotations): on 20
    pairs SIFT+RANSAC measured recall@0.05 = 0.5 and a median of ~170 matches (FM-Bench's real TUM
    is of the same order for SIFT+RANSAC). Guard the range, not a value."""
    res = [_sift_check(S.render_pair("tum_indoor", 5, i, "test", max_points=10, num_queries=10)) for i in range(12)]
    print("tum_indoor", res)
    n = np.array([r[0] for r in res])
    e = np.array([r[1] for r in res])
    assert np.median(n) > 50, res
    assert 0.25 <= np.mean(e < 0.05) <= 0.95, res


def test_a_scene_with_a_crack_is_drawn_again(monkeypatch):
    """tum_indoor seed 10 (the train split of data.seed = 1), pair 520: the first scene draw has a
    crack between two quads that one pixel of camera 1 sees through. render_pair draws that
    scene again from a derived stream (deterministically) instead of failing the whole set."""
    seed, index = R_.split_seed(1, "train"), 520
    p = S.get_preset("tum_indoor")
    geo = S.pair_geometry(p, seed, index, 1.0)
    pool = T.texture_pool("train")
    with pytest.raises(S.SceneNotClosedError, match="draw 0: 1 pixels of image 1 see no surface"):
        SP.render_scene(p, seed, index, geo, pool, 0, 50, 10)
    a = S.render_pair("tum_indoor", seed, index, "train", max_points=50, num_queries=10, return_depth=True)
    b = S.render_pair("tum_indoor", seed, index, "train", max_points=50, num_queries=10)
    assert np.isfinite(a["depth_map1"]).all() and len(a["points1"]) == 50
    assert np.array_equal(a["image1"], b["image1"]) and np.array_equal(a["points2"], b["points2"])
    # the pose (and so F) is the pair's own; only the scene was drawn again
    np.testing.assert_array_equal(a["F"], geo["F"])
    # with no redraw allowed the error names the pair
    monkeypatch.setattr(SP, "SCENE_ATTEMPTS", 1)
    with pytest.raises(S.SceneNotClosedError,
                       match=r"tum_indoor seed 10 index 520 is not closed in any of its 1 scene draws"):
        S.render_pair("tum_indoor", seed, index, "train", max_points=50, num_queries=10)


def test_first_scene_draw_is_unchanged():
    """Sets rendered before redraws existed stay byte-identical (the paper's tables were trained
    and evaluated on them): pinned values of tum_indoor's first test pair at data.seed = 0."""
    r = S.render_pair("tum_indoor", R_.split_seed(0, "test"), 0, "test", max_points=50, num_queries=10)
    assert int(r["image1"].astype(np.int64).sum()) == 10869096
    assert int(r["image2"].astype(np.int64).sum()) == 14004847
    np.testing.assert_allclose(r["points1"][0], [129.18680724, 439.48074161], rtol=0, atol=1e-7)
