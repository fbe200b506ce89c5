"""Rendering of synthetic quads: exact float64 ray casting (the GT's visibility, a z-buffer of
infinite resolution) and the dense float32 renderer (z-buffer, Lambert shading, textures sampled
with trilinear mip-mapping through ``cv2.remap``).

Quads are the arrays of :meth:`fmat_jax.data.synthetic.scenes.Scene.arrays` in the frame of the
camera that sees them (``y`` down, ``z`` forward); pixel centres at integers (OpenCV).
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from fmat_jax.data import textures as _textures

__all__ = ["NEAR", "raycast", "render_view"]

#: near clipping depth (m) of both cameras
NEAR = 1e-2


def _visible_side(q: Mapping[str, np.ndarray]) -> np.ndarray:
    """Which quads a camera at the origin may see: closed-box faces only from the outside."""
    facing = np.einsum("qi,qi->q", q["N"], q["O"]) < 0  # N · (C - O) > 0 with C = 0
    return facing | ~q["closed"]


def raycast(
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
            (z > NEAR)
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


def render_view(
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
    px_all = ((np.arange(Wd) - cx) / fx).astype(np.float32)
    py_all = ((np.arange(Ht) - cy) / fy).astype(np.float32)
    todo = _draw_list(q, K, size)
    on_screen = np.array(sorted(t[2] for t in todo), np.int64)
    zbuf, ids = _zbuffer(q, size, todo, px_all, py_all)
    img = _shade(q, K, size, pool, light, ambient, zbuf, ids, px_all, py_all)
    return img, zbuf, on_screen


def _draw_list(
    q: Mapping[str, np.ndarray], K: np.ndarray, size: tuple[int, int]
) -> list[tuple[bool, float, int, tuple[int, int, int, int]]]:
    """The quads facing the camera whose near-clipped projection meets the image, in drawing order:
    ``(is_backdrop, nearest depth, quad index, (ya, yb, xa, xb) pixel box with a 1-px margin)``,
    sorted (the backdrop last, the others front to back)."""
    Wd, Ht = size
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    todo = []
    for k in np.nonzero(_visible_side(q))[0]:
        O, U, V = q["O"][k], q["U"][k], q["V"][k]
        La, Lb = q["ext"][k]
        corners = np.array([O, O + La * U, O + La * U + Lb * V, O + Lb * V])
        poly = _clip_near(corners, NEAR)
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
    return todo


def _zbuffer(
    q: Mapping[str, np.ndarray],
    size: tuple[int, int],
    todo: list[tuple[bool, float, int, tuple[int, int, int, int]]],
    px_all: np.ndarray,
    py_all: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Pass 1 of :func:`render_view` over the quads of ``todo`` (:func:`_draw_list`): the depth
    buffer (H, W) float32 (``inf`` where nothing is hit) and the winning quad of each pixel (H, W)
    int16 (-1 for none). ``px_all`` (W,), ``py_all`` (H,): the float32 ray coordinates
    ``(x - cx) / fx`` and ``(y - cy) / fy`` of the pixel columns and rows."""
    Wd, Ht = size
    zbuf = np.full((Ht, Wd), np.inf, np.float32)
    ids = np.full((Ht, Wd), -1, np.int16)
    f32 = np.float32
    near = f32(NEAR)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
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
    return zbuf, ids


def _shade(
    q: Mapping[str, np.ndarray],
    K: np.ndarray,
    size: tuple[int, int],
    pool: tuple[_textures.Texture, ...],
    light: np.ndarray,
    ambient: float,
    zbuf: np.ndarray,
    ids: np.ndarray,
    px_all: np.ndarray,
    py_all: np.ndarray,
) -> np.ndarray:
    """Pass 2 of :func:`render_view`: the float32 radiance image (H, W) of the z-buffer's winners,
    shaded and textured quad by quad (pixels grouped by a radix sort of ``ids``); 0 where no
    quad won."""
    Wd, Ht = size
    f32 = np.float32
    img = np.zeros((Ht, Wd), np.float32)
    flat_ids = ids.reshape(-1)
    order = np.argsort(flat_ids, kind="stable")
    counts = np.bincount(flat_ids.astype(np.int64) + 1, minlength=len(q["O"]) + 1)
    starts = np.concatenate([[0], np.cumsum(counts)])
    f_mean = f32(0.5 * (K[0, 0] + K[1, 1]))
    flat_img = img.reshape(-1)
    flat_z = zbuf.reshape(-1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for k in np.nonzero(counts[1:])[0]:
            sel_pix = order[starts[k + 1] : starts[k + 2]]
            yy, xx = np.divmod(sel_pix, Wd)
            val = _texture_values(q, k, pool[q["tex"][k]], px_all[xx], py_all[yy], flat_z[sel_pix], f_mean)
            if q["emissive"][k]:
                shade = 1.0
            else:
                shade = ambient + (1.0 - ambient) * max(0.0, float(q["N"][k] @ light))
            flat_img[sel_pix] = (f32(q["base"][k]) + f32(q["contrast"][k]) * (val - f32(0.5))) * f32(shade)
    return img


def _texture_values(
    q: Mapping[str, np.ndarray],
    k: int,
    texture: _textures.Texture,
    px: np.ndarray,
    py: np.ndarray,
    z: np.ndarray,
    f_mean: np.float32,
) -> np.ndarray:
    """Texture samples (n,) float32 of quad ``k`` at ``n`` pixels with float32 ray coordinates
    ``px``, ``py`` (n,) and depths ``z`` (n,): the hit's local coordinates ``(a, b)`` rotated,
    scaled to texels and offset by the quad's material, tiled (periodic textures repeat, the others
    are mirrored), sampled with trilinear mip-mapping (:func:`_mipmap_sample`)."""
    f32 = np.float32
    S = float(_textures.TEXTURE_SIZE)
    O, U, V, N = q["O"][k], q["U"][k], q["V"][k], q["N"][k]
    w = f32(N[0]) * px + f32(N[1]) * py + f32(N[2])
    a = z * (f32(U[0]) * px + f32(U[1]) * py + f32(U[2])) - f32(U @ O)
    b = z * (f32(V[0]) * px + f32(V[1]) * py + f32(V[2])) - f32(V @ O)
    tpm = f32(q["tpm"][k])
    ct, st = f32(np.cos(q["theta"][k])), f32(np.sin(q["theta"][k]))
    ou, ov = q["offset"][k]
    tu = tpm * (ct * a - st * b) + f32(ou + 0.5)
    tv = tpm * (st * a + ct * b) + f32(ov + 0.5)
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
    return _mipmap_sample(texture.levels, tu, tv, foot, border)


def _mipmap_sample(levels: tuple[np.ndarray, ...], tu: np.ndarray, tv: np.ndarray,
                   foot: np.ndarray, border: int) -> np.ndarray:
    """Trilinear samples (n,) float32 of a mip pyramid at texel coordinates ``tu``, ``tv`` (n,)
    (edge coordinates of level 0) for pixel footprints ``foot`` (n,) in texels of level 0: level
    ``log2(foot) + 0.25``, bilinear on its two neighbouring levels, blended linearly."""
    f32 = np.float32
    nlev = _textures.NUM_LEVELS
    lev = np.clip(np.log2(np.maximum(foot, f32(1e-6))) + f32(0.25), f32(0.0), f32(nlev - 1))
    lo = lev.astype(np.int32)
    fr = lev - lo
    val = np.empty_like(tu)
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
    return val
