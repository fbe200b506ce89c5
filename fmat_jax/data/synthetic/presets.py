"""Synthetic presets: the parameters of each synthetic setting (camera, motion, scene,
photometric effects, texture pool), the named presets and their look-up."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from fmat_jax.data import textures as _textures

__all__ = ["Preset", "PRESETS", "get_preset", "describe_preset"]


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
    # forward motion only: the probability that camera 2 is the stereo rig's second camera at the
    # moved pose (KITTI's `cross` pairs: left camera at k -> right camera at k + gap); the rig is drawn
    # per drive with the stereo fields above. 0 keeps every draw of the preset as without the field.
    cross_prob: float = 0.0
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
        if not 0.0 <= self.cross_prob <= 1.0 or (self.cross_prob > 0 and self.motion != "forward"):
            raise ValueError(
                f"Preset {self.name!r}: cross_prob must be in [0, 1] and is for motion 'forward' only; got "
                f"{self.cross_prob} with motion {self.motion!r}"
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


# KITTI odometry with half of the pairs `cross` (left camera -> the rig's right camera at the moved
# pose): the same random streams as kitti_odometry (seed_name), so a pair that is not cross is the
# base preset's pair, and a cross pair is the base pair with camera 2 replaced by the right camera.
PRESETS["kitti_odometry_cross"] = dataclasses.replace(
    PRESETS["kitti_odometry"],
    name="kitti_odometry_cross",
    cross_prob=0.5,
    seed_name="kitti_odometry",
    description=PRESETS["kitti_odometry"].description
    + "; half of the pairs cross (camera 2 = the stereo rig's right camera, baseline≈0.54 m, at the moved pose)",
)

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
