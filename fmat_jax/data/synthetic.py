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
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import cv2
import numpy as np

from fmat_jax.data import textures as _textures
from fmat_jax.data.npgeom import fundamental_from_pose_np, resize_matrix_np, skew_np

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
    "describe_preset",
    "f_variation",
]

#: relative depth tolerance of the occlusion test (a surface closer than ``z2 * (1 - rtol)`` hides
#: the point)
VISIBILITY_RTOL = 1e-6
#: near clipping depth (m) of both cameras
_NEAR = 1e-2
#: sentinel written to ``query2`` for query points behind camera 2 (they are never visible)
BEHIND_CAMERA = -1.0e4


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Preset:
    """Parameters of one synthetic setting. Lengths in metres, angles in degrees, pixel values at
    the native size ``(width, height)`` (scaled by ``image_scale`` when rendering smaller).

    Ranges are ``(low, high)`` of uniform draws. Calibration jitter is drawn once per drive
    (``pairs_per_drive`` consecutive indices), motion and scene once per pair.
    """

    name: str
    width: int
    height: int
    focal: float
    scene: str  # "street" | "room" | "object"
    motion: str  # "stereo" | "forward" | "handheld" | "orbit"
    principal_offset: tuple[float, float] = (0.0, 0.0)  # principal point minus image centre (px)
    pairs_per_drive: int = 20
    focal_jitter: float = 0.01  # relative, per drive
    pp_jitter: float = 3.0  # px, per drive
    # stereo rig (motion == "stereo"): camera 2 centre at (baseline, ~0, ~0) in camera 1's frame
    baseline: float = 0.54
    baseline_jitter: float = 0.02  # relative, per drive
    rig_rotation: float = 0.3  # max rotation angle of camera 2, per drive
    k2_focal_jitter: float = 0.002  # extra relative jitter of K2 against K1 (stereo only)
    k2_pp_jitter: float = 1.0  # extra px jitter of K2's principal point (stereo only)
    # forward motion (motion == "forward"), per pair
    forward_range: tuple[float, float] = (0.3, 2.0)
    yaw: float = 3.0
    pitch: float = 1.0
    roll: float = 1.0
    # hand-held motion (motion == "handheld"), per pair
    translation_range: tuple[float, float] = (0.05, 0.30)
    rotation: float = 8.0  # max |angle| about each camera axis
    # orbit motion (motion == "orbit", scene == "object"), per pair: camera 1 fixates a point of an
    # object; camera 2 stands on an arc about that point (a photographer walking around it) and
    # fixates it again, up to an aiming error. The scene is built around the fixated point.
    orbit_distance: tuple[float, float] = (2.0, 10.0)  # camera 1 to the fixated point (m)
    orbit_angle: tuple[float, float] = (3.0, 25.0)  # |angle| walked about the point (deg)
    orbit_axis_tilt: float = 10.0  # max tilt of the walk's axis from the vertical (deg)
    orbit_radial: float = 0.15  # max relative change of the distance to the point
    orbit_lift: float = 0.05  # max height change of camera 2, relative to the distance
    orbit_aim: float = 3.0  # max aiming error of camera 2 (deg)
    orbit_pitch: tuple[float, float] = (0.0, 25.0)  # camera 1 looks down by this much (deg)
    orbit_roll: float = 3.0  # max |roll| of camera 1 (deg)
    # scene
    num_boxes: tuple[int, int] = (3, 8)
    box_distance: tuple[float, float] = (5.0, 40.0)
    weak_texture_prob: float = 0.0  # probability that a large surface has low contrast
    camera_tilt: tuple[float, float] = (1.5, 1.0)  # max pitch / roll of camera 1 against the scene
    # photometric (image space: none of these moves a point)
    noise_sigma: tuple[float, float] = (0.5, 2.0)  # Gaussian sensor noise, DN of 255
    blur_sigma: tuple[float, float] = (0.3, 0.8)  # Gaussian blur, px
    gain_range: tuple[float, float] = (0.8, 1.25)  # exposure gain per view
    gamma_range: tuple[float, float] = (0.85, 1.15)  # gamma per view
    vignetting_prob: float = 0.5
    vignetting_strength: tuple[float, float] = (0.05, 0.3)  # fall-off at the corners
    motion_blur_prob: float = 0.0
    motion_blur_px: tuple[float, float] = (1.0, 6.0)  # length of the linear blur kernel
    # texture pool: "base", or "rich" (adds photograph-like textures; fmat_jax.data.textures)
    texture_set: str = "base"
    # name that seeds the random streams (calibration, pose, scene); "" = ``name``. A variant that
    # keeps its base's name here sees the same cameras and poses as its base.
    seed_name: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        if self.scene not in ("street", "room", "object"):
            raise ValueError(
                f"Preset {self.name!r}: scene must be 'street', 'room' or 'object', got {self.scene!r}"
            )
        if self.motion not in ("stereo", "forward", "handheld", "orbit"):
            raise ValueError(
                f"Preset {self.name!r}: motion must be 'stereo', 'forward', 'handheld' or 'orbit', "
                f"got {self.motion!r}"
            )
        if (self.scene == "object") != (self.motion == "orbit"):
            raise ValueError(
                f"Preset {self.name!r}: scene 'object' and motion 'orbit' go together (the object scene "
                f"is built around the point the orbit fixates); got scene {self.scene!r}, motion {self.motion!r}"
            )
        lo, hi = self.orbit_angle
        if not (0.0 <= lo <= hi <= 40.0) or not (0.0 < self.orbit_distance[0] <= self.orbit_distance[1]):
            raise ValueError(
                f"Preset {self.name!r}: expected 0 <= orbit_angle low <= high <= 40 deg and 0 < orbit_distance "
                f"low <= high; got {self.orbit_angle}, {self.orbit_distance}"
            )
        if self.texture_set not in _textures.TEXTURE_SETS:
            raise ValueError(
                f"Preset {self.name!r}: texture_set must be one of {_textures.TEXTURE_SETS}, got {self.texture_set!r}"
            )
        if self.width < 8 or self.height < 8 or self.focal <= 0 or self.pairs_per_drive < 1:
            raise ValueError(
                f"Preset {self.name!r}: expected width, height >= 8, focal > 0, pairs_per_drive >= 1; got "
                f"{self.width}x{self.height}, focal {self.focal}, pairs_per_drive {self.pairs_per_drive}"
            )

    @property
    def size(self) -> tuple[int, int]:
        """Native image size ``(width, height)``."""
        return (self.width, self.height)


PRESETS: dict[str, Preset] = {
    "kitti_stereo": Preset(
        name="kitti_stereo",
        width=1242,
        height=375,
        focal=721.5,
        principal_offset=(-11.0, -14.0),  # KITTI's P_rect_00: cx ≈ 609.6, cy ≈ 172.9
        scene="street",
        motion="stereo",
        description=(
            "KITTI-like rectified-ish stereo rig: 1242x375, f≈721 px, baseline≈0.54 m along x; per-drive "
            "jitter of f (±1%), principal point (±3 px), rig rotation (≤0.3°), baseline (±2%); street scene"
        ),
    ),
    "kitti_odometry": Preset(
        name="kitti_odometry",
        width=1242,
        height=375,
        focal=721.5,
        principal_offset=(-11.0, -14.0),
        scene="street",
        motion="forward",
        description=(
            "KITTI-like temporal pairs of one camera: forward motion 0.3-2 m, yaw ±3°, pitch/roll ±1°; "
            "per-drive calibration jitter; street scene"
        ),
    ),
    "tum_indoor": Preset(
        name="tum_indoor",
        width=640,
        height=480,
        focal=525.0,
        principal_offset=(0.0, 0.0),
        scene="room",
        motion="handheld",
        num_boxes=(3, 8),
        box_distance=(1.0, 5.0),
        weak_texture_prob=0.4,
        camera_tilt=(0.0, 0.0),  # the room builder draws the view direction itself
        noise_sigma=(1.0, 3.0),
        blur_sigma=(0.4, 0.9),
        motion_blur_prob=0.6,
        motion_blur_px=(1.0, 6.0),
        description=(
            "TUM-like hand-held RGB-D camera: 640x480, f≈525 px; a room with furniture 1-5 m away; 6-DoF "
            "motion 5-30 cm and up to ±8° per axis; weak-texture surfaces; motion blur"
        ),
    ),
    "walkaround": Preset(
        name="walkaround",
        width=640,
        height=480,
        focal=700.0,
        focal_jitter=0.35,  # a different camera / zoom per drive: f in [455, 945] px
        pp_jitter=8.0,
        pairs_per_drive=10,
        scene="object",
        motion="orbit",
        num_boxes=(1, 4),
        noise_sigma=(0.5, 2.5),
        blur_sigma=(0.3, 0.9),
        motion_blur_prob=0.15,
        motion_blur_px=(1.0, 4.0),
        description=(
            "A photographer walking around an object in front of a facade (the photo-collection / SfM "
            "case, e.g. Strecha's fountain or Middlebury's temple): 640x480, f 455-945 px per drive; "
            "camera 2 on an arc of 3-25° about the point camera 1 fixates, 2-10 m away, re-aimed within 3°; "
            "ground, a central object group, a facade with relief 1-3x the distance behind it, sky"
        ),
    ),
}


# The same worlds with photograph-like textures: the same random streams
# (seed_name), so every pair has the same cameras and pose as in the base preset; the scene's shapes
# come from the same stream too, but each surface draws its texture from the larger pool.
for _base in ("tum_indoor", "walkaround"):
    PRESETS[f"{_base}_rich"] = dataclasses.replace(
        PRESETS[_base],
        name=f"{_base}_rich",
        texture_set="rich",
        seed_name=_base,
        description=PRESETS[_base].description
        + "; photograph-like textures (dead leaves, photo collages, masonry, cobbles, fine grain)",
    )
del _base


def get_preset(preset: str | Preset) -> Preset:
    """Returns ``PRESETS[preset]`` for a name (ValueError naming the known presets otherwise) or
    the preset itself."""
    if isinstance(preset, Preset):
        return preset
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    return PRESETS[preset]


def describe_preset(preset: str | Preset) -> str:
    """A multi-line human-readable summary of a preset (its description and every field)."""
    p = get_preset(preset)
    lines = [f"{p.name}: {p.description}"]
    for f in dataclasses.fields(p):
        if f.name not in ("name", "description"):
            lines.append(f"  {f.name} = {getattr(p, f.name)!r}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Small float64 geometry (fmat_jax.data.npgeom: the NumPy twins of fmat_jax.geometry)
# --------------------------------------------------------------------------------------------


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rodrigues(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = skew_np(axis)
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def _unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------------------------
# Seeding, calibration and motion
# --------------------------------------------------------------------------------------------


def _seed_sequence(name: str, seed: int, stream: int, key: int, *more: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([zlib.crc32(name.encode("utf-8")), int(seed), int(stream), int(key),
                                   *(int(m) for m in more)])


def _check_ids(seed: int, index: int) -> None:
    for nm, v in (("seed", seed), ("index", index)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"render_pair: {nm} must be a non-negative int, got {v!r}")


def _drive_calibration(p: Preset, seed: int, drive: int) -> dict[str, Any]:
    """Per-drive intrinsics (native pixels) and, for a stereo rig, the rig pose."""
    rng = np.random.default_rng(_seed_sequence(p.seed_name or p.name, seed, 0, drive))
    f = p.focal * (1.0 + rng.uniform(-p.focal_jitter, p.focal_jitter))
    cx = (p.width - 1) / 2.0 + p.principal_offset[0] + rng.uniform(-p.pp_jitter, p.pp_jitter)
    cy = (p.height - 1) / 2.0 + p.principal_offset[1] + rng.uniform(-p.pp_jitter, p.pp_jitter)
    K1 = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    out: dict[str, Any] = {"K1": K1}
    if p.motion == "stereo":
        f2 = f * (1.0 + rng.uniform(-p.k2_focal_jitter, p.k2_focal_jitter))
        cx2 = cx + rng.uniform(-p.k2_pp_jitter, p.k2_pp_jitter)
        cy2 = cy + rng.uniform(-p.k2_pp_jitter, p.k2_pp_jitter)
        out["K2"] = np.array([[f2, 0.0, cx2], [0.0, f2, cy2], [0.0, 0.0, 1.0]])
        b = p.baseline * (1.0 + rng.uniform(-p.baseline_jitter, p.baseline_jitter))
        centre = np.array([b, rng.uniform(-0.005, 0.005), rng.uniform(-0.005, 0.005)])
        orient = _rodrigues(_unit_vector(rng), rng.uniform(0.0, p.rig_rotation))
        out["rig"] = (orient, centre)
    else:
        out["K2"] = K1.copy()
    return out


def _orbit_draw(p: Preset, rng: np.random.Generator) -> dict[str, Any]:
    """The random draws of one orbit pair, in a fixed order (the pose rng's first draws, so the
    scene builder can repeat them from a fresh pose rng).

    Returns ``distance`` (camera 1 to the fixated point), ``cam_to_world`` (camera 1's axes in the
    level world frame: y down, z forward), ``axis_world`` (unit axis of the walk), ``angle``
    (signed, deg), ``radial`` (factor on the distance), ``lift`` (metres, along the world's y),
    ``aim`` (camera 2's aiming error, a rotation in its own frame).
    """
    d = rng.uniform(*p.orbit_distance)
    pitch = rng.uniform(*p.orbit_pitch)
    roll = rng.uniform(-p.orbit_roll, p.orbit_roll)
    cam_to_world = _rot_x(-pitch) @ _rot_z(roll)  # positive pitch looks down (y is down)
    az = rng.uniform(0.0, 2 * np.pi)
    tilt_axis = np.array([np.cos(az), 0.0, np.sin(az)])
    axis_world = _rodrigues(tilt_axis, rng.uniform(0.0, p.orbit_axis_tilt)) @ np.array([0.0, -1.0, 0.0])
    angle = rng.uniform(*p.orbit_angle) * (1.0 if rng.random() < 0.5 else -1.0)
    radial = 1.0 + rng.uniform(-p.orbit_radial, p.orbit_radial)
    lift = rng.uniform(-p.orbit_lift, p.orbit_lift) * d
    aim = _rodrigues(_unit_vector(rng), rng.uniform(0.0, p.orbit_aim))
    return {"distance": d, "cam_to_world": cam_to_world, "axis_world": axis_world, "angle": angle,
            "radial": radial, "lift": lift, "aim": aim}


def _orbit_pose(o: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Camera 2 of an orbit draw: the point ``T = (0, 0, d)`` of camera 1's frame is fixated by both;
    camera 2 is camera 1 rotated about the axis through ``T`` by ``angle``, its distance to ``T``
    scaled by ``radial``, lifted by ``lift``, then turned by the aiming error."""
    w2c = o["cam_to_world"].T
    T = np.array([0.0, 0.0, o["distance"]])
    Q = _rodrigues(w2c @ o["axis_world"], o["angle"])
    centre = T - o["radial"] * (Q @ T) + o["lift"] * (w2c @ np.array([0.0, 1.0, 0.0]))
    return Q @ o["aim"], centre


def _pair_motion(p: Preset, rng: np.random.Generator, calib: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Camera 2's orientation ``R21`` (its axes in camera 1's frame) and centre ``C2`` (metres)."""
    if p.motion == "stereo":
        return calib["rig"]
    if p.motion == "orbit":
        return _orbit_pose(_orbit_draw(p, rng))
    if p.motion == "forward":
        s = rng.uniform(*p.forward_range)
        yaw = rng.uniform(-p.yaw, p.yaw)
        orient = _rot_y(yaw) @ _rot_x(rng.uniform(-p.pitch, p.pitch)) @ _rot_z(rng.uniform(-p.roll, p.roll))
        heading = np.deg2rad(yaw / 2.0)  # a car turning by `yaw` moves along the mean heading
        centre = np.array(
            [
                s * np.sin(heading) + rng.uniform(-0.02, 0.02) * s,
                rng.uniform(-0.01, 0.01) * s,
                s * np.cos(heading),
            ]
        )
        return orient, centre
    # hand-held
    centre = _unit_vector(rng) * rng.uniform(*p.translation_range)
    r = p.rotation
    orient = _rot_x(rng.uniform(-r, r)) @ _rot_y(rng.uniform(-r, r)) @ _rot_z(rng.uniform(-r, r))
    return orient, centre


def pair_geometry(preset: str | Preset, seed: int, index: int, image_scale: float = 1.0) -> dict[str, Any]:
    """The cameras of pair ``index`` without rendering (cheap; same values as ``render_pair``).

    Returns:
      dict with ``K1``, ``K2`` (3, 3), ``R`` (3, 3), ``t`` (3,), ``F`` (3, 3, max-abs normalized),
      ``size`` (W, H) at ``image_scale``, ``drive`` (int).
    """
    p = get_preset(preset)
    _check_ids(seed, index)
    size = _scaled_size(p, image_scale)
    drive = int(index) // p.pairs_per_drive
    calib = _drive_calibration(p, seed, drive)
    rngs = _pair_rngs(p, seed, index)
    orient, centre = _pair_motion(p, rngs["pose"], calib)
    R = orient.T
    t = -orient.T @ centre
    S = resize_matrix_np(p.size, size)
    K1 = S @ calib["K1"]
    K2 = S @ calib["K2"]
    F = fundamental_from_pose_np(K1, K2, R, t, normalize="maxabs")
    return {"K1": K1, "K2": K2, "R": R, "t": t, "F": F, "size": size, "drive": drive}


def _pair_rngs(p: Preset, seed: int, index: int) -> dict[str, np.random.Generator]:
    children = _seed_sequence(p.seed_name or p.name, seed, 1, index).spawn(4)
    return {k: np.random.default_rng(c) for k, c in zip(("pose", "scene", "photo", "points"), children)}


def _scaled_size(p: Preset, image_scale: float) -> tuple[int, int]:
    s = float(image_scale)
    if not np.isfinite(s) or s <= 0 or s > 4:
        raise ValueError(f"image_scale: expected a number in (0, 4], got {image_scale!r}")
    return (max(8, int(round(p.width * s))), max(8, int(round(p.height * s))))


# --------------------------------------------------------------------------------------------
# Scenes: planar quads with materials
# --------------------------------------------------------------------------------------------


@dataclass
class _Scene:
    """Quads ``{O + a U + b V : 0 <= a <= ext[0], 0 <= b <= ext[1]}`` with unit normal ``N`` (the
    visible side of a closed box's face, or the lit side of an open plane), and materials."""

    O: list[np.ndarray] = field(default_factory=list)
    U: list[np.ndarray] = field(default_factory=list)
    V: list[np.ndarray] = field(default_factory=list)
    N: list[np.ndarray] = field(default_factory=list)
    ext: list[tuple[float, float]] = field(default_factory=list)
    closed: list[bool] = field(default_factory=list)  # face of a closed box: cull when seen from behind
    tex: list[int] = field(default_factory=list)
    tpm: list[float] = field(default_factory=list)  # texels per metre
    theta: list[float] = field(default_factory=list)  # texture rotation (rad)
    offset: list[tuple[float, float]] = field(default_factory=list)  # texel offset
    base: list[float] = field(default_factory=list)
    contrast: list[float] = field(default_factory=list)
    emissive: list[bool] = field(default_factory=list)  # no Lambert shading (sky / backdrop)
    backdrop: list[bool] = field(default_factory=list)  # behind every other quad along every ray

    def add(
        self,
        rng: np.random.Generator,
        O: np.ndarray,
        U: np.ndarray,
        V: np.ndarray,
        ext: tuple[float, float],
        normal: np.ndarray,
        *,
        closed: bool,
        tex_size_m: tuple[float, float],
        contrast: tuple[float, float] = (0.6, 1.4),
        base: tuple[float, float] = (0.2, 0.65),
        emissive: bool = False,
        backdrop: bool = False,
        num_textures: int,
    ) -> None:
        U = np.asarray(U, np.float64)
        V = np.asarray(V, np.float64)
        U = U / np.linalg.norm(U)
        V = V / np.linalg.norm(V)
        n = np.array([U[1] * V[2] - U[2] * V[1], U[2] * V[0] - U[0] * V[2], U[0] * V[1] - U[1] * V[0]])
        n = n / np.linalg.norm(n)
        if np.dot(n, normal) < 0:
            n = -n
        self.O.append(np.asarray(O, np.float64))
        self.U.append(U)
        self.V.append(V)
        self.N.append(n)
        self.ext.append((float(ext[0]), float(ext[1])))
        self.closed.append(bool(closed))
        self.tex.append(int(rng.integers(0, num_textures)))
        self.tpm.append(_textures.TEXTURE_SIZE / rng.uniform(*tex_size_m))
        self.theta.append(float(rng.uniform(0.0, 2 * np.pi)))
        self.offset.append((float(rng.uniform(0, 4096)), float(rng.uniform(0, 4096))))
        self.base.append(float(rng.uniform(*base)))
        self.contrast.append(float(rng.uniform(*contrast)))
        self.emissive.append(bool(emissive))
        self.backdrop.append(bool(backdrop))

    def add_box(
        self,
        rng: np.random.Generator,
        centre: np.ndarray,
        size: tuple[float, float, float],
        yaw_deg: float,
        *,
        tex_size_m: tuple[float, float],
        num_textures: int,
        contrast: tuple[float, float] = (0.6, 1.4),
        with_bottom: bool = False,
    ) -> None:
        """An axis-aligned (in y) box: ``size = (sx, sy, sz)``, rotated by ``yaw_deg`` about y;
        five faces (no bottom unless asked), each with its own material."""
        Rb = _rot_y(yaw_deg)
        ax = [Rb[:, 0], Rb[:, 1], Rb[:, 2]]
        half = np.asarray(size, np.float64) / 2.0
        c = np.asarray(centre, np.float64)
        for i in range(3):
            j, k = [m for m in range(3) if m != i]
            for sgn in (-1.0, 1.0):
                if i == 1 and sgn > 0 and not with_bottom:  # +y is down: the bottom face
                    continue
                normal = sgn * ax[i]
                O = c + sgn * half[i] * ax[i] - half[j] * ax[j] - half[k] * ax[k]
                self.add(
                    rng,
                    O,
                    ax[j],
                    ax[k],
                    (2 * half[j], 2 * half[k]),
                    normal,
                    closed=True,
                    tex_size_m=tex_size_m,
                    contrast=contrast,
                    num_textures=num_textures,
                )

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "O": np.array(self.O),
            "U": np.array(self.U),
            "V": np.array(self.V),
            "N": np.array(self.N),
            "ext": np.array(self.ext),
            "closed": np.array(self.closed),
            "tex": np.array(self.tex),
            "tpm": np.array(self.tpm),
            "theta": np.array(self.theta),
            "offset": np.array(self.offset),
            "base": np.array(self.base),
            "contrast": np.array(self.contrast),
            "emissive": np.array(self.emissive),
            "backdrop": np.array(self.backdrop),
        }


def _street_scene(p: Preset, rng: np.random.Generator, nt: int) -> tuple[_Scene, np.ndarray]:
    """Road, building blocks on both sides, cars/objects at ``box_distance``, a far backdrop.
    Built in a level frame at the camera (y down, z forward); returns the scene and the rotation
    that maps it into camera 1's frame (small pitch/roll of the camera against the road)."""
    sc = _Scene()
    h = rng.uniform(1.55, 1.75)  # camera height above the road
    far = rng.uniform(120.0, 180.0)  # end of the street
    back = far + rng.uniform(20.0, 60.0)  # backdrop distance
    # road (lit from above); normal points up (-y)
    sc.add(
        rng, (-80.0, h, -20.0), (1, 0, 0), (0, 0, 1), (160.0, back + 19.0), (0, -1, 0),
        closed=False, tex_size_m=(2.0, 8.0), contrast=(0.5, 1.2), num_textures=nt,
    )
    # building blocks on both sides
    for side in (-1.0, 1.0):
        street = rng.uniform(4.0, 9.0)  # distance from the camera to the facades
        z = -15.0
        while z < far:
            # blocks end before far + 5 m, well in front of the backdrop (>= far + 20 m)
            length = min(rng.uniform(6.0, 25.0), far + 5.0 - z)
            if rng.random() < 0.15:  # a gap between buildings
                z += rng.uniform(2.0, 8.0)
                continue
            setback = street + rng.uniform(0.0, 2.0)
            depth = rng.uniform(8.0, 15.0)
            height = rng.uniform(5.0, 25.0)
            centre = np.array([side * (setback + depth / 2.0), h - height / 2.0, z + length / 2.0])
            sc.add_box(
                rng, centre, (depth, height, length), 0.0, tex_size_m=(3.0, 12.0), num_textures=nt
            )
            z += length
    # cars and other objects on the road
    n_boxes = int(rng.integers(p.num_boxes[0], p.num_boxes[1] + 1))
    for _ in range(n_boxes):
        kind = rng.random()
        if kind < 0.65:  # car
            size = (rng.uniform(1.6, 1.9), rng.uniform(1.3, 1.7), rng.uniform(3.8, 4.8))
            yaw = rng.uniform(-10, 10)
        elif kind < 0.85:  # crate / bin / pillar
            s = rng.uniform(0.4, 1.5)
            size = (s, rng.uniform(0.5, 2.5), s * rng.uniform(0.7, 1.4))
            yaw = rng.uniform(-45, 45)
        else:  # pole
            size = (rng.uniform(0.15, 0.35), rng.uniform(2.5, 5.0), rng.uniform(0.15, 0.35))
            yaw = 0.0
        zc = rng.uniform(*p.box_distance)
        xc = rng.uniform(-4.0, 4.0)
        if zc - size[2] / 2.0 < 4.0:  # keep clear of the camera's path (forward motion <= 2 m)
            zc = 4.0 + size[2] / 2.0
        centre = np.array([xc, h - size[1] / 2.0, zc])
        sc.add_box(rng, centre, size, yaw, tex_size_m=(1.0, 4.0), num_textures=nt)
    # backdrop (sky / far scenery): emissive, low contrast, bright
    sc.add(
        rng, (-4000.0, -4000.0, back), (1, 0, 0), (0, 1, 0), (8000.0, 8000.0), (0, 0, -1),
        closed=False, tex_size_m=(40.0, 200.0), contrast=(0.2, 0.6), base=(0.55, 0.85),
        emissive=True, backdrop=True, num_textures=nt,
    )
    pitch, roll = p.camera_tilt
    tilt = _rot_x(rng.uniform(-pitch, pitch)) @ _rot_z(rng.uniform(-roll, roll))
    return sc, tilt


def _room_scene(p: Preset, rng: np.random.Generator, nt: int) -> tuple[_Scene, np.ndarray]:
    """A closed room (floor, ceiling, four walls, posters) with furniture boxes; the camera stands
    inside at the origin and looks in a random direction (returned as the world-to-camera-1
    rotation)."""
    sc = _Scene()
    h = rng.uniform(1.0, 1.7)  # camera height above the floor
    room_h = rng.uniform(2.4, 3.2)
    x0, x1 = -rng.uniform(1.5, 4.0), rng.uniform(1.5, 4.0)
    z0, z1 = -rng.uniform(1.5, 4.0), rng.uniform(2.5, 6.0)
    top = h - room_h  # ceiling y (y is down)
    weak = p.weak_texture_prob

    def contrast() -> tuple[float, float]:
        return (0.05, 0.15) if rng.random() < weak else (0.5, 1.3)

    W, D = x1 - x0, z1 - z0
    # floor (normal up) and ceiling (normal down)
    sc.add(rng, (x0, h, z0), (1, 0, 0), (0, 0, 1), (W, D), (0, -1, 0), closed=False,
           tex_size_m=(1.0, 4.0), contrast=contrast(), num_textures=nt)
    sc.add(rng, (x0, top, z0), (1, 0, 0), (0, 0, 1), (W, D), (0, 1, 0), closed=False,
           tex_size_m=(2.0, 6.0), contrast=contrast(), base=(0.5, 0.85), num_textures=nt)
    # walls, normals pointing into the room
    walls = [
        ((x0, top, z0), (0, 0, 1), (D, room_h), (1, 0, 0)),
        ((x1, top, z0), (0, 0, 1), (D, room_h), (-1, 0, 0)),
        ((x0, top, z0), (1, 0, 0), (W, room_h), (0, 0, 1)),
        ((x0, top, z1), (1, 0, 0), (W, room_h), (0, 0, -1)),
    ]
    for O, U, ext, n in walls:
        sc.add(rng, O, U, (0, 1, 0), ext, n, closed=False, tex_size_m=(1.5, 5.0),
               contrast=contrast(), num_textures=nt)
        # posters / pictures 1 cm in front of the wall
        for _ in range(int(rng.integers(0, 3))):
            pw, ph = rng.uniform(0.4, 1.4), rng.uniform(0.3, 1.0)
            if ext[0] < pw + 0.2 or room_h < ph + 0.6:
                continue
            a = rng.uniform(0.1, ext[0] - pw - 0.1)
            b = rng.uniform(0.3, room_h - ph - 0.3)
            Uv = np.asarray(U, np.float64)
            Op = np.asarray(O, np.float64) + a * Uv + np.array([0.0, b, 0.0]) + 0.01 * np.asarray(n, np.float64)
            sc.add(rng, Op, Uv, (0, 1, 0), (pw, ph), n, closed=False, tex_size_m=(pw, 2 * pw),
                   contrast=(0.8, 1.5), num_textures=nt)
    # camera direction: yaw anywhere, mostly level, a little down
    yaw = rng.uniform(-180.0, 180.0)
    pitch = rng.uniform(-10.0, 25.0)  # positive looks down
    roll = rng.uniform(-5.0, 5.0)
    cam_to_world = _rot_y(yaw) @ _rot_x(-pitch) @ _rot_z(roll)
    view = cam_to_world[:, 2]
    view_yaw = np.degrees(np.arctan2(view[0], view[2]))
    n_boxes = int(rng.integers(p.num_boxes[0], p.num_boxes[1] + 1))
    for _ in range(n_boxes * 3):  # attempts
        if n_boxes == 0:
            break
        sx, sz = rng.uniform(0.3, 1.5), rng.uniform(0.3, 1.5)
        sy = min(rng.uniform(0.3, 2.0), room_h - 0.2)
        ang = np.deg2rad(view_yaw + rng.uniform(-40.0, 40.0))
        dist = rng.uniform(*p.box_distance)
        cx, cz = dist * np.sin(ang), dist * np.cos(ang)
        r_xy = 0.5 * np.hypot(sx, sz)
        if not (x0 + r_xy < cx < x1 - r_xy and z0 + r_xy < cz < z1 - r_xy):
            continue
        if np.hypot(cx, cz) - r_xy < 0.7:  # keep clear of both cameras (motion <= 0.3 m)
            continue
        sc.add_box(rng, (cx, h - sy / 2.0, cz), (sx, sy, sz), rng.uniform(-90, 90),
                   tex_size_m=(0.5, 2.0), contrast=contrast(), num_textures=nt)
        n_boxes -= 1
    return sc, cam_to_world.T


def _object_scene(
    p: Preset, rng: np.random.Generator, nt: int, orbit: Mapping[str, Any]
) -> tuple[_Scene, np.ndarray]:
    """Ground, a group of boxes about the fixated point, a facade with relief behind it, sky.
    Built in the level world frame of camera 1 (at the origin; y down, z forward) in units of the
    orbit's distance ``d``, and kept clear of both cameras: every object stays within 0.7 d of the
    fixated point horizontally, while the cameras stand at >= 0.85 d from it (``orbit_radial`` <=
    0.15), and the ground is >= 0.25 d below camera 1. Returns the scene and the world-to-camera-1
    rotation."""
    sc = _Scene()
    d = float(orbit["distance"])
    cam_to_world = orbit["cam_to_world"]
    T = d * cam_to_world[:, 2]  # the fixated point
    hb = rng.uniform(0.25, 0.7) * d  # height of the main object
    ground = max(T[1] + rng.uniform(0.3, 0.7) * hb, 0.25 * d)
    # ground (normal up)
    sc.add(rng, (-15 * d, ground, -5 * d), (1, 0, 0), (0, 0, 1), (30 * d, 30 * d), (0, -1, 0),
           closed=False, tex_size_m=(0.3 * d, 1.5 * d), contrast=(0.5, 1.2), num_textures=nt)
    # the main object, on the ground under the fixated point; sometimes a smaller one on top
    sx, sz = rng.uniform(0.15, 0.4) * d, rng.uniform(0.15, 0.4) * d
    yaw = rng.uniform(-90.0, 90.0)
    sc.add_box(rng, (T[0], ground - hb / 2.0, T[2]), (sx, hb, sz), yaw,
               tex_size_m=(0.15 * d, 0.6 * d), num_textures=nt)
    if rng.random() < 0.5:
        tx, ty, tz = sx * rng.uniform(0.3, 0.8), rng.uniform(0.1, 0.4) * d, sz * rng.uniform(0.3, 0.8)
        sc.add_box(rng, (T[0], ground - hb - ty / 2.0, T[2]), (tx, ty, tz), yaw + rng.uniform(-30, 30),
                   tex_size_m=(0.1 * d, 0.4 * d), num_textures=nt)
    # smaller objects about it
    n_boxes = int(rng.integers(p.num_boxes[0], p.num_boxes[1] + 1))
    for _ in range(n_boxes * 4):  # attempts
        if n_boxes == 0:
            break
        bx, bz = rng.uniform(0.08, 0.3) * d, rng.uniform(0.08, 0.3) * d
        by = rng.uniform(0.1, 0.8) * d
        ang = rng.uniform(0.0, 2 * np.pi)
        rad = rng.uniform(0.2, 0.55) * d
        cx, cz = T[0] + rad * np.cos(ang), T[2] + rad * np.sin(ang)
        if rad + 0.5 * np.hypot(bx, bz) > 0.7 * d:
            continue
        sc.add_box(rng, (cx, ground - by / 2.0, cz), (bx, by, bz), rng.uniform(-90, 90),
                   tex_size_m=(0.1 * d, 0.5 * d), num_textures=nt)
        n_boxes -= 1
    # facade behind the point, facing the camera, with relief (pillars, window frames, ledges)
    psi = np.deg2rad(rng.uniform(-35.0, 35.0))
    depth = rng.uniform(1.0, 3.0) * d
    back_dir = np.array([np.sin(psi), 0.0, np.cos(psi)])
    along = np.array([np.cos(psi), 0.0, -np.sin(psi)])
    height = rng.uniform(1.5, 3.0) * d
    centre = np.array([T[0], ground, T[2]]) + depth * back_dir  # foot of the facade under T
    half_w = 6.0 * d
    sc.add(rng, centre - half_w * along - np.array([0.0, height, 0.0]), along, (0, 1, 0), (2 * half_w, height),
           -back_dir, closed=False, tex_size_m=(0.3 * d, 1.5 * d), num_textures=nt)
    for _ in range(int(rng.integers(3, 9))):
        w, h = rng.uniform(0.1, 0.8) * d, rng.uniform(0.1, 0.8) * d
        a = rng.uniform(-2.0, 2.0) * d
        b = rng.uniform(0.0, height - h)
        pr = rng.uniform(0.03, 0.2) * d
        c = centre + a * along - np.array([0.0, b + h / 2.0, 0.0]) - (pr / 2.0) * back_dir
        sc.add_box(rng, c, (w, h, pr), np.degrees(psi), tex_size_m=(0.1 * d, 0.5 * d), num_textures=nt)
    # sky: emissive, behind everything
    far = 40.0 * d
    sc.add(rng, (-4000.0 * d, -4000.0 * d, far), (1, 0, 0), (0, 1, 0), (8000.0 * d, 8000.0 * d), (0, 0, -1),
           closed=False, tex_size_m=(4.0 * d, 20.0 * d), contrast=(0.2, 0.6), base=(0.55, 0.85),
           emissive=True, backdrop=True, num_textures=nt)
    return sc, cam_to_world.T


def _transform(q: Mapping[str, np.ndarray], R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    """Quads in the frame ``X' = R X + t`` (materials shared)."""
    out = dict(q)
    out["O"] = q["O"] @ R.T + t
    out["U"] = q["U"] @ R.T
    out["V"] = q["V"] @ R.T
    out["N"] = q["N"] @ R.T
    return out


def _visible_side(q: Mapping[str, np.ndarray]) -> np.ndarray:
    """Which quads a camera at the origin may see: closed-box faces only from the outside."""
    facing = np.einsum("qi,qi->q", q["N"], q["O"]) < 0  # N · (C - O) > 0 with C = 0
    return facing | ~q["closed"]


# --------------------------------------------------------------------------------------------
# Exact ray casting (float64) and dense rendering (float32)
# --------------------------------------------------------------------------------------------


def _raycast(
    q: Mapping[str, np.ndarray], K: np.ndarray, pts: np.ndarray, subset: np.ndarray | None = None
) -> np.ndarray:
    """Depth (``z`` in the camera frame) of the nearest surface along the rays through ``pts``
    (N, 2) pixels; ``inf`` where no quad is hit. Quads in this camera's frame; ``subset`` (indices)
    restricts the search (to the quads on screen, for points inside the image). Returns (N,)."""
    keep = _visible_side(q)
    if subset is not None:
        keep = keep & np.isin(np.arange(len(keep)), subset)
    O, U, V, N, ext = (q[k][keep] for k in ("O", "U", "V", "N", "ext"))
    r = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.linalg.inv(K).T  # (N, 3), r_z = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        w = r @ N.T  # (N, Q)
        z = np.einsum("qi,qi->q", N, O) / w
        a = z * (r @ U.T) - np.einsum("qi,qi->q", U, O)
        b = z * (r @ V.T) - np.einsum("qi,qi->q", V, O)
        tol = 1e-9 * np.maximum(ext, 1.0)
        ok = (
            (z > _NEAR)
            & (a >= -tol[:, 0]) & (a <= ext[:, 0] + tol[:, 0])
            & (b >= -tol[:, 1]) & (b <= ext[:, 1] + tol[:, 1])
        )
    return np.where(ok, z, np.inf).min(axis=1)


def _clip_near(corners: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (M, 3) against ``z >= near``."""
    out = []
    m = len(corners)
    for i in range(m):
        a, b = corners[i], corners[(i + 1) % m]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _remap_1d(tex: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of ``tex`` at (n,) float32 coordinates (``border``: ``cv2.BORDER_WRAP``
    or ``cv2.BORDER_REFLECT``), via ``cv2.remap`` (whose maps must be < 32767 on a side, hence
    the reshape)."""
    n = mx.shape[0]
    cols = 4096
    rows = -(-n // cols)
    pad = rows * cols - n
    if pad:
        mx = np.concatenate([mx, np.zeros(pad, np.float32)])
        my = np.concatenate([my, np.zeros(pad, np.float32)])
    out = cv2.remap(
        tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border
    )
    return out.reshape(-1)[:n]


def _render_view(
    q: Mapping[str, np.ndarray],
    K: np.ndarray,
    size: tuple[int, int],
    pool: tuple[_textures.Texture, ...],
    light: np.ndarray,
    ambient: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Renders quads (in this camera's frame) to a float32 radiance image (H, W), its depth
    buffer (H, W) (``inf`` where nothing is hit) and the indices of the quads whose projection
    meets the image (bounding box with a 1-px margin: no other quad can be hit by a ray through
    the image).

    Pass 1 is a z-buffer: for each quad, over the bounding box of its (near-clipped) projection,
    the ray ``r = K⁻¹ (x, y, 1)`` meets the quad's plane at depth ``z = (N·O) / (N·r)`` and local
    coordinates ``a = z (U·r) - U·O``, ``b = z (V·r) - V·O`` (all affine in the pixel, times z);
    the nearest hit with ``0 <= a <= La``, ``0 <= b <= Lb`` wins. Quads go front to back (nearest
    corner first), and one whose nearest corner lies behind everything already drawn in its box
    is skipped; the backdrop (behind everything by construction) only fills the pixels left
    empty. Pass 2 shades the winning pixels of each quad (Lambert factor, texture with trilinear
    mip-mapping)."""
    Wd, Ht = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    zbuf = np.full((Ht, Wd), np.inf, np.float32)
    ids = np.full((Ht, Wd), -1, np.int16)
    px_all = ((np.arange(Wd) - cx) / fx).astype(np.float32)
    py_all = ((np.arange(Ht) - cy) / fy).astype(np.float32)
    f32 = np.float32
    near = f32(_NEAR)
    # bounding boxes and nearest depths of the visible quads
    todo = []
    for k in np.nonzero(_visible_side(q))[0]:
        O, U, V = q["O"][k], q["U"][k], q["V"][k]
        La, Lb = q["ext"][k]
        corners = np.array([O, O + La * U, O + La * U + Lb * V, O + Lb * V])
        poly = _clip_near(corners, _NEAR)
        if len(poly) < 3:
            continue
        xs = poly[:, 0] / poly[:, 2] * fx + cx
        ys = poly[:, 1] / poly[:, 2] * fy + cy
        xa = max(0, int(np.floor(xs.min())) - 1)
        xb = min(Wd, int(np.ceil(xs.max())) + 2)
        ya = max(0, int(np.floor(ys.min())) - 1)
        yb = min(Ht, int(np.ceil(ys.max())) + 2)
        if xa >= xb or ya >= yb:
            continue
        todo.append((bool(q["backdrop"][k]), float(poly[:, 2].min()), int(k), (ya, yb, xa, xb)))
    todo.sort()
    on_screen = np.array(sorted(t[2] for t in todo), np.int64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # pass 1: z-buffer
        for is_back, zmin, k, (ya, yb, xa, xb) in todo:
            O, U, V, N = q["O"][k], q["U"][k], q["V"][k], q["N"][k]
            La, Lb = q["ext"][k]
            zs = zbuf[ya:yb, xa:xb]
            if is_back:
                ys_, xs_ = np.nonzero(np.isinf(zs))
                px, py = px_all[xa + xs_], py_all[ya + ys_]
                w = f32(N[0]) * px + (f32(N[1]) * py + f32(N[2]))
            else:
                if zmin >= zs.max():
                    continue
                px = px_all[xa:xb]
                py = py_all[ya:yb]
                w = np.add.outer(f32(N[1]) * py + f32(N[2]), f32(N[0]) * px)
                U_r = np.add.outer(f32(U[1]) * py + f32(U[2]), f32(U[0]) * px)
                V_r = np.add.outer(f32(V[1]) * py + f32(V[2]), f32(V[0]) * px)
            if is_back:
                U_r = f32(U[0]) * px + (f32(U[1]) * py + f32(U[2]))
                V_r = f32(V[0]) * px + (f32(V[1]) * py + f32(V[2]))
            z = np.divide(f32(N @ O), w, out=w)
            # |a - La/2| <= La/2  <=>  0 <= a <= La
            U_r *= z
            U_r -= f32(U @ O + La / 2)
            np.abs(U_r, out=U_r)
            m = U_r <= f32(La / 2)
            V_r *= z
            V_r -= f32(V @ O + Lb / 2)
            np.abs(V_r, out=V_r)
            m &= V_r <= f32(Lb / 2)
            m &= z > near
            if is_back:
                zs[ys_[m], xs_[m]] = z[m]
                ids[ya:yb, xa:xb][ys_[m], xs_[m]] = k
            else:
                m &= z < zs
                np.copyto(zs, z, where=m)
                np.copyto(ids[ya:yb, xa:xb], np.int16(k), where=m)
        # pass 2: shading and texturing of the winners, grouped by quad (radix sort of the ids)
        img = np.zeros((Ht, Wd), np.float32)
        flat_ids = ids.reshape(-1)
        order = np.argsort(flat_ids, kind="stable")
        counts = np.bincount(flat_ids.astype(np.int64) + 1, minlength=len(q["O"]) + 1)
        starts = np.concatenate([[0], np.cumsum(counts)])
        S = float(_textures.TEXTURE_SIZE)
        nlev = _textures.NUM_LEVELS
        f_mean = f32(0.5 * (fx + fy))
        flat_img = img.reshape(-1)
        flat_z = zbuf.reshape(-1)
        for k in np.nonzero(counts[1:])[0]:
            sel_pix = order[starts[k + 1] : starts[k + 2]]
            yy, xx = np.divmod(sel_pix, Wd)
            O, U, V, N = q["O"][k], q["U"][k], q["V"][k], q["N"][k]
            px = px_all[xx]
            py = py_all[yy]
            w = f32(N[0]) * px + f32(N[1]) * py + f32(N[2])
            z = flat_z[sel_pix]
            a = z * (f32(U[0]) * px + f32(U[1]) * py + f32(U[2])) - f32(U @ O)
            b = z * (f32(V[0]) * px + f32(V[1]) * py + f32(V[2])) - f32(V @ O)
            tpm = f32(q["tpm"][k])
            ct, st = f32(np.cos(q["theta"][k])), f32(np.sin(q["theta"][k]))
            ou, ov = q["offset"][k]
            tu = tpm * (ct * a - st * b) + f32(ou + 0.5)
            tv = tpm * (st * a + ct * b) + f32(ov + 0.5)
            texture = pool[q["tex"][k]]
            if texture.periodic:  # repeat, in "edge" coordinates x + 0.5 in [0, S)
                tu = np.mod(tu, f32(S), out=tu)
                tv = np.mod(tv, f32(S), out=tv)
                border = cv2.BORDER_WRAP
            else:  # mirrored tiling (continuous)
                tu = np.mod(tu, f32(2 * S), out=tu)
                tu = np.minimum(tu, f32(2 * S) - tu, out=tu)
                tv = np.mod(tv, f32(2 * S), out=tv)
                tv = np.minimum(tv, f32(2 * S) - tv, out=tv)
                border = cv2.BORDER_REFLECT
            # mip level from the texel footprint of a pixel: distance / f, stretched by the
            # obliquity (geometric mean of the two axes of the footprint ellipse)
            rn = np.sqrt(px * px + py * py + f32(1.0))
            cos = np.clip(np.abs(w) / rn, f32(1e-3), f32(1.0))
            foot = (tpm / f_mean) * z * rn / np.sqrt(cos)
            lev = np.clip(np.log2(np.maximum(foot, f32(1e-6))) + f32(0.25), f32(0.0), f32(nlev - 1))
            lo = lev.astype(np.int32)
            fr = lev - lo
            val = np.empty_like(tu)
            levels = texture.levels
            for l in range(int(lo.min()), int(lo.max()) + 1):
                sel = lo == l
                if not sel.any():
                    continue
                u0, v0 = tu[sel], tv[sel]
                c0 = f32(0.5**l)
                s0 = _remap_1d(levels[l], u0 * c0 - f32(0.5), v0 * c0 - f32(0.5), border)
                if l + 1 < nlev:
                    c1 = f32(0.5 ** (l + 1))
                    s1 = _remap_1d(levels[l + 1], u0 * c1 - f32(0.5), v0 * c1 - f32(0.5), border)
                    f0 = fr[sel]
                    s0 = s0 + (s1 - s0) * f0
                val[sel] = s0
            if q["emissive"][k]:
                shade = 1.0
            else:
                shade = ambient + (1.0 - ambient) * max(0.0, float(N @ light))
            flat_img[sel_pix] = (f32(q["base"][k]) + f32(q["contrast"][k]) * (val - f32(0.5))) * f32(shade)
    return img, zbuf, on_screen


# --------------------------------------------------------------------------------------------
# Photometric effects (image space)
# --------------------------------------------------------------------------------------------


def _photometric(img: np.ndarray, p: Preset, rng: np.random.Generator, scale: float) -> np.ndarray:
    """Vignetting, exposure gain and gamma, motion blur, Gaussian blur, sensor noise, 8-bit
    quantization. Returns uint8 (H, W)."""
    Ht, Wd = img.shape
    out = img.astype(np.float32)
    if rng.random() < p.vignetting_prob:
        strength = rng.uniform(*p.vignetting_strength)
        yy = (np.arange(Ht, dtype=np.float32) - (Ht - 1) / 2) / ((Ht - 1) / 2 + 1e-6)
        xx = (np.arange(Wd, dtype=np.float32) - (Wd - 1) / 2) / ((Wd - 1) / 2 + 1e-6)
        r2 = (xx[None, :] ** 2 + yy[:, None] ** 2) / 2.0
        out = out * (1.0 - strength * r2)
    gain = rng.uniform(*p.gain_range)
    gamma = rng.uniform(*p.gamma_range)
    out = np.power(np.clip(out * gain, 0.0, 1.0), gamma)
    if p.motion_blur_prob > 0 and rng.random() < p.motion_blur_prob:
        length = rng.uniform(*p.motion_blur_px) * scale
        angle = rng.uniform(0.0, np.pi)
        if length > 1.0:
            ksz = int(np.ceil(length)) | 1
            ker = np.zeros((ksz, ksz), np.float32)
            c = (ksz - 1) / 2.0
            dx, dy = 0.5 * (length - 1) * np.cos(angle), 0.5 * (length - 1) * np.sin(angle)
            sh = 4  # sub-pixel line end points
            p0 = (int(round((c - dx) * 2**sh)), int(round((c - dy) * 2**sh)))
            p1 = (int(round((c + dx) * 2**sh)), int(round((c + dy) * 2**sh)))
            cv2.line(ker, p0, p1, 1.0, 1, cv2.LINE_AA, sh)
            ker = 0.5 * (ker + ker[::-1, ::-1])  # exactly symmetric: no shift of the image
            ker /= ker.sum()
            out = cv2.filter2D(out, -1, ker, borderType=cv2.BORDER_REFLECT)
    sigma = rng.uniform(*p.blur_sigma) * scale
    if sigma > 0.15:
        out = cv2.GaussianBlur(out, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    noise = rng.uniform(*p.noise_sigma) / 255.0
    out = out + rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------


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


def _transfer(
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
    z1 = _raycast(q1, K1, pts1, on_screen[0])
    if not np.all(np.isfinite(z1)):
        raise SceneNotClosedError("a ray of camera 1 hit no surface")
    X1 = z1[:, None] * (np.concatenate([pts1, np.ones((len(pts1), 1))], axis=1) @ np.linalg.inv(K1).T)
    X2 = X1 @ R.T + t
    pts2, z2 = _project(K2, X2)
    front = z2 > _NEAR
    W2, H2 = size2
    inb = front & (pts2[:, 0] >= 0) & (pts2[:, 0] <= W2 - 1) & (pts2[:, 1] >= 0) & (pts2[:, 1] <= H2 - 1)
    vis = np.zeros(len(pts1), bool)
    if inb.any():
        zhit = _raycast(q2, K2, pts2[inb], on_screen[1])
        vis[inb] = zhit >= z2[inb] * (1.0 - VISIBILITY_RTOL)
    pts2 = np.where(front[:, None], pts2, BEHIND_CAMERA)
    return z1, pts2, z2, vis


def _render_scene(p: Preset, seed: int, index: int, geo: Mapping[str, Any], pool: Any, attempt: int,
                  max_points: int, num_queries: int) -> dict[str, Any]:
    """One scene draw of pair ``index`` rendered from both cameras, with its GT correspondences
    and queries (the body of :func:`render_pair`). Draw 0 uses the pair's own scene stream; a
    later draw (``attempt`` > 0) a stream derived from it. Raises :class:`SceneNotClosedError` when
    a ray of camera 1 finds no surface."""
    size = geo["size"]
    K1, K2, R, t = geo["K1"], geo["K2"], geo["R"], geo["t"]
    rngs = _pair_rngs(p, seed, index)
    # draw 0 is the pair's scene stream (every set rendered before redraws existed is unchanged)
    srng = (rngs["scene"] if attempt == 0
            else np.random.default_rng(_seed_sequence(p.seed_name or p.name, seed, 2, index, attempt)))
    if p.scene == "street":
        scene, world_to_cam1 = _street_scene(p, srng, len(pool))
    elif p.scene == "object":
        # the scene is built around the point the orbit fixates: repeat the pose's first draws
        orbit = _orbit_draw(p, rngs["pose"])  # pair_geometry drew from its own copy of this stream
        scene, world_to_cam1 = _object_scene(p, srng, len(pool), orbit)
    else:
        scene, world_to_cam1 = _room_scene(p, srng, len(pool))
    light = _unit_vector(srng)
    light[1] = -abs(light[1]) - 0.3  # from above (y is down)
    light /= np.linalg.norm(light)
    ambient = float(srng.uniform(0.35, 0.6))
    qw = scene.arrays()
    q1 = _transform(qw, world_to_cam1, np.zeros(3))
    q2 = _transform(q1, R, t)
    light1 = world_to_cam1 @ light

    if len(qw["O"]) > np.iinfo(np.int16).max:
        raise ValueError(f"synthetic scene has {len(qw['O'])} quads; the renderer supports at most 32767")
    img1, zbuf1, vis1 = _render_view(q1, K1, size, pool, light1, ambient)
    if not np.all(np.isfinite(zbuf1)):
        raise SceneNotClosedError(f"draw {attempt}: {int((~np.isfinite(zbuf1)).sum())} pixels of image 1 see no surface")
    img2, zbuf2, vis2 = _render_view(q2, K2, size, pool, R @ light1, ambient)
    scale = size[0] / p.width
    image1 = _photometric(img1, p, rngs["photo"], scale)
    image2 = _photometric(img2, p, rngs["photo"], scale)

    prng = rngs["points"]
    Wd, Ht = size
    span = np.array([Wd - 1, Ht - 1], np.float64)
    pts1, dep1, pts2 = [], [], []
    count = 0
    for _ in range(8):  # rounds of candidates until max_points are visible
        cand = prng.random((max_points + max_points // 2 + 64, 2)) * span
        z1, c2, _, vis = _transfer(q1, q2, K1, K2, R, t, cand, size, (vis1, vis2))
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
    _, query2, _, query_visible = _transfer(q1, q2, K1, K2, R, t, query1, size, (vis1, vis2))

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
    _check_ids(seed, index)
    if max_points < 1 or num_queries < 1:
        raise ValueError(f"render_pair: max_points and num_queries must be >= 1, got {max_points}, {num_queries}")
    pool = _textures.texture_pool(texture_split, p.texture_set)
    geo = pair_geometry(p, seed, index, image_scale)
    size = geo["size"]
    K1, K2, R, t = geo["K1"], geo["K2"], geo["R"], geo["t"]
    draws = []
    for attempt in range(SCENE_ATTEMPTS):
        try:
            r = _render_scene(p, seed, index, geo, pool, attempt, max_points, num_queries)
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


def _epipolar_gap_px(Fa: np.ndarray, Fb: np.ndarray, size: tuple[int, int], n: int = 12) -> float:
    """Mean pixel disagreement of two Fs over an ``n x n`` grid of image-1 points: each point
    ``x1`` gets the point ``x2`` of its line ``Fa x1`` nearest to the image centre; the score is
    the mean of ``d(x2, Fb x1)`` and ``d(x1, Fbᵀ x2)`` (0 when the two Fs are the same geometry)."""
    W, H = size
    gx, gy = np.meshgrid(np.linspace(0, W - 1, n), np.linspace(0, H - 1, n))
    x1 = np.c_[gx.ravel(), gy.ravel(), np.ones(n * n)]
    la = x1 @ Fa.T
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0, 1.0])
    nrm2 = la[:, 0] ** 2 + la[:, 1] ** 2
    s = (la @ c) / nrm2
    x2 = np.c_[c[0] - s * la[:, 0], c[1] - s * la[:, 1], np.ones(n * n)]
    lb2 = x1 @ Fb.T
    lb1 = x2 @ Fb
    d2 = np.abs(np.sum(x2 * lb2, 1)) / np.hypot(lb2[:, 0], lb2[:, 1])
    d1 = np.abs(np.sum(x1 * lb1, 1)) / np.hypot(lb1[:, 0], lb1[:, 1])
    return float(np.mean(0.5 * (d1 + d2)))


def f_variation(
    records: Iterable[Mapping[str, Any] | np.ndarray], size: tuple[int, int] | None = None
) -> dict[str, float]:
    """How much F varies over a set of pairs (to check that a preset is not one constant F).

    Each F (from a record's ``"F"`` or a (3, 3) array) is scaled to unit Frobenius norm and given
    the sign that agrees with the first one; distances are Frobenius norms. Entry-space distances
    exaggerate tiny geometric changes (a 1-px principal-point change of a rectified rig moves
    ``F33`` as much as ``F23``), so with ``size`` the geometric spread is reported too.

    Args:
      records: dicts with ``"F"`` (3, 3), or (3, 3) arrays.
      size: image size ``(W, H)`` (optional).

    Returns:
      ``num``; ``mean_dist`` / ``max_dist``: entry-space distance of each F to the (re-normalized)
      mean F; ``max_pairwise``: largest entry-space distance between two Fs; ``entry_std``: largest
      per-entry std; with ``size``: ``gap_px_mean`` / ``gap_px_max``: mean and largest pixel
      disagreement (see ``_epipolar_gap_px``) of each F with the first one.
    """
    Fs = []
    for r in records:
        F = np.asarray(r["F"] if isinstance(r, Mapping) else r, np.float64)
        if F.shape != (3, 3):
            raise ValueError(f"f_variation: expected F of shape (3, 3), got {F.shape}")
        Fs.append(F / np.linalg.norm(F))
    if not Fs:
        raise ValueError("f_variation: expected at least one record, got none")
    A = np.stack(Fs)
    signs = np.sign(np.einsum("nij,ij->n", A, A[0]))
    A = A * np.where(signs == 0, 1.0, signs)[:, None, None]
    mean = A.mean(0)
    mean /= np.linalg.norm(mean)
    d = np.linalg.norm(A - mean, axis=(1, 2))
    pair = np.linalg.norm(A[:, None] - A[None, :], axis=(2, 3))
    pair = np.minimum(pair, np.linalg.norm(A[:, None] + A[None, :], axis=(2, 3)))
    out = {
        "num": float(len(A)),
        "mean_dist": float(d.mean()),
        "max_dist": float(d.max()),
        "max_pairwise": float(pair.max()),
        "entry_std": float(A.std(0).max()),
    }
    if size is not None:
        gaps = [_epipolar_gap_px(F, A[0], size) for F in A[1:]] or [0.0]
        out["gap_px_mean"] = float(np.mean(gaps))
        out["gap_px_max"] = float(np.max(gaps))
    return out
