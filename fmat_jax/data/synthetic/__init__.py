"""Synthetic stereo world: textured piecewise-planar scenes seen by two cameras, with exact GT.

``render_pair(preset, seed, index)`` builds a scene of planar quads (road, building blocks, cars
and objects, a far backdrop; or a room with furniture and posters), renders it from two cameras by
per-pixel ray–plane intersection with a z-buffer, samples textures (scikit-image photos and
procedural patterns, :mod:`fmat_jax.data.textures`) with trilinear mip-mapping through
``cv2.remap``, adds image-space photometric effects (exposure/gamma change between the views,
vignetting, blur, motion blur, sensor noise: none of them moves a point) and returns the pair with
its exact geometry:

* ``F = K2⁻ᵀ [t]ₓ R K1⁻¹`` (Hartley & Zisserman eq. 9.2 with ``X_cam2 = R X_cam1 + t``),
  divided by its max-abs entry;
* ``points1``/``points2``: GT correspondences visible in both views. Visibility is decided by
  exact float64 ray casting against the same quads the renderer draws (a z-buffer of infinite
  resolution): a point of image 1 is lifted to its 3D surface point, projected into camera 2, and
  kept when it falls inside image 2 and no surface along camera 2's ray lies closer than its depth
  (relative tolerance ``VISIBILITY_RTOL``);
* ``query1``/``query2``/``query_visible``: ``Q`` points drawn uniformly in image 1, their
  projection in image 2 (also when they are occluded there) and the visibility flag.

Coordinates follow ``docs/ARCHITECTURE.md``: pixel centres at integers (OpenCV), points ``(x, y)``,
``x2ᵀ F x1 = 0``. Camera 1 is the world frame; the scene is built in camera 1's frame (``y`` down,
``z`` forward). Every pixel of image 1 sees a surface (the scene is closed by a far backdrop or
by the room's walls), which ``render_pair`` asserts.

Everything is deterministic from ``(preset.name, seed, index)``: the per-pair generators (pose,
scene, photometric effects, point sampling) are children spawned from
``SeedSequence([crc32(name), seed, 1, index])`` and the per-drive calibration generator uses
``[crc32(name), seed, 0, drive]`` with ``drive = index // pairs_per_drive``; the same call gives
bit-identical output on the same machine (NumPy and OpenCV kernels may round differently on
another CPU). ``image_scale`` renders the same scene and pose at a smaller size (``K`` mapped
with the resize convention), so only the pixel grid changes.

The geometry here is plain float64 NumPy (the GT residuals must be ~1e-12, below what float32 JAX
would give); it follows the contract of :mod:`fmat_jax.geometry` (``fundamental_from_pose``,
``resize_matrix``) and ``tests/test_synthetic.py`` checks that the two agree.

The package's modules: :mod:`.presets` (the settings), :mod:`.cameras` (calibration, motion,
random streams, :func:`pair_geometry`), :mod:`.scenes` (quads and the scene builders),
:mod:`.raster` (exact ray casting and the dense renderer), :mod:`.photometric` (image-space
effects) and :mod:`.pairs` (:func:`render_pair`: one pair with its exact GT).
"""

from fmat_jax.data.synthetic.cameras import pair_geometry, pair_kind
from fmat_jax.data.synthetic.pairs import (
    BEHIND_CAMERA,
    SCENE_ATTEMPTS,
    VISIBILITY_RTOL,
    SceneNotClosedError,
    render_pair,
)
from fmat_jax.data.synthetic.presets import PRESETS, Preset, describe_preset, get_preset

__all__ = [
    "Preset",
    "PRESETS",
    "VISIBILITY_RTOL",
    "BEHIND_CAMERA",
    "SCENE_ATTEMPTS",
    "SceneNotClosedError",
    "get_preset",
    "render_pair",
    "pair_geometry",
    "pair_kind",
    "describe_preset",
]
