"""One synthetic pair: a scene draw rendered from both cameras, the photometric effects, and the
exact GT correspondences and dense queries (visibility by exact float64 ray casting; a scene
with a crack is drawn again)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from fmat_jax.data import textures as _textures
from fmat_jax.data.synthetic.cameras import check_ids, orbit_draw, pair_geometry, pair_rngs, seed_sequence, unit_vector
from fmat_jax.data.synthetic.photometric import photometric_effects
from fmat_jax.data.synthetic.presets import Preset, get_preset
from fmat_jax.data.synthetic.raster import NEAR, raycast, render_view
from fmat_jax.data.synthetic.scenes import object_scene, room_scene, street_scene, transform_quads

__all__ = ["VISIBILITY_RTOL", "BEHIND_CAMERA", "SCENE_ATTEMPTS", "SceneNotClosedError", "render_pair", "render_scene",
           "transfer"]

#: relative depth tolerance of the occlusion test (a surface closer than ``z2 * (1 - rtol)`` hides
#: the point)
VISIBILITY_RTOL = 1e-6
#: sentinel written to ``query2`` for query points behind camera 2 (they are never visible)
BEHIND_CAMERA = -1.0e4


def _project(K: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and depths (N,) of camera-frame points X (N, 3)."""
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (X @ K.T)[:, :2] / z[:, None]
    return x, z


class SceneNotClosedError(RuntimeError):
    """A ray of camera 1 found no surface: a crack between two quads of a drawn scene (floating
    point at a seam), or a scene with a gap. :func:`render_pair` then draws the scene again."""


# scene draws of one pair before render_pair gives up (a crack is rare: the seed-0 sets of the paper's
# tables have none; tum_indoor seed 1 has one, at index 520 of its train split)
SCENE_ATTEMPTS = 4


def transfer(
    q1: Mapping[str, np.ndarray],
    q2: Mapping[str, np.ndarray],
    K1: np.ndarray,
    K2: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    pts1: np.ndarray,
    size2: tuple[int, int],
    on_screen: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lifts ``pts1`` (N, 2, inside image 1) to the scene, projects into camera 2. Returns
    depth1 (N,), pts2 (N, 2), depth2 (N,), visible (N,) bool (in bounds of image 2 and not
    occluded). ``on_screen``: the quads that can be hit through each image."""
    z1 = raycast(q1, K1, pts1, on_screen[0])
    if not np.all(np.isfinite(z1)):
        raise SceneNotClosedError("a ray of camera 1 hit no surface")
    X1 = z1[:, None] * (np.concatenate([pts1, np.ones((len(pts1), 1))], axis=1) @ np.linalg.inv(K1).T)
    X2 = X1 @ R.T + t
    pts2, z2 = _project(K2, X2)
    front = z2 > NEAR
    W2, H2 = size2
    inb = front & (pts2[:, 0] >= 0) & (pts2[:, 0] <= W2 - 1) & (pts2[:, 1] >= 0) & (pts2[:, 1] <= H2 - 1)
    vis = np.zeros(len(pts1), bool)
    if inb.any():
        zhit = raycast(q2, K2, pts2[inb], on_screen[1])
        vis[inb] = zhit >= z2[inb] * (1.0 - VISIBILITY_RTOL)
    pts2 = np.where(front[:, None], pts2, BEHIND_CAMERA)
    return z1, pts2, z2, vis


def render_scene(p: Preset, seed: int, index: int, geo: Mapping[str, Any], pool: Any, attempt: int,
                 max_points: int, num_queries: int) -> dict[str, Any]:
    """One scene draw of pair ``index`` rendered from both cameras, with its GT correspondences
    and queries (the body of :func:`render_pair`). Draw 0 uses the pair's own scene stream; a
    later draw (``attempt`` > 0) a stream derived from it. Raises :class:`SceneNotClosedError` when
    a ray of camera 1 finds no surface."""
    size = geo["size"]
    K1, K2, R, t = geo["K1"], geo["K2"], geo["R"], geo["t"]
    rngs = pair_rngs(p, seed, index)
    # draw 0 is the pair's scene stream (every set rendered before redraws existed is unchanged)
    srng = (rngs["scene"] if attempt == 0
            else np.random.default_rng(seed_sequence(p.seed_name or p.name, seed, 2, index, attempt)))
    if p.scene == "street":
        scene, world_to_cam1 = street_scene(p, srng, len(pool))
    elif p.scene == "object":
        # the scene is built around the point the orbit fixates: repeat the pose's first draws
        orbit = orbit_draw(p, rngs["pose"])  # pair_geometry drew from its own copy of this stream
        scene, world_to_cam1 = object_scene(p, srng, len(pool), orbit)
    else:
        scene, world_to_cam1 = room_scene(p, srng, len(pool))
    light = unit_vector(srng)
    light[1] = -abs(light[1]) - 0.3  # from above (y is down)
    light /= np.linalg.norm(light)
    ambient = float(srng.uniform(0.35, 0.6))
    qw = scene.arrays()
    q1 = transform_quads(qw, world_to_cam1, np.zeros(3))
    q2 = transform_quads(q1, R, t)
    light1 = world_to_cam1 @ light

    if len(qw["O"]) > np.iinfo(np.int16).max:
        raise ValueError(f"synthetic scene has {len(qw['O'])} quads; the renderer supports at most 32767")
    img1, zbuf1, vis1 = render_view(q1, K1, size, pool, light1, ambient)
    if not np.all(np.isfinite(zbuf1)):
        raise SceneNotClosedError(f"draw {attempt}: {int((~np.isfinite(zbuf1)).sum())} pixels of image 1 "
                                  "see no surface")
    img2, zbuf2, vis2 = render_view(q2, K2, size, pool, R @ light1, ambient)
    scale = size[0] / p.width
    image1 = photometric_effects(img1, p, rngs["photo"], scale)
    image2 = photometric_effects(img2, p, rngs["photo"], scale)

    prng = rngs["points"]
    Wd, Ht = size
    span = np.array([Wd - 1, Ht - 1], np.float64)
    pts1, dep1, pts2 = [], [], []
    count = 0
    for _ in range(8):  # rounds of candidates until max_points are visible
        cand = prng.random((max_points + max_points // 2 + 64, 2)) * span
        z1, c2, _, vis = transfer(q1, q2, K1, K2, R, t, cand, size, (vis1, vis2))
        pts1.append(cand[vis])
        pts2.append(c2[vis])
        dep1.append(z1[vis])
        count += int(vis.sum())
        if count >= max_points:
            break
    points1 = np.concatenate(pts1)[:max_points]
    points2 = np.concatenate(pts2)[:max_points]
    depth1 = np.concatenate(dep1)[:max_points]
    query1 = prng.random((num_queries, 2)) * span
    _, query2, _, query_visible = transfer(q1, q2, K1, K2, R, t, query1, size, (vis1, vis2))

    return {"image1": image1, "image2": image2, "points1": points1, "points2": points2, "depth1": depth1,
            "query1": query1, "query2": query2, "query_visible": query_visible, "zbuf1": zbuf1, "zbuf2": zbuf2}


def render_pair(
    preset: str | Preset,
    seed: int,
    index: int,
    texture_split: str = "train",
    *,
    image_scale: float = 1.0,
    max_points: int = 1000,
    num_queries: int = 2000,
    return_depth: bool = False,
) -> dict[str, Any]:
    """Renders pair ``index`` of the synthetic set ``(preset, seed)``.

    Args:
      preset: a name of ``PRESETS`` (``"kitti_stereo"``, ``"kitti_odometry"``, ``"tum_indoor"``,
        ``"walkaround"``)
        or a :class:`Preset`.
      seed: set seed (non-negative int); with ``index`` it fixes every random draw.
      index: pair index (non-negative int); drives group ``preset.pairs_per_drive`` indices.
      texture_split: ``"train"``, ``"val"`` or ``"test"`` (disjoint texture pools).
      image_scale: render at ``round(scale * (W, H))`` (same scene and pose; ``K`` mapped by the
        resize convention of docs/ARCHITECTURE.md).
      max_points: at most this many GT correspondences (fewer only if the overlap is tiny).
      num_queries: number ``Q`` of dense query points.
      return_depth: also return the rendered z-buffers ``depth_map1``, ``depth_map2`` (H, W)
        float32 (depth along each camera's optical axis at pixel centres; ``inf`` where image 2
        sees nothing).

    Returns:
      dict with ``image1``, ``image2`` (H, W) uint8; ``K1``, ``K2``, ``R`` (3, 3) and ``t`` (3,)
      float64 with ``X_cam2 = R X_cam1 + t``; ``F`` (3, 3) float64, max-abs normalized;
      ``points1``, ``points2`` (N, 2) float64 GT correspondences visible in both views (random
      order); ``depth1`` (N,) their depth (``z`` in camera 1's frame); ``query1``, ``query2`` (Q, 2) float64 and
      ``query_visible`` (Q,) bool (``query2`` is ``BEHIND_CAMERA`` where the point is behind
      camera 2); and ``size`` (W, H), ``drive``, ``preset``, ``seed``, ``index``,
      ``texture_split``, ``image_scale``.

    Raises:
      SceneNotClosedError: when each of ``SCENE_ATTEMPTS`` scene draws has a crack that camera 1
        sees through (a draw with one is drawn again, deterministically, with the same pose).
    """
    p = get_preset(preset)
    check_ids(seed, index)
    if max_points < 1 or num_queries < 1:
        raise ValueError(f"render_pair: max_points and num_queries must be >= 1, got {max_points}, {num_queries}")
    pool = _textures.texture_pool(texture_split, p.texture_set)
    geo = pair_geometry(p, seed, index, image_scale)
    size = geo["size"]
    K1, K2, R, t = geo["K1"], geo["K2"], geo["R"], geo["t"]
    draws = []
    for attempt in range(SCENE_ATTEMPTS):
        try:
            r = render_scene(p, seed, index, geo, pool, attempt, max_points, num_queries)
            break
        except SceneNotClosedError as e:
            draws.append(str(e))
    else:
        raise SceneNotClosedError(
            f"synthetic scene of {p.name} seed {seed} index {index} is not closed in any of its "
            f"{SCENE_ATTEMPTS} scene draws ({'; '.join(draws)})"
        )
    out = {
        "image1": r["image1"],
        "image2": r["image2"],
        "K1": K1,
        "K2": K2,
        "R": R,
        "t": t,
        "F": geo["F"],
        "points1": r["points1"],
        "points2": r["points2"],
        "depth1": r["depth1"],
        "query1": r["query1"],
        "query2": r["query2"],
        "query_visible": r["query_visible"],
        "size": size,
        "drive": geo["drive"],
        "preset": p.name,
        "seed": int(seed),
        "index": int(index),
        "texture_split": texture_split,
        "image_scale": float(image_scale),
    }
    if return_depth:
        out["depth_map1"] = r["zbuf1"]
        out["depth_map2"] = r["zbuf2"]
    return out
