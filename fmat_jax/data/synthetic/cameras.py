"""Cameras of a synthetic pair: rotations, the random streams of a pair, per-drive calibration,
camera 2's motion (stereo rig, forward, hand-held, orbit) and the pair's exact geometry.

Everything is deterministic from ``(preset.name, seed, index)``: the per-pair generators (pose,
scene, photometric effects, point sampling) are children spawned from
``SeedSequence([crc32(name), seed, 1, index])`` and the per-drive calibration generator uses
``[crc32(name), seed, 0, drive]`` with ``drive = index // pairs_per_drive``. Plain float64 NumPy
(:mod:`fmat_jax.data.npgeom`: the NumPy twins of :mod:`fmat_jax.geometry`).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from fmat_jax.data.npgeom import fundamental_from_pose_np, resize_matrix_np, skew_np
from fmat_jax.data.synthetic.presets import Preset, get_preset

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "rodrigues",
    "unit_vector",
    "seed_sequence",
    "check_ids",
    "orbit_draw",
    "pair_geometry",
    "pair_kind",
    "pair_rngs",
    "scaled_size",
]


def rot_x(deg: float) -> np.ndarray:
    """Rotation (3, 3) by ``deg`` degrees about the x axis."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    """Rotation (3, 3) by ``deg`` degrees about the y axis."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> np.ndarray:
    """Rotation (3, 3) by ``deg`` degrees about the z axis."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rodrigues(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation (3, 3) by ``deg`` degrees about ``axis`` (3,) (Rodrigues' formula)."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = skew_np(axis)
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def unit_vector(rng: np.random.Generator) -> np.ndarray:
    """A direction (3,) drawn uniformly on the unit sphere."""
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def seed_sequence(name: str, seed: int, stream: int, key: int, *more: int) -> np.random.SeedSequence:
    """``SeedSequence([crc32(name), seed, stream, key, *more])``: stream 0 is a drive's calibration
    (key: the drive), 1 a pair's streams (key: the index), 2 a pair's scene redraws."""
    return np.random.SeedSequence([zlib.crc32(name.encode("utf-8")), int(seed), int(stream), int(key),
                                   *(int(m) for m in more)])


def check_ids(seed: int, index: int) -> None:
    """ValueError unless ``seed`` and ``index`` are non-negative ints."""
    for nm, v in (("seed", seed), ("index", index)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"render_pair: {nm} must be a non-negative int, got {v!r}")


def _drive_calibration(p: Preset, seed: int, drive: int) -> dict[str, Any]:
    """Per-drive intrinsics (native pixels) and, for a stereo rig, the rig pose."""
    rng = np.random.default_rng(seed_sequence(p.seed_name or p.name, seed, 0, drive))
    f = p.focal * (1.0 + rng.uniform(-p.focal_jitter, p.focal_jitter))
    cx = (p.width - 1) / 2.0 + p.principal_offset[0] + rng.uniform(-p.pp_jitter, p.pp_jitter)
    cy = (p.height - 1) / 2.0 + p.principal_offset[1] + rng.uniform(-p.pp_jitter, p.pp_jitter)
    K1 = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    out: dict[str, Any] = {"K1": K1}
    if p.motion == "stereo" or p.cross_prob > 0:
        f2 = f * (1.0 + rng.uniform(-p.k2_focal_jitter, p.k2_focal_jitter))
        cx2 = cx + rng.uniform(-p.k2_pp_jitter, p.k2_pp_jitter)
        cy2 = cy + rng.uniform(-p.k2_pp_jitter, p.k2_pp_jitter)
        out["K2"] = np.array([[f2, 0.0, cx2], [0.0, f2, cy2], [0.0, 0.0, 1.0]])
        b = p.baseline * (1.0 + rng.uniform(-p.baseline_jitter, p.baseline_jitter))
        centre = np.array([b, rng.uniform(-0.005, 0.005), rng.uniform(-0.005, 0.005)])
        orient = rodrigues(unit_vector(rng), rng.uniform(0.0, p.rig_rotation))
        out["rig"] = (orient, centre)
    if p.motion != "stereo":
        out["K2_rig"] = out.get("K2")
        out["K2"] = K1.copy()
    return out


def orbit_draw(p: Preset, rng: np.random.Generator) -> dict[str, Any]:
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
    cam_to_world = rot_x(-pitch) @ rot_z(roll)  # positive pitch looks down (y is down)
    az = rng.uniform(0.0, 2 * np.pi)
    tilt_axis = np.array([np.cos(az), 0.0, np.sin(az)])
    axis_world = rodrigues(tilt_axis, rng.uniform(0.0, p.orbit_axis_tilt)) @ np.array([0.0, -1.0, 0.0])
    angle = rng.uniform(*p.orbit_angle) * (1.0 if rng.random() < 0.5 else -1.0)
    radial = 1.0 + rng.uniform(-p.orbit_radial, p.orbit_radial)
    lift = rng.uniform(-p.orbit_lift, p.orbit_lift) * d
    aim = rodrigues(unit_vector(rng), rng.uniform(0.0, p.orbit_aim))
    return {"distance": d, "cam_to_world": cam_to_world, "axis_world": axis_world, "angle": angle,
            "radial": radial, "lift": lift, "aim": aim}


def _orbit_pose(o: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Camera 2 of an orbit draw: the point ``T = (0, 0, d)`` of camera 1's frame is fixated by both;
    camera 2 is camera 1 rotated about the axis through ``T`` by ``angle``, its distance to ``T``
    scaled by ``radial``, lifted by ``lift``, then turned by the aiming error."""
    w2c = o["cam_to_world"].T
    T = np.array([0.0, 0.0, o["distance"]])
    Q = rodrigues(w2c @ o["axis_world"], o["angle"])
    centre = T - o["radial"] * (Q @ T) + o["lift"] * (w2c @ np.array([0.0, 1.0, 0.0]))
    return Q @ o["aim"], centre


def _pair_motion(p: Preset, rng: np.random.Generator, calib: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, bool]:
    """Camera 2's orientation ``R21`` (its axes in camera 1's frame), centre ``C2`` (metres), and
    whether camera 2 is the rig's second camera at a moved pose (a ``cross`` pair)."""
    if p.motion == "stereo":
        return (*calib["rig"], False)
    if p.motion == "orbit":
        return (*_orbit_pose(orbit_draw(p, rng)), False)
    if p.motion == "forward":
        s = rng.uniform(*p.forward_range)
        yaw = rng.uniform(-p.yaw, p.yaw)
        orient = rot_y(yaw) @ rot_x(rng.uniform(-p.pitch, p.pitch)) @ rot_z(rng.uniform(-p.roll, p.roll))
        heading = np.deg2rad(yaw / 2.0)  # a car turning by `yaw` moves along the mean heading
        centre = np.array(
            [
                s * np.sin(heading) + rng.uniform(-0.02, 0.02) * s,
                rng.uniform(-0.01, 0.01) * s,
                s * np.cos(heading),
            ]
        )
        # the draw comes last and only where the preset asks for it: the other draws stay the base's
        if p.cross_prob > 0 and rng.random() < p.cross_prob:
            rig_orient, rig_centre = calib["rig"]  # the right camera in the left camera's frame
            return orient @ rig_orient, centre + orient @ rig_centre, True
        return orient, centre, False
    # hand-held
    centre = unit_vector(rng) * rng.uniform(*p.translation_range)
    r = p.rotation
    orient = rot_x(rng.uniform(-r, r)) @ rot_y(rng.uniform(-r, r)) @ rot_z(rng.uniform(-r, r))
    return orient, centre, False


def pair_geometry(preset: str | Preset, seed: int, index: int, image_scale: float = 1.0) -> dict[str, Any]:
    """The cameras of pair ``index`` without rendering (cheap; same values as ``render_pair``).

    Returns:
      dict with ``K1``, ``K2`` (3, 3), ``R`` (3, 3), ``t`` (3,), ``F`` (3, 3, max-abs normalized),
      ``size`` (W, H) at ``image_scale``, ``drive`` (int), ``cross`` (bool: camera 2 is the stereo
      rig's second camera at a moved pose, ``Preset.cross_prob``).
    """
    p = get_preset(preset)
    check_ids(seed, index)
    size = scaled_size(p, image_scale)
    drive = int(index) // p.pairs_per_drive
    calib = _drive_calibration(p, seed, drive)
    rngs = pair_rngs(p, seed, index)
    orient, centre, cross = _pair_motion(p, rngs["pose"], calib)
    R = orient.T
    t = -orient.T @ centre
    S = resize_matrix_np(p.size, size)
    K1 = S @ calib["K1"]
    K2 = S @ calib["K2_rig" if cross else "K2"]
    F = fundamental_from_pose_np(K1, K2, R, t, normalize="maxabs")
    return {"K1": K1, "K2": K2, "R": R, "t": t, "F": F, "size": size, "drive": drive, "cross": cross}


def pair_kind(preset: str | Preset, seed: int, index: int) -> str:
    """The kind of pair ``index``, in the words of KITTI's manifests: ``"stereo"`` (the rig's two
    cameras at one time), ``"temporal"`` (one camera moved forward), ``"cross"`` (the rig's right
    camera at the moved pose, ``Preset.cross_prob``); ``"handheld"`` or ``"orbit"`` for the other
    motions."""
    p = get_preset(preset)
    if p.motion != "forward":
        return p.motion
    return "cross" if pair_geometry(p, seed, index)["cross"] else "temporal"


def pair_rngs(p: Preset, seed: int, index: int) -> dict[str, np.random.Generator]:
    """The generators of pair ``index``: ``pose``, ``scene``, ``photo``, ``points`` (fresh ones at
    every call, so a caller can repeat a stream's draws)."""
    children = seed_sequence(p.seed_name or p.name, seed, 1, index).spawn(4)
    return {k: np.random.default_rng(c) for k, c in zip(("pose", "scene", "photo", "points"), children)}


def scaled_size(p: Preset, image_scale: float) -> tuple[int, int]:
    """Image size ``(W, H)`` of preset ``p`` rendered at ``image_scale`` (at least 8 px a side;
    ValueError unless the scale lies in (0, 4])."""
    s = float(image_scale)
    if not np.isfinite(s) or s <= 0 or s > 4:
        raise ValueError(f"image_scale: expected a number in (0, 4], got {image_scale!r}")
    return (max(8, int(round(p.width * s))), max(8, int(round(p.height * s))))

