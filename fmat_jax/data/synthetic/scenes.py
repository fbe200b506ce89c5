"""Synthetic scenes: planar quads with materials (:class:`Scene`) and the builders of the street,
room and object scenes, each returning the scene and the rotation into camera 1's frame."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fmat_jax.data import textures as _textures
from fmat_jax.data.synthetic.cameras import rot_x, rot_y, rot_z
from fmat_jax.data.synthetic.presets import Preset

__all__ = ["Scene", "street_scene", "room_scene", "object_scene", "transform_quads"]


@dataclass
class Scene:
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
        Rb = rot_y(yaw_deg)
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


def street_scene(p: Preset, rng: np.random.Generator, nt: int) -> tuple[Scene, np.ndarray]:
    """Road, building blocks on both sides, cars/objects at ``box_distance``, a far backdrop.
    Built in a level frame at the camera (y down, z forward); returns the scene and the rotation
    that maps it into camera 1's frame (small pitch/roll of the camera against the road)."""
    sc = Scene()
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
    tilt = rot_x(rng.uniform(-pitch, pitch)) @ rot_z(rng.uniform(-roll, roll))
    return sc, tilt


def room_scene(p: Preset, rng: np.random.Generator, nt: int) -> tuple[Scene, np.ndarray]:
    """A closed room (floor, ceiling, four walls, posters) with furniture boxes; the camera stands
    inside at the origin and looks in a random direction (returned as the world-to-camera-1
    rotation)."""
    sc = Scene()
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
    cam_to_world = rot_y(yaw) @ rot_x(-pitch) @ rot_z(roll)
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


def object_scene(
    p: Preset, rng: np.random.Generator, nt: int, orbit: Mapping[str, Any]
) -> tuple[Scene, np.ndarray]:
    """Ground, a group of boxes about the fixated point, a facade with relief behind it, sky.
    Built in the level world frame of camera 1 (at the origin; y down, z forward) in units of the
    orbit's distance ``d``, and kept clear of both cameras: every object stays within 0.7 d of the
    fixated point horizontally, while the cameras stand at >= 0.85 d from it (``orbit_radial`` <=
    0.15), and the ground is >= 0.25 d below camera 1. Returns the scene and the world-to-camera-1
    rotation."""
    sc = Scene()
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


def transform_quads(q: Mapping[str, np.ndarray], R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    """Quads in the frame ``X' = R X + t`` (materials shared)."""
    out = dict(q)
    out["O"] = q["O"] @ R.T + t
    out["U"] = q["U"] @ R.T
    out["V"] = q["V"] @ R.T
    out["N"] = q["N"] @ R.T
    return out

